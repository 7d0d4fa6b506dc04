"""The vector field's cost: compilation, operations and evaluation time, and a 300 ms batch.

    python benchmarks/bench_kernel.py --label NAME [--lanes 8] [--note TEXT]

For the neckjax that ``import neckjax`` finds (run it once per version to compare, one right
after the other on the same machine: this machine's speed drifts by up to 2x over an hour),
float64, the fixed-torso model with 72 rigid-tendon muscles and 80 rate-dependent ligaments
(``tests/data/twin/rigid_posterior.json`` with ligaments on):

- the vector field alone at 1 lane and vmapped over ``--lanes`` (the model, scenario and time as
  arguments, as in a solve, not constants folded into the program): compile time, the operations of
  the compiled program's entry computation (fusions, dots, copies, gathers and scatters inside
  fusions), and the mean time of an evaluation (300 calls);
- a profile of the vmapped vector field (``jax.profiler``, 100 evaluations): the time of its
  operations (XLA thunks) per evaluation, by kind: while loops (the mass-matrix elimination), layout
  copies and transposes, dots, gathers and scatters, other operations; and the ten dearest;
- the vector field's reverse-mode pullback: compile time;
- ``simulate_batch`` of ``--lanes`` impacts (m_rate x 0.5 ... ), 300 ms at rtol 1e-6: compile
  time, run time (a second call), solver steps and time per step.

Results go to ``benchmarks/results/bench_kernel_<label>.json``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
from machine_info import machine  # noqa: E402

import neckjax  # noqa: E402
from neckjax.model.build import scale_model  # noqa: E402
from neckjax.simulate import ode  # noqa: E402
from neckjax.simulate.scenario import build_scenario  # noqa: E402

HERE = Path(__file__).resolve().parent
OUT = HERE / "results"
CASE = HERE.parent / "tests" / "data" / "twin" / "rigid_posterior.json"


def program_ops(compiled) -> dict:
    """Operations of the entry computation of a compiled program, and gathers/scatters anywhere."""
    text = compiled.as_text()
    entry = text[text.index("ENTRY"):]
    ops = collections.Counter(re.findall(r"= (?:\([^=]*?\)|\S+) ([a-z][\w-]*)\(", entry))
    real = {k: v for k, v in ops.items() if k not in ("parameter", "constant", "bitcast", "get-tuple-element", "tuple")}
    return {"entry_ops": sum(real.values()), "fusions": ops.get("fusion", 0), "dots": ops.get("dot", 0),
            "copies": ops.get("copy", 0) + ops.get("transpose", 0), "while_loops": ops.get("while", 0),
            "gathers": text.count(" gather("), "scatters": text.count(" scatter("), "hlo_lines": text.count("\n")}


def timed_compile(fn, *args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


# profiler events that are not operations of the program (executors, thread pools, Python frames;
# and any name with a space, such as the runtime's "Handle input event recording")
NOT_OPS = ("ThunkExecutor", "ThreadpoolListener", "$", "PjitFunction", "CommonPjRt", "ParseArguments", "end: ")


def op_kind(name: str) -> str:
    """The kind of an XLA CPU thunk, from its name (``copy_bitcast_fusion.6``, ``dot.64``, ...)."""
    base = name.split(".")[0]
    if "gather" in base or "scatter" in base:
        return "gathers and scatters"
    if base.startswith(("copy", "transpose")):
        return "layout copies and transposes"
    if base.startswith(("dot", "ynn_fusion")):
        return "dots"
    return "other operations"


def profile_ops(compiled, *args, n=100) -> dict:
    """Time of the program's operations per call, by kind (:func:`op_kind`; everything a ``while``
    loop runs counts as the loop), from a ``jax.profiler`` trace of ``n`` calls. Profiling slows
    each operation, so the total is above an unprofiled call; the shares are what it says."""
    from jax.profiler import ProfileData

    jax.block_until_ready(compiled(*args))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            for _ in range(n):
                r = compiled(*args)
            jax.block_until_ready(r)
        data = ProfileData.from_file(str(next(Path(d).rglob("*.xplane.pb"))))
    kinds, ops = collections.Counter(), collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            loop_end = -1.0
            for e in sorted(line.events, key=lambda e: e.start_ns):
                if e.name.startswith(NOT_OPS) or " " in e.name or e.start_ns < loop_end:
                    continue  # (inside a loop: counted with it)
                if e.name.startswith("while"):
                    loop_end = e.start_ns + e.duration_ns
                    kind = "while loops"
                else:
                    kind = op_kind(e.name)
                kinds[kind] += e.duration_ns / 1e3 / n
                ops[e.name] += e.duration_ns / 1e3 / n
    return {"calls": n, "total_us": sum(kinds.values()), "by_kind_us": dict(kinds.most_common()),
            "dearest_us": dict(ops.most_common(10))}


def mean_call_s(compiled, *args, n=300):
    jax.block_until_ready(compiled(*args))
    t0 = time.perf_counter()
    for _ in range(n):
        r = compiled(*args)
    jax.block_until_ready(r)
    return (time.perf_counter() - t0) / n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--label", required=True, help="names the results file, e.g. a commit")
    p.add_argument("--lanes", type=int, default=8)
    p.add_argument("--note", default=None, help="what the version is, for RESULTS.md's list of versions")
    a = p.parse_args(argv)
    model = neckjax.load_model()
    spec = json.loads(CASE.read_text())
    spec["model"]["ligaments"] = True
    sc, opt, _ = build_scenario(model, spec)
    y0 = ode.initial_state(model, opt, sc)
    y0 = ode.State(q=y0.q, u=y0.u + 0.1, fiber=y0.fiber, torso=y0.torso)
    t = 0.04  # during the load
    res = {"label": a.label, "lanes": a.lanes, "date": datetime.now(timezone.utc).isoformat(timespec="minutes"),
           "machine": machine(), "xla_flags": os.environ.get("XLA_FLAGS", "")}
    if a.note:
        res["note"] = a.note
    try:
        res["commit"] = subprocess.run(["git", "-C", str(Path(neckjax.__file__).parent), "rev-parse", "--short",
                                        "HEAD"], capture_output=True, text=True).stdout.strip() or None
    except OSError:
        res["commit"] = None

    # the model, scenario and time are arguments, as in a solve (a batch of models): closed over,
    # XLA would fold the constant parts of the evaluation away
    vf = lambda y, m, s, t: ode.vector_field(t, y, (m, s, opt))  # noqa: E731
    t = jnp.asarray(t)
    c1, s1 = timed_compile(vf, y0, model, sc, t)
    lane_args = (ode.stack([y0] * a.lanes), ode.stack([scale_model(model, {"m_rate": 0.5 + 0.1 * k})
                                                       for k in range(a.lanes)]),
                 ode.stack([sc] * a.lanes), t + 1e-4 * jnp.arange(a.lanes))
    cn, sn = timed_compile(jax.vmap(vf), *lane_args)
    res["vector_field"] = {"compile_s": s1, "eval_us": 1e6 * mean_call_s(c1, y0, model, sc, t), "ops": program_ops(c1),
                           "lanes_compile_s": sn, "lanes_eval_us": 1e6 * mean_call_s(cn, *lane_args),
                           "lanes_ops": program_ops(cn), "lanes_profile": profile_ops(cn, *lane_args)}

    def pullback(m, y):
        out, pull = jax.vjp(lambda m, y: ode.vector_field(t, y, (m, sc, opt)), m, y)
        return pull(out)

    _, sv = timed_compile(pullback, model, y0)
    res["pullback"] = {"compile_s": sv}

    ms = ode.stack([scale_model(model, {"m_rate": 0.5 + 0.1 * k}) for k in range(a.lanes)])
    ss = ode.stack([sc] * a.lanes)
    t0 = time.perf_counter()
    sim = ode.simulate_batch.lower(ms, ss, opt, True).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(ode.simulate_batch(ms, ss, opt, True))
    t0 = time.perf_counter()
    tr = jax.block_until_ready(ode.simulate_batch(ms, ss, opt, True))
    run_s = time.perf_counter() - t0
    del sim
    steps = int(tr.num_steps.max())
    res["batch"] = {"compile_s": compile_s, "run_s": run_s, "steps_max": steps, "ms_per_step": 1e3 * run_s / steps,
                    "failed": int((tr.result != 0).sum())}
    OUT.mkdir(exist_ok=True)
    path = OUT / f"bench_kernel_{a.label}.json"
    path.write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps({k: res[k] for k in ("vector_field", "pullback", "batch")}, indent=1))
    print(f"wrote {path.relative_to(HERE.parent)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
