"""All file I/O of neckjax: the parameter tables (``neckjax/data/params/`` by default), pose tables, results.

Tables name their unit in the column (``_m``, ``_mm``, ``_mm2``, ``_MPa``, ``_kgm2``); this
module is the only place that converts them to SI. Every reader validates what it reads and
raises ``ValueError`` with the file, the row and the column at fault.
"""

from __future__ import annotations

import os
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


# informational columns a table may carry besides its schema's (any other column is refused)
OPTIONAL_COLUMNS = {
    "bodies": ("merged",),
    "coordinates": ("locked_in_osim", "clamped_in_osim"),
    "muscle_path_points": ("point_name", "osim_body"),
    "ligaments": ("side", "table_joint", "table_ligament", "length_fraction", "area_fraction", "landmark1",
                  "landmark2", "neutral_length_mm", "landmark_length_mm"),
}
COMMON_OPTIONAL = ("note",)  # free text, allowed in every table


def read_csv_strings(path: str | Path, known=None, what: str = "CSV table", header: bool = True) -> pd.DataFrame:
    """Read a CSV file as strings: the one reader of every table of neckjax.

    Lines whose first non-blank character is ``#`` are comments and blank lines are skipped
    (anywhere in the file); the first other line is the header (``header=False``: none, the
    columns are numbered from 0). Every row must have as many values as the header has names, and with ``known`` (the accepted column names) a column not
    among them is refused, naming the closest known one.

    Raises:
        FileNotFoundError: no such file.
        ValueError: unreadable, a ragged row, an empty or repeated column name, an unknown column.
    """
    import csv
    import difflib

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        text = path.read_text()
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a readable {what} ({e})") from None
    lines = [(no, ln) for no, ln in enumerate(text.splitlines(), 1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ValueError(f"{path}: not a readable {what} (no header line)")
    try:
        rows = list(csv.reader([ln for _, ln in lines], strict=True))
    except csv.Error as e:
        raise ValueError(f"{path}: not a readable {what} ({e})") from None
    if not header:
        rows.insert(0, [str(i) for i in range(len(rows[0]))])
        lines.insert(0, (0, ""))
    header = [h.strip() for h in rows[0]]
    for c in header:
        if not c:
            raise ValueError(f"{path} line {lines[0][0]}: an empty column name in the header")
    dup = [c for i, c in enumerate(header) if c in header[:i]]
    if dup:
        raise ValueError(f"{path}: column {dup[0]!r} appears twice in the header")
    for (no, _), r in zip(lines[1:], rows[1:]):
        if len(r) != len(header):
            raise ValueError(f"{path} line {no}: {len(r)} value(s) for {len(header)} column(s) (a ragged row)")
    if known is not None:
        known = list(known)
        for c in header:
            if c not in known:
                close = difflib.get_close_matches(c, known, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else f"; columns: {', '.join(known)}"
                raise ValueError(f"{path}: unknown column {c!r}{hint}")
    return pd.DataFrame(rows[1:], columns=header, dtype=str)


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


def read_table(path: str | Path, schema: dict[str, str] | str, optional=()) -> pd.DataFrame:
    """Read a CSV table (:func:`read_csv_strings`) and check it against ``schema`` (a dict, or a
    key of ``SCHEMAS``); ``optional``: further columns it may have (kept as strings), besides
    :data:`OPTIONAL_COLUMNS` of a named schema and :data:`COMMON_OPTIONAL`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: unreadable file, a ragged row, a missing or unknown column, a non-numeric or
            out-of-range value.
    """
    path = Path(path)
    if isinstance(schema, str):
        optional = (*OPTIONAL_COLUMNS.get(schema, ()), *optional)
        schema = SCHEMAS[schema]
    df = read_csv_strings(path, known=[*schema, *optional, *COMMON_OPTIONAL])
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
    import difflib

    path = Path(path)
    df = read_csv_strings(path)
    known = [*coordinates, *(f"{c}_speed" for c in coordinates)]
    unknown = [c for c in df.columns if c not in known]
    if unknown:
        close = difflib.get_close_matches(unknown[0], known, n=1)
        raise ValueError(f"{path}: unknown coordinate column(s) {', '.join(map(repr, unknown))}"
                         + (f" (did you mean {close[0]!r}?)" if close else "")
                         + f"; known coordinates: {', '.join(coordinates)}")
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


# --- scenarios ----------------------------------------------------------------------------------


# --- names, ranges and memory of runs -------------------------------------------------------------

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
RESERVED_NAMES = ("runs.csv",)  # the simulate command's summary file, next to the runs' folders


def scenario_names(specs: list[dict], where: str = "scenario", prefix: str = "run") -> list[str]:
    """The names of a list of scenarios (``<prefix>000``, ... where absent), checked: each matches
    :data:`NAME_PATTERN` (a letter or digit, then up to 63 letters, digits, ``_``, ``.`` or ``-``;
    names become folder names), is none of :data:`RESERVED_NAMES` and appears once."""
    from typing import Annotated

    from pydantic import StringConstraints, TypeAdapter, ValidationError

    adapter = TypeAdapter(Annotated[str, StringConstraints(pattern=NAME_PATTERN)])
    names = []
    for i, spec in enumerate(specs):
        w = f"{where}[{i}]" if len(specs) > 1 else where
        name = spec.get("name", f"{prefix}{i:03d}")
        try:
            adapter.validate_python(name, strict=True)
        except ValidationError:
            raise ValueError(f"{w}: name must be a string of letters, digits, '_', '.' and '-' (starting with a "
                             f"letter or digit, at most 64 characters), got {plain(name)}") from None
        if name.lower() in RESERVED_NAMES:
            raise ValueError(f"{w}: name {name!r} is reserved (an output file of its own)")
        if name in names:
            raise ValueError(f"{w}: name {name!r} is used twice; scenario names must be unique")
        names.append(name)
    return names


def plain(x) -> str:
    """A value for a message: plain numbers (no ``np.float64(...)``), strings quoted."""
    if isinstance(x, (np.generic,)):
        x = x.item()
    if isinstance(x, float):
        return f"{x:g}"
    return repr(x)


UNBOUNDED = 1e3  # rad: an .osim range this wide is OpenSim's placeholder (99999.9), no range


def coordinate_ranges(params_dir, names) -> np.ndarray:
    """(len(names), 2): range_min, range_max (rad) of each coordinate, from the .osim's coordinates
    (the params' coordinates.csv). A vertebral coordinate the .osim leaves unbounded but couples
    to a head coordinate (couplers.csv) gets the coupler's image of that coordinate's range: its
    share of the head's whole range of motion. Otherwise unbounded: (-inf, inf)."""
    d = Path(params_dir) if params_dir is not None else PARAMS_DIR
    df = read_table(d / "coordinates.csv", "coordinates")
    table = {c: (lo, hi) for c, lo, hi in zip(df["coordinate"], df["range_min"], df["range_max"])}
    if (d / "couplers.csv").is_file():
        cp = read_table(d / "couplers.csv", {"constraint": "str", "independent": "str", "dependent": "str",
                                             "function": "str", "x": "float", "y": "float"})
        for dep, g in cp.groupby("dependent", sort=False):
            ind = g["independent"].iloc[0]
            lo, hi = table.get(dep, (-np.inf, np.inf))
            if dep in table and max(-lo, hi) < UNBOUNDED or ind not in table or len(g) < 2:
                continue
            x, y = g["x"].to_numpy(float), g["y"].to_numpy(float)
            order = np.argsort(x)
            ends = np.interp(np.array(table[ind]), x[order], y[order], left=np.nan, right=np.nan)
            if len(g) == 2:  # a straight line: extrapolated exactly
                slope = (y[order][1] - y[order][0]) / (x[order][1] - x[order][0])
                ends = y[order][0] + slope * (np.array(table[ind]) - x[order][0])
            if np.all(np.isfinite(ends)):
                table[dep] = (float(ends.min()), float(ends.max()))
    out = np.array([table.get(n, (-np.inf, np.inf)) for n in names], dtype=float)
    out[np.abs(out) >= UNBOUNDED] = np.copysign(np.inf, out[np.abs(out) >= UNBOUNDED])
    return out


def range_warning(q, names, ranges) -> str:
    """'' when every coordinate of the run ``q`` (n_t, n_dof) stays within ``ranges`` (the .osim's
    coordinate ranges), else which ones leave it and how far (rad)."""
    if ranges is None:
        return ""
    lo, hi = ranges[:, 0], ranges[:, 1]
    qmin, qmax = q.min(axis=0), q.max(axis=0)
    bad = [k for k in range(len(names)) if qmin[k] < lo[k] or qmax[k] > hi[k]]
    if not bad:
        return ""
    k = max(bad, key=lambda k: max(lo[k] - qmin[k], qmax[k] - hi[k]))
    v = float(qmin[k] if lo[k] - qmin[k] > qmax[k] - hi[k] else qmax[k])
    return (f"{len(bad)} coordinate(s) leave the model's range ({', '.join(names[b] for b in bad[:4])}"
            f"{', ...' if len(bad) > 4 else ''}); {names[k]} reaches {v:.4g} rad outside "
            f"[{float(lo[k]):.4g}, {float(hi[k]):.4g}]")


MEMORY_FRACTION = 0.5  # of the physical memory: the default limit of one command's runs


def memory_limit_bytes() -> tuple[int, str]:
    """(bytes a command's runs may take, where the number comes from): ``$NECKJAX_MEMORY_LIMIT``
    (bytes, or with a K/M/G/T suffix), else :data:`MEMORY_FRACTION` of the physical memory."""
    env = os.environ.get("NECKJAX_MEMORY_LIMIT", "").strip()
    if env:
        mult = {"K": 2 ** 10, "M": 2 ** 20, "G": 2 ** 30, "T": 2 ** 40}
        num, unit = (env[:-1], env[-1].upper()) if env[-1].upper() in mult else (env, "")
        try:
            v = float(num) * mult.get(unit, 1)
        except ValueError:
            raise ValueError(f"NECKJAX_MEMORY_LIMIT must be a number of bytes (e.g. 8G), got {env!r}") from None
        if not v > 0:
            raise ValueError(f"NECKJAX_MEMORY_LIMIT must be positive, got {env!r}")
        return int(v), "NECKJAX_MEMORY_LIMIT"
    try:
        phys = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        phys = 2 ** 33
    return int(MEMORY_FRACTION * phys), f"{MEMORY_FRACTION:g} of the physical memory"


def run_bytes(topology, options_or_muscles, n_samples: int, lanes: int = 1, itemsize: int = 8) -> int:
    """Memory estimate (bytes) of integrating ``lanes`` runs of ``n_samples`` output times: the saved
    states (times, q, u, fibre lengths) three times over (device buffer, host copy, output table),
    plus the solver's workspace (stages, error estimate and Jacobian of an implicit method)."""
    muscles = getattr(options_or_muscles, "muscles", options_or_muscles)
    n_fiber = len(topology.muscle_names) if muscles == "compliant" else 0
    n_state = 2 * topology.n_dof + n_fiber
    outputs = n_samples * (1 + n_state) * lanes * itemsize
    workspace = (12 * n_state + n_state * n_state) * lanes * itemsize
    return int(3 * outputs + workspace)


def _fmt_bytes(b: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if b < 1024 or unit == "TiB":
            return f"{b:.3g} {unit}"
        b /= 1024
    return f"{b:.3g} TiB"


def check_memory(estimate: int, what: str) -> None:
    """Refuse (ValueError, one line) work whose memory ``estimate`` exceeds :func:`memory_limit_bytes`."""
    limit, src = memory_limit_bytes()
    if estimate > limit:
        raise ValueError(f"{what}: needs about {_fmt_bytes(estimate)} of memory, more than the limit of "
                         f"{_fmt_bytes(limit)} ({src}); shorten t_end, raise output_dt or run fewer at once "
                         "(NECKJAX_MEMORY_LIMIT sets the limit)")


def sha256_path(path: str | Path) -> str:
    """SHA-256 of a file, or of every file under a directory (names and contents), or "missing"."""
    import hashlib

    path = Path(path)
    if path.is_file():
        return hashlib.sha256(path.read_bytes()).hexdigest()
    if path.is_dir():
        h = hashlib.sha256()
        for f in sorted(path.rglob("*")):
            if f.is_file():
                h.update(str(f.relative_to(path)).encode())
                h.update(f.read_bytes())
        return h.hexdigest()
    return "missing"
