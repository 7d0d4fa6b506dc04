"""The Mortensen 6-DOF coupled variant: 18 coupled coordinates driven by six independent ones.

The source .osim moves the cervical spine with six independent coordinates, ``pitch2 roll2
yaw2`` (distributed over T1-C7 ... C3-C2) and ``pitch1 roll1 yaw1`` (C2-C1 and C1-skull); its 18
``CoordinateCouplerConstraint``s set every other rotation coordinate to a function of one of
them. In this model every coupler function is a two-point ``SimmSpline`` through the origin,
i.e. linear (``q_dependent = c q_independent``; the importer's ``params/couplers.csv``), so the
24 rotation coordinates are ``q_full = P q`` with a constant (24, 6) matrix P.

Dynamics in the reduced coordinates (Kane / virtual power with the constant map):

    (P^T M(q_full) P) qdd = P^T (tau_full - C(q_full, P qd))

with M and C of the 24-DOF tree (RNEA: six directional evaluations for M P, one for C) and
tau_full the generalized forces of every element (neckjax's stages on the 24-DOF model).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import numpy as np

from ..model.coupled import CoupledModel, load_coupled_model
from . import ode as S


def build_coupled_scenario(cm: CoupledModel, spec: dict, where: str = "scenario"):
    """Validate a scenario dict for the coupled variant: ``initial`` and ``locked`` name the six
    independent coordinates. Returns ``(scenario, options, scale)`` as ``build_scenario``."""
    from .scenario import build_scenario

    for key in list(spec.get("initial", {})) + list(spec.get("locked", [])):
        base = key.removesuffix("_speed")
        if base in cm.model.topology.coordinate_names and base not in cm.independent:
            raise ValueError(f"{where}: {base!r} is a coupled coordinate of the mortensen6 variant; "
                             f"set its independent coordinate ({', '.join(cm.independent)})")
    m = spec.get("model", {})
    if (isinstance(m, dict) and m.get("torso", "fixed") != "fixed") or "torso" in spec:
        raise ValueError(f"{where}: the mortensen6 variant has a fixed torso")
    sc, opt, scale = build_scenario(cm.model, spec, where)
    idx = np.asarray([cm.model.topology.coordinate_names.index(n) for n in cm.independent])
    sc = dataclasses.replace(sc, q0=sc.q0[idx], u0=sc.u0[idx], free=sc.free[idx])
    return sc, opt, scale


@eqx.filter_jit
def simulate_coupled(cm: CoupledModel, scenario: S.Scenario, options: S.Options = S.Options()) -> S.Trajectory:
    """Integrate one run of the coupled variant; ``q``, ``u`` are the independent coordinates
    (``cm.independent``); the full ones are ``q @ cm.P.T``. The vector field and the solve are the
    20-DOF model's (:func:`neckjax.simulate.ode.stages` takes the coupled map)."""
    if options.free_torso or scenario.torso is not None:
        raise ValueError("the mortensen6 variant has a fixed torso")
    return S.solve(cm, scenario, options)


def run_coupled_scenarios(params_dir, specs, where, log=print):
    """``simulate --variant mortensen6``: validate and run scenario dicts one by one; returns
    [(name, table, steps)] with tables of all 24 rotation coordinates (the coupled ones from
    their couplers) and their speeds. Raises CommandError naming a failed run."""
    import time

    from ..core.errors import CommandError
    from ..model.build import scale_model
    from .output import trajectory_table

    cm = load_coupled_model(params_dir)
    built = []
    for i, spec in enumerate(specs):
        w = f"{where}[{i}]" if len(specs) > 1 else where
        sc, opt, scale = build_coupled_scenario(cm, spec, w)
        built.append((spec.get("name", f"run{i:03d}"), sc, opt, scale))
    names = [b[0] for b in built]
    if len(set(names)) != len(names):
        raise CommandError(f"{where}: scenario names must be unique")
    out = []
    for name, sc, opt, scale in built:
        t0 = time.perf_counter()
        run_cm = eqx.tree_at(lambda c: c.model, cm, scale_model(cm.model, scale))
        traj = jax.device_get(simulate_coupled(run_cm, sc, opt))
        log(f"{name}: mortensen6 variant, {int(traj.num_steps)} steps in {time.perf_counter() - t0:.1f} s "
            "(compile included)")
        P = np.asarray(cm.P)
        q, u = np.asarray(traj.q) @ P.T, np.asarray(traj.u) @ P.T
        if int(traj.result) != 0 or not (np.all(np.isfinite(q)) and np.all(np.isfinite(u))):
            raise CommandError(f"run {name!r}: the solver failed (status {int(traj.result)}); nothing written")
        out.append((name, trajectory_table(cm.model.topology.coordinate_names, traj.ts, q, u), int(traj.num_steps)))
    return out
