"""Fitting targets: file formats, readers (validated) and losses (pure JAX functions of a model).

Four kinds (README, "Fitting"):

- ``material``: ligament force-displacement curves, fitted as the element force law (eq. 2-3,
  quasi-static) with the element's own rest length and area. A directory laid out like the
  Mattucci et al. 2012 specimens (``<GROUP>/no-failure/<donor>[_<side>]_<level>.csv``, two
  columns without header: displacement mm, force N), one tidy CSV with columns
  ``specimen, element, displacement_mm, force_N``, or a table of Mattucci & Cronin 2015
  characteristic-curve parameters (``params/mattucci_cronin_2015.csv``: ``ligament, C3, C4, m,
  d_toe_mm, F_D_N, C5_N_per_mm, d_lin_mm``), each curve sampled over its toe and linear regions
  and compared with that group's element at every lower joint (T1C7 ... C3C2).
- ``rate``: a table of loading rate vs relative force, columns ``rate_mm_s, reference_rate_mm_s,
  ratio`` (optional ``elements``: a joint, a ligament group or one element; default all), fitted as the rate factor
  of eq. 4, f_V(v) / f_V(v_ref), each row against every selected element's m_rate.
- ``fsu``: functional spinal units (Supplementary C): columns ``unit, coordinate, rotation_deg,
  moment_Nm``; a unit is a joint (``C5C4``) or ``C2C0`` (C2 to the skull), with only its
  ligaments (ligamentum nuchae removed), rotated quasi-statically about one coordinate; the
  moment is eq. 10's, sum of tension x dl/dtheta.
- ``kinematics``: a CSV with ``time`` (s) and coordinate columns (rad), like ``trajectory.csv``,
  for a scenario; fitted through full simulations.
- ``nbdl``: volunteers' sled tests in the NBDL files' format (``validate nbdl``), each run driven
  by its own T1 channels and fitted on head channels (default ``head_y_rot_deg``), all runs in
  one batch.

Every loss is dimensionless (residuals relative to the data's scale) so that keys of different
units share one optimizer.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from ..forces.ligament import QUASI_STATIC_RATE, force_length, force_velocity
from ..model.build import Model

TARGET_KINDS = ("material", "rate", "fsu", "kinematics", "nbdl")
LIGAMENT_KEYS = ("E_toe", "E_lin", "toe_strain", "rest_length", "area", "m_rate")
# keys each kind can move (others have no effect on its loss)
KIND_KEYS = {"material": ("E_toe", "E_lin", "toe_strain", "rest_length", "area"),
             "rate": ("m_rate",),
             "fsu": ("E_toe", "E_lin", "toe_strain", "rest_length", "area"),
             "kinematics": None,  # any key
             "nbdl": None}
MATTUCCI_GROUPS = ("ALL", "PLL", "LF", "CL", "ISL")
FSU_MOMENT_FLOOR = 0.1  # N m: residual scale for near-zero target moments


def ligament_joint(name: str) -> str:
    """Joint of a ligament element from its name ``<group>_<joint>[_<side>]``."""
    return name.split("_")[1]


def _finite_numeric(df: pd.DataFrame, cols, path):
    from ..params.tables import plain
    for c in cols:
        v = pd.to_numeric(df[c], errors="coerce")
        bad = np.where(~np.isfinite(v.to_numpy(float)))[0]
        if len(bad):
            raise ValueError(f"{path}: row {int(bad[0]) + 1}: column {c!r} is not a finite number "
                             f"({plain(df[c].iloc[bad[0]])})")
        df[c] = v.astype(float)
    return df


def _read_csv(path: Path, required, optional=()) -> pd.DataFrame:
    """A target table (:func:`neckjax.params.tables.read_csv_strings`: comments, ragged rows, unknown
    columns), numeric columns as numbers and empty cells as NaN; ``optional=None`` lets any
    further column through (its reader checks them)."""
    from ..params.tables import COMMON_OPTIONAL, read_csv_strings

    known = None if optional is None else [*required, *optional, *COMMON_OPTIONAL]
    df = read_csv_strings(Path(path), known=known)
    for c in df.columns:
        raw = df[c].str.strip()
        vals = pd.to_numeric(raw, errors="coerce")
        if vals.notna().sum() == (raw != "").sum():
            df[c] = vals.astype(float)
        else:
            df[c] = raw.where(raw != "", np.nan)
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; has {list(df.columns)}")
    if df.empty:
        raise ValueError(f"{path}: the table has no rows")
    return df


def file_note(path: Path) -> str:
    """The leading ``#`` comment lines of a target file (its own description, e.g. 'synthetic')."""
    if not path.is_file():
        return ""
    lines = []
    with open(path, errors="replace") as fh:
        for line in fh:
            if not line.startswith("#"):
                break
            lines.append(line[1:].strip())
    return " ".join(lines)


