"""The Rosenbrock-W solver (``neckjax.simulate.rosenbrock``): its order on an analytic case with
the exact damping matrix, with none and with too much (a W-method keeps its order with any
matrix), its stability on a stiff case, its dense output, and its damping matrix against
forward-mode derivatives of the model's generalized forces."""

from __future__ import annotations

import dataclasses

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neckjax.simulate import ode
from neckjax.simulate import rosenbrock as RB

# a damped oscillator driven by a cosine: m q'' = -k q - c q' + F cos(w t)
MASS, STIFF, FORCE, OMEGA = 2.0, 50.0, 3.0, 7.0


def _oscillator(damping, K_factor):
    def vf(t, y, args):
        return ode.State(q=y.u, u=(-STIFF * y.q - damping * y.u + FORCE * jnp.cos(OMEGA * t)) / MASS,
                         fiber=jnp.zeros(0))

    def matrices(t, y, args, aux):
        return jnp.full((1, 1), MASS), jnp.full((1, 1), K_factor * damping)

    return vf, matrices


def _exact(damping, t):
    """q(t), u(t) from q(0) = 1, u(0) = 0: the homogeneous solution plus the particular one."""
    # particular: A cos + B sin with (k - m w^2) A + c w B = F, -c w A + (k - m w^2) B = 0
    a, b = STIFF - MASS * OMEGA ** 2, damping * OMEGA
    A, B = FORCE * a / (a * a + b * b), FORCE * b / (a * a + b * b)
    lam = np.roots([MASS, damping, STIFF]).astype(complex)
    # homogeneous c1 e^{l1 t} + c2 e^{l2 t} with q(0) = 1 - A, u(0) = -B w
    c = np.linalg.solve(np.array([[1, 1], lam]), np.array([1 - A, -B * OMEGA]))
    q = (c * np.exp(lam * t)).sum().real + A * np.cos(OMEGA * t) + B * np.sin(OMEGA * t)
    u = (c * lam * np.exp(lam * t)).sum().real - A * OMEGA * np.sin(OMEGA * t) + B * OMEGA * np.cos(OMEGA * t)
    return q, u


def _fixed_steps(damping, K_factor, n, t_end=1.0):
    vf, matrices = _oscillator(damping, K_factor)
    solver = RB.RosenbrockRate(rates=lambda t, y, args: (vf(t, y, args), None), matrices=matrices)
    term = diffrax.ODETerm(vf)
    step = jax.jit(lambda t0, t1, y: solver.step(term, t0, t1, y, None, None, False))
    y = ode.State(q=jnp.ones(1), u=jnp.zeros(1), fiber=jnp.zeros(0))
    h = t_end / n
    mids = []
    for i in range(n):
        y1, err, dense, _, _ = step(i * h, (i + 1) * h, y)
        mids.append(float(solver.interpolation_cls(t0=i * h, t1=(i + 1) * h, **dense).evaluate((i + 0.5) * h).q[0]))
        y = y1
    return float(y.q[0]), float(y.u[0]), mids, float(err.q[0])


@pytest.mark.parametrize("K_factor", [1.0, 0.0, 2.5])
def test_third_order_with_any_damping_matrix(K_factor):
    """Global error at t = 1 s falls as h^3 (ratio 8 per halving; measured 7.8-8.2) whether W
    holds the exact damping, none (W = I: the stages are explicit) or 2.5 times too much; the
    dense output at mid-steps is of third order too; the embedded error estimate is nonzero
    and small."""
    c = 0.8
    q_ex, u_ex = _exact(c, 1.0)
    errs, mid_errs = [], []
    for n in (20, 40, 80):
        q, u, mids, est = _fixed_steps(c, K_factor, n)
        errs.append(max(abs(q - q_ex), abs(u - u_ex)))
        mid_errs.append(max(abs(m - _exact(c, (i + 0.5) / n)[0]) for i, m in enumerate(mids)))
        assert 0 < abs(est) < 1e-2
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    mid_ratios = np.array(mid_errs[:-1]) / np.array(mid_errs[1:])
    print("error ratios", ratios, "dense output", mid_ratios)
    assert np.all((ratios > 7.0) & (ratios < 9.5)), ratios
    assert np.all(mid_ratios > 6.0), mid_ratios


