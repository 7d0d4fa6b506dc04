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
is the chain of accepted steps. Each step is replayed as a loop over the stages of the solver's
Butcher tableau (:func:`erk_stages`), then pulled back stage by stage, last to first
(:func:`erk_step_vjp`, one vector-field pullback per stage): the program holds the vector field
and its pullback once each. The first stage is evaluated at the recorded state in every step;
for a first-same-as-last tableau (Tsit5, Dopri5, Bosh3) that is the previous step's last stage,
f(t_n, y_n), so the derivative is the same.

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


def _stage_matrices(tableau):
    import numpy as np

    s = tableau.num_stages
    a = np.zeros((s, s))
    for i, row in enumerate(tableau.a_lower):
        a[i + 1, :i + 1] = row
    return jnp.asarray(a), jnp.asarray(np.concatenate([[0.0], tableau.c])), jnp.asarray(tableau.b_sol)


def _stage_state(a_i, y0, k):
    return jax.tree.map(lambda y, kk: y + jnp.tensordot(a_i, kk, axes=1), y0, k)


def erk_stages(tableau, f, t0, t1, y0):
    """The stages of one explicit Runge-Kutta step of ``tableau`` (a ``diffrax.ButcherTableau``):
    ``k[i] = h f(t0 + c_i h, Y_i)`` stacked along a leading stage axis, ``h = t1 - t0``, as diffrax's
    dense information holds them. A loop over the stages: one vector field in the program."""
    a, c, _ = _stage_matrices(tableau)
    h = t1 - t0

    def stage(i, k):
        k_i = f(t0 + c[i] * h, _stage_state(a[i], y0, k))
        return jax.tree.map(lambda kk, v: kk.at[i].set(h * v), k, k_i)

    k0 = jax.tree.map(lambda y: jnp.zeros((tableau.num_stages,) + y.shape, y.dtype), y0)
    return jax.lax.fori_loop(0, tableau.num_stages, stage, k0)


def erk_step_vjp(tableau, f_vjp, t0, t1, y0, k, y1_bar, k_bar, p_zero):
    """Pull ``(y1_bar, k_bar)`` back through the step ``y1 = y0 + sum_i b_i k_i`` of
    :func:`erk_stages` (``k``: its stages). ``f_vjp(t, y, v) -> (y_bar, p_bar)`` is the vector
    field's pullback at (t, y), ``p`` its parameters (``p_zero``: zeros of their shape). Returns
    ``(y0_bar, p_bar)``. The stages are visited last to first: the cotangent of ``k_i`` collects its
    own ``k_bar``, ``b_i y1_bar`` and ``a_ji Y_j_bar`` from the later stages j, and ``h`` times it
    is pulled back through the vector field at stage i (which evaluates the vector field again)."""
    a, c, b = _stage_matrices(tableau)
    h = t1 - t0
    s = tableau.num_stages

    def stage(j, carry):
        i = s - 1 - j
        yy_bar, p_bar = carry  # yy_bar: the stage states' cotangents, (s, ...) per leaf
        kbar_i = jax.tree.map(lambda kb, y1b, ysb: kb[i] + b[i] * y1b + jnp.tensordot(a[:, i], ysb, axes=1),
                              k_bar, y1_bar, yy_bar)
        g_y, g_p = f_vjp(t0 + c[i] * h, _stage_state(a[i], y0, k), jax.tree.map(lambda v: h * v, kbar_i))
        yy_bar = jax.tree.map(lambda ysb, g: ysb.at[i].set(g), yy_bar, g_y)
        return yy_bar, _add(p_bar, g_p)

    yy0 = jax.tree.map(jnp.zeros_like, k)
    yy_bar, p_bar = jax.lax.fori_loop(0, s, stage, (yy0, p_zero))
    return jax.tree.map(lambda y1b, ysb: y1b + ysb.sum(0), y1_bar, yy_bar), p_bar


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

    zero_d = jax.tree.map(jnp.zeros_like, diff)

    def full_args(d):
        m, s = eqx.combine(d, nondiff)
        return (m, s, args_extra)

    def f(d, t, y):
        return vector_field(t, y, full_args(d))

    def f_vjp(t, y, v):
        _, pull = jax.vjp(lambda d, yy: f(d, t, yy), diff, y)
        g_d, g_y = pull(v)
        return g_y, g_d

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
        n, y_bar, d_bar = c
        t0, t1 = step_t[n], step_t[n + 1]
        y0 = jax.tree.map(lambda a: a[n], step_y)
        k = erk_stages(solver.tableau, lambda t, y: f(diff, t, y), t0, t1, y0)
        y1 = jax.tree.map(lambda y, kk: y + jnp.tensordot(jnp.asarray(solver.tableau.b_sol), kk, axes=1), y0, k)
        dense = dict(y0=y0, y1=y1, k=k)
        lo = jnp.where(n == 0, 0, jnp.searchsorted(ts, t0, side="right"))
        hi = jnp.searchsorted(ts, t1, side="right")
        dense_bar = outputs_bar(t0, t1, dense, lo, hi)
        y1_bar = _add(y_bar, dense_bar["y1"])
        g_y, g_d = erk_step_vjp(solver.tableau, f_vjp, t0, t1, y0, k, y1_bar, dense_bar["k"], zero_d)
        return n - 1, _add(g_y, dense_bar["y0"]), _add(d_bar, g_d)

    zero_y = jax.tree.map(jnp.zeros_like, y_like)
    _, y_bar, d_bar = jax.lax.while_loop(lambda c: c[0] >= 0, body, (n_steps - 1, zero_y, zero_d))
    _, pull = jax.vjp(lambda d: initial(*eqx.combine(d, nondiff)), diff)
    (g_d,) = pull(y_bar)
    return _add(d_bar, g_d)
