"""Parameter sweeps: scale factors x subjects x conditions, sharded over devices, streamed, resumable.

``python -m neckjax sweep SPEC.json --out DIR`` runs every combination of

- a **scale point**: multiplicative factors keyed as in scenarios and the fitter
  (``<parameter>`` or ``<parameter>:<group>``, :data:`neckjax.model.build.SCALE_PARAMETERS`), given as a
  grid (every combination of per-key values) or a list of dicts;
- a **base run**: either a cohort's subject-specific runs (the study's subject models, activation
  sets and loads, :func:`neckjax.study.runs.build_runs`) filtered by subject and condition, or a list
  of scenario objects (the ``simulate`` format) on the base model,

in chunks of a fixed size. Each chunk is one compiled call whose batch axis is sharded over every
device (``jax.shard_map`` over a one-axis mesh: all local devices, and with ``jax.distributed`` all
devices of all processes). Each finished chunk is written at once as its own file
(``DIR/chunks/chunk_<k>.csv``, atomically) and ``DIR/results.csv`` is rebuilt from them, so an
interrupted sweep resumes at the first missing chunk and loses only the chunk in flight; the
chunks are fixed by the spec (recorded in ``DIR/sweep.json``), so a resumed table equals an
uninterrupted one.

Per impact the table holds small outputs only: the scale factors, solver status and steps, peak
head angles (sagittal, about z; coronal, about x), peak angular velocity, angular acceleration
and mass-centre linear acceleration of the skull, and for cohort runs the normalised angular
impulse shares of the study's analysis (:func:`neckjax.analysis.metrics.analyse_run`) in the
acceleration and deceleration phases.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ..batch.lanes import AUTO_LANES, device_mesh, pack_queues, to_global, to_host
from .chunks import MAX_AUTO_CHUNK, compile_chunk, memory_budget_bytes, predicted_steps
from .kept import kept_plan, remember_steps, remembered_steps
from .plan import Plan, chunk_inputs
from .spec import spec_hash
from .table import chunk_path, done_chunks, rebuild_table, rows_of_chunk, steps_on_disk

# --- the spec -------------------------------------------------------------------------------------


# --- the plan: base runs x scale points ----------------------------------------------------------


# --- what a repeated call keeps: the built runs and the solver steps they took ---------------------


# --- precision ------------------------------------------------------------------------------------


# --- the per-impact kernel -------------------------------------------------------------------------


# --- which impact runs in which lane ---------------------------------------------------------------


# --- host-side rows -----------------------------------------------------------------------------


# --- the driver -----------------------------------------------------------------------------------


def _fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def start_prefetch(spec: dict, devices):
    """Start loading, in the background, the program ``spec`` led to last time on ``devices``
    (:class:`neckjax.core.executables.Prefetch`); the command line does it before it loads the model."""
    from ..core.executables import Prefetch

    devices = list(devices)
    return Prefetch(f"sweep|{spec_hash(spec)}|{[d.id for d in devices]}", devices)


def sweep_inputs(base, spec: dict) -> dict:
    """Fingerprints of everything besides the spec that shapes a row: neckjax's version, the base
    model (its arrays and structure: the parameter tables, ``--params``) and, for a cohort sweep,
    every file of the cohort directory. A resumed sweep must find the same."""
    import jax

    from .. import __version__
    from ..params.tables import sha256_path

    h = hashlib.sha256()
    leaves, treedef = jax.tree.flatten(base)
    h.update(str(treedef).encode())
    for x in leaves:
        a = np.asarray(x)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    out = {"neckjax": __version__, "model": h.hexdigest()}
    if "cohort" in spec:
        from ..params.cohort_io import default_cohort_dir

        cdir = spec["cohort"]
        root = default_cohort_dir() if cdir in (None, "default") else Path(str(cdir))
        out["cohort"] = sha256_path(root)
    return out


INPUT_WORDS = {"neckjax": "the neckjax version", "model": "the base model (parameter tables, --params)",
               "cohort": "the cohort's files"}


def _resume_mismatch(meta: dict, h: str, inputs: dict) -> str:
    """Why a sweep recorded as ``meta`` cannot be resumed with spec hash ``h`` and ``inputs`` ('' if it can)."""
    if meta.get("spec_hash") != h:
        return f"holds a different sweep (spec hash {meta.get('spec_hash')}, this spec {h})"
    old = meta.get("inputs")
    if not isinstance(old, dict):
        return "holds a sweep without input fingerprints (made by an older neckjax)"
    changed = [k for k in sorted(set(old) | set(inputs)) if old.get(k) != inputs.get(k)]
    if changed:
        return ("holds this sweep, but " + " and ".join(INPUT_WORDS.get(k, k) for k in changed)
                + " changed since it started (its rows would mix old and new inputs)")
    return ""


def run_sweep(base, spec: dict, out, log=None, max_chunks: int | None = None, devices=None, prefetch=None,
              force: bool = False, params=None) -> dict:
    """Run (or resume) a sweep into ``out``; returns a summary dict.

    ``out`` is claimed first (:func:`neckjax.core.outputs.claim_dir`): a directory holding other files
    is refused unless ``force``; a previous sweep is resumed when its spec and inputs
    (:func:`sweep_inputs`) are the same, else refused (``force``: its files are replaced).

    ``max_chunks``: stop after computing this many chunks (for tests; the sweep is resumable).
    ``devices``: the devices to shard over (default: all devices of all processes).
    ``prefetch``: a :func:`start_prefetch` of this spec on these devices, started earlier.
    ``params``: the parameter tables ``base`` was loaded from (default: the package's), for the
    coordinate ranges an impact is checked against (the ``warning`` column).
    In a multi-process run (``jax.distributed``) every process calls this with the same spec;
    process 0 alone reads and writes ``out``.
    """
    import jax
    import jax.numpy as jnp

    from ..core.files import write_text_atomic
    from ..core.outputs import claim_dir

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    out = Path(out)
    writer = jax.process_index() == 0
    od = claim_dir(out, "sweep", force) if writer else None  # before anything is built
    if od is not None:
        out = od.out
    t_start = time.perf_counter()
    dtype = jnp.float32 if spec.get("precision", "float64") == "float32" else jnp.float64
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise ValueError("float64 sweeps need jax_enable_x64 (the command line enables it)")
    impulses = bool(spec.get("impulses", True))
    mesh = device_mesh(devices)
    n_dev = mesh.devices.size
    h = spec_hash(spec)
    # a previous sweep in out: resumed only with the same spec and inputs (checked before anything is built)
    meta_path = out / "sweep.json"
    inputs = sweep_inputs(base, spec)
    from ..params.tables import coordinate_ranges

    ranges = coordinate_ranges(params, base.topology.coordinate_names)
    meta = None
    if writer:
        if od.resumable and meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text())
            except ValueError:
                meta = {}
            why = _resume_mismatch(meta, h, inputs) if isinstance(meta, dict) else "holds an unreadable sweep.json"
            if why and not force:
                raise ValueError(f"{out}: {why}; choose another --out, or pass --force to start it afresh")
            if why:
                od.start_afresh()
                meta = None
        od.open_in_place()
        if meta is None and od.resumable:  # a sweep's files without its sweep.json: nothing to resume
            od.start_afresh()
    # the program this spec ran last time loads in the background while the plan is built
    prefetch = prefetch or start_prefetch(spec, list(mesh.devices.flat))
    plan, _ = kept_plan(base, spec, log=log if writer else (lambda *a: None))
    impulses = impulses and plan.meta.get("source") == "cohort"  # scenarios have no impact plane
    n = plan.n_impacts
    lanes = spec.get("lanes", "auto")
    if lanes == "auto":
        lanes = AUTO_LANES.get(mesh.devices.flat[0].platform, AUTO_LANES["cpu"])
    auto = spec.get("chunk", "auto") == "auto"
    resumed = False
    if meta is not None:
        chunk, lanes, resumed = int(meta["chunk"]), int(meta["lanes"]), True
    elif auto:  # as many impacts per device as memory and MAX_AUTO_CHUNK allow, no more than the sweep needs
        budget, _ = memory_budget_bytes()
        slots = max(1, min(MAX_AUTO_CHUNK // n_dev, int(budget // _guess_bytes_per_impact(plan, dtype, impulses)),
                           math.ceil(n / n_dev)))
        chunk = slots * n_dev
    else:
        chunk = int(spec["chunk"])
    if jax.process_count() > 1:  # process 0 decides (it alone reads DIR)
        from jax.experimental import multihost_utils

        chunk, lanes, resumed = (int(x) for x in multihost_utils.broadcast_one_to_all(
            np.array([chunk, lanes, int(resumed)], dtype=np.int64)))
        resumed = bool(resumed)
    if chunk % n_dev:
        raise ValueError(f"chunk ({chunk}) must be a multiple of the number of devices ({n_dev})")
    from ..params.tables import check_memory, run_bytes

    n_out = int(plan.runs[0].scenario.ts.shape[-1])
    check_memory(run_bytes(base.topology, plan.options, n_out, chunk, np.dtype(dtype).itemsize),  # before compiling
                 f"sweep: a chunk of {chunk} impact(s) of {n_out} output samples")
    t0 = time.perf_counter()
    compiled, per_impact = compile_chunk(plan, chunk, dtype, mesh, impulses, lanes, prefetch)
    budget, budget_src = memory_budget_bytes()
    while (not resumed and auto and per_impact is not None and per_impact * (chunk // n_dev) > budget
           and chunk > n_dev):
        chunk = max(n_dev, (chunk // 2) // n_dev * n_dev)
        compiled, per_impact = compile_chunk(plan, chunk, dtype, mesh, impulses, lanes)
    t_compile = time.perf_counter() - t0
    n_chunks = math.ceil(n / chunk)
    if writer and not resumed:
        write_text_atomic(json.dumps({"spec_hash": h, "spec": spec, "inputs": inputs, "chunk": chunk, "lanes": lanes,
                                      "n_impacts": n, "n_chunks": n_chunks, "devices": n_dev,
                                      "processes": jax.process_count(), "precision": str(np.dtype(dtype)),
                                      "options": _options_dict(plan.options), "plan": plan.meta}, indent=1) + "\n",
                          meta_path)
        od.record("sweep.json")
    done = done_chunks(out, n_chunks, chunk, n) if writer else np.zeros(n_chunks, dtype=bool)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        done = np.asarray(multihost_utils.broadcast_one_to_all(done.astype(np.int32))).astype(bool)
    todo = [k for k in range(n_chunks) if not done[k]]
    if writer:
        mem = f", {per_impact / 2**20:.1f} MiB per impact ({budget_src})" if per_impact else ""
        log(f"sweep: {n} impacts in {n_chunks} chunk(s) of {chunk} over {n_dev} device(s), a queue of "
            f"{chunk // n_dev} on {lanes} lanes each "
            f"({jax.process_count()} process(es)), {np.dtype(dtype)}; "
            f"{'program loaded' if getattr(compiled, 'loaded', False) else 'compiled'} in {t_compile:.1f} s"
            f"{' (after loading in the background)' if getattr(compiled, 'prefetched', False) else ''}{mem}; "
            f"{int(done.sum())} chunk(s) already done")
    timing = []
    computed = 0
    # (point, run) -> solver steps: of this sweep's finished chunks, else of an earlier call of the spec
    seen = {**remembered_steps(h), **steps_on_disk(plan, out, n_chunks, done)} if writer else {}
    if plan.meta.get("source") == "cohort":  # before any is computed: the study's typical steps per condition
        from ..study.runs import TYPICAL_STEPS as prior
    else:
        prior = None
    t_loop = time.perf_counter()
    done_impacts = sum(min((k + 1) * chunk, n) - k * chunk for k in range(n_chunks) if done[k])
    for k in todo:
        if max_chunks is not None and computed >= max_chunks:
            break
        tc = time.perf_counter()
        indices = [k * chunk + j for j in range(chunk)]
        real = [i for i in indices if i < n]
        padded, order, counts = pack_queues(real, predicted_steps(plan, real, seen, prior),
                                            [plan.runs[plan.impact(i)[1]].condition for i in real], chunk, n_dev,
                                            lanes)
        if jax.process_count() > 1:  # process 0's order (it alone read the finished chunks' steps)
            from jax.experimental import multihost_utils

            order = np.asarray(multihost_utils.broadcast_one_to_all(order))
            counts = np.asarray(multihost_utils.broadcast_one_to_all(counts))
            padded = [int(i) for i in multihost_utils.broadcast_one_to_all(np.asarray(padded, dtype=np.int64))]
        m, s = chunk_inputs(plan, [padded[j] for j in order], dtype)
        res = to_host(compiled(to_global(m, mesh), to_global(s, mesh), to_global(counts, mesh)))
        n_real = len(real)
        back = np.argsort(order)
        res = jax.tree.map(lambda x, n_real=n_real: np.asarray(x)[back][:n_real], res)
        for i, steps in zip(real, res["num_steps"]):
            seen[plan.impact(i)] = int(steps)
        if writer:
            import pandas as pd

            from ..core.files import write_csv_atomic

            rows = rows_of_chunk(plan, real, res, impulses, ranges)
            write_csv_atomic(pd.DataFrame(rows), chunk_path(out, k))
            rebuild_table(out, n_chunks)
            od.record(str(chunk_path(out, k).relative_to(out)), "results.csv")
        wall = time.perf_counter() - tc
        computed += 1
        done_impacts += len(real)
        timing.append({"chunk": k, "impacts": len(real), "wall_s": wall, "impacts_per_s": len(real) / wall})
        if writer:
            el = time.perf_counter() - t_loop
            rate = sum(t["impacts"] for t in timing) / el
            eta = (n - done_impacts) / rate if rate > 0 else float("inf")
            log(f"sweep: chunk {k + 1}/{n_chunks}: {len(real)} impacts in {wall:.1f} s ({len(real) / wall:.2f} "
                f"impacts/s); {done_impacts}/{n} done ({100 * done_impacts / n:.0f} %), "
                f"{rate:.2f} impacts/s overall, ETA {_fmt_s(eta)}")
    complete = done_impacts == n
    if writer and computed:
        remember_steps(h, seen)  # the next call's queue costs
    if writer and n_chunks and not chunk_path(out, 0).parent.is_dir():
        chunk_path(out, 0).parent.mkdir(parents=True, exist_ok=True)
    if writer and complete and not (out / "results.csv").is_file():
        rebuild_table(out, n_chunks)
        od.record("results.csv")
    if writer and timing:
        import pandas as pd

        from ..core.files import write_csv_atomic

        tpath = out / "timing.csv"
        prev = pd.read_csv(tpath) if tpath.is_file() else None
        df = pd.DataFrame(timing)
        write_csv_atomic(pd.concat([prev, df], ignore_index=True) if prev is not None else df, tpath)
        od.record("timing.csv")
    return {"n_impacts": n, "chunk": chunk, "lanes": lanes, "n_chunks": n_chunks, "devices": n_dev, "complete": complete,
            "computed_chunks": computed, "compile_s": t_compile, "bytes_per_impact": per_impact,
            "wall_s": time.perf_counter() - t_start, "timing": timing}


def _options_dict(opt):
    import dataclasses

    return {k: (v if not isinstance(v, float) or math.isfinite(v) else str(v)) for k, v in dataclasses.asdict(opt).items()}


def _guess_bytes_per_impact(plan: Plan, dtype, impulses: bool) -> float:
    """A generous estimate before compiling: outputs and per-sample analysis intermediates."""
    t = plan.base_model.topology
    n_out = int(plan.runs[0].scenario.ts.shape[-1])
    n_state = 2 * t.n_dof + (len(t.muscle_names) if plan.options.muscles == "compliant" else 0)
    per_sample = 3 * n_state + 6 * (len(t.muscle_names) + len(t.ligament_names)) + 30 * len(t.body_names) * t.n_dof
    return 4.0 * n_out * per_sample * np.dtype(dtype).itemsize


# --- command line ------------------------------------------------------------------------------------