def test_stiff_damping_is_stable_with_the_damping_in_W():
    """c / m = 5e4 /s: 20 steps of 50 ms (h |lambda| = 2500) stay bounded and follow the slow
    solution (the fast mode decays at once: L-stability), where the explicit stages (no damping
    in W) blow up."""
    c = 1e5
    q_ex = _exact(c, 1.0)[0]
    q = _fixed_steps(c, 1.0, 20)[0]
    assert abs(q - q_ex) < 1e-4 * abs(q_ex) + 1e-6, (q, q_ex)
    q_explicit = _fixed_steps(c, 0.0, 20)[0]
    assert not np.isfinite(q_explicit) or abs(q_explicit) > 1e3


def test_dense_output_ends_at_the_step():
    assert np.allclose(RB.DENSE.sum(axis=1), RB.B, rtol=0, atol=1e-14)
    assert np.allclose(RB.ALPHA[3] + RB.GAMMAS[3] + np.eye(4)[3] * RB.GAMMA, RB.B, atol=1e-15)  # stiffly accurate


@pytest.fixture(scope="module")
def first_run(model):
    """SYN01's extension cocontracted run (the study's), its model and scenario."""
    from neckjax.params.cohort_io import default_cohort_dir, read_cohort
    from neckjax.study import runs as R

    coh = read_cohort(default_cohort_dir())
    coh = dataclasses.replace(coh, subjects=coh.subjects.iloc[:1])
    runs, models, _ = R.build_runs(model, coh, "paper", log=lambda *a: None, planar=True)
    k = [r.condition for r in runs].index("extension_cocontracted")
    return R.scale_model(models[k], {}), R.scenarios(model, [runs[k]]), R.study_options()


def test_damping_matrix_is_the_derivative_of_the_applied_forces(first_run):
    """K = -d(tau)/du, tau the muscles', ligaments', gravity's and the load's generalized forces,
    by forward mode (jacfwd), at three random states moving fast enough to load the rate law:
    within 1e-12 relative; K is symmetric and positive semi-definite."""
    m, sc, opts = first_run
    s = jax.tree.map(lambda x: x[0], sc)
    free = np.asarray(s.free)
    rng = np.random.default_rng(3)

    @jax.jit
    def both(q, u):
        y = ode.State(q=q, u=u, fiber=jnp.zeros(0))

        def tau(uu):
            kin = ode.element_kinematics(m, s, opts, q, uu)
            forces = ode.element_forces(m, opts, s, 0.05, kin, y.fiber)
            return jnp.einsum("bsk,bs->k", kin.J, ode.body_wrenches(m, opts, kin, forces))

        return jax.jacfwd(tau)(u), RB.first_stage(0.05, y, (m, s, opts))

    for _ in range(3):
        q = jnp.asarray(0.08 * rng.standard_normal(20) * free)
        u = jnp.asarray(2.0 * rng.standard_normal(20) * free)
        dtau, (dy, _, K) = jax.device_get(both(q, u))
        dtau = dtau * free[None] * free[:, None]
        assert np.abs(K).max() > 1.0
        np.testing.assert_allclose(K, -dtau, rtol=0, atol=1e-12 * np.abs(K).max())
        assert np.abs(K - K.T).max() <= 1e-14 * np.abs(K).max() and np.linalg.eigvalsh(K).min() > -1e-12 * np.abs(K).max()
        ref = jax.device_get(ode.vector_field(0.05, ode.State(q=q, u=u, fiber=jnp.zeros(0)), (m, s, opts)))
        np.testing.assert_allclose(dy.u, ref.u, rtol=1e-12, atol=1e-12 * np.abs(ref.u).max())