# --- material ------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class MaterialTarget:
    specimens: tuple[str, ...]
    elements: tuple[str, ...]  # the model element each specimen is compared with
    displacement: np.ndarray  # (n_specimens, n_max), m, padded
    force: np.ndarray  # (n_specimens, n_max), N, padded
    mask: np.ndarray  # (n_specimens, n_max), 1 where data
    source: str
    skipped: tuple[str, ...] = ()  # specimens spanning more than one level (no single element)


_LEVEL = re.compile(r"^(?P<donor>[^_]+)(?:_(?P<side>[AB]))?_(?P<level>C\d-(?:C\d|T1))(?:_\(x\))?$")


def _level_joint(level: str) -> str:
    """Mattucci level ``C2-C3`` (superior-inferior) -> neckjax joint ``C3C2`` (inferior-superior)."""
    up, low = level.split("-")
    return f"{low}{up}"


def _mattucci_element(group: str, level: str, side: str | None) -> str:
    joint = _level_joint(level)
    if group == "LF":
        return f"LF_{joint}_R"  # the two LF elements of a level share its table row
    if group == "CL":
        return f"CL_{joint}_{'L' if side == 'B' else 'R'}"
    return f"{group}_{joint}"


def _read_two_columns(f: Path) -> np.ndarray:
    """A curve file without header (:func:`neckjax.params.tables.read_csv_strings`): displacement mm, force N."""
    from ..params.tables import read_csv_strings

    try:
        df = read_csv_strings(f, header=False)
    except ValueError as e:
        if "no header line" in str(e):
            raise ValueError(f"{f}: empty curve") from None
        raise
    if df.shape[1] != 2:
        raise ValueError(f"{f}: expected two columns (displacement mm, force N), got {df.shape[1]}")
    try:
        a = df.apply(lambda c: c.str.strip()).to_numpy().astype(float)
    except ValueError as e:
        raise ValueError(f"{f}: not a two-column numeric CSV ({e})") from None
    if a.size == 0:
        raise ValueError(f"{f}: empty curve")
    return a


def read_material_target(path: str | Path, model: Model, include_excluded: bool = False) -> MaterialTarget:
    """Read force-displacement curves (a Mattucci-style directory or a tidy CSV); see module doc."""
    path = Path(path)
    names = model.topology.ligament_names
    curves = []  # (specimen, element, d_mm, F_N, where)
    skipped = []
    if path.is_dir():
        groups = [g for g in MATTUCCI_GROUPS if (path / g).is_dir()]
        if not groups and path.name in MATTUCCI_GROUPS:
            groups, path = [path.name], path.parent
        if not groups:
            raise ValueError(f"{path}: no ligament folders ({', '.join(MATTUCCI_GROUPS)}) in this directory")
        for g in groups:
            folder = path / g / "no-failure" if (path / g / "no-failure").is_dir() else path / g
            for f in sorted(folder.glob("*.csv")):
                m = _LEVEL.match(f.stem)
                if not m:
                    raise ValueError(f"{f}: file name is not <donor>[_<A|B>]_<level>.csv")
                if f.stem.endswith("(x)") and not include_excluded:
                    continue
                if not _single_level(m["level"]):
                    skipped.append(f"{g}/{f.stem}")
                    continue
                a = _read_two_columns(f)
                curves.append((f"{g}/{f.stem}", _mattucci_element(g, m["level"], m["side"]), a[:, 0], a[:, 1], f))
    elif "C3" in _columns(path):
        curves = _characteristic_curves(path, names)
    else:
        df = _read_csv(path, ("specimen", "element", "displacement_mm", "force_N"), ("label",))
        _finite_numeric(df, ("displacement_mm", "force_N"), path)
        for spec, d in df.groupby("specimen", sort=False):
            curves.append((str(spec), str(d["element"].iloc[0]), d["displacement_mm"].to_numpy(),
                           d["force_N"].to_numpy(), path))
    if not curves:
        raise ValueError(f"{path}: no curves found")
    for spec, el, d, F, where in curves:
        if el not in names:
            raise ValueError(f"{where}: specimen {spec!r}: no ligament element {el!r} in the model")
        if len(d) < 2:
            raise ValueError(f"{where}: specimen {spec!r}: empty curve (fewer than two points)")
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(F))):
            raise ValueError(f"{where}: specimen {spec!r}: NaN or infinite value in the curve")
        if np.max(np.abs(F)) <= 0:
            raise ValueError(f"{where}: specimen {spec!r}: the force is zero everywhere")
    n = max(len(c[2]) for c in curves)
    D, F, M = (np.zeros((len(curves), n)) for _ in range(3))
    for k, c in enumerate(curves):
        D[k, :len(c[2])] = c[2] * 1e-3
        F[k, :len(c[3])] = c[3]
        M[k, :len(c[2])] = 1.0
    return MaterialTarget(tuple(c[0] for c in curves), tuple(c[1] for c in curves), D, F, M, str(path),
                          tuple(skipped))


