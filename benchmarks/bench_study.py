"""The benchmark of record: the study's impacts in OpenSim 4.6 and in neckjax, on one machine, in one run.

    python benchmarks/bench_study.py [--mild 40] [--football 20] [--no-gradient] [--name NAME]

1. OpenSim 4.6, serially: the study's mild impacts, then its football impacts, each in its
   subject's exported model (rate-dependent ligaments, rigid tendons; ``bench_sweep.py opensim``'s
   twin at accuracy 1e-6).
2. neckjax's integration of the same impacts with the study's solver
   (:data:`neckjax.study.STUDY_SOLVER`), one queue per host device as ``study`` runs them: the
   first call (compilation and run) and a second call, which loads the stored program. Each
   neckjax part runs in its own process with an empty program store.
3. ``neckjax study`` end to end (60 runs, analysis, tables and figures; process start to files
   written): the first call with empty compilation caches, then the cached call.
4. The gradient of a trajectory loss over the mild impacts with respect to log-factors on all six
   parameters of the 80 ligaments (480 numbers), by reverse mode through the fitter's solver
   (Tsit5 with the replay adjoint, the general default), against the forward pass of the same
   loss: compile and run times apart.

Every neckjax time is turned into a per-core ratio, OpenSim's serial time / (neckjax's time x the
cores the process may use), so that a machine with more cores gains nothing from them. Results
go to ``benchmarks/results/bench_study[_NAME].json`` with the machine and date;
``make_results.py`` puts them into RESULTS.md.
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={CORES}")  # as `study` does
from neckjax.__main__ import compile_level  # noqa: E402

os.environ["XLA_FLAGS"] = compile_level(os.environ["XLA_FLAGS"])  # the commands' compile level
# neckjax's program store, empty: the first calls below compile
os.environ["NECKJAX_COMPILATION_CACHE"] = _STORE = tempfile.mkdtemp(prefix="neckjax-bench-cache-")
atexit.register(shutil.rmtree, _STORE, True)
os.environ.setdefault("EQX_ON_ERROR", "nan")  # as the entry point sets it, so that the solver programs can be stored

import jax  # noqa: E402

from neckjax.core.runtime import enable_x64  # noqa: E402

# float64, and JAX's compilation cache in that empty store, as the commands set them: a second
# call of a program loads it instead of compiling it again
enable_x64("float64")

from bench_sweep import OUT, REPO, _export_subjects, _timed, _twin_one, _twin_specs, load  # noqa: E402
from machine_info import machine  # noqa: E402

T_END = 0.33  # the study's window: 30 ms pre-load and 300 ms


def opensim_serial(n, conditions):
    """OpenSim's serial wall time for the study's first ``n`` impacts of ``conditions``."""
    specs, models = _twin_specs(n, T_END, ligament_rate=True, conditions=conditions)
    tmp = tempfile.mkdtemp(prefix="neckjax-bench-osim-")
    try:
        jobs = list(zip(specs, _export_subjects(models, tmp, True)))
        walls, failures = [], []
        for k, job in enumerate(jobs):
            for attempt in (1, 2):  # OpenSim's integrator has failed once at t = 0 on a run it then finished
                t0 = time.perf_counter()
                try:
                    walls.append(_twin_one(job))
                    break
                except RuntimeError as e:
                    failures.append({"impact": job[0]["name"], "attempt": attempt, "after_s": time.perf_counter() - t0,
                                     "error": str(e).splitlines()[0][:300]})
                    if attempt == 2:
                        raise
            print(f"  OpenSim {k + 1}/{len(jobs)} {job[0]['name']}: {walls[-1]:.1f} s", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"impacts": len(jobs), "serial_s": float(sum(walls)), "per_impact_s": walls,
            "names": [s["name"] for s in specs], "failed_attempts": failures}


def study_batch(n, conditions):
    """The study's first ``n`` runs of ``conditions``: stacked models, scenarios and the runs."""
    import numpy as np

    import neckjax
    from neckjax.model.build import scale_model
    from neckjax.params.cohort_io import default_cohort_dir, read_cohort
    from neckjax.simulate.ode import stack
    from neckjax.study import runs as S

    base = neckjax.load_model()
    runs, models, _ = S.build_runs(base, read_cohort(default_cohort_dir()), log=lambda *a: None)
    keep = [k for k, r in enumerate(runs) if r.condition in conditions][:n]
    sc = S.scenarios(base, [runs[k] for k in keep])
    mstack = stack([scale_model(models[k], {}) for k in keep])
    sc = jax.tree.map(np.asarray, sc)
    return base, mstack, sc, [runs[k] for k in keep]


