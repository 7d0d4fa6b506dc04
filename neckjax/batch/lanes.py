"""Stacked impacts integrated as one queue per device on vmapped lanes: the sharded kernel, the queue
order, the device mesh."""

from __future__ import annotations

import numpy as np

AUTO_LANES = {"cpu": 8, "gpu": 128, "cuda": 128, "rocm": 128, "tpu": 128}  # impacts per vmapped group


def cast(tree, dtype):
    """Cast every floating array leaf of a pytree (model, scenario) to ``dtype``."""
    import jax
    import jax.numpy as jnp

    def f(x):
        if isinstance(x, (jax.Array, np.ndarray)) and jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype=dtype)
        return x

    return jax.tree.map(f, tree)


# what analyse_run (default moment arms) reads of the analysis samples; the rest stays on the device
IMPULSE_SAMPLE_KEYS = ("theta", "omega", "alpha", "acc", "H_chain", "M_external", "M_gravity", "ma_muscle_rigid",
                       "ma_ligament_rigid", "muscle_active", "muscle_passive", "ligament_force")


def summarise_one(model, scenario, traj, options, impulses: bool):
    """Outputs of one impact (jax): status, steps, peaks, and the samples the impulses need."""
    import jax
    import jax.numpy as jnp

    from ..analysis.metrics import sample

    smp = jax.vmap(sample, in_axes=(None, None, None, 0, 0, 0, 0))(model, scenario, options, traj.ts, traj.q,
                                                                     traj.u, traj.fiber)
    th = jnp.unwrap(smp["theta"], axis=0)
    d = jnp.abs(th - th[:1])
    peaks = jnp.stack([jnp.max(d[:, 2]), jnp.max(d[:, 0]),
                       jnp.max(jnp.linalg.norm(smp["omega"], axis=-1)),
                       jnp.max(jnp.linalg.norm(smp["alpha"], axis=-1)),
                       jnp.max(jnp.linalg.norm(smp["acc"], axis=-1))])
    # the coordinates' extremes, checked against the model's ranges on the host (rows_of_chunk)
    out = {"peaks": peaks, "result": traj.result, "num_steps": traj.num_steps,
           "q_min": jnp.min(traj.q, axis=0), "q_max": jnp.max(traj.q, axis=0)}
    if impulses:
        out["samples"] = {k: smp[k] for k in IMPULSE_SAMPLE_KEYS}
    return out


def summarise(model, scenario, traj, options, impulses: bool):
    """:func:`summarise_one` over a batch (leading axis of every argument)."""
    import jax

    return jax.vmap(lambda m, s, t: summarise_one(m, s, t, options, impulses))(model, scenario, traj)


TRAJECTORY_FIELDS = ("ts", "q", "u", "fiber", "result", "num_steps")


def make_kernel(options, mesh, impulses: bool, ts, lanes: int, trajectories: bool = False):
    """jit(shard_map(integrate + summarise)) over the mesh's ``batch`` axis (``trajectories``: the
    solutions themselves, as a dict of :data:`TRAJECTORY_FIELDS`, instead of the summaries).

    The kernel takes ``(models, scenarios, counts)``: each device integrates the first
    ``counts[d]`` impacts of its shard (the rest are padding, never integrated) as one queue on
    ``lanes`` vmapped lanes (:func:`neckjax.simulate.refill.integrate_queue`: a lane that finishes an
    impact takes the next). The vectorised code depends on the lane width (XLA reduces in a
    different order at another batch size, and this stability-limited solve turns last-bit
    differences into other step decisions), so a fixed width is what makes an impact's result
    independent of the chunk size, its place in the queue, the number of devices and of processes.
    The output times ``ts`` (shared by every impact of a sweep) are a compile-time constant.
    """
    import jax
    import jax.numpy as jnp
    from jax.sharding import PartitionSpec as P

    from ..simulate.ode import Trajectory

    ts = np.asarray(ts)

    def local(models, scenarios, counts):
        from ..simulate.refill import integrate_queue  # (and diffrax) when traced, not for a stored program

        ys, ts_saved, result, num_steps = integrate_queue(models, scenarios, options, lanes, ts, n_run=counts[0])
        traj = Trajectory(ts=ts_saved, q=ys.q, u=ys.u, fiber=ys.fiber, result=result, num_steps=num_steps)
        if trajectories:  # (empty fields, e.g. rigid tendons' fiber states, are left out)
            return {f: getattr(traj, f) for f in TRAJECTORY_FIELDS if getattr(traj, f).size}
        # summarised in batches of the lane width, the last one filled up with copies of the first
        # impact: lax.map would do a remainder in a batch of another width, which rounds differently
        # (an impact's peaks then depended on its place in the chunk; found 2026-12-17)
        n_slot = jax.tree.leaves(scenarios)[0].shape[0]
        fill = -n_slot % lanes
        grow = lambda x: jnp.concatenate([x, jnp.repeat(x[:1], fill, axis=0)])  # noqa: E731
        out = jax.lax.map(lambda a: summarise_one(*a, options, impulses),
                          jax.tree.map(grow, (models, scenarios, traj)), batch_size=lanes)
        return jax.tree.map(lambda x: x[:n_slot], out)

    return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(P("batch"), P("batch"), P("batch")),
                                 out_specs=P("batch"), check_vma=False))  # no collectives inside


