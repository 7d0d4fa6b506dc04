"""Reverse mode through an adaptive explicit Runge-Kutta solve by replaying its accepted steps.

diffrax's ``RecursiveCheckpointAdjoint`` differentiates the whole solver loop: every iteration,
rejected trial steps and step-size control included, is run again and pulled back. Here the
forward pass is diffrax's solve, which also records the time and state after every accepted step;
the backward pass walks those steps from the last to the first and pulls the output cotangents
back through each step alone (``solver.step`` from the recorded state, over the recorded times)
and through the dense-output interpolation of the outputs that fall in it.

This is the exact derivative of the discrete forward solution, the same one the checkpointed
adjoint computes: diffrax's PID controller stops gradients through the step sizes, so the step
times are constants of the solution, rejected trials leave the state unchanged, and what remains
is the chain of accepted steps. A first-same-as-last stage (Tsit5, Dopri5) is recomputed at the
recorded state as a forward evaluation; its cotangent is handed to the step that produced it.

    ts, ys, result, stats = replay_solve((model, scenario), solve=..., vector_field=..., initial=...,
                                     solver=..., args_extra=options)

``solve(model, scenario, saveat)`` runs diffrax and returns its ``Solution``; ``initial(model,
scenario)`` the initial state; ``vector_field(t, y, (model, scenario, args_extra))``. Only
explicit Runge-Kutta solvers are supported (an implicit step's root find is not replayed), and
the output times ``scenario.ts`` (which fix t0 and t1) are constants: differentiating with respect
to them raises.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp


def _zeros_for_none(grad, like):
    return jax.tree.map(lambda g, x: g if g is not None or x is None else jnp.zeros_like(x), grad, like,
                        is_leaf=lambda g: g is None)


def _add(a, b):
    return jax.tree.map(lambda x, y: x + y, a, b)


def _fsal(solver) -> bool:
    return bool(solver.tableau.fsal)


@eqx.filter_custom_vjp
def replay_solve(vjp_arg, *, solve, vector_field, initial, solver, args_extra):
    """(ts, ys at the scenario's output times, result, stats) of ``solve``; see the module text."""
    model, scenario = vjp_arg
    sol = solve(model, scenario, diffrax.SaveAt(ts=scenario.ts))
    return sol.ts, sol.ys, sol.result, sol.stats


@replay_solve.def_fwd
def _fwd(perturbed, vjp_arg, *, solve, vector_field, initial, solver, args_extra):
    model, scenario = vjp_arg
    if perturbed[1].ts:
        raise ValueError("the replay adjoint treats the output times as constants; differentiate with respect "
                         "to them with adjoint='checkpoint'")
    saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=scenario.ts), diffrax.SubSaveAt(t0=True, steps=True)])
    sol = solve(model, scenario, saveat)
    ys, steps_y = sol.ys
    residuals = (sol.ts[1], steps_y, sol.stats["num_accepted_steps"])
    return (sol.ts[0], ys, sol.result, sol.stats), residuals


@replay_solve.def_bwd
def _bwd(residuals, grad_obj, perturbed, vjp_arg, *, solve, vector_field, initial, solver, args_extra):
    step_t, step_y, n_steps = residuals
    diff, nondiff = eqx.partition(vjp_arg, perturbed)
    ts = vjp_arg[1].ts
    y_like = jax.tree.map(lambda a: a[0], step_y)
    ys_like = jax.tree.map(lambda a: jnp.zeros(ts.shape + a.shape, a.dtype), y_like)
    ys_bar = _zeros_for_none(grad_obj[1], ys_like)
    term = diffrax.ODETerm(vector_field)
    fsal = _fsal(solver)

    def full_args(d):
        m, s = eqx.combine(d, nondiff)
        return (m, s, args_extra)

    def f(d, t, y):
        return vector_field(t, y, full_args(d))

    def step(d, t0, t1, y0, k1):
        state = (False, k1) if fsal else None
        y1, _, dense, new_state, _ = solver.step(term, t0, t1, y0, full_args(d), state, False)
        return y1, (new_state[1] if fsal else None), dense

    def outputs_bar(t0, t1, dense, lo, hi):
        """Cotangent of the step's dense information from the outputs ts[lo:hi] it interpolates."""
        def evaluate(dd, t):
            return solver.interpolation_cls(t0=t0, t1=t1, **dd).evaluate(t)

        def body(c):
            j, acc = c
            _, pull = jax.vjp(lambda dd: evaluate(dd, ts[j]), dense)
            (g,) = pull(jax.tree.map(lambda a: a[j], ys_bar))
            return j + 1, _add(acc, g)

        zero = jax.tree.map(jnp.zeros_like, dense)
        return jax.lax.while_loop(lambda c: c[0] < hi, body, (lo, zero))[1]

    def body(c):
        n, y_bar, k_bar, d_bar = c
        t0, t1 = step_t[n], step_t[n + 1]
        y0 = jax.tree.map(lambda a: a[n], step_y)
        k1 = f(diff, t0, y0) if fsal else None
        (y1, k_last, dense), pull = jax.vjp(lambda d, y, k: step(d, t0, t1, y, k), diff, y0, k1)
        lo = jnp.where(n == 0, 0, jnp.searchsorted(ts, t0, side="right"))
        hi = jnp.searchsorted(ts, t1, side="right")
        dense_bar = outputs_bar(t0, t1, dense, lo, hi)
        g_d, g_y, g_k = pull((y_bar, k_bar, dense_bar))
        return n - 1, g_y, g_k, _add(d_bar, g_d)

    zero_y = jax.tree.map(jnp.zeros_like, y_like)
    zero_d = jax.tree.map(jnp.zeros_like, diff)
    k_zero = zero_y if fsal else None
    carry = (n_steps - 1, zero_y, k_zero, zero_d)
    _, y_bar, k_bar, d_bar = jax.lax.while_loop(lambda c: c[0] >= 0, body, carry)
    if fsal:  # the first step's first stage, f(t0, y0)
        _, pull = jax.vjp(lambda d, y: f(d, step_t[0], y), diff, y_like)
        g_d, g_y = pull(k_bar)
        d_bar, y_bar = _add(d_bar, g_d), _add(y_bar, g_y)
    _, pull = jax.vjp(lambda d: initial(*eqx.combine(d, nondiff)), diff)
    (g_d,) = pull(y_bar)
    return _add(d_bar, g_d)
