"""Sweep benchmarks: throughput vs batch size, float32 vs float64, and the study against OpenSim.

    python benchmarks/bench_sweep.py curve [--sizes 1 2 4 ...] [--t-end 0.1]
    python benchmarks/bench_sweep.py precision [--n 8]
    python benchmarks/bench_sweep.py opensim [--n 40] [--procs 2] [--twin subject|base] [--ligaments rate|quasi-static]
    python benchmarks/bench_sweep.py commands          # first and cached CLI calls, process start to files
    python benchmarks/bench_sweep.py throughput [--points 69] [--t-end 0.1]   # one sweep of thousands

Impacts are the study's (embedded synthetic cohort, subject models, activation sets and loads;
rigid tendons, 80 rate-dependent ligaments; :func:`neckjax.sweep.plan.make_plan`). Results go to
``benchmarks/results/bench_sweep_<part>.json`` with the machine, the date and ``uptime`` load.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from machine_info import machine

OUT = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parent.parent


def load():
    try:
        return Path("/proc/loadavg").read_text().split()[:3]
    except OSError:
        return None


def save(part, res):
    res.update(date=datetime.now(timezone.utc).isoformat(timespec="seconds"), load_after=load())
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"bench_sweep_{part}.json"
    path.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {path}")


def study_spec(t_end, conditions=None, subjects=None):
    spec = {"cohort": "default", "t_end": t_end, "impulses": False}
    if conditions:
        spec["conditions"] = conditions
    if subjects:
        spec["subjects"] = subjects
    return spec


def curve(a):
    """Impacts per second of one vmapped batch (simulate_batch) vs its size, on one device."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import neckjax
    from neckjax.simulate.ode import simulate_batch
    from neckjax.sweep import plan as W_plan

    model = neckjax.load_model()
    plan = W_plan.make_plan(model, study_spec(a.t_end, a.conditions), log=print)
    opt = plan.options
    res = {"machine": machine(), "load_before": load(), "t_end_s": a.t_end, "precision": "float64",
           "conditions": a.conditions or "all six", "device": str(jax.devices()[0]),
           "what": "simulate_batch (one vmapped solve) of the study's impacts, cycled; one device", "rows": []}
    for n in a.sizes:
        idx = [i % plan.n_impacts for i in range(n)]
        m, s = W_plan.chunk_inputs(plan, idx, jnp.float64)
        t0 = time.perf_counter()
        comp = simulate_batch.lower(m, s, opt, model_batched=True).compile()
        tc = time.perf_counter() - t0
        ma = comp.compiled.memory_analysis()  # equinox's Compiled wraps jax's
        mem = (ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes) if ma else None
        t0 = time.perf_counter()
        traj = jax.block_until_ready(comp(m, s, opt, model_batched=True))
        tr = time.perf_counter() - t0
        row = {"batch": n, "compile_s": tc, "run_s": tr, "impacts_per_s": n / tr, "ms_per_impact": 1e3 * tr / n,
               "bytes_per_impact": mem / n if mem else None, "steps_max": int(np.max(traj.num_steps)),
               "steps_mean": float(np.mean(traj.num_steps)), "failed": int(np.sum(np.asarray(traj.result) != 0))}
        res["rows"].append(row)
        print(json.dumps(row), flush=True)
        save(a.name or "curve", res)  # after every size, so that a cut-short run keeps what it measured


