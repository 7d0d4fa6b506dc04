"""Sensitivity: its outputs are the study's, and its reverse-mode derivatives equal central finite
differences through a full study run (30 ms pre-load + 300 ms)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neckjax.analysis import metrics as A
from neckjax.fit import sensitivity as Se
from neckjax.params.cohort_io import default_cohort_dir, read_cohort
from neckjax.simulate.ode import Options


@pytest.fixture(scope="module")
def one_run(model):
    """SYN01's relaxed extension run with the C2-smooth ligament law, as the command runs it."""
    cohort = read_cohort(default_cohort_dir())
    opts = Options(muscles="rigid", smooth_ligaments=True)
    return Se.setup(model, cohort, None, ["extension_relaxed"], opts, log=lambda *a: None)


def _single(st, k=0):
    take = lambda t: jax.tree.map(lambda x: x[k], t)  # noqa: E731
    return take(st.models), take(st.scenarios)


def test_trapezoid_weights():
    t = np.array([0.0, 0.1, 0.3, 0.6, 1.0])
    x = t ** 2
    for i, j in ((0, 4), (1, 3), (2, 2)):
        assert np.isclose(np.sum(Se.trapezoid_weights(t, i, j) * x), np.trapezoid(x[i:j + 1], t[i:j + 1]) if j > i else 0)


def test_outputs_are_the_studys_impulse_shares(one_run):
    """The differentiable outputs equal analyse_run's normalised impulses of the same run."""
    st = one_run
    m, s = _single(st)
    y = np.asarray(jax.jit(lambda m: Se.run_outputs(m, s, st.options, jnp.asarray(st.weights[0]),
                                                   jnp.asarray(st.axes[0]), st.signs[0]))(m))
    from neckjax.simulate.ode import simulate

    traj = jax.device_get(simulate(m, s, st.options))
    batch = jax.tree.map(lambda x: x[None], traj)
    samples = A.sample_batch(jax.tree.map(lambda x: x[None], m), jax.tree.map(lambda x: x[None], s), batch,
                             st.options)
    r = A.analyse_run(np.asarray(traj.ts), jax.tree.map(lambda x: np.asarray(x[0]), samples), st.runs[0],
                      st.base.topology, onset=float(st.runs[0].load_t[0]))
    got = {(c, p): y[i] for i, (c, p) in enumerate(Se.SHARE_OUTPUTS)}
    for _, _, phase, contributor, _, normalized in r["rows"]:
        if (contributor, phase) in got:
            assert abs(got[(contributor, phase)] - normalized) < 1e-9, (contributor, phase)
    assert abs(y[6] - np.max(np.abs(r["theta"] - r["theta"][0]))) < 1e-9
    assert abs(y[7] - np.max(np.abs(r["theta_dot"]))) < 1e-9


@pytest.mark.slow
def test_all_outputs_derivatives_equal_central_differences(model):
    """d (every output) / d ln(E_lin:AF) by reverse mode = central differences within 1e-5
    relative, through SYN01's relaxed extension run (30 ms pre-load + 300 ms), C2-smooth law,
    rtol 1e-12; fourth-order differences. AF is the group that carries the T1-C7 moment in
    extension, so every share depends on it well above the differences' noise (with E_lin:ALL the
    deceleration derivatives are ~1e-6 and central differences of this run are noise there); the
    peak angular acceleration, set by the load, has derivative 0 both ways.

    h = 3e-3 (measured: shares 6e-8 ... 1e-6, peak angle 2e-8), but h = 1.5e-3 for the peak
    angular velocity. That peak is the value at one sample (sample 188 is the maximum at every
    point of the stencil: its neighbours lie 2.6e-4 and 5.5e-4 rad/s lower, the stencil moves
    the values by at most 4.4e-5). Its fourth differences at h = 3e-3 are ~50 against a first
    derivative of -7.4e-3: the fourth-order stencil does no better than second order there (the
    second-order differences' errors: 6.6e-5 at h, 3.1e-4 at 2h), as for a function of limited
    smoothness (the ligament law is C2), and its error is 1.6e-5 at h = 3e-3, 2.6e-6 at
    h = 1.5e-3.
    """
    cohort = read_cohort(default_cohort_dir())
    opts = Options(muscles="rigid", smooth_ligaments=True, rtol=1e-12, atol=1e-14, max_steps=300_000)
    st = Se.setup(model, cohort, None, ["extension_relaxed"], opts, log=lambda *a: None)
    m, s = _single(st)
    mask = jnp.asarray([g == "AF" for g in st.base.topology.ligament_groups], float)
    p0 = Se.zero_params(st.base)

    def f(a):
        p = dict(p0, E_lin=p0["E_lin"] + a * mask)
        return Se.run_outputs(Se.perturb(m, p), s, opts, jnp.asarray(st.weights[0]), jnp.asarray(st.axes[0]),
                              st.signs[0])

    ad = np.asarray(jax.jit(jax.jacrev(f))(0.0))
    fj = jax.jit(f)
    h = 3e-3
    v = {k: np.asarray(fj(k * h)) for k in (-2, -1, -0.5, 0.5, 1, 2)}

    def fourth_order(a1, a2, step):  # the stencil at +-step, +-2 step: a1 = step / h, a2 = 2 a1
        return (8 * (v[a1] - v[-a1]) - (v[a2] - v[-a2])) / (12 * step)

    fd = fourth_order(1, 2, h)
    fd[7] = fourth_order(0.5, 1, h / 2)[7]  # the peak angular velocity
    print("reverse mode", ad, "\ncentral differences", fd, "\npeak angular velocity at h = 3e-3", fourth_order(1, 2, h)[7])
    assert np.all(np.abs(ad[:8]) > 1e-4)  # every share and the peak angle and velocity depend on AF
    np.testing.assert_allclose(ad, fd, rtol=1e-5, atol=0)
