"""Scenarios: reading SCENARIO.json and building a Scenario and its Options from one object."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import CommandError
from ..params.tables import check_memory, run_bytes


def parse_scale(text: str) -> dict:
    """``--scale``: a JSON object ``{"KEY": factor}`` of positive factors (inline, or a file's path; a
    fitted.json's ``loss`` entry is ignored). Keys are checked when applied."""
    import json

    from ..core.schemas import validate
    from .schemas import SCALE

    p = Path(text)
    try:
        data = json.loads(p.read_text() if p.is_file() else text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CommandError(f"--scale: neither a JSON object nor a JSON file ({e})") from None
    if isinstance(data, dict):
        data.pop("loss", None)
    try:
        return {k: float(v) for k, v in validate(SCALE, data, "--scale").items()}
    except ValueError as e:
        raise CommandError(str(e)) from None


def read_scenarios(path: str | Path) -> tuple[list[dict], bool]:
    """Read SCENARIO.json: one scenario object or a list of them. Returns ``(scenarios, is_list)``."""
    from ..core.files import read_json

    path = Path(path)
    data = read_json(path)
    items = data if isinstance(data, list) else [data]
    if not items or not all(isinstance(x, dict) for x in items):
        raise ValueError(f"{path}: a scenario is a JSON object (or a non-empty list of objects)")
    return items, isinstance(data, list)


def solver_options(solver, where: str) -> dict:
    """``Options`` fields of a spec's ``solver`` (a name, or an object of name, rtol, atol, max_steps,
    pcoeff, icoeff, load_breakpoints; :class:`neckjax.simulate.schemas.Solver`)."""
    from ..core.schemas import validate
    from .schemas import SOLVER

    solver = validate(SOLVER, {} if solver is None else solver, where, "solver")
    if isinstance(solver, str):
        return {"solver": solver}
    out = {k: v for k, v in solver.model_dump().items() if v is not None}
    if "name" in out:
        out["solver"] = out.pop("name")
    return out


def activation_levels(topology, act: dict, base, where: str):
    """Activations (n_muscles,) of an ``activation`` object over ``base``: "default", then group
    names, then muscle names (the most specific wins)."""
    a = np.array(base, float)
    if "default" in act:
        a[:] = act["default"]
    for key in sorted(act, key=lambda k: k in topology.muscle_names):
        if key == "default":
            continue
        if key in topology.muscle_names:
            a[topology.muscle_names.index(key)] = act[key]
        elif key in topology.muscle_groups:
            a[[g == key for g in topology.muscle_groups]] = act[key]
        else:
            raise ValueError(f"{where}: unknown muscle or muscle group {key!r}")
    return a


def reflex_trigger(torso, trigger_g: float, where: str) -> float:
    """The first knot time (s) at which the torso point's inertial acceleration reaches
    ``trigger_g`` g (the translation channels, which include a sled pulse)."""
    from ..core.units import GRAVITY as G0

    acc = np.asarray(torso.a[:, :3])
    hit = np.linalg.norm(acc, axis=1) >= trigger_g * G0
    if not hit.any():
        raise ValueError(f"{where}: reflex: the torso's acceleration never reaches trigger_g = {trigger_g:g} g "
                         f"(peak {np.linalg.norm(acc, axis=1).max() / G0:.3g} g)")
    return float(np.asarray(torso.t)[np.argmax(hit)])


def build_scenario(model, spec: dict, where: str = "scenario"):
    """Validate a scenario dict (docs/formats.md; :class:`neckjax.simulate.schemas.Scenario`) against
    ``model``.

    Returns:
        ``(scenario, options, scale)``: a :class:`neckjax.simulate.ode.Scenario`, its static
        :class:`neckjax.simulate.ode.Options` and the ``scale`` dict (apply with ``scale_model``).
    """
    import math

    import jax.numpy as jnp

    from ..core.schemas import validate
    from ..model.build import scale_mask
    from .ode import Options, Scenario
    from .schemas import Scenario as ScenarioSpec

    s = validate(ScenarioSpec, spec, where)  # structure, types and ranges; below: what depends on the model
    t = model.topology
    m = s.model

    # default: the .osim's minimum activation (0.01)
    a = activation_levels(t, s.activation, np.full(len(t.muscle_names), 0.01), f"{where}: activation")
    if m.muscles == "compliant" and np.any(a <= 0):
        raise ValueError(f"{where}: compliant tendons need every activation > 0 (the explicit tendon "
                         "dynamics divide by it)")
    reflex = None
    if s.reflex is not None:
        a1 = activation_levels(t, s.reflex.activation, a, f"{where}: reflex.activation")
        if m.muscles == "compliant" and np.any(a1 <= 0):
            raise ValueError(f"{where}: compliant tendons need every reflex activation > 0")
        trigger = 0.0 if s.torso is None else None  # the torso's: below, once it is built
        reflex = (a1, trigger, s.reflex)

    if m.torso == "free" and s.torso is not None:
        raise ValueError(f"{where}: a prescribed torso motion (\"torso\") needs model.torso \"fixed\", not \"free\"")
    from ..dynamics.torso import TORSO_COORDINATES

    q0 = np.zeros(t.n_dof)
    u0 = np.zeros(t.n_dof)
    x0, v0 = np.zeros(6), np.zeros(6)
    for key, v in s.initial.items():
        base, speed = (key[:-6], True) if key.endswith("_speed") else (key, False)
        if m.torso == "free" and base in TORSO_COORDINATES:
            (v0 if speed else x0)[TORSO_COORDINATES.index(base)] = v
            continue
        if base not in t.coordinate_names:
            extra = f" (torso coordinates {', '.join(TORSO_COORDINATES)} need model.torso \"free\")" \
                if base in TORSO_COORDINATES else ""
            raise ValueError(f"{where}: initial: unknown coordinate {key!r}{extra}")
        (u0 if speed else q0)[t.coordinate_names.index(base)] = v
    free = np.ones(t.n_dof)
    for c in s.locked:
        if c not in t.coordinate_names:
            raise ValueError(f"{where}: locked: unknown coordinate {c!r}")
        free[t.coordinate_names.index(c)] = 0.0

    t_end, dt = s.t_end, s.output_dt
    if dt > t_end:
        raise ValueError(f"{where}: output_dt must be in (0, t_end], got {dt:g}")
    n_out = int(round(t_end / dt))
    if abs(n_out * dt - t_end) > 1e-9 * t_end:
        raise ValueError(f"{where}: t_end must be a whole multiple of output_dt")
    check_memory(run_bytes(t, m.muscles, n_out + 1, 1, np.dtype(model.joints.axis.dtype).itemsize),
                 f"{where}: {n_out + 1} output samples (t_end {t_end:g} s / output_dt {dt:g} s)")
    ts = np.linspace(0.0, t_end, n_out + 1)

    load = s.load
    if load.body not in t.body_names:
        raise ValueError(f"{where}: load: unknown body {load.body!r}; bodies: {', '.join(t.body_names)}")
    body = t.body_names.index(load.body)
    p = np.asarray(model.bodies.com[body], float) if load.point == "com" else np.array(load.point, float)
    lt = np.asarray(load.t, dtype=float)
    lf = np.asarray(load.force, dtype=float).reshape(-1, 3)
    if lf.shape != (lt.size, 3):
        raise ValueError(f"{where}: load.force must hold one [fx, fy, fz] per time ({lt.size}), got shape {lf.shape}")
    if np.any(np.diff(lt) <= 0):
        i = int(np.argmax(np.diff(lt) <= 0)) + 1
        raise ValueError(f"{where}: load.t must be increasing (sample {i}: {lt[i]:g} after {lt[i - 1]:g})")

    for key in s.scale:
        scale_mask(model, key)  # raises on an unknown key

    options = Options(muscles=m.muscles, ligaments=m.ligaments, bushings=m.bushings, gravity=m.gravity,
                      log_base=math.e if m.log_base == "e" else 10.0, smooth_ligaments=m.smooth_ligaments,
                      ligament_rate=m.ligament_rate, load_frame=load.frame, load_body=body,
                      free_torso=m.torso == "free", **solver_options(spec.get("solver"), where))
    dtype = model.joints.axis.dtype
    torso = torso_state0 = None
    if s.torso is not None:
        from ..dynamics.torso import build_torso_motion

        torso = build_torso_motion(spec["torso"], where, dtype=dtype)
    f = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
    if m.torso == "free":
        from ..dynamics.torso import free_initial_state

        if abs(x0[4]) >= np.pi / 2:
            raise ValueError(f"{where}: initial.gndroll must lie within (-90, 90) deg")
        torso_state0 = f(free_initial_state(f(x0), f(v0)))
    rx = {}
    if reflex is not None:
        a1, trigger, r = reflex
        if trigger is None:
            trigger = reflex_trigger(torso, r.trigger_g, where)
        rx = dict(reflex_activation=f(a1), reflex_onset=f(trigger + r.latency), reflex_rise=f(r.rise))
    scenario = Scenario(**rx, q0=f(q0), u0=f(u0), activation=f(a), fiber_damping=f(m.fiber_damping), load_t=f(lt),
                        load_force=f(lf), load_point=f(p), free=f(free), ts=f(ts), torso=torso,
                        torso_state0=torso_state0)
    return scenario, options, {k: float(v) for k, v in s.scale.items()}
