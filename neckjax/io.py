"""All file I/O of neckjax: the parameter tables (``neckjax/data/params/`` by default), pose tables, results.

Tables name their unit in the column (``_m``, ``_mm``, ``_mm2``, ``_MPa``, ``_kgm2``); this
module is the only place that converts them to SI. Every reader validates what it reads and
raises ``ValueError`` with the file, the row and the column at fault.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from .resources import PARAMS_DIR  # noqa: F401  (the packaged tables; re-exported)

# column -> check: "str", "float" (finite), "pos" (> 0), "nonneg" (>= 0), "int", "bool"
SCHEMAS = {
    "bodies": {"body": "str", "mass_kg": "nonneg", "com_x_m": "float", "com_y_m": "float",
               "com_z_m": "float", "Ixx_kgm2": "nonneg", "Iyy_kgm2": "nonneg", "Izz_kgm2": "nonneg",
               "Ixy_kgm2": "float", "Ixz_kgm2": "float", "Iyz_kgm2": "float"},
    "joints": {"joint": "str", "parent_body": "str", "child_body": "str",
               **{f"{s}_{c}_m": "float" for s in ("parent", "child") for c in "xyz"},
               **{f"{s}_r{c}_rad": "float" for s in ("parent", "child") for c in "xyz"}},
    "coordinates": {"joint": "str", "transform_axis": "str", "kind": "str", "coordinate": "str",
                    "axis_x": "float", "axis_y": "float", "axis_z": "float", "slope": "float",
                    "default_value": "float", "range_min": "float", "range_max": "float"},
    "muscles": {"muscle": "str", "group": "str", "max_isometric_force_N": "pos",
                "optimal_fiber_length_m": "pos", "tendon_slack_length_m": "pos",
                "pennation_angle_at_optimal_rad": "nonneg"},
    "muscle_path_points": {"muscle": "str", "point": "int", "body": "str", "x_m": "float",
                           "y_m": "float", "z_m": "float"},
    "bushings": {"bushing": "str", "frame1": "str", "frame2": "str",
                 **{f"k_{c}_Nm_per_rad": "nonneg" for c in "xyz"},
                 **{f"d_{c}_Nms_per_rad": "nonneg" for c in "xyz"}},
    "ligaments": {"ligament": "str", "group": "str", "joint": "str", "body1": "str", "x1_m": "float",
                  "y1_m": "float", "z1_m": "float", "body2": "str", "x2_m": "float", "y2_m": "float",
                  "z2_m": "float", "rest_length_mm": "pos", "area_mm2": "pos", "toe_strain": "pos",
                  "E_toe_MPa": "pos", "E_lin_MPa": "pos", "m_rate": "nonneg"},
}


def read_xml(path: str | Path, what: str):
    """Parse an XML file; FileNotFoundError / ValueError (one line) when missing or malformed."""
    import xml.etree.ElementTree as ET

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ValueError(f"{path}: not a well-formed {what} (XML) file: {e}") from None


def read_table(path: str | Path, schema: dict[str, str] | str) -> pd.DataFrame:
    """Read a CSV table and check it against ``schema`` (a dict, or a key of ``SCHEMAS``).

    Raises:
        FileNotFoundError: no such file.
        ValueError: unreadable file, a missing column, a non-numeric or out-of-range value.
    """
    path = Path(path)
    if isinstance(schema, str):
        schema = SCHEMAS[schema]
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        df = pd.read_csv(path, comment="#", dtype=str, keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a readable CSV table ({str(e).splitlines()[0]})") from None
    missing = [c for c in schema if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(missing)}")
    if len(df) == 0:
        raise ValueError(f"{path}: the table has no rows")
    out = df.copy()
    for col, kind in schema.items():
        if kind == "str":
            empty = df[col].str.strip() == ""
            if empty.any():
                raise ValueError(f"{path} row {int(np.argmax(empty.values)) + 1}: column {col!r} is empty")
            out[col] = df[col].str.strip()
            continue
        if kind == "bool":
            out[col] = df[col].str.strip().str.lower().map({"true": True, "false": False})
            bad = out[col].isna()
            if bad.any():
                i = int(np.argmax(bad.values))
                raise ValueError(f"{path} row {i + 1}: column {col!r} is not true/false: {df[col].iloc[i]!r}")
            continue
        vals = pd.to_numeric(df[col].str.strip(), errors="coerce")
        bad = vals.isna() | ~np.isfinite(vals.astype(float))
        if bad.any():
            i = int(np.argmax(bad.values))
            raise ValueError(f"{path} row {i + 1}: column {col!r} is not a finite number: {df[col].iloc[i]!r}")
        if kind == "int":
            if not np.all(vals == np.round(vals)):
                i = int(np.argmax((vals != np.round(vals)).values))
                raise ValueError(f"{path} row {i + 1}: column {col!r} is not an integer: {df[col].iloc[i]!r}")
            vals = vals.astype(int)
        elif kind == "pos" and (vals <= 0).any():
            i = int(np.argmax((vals <= 0).values))
            raise ValueError(f"{path} row {i + 1}: column {col!r} must be positive, got {df[col].iloc[i]}")
        elif kind == "nonneg" and (vals < 0).any():
            i = int(np.argmax((vals < 0).values))
            raise ValueError(f"{path} row {i + 1}: column {col!r} must not be negative, got {df[col].iloc[i]}")
        out[col] = vals.astype(float) if kind != "int" else vals
    return out


def load_params(params_dir: str | Path | None = None, bodies: str = "bodies") -> dict[str, pd.DataFrame]:
    """Read and check every table of a params directory (the packaged ``neckjax/data/params/`` by default)."""
    d = Path(params_dir) if params_dir is not None else PARAMS_DIR
    names = ["joints", "coordinates", "muscles", "muscle_path_points", "bushings", "ligaments"]
    tables = {n: read_table(d / f"{n}.csv", n) for n in names}
    tables["bodies"] = read_table(d / f"{bodies}.csv", "bodies")
    return tables


def read_poses(path: str | Path, coordinates: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Read POSES.csv: one row per pose, columns named by coordinate (rad) and optionally
    ``<coordinate>_speed`` (rad/s); missing ones are 0.

    Returns:
        ``(q, u)``, each of shape ``(n_poses, n_coordinates)``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a readable CSV table ({str(e).splitlines()[0]})") from None
    known = set(coordinates) | {f"{c}_speed" for c in coordinates}
    unknown = [c for c in df.columns if c not in known]
    if unknown:
        raise ValueError(f"{path}: unknown coordinate column(s) {', '.join(map(repr, unknown))}; "
                         f"known coordinates: {', '.join(coordinates)}")
    if len(df) == 0:
        raise ValueError(f"{path}: no poses (the table has no rows)")
    q = np.zeros((len(df), len(coordinates)))
    u = np.zeros_like(q)
    for j, c in enumerate(coordinates):
        for col, arr in ((c, q), (f"{c}_speed", u)):
            if col in df.columns:
                vals = pd.to_numeric(df[col].str.strip(), errors="coerce").astype(float)
                bad = vals.isna() | ~np.isfinite(vals)
                if bad.any():
                    i = int(np.argmax(bad.values))
                    raise ValueError(f"{path} row {i + 1}: column {col!r} is not a finite number: "
                                     f"{df[col].iloc[i]!r}")
                arr[:, j] = vals.values
    return q, u


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_csv_atomic(df: pd.DataFrame, path: str | Path, **kw) -> None:
    """Write a CSV so that ``path`` holds either the old content or the whole new table."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        df.to_csv(tmp, index=False, float_format=kw.pop("float_format", "%.17g"), **kw)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_bytes_atomic(data: bytes, path: str | Path) -> None:
    """Write a file so that ``path`` holds either the old content or the whole new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(text: str, path: str | Path) -> None:
    write_bytes_atomic(text.encode(), path)


# --- scenarios ----------------------------------------------------------------------------------

SCENARIO_KEYS = {"name", "model", "activation", "initial", "load", "scale", "t_end", "output_dt", "locked",
                 "solver", "torso"}
MODEL_KEYS = {"muscles", "ligaments", "bushings", "gravity", "fiber_damping", "log_base", "smooth_ligaments",
              "ligament_rate", "torso"}
LOAD_KEYS = {"body", "point", "frame", "t", "force"}


def read_scenarios(path: str | Path) -> tuple[list[dict], bool]:
    """Read SCENARIO.json: one scenario object or a list of them. Returns ``(scenarios, is_list)``."""
    import json

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    items = data if isinstance(data, list) else [data]
    if not items or not all(isinstance(x, dict) for x in items):
        raise ValueError(f"{path}: a scenario is a JSON object (or a non-empty list of objects)")
    return items, isinstance(data, list)


def _number(x, what):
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
            v = _number(solver[k], f"{where}: solver.{k}")
            if v <= 0:
                raise ValueError(f"{where}: solver.{k} must be positive")
            out[k] = v
    if "pcoeff" in solver:
        v = _number(solver["pcoeff"], f"{where}: solver.pcoeff")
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
        ``(scenario, options, scale)``: a :class:`neckjax.simulate.Scenario`, its static
        :class:`neckjax.simulate.Options` and the ``scale`` dict (apply with ``scale_model``).
    """
    import math

    import jax.numpy as jnp

    from .model import scale_mask
    from .simulate import Options, Scenario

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
    fiber_damping = _number(m.get("fiber_damping", 0.0), f"{where}: model.fiber_damping")
    if fiber_damping < 0:
        raise ValueError(f"{where}: model.fiber_damping must not be negative")

    # activation: "default", then group names, then muscle names (most specific wins)
    act = spec.get("activation", {})
    if not isinstance(act, dict):
        raise ValueError(f"{where}: activation must be an object {{name: value}}")
    # default: the .osim's minimum_activation (0.01)
    a = np.full(len(t.muscle_names), _number(act.get("default", 0.01), f"{where}: activation.default"))
    for key in sorted(act, key=lambda k: (k != "default", k in t.muscle_names)):
        if key == "default":
            continue
        v = _number(act[key], f"{where}: activation.{key}")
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
    from .torso import TORSO_COORDINATES

    q0 = np.zeros(t.n_dof)
    u0 = np.zeros(t.n_dof)
    x0, v0 = np.zeros(6), np.zeros(6)
    init = spec.get("initial", {})
    if not isinstance(init, dict):
        raise ValueError(f"{where}: initial must be an object {{coordinate: value}}")
    for key, v in init.items():
        base, speed = (key[:-6], True) if key.endswith("_speed") else (key, False)
        if torso_mode == "free" and base in TORSO_COORDINATES:
            (v0 if speed else x0)[TORSO_COORDINATES.index(base)] = _number(v, f"{where}: initial.{key}")
            continue
        if base not in t.coordinate_names:
            extra = f" (torso coordinates {', '.join(TORSO_COORDINATES)} need model.torso \"free\")" \
                if base in TORSO_COORDINATES else ""
            raise ValueError(f"{where}: initial: unknown coordinate {key!r}{extra}")
        (u0 if speed else q0)[t.coordinate_names.index(base)] = _number(v, f"{where}: initial.{key}")
    free = np.ones(t.n_dof)
    locked = spec.get("locked", [])
    if not isinstance(locked, list):
        raise ValueError(f"{where}: locked must be a list of coordinate names")
    for c in locked:
        if c not in t.coordinate_names:
            raise ValueError(f"{where}: locked: unknown coordinate {c!r}")
        free[t.coordinate_names.index(c)] = 0.0

    t_end = _number(spec.get("t_end", 0.3), f"{where}: t_end")
    if t_end <= 0:
        raise ValueError(f"{where}: t_end must be positive, got {t_end}")
    dt = _number(spec.get("output_dt", 0.001), f"{where}: output_dt")
    if dt <= 0 or dt > t_end:
        raise ValueError(f"{where}: output_dt must be in (0, t_end], got {dt}")
    n_out = int(round(t_end / dt))
    if abs(n_out * dt - t_end) > 1e-9 * t_end:
        raise ValueError(f"{where}: t_end must be a whole multiple of output_dt")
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
        p = np.array([_number(x, f"{where}: load.point") for x in point])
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
        if _number(v, f"{where}: scale.{key}") <= 0:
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
        from .torso import build_torso_motion

        torso = build_torso_motion(spec["torso"], where, dtype=dtype)
    f = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
    if torso_mode == "free":
        from .torso import free_initial_state

        if abs(x0[4]) >= np.pi / 2:
            raise ValueError(f"{where}: initial.gndroll must lie within (-90, 90) deg")
        torso_state0 = f(free_initial_state(f(x0), f(v0)))
    scenario = Scenario(q0=f(q0), u0=f(u0), activation=f(a), fiber_damping=f(fiber_damping), load_t=f(lt),
                        load_force=f(lf), load_point=f(p), free=f(free), ts=f(ts), torso=torso,
                        torso_state0=torso_state0)
    return scenario, options, {k: float(v) for k, v in scale.items()}
