"""External load: a force time series applied at a point of a body.

The force is linearly interpolated between samples and is zero outside them (before the first
and after the last sample time). It is given in the ground frame or in the body's frame.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def load_force(t, times, forces):
    """Force (N, 3) at time ``t`` (s; an array of times gives an array of forces, shape
    ``t.shape + (3,)``) from samples ``times`` (n,), ``forces`` (n, 3).

    ``jnp.interp``'s arithmetic (repeated sample times included), for the three components at
    once and with the sample found by comparing ``t`` with every sample time: one vectorised
    operation, where ``jnp.interp``'s binary search is a loop the vector field runs at every evaluation.
    """
    times, forces = jnp.asarray(times), jnp.asarray(forces)
    n = times.shape[0]
    i = jnp.clip(jnp.searchsorted(times, t, side="right", method="compare_all"), 1, n - 1)
    df = forces[i] - forces[i - 1]
    dx = (times[i] - times[i - 1])[..., None]
    delta = (t - times[i - 1])[..., None]
    dx0 = jnp.abs(dx) <= np.spacing(np.finfo(times.dtype).eps)  # (as jnp.interp)
    f = jnp.where(dx0, forces[i - 1], forces[i - 1] + (delta / jnp.where(dx0, 1, dx)) * df)
    return jnp.where(((t < times[0]) | (t > times[-1]))[..., None], 0.0, f)
