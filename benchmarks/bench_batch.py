"""Batch benchmark: compile and run time of batches of 300 ms impacts, against OpenSim 4.6.

    python benchmarks/bench_batch.py [--sizes 1 10 40 160 640] [--opensim 40] [--rtol 1e-6]

Model: 72 compliant-tendon muscles + 80 ligaments (eq. 1-4), gravity, torso fixed; each impact a
half-sine push on the skull mass centre (posterior or lateral, 30-80 N, 20-100 ms), float64.
Reports per batch size: compile time (lower + compile), run time of the compiled call, solver
steps, and accuracy against a tight-tolerance run (rtol 1e-10) of the first runs. Then the first
``--opensim`` impacts run in the OpenSim 4.6 twin one after another, against the same batch in
neckjax, in this process on this machine, with quasi-static ligaments (neckjax
``ligament_rate=False``, OpenSim ``Ligament`` with the same force-length law) in both, and it also
reports how far the two trajectories differ. (The rate-dependent law runs in OpenSim as
``ExpressionBasedPointToPointForce`` elements: ``bench_sweep.py opensim`` compares those.)
Results go to ``benchmarks/results/bench_batch.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from datetime import date
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from machine_info import machine  # noqa: E402, F401 (re-exported for bench_fit)

import neckjax  # noqa: E402
from neckjax.simulate.ode import simulate_batch, stack  # noqa: E402
from neckjax.simulate.scenario import build_scenario  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"


def impact_spec(k: int, t_end=0.3, muscles="compliant", ligament_rate=True):
    rng = np.random.default_rng(1000 + k)
    peak = rng.uniform(30.0, 80.0)  # mild impacts, the order of the study's (the rig's ~65 N)
    dur = rng.uniform(0.02, 0.1)
    lateral = k % 2 == 1
    t = np.linspace(0.03, 0.03 + dur, 41)
    f = peak * np.sin(np.pi * (t - 0.03) / dur)
    force = [[0.0, 0.0, float(x)] if lateral else [-float(x), 0.0, 0.0] for x in f]
    return {"name": f"impact{k:04d}",
            "model": {"muscles": muscles, "ligaments": True, "bushings": False, "ligament_rate": ligament_rate},
            "activation": {"default": 0.05, "SCM": 0.2},
            "load": {"body": "skull", "point": "com", "frame": "ground",
                     "t": [0.0] + [float(x) for x in t] + [t_end], "force": [[0.0, 0.0, 0.0]] + force + [[0.0, 0.0, 0.0]]},
            "t_end": t_end, "output_dt": 0.001}


def build(model, specs, **opts):
    built = [build_scenario(model, s) for s in specs]
    return stack([b[0] for b in built]), dataclasses.replace(built[0][1], **opts)


def timed_batch(model, sc, opt):
    """(trajectory, compile s, first call s, run s): compile = lowering + XLA compilation (AOT),
    run = a second call of the compiled batch."""
    t0 = time.perf_counter()
    simulate_batch.lower(model, sc, opt).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj = jax.block_until_ready(simulate_batch(model, sc, opt))
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj = jax.block_until_ready(simulate_batch(model, sc, opt))
    t_run = time.perf_counter() - t0
    return traj, t_compile, t_first, t_run


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 40, 160, 640])
    p.add_argument("--opensim", type=int, default=40, help="number of impacts to run in OpenSim (0: skip)")
    p.add_argument("--rtol", type=float, default=None, help="solver rtol (default: neckjax's)")
    p.add_argument("--solver", default=None)
    p.add_argument("--out", type=Path, default=OUT / "bench_batch.json")
    a = p.parse_args(argv)
    model = neckjax.load_model()
    opts = {}
    if a.rtol:
        opts.update(rtol=a.rtol, atol=a.rtol * 1e-2)
    if a.solver:
        opts.update(solver=a.solver)
    res = {"date": date.today().isoformat(), "machine": machine(), "precision": "float64", "batches": []}

    n_ref = 4
    sc_ref, opt_ref = build(model, [impact_spec(k) for k in range(n_ref)], rtol=1e-10, atol=1e-12)
    ref = jax.block_until_ready(simulate_batch(model, sc_ref, opt_ref))
    for n in a.sizes:
        sc, opt = build(model, [impact_spec(k) for k in range(n)], **opts)
        traj, tc, tf, tr = timed_batch(model, sc, opt)
        m = min(n, n_ref)
        err = float(np.abs(np.asarray(traj.q[:m]) - np.asarray(ref.q[:m])).max())
        row = {"batch": n, "compile_s": tc, "first_call_s": tf, "run_s": tr, "per_impact_ms": 1e3 * tr / n,
               "steps_max": int(np.max(traj.num_steps)), "steps_mean": float(np.mean(traj.num_steps)),
               "failed": int(np.sum(np.asarray(traj.result) != 0)), "max_err_vs_tight_rad": err,
               "rtol": opt.rtol, "solver": opt.solver}
        res["batches"].append(row)
        print(json.dumps(row))

    if a.opensim:
        from neckjax.opensim import twin

        n = a.opensim
        specs = [impact_spec(k, ligament_rate=False) for k in range(n)]
        sc, opt = build(model, specs, **opts)
        traj, tc, tf, tr = timed_batch(model, sc, opt)
        t0 = time.perf_counter()
        diffs, walls = [], []
        for k, s in enumerate(specs):
            ts, q, u, wall = twin.simulate_twin(s, accuracy=opt.rtol)
            walls.append(wall)
            diffs.append(float(np.abs(q - np.asarray(traj.q[k])).max()))
        t_os = time.perf_counter() - t0
        res["opensim"] = {"runs": n, "opensim_total_s": t_os, "opensim_integration_s": float(np.sum(walls)),
                          "opensim_accuracy": opt.rtol, "neckjax_batch_run_s": tr, "neckjax_compile_s": tc,
                          "speedup_run": t_os / tr, "speedup_with_compile": t_os / (tr + tc),
                          "max_traj_diff_rad": float(np.max(diffs)), "ligaments": "quasi-static (m_rate = 0) in both"}
        print(json.dumps(res["opensim"]))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
