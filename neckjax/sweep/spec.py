"""Sweep specs: reading and checking SPEC.json, its scale points and its hash."""

from __future__ import annotations

import hashlib
import itertools
import json


def read_spec(path) -> dict:
    """Read and check a sweep spec (JSON object); ValueError naming the file on bad input."""
    from ..core.files import read_json

    spec = read_json(path)
    check_spec(spec, str(path))
    return spec


def check_spec(spec: dict, where: str = "sweep spec") -> None:
    """Check a sweep spec's structure, types and ranges (:class:`neckjax.sweep.schemas.SweepSpec`) and
    which fields go together; ValueError, one line, on bad input."""
    from ..core.schemas import validate
    from .schemas import SweepSpec

    if isinstance(spec, dict):  # which fields go together, before what they hold
        if ("scenarios" in spec) == ("cohort" in spec):
            raise ValueError(f"{where}: give either \"cohort\" (with optional subjects, conditions) or \"scenarios\"")
        if "scenarios" in spec:
            for k in ("subjects", "conditions", "strength_reference", "muscles", "t_end", "output_dt", "planar"):
                if k in spec:
                    raise ValueError(f"{where}: {k!r} belongs to cohort sweeps; scenarios carry their own")
    validate(SweepSpec, spec, where)


def scale_points(spec_scale, where: str = "sweep spec") -> list[dict]:
    """The scale points of ``spec["scale"]``: ``{"grid": {key: [values]}}`` (every combination, the
    last key varying fastest), ``{"list": [{key: factor}, ...]}``, or absent (one point, no scaling)."""
    from ..core.schemas import validate
    from .schemas import SCALE, ScaleGrid

    if spec_scale is None:
        return [{}]
    scale = validate(SCALE, spec_scale, where, "scale")
    if isinstance(scale, ScaleGrid):
        keys = list(scale.grid)
        points = [dict(zip(keys, combo)) for combo in itertools.product(*(scale.grid[k] for k in keys))]
    else:
        points = scale.points
    return [{k: float(v) for k, v in p.items()} for p in points]


def spec_hash(spec: dict) -> str:
    """The hash of a spec (its editor's ``"$schema"`` pointer left out)."""
    from ..core.schemas import SCHEMA_KEY

    spec = {k: v for k, v in spec.items() if k != SCHEMA_KEY}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]