def device_mesh(devices=None):
    """A one-axis mesh ``batch`` over ``devices`` (default: every device of every process)."""
    import jax

    devices = list(devices or jax.devices())
    return jax.make_mesh((len(devices),), ("batch",), devices=devices)


def to_global(tree, mesh):
    """Host arrays (the whole batch, identical in every process) -> arrays sharded over the mesh."""
    import jax
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    sharding = NamedSharding(mesh, P("batch"))
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx]), tree)


def to_host(tree):
    import jax

    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def queue_order(costs, keys, n_dev: int, slots: int, lanes: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``(order, counts)``: the chunk slot of every impact (``order[pos]`` = index into ``costs``)
    and the number of impacts each device integrates.

    Each device holds ``slots`` positions and integrates its impacts as one queue on ``lanes``
    lanes (:func:`neckjax.simulate.refill.integrate_queue`: the first ``lanes`` impacts start at once, a
    lane that finishes takes the next, lanes finishing together in lane order), so a device takes
    as long as its busiest lane. With ``costs`` (predicted solver steps, None where unknown), the
    impacts are shared out dearest first, each to the device with the least work and room, then
    swapped between the busiest and the idlest device while that evens their work out; each
    device queues its impacts dearest first, then exchanges two places of its queue while that
    lets its lanes finish sooner (:func:`_lane_finish`: the busiest lane first, then the next).
    Without any costs, ``keys`` (e.g. the condition) gather like impacts together and the devices
    take turns. Positions beyond ``len(costs)`` impacts are padding: they come last on their
    device and are not integrated (``counts``). The order does not change any impact's result,
    only the lane width shapes the vectorised code (tested).
    """
    n = len(keys)
    if n > n_dev * slots:
        raise ValueError(f"{n} impacts do not fit {n_dev} devices x {slots} slots")
    known = [c for c in costs if c is not None]
    if known:
        fill = float(np.mean(known))
        c = np.array([fill if x is None else x for x in costs], dtype=float)
        queues = [_order_queue(sorted(q, key=lambda j: (-c[j], j)), c, lanes) for q in _split_devices(c, n_dev, slots)]
    else:
        load, queues = [0] * n_dev, [[] for _ in range(n_dev)]
        for j in sorted(range(n), key=lambda j: (keys[j], j)):
            d = min((d for d in range(n_dev) if len(queues[d]) < slots), key=lambda d: (load[d], d))
            queues[d].append(j)
            load[d] += 1
    counts = np.array([len(q) for q in queues], dtype=np.int32)
    pad = iter(range(n, n_dev * slots))
    order = [j for q in queues for j in q + [next(pad) for _ in range(slots - len(q))]]
    return np.array(order, dtype=np.int64), counts


def _split_devices(c: np.ndarray, n_dev: int, slots: int) -> list:
    """Impacts of costs ``c`` shared out over ``n_dev`` devices of ``slots`` places each: dearest
    first to the device with the least work and room, then one-for-one swaps (or moves into a free
    place) between the busiest and the idlest device while they even the two out."""
    work, devs = np.zeros(n_dev), [[] for _ in range(n_dev)]
    for j in sorted(range(len(c)), key=lambda j: (-c[j], j)):
        d = min((d for d in range(n_dev) if len(devs[d]) < slots), key=lambda d: (work[d], d))
        devs[d].append(j)
        work[d] += c[j]
    for _ in range(4 * len(c) if len(c) <= 256 else 0):  # quadratic per swap: small chunks only
        hi, lo = int(np.argmax(work)), int(np.argmin(work))
        gap, best = work[hi] - work[lo], None
        for x in devs[hi]:
            for y in devs[lo] + ([None] if len(devs[lo]) < slots else []):
                delta = c[x] - (0.0 if y is None else c[y])
                if 0 < delta < gap and (best is None or abs(gap - 2 * delta) < best[0]):
                    best = (abs(gap - 2 * delta), x, y)
        if best is None:
            break
        _, x, y = best
        devs[hi].remove(x)
        devs[lo].append(x)
        work[hi] += (0.0 if y is None else c[y]) - c[x]
        work[lo] += c[x] - (0.0 if y is None else c[y])
        if y is not None:
            devs[lo].remove(y)
            devs[hi].append(y)
    return devs


def _lane_finish(queue, c: np.ndarray, lanes: int) -> tuple:
    """When each lane finishes ``queue`` (costs ``c``), latest first: the first ``lanes`` impacts
    start at once, a lane that finishes takes the next, lanes finishing together in lane order."""
    import heapq

    free = [(0.0, k) for k in range(lanes)]
    for j in queue:
        t, k = heapq.heappop(free)
        heapq.heappush(free, (t + c[j], k))
    return tuple(sorted((t for t, _ in free), reverse=True))


def _order_queue(queue: list, c: np.ndarray, lanes: int, passes: int = 10) -> list:
    """``queue`` with two places exchanged at a time while that makes its lanes finish sooner
    (the later finishes compared first, :func:`_lane_finish`); queues longer than 64 stay as
    they are (the search is cubic in the length)."""
    q, n = list(queue), len(queue)
    if n > 64 or n <= lanes:
        return q
    best = _lane_finish(q, c, lanes)
    for _ in range(passes):
        better = False
        for i in range(n):
            for j in range(i + 1, n):
                if c[q[i]] == c[q[j]]:
                    continue
                q[i], q[j] = q[j], q[i]
                f = _lane_finish(q, c, lanes)
                if f < best:
                    best, better = f, True
                else:
                    q[i], q[j] = q[j], q[i]
        if not better:
            break
    return q


def pack_queues(items: list, costs: list, keys: list, chunk: int, n_dev: int, lanes: int = 1):
    """``(padded, order, counts)``: ``items`` filled up to ``chunk`` with copies of the last one
    (padding, not integrated), and the slot order and per-device counts of :func:`queue_order`,
    so that slot ``pos`` holds ``padded[order[pos]]``."""
    order, counts = queue_order(list(costs), list(keys), n_dev, chunk // n_dev, lanes)
    return list(items) + [items[-1]] * (chunk - len(items)), order, counts


class LanesPlan:
    """What :func:`integrate_lanes` compiles and runs: ``spec`` = ``(kernel, args, key)`` for
    :func:`neckjax.core.executables.compile_cached` on ``devices``; :meth:`finish` runs the
    compiled kernel and returns the trajectories in the input order."""

    def __init__(self, kernel, args, key, devices, order, n):
        self.spec, self.devices, self._order, self._n = (kernel, args, key), devices, order, n

    def finish(self, program) -> dict:
        import jax

        out = jax.device_get(program(*self.spec[1]))
        back = np.argsort(self._order)
        out = {k: np.asarray(v)[back][:self._n] for k, v in out.items()}
        if "fiber" not in out:
            out["fiber"] = np.zeros(out["q"].shape[:2] + (0,), dtype=out["q"].dtype)
        return out


def plan_lanes(models, scenarios, options, keys, costs=None, lanes: int | None = None, devices=None) -> LanesPlan:
    """The kernel, arguments and queue order of :func:`integrate_lanes` (same arguments), not yet
    compiled."""
    import jax

    devices = list(devices or jax.local_devices())
    mesh = device_mesh(devices)
    n = len(keys)
    lanes = lanes or AUTO_LANES.get(devices[0].platform, AUTO_LANES["cpu"])
    chunk = -(-n // len(devices)) * len(devices)
    padded, order, counts = pack_queues(list(range(n)), list(costs) if costs is not None else [None] * n,
                                        list(keys), chunk, len(devices), lanes)
    rows = np.asarray([padded[j] for j in order])
    take = lambda x: np.asarray(x)[rows]  # noqa: E731
    args = (to_global(jax.tree.map(take, models), mesh), to_global(jax.tree.map(take, scenarios), mesh),
            to_global(counts, mesh))
    ts = np.asarray(scenarios.ts[0])
    kernel = make_kernel(options, mesh, False, ts, lanes, trajectories=True)
    key = f"trajectory queue kernel|{options!r}|{ts.tobytes().hex()}|{lanes}"
    return LanesPlan(kernel, args, key, devices, order, n)


def integrate_lanes(models, scenarios, options, keys, costs=None, lanes: int | None = None, devices=None):
    """Integrate stacked runs (models and scenarios along a leading axis, one output grid) as
    one queue per device on ``lanes`` lanes, shared out by ``costs`` / ``keys``
    (:func:`queue_order`) over ``devices`` (default: the local devices); the trajectories (numpy,
    a dict of :data:`TRAJECTORY_FIELDS`) come back in the input order. As in a sweep, a run's
    result depends on the lane width only, not on the other runs, their order or the number of
    devices."""
    from ..core.executables import compile_cached

    plan = plan_lanes(models, scenarios, options, keys, costs, lanes, devices)
    return plan.finish(compile_cached(*plan.spec, plan.devices))
