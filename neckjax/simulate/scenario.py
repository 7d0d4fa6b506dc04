"""Scenarios: reading SCENARIO.json and building a Scenario and its Options from one object."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import CommandError
from ..params.tables import check_memory, run_bytes


def parse_scale(text: str) -> dict:
    """``--scale``: a JSON object ``{"KEY": factor}`` (inline, or a file's path; a fitted.json's
    ``loss`` entry is ignored). Keys are checked when applied."""
    import json

    p = Path(text)
    try:
        data = json.loads(p.read_text() if p.is_file() else text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CommandError(f"--scale: neither a JSON object nor a JSON file ({e})") from None
    if not isinstance(data, dict):
        raise CommandError('--scale must be a JSON object like {"m_rate": 0.5}')
    data.pop("loss", None)
    for k, v in data.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise CommandError(f"--scale: factor of {k!r} must be a positive number, got {v!r}")
    return data



SCENARIO_KEYS = {"name", "model", "activation", "initial", "load", "scale", "t_end", "output_dt", "locked",
                 "solver", "torso"}
MODEL_KEYS = {"muscles", "ligaments", "bushings", "gravity", "fiber_damping", "log_base", "smooth_ligaments",
              "ligament_rate", "torso"}
LOAD_KEYS = {"body", "point", "frame", "t", "force"}


def read_scenarios(path: str | Path) -> tuple[list[dict], bool]:
    """Read SCENARIO.json: one scenario object or a list of them. Returns ``(scenarios, is_list)``."""
    from ..core.files import read_json

    path = Path(path)
    data = read_json(path)
    items = data if isinstance(data, list) else [data]
    if not items or not all(isinstance(x, dict) for x in items):
        raise ValueError(f"{path}: a scenario is a JSON object (or a non-empty list of objects)")
    return items, isinstance(data, list)


def number(x, what):
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
        raise ValueError(f"{what} must be a finite number, got {x!r}")
    return float(x)


SOLVER_KEYS = ("name", "rtol", "atol", "max_steps", "pcoeff", "icoeff")


def solver_options(solver, where: str) -> dict:
    """``Options`` fields of a spec's ``solver`` (a name, or an object of :data:`SOLVER_KEYS`)."""
    if isinstance(solver, str):
        solver = {"name": solver}
    if not isinstance(solver, dict) or set(solver) - set(SOLVER_KEYS):
        raise ValueError(f"{where}: solver must be a name or {{{', '.join(SOLVER_KEYS)}}}, got {solver!r}")
    out = {}
    if "name" in solver:
        out["solver"] = solver["name"]
    for k in ("rtol", "atol", "icoeff"):
        if k in solver:
            v = number(solver[k], f"{where}: solver.{k}")
            if v <= 0:
                raise ValueError(f"{where}: solver.{k} must be positive")
            out[k] = v
    if "pcoeff" in solver:
        v = number(solver["pcoeff"], f"{where}: solver.pcoeff")
        if v < 0:
            raise ValueError(f"{where}: solver.pcoeff must not be negative")
        out["pcoeff"] = v
    if "max_steps" in solver:
        if isinstance(solver["max_steps"], bool) or not isinstance(solver["max_steps"], int) or solver["max_steps"] < 1:
            raise ValueError(f"{where}: solver.max_steps must be a positive integer")
        out["max_steps"] = solver["max_steps"]
    return out


