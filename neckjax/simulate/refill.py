"""Many adaptive solves on a few vmapped lanes, each lane taking the next run when its own ends.

Under ``vmap`` diffrax's solver loop is one ``while_loop`` whose body steps every lane until the
slowest lane is done, so a group of runs costs as many steps as its dearest member needs, times
its width. Here the runs wait in a queue: ``lanes`` lanes step together, and whenever one of them
finishes its run (t1 reached or the step budget spent) its outputs are written and it starts the
next run of the queue. Work is then wasted only at the end of the queue, when lanes run dry.

Every numerical part is diffrax's: the solver's ``init`` / ``step`` and dense interpolation, the
step-size controller's ``init`` / ``adapt_step_size``, the same bookkeeping as diffrax's loop
(``diffrax._integrate.loop``: NaN errors made infinite, t1 clipping within 100 ulp, outputs at
``ts`` interpolated inside each accepted step). Only the loop around them is written here,
because diffrax's own loop cannot hand a lane a new run. A run's arithmetic is that of one lane
of a vmapped group of width ``lanes``: it depends on that width only, not on the other runs, on
its place in the queue or on the lane it lands in, and its trajectory equals that of
``simulate_batch`` at the same width bit for bit (both tested, ``tests/test_sweep.py``).
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .ode import Options, initial_state, make_solver, vector_field


class _Lane(eqx.Module):
    """The state of one lane's current run (a leading lane axis in the loop)."""

    y: object  # simulate.State
    tprev: jax.Array
    tnext: jax.Array
    solver_state: object
    controller_state: object
    num_steps: jax.Array


def _clip_floor(t1):
    """t1 less 100 ulp: a next step ending beyond it is clipped to t1 (as diffrax does)."""
    f = t1
    for _ in range(100):
        f = jnp.nextafter(f, jnp.asarray(-jnp.inf, f.dtype))
    return f


