"""Sensitivity: its outputs are the study's, and its reverse-mode derivatives equal central finite
differences through a full study run (30 ms pre-load + 300 ms)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neckjax import analysis as A
from neckjax import sensitivity as Se
from neckjax.cohort_io import default_cohort_dir, read_cohort
from neckjax.simulate import Options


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
    from neckjax.simulate import simulate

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
def test_acceleration_shares_derivatives_equal_central_differences(model):
    """d (active and passive muscle share, acceleration) / d ln(E_lin:ALL) by reverse mode =
    central differences (h = 3e-4) within 1e-5, through SYN01's relaxed extension run (30 ms
    pre-load + 300 ms), C2-smooth law, rtol 1e-12 (measured: 5.2e-6 and 2.3e-7).

    Not asserted, and why: the deceleration shares and peak kinematics of this run amplify the
    solver's local errors so much that central differences there are noise-dominated even at
    rtol 1e-12 (their difference from reverse mode grows as h shrinks: 1e-3 at h = 1e-3, 5e-3 at
    h = 3e-4), while the reverse-mode values agree between rtol 1e-10 and 1e-12 to 5-6 digits.
    """
    cohort = read_cohort(default_cohort_dir())
    opts = Options(muscles="rigid", smooth_ligaments=True, rtol=1e-12, atol=1e-14, max_steps=300_000)
    st = Se.setup(model, cohort, None, ["extension_relaxed"], opts, log=lambda *a: None)
    m, s = _single(st)
    mask = jnp.asarray([g == "ALL" for g in st.base.topology.ligament_groups], float)
    p0 = Se.zero_params(st.base)

    def f(a):
        p = dict(p0, E_lin=p0["E_lin"] + a * mask)
        y = Se.run_outputs(Se.perturb(m, p), s, opts, jnp.asarray(st.weights[0]), jnp.asarray(st.axes[0]),
                           st.signs[0])
        return y[:2]

    ad = np.asarray(jax.jit(jax.jacrev(f))(0.0))
    fj = jax.jit(f)
    h = 3e-4
    fd = (np.asarray(fj(h)) - np.asarray(fj(-h))) / (2 * h)
    np.testing.assert_allclose(ad, fd, rtol=1e-5)
