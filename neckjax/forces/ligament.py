"""Rate-dependent ligament force law, Kuo et al. eq. 1-4.

    F = f_L(l) * f_V(v)                                                     (eq. 1)
    eps = (l - l0) / l0                                                     (eq. 2)
    f_L = 0                                      eps < 0
        = A E_toe eps                            0 <= eps < eps_toe         (eq. 3)
        = A (E_toe eps_toe + E_lin (eps - eps_toe))  eps >= eps_toe
    f_V = 1                                      v < v0 = 10 mm/s
        = 1 + m_rate log_b(v / v0)               v >= v0                    (eq. 4)

The paper writes ``log`` without a base; ``log_base`` is an explicit option (``e``, the default,
or 10; see README). Written as ramps: f_L = A (E_toe r(eps) + (E_lin - E_toe) r(eps - eps_toe)),
f_V = 1 + m_rate r(ln(v / v0)) / ln(b), with r the ramp max(x, 0). The smooth variant replaces
each ramp by the quartic blend (x + delta)^3 (3 delta - x) / (16 delta^3) over |x| <= delta, which
joins 0 and x with matching first and second derivatives (C2), so that gradients, and finite
differences of them, see no jumps; away from the kinks it equals the exact law.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

QUASI_STATIC_RATE = 10e-3  # m/s (10 mm/s), the paper's quasi-static threshold
SMOOTH_STRAIN = 5e-3  # half-width of the strain blends (0.5 % strain)
SMOOTH_LOG_RATE = 0.1  # half-width of the rate blend, in ln(v / v0)


def ramp(x, delta=None):
    """max(x, 0); with ``delta``, the C2 quartic blend over |x| <= delta (gap to max(x, 0) at most
    3 delta / 16, at x = 0)."""
    if delta is None:
        return jnp.maximum(x, 0.0)
    xc = jnp.clip(x, -delta, delta)
    blend = (xc + delta) ** 3 * (3.0 * delta - xc) / (16.0 * delta ** 3)
    return jnp.where(x <= -delta, 0.0, jnp.where(x >= delta, x, blend))


def force_length(length, rest_length, area, toe_strain, E_toe, E_lin, smooth=False):
    """Quasi-static ligament force f_L (N), eq. 2-3. SI inputs (m, m^2, Pa)."""
    eps = (length - rest_length) / rest_length
    d = SMOOTH_STRAIN if smooth else None
    return area * (E_toe * ramp(eps, d) + (E_lin - E_toe) * ramp(eps - toe_strain, d))


def force_velocity(speed, m_rate, log_base=math.e, smooth=False, v0=QUASI_STATIC_RATE):
    """Rate factor f_V (1), eq. 4, of the lengthening speed ``speed`` (m/s)."""
    d = SMOOTH_LOG_RATE if smooth else None
    floor = v0 * math.exp(-2.0 * SMOOTH_LOG_RATE) if smooth else v0
    x = jnp.log(jnp.maximum(speed, floor) / v0)  # guarded: no log of v <= 0
    return 1.0 + m_rate * ramp(x, d) / math.log(log_base)


def ligament_force(length, speed, rest_length, area, toe_strain, E_toe, E_lin, m_rate,
                   log_base=math.e, smooth=False):
    """Tension (N, >= 0) of ligament elements, eq. 1-4; elementwise over arrays."""
    return (force_length(length, rest_length, area, toe_strain, E_toe, E_lin, smooth)
            * force_velocity(speed, m_rate, log_base, smooth))