def integrate_queue(models, scenarios, options: Options, lanes: int, ts, n_run=None):
    """Integrate ``n`` runs (models and scenarios stacked along a leading axis, one output grid
    ``ts``, a numpy array: t0 = ts[0], t1 = ts[-1]) on ``lanes`` vmapped lanes.

    Returns ``(ys, ts_saved, result, num_steps)``: the states at ``ts`` (a ``State`` with leading
    axes (n, len(ts)); +inf where a run stopped before that time, as diffrax fills them),
    ``ts_saved`` (n, len(ts)) likewise, ``result`` per run (0 successful, 1 step budget spent) and
    ``num_steps`` (accepted and rejected, diffrax's ``num_steps``). ``n_run`` (default n; may be
    traced): only the first ``n_run`` runs are integrated, the rest are left as padding (inf,
    result 0, 0 steps). Forward mode only.
    """
    ts_np = np.asarray(ts)
    n = jax.tree.leaves(scenarios)[0].shape[0]
    lanes = int(lanes)  # fixed, even with fewer runs: the width shapes the arithmetic
    n_run = n if n_run is None else n_run
    solver = make_solver(options.solver)
    term = diffrax.ODETerm(vector_field)
    m_arr, m_static = eqx.partition(models, eqx.is_array)
    s_arr, s_static = eqx.partition(scenarios, eqx.is_array)
    dtype = jnp.result_type(*[x for x in jax.tree.leaves(s_arr) if jnp.issubdtype(x.dtype, jnp.floating)])
    ts = jnp.asarray(ts_np, dtype)
    n_out = ts.shape[0]
    t0, t1 = ts[0], ts[-1]
    t1_floor = _clip_floor(t1)
    error_order = solver.error_order(term)

    def args_of(m, s):
        model, scenario = eqx.combine(m, m_static), eqx.combine(s, s_static)
        return model, eqx.tree_at(lambda x: x.ts, scenario, ts), options

    def start(m, s) -> _Lane:
        args = args_of(m, s)
        y0 = initial_state(args[0], options, args[1])
        tnext, cstate = options.controller(args[1]).init(term, t0, t1, y0, options.dt0, args, solver.func,
                                                         error_order)
        tnext = jnp.minimum(tnext, t1)
        sstate = solver.init(term, t0, tnext, y0, args)
        return _Lane(y=y0, tprev=t0, tnext=jnp.asarray(tnext, dtype), solver_state=sstate,
                     controller_state=jax.tree.map(jnp.asarray, cstate), num_steps=jnp.asarray(0, jnp.int32))

    def step(m, s, lane: _Lane):
        args = args_of(m, s)
        y, y_error, dense_info, sstate, _ = solver.step(term, lane.tprev, lane.tnext, lane.y, args,
                                                        lane.solver_state, False)
        y_error = jax.tree.map(lambda x: jnp.where(jnp.isnan(x), jnp.inf, x), y_error)
        # the controller keeps its step times (load_breakpoints) in its state, not in itself
        keep, tprev, tnext, _, cstate, _ = options.controller(args[1]).adapt_step_size(
            lane.tprev, lane.tnext, lane.y, y, args, y_error, error_order, lane.controller_state)
        tprev = jnp.minimum(tprev, t1)
        tnext = jnp.where(tnext > t1_floor, jnp.where(keep, t1, tprev + 0.5 * (t1 - tprev)), tnext)
        kept = lambda a, b: jnp.where(keep, a, b)  # noqa: E731
        new = _Lane(y=jax.tree.map(kept, y, lane.y), tprev=tprev, tnext=tnext,
                    solver_state=jax.tree.map(kept, sstate, lane.solver_state),
                    controller_state=jax.tree.map(jnp.asarray, cstate), num_steps=lane.num_steps + 1)
        return new, keep, dense_info

    def interpolate(dense_info, ta, tb, t):
        return solver.interpolation_cls(t0=ta, t1=tb, **dense_info).evaluate(t)

    take = lambda tree, k: jax.tree.map(lambda x: x[k], tree)  # noqa: E731
    select = lambda p, a, b: jax.tree.map(  # noqa: E731
        lambda x, y: jnp.where(p.reshape(p.shape + (1,) * (x.ndim - 1)), x, y), a, b)
    y_struct = jax.eval_shape(lambda m, s: start(m, s).y, take(m_arr, 0), take(s_arr, 0))
    out0 = (jax.tree.map(lambda a: jnp.full((n, n_out) + a.shape, jnp.inf, a.dtype), y_struct),
            jnp.full((n, n_out), jnp.inf, dtype), jnp.zeros((n,), jnp.int32), jnp.zeros((n,), jnp.int32))

    def refill(carry, want):
        """Lanes in ``want`` take the next runs of the queue (or go idle when it is empty)."""
        lane_k, lm, ls, lane, active, save_i, nxt, out = carry
        new_k = nxt + jnp.cumsum(want, dtype=jnp.int32) - 1
        get = want & (new_k < n_run)
        k = jnp.clip(new_k, 0, n - 1)
        fm, fs = take(m_arr, k), take(s_arr, k)
        fresh = jax.vmap(start)(fm, fs)
        return (jnp.where(get, new_k, lane_k), select(get, fm, lm), select(get, fs, ls), select(get, fresh, lane),
                jnp.where(want, get, active), jnp.where(get, 0, save_i), nxt + jnp.sum(get, dtype=jnp.int32), out)

    def body(carry):
        lane_k, lm, ls, lane, active, save_i, nxt, out = carry
        new, keep, dense = jax.vmap(step)(lm, ls, lane)
        ys, tss, res, steps = out

        # outputs at the ts inside the accepted step [lane.tprev, lane.tnext] (diffrax's save_ts)
        def need(i):
            return active & keep & (i < n_out) & (ts[jnp.minimum(i, n_out - 1)] <= lane.tnext)

        def save(c):
            i, ys, tss = c
            nd = need(i)
            j = jnp.minimum(i, n_out - 1)
            t = ts[j]
            y = jax.vmap(interpolate)(dense, lane.tprev, lane.tnext, t)
            row = jnp.where(nd, lane_k, n)  # out of range: dropped
            ys = jax.tree.map(lambda o, v: o.at[row, j].set(v, mode="drop"), ys, y)
            return i + nd.astype(jnp.int32), ys, tss.at[row, j].set(t, mode="drop")

        save_i, ys, tss = jax.lax.while_loop(lambda c: jnp.any(need(c[0])), save, (save_i, ys, tss))
        done = active & ((new.tprev >= t1) | (new.num_steps >= options.max_steps))
        row = jnp.where(done, lane_k, n)
        res = res.at[row].set(jnp.where(new.tprev >= t1, 0, 1).astype(jnp.int32), mode="drop")
        steps = steps.at[row].set(new.num_steps.astype(jnp.int32), mode="drop")
        carry = (lane_k, lm, ls, new, active, save_i, nxt, (ys, tss, res, steps))
        return jax.lax.cond(jnp.any(done), refill, lambda c, w: c, carry, done)

    lane0 = jax.vmap(start)(take(m_arr, jnp.zeros(lanes, jnp.int32)), take(s_arr, jnp.zeros(lanes, jnp.int32)))
    carry = (jnp.zeros(lanes, jnp.int32), take(m_arr, jnp.zeros(lanes, jnp.int32)),
             take(s_arr, jnp.zeros(lanes, jnp.int32)), lane0, jnp.zeros(lanes, bool), jnp.zeros(lanes, jnp.int32),
             jnp.asarray(0, jnp.int32), out0)
    carry = refill(carry, jnp.ones(lanes, bool))
    carry = jax.lax.while_loop(lambda c: jnp.any(c[4]), body, carry)
    ys, tss, res, steps = carry[-1]
    return ys, tss, res, steps