def precision(a):
    """float32 vs float64: trajectories, peaks and impulse shares of the same impacts."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import neckjax
    from neckjax.batch import lanes as W_lanes
    from neckjax.simulate.ode import simulate_batch
    from neckjax.sweep import plan as W_plan
    from neckjax.sweep import table as W_table

    model = neckjax.load_model()
    spec = {"cohort": "default", "subjects": ["SYN01", "SYN02"], "t_end": a.t_end}
    plan = W_plan.make_plan(model, spec, log=print)
    idx = list(range(plan.n_impacts))[:a.n]
    out = {}
    lb = load()
    for dt in (jnp.float64, jnp.float32):
        m, s = W_plan.chunk_inputs(plan, idx, dt)
        t0 = time.perf_counter()
        comp = simulate_batch.lower(m, s, plan.options, model_batched=True).compile()
        tc = time.perf_counter() - t0
        t0 = time.perf_counter()
        traj = jax.device_get(comp(m, s, plan.options, model_batched=True))
        tr = time.perf_counter() - t0
        summ = jax.device_get(jax.jit(lambda mm, ss, tt: W_lanes.summarise(mm, ss, tt, plan.options, True))(m, s, traj))
        rows = W_table.rows_of_chunk(plan, idx, summ, True)
        out[np.dtype(dt).name] = dict(traj=traj, rows=rows, compile_s=tc, run_s=tr)
    a64, a32 = out["float64"], out["float32"]
    q64, q32 = np.asarray(a64["traj"].q, float), np.asarray(a32["traj"].q, float)
    u64, u32 = np.asarray(a64["traj"].u, float), np.asarray(a32["traj"].u, float)
    ok = (np.asarray(a32["traj"].result) == 0)
    res = {"machine": machine(), "load_before": lb, "t_end_s": a.t_end, "impacts": len(idx),
           "float32_failed": int((~ok).sum()), "float32_output_dtype": str(np.asarray(a32["traj"].q).dtype),
           "compile_s": {k: v["compile_s"] for k, v in out.items()}, "run_s": {k: v["run_s"] for k, v in out.items()},
           "steps_mean": {k: float(np.mean(v["traj"].num_steps)) for k, v in out.items()},
           "q_max_abs_err_rad": float(np.nanmax(np.abs(q32 - q64)[ok])) if ok.any() else None,
           "q_range_rad": float(np.max(np.abs(q64))),
           "u_max_abs_err_rad_s": float(np.nanmax(np.abs(u32 - u64)[ok])) if ok.any() else None,
           "u_range_rad_s": float(np.max(np.abs(u64))), "per_output": {}}
    cols = [c for c in a64["rows"][0] if c.startswith(("peak_", "share_"))]
    for c in cols:
        x64 = np.array([r[c] for r in a64["rows"]], float)
        x32 = np.array([r[c] for r in a32["rows"]], float)
        good = np.isfinite(x64) & np.isfinite(x32)
        err = np.abs(x32 - x64)[good]
        res["per_output"][c] = {"max_abs_err": float(err.max()) if err.size else None,
                                "max_abs_value": float(np.abs(x64[good]).max()) if err.size else None,
                                "max_rel_err": float((err / np.maximum(np.abs(x64[good]), 1e-300)).max())
                                if err.size else None}
    print(json.dumps(res, indent=1))
    save("precision", res)


def _twin_specs(n, t_end, ligament_rate=True, conditions=None):
    """The study's first n mild impacts (or impacts of ``conditions``) as scenario dicts for the
    OpenSim twin, and each impact's neckjax model (the subject's, scaled geometry and strength) to
    export for it."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import neckjax
    from neckjax.params.cohort_io import default_cohort_dir, read_cohort
    from neckjax.study import runs as S

    model = neckjax.load_model()
    runs, models, _ = S.build_runs(model, read_cohort(default_cohort_dir()), log=lambda *a: None)
    keep = [k for k, r in enumerate(runs) if r.condition in (conditions or S.MILD_CONDITIONS)][:n]
    t = model.topology
    specs = []
    for k in keep:
        r = runs[k]
        specs.append({"name": f"{r.subject}_{r.condition}",
                      "model": {"muscles": "rigid", "ligaments": True, "ligament_rate": ligament_rate},
                      "activation": {m: float(a) for m, a in zip(t.muscle_names, r.activation)},
                      "locked": [c for c, f in zip(t.coordinate_names, r.free) if f == 0],
                      "load": {"t": [float(x) for x in r.load_t], "force": np.asarray(r.load_force).tolist()},
                      "t_end": t_end, "output_dt": 0.001})
    return specs, [models[k] for k in keep]