def _single_level(level: str) -> bool:
    """``C2-C3`` spans one joint; ``C3-C5`` two (its curve is no single element's)."""
    order = ["C1", "C2", "C3", "C4", "C5", "C6", "C7", "T1"]
    up, low = level.split("-")
    return order.index(low) - order.index(up) == 1


def _columns(path: Path) -> list[str]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file or directory")
    with open(path, errors="replace") as fh:
        for line in fh:
            if line.strip() and not line.startswith("#"):
                return [c.strip() for c in line.split(",")]
    return []


MC2015_COLUMNS = ("ligament", "C3", "C4", "m", "d_toe_mm", "F_D_N", "C5_N_per_mm", "d_lin_mm")
LOWER_JOINTS = ("T1C7", "C7C6", "C6C5", "C5C4", "C4C3", "C3C2")


def characteristic_curve(row, n: int = 60):
    """Mattucci & Cronin 2015 toe + linear curve: (d mm, F N) on [0, d_lin]."""
    d = np.linspace(0.0, row["d_lin_mm"], n)
    toe = row["C3"] * np.expm1(row["C4"] * d) * d ** row["m"]
    lin = row["F_D_N"] + row["C5_N_per_mm"] * (d - row["d_toe_mm"])
    return d, np.where(d <= row["d_toe_mm"], toe, lin)


def _characteristic_curves(path: Path, names):
    df = _read_csv(path, MC2015_COLUMNS, ("label",))
    _finite_numeric(df, MC2015_COLUMNS[1:], path)
    curves = []
    for i, row in df.iterrows():
        g = str(row["ligament"])
        if g not in MATTUCCI_GROUPS:
            raise ValueError(f"{path}: row {i + 1}: unknown ligament {g!r}; one of {', '.join(MATTUCCI_GROUPS)}")
        if row["d_lin_mm"] <= row["d_toe_mm"] or row["d_toe_mm"] <= 0:
            raise ValueError(f"{path}: row {i + 1}: needs 0 < d_toe_mm < d_lin_mm")
        d, F = characteristic_curve(row)
        for j in LOWER_JOINTS:
            curves.append((f"{g} (Mattucci & Cronin 2015) at {j}", _mattucci_element(g, f"{j[2:]}-{j[:2]}", None),
                           d, F, path))
    return curves


def material_forces(model: Model, target: MaterialTarget, smooth: bool = False):
    """Model force (N) of each specimen's element at the specimen's displacements."""
    idx = np.array([model.topology.ligament_names.index(e) for e in target.elements])
    L = model.ligaments
    col = lambda x: x[idx][:, None]  # noqa: E731
    l0 = col(L.rest_length)
    return force_length(l0 + jnp.asarray(target.displacement), l0, col(L.area), col(L.toe_strain), col(L.E_toe),
                        col(L.E_lin), smooth)


def material_loss(model: Model, target: MaterialTarget, smooth: bool = False):
    """Mean squared force residual, each specimen relative to its peak force."""
    peak = np.max(np.abs(target.force), axis=1, keepdims=True)
    r = (material_forces(model, target, smooth) - target.force) / peak
    w = target.mask / target.mask.sum(axis=1, keepdims=True) / len(target.specimens)
    return jnp.sum(w * r ** 2)


# --- rate ----------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class RateTarget:
    rate: np.ndarray  # (n_rows,), m/s
    reference: np.ndarray  # (n_rows,), m/s
    ratio: np.ndarray  # (n_rows,), 1
    elements: np.ndarray  # (n_rows, n_ligaments) 0/1: the elements each row applies to
    labels: tuple[str, ...]
    source: str


