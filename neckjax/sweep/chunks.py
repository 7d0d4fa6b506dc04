"""Compiling a chunk's kernel, the memory it may use, and the solver steps expected of each impact."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..batch.lanes import make_kernel, to_global
from .plan import Plan, chunk_inputs

MAX_AUTO_CHUNK = 64

MEMORY_FRACTION = 0.5  # of the memory available (host: MemAvailable; GPU: the device's limit)


def memory_budget_bytes() -> tuple[int, str]:
    """(bytes usable by one chunk per device, where the number comes from)."""
    import jax

    d = jax.local_devices()[0]
    stats = None
    try:
        stats = d.memory_stats()
    except Exception:  # noqa: BLE001  (backends without memory statistics)
        stats = None
    if stats and stats.get("bytes_limit"):
        return int(MEMORY_FRACTION * stats["bytes_limit"]), f"{d.platform} bytes_limit"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
                return int(MEMORY_FRACTION * avail / len(jax.local_devices())), "host MemAvailable"
    except OSError:
        pass
    return 2 ** 31, "assumed 2 GiB"


_COMPILED: dict = {}  # compiled kernels of this process, by everything that shapes them


def compile_chunk(plan: Plan, chunk: int, dtype, mesh, impulses: bool, lanes: int, prefetch=None):
    """Lower and compile the kernel for a chunk size (or take the program ``prefetch`` loaded,
    :class:`neckjax.core.executables.Prefetch`); returns (compiled, bytes per impact or None)."""
    import jax

    idx = [i % plan.n_impacts for i in range(chunk)]
    m, s = chunk_inputs(plan, idx, dtype)
    ts = np.asarray(plan.runs[0].scenario.ts)
    key = (plan.options, tuple(d.id for d in mesh.devices.flat), impulses, ts.tobytes(), ts.dtype.str, chunk, lanes,
           np.dtype(dtype).str, jax.tree.structure((m, s)), tuple(x.shape for x in jax.tree.leaves((m, s))))
    if key not in _COMPILED:
        from ..core.executables import compile_cached

        kernel = make_kernel(plan.options, mesh, impulses, ts, lanes)
        disk_key = f"sweep queue kernel|{plan.options!r}|{impulses}|{ts.tobytes().hex()}|{ts.dtype.str}|{lanes}"
        counts = np.full(mesh.devices.size, chunk // mesh.devices.size, dtype=np.int32)
        _COMPILED[key] = compile_cached(kernel, (to_global(m, mesh), to_global(s, mesh), to_global(counts, mesh)),
                                        disk_key, list(mesh.devices.flat), prefetch=prefetch)
    compiled = _COMPILED[key]
    per = None
    try:
        ma = compiled.memory_analysis()
        if ma is not None:
            total = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
            per = total / max(1, chunk // mesh.devices.size)  # per device
    except Exception:  # noqa: BLE001  (memory analysis is not offered everywhere)
        per = None
    return compiled, per


# --- which impact runs in which lane ---------------------------------------------------------------

def predicted_steps(plan: Plan, indices, seen: dict, prior: dict | None = None) -> list:
    """Solver steps expected of each impact: those of its base run at the nearest scale point
    already computed (``seen``: (point, run) -> steps), else ``prior[condition]``, else None."""
    by_run: dict = {}
    for (p, r), steps in seen.items():
        by_run.setdefault(r, []).append((p, steps))
    out = []
    for i in indices:
        p, r = plan.impact(int(i))
        near = min(by_run.get(r, []), key=lambda ps: (abs(ps[0] - p), ps[0]), default=None)
        guess = (prior or {}).get(plan.runs[r].condition) if near is None else near[1]
        out.append(None if guess is None else float(guess))
    return out

