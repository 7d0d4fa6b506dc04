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
from jaxtyping import Array, Bool

from .muscle_curves import (
    PASSIVE_STRAIN,
    TENDON_STRAIN,
    Scalars,
    active_force_length,
    fiber_length_and_cos_pennation,
    fiber_width,
    force_velocity,
    force_velocity_inverse,
    passive_force_length,
    pennation_angle,
    safe_div,
    tendon_force_length_derivative,
    tendon_force_length_inverse,
)

__all__ = ['MIN_NORM_TENDON_FORCE', 'MAX_NORM_TENDON_FORCE', 'MuscleForces', 'Equilibrium', 'rigid_tendon_force', 'compliant_tendon', 'compliant_tendon_equilibrium_residual', 'compliant_tendon_equilibrium']


MIN_NORM_TENDON_FORCE = 0.0  # bracket of the equilibrium bisection (m_minNormTendonForce)
MAX_NORM_TENDON_FORCE = 5.0  # (m_maxNormTendonForce)


_BISECTION_ITERS = 64  # 5 / 2**64 is below float64 resolution: the bracket collapses to a point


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
    fV = safe_div(safe_div(fT, cos_a) - fPE, activation * fL)
    vM_norm = force_velocity_inverse(fV)
    vM = vM_norm * (vmax * l_opt)
    vT_norm = (vMT - safe_div(vM, cos_a)) / l_ts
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
