"""Hill-type muscle law of OpenSim 4.6's ``DeGrooteFregly2016Muscle``, as pure JAX functions.

Reference: ``OpenSim/Actuators/DeGrooteFregly2016Muscle.h`` and ``.cpp`` (opensim-core 4.6), which
modify De Groote et al. (2016), Ann. Biomed. Eng. 44(10), supplement; every constant below is
OpenSim's, not the paper supplement's (OpenSim's differ: see the comments).

Two layers:

- elementwise curves on normalised quantities (``active_force_length``, ``passive_force_length``,
  ``force_velocity`` and its inverse, ``tendon_force_length`` and its inverse and derivative) and
  the constant-width pennation helpers;
- muscle-level functions of plain parameter arrays (``F0, l_opt, l_ts, alpha0, vmax``, each of
  shape ``(n_muscles,)`` or broadcastable), path length ``lMT`` and lengthening speed ``vMT`` and
  activation: the rigid tendon (``rigid_tendon_force``), and the compliant tendon in OpenSim's
  ``explicit`` mode with the normalised tendon force ``fT`` as the state
  (``compliant_tendon``: forces and d fT / dt) and its initial equilibrium
  (``compliant_tendon_equilibrium``, as ``computeInitialFiberEquilibrium``).

Everything is elementwise, so the functions take arrays of any common shape, or scalars under
``jax.vmap``. SI units: N, m, m/s, s; ``vmax`` is in optimal fibre lengths per second (OpenSim's
``max_contraction_velocity``). The dtype follows the inputs (constants are Python floats).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float

__all__ = [
    "PASSIVE_STRAIN",
    "TENDON_STRAIN",
    "MIN_NORM_FIBER_LENGTH",
    "MIN_NORM_TENDON_FORCE",
    "MAX_NORM_TENDON_FORCE",
    "MuscleForces",
    "Equilibrium",
    "active_force_length",
    "passive_force_length",
    "force_velocity",
    "force_velocity_inverse",
    "tendon_stiffness_factor",
    "tendon_force_length",
    "tendon_force_length_derivative",
    "tendon_force_length_inverse",
    "fiber_width",
    "fiber_length_and_cos_pennation",
    "cos_pennation_angle",
    "pennation_angle",
    "rigid_tendon_force",
    "compliant_tendon",
    "compliant_tendon_equilibrium_residual",
    "compliant_tendon_equilibrium",
]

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
MIN_NORM_TENDON_FORCE = 0.0  # bracket of the equilibrium bisection (m_minNormTendonForce)
MAX_NORM_TENDON_FORCE = 5.0  # (m_maxNormTendonForce)

# Values a muscle gets from ``DeGrooteFregly2016Muscle.replaceMuscles`` on the model's
# Millard2012EquilibriumMuscles (copied from their FiberForceLengthCurve and
# TendonForceLengthCurve ``strain_at_one_norm_force``; checked in OpenSim 4.6). OpenSim's own
# property defaults are 0.6 and 0.049.
PASSIVE_STRAIN = 0.7
TENDON_STRAIN = 0.049

_BISECTION_ITERS = 64  # 5 / 2**64 is below float64 resolution: the bracket collapses to a point


# --- AD-safe primitives ------------------------------------------------------------------------
def _safe_div(num, den):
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
    return b1 * jnp.exp(-0.5 * _safe_div((x - b2) ** 2, s * s))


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
    return lM, _safe_div(lM_along, lM)


def cos_pennation_angle(lM: Scalars, width: Scalars) -> Array:
    """cos(alpha) = sqrt(1 - (w / l_M)^2) for fibre length l_M and width w (0 if l_M <= w)."""
    return _safe_sqrt(1.0 - _safe_div(width, lM) ** 2)


def pennation_angle(lM: Scalars, width: Scalars) -> Array:
    """Pennation angle alpha = asin(w / l_M), rad (OpenSim's ``mli.pennationAngle``)."""
    return jnp.arcsin(jnp.clip(_safe_div(width, lM), -1.0, 1.0))


# --- Muscle level ------------------------------------------------------------------------------
class MuscleForces(eqx.Module):
    """Forces and fibre kinematics of a muscle-tendon unit (arrays of the common input shape).

    ``active`` is a f_L f_V F0 cos(alpha); ``passive`` is (f_PE + beta vM_norm) F0 cos(alpha)
    (elastic plus damping, OpenSim's ``getPassiveFiberForceAlongTendon``). With a rigid tendon
    ``total = active + passive``; in the explicit compliant mode ``total = F0 fT``, which differs
    from ``active + passive`` by the damping force along the tendon (see
    ``compliant_tendon``).
    """

    total: Array  # N, tendon force along the path (pulls the attachments together)
    active: Array  # N, active fibre force along the tendon
    passive: Array  # N, passive (elastic + damping) fibre force along the tendon
    fiber_length: Array  # m
    fiber_velocity: Array  # m/s, lengthening positive
    pennation_angle: Array  # rad


def rigid_tendon_force(
    F0: Scalars,
    l_opt: Scalars,
    l_ts: Scalars,
    alpha0: Scalars,
    vmax: Scalars,
    lMT: Scalars,
    vMT: Scalars,
    activation: Scalars,
    fiber_damping: Scalars = 0.0,
    passive_strain: Scalars = PASSIVE_STRAIN,
    width_scale: float = 1.0,
) -> MuscleForces:
    """Tendon force of a muscle with an inextensible tendon (``ignore_tendon_compliance``).

    l_T = l_ts; l_M,along = l_MT - l_ts; l_M = sqrt(l_M,along^2 + w^2), w = l_opt sin(alpha0);
    cos(alpha) = l_M,along / l_M; v_M = v_MT cos(alpha); vM_norm = v_M / (vmax l_opt);
    F_M = F0 (a f_L(l_M / l_opt) f_V(vM_norm) + f_PE(l_M / l_opt) + beta vM_norm);
    F_T = F_M cos(alpha).

    Args:
        F0: max isometric force (N).
        l_opt: optimal fibre length (m).
        l_ts: tendon slack length (m).
        alpha0: pennation angle at optimal fibre length (rad).
        vmax: max contraction velocity (l_opt/s).
        lMT: muscle-tendon (path) length (m).
        vMT: path lengthening speed (m/s).
        activation: a (1).
        fiber_damping: beta (1, multiplies F0 vM_norm).
        passive_strain: passive fibre strain at one normalised force (1).
        width_scale: active force-length width scale (1).

    Returns:
        ``MuscleForces``.

    Reference: ``DeGrooteFregly2016Muscle::calcMuscleLengthInfoHelper``,
    ``calcFiberVelocityInfoHelper`` (rigid branch) and ``calcMuscleDynamicsInfoHelper`` (.cpp).
    """
    w = fiber_width(l_opt, alpha0)
    lM, cos_a = fiber_length_and_cos_pennation(jnp.asarray(lMT) - l_ts, w)
    lM_norm = lM / l_opt
    vM = vMT * cos_a
    vM_norm = vM / (vmax * l_opt)
    active = F0 * (activation * active_force_length(lM_norm, width_scale) * force_velocity(vM_norm))
    passive = F0 * passive_force_length(lM_norm, passive_strain) + F0 * fiber_damping * vM_norm
    active_t, passive_t = active * cos_a, passive * cos_a
    return MuscleForces(
        total=(active + passive) * cos_a,
        active=active_t,
        passive=passive_t,
        fiber_length=lM,
        fiber_velocity=vM,
        pennation_angle=pennation_angle(lM, w),
    )


def compliant_tendon(
    F0: Scalars,
    l_opt: Scalars,
    l_ts: Scalars,
    alpha0: Scalars,
    vmax: Scalars,
    lMT: Scalars,
    vMT: Scalars,
    activation: Scalars,
    fT: Scalars,
    fiber_damping: Scalars = 0.0,
    passive_strain: Scalars = PASSIVE_STRAIN,
    tendon_strain: Scalars = TENDON_STRAIN,
    width_scale: float = 1.0,
) -> tuple[MuscleForces, Array]:
    """Forces of a compliant-tendon muscle in OpenSim's explicit mode, state fT, and d fT / dt.

    l_T = l_ts f_T^-1(fT); l_M,along = l_MT - l_T; l_M = sqrt(l_M,along^2 + w^2);
    cos(alpha) = l_M,along / l_M; f_V = (fT / cos(alpha) - f_PE) / (a f_L);
    vM_norm = f_V^-1(f_V); v_M = vM_norm vmax l_opt; tendon force F_T = F0 fT;
    v_T = v_MT - v_M / cos(alpha), d fT/dt = (v_T / l_ts) f_T'(l_T / l_ts),
    f_T' = c1 kT exp(kT (lT_norm - c2)).

    ``active`` = F0 a f_L f_V cos(alpha) and ``passive`` = F0 (f_PE + beta vM_norm) cos(alpha).
    As in OpenSim, the damping term is left out of the force-velocity inversion, so with
    beta != 0 the fibre force along the tendon differs from F_T by F0 beta vM_norm cos(alpha).

    Args:
        F0, l_opt, l_ts, alpha0, vmax, lMT, vMT, activation: as in ``rigid_tendon_force``.
        fT: normalised tendon force, the state (1).
        fiber_damping: beta (1); does not enter d fT / dt.
        passive_strain: passive fibre strain at one normalised force (1).
        tendon_strain: tendon strain at one normalised force (1).
        width_scale: active force-length width scale (1).

    Returns:
        ``(MuscleForces, d fT / dt)``: ``total`` = F0 fT (N); the rate in 1/s.

    Reference: ``DeGrooteFregly2016Muscle::calcMuscleLengthInfoHelper``,
    ``calcFiberVelocityInfoHelper`` (explicit branch), ``calcMuscleDynamicsInfoHelper``,
    ``computeStateVariableDerivatives`` (.cpp).
    """
    # calcMuscleLengthInfoHelper with the tendon length from the state fT.
    lT_norm = tendon_force_length_inverse(fT, tendon_strain)
    w = fiber_width(l_opt, alpha0)
    lM, cos_a = fiber_length_and_cos_pennation(lMT - l_ts * lT_norm, w)
    lM_norm = lM / l_opt
    fL = active_force_length(lM_norm, width_scale)
    fPE = passive_force_length(lM_norm, passive_strain)
    # calcFiberVelocityInfoHelper, explicit branch: invert f_V for the fibre force fT / cos(alpha).
    # OpenSim leaves the damping term out of this inversion (see the docstring).
    fV = _safe_div(_safe_div(fT, cos_a) - fPE, activation * fL)
    vM_norm = force_velocity_inverse(fV)
    vM = vM_norm * (vmax * l_opt)
    vT_norm = (vMT - _safe_div(vM, cos_a)) / l_ts
    # computeStateVariableDerivatives: d fT/dt = (d f_T / d lT_norm) * d lT_norm / dt.
    dfT_dt = vT_norm * tendon_force_length_derivative(lT_norm, tendon_strain)
    # calcMuscleDynamicsInfoHelper.
    active = F0 * (activation * fL * fV)
    passive = F0 * fPE + F0 * fiber_damping * vM_norm
    forces = MuscleForces(
        total=F0 * fT,
        active=active * cos_a,
        passive=passive * cos_a,
        fiber_length=lM,
        fiber_velocity=vM,
        pennation_angle=pennation_angle(lM, w),
    )
    return forces, dfT_dt


def compliant_tendon_equilibrium_residual(
    fT: Scalars,
    l_opt: Scalars,
    l_ts: Scalars,
    alpha0: Scalars,
    vmax: Scalars,
    lMT: Scalars,
    vMT: Scalars,
    activation: Scalars,
    fiber_damping: Scalars = 0.0,
    passive_strain: Scalars = PASSIVE_STRAIN,
    tendon_strain: Scalars = TENDON_STRAIN,
    width_scale: float = 1.0,
) -> Array:
    """Normalised equilibrium residual (F_T - F_M cos(alpha)) / F0 with d fT/dt = 0.

    The implicit-mode residual OpenSim's initial equilibrium uses: the tendon does not stretch,
    so the fibre takes all of v_MT: v_M = v_MT cos(alpha),
    r(fT) = fT - (a f_L f_V(vM_norm) + f_PE + beta vM_norm) cos(alpha),
    with l_M, alpha from l_T = l_ts f_T^-1(fT).

    Reference: ``DeGrooteFregly2016Muscle::calcEquilibriumResidual`` and
    ``calcFiberVelocityInfoHelper`` (implicit branch) (.h, .cpp).
    """
    lT_norm = tendon_force_length_inverse(fT, tendon_strain)
    w = fiber_width(l_opt, alpha0)
    lM, cos_a = fiber_length_and_cos_pennation(lMT - l_ts * lT_norm, w)
    lM_norm = lM / l_opt
    vM_norm = vMT * cos_a / (vmax * l_opt)
    fM = (
        activation * active_force_length(lM_norm, width_scale) * force_velocity(vM_norm)
        + passive_force_length(lM_norm, passive_strain)
        + fiber_damping * vM_norm
    )
    return fT - fM * cos_a


class Equilibrium(eqx.Module):
    """Result of ``compliant_tendon_equilibrium`` (arrays of the common input shape)."""

    fT: Array  # normalised tendon force at equilibrium (1)
    residual: Array  # normalised residual there (1); ~1e-16 where bracketed
    bracketed: Bool[Array, "*n_muscles"]  # False: residual has one sign on [0, 5] (OpenSim throws)


def compliant_tendon_equilibrium(
    l_opt: Scalars,
    l_ts: Scalars,
    alpha0: Scalars,
    vmax: Scalars,
    lMT: Scalars,
    vMT: Scalars,
    activation: Scalars,
    fiber_damping: Scalars = 0.0,
    passive_strain: Scalars = PASSIVE_STRAIN,
    tendon_strain: Scalars = TENDON_STRAIN,
    width_scale: float = 1.0,
) -> Equilibrium:
    """Initial normalised tendon force fT, as OpenSim's ``computeInitialFiberEquilibrium``.

    Solves ``compliant_tendon_equilibrium_residual(fT) = 0`` by bisection on [0, 5] with
    OpenSim's update rule (right = mid if r(mid) r(left) < 0, else left = mid), run a fixed 64
    times so that the bracket collapses to float resolution (OpenSim stops at a width of 1e-10
    and returns the last midpoint, so the two agree to about 1e-10). The solve is wrapped in
    ``jax.lax.custom_root``: derivatives come from the implicit function theorem,
    d fT = -(dr/dfT)^-1 dr, not from the loop. jit- and vmap-able; elementwise.

    Args:
        l_opt, l_ts, alpha0, vmax: muscle parameters (m, m, rad, l_opt/s).
        lMT, vMT: path length (m) and lengthening speed (m/s).
        activation: a (1).
        fiber_damping, passive_strain, tendon_strain, width_scale: as ``compliant_tendon``.

    Returns:
        ``Equilibrium``: ``fT``, its ``residual`` and ``bracketed`` (where False, r(0) and r(5)
        have the same sign, OpenSim would throw, and ``fT`` is an end of the bracket).

    Reference: ``DeGrooteFregly2016Muscle::computeInitialFiberEquilibrium`` (.cpp) and
    ``OpenSim::solveBisection`` (``OpenSim/Common/CommonUtilities.cpp``).
    """
    args = jnp.broadcast_arrays(
        *(jnp.asarray(x) for x in (l_opt, l_ts, alpha0, vmax, lMT, vMT, activation,
                                   fiber_damping, passive_strain, tendon_strain))
    )
    dtype = jnp.result_type(*args, float)
    args = [x.astype(dtype) for x in args]
    shape = args[0].shape

    def residual(fT):
        *p, beta, e0, eT = args
        return compliant_tendon_equilibrium_residual(fT, *p, beta, e0, eT, width_scale)

    def bisect(f, guess):
        left = jnp.full(shape, MIN_NORM_TENDON_FORCE, dtype)
        right = jnp.full(shape, MAX_NORM_TENDON_FORCE, dtype)

        def body(_, carry):
            left, right, r_left = carry
            mid = 0.5 * (left + right)
            r_mid = f(mid)
            go_left = r_mid * r_left < 0
            return (
                jnp.where(go_left, left, mid),
                jnp.where(go_left, mid, right),
                jnp.where(go_left, r_left, r_mid),
            )

        left, right, _ = lax.fori_loop(0, _BISECTION_ITERS, body, (left, right, f(left)))
        return 0.5 * (left + right)

    def tangent_solve(g, y):
        # The residual is elementwise, so its Jacobian is diagonal: diag = g(1).
        return y / g(jnp.ones_like(y))

    guess = jnp.full(shape, 0.5 * (MIN_NORM_TENDON_FORCE + MAX_NORM_TENDON_FORCE), dtype)
    fT = lax.custom_root(residual, guess, bisect, tangent_solve)
    r_lo = lax.stop_gradient(residual(jnp.full(shape, MIN_NORM_TENDON_FORCE, dtype)))
    r_hi = lax.stop_gradient(residual(jnp.full(shape, MAX_NORM_TENDON_FORCE, dtype)))
    return Equilibrium(fT=fT, residual=residual(fT), bracketed=r_lo * r_hi < 0)