def integration(n, conditions):
    """neckjax's integration of the runs as `study` does it: first call, then the compiled call."""
    import numpy as np

    from neckjax.batch.lanes import integrate_lanes
    from neckjax.study import runs as S

    _, mstack, sc, runs = study_batch(n, conditions)
    opts = S.study_options()
    kw = dict(keys=[r.condition for r in runs], costs=[S.TYPICAL_STEPS.get(r.condition) for r in runs])
    t0 = time.perf_counter()
    out = integrate_lanes(mstack, sc, opts, **kw)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = integrate_lanes(mstack, sc, opts, **kw)
    second = time.perf_counter() - t0
    steps = np.asarray(out["num_steps"])
    return {"impacts": len(runs), "devices": len(jax.local_devices()), "first_call_s": first, "run_s": second,
            "solver_steps_total": int(steps.sum()), "solver_steps_max": int(steps.max()),
            "failed": int(np.sum(np.asarray(out["result"]) != 0))}


def in_subprocess(fn: str, *args):
    """``fn(*args)`` of this module in a fresh Python process (its own JAX, no OpenSim beside it);
    returns its JSON result."""
    import subprocess

    code = f"import json, bench_study as B; print('@@' + json.dumps(B.{fn}(*{args!r})))"  # its own empty store
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parent, capture_output=True,
                       text=True)
    if r.returncode:
        raise SystemExit(f"{fn}{args}: {r.stderr[-2000:]}")
    return json.loads(next(line[2:] for line in r.stdout.splitlines() if line.startswith("@@")))


def study_command():
    """`neckjax study` as a user runs it: first call with empty caches, then the cached call."""
    tmp = Path(tempfile.mkdtemp(prefix="neckjax-bench-study-"))
    try:
        env = dict(os.environ, NECKJAX_COMPILATION_CACHE=str(tmp / "cache"))
        env.pop("XLA_FLAGS", None)  # the command sets one host device per core itself
        cmd = [sys.executable, "-m", "neckjax", "study", "--out", str(tmp / "study"), "--quiet"]
        first, log1 = _timed(cmd, env)
        shutil.rmtree(tmp / "study")
        second, log2 = _timed(cmd, env)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"first_call_s": first, "cached_call_s": second, "log_first": log1, "log_second": log2}


def gradient(n, conditions):
    """Forward and value-and-gradient of a trajectory loss over the runs (one compiled program each)."""
    import equinox as eqx
    import jax.numpy as jnp
    from bench_fit import FIELDS, perturbed

    from neckjax.simulate.ode import solve
    from neckjax.study import runs as S

    base, mstack, sc, runs = study_batch(n, conditions)
    # the fitter's solver (the general default, Tsit5 with the replay adjoint), not the study's
    # Rosenbrock solver, whose reverse mode is diffrax's checkpointed adjoint
    opts = S.study_options(solver=S.Options.solver, rtol=S.Options.rtol, atol=S.Options.atol)
    n_lig = len(base.topology.ligament_names)

    def trajectories(logf, models, scs):
        return jax.vmap(lambda m, s: solve(perturbed(m, logf), s, opts).q)(models, scs)

    sc = jax.tree.map(jnp.asarray, sc)
    target = jax.block_until_ready(eqx.filter_jit(trajectories)(jnp.zeros((len(FIELDS), n_lig)), mstack, sc))
    x0 = jnp.full((len(FIELDS), n_lig), 0.01)  # a point off the optimum (1 % on every parameter)

    def loss(logf, models, scs, target):
        return jnp.mean((trajectories(logf, models, scs) - target) ** 2)

    res = {"impacts": len(runs), "parameters": int(x0.size)}
    args = (x0, mstack, sc, target)
    for name, fn in (("forward", eqx.filter_jit(loss)), ("value_and_grad", eqx.filter_jit(jax.value_and_grad(loss)))):
        t0 = time.perf_counter()
        compiled = fn.lower(*args).compile()
        tc = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        res[name] = {"compile_s": tc, "run_s": time.perf_counter() - t0}
        print(f"  {name}: {json.dumps(res[name])}", flush=True)
    res["gradient_over_forward"] = res["value_and_grad"]["run_s"] / res["forward"]["run_s"]
    return res


