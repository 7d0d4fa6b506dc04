"""The sweep spec (``sweep``; docs/formats.md#sweep-spec) as a pydantic model.

Structure, types and ranges are checked here; which fields go together (``cohort`` or
``scenarios``), subjects of the cohort and scale keys of the model are checked by
:func:`neckjax.sweep.spec.check_spec` and :func:`neckjax.sweep.plan.make_plan`.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from ..core.schemas import Positive, PositiveInt, Schema, StrList, TopLevel, adapter, either
from ..simulate.ode import MUSCLE_MODES
from ..simulate.schemas import Scenario, SolverSpec
from ..study.runs import FOOTBALL_CONDITIONS, MILD_CONDITIONS

Factors = Annotated[list[Positive], Field(min_length=1)]


class ScaleGrid(Schema):
    """Every combination of the factors, the last key varying fastest."""

    grid: Annotated[dict[str, Factors], Field(min_length=1)] = Field(
        description="{key: [factors > 0]}: the factors of each scale key.")


class ScaleList(Schema):
    """The scale points as given."""

    points: Annotated[list[dict[str, Positive]], Field(min_length=1)] = Field(
        alias="list", description="[{key: factor > 0}, ...]: one object per scale point.")


def _scale_kind(v):
    return next(iter(v)) if isinstance(v, dict) and len(v) == 1 else None


ScaleSpec = either('{"grid": {key: [factors]}} or {"list": [{key: factor}, ...]}', _scale_kind,
                   grid=ScaleGrid, list=ScaleList)
SCALE = adapter(ScaleSpec)

Conditions = Annotated[list[Literal[MILD_CONDITIONS + FOOTBALL_CONDITIONS]], Field(min_length=1)]


class SweepSpec(TopLevel):
    """A parameter sweep of `neckjax sweep`: base runs (a cohort's subjects and conditions, or scenarios)
    times scale points. Give either "cohort" (with optional subjects, conditions, t_end, output_dt,
    muscles, strength_reference, planar) or "scenarios". Impact i is scale point i // n_base on base run
    i % n_base."""

    cohort: str = Field(None, description="\"default\" (the packaged synthetic cohort) or a cohort directory.")
    subjects: Annotated[StrList, Field(min_length=1)] = Field(None, description="Subjects of the cohort "
                                                              "(default: all).")
    conditions: Conditions = Field(None, description="Conditions (default: all): extension_relaxed, "
                                   "extension_cocontracted, lateral_relaxed, lateral_cocontracted, "
                                   "football_extension, football_lateral.")
    scenarios: Annotated[list[Scenario], Field(min_length=1)] = Field(
        None, description="Instead of cohort: `simulate` scenario objects with equal options and output times; "
        "their own scale multiplies with the sweep's.")
    t_end: Positive = Field(None, description="Cohort runs: end of the simulated window (s, from the start of "
                            "the 30 ms pre-load; default 0.33).")
    output_dt: Positive = Field(None, description="Cohort runs: output sample interval (s, default 0.001).")
    muscles: Literal[MUSCLE_MODES] = Field(None, description="Cohort runs: \"none\", \"rigid\" (default) or "
                                           "\"compliant\".")
    strength_reference: Literal["paper", "model"] = Field(None, description="Cohort runs: what subject "
                                                          "strength scales muscle F0 against: \"paper\" (the "
                                                          "paper's baseline, default) or \"model\".")
    planar: bool = Field(None, description="Cohort runs: out-of-plane coordinates locked (default true).")
    scale: ScaleSpec = Field(None, description="Scale points: {\"grid\": {key: [factors]}} (every combination, "
                             "the last key varying fastest) or {\"list\": [{key: factor}, ...]}; absent: one "
                             "point, no scaling.")
    solver: SolverSpec = Field(None, description="As in scenarios: a name, or an object {name, rtol, atol, "
                               "max_steps, pcoeff, icoeff, load_breakpoints}.")
    chunk: either("a positive integer or \"auto\"", number=PositiveInt, str=Literal["auto"]) = Field(
        "auto", description="Impacts per compiled call, a multiple of the number of devices (\"auto\": up to 64, "
        "fewer when XLA's memory analysis says the call would not fit in half the free memory).")
    lanes: either("a positive integer or \"auto\"", number=PositiveInt, str=Literal["auto"]) = Field(
        "auto", description="The width of the vmapped solve (\"auto\": 8 on CPU, 128 on GPU).")
    precision: Literal["float64", "float32"] = Field("float64", description="Floating-point precision.")
    impulses: bool = Field(True, description="Cohort runs: add the study's normalised impulse shares.")


def sweep_spec_schema() -> dict:
    """The JSON Schema of a sweep spec file."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            **SweepSpec.model_json_schema(), "title": "neckjax sweep spec"}