def _export_subjects(models, out_dir, ligament_rate):
    """Each distinct subject model as an exported .osim file (no meshes); the file of each impact."""
    from neckjax.opensim.export import export_osim

    files, seen = [], {}
    for m in models:
        if id(m) not in seen:
            seen[id(m)] = Path(out_dir) / f"subject{len(seen):02d}.osim"
            export_osim(m, seen[id(m)], meshes=False, ligament_rate=ligament_rate)
        files.append(str(seen[id(m)]))
    return files


def _twin_one(job):
    from neckjax.opensim import twin

    spec, osim_file = job
    t0 = time.perf_counter()
    if osim_file is None:
        twin.simulate_twin(spec, accuracy=1e-6)
    else:
        twin.simulate_twin(spec, osim_path=osim_file, exported=True, accuracy=1e-6)
    return time.perf_counter() - t0


def opensim(a):
    """The study's 40 mild impacts in OpenSim 4.6: serially, then one process per core.

    By default each impact runs in its subject's exported model (``export-osim --ligament-rate``:
    the subject's geometry and strength, the 80 ligaments with the rate-dependent law), i.e. the
    impacts the ``sweep`` command integrates; ``--twin base --ligaments quasi-static`` is the
    comparison made before 2026-12-16 evening (base geometry, OpenSim ``Ligament``s at m_rate = 0)."""
    import multiprocessing as mp
    import shutil
    import tempfile

    rate = a.ligaments == "rate"
    specs, models = _twin_specs(a.n, a.t_end, ligament_rate=rate)
    tmp = tempfile.mkdtemp(prefix="neckjax-bench-osim-")
    files = _export_subjects(models, tmp, rate) if a.twin == "subject" else [None] * len(specs)
    jobs = list(zip(specs, files))
    geometry = ("each subject's exported model (scaled geometry and strength)" if a.twin == "subject"
                else "the base twin (base geometry, no subject scaling)")
    law = ("rate-dependent ligaments (ExpressionBasedPointToPointForce, eq. 1-4)" if rate
           else "quasi-static ligaments (Ligament, m_rate = 0)")
    what = f"OpenSim 4.6, {geometry}, {law}, rigid tendons, the study's mild impacts"
    res = {"machine": machine(), "load_before": load(), "impacts": len(specs), "t_end_s": a.t_end,
           "accuracy": 1e-6, "integrator": "RungeKuttaMerson", "twin": a.twin, "ligaments": a.ligaments,
           "what": what}
    t0 = time.perf_counter()
    walls = []
    for k, job in enumerate(jobs):
        walls.append(_twin_one(job))
        print(f"  {k + 1}/{len(jobs)} {job[0]['name']}: {walls[-1]:.1f} s", flush=True)
    res["serial_s"] = time.perf_counter() - t0
    res["serial_per_impact_s"] = [float(w) for w in walls]
    res["names"] = [s["name"] for s in specs]
    print(f"serial: {res['serial_s']:.1f} s", flush=True)
    res["load_between"] = load()
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(a.procs) as pool:
        pool.map(_twin_one, jobs, chunksize=1)
    res["parallel_s"] = time.perf_counter() - t0
    res["parallel_processes"] = a.procs
    print(f"{a.procs} processes: {res['parallel_s']:.1f} s", flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    save("opensim" if (a.twin, a.ligaments) == ("subject", "rate") else f"opensim_{a.twin}_{a.ligaments}", res)


def _timed(cmd, env):
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode:
        raise SystemExit(f"{cmd}: {r.stderr[-2000:]}")
    return wall, r.stderr.strip().splitlines()[-6:]


def commands(a):
    """First call (empty compilation cache) and second call of the study and of a 40-impact sweep."""
    import shutil
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="neckjax-bench-"))
    res = {"machine": machine(), "load_before": load(), "python": sys.executable, "runs": []}
    spec40 = {"cohort": "default", "conditions": ["extension_relaxed", "extension_cocontracted", "lateral_relaxed",
                                                  "lateral_cocontracted"]}
    if a.sweep_solver:
        spec40["solver"] = json.loads(a.sweep_solver)
    res["sweep_spec"] = spec40
    (tmp / "spec40.json").write_text(json.dumps(spec40))
    jobs = {"study (60 runs: 40 mild + 20 football, analysis, figures)":
            [sys.executable, "-m", "neckjax", "study", "--out", str(tmp / "study"), "--quiet"],
            "sweep of the study's 40 mild impacts (330 ms, peaks and impulse shares)":
            [sys.executable, "-m", "neckjax", "sweep", str(tmp / "spec40.json"), "--out", str(tmp / "sweep40")]}
    if a.no_study:
        del jobs["study (60 runs: 40 mild + 20 football, analysis, figures)"]
    for name, cmd in jobs.items():
        cache = tmp / f"cache-{len(res['runs'])}"
        env = dict(os.environ, NECKJAX_COMPILATION_CACHE=str(cache))
        if "sweep" in name:
            env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        first, log1 = _timed(cmd, env)
        out_dir = Path(cmd[cmd.index("--out") + 1])
        shutil.rmtree(out_dir)
        second, log2 = _timed(cmd, env)
        row = {"command": name, "first_call_s": first, "cached_call_s": second,
               "cache_MiB": sum(f.stat().st_size for f in cache.rglob("*") if f.is_file()) / 2**20,
               "log_first": log1, "log_second": log2}
        res["runs"].append(row)
        print(json.dumps(row), flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    save(a.name, res)


def throughput(a):
    """One sweep of thousands of impacts through the command (2 host devices): wall, impacts/s, chunks."""
    import shutil
    import tempfile

    import numpy as np
    import pandas as pd

    out = Path(tempfile.mkdtemp(prefix="neckjax-throughput-"))
    m_rate = [float(x) for x in np.round(np.linspace(0.5, 2.0, a.points // 3), 4)]
    spec = {"cohort": "default", "t_end": a.t_end, "scale": {"grid": {"m_rate": m_rate, "E_lin": [0.85, 1.0, 1.15]}}}
    (out / "spec.json").write_text(json.dumps(spec))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               NECKJAX_COMPILATION_CACHE=str(out / "cache"))
    res = {"machine": machine(), "load_before": load(), "spec": spec}
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "neckjax", "sweep", str(out / "spec.json"), "--out", str(out / "s")],
                       env=env, cwd=REPO, capture_output=True, text=True)
    res["wall_s"] = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    table = pd.read_csv(out / "s" / "results.csv")
    timing = pd.read_csv(out / "s" / "timing.csv")
    res.update(impacts=len(table), failed=int((table["status"] != 0).sum()), impacts_per_s=len(table) / res["wall_s"],
               steps_mean=float(table["solver_steps"].mean()), steps_max=int(table["solver_steps"].max()),
               timing=timing.to_dict("list"), log_tail=r.stderr.strip().splitlines()[-3:])
    print(json.dumps({k: v for k, v in res.items() if k != "timing"}), flush=True)
    shutil.rmtree(out, ignore_errors=True)
    save("throughput", res)


def resume(a):
    """A sweep run whole, and the same sweep killed (SIGKILL) half-way and resumed: equal tables?"""
    import shutil
    import signal
    import tempfile

    import pandas as pd

    out = Path(a.dir or tempfile.mkdtemp(prefix="neckjax-resume-"))
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    spec = {"cohort": "default", "t_end": a.t_end,
            "scale": {"grid": {"m_rate": [0.5, 1.0, 2.0, 4.0], "E_lin": [0.7, 0.85, 1.0, 1.15, 1.3]}}}
    (out / "spec.json").write_text(json.dumps(spec))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               NECKJAX_COMPILATION_CACHE=str(out / "cache"))
    cmd = lambda d: [sys.executable, "-m", "neckjax", "sweep", str(out / "spec.json"), "--out", str(out / d)]  # noqa: E731
    res = {"machine": machine(), "load_before": load(), "spec": spec}
    t0 = time.perf_counter()
    r = subprocess.run(cmd("whole"), env=env, cwd=REPO, capture_output=True, text=True)
    res["whole_s"] = time.perf_counter() - t0
    res["whole_log"] = r.stderr.strip().splitlines()[:3] + r.stderr.strip().splitlines()[-2:]
    assert r.returncode == 0, r.stderr[-3000:]
    n = len(pd.read_csv(out / "whole" / "results.csv"))
    res["impacts"] = n
    print(f"whole: {n} impacts in {res['whole_s']:.0f} s", flush=True)
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd("killed"), env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True)
    table = out / "killed" / "results.csv"
    while p.poll() is None:
        time.sleep(1.0)
        if table.is_file() and len(pd.read_csv(table)) >= n // 2:
            p.send_signal(signal.SIGKILL)
            p.wait()
            break
    res["killed_after_s"] = time.perf_counter() - t0
    res["rows_when_killed"] = len(pd.read_csv(table))
    res["killed_returncode"] = p.returncode
    print(f"killed after {res['killed_after_s']:.0f} s with {res['rows_when_killed']} rows", flush=True)
    t0 = time.perf_counter()
    r = subprocess.run(cmd("killed"), env=env, cwd=REPO, capture_output=True, text=True)
    res["resume_s"] = time.perf_counter() - t0
    res["resume_log"] = r.stderr.strip().splitlines()[:3] + r.stderr.strip().splitlines()[-2:]
    assert r.returncode == 0, r.stderr[-3000:]
    a_ = (out / "whole" / "results.csv").read_bytes()
    b_ = (out / "killed" / "results.csv").read_bytes()
    res["tables_byte_equal"] = a_ == b_
    whole = pd.read_csv(out / "whole" / "results.csv")
    res["failed_impacts"] = int((whole["status"] != 0).sum())
    res["steps_mean"] = float(whole["solver_steps"].mean())
    res["timing_whole"] = pd.read_csv(out / "whole" / "timing.csv").to_dict("list")
    print(f"resumed in {res['resume_s']:.0f} s; tables byte-equal: {res['tables_byte_equal']}", flush=True)
    shutil.copy(out / "whole" / "results.csv", OUT / "sweep_resume_results.csv")
    save("resume", res)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="part", required=True)
    s = sub.add_parser("curve")
    s.add_argument("--sizes", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32, 64, 128])
    s.add_argument("--t-end", type=float, default=0.1)
    s.add_argument("--name", default=None)
    s.add_argument("--conditions", nargs="+", default=None, help="the study's conditions to cycle (default: all six)")
    s.set_defaults(func=curve)
    s = sub.add_parser("precision")
    s.add_argument("--n", type=int, default=8)
    s.add_argument("--t-end", type=float, default=0.33)
    s.set_defaults(func=precision)
    s = sub.add_parser("opensim")
    s.add_argument("--n", type=int, default=40)
    s.add_argument("--procs", type=int, default=os.cpu_count())
    s.add_argument("--t-end", type=float, default=0.33)
    s.add_argument("--twin", choices=("subject", "base"), default="subject",
                   help="each subject's exported model (default) or the base twin")
    s.add_argument("--ligaments", choices=("rate", "quasi-static"), default="rate")
    s.set_defaults(func=opensim)
    s = sub.add_parser("commands")
    s.add_argument("--sweep-solver", default=None, help='the sweep spec\'s "solver" object (JSON), e.g. a PI controller')
    s.add_argument("--no-study", action="store_true", help="the sweep only")
    s.add_argument("--name", default="commands", help="results file name (results/bench_sweep_<name>.json)")
    s.set_defaults(func=commands)
    s = sub.add_parser("throughput")
    s.add_argument("--points", type=int, default=69, help="scale points (x 60 impacts each; 69 -> 4140)")
    s.add_argument("--t-end", type=float, default=0.1)
    s.set_defaults(func=throughput)
    s = sub.add_parser("resume")
    s.add_argument("--dir", default=None, help="work directory (default: a new temporary one)")
    s.add_argument("--t-end", type=float, default=0.1)
    s.set_defaults(func=resume)
    a = p.parse_args(argv)
    a.func(a)


if __name__ == "__main__":
    main()
