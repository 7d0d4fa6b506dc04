"""The Mortensen 6-DOF coupled variant: the 24-DOF tree and the linear coupling q_full = P q."""

from __future__ import annotations

from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..params.tables import PARAMS_DIR, load_params, read_table
from .build import Model, build_model

COUPLER_SCHEMA = {"constraint": "str", "independent": "str", "dependent": "str", "function": "str", "x": "float",
                  "y": "float"}
INDEPENDENT = ("pitch2", "roll2", "yaw2", "pitch1", "roll1", "yaw1")


class CoupledModel(eqx.Module):
    """The 24-DOF tree (every rotation coordinate free) and the coupling q_full = P q."""

    model: Model
    P: Float[Array, "n_full n_independent"]
    independent: tuple[str, ...] = eqx.field(static=True)

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return self.independent


def coupling_matrix(couplers, full_names, where="couplers table") -> tuple[np.ndarray, tuple[str, ...]]:
    """(P, independent names) of linear couplers; ValueError for a non-linear or unknown one."""
    dep = {}
    for name, rows in couplers.groupby("constraint", sort=False):
        ind, d = rows["independent"].iloc[0], rows["dependent"].iloc[0]
        x, y = rows["x"].to_numpy(float), rows["y"].to_numpy(float)
        if (rows["independent"] != ind).any() or (rows["dependent"] != d).any():
            raise ValueError(f"{where}: constraint {name!r} mixes coordinates")
        if rows["function"].iloc[0] not in ("SimmSpline", "NaturalCubicSpline", "LinearFunction") or x.size != 2:
            raise ValueError(f"{where}: constraint {name!r}: only two-point (linear) coupler functions are "
                             f"supported, got {rows['function'].iloc[0]} with {x.size} points")
        c = (y[1] - y[0]) / (x[1] - x[0])
        if abs(y[0] - c * x[0]) > 1e-12:
            raise ValueError(f"{where}: constraint {name!r}: the coupler does not pass through 0")
        for n in (ind, d):
            if n not in full_names:
                raise ValueError(f"{where}: constraint {name!r}: unknown coordinate {n!r}")
        if d in dep:
            raise ValueError(f"{where}: coordinate {d!r} is coupled twice")
        dep[d] = (ind, c)
    independent = tuple(n for n in full_names if n not in dep)
    bad = [d for d, (i, _) in dep.items() if i in dep]
    if bad:
        raise ValueError(f"{where}: coupled coordinates {bad} are driven by coupled coordinates")
    P = np.zeros((len(full_names), len(independent)))
    for r, n in enumerate(full_names):
        if n in dep:
            i, c = dep[n]
            P[r, independent.index(i)] = c
        else:
            P[r, independent.index(n)] = 1.0
    return P, independent


def load_coupled_model(params_dir=None, *, inertias: str = "table_s1", dtype=None) -> CoupledModel:
    """The Mortensen 6-DOF coupled variant from ``params/`` (its ``couplers.csv``)."""
    if inertias not in ("table_s1", "osim"):
        raise ValueError(f"inertias must be 'table_s1' or 'osim', got {inertias!r}")
    d = PARAMS_DIR if params_dir is None else params_dir
    tables = load_params(d, bodies="bodies" if inertias == "table_s1" else "bodies_osim")
    full = build_model(tables, locked=(), dtype=dtype)
    P, independent = coupling_matrix(read_table(Path(d) / "couplers.csv", COUPLER_SCHEMA), full.topology.coordinate_names)
    if independent != INDEPENDENT:
        raise ValueError(f"couplers table: independent coordinates {independent}, expected {INDEPENDENT}")
    return CoupledModel(model=full, P=jnp.asarray(P, dtype=full.joints.axis.dtype), independent=independent)

