"""Where neckjax's packaged data lies: every file it reads by default ships in ``neckjax/data/``.

The paths are plain ``pathlib.Path`` objects (neckjax is installed as files, never zipped), so
they can be given to any reader and to other programs (OpenSim). Nothing here reads a file.

``neckjax/data/``::

    params/                    the model's parameter tables (``import-osim`` of the .osim below,
                               Table S1, the placed ligaments; see params/README.md)
    cohorts/README.md          the cohort directory format
    cohorts/default/           the embedded SYNTHETIC cohort that ``study`` runs by default
    examples/<name>.json       example scenarios (``neckjax simulate --example <name>``)
    mortensen2018/             the source OpenSim model (Mortensen, Vasavada & Merryweather 2018,
                               MIT; LICENSE beside it) and its bone meshes (Geometry/*.vtp)
    ligaments-tables-S2-S3.csv Tables S2-S3 of Kuo et al. (ligament geometry and material)
"""

from __future__ import annotations

from pathlib import Path

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
PARAMS_DIR = DATA_DIR / "params"
TABLE_S1_CSV = PARAMS_DIR / "table_s1.csv"
COHORTS_DIR = DATA_DIR / "cohorts"
DEFAULT_COHORT_DIR = COHORTS_DIR / "default"
EXAMPLES_DIR = DATA_DIR / "examples"
MORTENSEN2018_DIR = DATA_DIR / "mortensen2018"
DEFAULT_OSIM = MORTENSEN2018_DIR / "HYOID_1.2_ScaledStrenght_UpdatedInertia.osim"
GEOMETRY_DIR = MORTENSEN2018_DIR / "Geometry"
LIGAMENT_TABLES_CSV = DATA_DIR / "ligaments-tables-S2-S3.csv"


def example_names() -> list[str]:
    """Names of the packaged example scenarios (``examples/<name>.json``), sorted."""
    return sorted(p.stem for p in EXAMPLES_DIR.glob("*.json"))


def example_path(name: str) -> Path:
    """The packaged example scenario ``name``; ``ValueError`` naming the known ones otherwise."""
    names = example_names()
    if name not in names:
        raise ValueError(f"no packaged example {name!r}; the examples are: {', '.join(names)}")
    return EXAMPLES_DIR / f"{name}.json"
