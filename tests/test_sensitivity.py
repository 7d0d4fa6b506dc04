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
    """SYN01's relaxed extension run, C1-smooth ligament law (as the command), tight tolerance
    (so that finite differences are not drowned by solver noise)."""
    cohort = read_cohort(default_cohort_dir())
    opts = Options(muscles="rigid", smooth_ligaments=True, rtol=1e-10, atol=1e-12, max_steps=100_000)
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


@pytest.mark.parametrize("kind,group", [("E_lin", "ALL"), ("m_rate", "LF"), ("F0", "SCM")])
def test_derivatives_equal_central_differences(one_run, kind, group):
    """d output / d ln(group factor) by reverse mode = central differences (4th order, h = 1e-3),
    1e-5 relative, for the ligament share in deceleration and the peak angular velocity."""
    st = one_run
    m, s = _single(st)
    opts = st.options
    names = st.base.topology.muscle_groups if kind == "F0" else st.base.topology.ligament_groups
    mask = jnp.asarray([g == group for g in names], float)
    p0 = Se.zero_params(st.base)

    def f(a):
        p = dict(p0, **{kind: p0[kind] + a * mask})
        y = Se.run_outputs(Se.perturb(m, p), s, opts, jnp.asarray(st.weights[0]), jnp.asarray(st.axes[0]),
                           st.signs[0])
        return y[jnp.array([5, 7])]

    ad = np.asarray(jax.jit(jax.jacrev(f))(0.0))
    fj = jax.jit(f)
    h = 1e-3
    fp2, fp1, fm1, fm2 = (np.asarray(fj(c * h)) for c in (2, 1, -1, -2))
    fd = (-fp2 + 8 * fp1 - 8 * fm1 + fm2) / (12 * h)
    np.testing.assert_allclose(ad, fd, rtol=1e-5, atol=1e-9)
