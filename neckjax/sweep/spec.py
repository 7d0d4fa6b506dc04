"""Sweep specs: reading and checking SPEC.json, its scale points and its hash."""

from __future__ import annotations

import hashlib
import itertools
import json
import math

SPEC_KEYS = {"scale", "cohort", "subjects", "conditions", "scenarios", "t_end", "output_dt", "muscles",
             "strength_reference", "solver", "chunk", "lanes", "precision", "impulses", "planar"}


def read_spec(path) -> dict:
    """Read and check a sweep spec (JSON object); ValueError naming the file on bad input."""
    from ..core.files import read_json

    spec = read_json(path)
    check_spec(spec, str(path))
    return spec


def check_spec(spec: dict, where: str = "sweep spec") -> None:
    if not isinstance(spec, dict):
        raise ValueError(f"{where}: a sweep spec is a JSON object")
    unknown = set(spec) - SPEC_KEYS
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {sorted(unknown)}; fields: {sorted(SPEC_KEYS)}")
    if ("scenarios" in spec) == ("cohort" in spec):
        raise ValueError(f"{where}: give either \"cohort\" (with optional subjects, conditions) or \"scenarios\"")
    if "scenarios" in spec:
        for k in ("subjects", "conditions", "strength_reference", "muscles", "t_end", "output_dt", "planar"):
            if k in spec:
                raise ValueError(f"{where}: {k!r} belongs to cohort sweeps; scenarios carry their own")
        sc = spec["scenarios"]
        if not isinstance(sc, list) or not sc or not all(isinstance(s, dict) for s in sc):
            raise ValueError(f"{where}: scenarios must be a non-empty list of scenario objects")
    prec = spec.get("precision", "float64")
    if prec not in ("float64", "float32"):
        raise ValueError(f"{where}: precision must be \"float64\" or \"float32\", got {prec!r}")
    chunk = spec.get("chunk", "auto")
    if chunk != "auto" and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise ValueError(f"{where}: chunk must be a positive integer or \"auto\", got {chunk!r}")
    lanes = spec.get("lanes", "auto")
    if lanes != "auto" and (isinstance(lanes, bool) or not isinstance(lanes, int) or lanes < 1):
        raise ValueError(f"{where}: lanes must be a positive integer or \"auto\", got {lanes!r}")
    if not isinstance(spec.get("impulses", True), bool):
        raise ValueError(f"{where}: impulses must be true or false")
    if not isinstance(spec.get("planar", True), bool):
        raise ValueError(f"{where}: planar must be true or false")


def scale_points(spec_scale, where: str = "sweep spec") -> list[dict]:
    """The scale points of ``spec["scale"]``: ``{"grid": {key: [values]}}`` (every combination, the
    last key varying fastest), ``{"list": [{key: factor}, ...]}``, or absent (one point, no scaling)."""
    if spec_scale is None:
        return [{}]
    if not isinstance(spec_scale, dict) or len(spec_scale) != 1 or next(iter(spec_scale)) not in ("grid", "list"):
        raise ValueError(f"{where}: scale must be {{\"grid\": {{key: [values]}}}} or {{\"list\": [{{key: factor}}]}}")
    kind, body = next(iter(spec_scale.items()))
    if kind == "grid":
        if not isinstance(body, dict) or not body:
            raise ValueError(f"{where}: scale.grid must be a non-empty object {{key: [values]}}")
        for k, v in body.items():
            if not isinstance(v, list) or not v:
                raise ValueError(f"{where}: scale.grid.{k} must be a non-empty list of factors")
        keys = list(body)
        points = [dict(zip(keys, combo)) for combo in itertools.product(*(body[k] for k in keys))]
    else:
        if not isinstance(body, list) or not body or not all(isinstance(p, dict) for p in body):
            raise ValueError(f"{where}: scale.list must be a non-empty list of objects {{key: factor}}")
        points = [dict(p) for p in body]
    for i, p in enumerate(points):
        for k, v in p.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{where}: scale factor {k!r} of point {i} must be a positive number, got {v!r}")
        points[i] = {k: float(v) for k, v in p.items()}
    return points


def spec_hash(spec: dict) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]