def build_scenario(model, spec: dict, where: str = "scenario"):
    """Validate a scenario dict (DESIGN.md format) against ``model``.

    Returns:
        ``(scenario, options, scale)``: a :class:`neckjax.simulate.ode.Scenario`, its static
        :class:`neckjax.simulate.ode.Options` and the ``scale`` dict (apply with ``scale_model``).
    """
    import math

    import jax.numpy as jnp

    from ..model.build import scale_mask
    from .ode import Options, Scenario

    t = model.topology
    unknown = set(spec) - SCENARIO_KEYS
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {sorted(unknown)}; fields: {sorted(SCENARIO_KEYS)}")
    m = spec.get("model", {})
    if not isinstance(m, dict) or set(m) - MODEL_KEYS:
        raise ValueError(f"{where}: unknown model option(s) {sorted(set(m) - MODEL_KEYS) if isinstance(m, dict) else m}")
    for k in ("ligaments", "bushings", "gravity", "smooth_ligaments", "ligament_rate"):
        if k in m and not isinstance(m[k], bool):
            raise ValueError(f"{where}: model.{k} must be true or false, got {m[k]!r}")
    log_base = m.get("log_base", "e")
    if log_base not in ("e", 10, 10.0):
        raise ValueError(f"{where}: model.log_base must be \"e\" or 10, got {log_base!r}")
    fiber_damping = number(m.get("fiber_damping", 0.0), f"{where}: model.fiber_damping")
    if fiber_damping < 0:
        raise ValueError(f"{where}: model.fiber_damping must not be negative")

    # activation: "default", then group names, then muscle names (most specific wins)
    act = spec.get("activation", {})
    if not isinstance(act, dict):
        raise ValueError(f"{where}: activation must be an object {{name: value}}")
    # default: the .osim's minimum_activation (0.01)
    a = np.full(len(t.muscle_names), number(act.get("default", 0.01), f"{where}: activation.default"))
    for key in sorted(act, key=lambda k: (k != "default", k in t.muscle_names)):
        if key == "default":
            continue
        v = number(act[key], f"{where}: activation.{key}")
        if key in t.muscle_names:
            a[t.muscle_names.index(key)] = v
        elif key in t.muscle_groups:
            a[[g == key for g in t.muscle_groups]] = v
        else:
            raise ValueError(f"{where}: activation: unknown muscle or muscle group {key!r}")
    if np.any((a < 0) | (a > 1)):
        raise ValueError(f"{where}: activations must lie in [0, 1]")
    if m.get("muscles", "rigid") == "compliant" and np.any(a <= 0):
        raise ValueError(f"{where}: compliant tendons need every activation > 0 (the explicit tendon "
                         "dynamics divide by it)")

    torso_mode = m.get("torso", "fixed")
    if torso_mode not in ("fixed", "free"):
        raise ValueError(f"{where}: model.torso must be \"fixed\" or \"free\", got {torso_mode!r}")
    if torso_mode == "free" and "torso" in spec:
        raise ValueError(f"{where}: a prescribed torso motion (\"torso\") needs model.torso \"fixed\", not \"free\"")
    from ..dynamics.torso import TORSO_COORDINATES

    q0 = np.zeros(t.n_dof)
    u0 = np.zeros(t.n_dof)
    x0, v0 = np.zeros(6), np.zeros(6)
    init = spec.get("initial", {})
    if not isinstance(init, dict):
        raise ValueError(f"{where}: initial must be an object {{coordinate: value}}")
    for key, v in init.items():
        base, speed = (key[:-6], True) if key.endswith("_speed") else (key, False)
        if torso_mode == "free" and base in TORSO_COORDINATES:
            (v0 if speed else x0)[TORSO_COORDINATES.index(base)] = number(v, f"{where}: initial.{key}")
            continue
        if base not in t.coordinate_names:
            extra = f" (torso coordinates {', '.join(TORSO_COORDINATES)} need model.torso \"free\")" \
                if base in TORSO_COORDINATES else ""
            raise ValueError(f"{where}: initial: unknown coordinate {key!r}{extra}")
        (u0 if speed else q0)[t.coordinate_names.index(base)] = number(v, f"{where}: initial.{key}")
    free = np.ones(t.n_dof)
    locked = spec.get("locked", [])
    if not isinstance(locked, list):
        raise ValueError(f"{where}: locked must be a list of coordinate names")
    for c in locked:
        if c not in t.coordinate_names:
            raise ValueError(f"{where}: locked: unknown coordinate {c!r}")
        free[t.coordinate_names.index(c)] = 0.0

    t_end = number(spec.get("t_end", 0.3), f"{where}: t_end")
    if t_end <= 0:
        raise ValueError(f"{where}: t_end must be positive, got {t_end}")
    dt = number(spec.get("output_dt", 0.001), f"{where}: output_dt")
    if dt <= 0 or dt > t_end:
        raise ValueError(f"{where}: output_dt must be in (0, t_end], got {dt}")
    n_out = int(round(t_end / dt))
    if abs(n_out * dt - t_end) > 1e-9 * t_end:
        raise ValueError(f"{where}: t_end must be a whole multiple of output_dt")
    check_memory(run_bytes(t, m.get("muscles", "rigid"), n_out + 1, 1, np.dtype(model.joints.axis.dtype).itemsize),
                 f"{where}: {n_out + 1} output samples (t_end {t_end:g} s / output_dt {dt:g} s)")
    ts = np.linspace(0.0, t_end, n_out + 1)

    load = spec.get("load", {})
    if not isinstance(load, dict) or set(load) - LOAD_KEYS:
        raise ValueError(f"{where}: unknown load field(s) {sorted(set(load) - LOAD_KEYS) if isinstance(load, dict) else load}")
    body_name = load.get("body", "skull")
    if body_name not in t.body_names:
        raise ValueError(f"{where}: load: unknown body {body_name!r}; bodies: {', '.join(t.body_names)}")
    body = t.body_names.index(body_name)
    frame = load.get("frame", "ground")
    if frame not in ("ground", "body"):
        raise ValueError(f"{where}: load.frame must be \"ground\" or \"body\", got {frame!r}")
    point = load.get("point", "com")
    if point == "com":
        p = np.asarray(model.bodies.com[body], float)
    else:
        if not isinstance(point, list) or len(point) != 3:
            raise ValueError(f"{where}: load.point must be \"com\" or [x, y, z] (m, body frame)")
        p = np.array([number(x, f"{where}: load.point") for x in point])
    lt = load.get("t", [0.0])
    lf = load.get("force", [[0.0, 0.0, 0.0]])
    try:
        lt = np.asarray(lt, dtype=float)
        lf = np.asarray(lf, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: load.t and load.force must be numbers") from None
    if lt.ndim != 1 or lt.size == 0:
        raise ValueError(f"{where}: load.t must be a non-empty list of times")
    if lf.shape != (lt.size, 3):
        raise ValueError(f"{where}: load.force must hold one [fx, fy, fz] per time ({lt.size}), got shape {lf.shape}")
    if not np.all(np.isfinite(lt)):
        raise ValueError(f"{where}: load.t holds a NaN or infinite time")
    if not np.all(np.isfinite(lf)):
        raise ValueError(f"{where}: load.force holds a NaN or infinite value")
    if np.any(np.diff(lt) <= 0):
        i = int(np.argmax(np.diff(lt) <= 0)) + 1
        raise ValueError(f"{where}: load.t must be increasing (sample {i}: {lt[i]} after {lt[i - 1]})")

    scale = spec.get("scale", {})
    if not isinstance(scale, dict):
        raise ValueError(f"{where}: scale must be an object {{key: factor}}")
    for key, v in scale.items():
        scale_mask(model, key)  # raises on an unknown key
        if number(v, f"{where}: scale.{key}") <= 0:
            raise ValueError(f"{where}: scale.{key} must be positive, got {v}")

    solver_opts = solver_options(spec.get("solver", {}), where)
    options = Options(muscles=m.get("muscles", "rigid"), ligaments=m.get("ligaments", True),
                      bushings=m.get("bushings", False), gravity=m.get("gravity", True),
                      log_base=math.e if log_base == "e" else 10.0,
                      smooth_ligaments=m.get("smooth_ligaments", False),
                      ligament_rate=m.get("ligament_rate", True), load_frame=frame, load_body=body,
                      free_torso=torso_mode == "free", **solver_opts)
    dtype = model.joints.axis.dtype
    torso = torso_state0 = None
    if "torso" in spec:
        from ..dynamics.torso import build_torso_motion

        torso = build_torso_motion(spec["torso"], where, dtype=dtype)
    f = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
    if torso_mode == "free":
        from ..dynamics.torso import free_initial_state

        if abs(x0[4]) >= np.pi / 2:
            raise ValueError(f"{where}: initial.gndroll must lie within (-90, 90) deg")
        torso_state0 = f(free_initial_state(f(x0), f(v0)))
    scenario = Scenario(q0=f(q0), u0=f(u0), activation=f(a), fiber_damping=f(fiber_damping), load_t=f(lt),
                        load_force=f(lf), load_point=f(p), free=f(free), ts=f(ts), torso=torso,
                        torso_state0=torso_state0)
    return scenario, options, {k: float(v) for k, v in scale.items()}

