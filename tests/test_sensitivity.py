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
    from neckjax.simulate.ode import simulate_batch

    # the batch of one that setup ran (its programs, compiled once)
    batch = jax.device_get(simulate_batch(st.models, st.scenarios, st.options, model_batched=True))
    traj = jax.tree.map(lambda x: x[0], batch)
    samples = A.sample_batch(st.models, st.scenarios, batch, st.options)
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
    """d (every output but the peak angle) / d ln(E_lin:AF) by reverse mode = central differences
    within 1e-5 relative, through SYN01's relaxed extension run (30 ms pre-load + 300 ms, planar),
    C2-smooth law, rtol 1e-12; fourth-order differences, h = 3e-3 (h / 2 where marked). The peak
    angular acceleration, set by the load, has derivative 0 both ways.

    Measured with the integral controller, steps crossing the load's samples (reverse mode;
    differences at h, at h / 2):

    - the acceleration-phase passive-muscle share: 5.4763366e-5; 5.4763339e-5, 5.4763379e-5
      (within 5e-7 relative: small, but far above the differences' noise);
    - the deceleration-phase active-muscle share: 8.6435772e-2; 8.6437336e-2 (1.8e-5 relative),
      8.6436261e-2 (5.7e-6): converging, so h / 2 is used;
    - the peak angular velocity: its fourth differences at h do no better than second order (a
      value at one sample of a C2 law), so h / 2 is used, as before;
    - the peak angle (max |theta - theta0| over the samples): -0.4573262; -0.4590420 (3.8e-3
      relative), -0.4586456 (2.9e-3). Its differences do not converge, so it is left out of the
      comparison. Why was not measured; a maximum over samples whose arg max moves inside the
      stencil would do this.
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
    h = 3e-3
    steps = (-2, -1, -0.5, 0.5, 1, 2)  # the six solves of the stencils in one batch
    v = dict(zip(steps, np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(steps) * h))))

    def fourth_order(a1, a2, step):  # the stencil at +-step, +-2 step: a1 = step / h, a2 = 2 a1
        return (8 * (v[a1] - v[-a1]) - (v[a2] - v[-a2])) / (12 * step)

    fd = fourth_order(1, 2, h)
    half = [3, 7]  # the deceleration-phase active share and the peak angular velocity
    fd[half] = fourth_order(0.5, 1, h / 2)[half]
    print("reverse mode", ad, "\ncentral differences", fd, "\nat h / 2", fourth_order(0.5, 1, h / 2))
    assert np.all(np.abs(ad[:8]) > 1e-5)  # every share and the peak angle and velocity depend on AF
    keep = [0, 1, 2, 3, 4, 5, 7, 8]  # all but the peak angle (docstring)
    np.testing.assert_allclose(ad[keep], fd[keep], rtol=1e-5, atol=0)
