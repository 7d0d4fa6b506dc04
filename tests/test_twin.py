"""The OpenSim twin's inputs that need no OpenSim: the load as OpenSim will read it.

OpenSim's ``PiecewiseLinearFunction`` extrapolates its first and last segments; neckjax's load is
zero outside its samples (``forces.external.load_force``). Before 2026-12-16 the twin passed the
samples as they were, so a load starting at 30 ms (the study's) pushed OpenSim's head during the
first 30 ms with the first segment's extrapolation.
"""

import jax.numpy as jnp
import numpy as np

from neckjax.forces.external import load_force
from neckjax.opensim.twin import LOAD_EDGE, _zero_outside


def _piecewise_linear_extrapolated(x, xs, ys):
    """OpenSim's PiecewiseLinearFunction: linear between points, end segments extended."""
    y = np.interp(x, xs, ys)
    lo, hi = x < xs[0], x > xs[-1]
    y[lo] = ys[0] + (x[lo] - xs[0]) * (ys[1] - ys[0]) / (xs[1] - xs[0])
    y[hi] = ys[-1] + (x[hi] - xs[-1]) * (ys[-1] - ys[-2]) / (xs[-1] - xs[-2])
    return y


def test_twin_load_is_zero_outside_its_samples_as_neckjax():
    rng = np.random.default_rng(0)
    t = np.sort(0.03 + rng.uniform(0.0, 0.5, 40))
    force = rng.normal(0.0, 50.0, (40, 3))  # non-zero at both ends: jumps to and from zero there
    ts, fs = _zero_outside(t, force)
    assert np.all(np.diff(ts) > 0)
    x = np.concatenate([np.linspace(-0.5, 1.5, 4001), t, [t[0] - 2 * LOAD_EDGE, t[-1] + 2 * LOAD_EDGE]])
    x = x[(np.abs(x - t[0]) > LOAD_EDGE) & (np.abs(x - t[-1]) > LOAD_EDGE) | np.isin(x, t)]
    want = np.asarray(load_force(jnp.asarray(x)[:, None], jnp.asarray(t), jnp.asarray(force))).reshape(len(x), 3)
    for k in range(3):
        got = _piecewise_linear_extrapolated(x, np.asarray(ts), fs[:, k])
        np.testing.assert_allclose(got, want[:, k], rtol=0, atol=1e-9)
        old = _piecewise_linear_extrapolated(x, t, force[:, k])  # the samples as they were
        assert np.abs(old - want[:, k]).max() > 1.0
    # a load that starts and ends at zero gains only the flat ends
    ts0, fs0 = _zero_outside([0.0, 0.1, 0.3], [[0, 0, 0], [1, 2, 3], [0, 0, 0]])
    assert ts0 == [-1.0, 0.0, 0.1, 0.3, 1.3] and np.all(fs0[[0, -1]] == 0)