def read_rate_target(path: str | Path, model: Model, ratio_column: str = "ratio") -> RateTarget:
    """``ratio_column``: the column fitted (e.g. a quartile column); rows where it is empty are left out."""
    path = Path(path)
    df = _read_csv(path, ("rate_mm_s", "reference_rate_mm_s", ratio_column),
                   ("ratio", "ratio_q1", "ratio_q3", "elements", "label"))
    if ratio_column != "ratio":
        df = df[df[ratio_column].notna()].reset_index(drop=True).assign(ratio=lambda d: d[ratio_column])
        if df.empty:
            raise ValueError(f"{path}: column {ratio_column!r} has no values")
    _finite_numeric(df, ("rate_mm_s", "reference_rate_mm_s", "ratio"), path)
    names = np.array(model.topology.ligament_names)
    joints = np.array([ligament_joint(n) for n in names])
    groups = np.array(model.topology.ligament_groups)
    E = np.ones((len(df), len(names)))
    if "elements" in df.columns:
        for i, j in enumerate(df["elements"].fillna("").astype(str)):
            if not j:
                continue
            for pool in (joints, groups, names):
                if j in set(pool):
                    E[i] = pool == j
                    break
            else:
                raise ValueError(f"{path}: row {i + 1}: elements {j!r} is no joint, ligament group or element "
                                 "of the model")
    for i, r in df.iterrows():
        if r["rate_mm_s"] <= 0 or r["reference_rate_mm_s"] <= 0 or r["ratio"] <= 0:
            raise ValueError(f"{path}: row {i + 1}: rates and ratio must be positive")
    labels = tuple(str(x) for x in df.get("label", df["rate_mm_s"].astype(str) + "/" +
                                          df["reference_rate_mm_s"].astype(str) + " mm/s"))
    return RateTarget(df["rate_mm_s"].to_numpy() * 1e-3, df["reference_rate_mm_s"].to_numpy() * 1e-3,
                      df["ratio"].to_numpy(), E, labels, str(path))


def rate_ratios(model: Model, target: RateTarget, log_base: float, smooth: bool = False):
    """Model f_V(v) / f_V(v_ref), (n_rows, n_ligaments)."""
    m = model.ligaments.m_rate[None, :]
    fv = lambda v: force_velocity(jnp.asarray(v)[:, None], m, log_base, smooth)  # noqa: E731
    return fv(target.rate) / fv(target.reference)


def rate_loss(model: Model, target: RateTarget, log_base: float, smooth: bool = False):
    """Mean squared relative residual of the rate factor ratio over rows and their elements."""
    r = (rate_ratios(model, target, log_base, smooth) - target.ratio[:, None]) / target.ratio[:, None]
    w = target.elements / target.elements.sum(axis=1, keepdims=True) / len(target.ratio)
    return jnp.sum(w * r ** 2)


# --- functional spinal units ---------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class FSUTarget:
    units: tuple[str, ...]
    coordinate: np.ndarray  # (n_rows,) dof index
    rotation: np.ndarray  # (n_rows,) rad
    moment: np.ndarray  # (n_rows,) N m
    elements: np.ndarray  # (n_rows, n_ligaments) 0/1
    source: str


def fsu_elements(model: Model, unit: str) -> np.ndarray:
    """0/1 mask of a unit's ligaments: one joint's, or C2 to the skull; no ligamentum nuchae."""
    names = model.topology.ligament_names
    joints = [ligament_joint(n) for n in names]
    members = {"C2C1", "C1C0", "C2C0"} if unit == "C2C0" else {unit}
    return np.array([j in members and not n.startswith("LN_") for n, j in zip(names, joints)], float)


