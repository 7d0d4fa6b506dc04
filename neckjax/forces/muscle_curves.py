"""Millard 2012 muscle curves: active and passive force-length, force-velocity, tendon force-length,
pennation."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

Scalars = Float[ArrayLike, "*n_muscles"]

# --- Constants (DeGrooteFregly2016Muscle.h, private static members) -------------------------
# Active force-length: three Gaussian-like terms (b1i, b2i, b3i, b4i); values of
# simtk.org/projects/optcntrlmuscle with b11 modified by OpenSim so that f_L(1) = 1.
_B = (
    (0.8150671134243542, 1.055033428970575, 0.162384573599574, 0.063303448465465),
    (0.433004984392647, 0.716775413397760, -0.029947116970696, 0.200356847296188),
    (0.1, 1.0, 0.353553390593274, 0.0),  # b33 = 0.5 sqrt(0.5)
)
# Passive force-length: exponential shape factor.
_KPE = 4.0
# Tendon force-length. OpenSim uses c2 = 1.0, c3 = 0.2 (the paper: 0.995, 0.250) so that the
# curve passes through (1, 0); the asymptote for lT_norm -> -inf is -c3 = -0.2.
_C1 = 0.200
_C2 = 1.0
_C3 = 0.200
# Force-velocity: d1 and d4 re-solved by OpenSim so the curve passes through (-1, 0) and (0, 1).
_D1 = -0.3211346127989808
_D2 = -8.149
_D3 = -0.374
_D4 = 0.8825327733249912

MIN_NORM_FIBER_LENGTH = 0.2  # passive curve is 0 here (m_minNormFiberLength)

# Values a muscle gets from ``DeGrooteFregly2016Muscle.replaceMuscles`` on the model's
# Millard2012EquilibriumMuscles (copied from their FiberForceLengthCurve and
# TendonForceLengthCurve ``strain_at_one_norm_force``; checked in OpenSim 4.6). OpenSim's own
# property defaults are 0.6 and 0.049.
PASSIVE_STRAIN = 0.7
TENDON_STRAIN = 0.049


# --- AD-safe primitives ------------------------------------------------------------------------
def safe_div(num, den):
    """num / den with den == 0 replaced by 1 (double where: finite value and gradient)."""
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _safe_sqrt(x):
    """sqrt(x) for x > 0, 0 otherwise, with a finite gradient at and below 0."""
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def _safe_log(x):
    """log(x) for x > 0, -inf-free: 0-argument branch gives log(tiny) and a zero gradient."""
    ok = x > 0
    tiny = jnp.finfo(jnp.result_type(x, float)).tiny
    return jnp.where(ok, jnp.log(jnp.where(ok, x, 1.0)), jnp.log(tiny))


# --- Curves ------------------------------------------------------------------------------------
def _gaussian_like(x, b1, b2, b3, b4):
    # calcGaussianLikeCurve: b1 exp(-0.5 (x - b2)^2 / (b3 + b4 x)^2) (the supplement forgets the
    # square on the denominator). The denominator of term 2 vanishes at x = 0.1495, below the
    # allowed fibre lengths; there the term is exp(-inf) = 0, which _safe_div reproduces.
    s = b3 + b4 * x
    return b1 * jnp.exp(-0.5 * safe_div((x - b2) ** 2, s * s))


def active_force_length(lM_norm: Scalars, width_scale: float = 1.0) -> Array:
    """Active force-length multiplier f_L.

    f_L(l) = sum_{i=1..3} b1i exp(-0.5 (x - b2i)^2 / (b3i + b4i x)^2),
    x = (l - 1) / width_scale + 1, with OpenSim's b11..b43 (``_B``); f_L(1) = 1.

    Args:
        lM_norm: normalised fibre length l_M / l_opt (1).
        width_scale: ``active_force_width_scale`` (>= 1); 1 for replaced muscles.

    Returns:
        f_L (1), same shape as ``lM_norm``.

    Reference: ``DeGrooteFregly2016Muscle::calcActiveForceLengthMultiplier`` (.h).
    """
    x = (jnp.asarray(lM_norm) - 1.0) / width_scale + 1.0
    return sum(_gaussian_like(x, *b) for b in _B)


def passive_force_length(lM_norm: Scalars, strain: float | ArrayLike = PASSIVE_STRAIN) -> Array:
    """Passive fibre force-length multiplier f_PE.

    f_PE(l) = (exp(kPE (l - 1) / e0) - exp(kPE (l_min - 1) / e0))
              / (exp(kPE) - exp(kPE (l_min - 1) / e0)),
    kPE = 4, e0 = ``strain``, l_min = 0.2: f_PE(0.2) = 0, f_PE(1 + e0) = 1, negative below 0.2
    (OpenSim shifts the paper's curve, which is 0 at l = 1, down to l_min).

    Args:
        lM_norm: normalised fibre length (1).
        strain: ``passive_fiber_strain_at_one_norm_force`` e0 (1); 0.7 for this model.

    Returns:
        f_PE (1).

    Reference: ``DeGrooteFregly2016Muscle::calcPassiveForceMultiplier`` (.h).
    """
    offset = jnp.exp(_KPE * (MIN_NORM_FIBER_LENGTH - 1.0) / strain)
    denom = jnp.exp(_KPE) - offset
    return (jnp.exp(_KPE * (jnp.asarray(lM_norm) - 1.0) / strain) - offset) / denom


def force_velocity(vM_norm: Scalars) -> Array:
    """Force-velocity multiplier f_V.

    f_V(v) = d1 log(d2 v + d3 + sqrt((d2 v + d3)^2 + 1)) + d4, with OpenSim's d1..d4;
    f_V(-1) = 0, f_V(0) = 1, about 1.794 at v = 1.

    Args:
        vM_norm: normalised fibre velocity v_M / (vmax l_opt), lengthening positive (1); the
            curve is meant for [-1, 1].

    Returns:
        f_V (1).

    Reference: ``DeGrooteFregly2016Muscle::calcForceVelocityMultiplier`` (.h).
    """
    t = _D2 * jnp.asarray(vM_norm) + _D3
    return _D1 * jnp.log(t + jnp.sqrt(t * t + 1.0)) + _D4


def force_velocity_inverse(fV: Scalars) -> Array:
    """Inverse of the force-velocity curve.

    v(f) = (sinh((f - d4) / d1) - d3) / d2 (the supplement omits the -d3).

    Args:
        fV: force-velocity multiplier (1).

    Returns:
        Normalised fibre velocity (1).

    Reference: ``DeGrooteFregly2016Muscle::calcForceVelocityInverseCurve`` (.h).
    """
    return (jnp.sinh(1.0 / _D1 * (jnp.asarray(fV) - _D4)) - _D3) / _D2


def tendon_stiffness_factor(strain: float | ArrayLike = TENDON_STRAIN):
    """Tendon shape factor kT = log((1 + c3) / c1) / (1 + strain - c2) (= 36.57 for 0.049).

    Reference: ``DeGrooteFregly2016Muscle::extendFinalizeFromProperties`` (.cpp), ``m_kT``.
    """
    return jnp.log((1.0 + _C3) / _C1) / (1.0 + strain - _C2)


def tendon_force_length(lT_norm: Scalars, strain: float | ArrayLike = TENDON_STRAIN) -> Array:
    """Tendon force-length multiplier f_T.

    f_T(l) = c1 exp(kT (l - c2)) - c3, c1 = 0.2, c2 = 1, c3 = 0.2, kT from ``strain``;
    f_T(1) = 0, f_T(1 + strain) = 1. Below slack length it is negative (down to -0.2): OpenSim
    does not clip it.

    Args:
        lT_norm: normalised tendon length l_T / l_ts (1).
        strain: ``tendon_strain_at_one_norm_force`` (1).

    Returns:
        f_T (1).

    Reference: ``DeGrooteFregly2016Muscle::calcTendonForceMultiplier`` (.h).
    """
    kT = tendon_stiffness_factor(strain)
    return _C1 * jnp.exp(kT * (jnp.asarray(lT_norm) - _C2)) - _C3


def tendon_force_length_derivative(
    lT_norm: Scalars, strain: float | ArrayLike = TENDON_STRAIN
) -> Array:
    """d f_T / d lT_norm = c1 kT exp(kT (l - c2)).

    Reference: ``DeGrooteFregly2016Muscle::calcTendonForceMultiplierDerivative`` (.h).
    """
    kT = tendon_stiffness_factor(strain)
    return _C1 * kT * jnp.exp(kT * (jnp.asarray(lT_norm) - _C2))


def tendon_force_length_inverse(fT: Scalars, strain: float | ArrayLike = TENDON_STRAIN) -> Array:
    """Normalised tendon length at a normalised tendon force.

    l(f) = log((f + c3) / c1) / kT + c2, defined for f > -c3 = -0.2 (below it the log argument
    is clipped to the smallest normal number instead of giving NaN).

    Args:
        fT: normalised tendon force (1).
        strain: ``tendon_strain_at_one_norm_force`` (1).

    Returns:
        lT_norm (1).

    Reference: ``DeGrooteFregly2016Muscle::calcTendonForceLengthInverseCurve`` (.h).
    """
    kT = tendon_stiffness_factor(strain)
    return _safe_log((1.0 / _C1) * (jnp.asarray(fT) + _C3)) / kT + _C2


# --- Pennation (constant width, MuscleFixedWidthPennationModel) --------------------------------
def fiber_width(l_opt: Scalars, alpha0: Scalars) -> Array:
    """Constant fibre width (height of the parallelogram) w = l_opt sin(alpha0), m."""
    return jnp.asarray(l_opt) * jnp.sin(alpha0)


def fiber_length_and_cos_pennation(lM_along: Scalars, width: Scalars) -> tuple[Array, Array]:
    """Fibre length and cos(pennation) from the fibre length along the tendon.

    l_M = sqrt(l_M,along^2 + w^2), cos(alpha) = l_M,along / l_M.

    Args:
        lM_along: fibre length projected on the tendon, l_MT - l_T (m).
        width: fibre width w (m).

    Returns:
        ``(l_M, cos_alpha)`` (m, 1). With w = 0 and l_M,along = 0 both are 0 (no NaN).

    Reference: ``DeGrooteFregly2016Muscle::calcMuscleLengthInfoHelper`` (.cpp).
    """
    lM = _safe_sqrt(jnp.asarray(lM_along) ** 2 + jnp.asarray(width) ** 2)
    return lM, safe_div(lM_along, lM)


def cos_pennation_angle(lM: Scalars, width: Scalars) -> Array:
    """cos(alpha) = sqrt(1 - (w / l_M)^2) for fibre length l_M and width w (0 if l_M <= w)."""
    return _safe_sqrt(1.0 - safe_div(width, lM) ** 2)


def pennation_angle(lM: Scalars, width: Scalars) -> Array:
    """Pennation angle alpha = asin(w / l_M), rad (OpenSim's ``mli.pennationAngle``)."""
    return jnp.arcsin(jnp.clip(safe_div(width, lM), -1.0, 1.0))

