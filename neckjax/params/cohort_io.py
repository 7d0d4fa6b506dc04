"""Cohort data: the directory format, its validating reader, and the embedded default cohort.

A cohort is a directory (the format is documented in ``neckjax/data/cohorts/README.md``)::

    cohort.json                          {"name", "synthetic", "description", "sources"}
    subjects.csv                         subject, sex, mass_kg, neck_length_m,
                                         strength_flexion_N, strength_lateral_N[, dominant_side]
    forces/<subject>_<condition>.csv     time_s, force_N          (every subject x condition)
    kinematics/<subject>_<condition>.csv time_s, angular_velocity_rad_s,
                                         angular_acceleration_rad_s2, linear_acceleration_m_s2
                                         (optional)

``read_cohort`` checks everything before anything is simulated and raises ``ValueError`` naming
the file and, where a value is at fault, the 1-based data row (comment lines starting with ``#``
and the header do not count).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .resources import COHORTS_DIR, DEFAULT_COHORT_DIR  # noqa: F401  (the packaged cohorts)
from .tables import read_table

# direction x muscle state: the paper's four experimental conditions
CONDITIONS = ("extension_relaxed", "extension_cocontracted", "lateral_relaxed", "lateral_cocontracted")
SEXES = ("F", "M")
SIDES = ("L", "R")

SUBJECT_SCHEMA = {"subject": "str", "sex": "str", "mass_kg": "pos", "neck_length_m": "pos",
                  "strength_flexion_N": "pos", "strength_lateral_N": "pos"}
# further columns subjects.csv may have (informational, but dominant_side), any other is refused
SUBJECT_OPTIONAL = ("dominant_side", "stature_m", "strength_flexion_Nm", "strength_lateral_Nm")
FORCE_SCHEMA = {"time_s": "float", "force_N": "nonneg"}
KINEMATICS_SCHEMA = {"time_s": "float", "angular_velocity_rad_s": "float",
                     "angular_acceleration_rad_s2": "float", "linear_acceleration_m_s2": "float"}
METADATA_KEYS = {"name": str, "synthetic": bool, "description": str, "sources": list}


def default_cohort_dir() -> Path:
    """The embedded cohort, packaged as ``neckjax/data/cohorts/default`` (synthetic; see its README)."""
    return DEFAULT_COHORT_DIR


@dataclass(frozen=True)
class Cohort:
    """A validated cohort.

    Attributes:
        subjects: one row per subject, columns of ``SUBJECT_SCHEMA`` in SI (kg, m, N) plus
            ``dominant_side`` ("L"/"R", default "R") and the informational columns of
            ``SUBJECT_OPTIONAL`` the file has.
        forces: ``(subject, condition) -> array (n_samples, 2)``: column 0 time (s, 0 at the
            rig's 50 N trigger), column 1 force magnitude (N, >= 0) through the head mass centre.
        kinematics: ``(subject, condition) -> array (n_samples, 4)``: time (s), planar angular
            velocity (rad/s), angular acceleration (rad/s^2), linear acceleration (m/s^2); only
            for the pairs that have a file.
        metadata: the parsed ``cohort.json``.
        path: the cohort directory.
    """

    subjects: pd.DataFrame
    forces: dict[tuple[str, str], np.ndarray]
    kinematics: dict[tuple[str, str], np.ndarray]
    metadata: dict
    path: Path = field(default=Path("."))

    @property
    def synthetic(self) -> bool:
        return bool(self.metadata["synthetic"])

    @property
    def subject_ids(self) -> tuple[str, ...]:
        return tuple(self.subjects["subject"])

    def force(self, subject: str, condition: str) -> tuple[np.ndarray, np.ndarray]:
        """``(t, F)`` of one subject and condition."""
        a = self.forces[(subject, condition)]
        return a[:, 0], a[:, 1]


def _read_metadata(path: Path) -> dict:
    if not path.is_file():
        raise ValueError(f"{path}: missing (a cohort needs cohort.json with keys "
                         f"{', '.join(METADATA_KEYS)})")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: must hold a JSON object")
    for key, kind in METADATA_KEYS.items():
        if key not in meta:
            raise ValueError(f"{path}: missing key {key!r}")
        if not isinstance(meta[key], kind):
            raise ValueError(f"{path}: {key!r} must be a JSON {kind.__name__}, got {meta[key]!r}")
    if not all(isinstance(s, str) for s in meta["sources"]):
        raise ValueError(f"{path}: 'sources' must be a list of strings")
    return meta


def _read_subjects(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise ValueError(f"{path}: missing (a cohort needs subjects.csv)")
    df = read_table(path, SUBJECT_SCHEMA, optional=SUBJECT_OPTIONAL)
    bad = ~df["sex"].isin(SEXES)
    if bad.any():
        i = int(np.argmax(bad.values))
        raise ValueError(f"{path} row {i + 1}: unknown sex {df['sex'].iloc[i]!r} (expected F or M)")
    dup = df["subject"].duplicated()
    if dup.any():
        i = int(np.argmax(dup.values))
        raise ValueError(f"{path} row {i + 1}: subject {df['subject'].iloc[i]!r} appears twice")
    if "dominant_side" in df.columns:
        side = df["dominant_side"].fillna("").astype(str).str.strip().replace("", "R")
        bad = ~side.isin(SIDES)
        if bad.any():
            i = int(np.argmax(bad.values))
            raise ValueError(f"{path} row {i + 1}: dominant_side must be L or R, got {side.iloc[i]!r}")
        df["dominant_side"] = side
    else:
        df["dominant_side"] = "R"
    for col in df.columns:  # extra, informational columns: numeric where every value is a number
        if col not in SUBJECT_SCHEMA and col != "dominant_side":
            vals = pd.to_numeric(df[col].astype(str).str.strip(), errors="coerce")
            if vals.notna().all():
                df[col] = vals.astype(float)
    return df.reset_index(drop=True)


def _split_name(path: Path) -> tuple[str, str] | None:
    """``<subject>_<condition>.csv`` -> (subject, condition); None if no known condition ends it."""
    stem = path.stem
    for c in CONDITIONS:
        if stem.endswith("_" + c) and len(stem) > len(c) + 1:
            return stem[: -len(c) - 1], c
    return None


def _list_series(folder: Path, subjects: dict[str, int], subjects_csv: Path, what: str) -> dict:
    """Map (subject, condition) -> file for every file in ``folder``; unknown names raise."""
    found = {}
    if not folder.exists():
        return found
    if not folder.is_dir():
        raise ValueError(f"{folder}: must be a directory of {what} files")
    for f in sorted(folder.iterdir()):
        if f.name.startswith("."):
            continue
        if f.suffix != ".csv" or not f.is_file():
            raise ValueError(f"{f}: unexpected entry in {folder.name}/ (only <subject>_<condition>.csv)")
        key = _split_name(f)
        if key is None:
            raise ValueError(f"{f}: unknown condition in file name; expected <subject>_<condition>.csv "
                             f"with condition one of {', '.join(CONDITIONS)}")
        if key[0] not in subjects:
            raise ValueError(f"{f}: {what} file for unknown subject {key[0]!r} (not in {subjects_csv})")
        found[key] = f
    return found


def _read_series(path: Path, schema: dict[str, str]) -> np.ndarray:
    df = read_table(path, schema)
    cols = list(schema)
    a = df[cols].to_numpy(dtype=float)
    if len(a) < 2:
        raise ValueError(f"{path}: needs at least two samples, got {len(a)}")
    dt = np.diff(a[:, 0])
    if np.any(dt <= 0):
        j = int(np.argmax(dt <= 0))
        kind = "repeated" if dt[j] == 0 else "not increasing"
        raise ValueError(f"{path} row {j + 2}: time_s {kind} ({float(a[j + 1, 0]):g} after {float(a[j, 0]):g}); "
                         f"times must be sorted and strictly increasing")
    return a


def read_cohort(path: str | Path) -> Cohort:
    """Read and validate a cohort directory (format: ``neckjax/data/cohorts/README.md``).

    Everything is checked before anything is returned: cohort.json keys and types; subjects.csv
    columns, finite positive mass/length/strengths, sex F/M, unique ids, dominant side L/R;
    exactly one force file per subject and condition (no unknown subject or condition); force and
    kinematics files with their columns, finite numbers, strictly increasing times, force >= 0,
    samples before and after the trigger (time 0).

    Raises:
        ValueError: naming the file and, for a bad value, its 1-based data row.
    """
    root = Path(path)
    if not root.is_dir():
        raise ValueError(f"{root}: not a cohort directory")
    meta = _read_metadata(root / "cohort.json")
    subjects_csv = root / "subjects.csv"
    subjects = _read_subjects(subjects_csv)
    rows = {s: i + 1 for i, s in enumerate(subjects["subject"])}

    force_files = _list_series(root / "forces", rows, subjects_csv, "force")
    for s, r in rows.items():
        for c in CONDITIONS:
            if (s, c) not in force_files:
                raise ValueError(f"{root / 'forces' / f'{s}_{c}.csv'}: missing force file for subject "
                                 f"{s!r} ({subjects_csv} row {r}), condition {c!r}; every subject needs "
                                 f"all of {', '.join(CONDITIONS)}")
    kin_files = _list_series(root / "kinematics", rows, subjects_csv, "kinematics")

    forces = {}
    for key, f in force_files.items():
        a = _read_series(f, FORCE_SCHEMA)
        if not (a[0, 0] < 0.0 < a[-1, 0]):
            raise ValueError(f"{f}: time_s must start before 0 (pre-trigger samples) and end after 0 "
                             f"(time 0 is the 50 N trigger), got {float(a[0, 0]):g} .. {float(a[-1, 0]):g}")
        forces[key] = a
    kinematics = {key: _read_series(f, KINEMATICS_SCHEMA) for key, f in kin_files.items()}
    return Cohort(subjects=subjects, forces=forces, kinematics=kinematics, metadata=meta, path=root)