def read_fsu_target(path: str | Path, model: Model) -> FSUTarget:
    path = Path(path)
    df = _read_csv(path, ("unit", "coordinate", "rotation_deg", "moment_Nm"), ("label",))
    _finite_numeric(df, ("rotation_deg", "moment_Nm"), path)
    t = model.topology
    joint_of = {}  # coordinate -> the joint it rotates (name of the moving body's joint)
    for j, dofs in enumerate(t.axis_dof):
        for d in dofs:
            if d >= 0:
                joint_of[t.coordinate_names[d]] = j
    units = sorted({ligament_joint(n) for n in t.ligament_names} - {"C2C1", "C1C0"})
    E, cidx = [], []
    for i, r in df.iterrows():
        u, c = str(r["unit"]), str(r["coordinate"])
        if u not in units:
            raise ValueError(f"{path}: row {i + 1}: unknown unit {u!r}; units: {', '.join(units)}")
        if c not in t.coordinate_names:
            raise ValueError(f"{path}: row {i + 1}: unknown coordinate {c!r}")
        mask = fsu_elements(model, u)
        # the coordinate must move the unit: some of its elements span the coordinate's joint
        moved_body = joint_of[c] + 1
        spans = [mask[k] and moved_body in _chain(t, *t.ligament_bodies[k]) for k in range(len(mask))]
        if not any(spans):
            raise ValueError(f"{path}: row {i + 1}: coordinate {c!r} does not rotate unit {u!r}")
        E.append(mask)
        cidx.append(t.coordinate_names.index(c))
    return FSUTarget(tuple(df["unit"].astype(str)), np.array(cidx), np.deg2rad(df["rotation_deg"].to_numpy()),
                     df["moment_Nm"].to_numpy(), np.array(E), str(path))


def _chain(t, b1, b2):
    """Bodies strictly above the lower body up to the upper one (b1 inferior, b2 superior)."""
    out, b = set(), b2
    while b != b1 and b >= 0:
        out.add(b)
        b = t.parent[b]
    return out


def fsu_moments(model: Model, target: FSUTarget, smooth: bool = False):
    """Eq. 10 moment (N m) of each row's unit at its prescribed rotation: sum F dl/dtheta."""
    from ..kinematics.chain import ligament_lengths

    L = model.ligaments
    n = model.topology.n_dof
    dtype = L.area.dtype

    def one(c, rot, mask):
        e = jax.nn.one_hot(c, n, dtype=dtype)
        length, dl = jax.jvp(lambda th: ligament_lengths(model, e * th), (jnp.asarray(rot, dtype),),
                             (jnp.ones((), dtype),))
        F = force_length(length, L.rest_length, L.area, L.toe_strain, L.E_toe, L.E_lin, smooth)
        return jnp.sum(mask * F * dl)

    return jax.vmap(one)(jnp.asarray(target.coordinate), jnp.asarray(target.rotation), jnp.asarray(target.elements))


def fsu_loss(model: Model, target: FSUTarget, smooth: bool = False):
    scale = np.maximum(np.abs(target.moment), FSU_MOMENT_FLOOR)
    return jnp.mean(((fsu_moments(model, target, smooth) - target.moment) / scale) ** 2)


# --- kinematics ----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class KinematicsTarget:
    times: np.ndarray  # (n_runs, n_t), s
    values: np.ndarray  # (n_runs, n_t, n_cols), rad
    columns: np.ndarray  # (n_cols,) dof indices
    names: tuple[str, ...]  # column names
    runs: tuple[str, ...]
    source: str


def read_kinematics_table(path: Path, model: Model, t_end: float):
    """One measured trajectory: returns (times, values (n_t, n_cols), column names)."""
    df = _read_csv(path, ("time",), None)  # coordinate columns, checked below
    coords = model.topology.coordinate_names
    cols = [c for c in df.columns if c != "time" and not c.endswith("_speed")]
    unknown = [c for c in cols if c not in coords]
    if unknown:
        raise ValueError(f"{path}: column(s) {unknown} match no coordinate of the scenario's model")
    if not cols:
        raise ValueError(f"{path}: no coordinate columns besides 'time'")
    _finite_numeric(df, ["time", *cols], path)
    t = df["time"].to_numpy()
    if np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0)) + 1
        raise ValueError(f"{path}: row {i + 1}: times must increase")
    if t[0] < 0 or t[-1] > t_end + 1e-12:
        raise ValueError(f"{path}: times must lie within the scenario's [0, t_end = {t_end}] s")
    return t, df[cols].to_numpy(), tuple(cols)


