"""The replay adjoint's step (neckjax.simulate.replay) for every explicit tableau neckjax offers, on
a small nonlinear ODE: its stages equal diffrax's own step, and its pullback equals reverse mode
through that step. (The whole replay adjoint against diffrax's checkpointed adjoint, on the neck
model: tests/test_simulate.py.)"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neckjax.simulate.ode import make_solver
from neckjax.simulate.replay import erk_stages, erk_step_vjp

ERK = ["tsit5", "dopri5", "bosh3", "dopri8"]


def field(t, y, p):
    """A damped pendulum with a time-varying drive and a second, coupled state (a dict pytree)."""
    th, w = y["angle"]
    return {"angle": jnp.stack([w, -p["k"] * jnp.sin(th) - p["c"] * w + jnp.cos(3 * t) * y["x"][0]]),
            "x": jnp.stack([p["k"] * w * y["x"][1], -y["x"][0] * th])}


Y0 = {"angle": jnp.array([0.7, -0.3]), "x": jnp.array([0.2, 0.5])}
P = {"k": jnp.asarray(4.0), "c": jnp.asarray(0.3)}
T0, T1 = 0.1, 0.35


@pytest.mark.parametrize("name", ERK)
def test_stages_equal_diffrax_step(name):
    solver = make_solver(name)
    term = diffrax.ODETerm(field)
    state = solver.init(term, T0, T1, Y0, P)
    y1, _, dense, _, _ = solver.step(term, T0, T1, Y0, P, state, False)
    k = erk_stages(solver.tableau, lambda t, y: field(t, y, P), T0, T1, Y0)
    y1_mine = jax.tree.map(lambda y, kk: y + jnp.tensordot(jnp.asarray(solver.tableau.b_sol), kk, axes=1), Y0, k)
    for a, b in zip(jax.tree.leaves((k, y1_mine)), jax.tree.leaves((dense["k"], y1))):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-14)
    assert float(jnp.abs(y1["angle"] - Y0["angle"]).max()) > 0.05  # the step moves


@pytest.mark.parametrize("name", ERK)
def test_step_pullback_equals_reverse_mode(name):
    solver = make_solver(name)
    tab = solver.tableau

    def step(p, y0):
        k = erk_stages(tab, lambda t, y: field(t, y, p), T0, T1, y0)
        y1 = jax.tree.map(lambda y, kk: y + jnp.tensordot(jnp.asarray(tab.b_sol), kk, axes=1), y0, k)
        return y1, k

    (y1, k), pull = jax.vjp(step, P, Y0)
    rng = np.random.default_rng(0)
    y1_bar = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), y1)
    k_bar = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), k)
    p_want, y_want = pull((y1_bar, k_bar))

    def f_vjp(t, y, v):
        _, pb = jax.vjp(lambda p, yy: field(t, yy, p), P, y)
        g_p, g_y = pb(v)
        return g_y, g_p

    y_got, p_got = erk_step_vjp(tab, f_vjp, T0, T1, Y0, k, y1_bar, k_bar, jax.tree.map(jnp.zeros_like, P))
    for a, b in zip(jax.tree.leaves((y_got, p_got)), jax.tree.leaves((y_want, p_want))):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13)
        assert np.abs(np.asarray(b)).max() > 1e-3
