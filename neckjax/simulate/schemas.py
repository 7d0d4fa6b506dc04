"""The scenario format (``simulate``; docs/formats.md#scenarios) and ``--scale`` as pydantic models.

Structure, types and ranges are checked here; what depends on the model (coordinate, muscle, body
and scale-key names) is checked by :func:`neckjax.simulate.scenario.build_scenario`.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from ..core.schemas import (NonNegative, Numbers, Positive, PositiveInt, Rows, Schema, StrList, TopLevel, Vec3,
                            adapter, either)
from ..dynamics.torso import TorsoSpec
from ..params.tables import NAME_PATTERN
from .ode import MUSCLE_MODES, SOLVER_NAMES

Fraction = Annotated[float, Field(ge=0, le=1)]
ScaleFactors = Annotated[dict[str, Positive], Field(description=(
    "Multiplicative factors applied to the model before the run: {key: factor > 0}. Keys are <parameter> (all "
    "elements) or <parameter>:<group> / <parameter>:<element>; parameters E_toe E_lin toe_strain rest_length area "
    "m_rate (ligaments), F0 l_opt l_ts (muscles), bushing_k bushing_d (bushings)."))]
SolverName = Literal[SOLVER_NAMES]


class ModelOptions(Schema):
    """Which parts of the model run, and how."""

    muscles: Literal[MUSCLE_MODES] = Field("rigid", description="\"none\", \"rigid\" or \"compliant\" (tendon force "
                                           "as a state, started in equilibrium; needs every activation > 0).")
    ligaments: bool = Field(True, description="Ligaments on or off.")
    bushings: bool = Field(False, description="The .osim's rotational bushings on or off.")
    gravity: bool = Field(True, description="Gravity on or off.")
    fiber_damping: NonNegative = Field(0.0, description="Muscle fibre damping.")
    log_base: Literal["e", 10] = Field("e", description="Base of the logarithm in the ligament rate law: \"e\" or "
                                       "10.")
    smooth_ligaments: bool = Field(False, description="The C2 ligament law of the model page (for gradient-based "
                                   "fitting).")
    ligament_rate: bool = Field(True, description="false drops the ligaments' rate factor (the quasi-static law, "
                                "m_rate = 0).")
    torso: Literal["fixed", "free"] = Field("fixed", description="\"fixed\" (or moved by a prescribed \"torso\" "
                                            "motion) or \"free\" (a free body, 6 DOF).")


class Load(Schema):
    """A force (N) at a point of a body, in the ground or the body frame, linear between samples and zero
    outside them."""

    body: str = Field("skull", description="The body the force acts on.")
    point: either("\"com\" or [x, y, z]", str=Literal["com"], list=Vec3) = Field(
        "com", description="Where on the body: \"com\" (its mass centre) or [x, y, z] (m, body frame).")
    frame: Literal["ground", "body"] = Field("ground", description="The frame the force is given in.")
    t: Annotated[Numbers, Field(min_length=1)] = Field([0.0], description="Sample times (s), increasing.")
    force: Rows = Field([[0.0, 0.0, 0.0]], description="One [fx, fy, fz] (N) per sample time.")


class Solver(Schema):
    """The ODE solver and its step-size controller."""

    name: SolverName = Field(None, description="tsit5 (default), bosh3, dopri5, dopri8, kvaerno5 (implicit) or "
                             "ros34pw2 (Rosenbrock-W, implicit in the damping; the study's).")
    rtol: Positive = Field(None, description="Relative tolerance of the step-size controller (default 1e-6).")
    atol: Positive = Field(None, description="Absolute tolerance of the step-size controller (default 1e-8).")
    max_steps: PositiveInt = Field(None, description="The solver's step budget (default 30000).")
    pcoeff: NonNegative = Field(None, description="The PID controller's proportional coefficient (default 0.4, "
                                "a PI controller; 0 with icoeff 1 is diffrax's integral controller).")
    icoeff: Positive = Field(None, description="The PID controller's integral coefficient (default 0.3).")
    load_breakpoints: bool = Field(None, description="End solver steps at the load's sample times, where its "
                                   "linear interpolation has kinks (default true).")


SolverSpec = either("a solver name or an object {name, rtol, atol, max_steps, pcoeff, icoeff, load_breakpoints}",
                    str=SolverName, dict=Solver)


class Reflex(Schema):
    """A reflex: from ``latency`` after its trigger, each muscle's activation rises from the baseline
    towards its reflex level as 1 - exp(-(t - onset) / rise)."""

    activation: dict[str, Fraction] = Field(description="Reflex activation (0 to 1) per muscle, keyed as "
                                            "\"activation\" (\"default\", a group or a muscle name); "
                                            "muscles not named keep their baseline.")
    latency: NonNegative = Field(description="Delay (s) from the trigger to the onset of the rise.")
    rise: Positive = Field(0.02, description="Time constant (s) of the rise.")
    trigger_g: Positive = Field(1.0, description="The trigger: the first time the prescribed torso's "
                                "acceleration (at its point, inertial) reaches this many g. Without a "
                                "\"torso\" the trigger is the start of the run.")


class Scenario(TopLevel):
    """One run of `neckjax simulate`: model options, constant activations, initial state, an external load,
    scale factors and the simulated window."""

    name: str = Field(None, description="The run's name, used as its folder name in a list's output: a letter "
                      "or digit, then up to 63 letters, digits, '_', '.' or '-'; unique in a list.",
                      json_schema_extra={"pattern": NAME_PATTERN})
    model: ModelOptions = Field(default_factory=ModelOptions, description="Which parts of the model run.")
    activation: dict[str, Fraction] = Field({}, description="Constant activation (0 to 1) per muscle: keys are "
                                            "\"default\", a muscle group or a muscle name; the most specific wins. "
                                            "The default is 0.01, the .osim's minimum activation.")
    reflex: Reflex = Field(None, description="A reflex activation after a trigger (none by default: "
                           "activation is constant).")
    initial: dict[str, float] = Field({}, description="Initial coordinates (rad; m for a free torso's "
                                      "translations) and <coordinate>_speed; missing ones are 0.")
    locked: StrList = Field([], description="Coordinates held at their initial value (planar runs).")
    load: Load = Field(default_factory=Load, description="The external force.")
    scale: ScaleFactors = Field({})
    t_end: Positive = Field(0.3, description="End of the simulated window (s), a whole multiple of output_dt.")
    output_dt: Positive = Field(0.001, description="Output sample interval (s), at most t_end.")
    solver: SolverSpec = Field(None, description="The solver: a name, or an object {name, rtol, atol, "
                               "max_steps, pcoeff, icoeff, load_breakpoints}.")
    torso: TorsoSpec = Field(None, description="A prescribed torso motion (needs model.torso \"fixed\"). Without "
                             "it the torso is fixed.")


SOLVER = adapter(SolverSpec)
SCENARIO_FILE = adapter(Scenario | Annotated[list[Scenario], Field(min_length=1)])
SCALE = adapter(Annotated[dict[str, Positive], Field(description="--scale: {key: factor > 0}")])


def scenario_file_schema() -> dict:
    """The JSON Schema of a scenario file (one scenario object or a non-empty list of them)."""
    s = SCENARIO_FILE.json_schema()
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "neckjax scenario",
            "description": "A scenario file of `neckjax simulate`: one scenario object, or a non-empty list of "
                           "them (docs/formats.md#scenarios).", **s}