def kinematics_loss_fn(target: KinematicsTarget, simulate_runs, offset: int = 1):
    """Mean squared error of simulated coordinates at the target's times over the data's mean square.

    ``simulate_runs(model) -> Trajectory`` (batched over the target's runs, output times
    ``[t0, *target.times]``, ``offset`` = 1, or the target's times when they start at t0,
    ``offset`` = 0). A failed run makes the loss +inf (the line search backs off).
    """
    # one scale for all columns (a per-column scale would blow up columns that are ~0, e.g. the
    # out-of-plane coordinates of a planar impact, whose values are rounding noise)
    scale = float(np.sqrt(np.mean(target.values ** 2))) or 1.0

    def loss(model):
        traj = simulate_runs(model)
        q = traj.q[:, offset:, :][:, :, target.columns]
        r = (q - target.values) / scale
        val = jnp.mean(r ** 2)
        return jnp.where(jnp.all(traj.result == 0), val, jnp.inf)

    return loss


# --- nbdl: head channels of volunteers' sled tests ------------------------------------------------

NBDL_FIT_CHANNELS = ("head_y_rot_deg", "head_x_disp_mm", "head_z_disp_mm")  # functions of the pose alone
NBDL_FIT_DT = 2e-3  # s: the data's 0.5 ms samples, every fourth


@dataclasses.dataclass(frozen=True)
class NBDLTarget:
    times: np.ndarray  # (n_t,) s from each run's start
    values: np.ndarray  # (n_runs, n_t, n_channels), the files' units
    channels: tuple[str, ...]
    runs: tuple[str, ...]  # file stems
    source: str


def nbdl_channels(model: Model, scenario, ts, q):
    """The pose channels of ``NBDL_FIT_CHANNELS`` (n_t, 3) of one run, in the NBDL files' units and
    conventions (as ``neckjax.study.validate.nbdl_head_table``)."""
    from ..analysis.head import skull_pose
    from ..dynamics.torso import angles, sled_translation
    from ..kinematics.chain import forward_kinematics

    s = model.topology.body_names.index("skull")
    R0 = forward_kinematics(model, jnp.zeros_like(q[0]))[0][s]

    def one(t, qk):
        R, c = skull_pose(model, scenario, t, qk)
        if scenario.torso is not None:
            c = c - sled_translation(scenario.torso, t)[0]
        return -jnp.degrees(angles(R @ R0.T)[0]), c

    rot, c = jax.vmap(one)(ts, q)
    d = (c - c[0]) * 1e3
    return jnp.stack([rot, d[:, 0], d[:, 1]], 1)


def nbdl_loss_fn(target: NBDLTarget, simulate_runs, channels_of):
    """Mean over runs, samples and channels of the squared error, each channel over its data's RMS.

    ``simulate_runs(model) -> Trajectory`` at ``target.times`` (batched over the runs);
    ``channels_of(model, trajectory) -> (n_runs, n_t, 3)`` the ``NBDL_FIT_CHANNELS``. A failed run
    makes the loss +inf.
    """
    pick = np.array([NBDL_FIT_CHANNELS.index(c) for c in target.channels])
    scale = np.sqrt(np.mean(target.values ** 2, axis=(0, 1)))
    scale = np.where(scale > 0, scale, 1.0)

    def loss(model):
        traj = simulate_runs(model)
        y = channels_of(model, traj)[:, :, pick]
        val = jnp.mean(((y - target.values) / scale) ** 2)
        return jnp.where(jnp.all(traj.result == 0), val, jnp.inf)

    return loss


def check_keys(kind: str, keys, model: Model, target=None) -> None:
    """Reject keys that cannot move the target's loss (one-line errors)."""
    from ..model.build import scale_mask

    allowed = KIND_KEYS[kind]
    for key in keys:
        _, mask = scale_mask(model, key)  # unknown keys raise here
        param = key.partition(":")[0]
        if allowed is not None and param not in allowed:
            raise ValueError(f"key {key!r} does not act on a {kind} target (it can fit {', '.join(allowed)})")
        if kind == "material" and target is not None:
            idx = [model.topology.ligament_names.index(e) for e in target.elements]
            if not mask[idx].any():
                raise ValueError(f"key {key!r} selects no element with data in {target.source}")
        if kind in ("rate", "fsu") and target is not None and not (target.elements @ mask).any():
            raise ValueError(f"key {key!r} selects no element the target's rows use")


__all__ = ["TARGET_KINDS", "QUASI_STATIC_RATE", "read_material_target", "material_loss", "material_forces",
           "read_rate_target", "rate_loss", "rate_ratios", "read_fsu_target", "fsu_loss", "fsu_moments",
           "KinematicsTarget", "read_kinematics_table", "kinematics_loss_fn", "NBDLTarget", "nbdl_channels",
           "nbdl_loss_fn", "NBDL_FIT_CHANNELS", "check_keys", "file_note"]