def per_core(osim_s, neckjax_s):
    return osim_s / (neckjax_s * CORES)


def main(argv=None):
    from neckjax.study import runs as S

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mild", type=int, default=40, help="mild impacts (default all 40)")
    p.add_argument("--football", type=int, default=20, help="football impacts (default all 20)")
    p.add_argument("--no-gradient", action="store_true")
    p.add_argument("--no-command", action="store_true", help="leave out `neckjax study` end to end")
    p.add_argument("--name", default=None, help="results file bench_study_<name>.json (default bench_study.json)")
    a = p.parse_args(argv)
    solver = {"name": S.STUDY_SOLVER["solver"], **{k: v for k, v in S.STUDY_SOLVER.items() if k != "solver"}}
    res = {"machine": machine(), "cores": CORES, "load_before": load(), "t_end_s": T_END, "program_store": True,
           "solver": solver, "opensim": {}, "neckjax": {}, "per_core": {}}
    groups = {"mild": (a.mild, S.MILD_CONDITIONS), "football": (a.football, S.FOOTBALL_CONDITIONS)}
    for g, (n, conds) in groups.items():
        if n:
            res["opensim"][g] = opensim_serial(n, conds)
            print(f"OpenSim {g}: {res['opensim'][g]['serial_s']:.1f} s serial", flush=True)
    res["load_between"] = load()
    for g, (n, conds) in groups.items():
        if n:
            r = res["neckjax"][g] = in_subprocess("integration", n, list(conds))
            osim = res["opensim"][g]["serial_s"]
            res["per_core"][f"{g} integration"] = per_core(osim, r["run_s"])
            res["per_core"][f"{g} integration, first call"] = per_core(osim, r["first_call_s"])
            print(f"neckjax {g}: {json.dumps(r)}", flush=True)
    if not a.no_command and a.mild == 40 and a.football == 20:
        r = res["neckjax"]["study command"] = study_command()
        osim = res["opensim"]["mild"]["serial_s"] + res["opensim"]["football"]["serial_s"]
        res["per_core"]["study, first call"] = per_core(osim, r["first_call_s"])
        res["per_core"]["study, cached call"] = per_core(osim, r["cached_call_s"])
        print(f"neckjax study: first {r['first_call_s']:.1f} s, cached {r['cached_call_s']:.1f} s", flush=True)
    if not a.no_gradient and a.mild:
        r = res["neckjax"]["gradient"] = in_subprocess("gradient", a.mild, list(S.MILD_CONDITIONS))
        res["per_core"]["mild gradient (against one OpenSim forward pass)"] = per_core(
            res["opensim"]["mild"]["serial_s"], r["value_and_grad"]["run_s"])
    res["load_after"] = load()
    from datetime import datetime, timezone

    res["date"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    print(json.dumps(res["per_core"], indent=1))
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / (f"bench_study_{a.name}.json" if a.name else "bench_study.json")
    path.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    os.chdir(REPO)
    raise SystemExit(main())
