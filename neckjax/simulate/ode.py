"""Forward simulation with diffrax: the vector field, ``simulate`` and ``simulate_batch``.

The vector field reads as the pipeline: kinematics -> forces -> dynamics.

    State(q, u, fiber)     diffrax's y: coordinates (rad), speeds (rad/s), and for compliant
                           tendons the normalised tendon forces (1)
    args = (model, scenario, options)

``options`` (:class:`Options`) is static: which force elements are on and how. ``model`` and
``scenario`` are array pytrees: ``simulate_batch`` vmaps over either or both in one compiled
call. Solver failures are returned per run (``Trajectory.result``), never raised.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import forces as F
from ..core.spatial import safe_norm
from ..dynamics import rigid_body as dynamics
from ..dynamics import torso as torso_lib
from ..dynamics.torso import TorsoMotion, base_motion
from ..forces import muscle as muscle_law
from ..forces.ligament import ligament_force
from ..kinematics import chain as K
from ..model.build import Model
from ..model.coupled import CoupledModel

if TYPE_CHECKING:
    import diffrax

MUSCLE_MODES = ("none", "rigid", "compliant")
ADJOINTS = ("replay", "checkpoint")
MAX_CONTRACTION_VELOCITY = 10.0  # l_opt/s, as DeGrooteFregly2016Muscle.replaceMuscles sets it


@dataclasses.dataclass(frozen=True)
class Options:
    """Static simulation options (a change recompiles).

    Attributes:
        muscles: "none", "rigid" (inextensible tendons) or "compliant" (explicit tendon-force state).
        ligaments: the 80 ligament elements on/off.
        bushings: the .osim's rotational bushings on/off (off by default, as in the paper).
        gravity: gravity on/off.
        log_base: base of the logarithm in the ligament rate law (eq. 4): math.e (default) or 10.
        smooth_ligaments: the C1-smooth ligament law (for gradient-based fitting).
        ligament_rate: the rate factor of eq. 4 on (default); off = quasi-static ligaments (m_rate = 0).
        load_frame: "ground" or "body": the frame the external force is given in.
        load_body: index of the body the external load acts on.
        free_torso: the torso is a free body (6 DOF) instead of fixed to ground.
        rtol, atol: step-size controller tolerances; max_steps: the solver's step budget.
        pcoeff, icoeff: the PID step-size controller's coefficients (diffrax's): the default 0.4,
            0.3 is a PI controller; 0, 1 is its integral controller.
        load_breakpoints: end solver steps at the load's sample times (``Scenario.load_t``), where
            its linear interpolation has kinks (diffrax's ``ClipStepSizeController`` with these
            ``step_ts``; default on). A step across a kink has an error that its error estimate
            does not bound (docs/solver.md).
        solver: "tsit5" (default), "bosh3", "dopri5", "dopri8" or "kvaerno5" (implicit); see README.
        dt0: first step (s). Explicit rather than diffrax's estimate, whose trial evaluation put
            NaNs into reverse-mode gradients; 1e-5 s is below this model's stability limit.
        adjoint: how reverse mode goes through the solver: "replay" (default; the accepted steps
            only, ``neckjax.simulate.replay``) or "checkpoint" (diffrax's ``RecursiveCheckpointAdjoint``
            with every step stored). Both give the derivative of the same discrete solution;
            "replay" needs an explicit solver (with "kvaerno5" the checkpointed adjoint is used).
    """

    muscles: str = "rigid"
    ligaments: bool = True
    bushings: bool = False
    gravity: bool = True
    log_base: float = math.e
    smooth_ligaments: bool = False
    ligament_rate: bool = True
    load_frame: str = "ground"
    load_body: int = 8
    free_torso: bool = False
    rtol: float = 1e-6
    atol: float = 1e-8
    max_steps: int = 30_000
    pcoeff: float = 0.4
    icoeff: float = 0.3
    load_breakpoints: bool = True
    solver: str = "tsit5"
    dt0: float = 1e-5
    adjoint: str = "replay"

    def __post_init__(self):
        if self.muscles not in MUSCLE_MODES:
            raise ValueError(f"muscles must be one of {MUSCLE_MODES}, got {self.muscles!r}")
        if self.load_frame not in ("ground", "body"):
            raise ValueError(f"load frame must be 'ground' or 'body', got {self.load_frame!r}")
        if self.log_base not in (math.e, 10.0, 10):
            raise ValueError(f"log_base must be e or 10, got {self.log_base!r}")
        if self.solver not in SOLVER_NAMES:
            raise ValueError(f"solver must be one of {SOLVER_NAMES}, got {self.solver!r}")
        if self.adjoint not in ADJOINTS:
            raise ValueError(f"adjoint must be one of {ADJOINTS}, got {self.adjoint!r}")
        if not (self.pcoeff >= 0 and self.icoeff > 0):
            raise ValueError(f"the step-size controller needs pcoeff >= 0 and icoeff > 0, got {self.pcoeff}, "
                             f"{self.icoeff}")

    def controller(self, scenario: Scenario | None = None) -> diffrax.AbstractAdaptiveStepSizeController:
        """The step-size controller these options select for ``scenario`` (needed with
        ``load_breakpoints``: its load's sample times)."""
        import diffrax

        pid = diffrax.PIDController(rtol=self.rtol, atol=self.atol, pcoeff=self.pcoeff, icoeff=self.icoeff)
        if not self.load_breakpoints:
            return pid
        if scenario is None:
            raise ValueError("load_breakpoints: the controller needs the scenario (its load's sample times)")
        return diffrax.ClipStepSizeController(pid, step_ts=scenario.load_t)


class State(eqx.Module):
    q: Float[Array, " n_dof"]
    u: Float[Array, " n_dof"]
    fiber: Float[Array, " n_fiber"]  # normalised tendon forces (compliant) or shape (0,)
    torso: Float[Array, "13"] | None = None  # free torso: position, quaternion, spatial velocity


class Scenario(eqx.Module):
    """Inputs of one run (arrays; batch them with a leading axis)."""

    q0: Float[Array, " n_dof"]  # rad
    u0: Float[Array, " n_dof"]  # rad/s
    activation: Float[Array, " n_muscles"]  # 1, the baseline (constant without a reflex)
    fiber_damping: Float[Array, ""]  # 1
    load_t: Float[Array, " n_samples"]  # s, non-decreasing
    load_force: Float[Array, "n_samples 3"]  # N
    load_point: Float[Array, "3"]  # m, in the load body's frame
    free: Float[Array, " n_dof"]  # 1 = free, 0 = locked at q0
    ts: Float[Array, " n_out"]  # output times, s (ts[0] = start)
    torso: TorsoMotion | None = None  # prescribed torso motion (neckjax.dynamics.torso); None: fixed torso
    torso_state0: Float[Array, "13"] | None = None  # free torso (Options.free_torso): initial state
    # reflex (scenario "reflex"; None: none): activation moves from the baseline towards
    # reflex_activation from reflex_onset on, as 1 - exp(-(t - onset) / rise)
    reflex_activation: Float[Array, " n_muscles"] | None = None  # 1
    reflex_onset: Float[Array, ""] | None = None  # s
    reflex_rise: Float[Array, ""] | None = None  # s


class Trajectory(eqx.Module):
    ts: Float[Array, "*batch n_out"]
    q: Float[Array, "*batch n_out n_dof"]
    u: Float[Array, "*batch n_out n_dof"]
    fiber: Float[Array, "*batch n_out n_fiber"]
    result: Array  # per run: 0 successful, 1 max_steps reached, 2 other solver failure
    num_steps: Array
    torso: Float[Array, "*batch n_out 13"] | None = None  # free torso states (neckjax.dynamics.torso)

    @property
    def ok(self):
        return np.asarray(self.result) == 0


# --- stage functions ----------------------------------------------------------------------------

class ElementKinematics(eqx.Module):
    """Where the force elements are and how fast they lengthen, at one state (ground frame).

    ``muscle_length`` etc. are what the force laws read; the rest is what maps element forces
    to generalized forces (``J``, the points and unit vectors the forces act along).
    """

    R: Array  # (n_bodies, 3, 3)
    o: Array  # (n_bodies, 3) body origins, m
    J: Array  # (n_bodies, 6, n_dof) body Jacobians (angular; origin velocity)
    twist: Array  # (n_bodies, 6) = J u
    axis: Array  # (n_dof, 3) world axis of each dof times its slope
    center: Array  # (n_dof, 3) origin of each dof's joint frame, m
    muscle_length: Array  # (n_muscles,) m
    muscle_speed: Array  # (n_muscles,) m/s, lengthening positive
    seg_point_a: Array  # (n_segments, 3) m, first point of each path segment
    seg_point_b: Array  # (n_segments, 3) m
    seg_dir: Array  # (n_segments, 3) unit vector a -> b
    ligament_length: Array  # (n_ligaments,) m
    ligament_speed: Array  # (n_ligaments,) m/s
    lig_point_1: Array  # (n_ligaments, 3)
    lig_point_2: Array  # (n_ligaments, 3)
    lig_dir: Array  # (n_ligaments, 3) unit vector 1 -> 2
    com: Array  # (n_bodies, 3) mass centres, m
    load_point: Array  # (3,) m
    bushing_angle: Array  # (n_bushings, 3) rad, body-fixed XYZ of R1^T R2 (empty when bushings are off)
    bushing_rate: Array  # (n_bushings, 3) rad/s
    bushing_N: Array  # (n_bushings, 3, 3) angle rates per angular velocity of 2 in 1, in 2's frame


def _unit(d):
    L = safe_norm(d)
    return L, d / jnp.where(L > 0, L, 1.0)[..., None]


def _bushing_N(theta):
    """Simbody calcNForBodyXYZInBodyFrame: theta_dot = N(theta) w (w in the rotated frame)."""
    s1, c1 = jnp.sin(theta[..., 1]), jnp.cos(theta[..., 1])
    c1 = jnp.where(jnp.abs(c1) < 1e-12, 1e-12, c1)  # gimbal lock: finite, so reverse mode stays NaN-free
    s2, c2 = jnp.sin(theta[..., 2]), jnp.cos(theta[..., 2])
    z, one = jnp.zeros_like(s1), jnp.ones_like(s1)
    return jnp.stack([jnp.stack([c2 / c1, -s2 / c1, z], -1),
                      jnp.stack([s2, c2, z], -1),
                      jnp.stack([-s1 * c2 / c1, s1 * s2 / c1, one], -1)], -2)


def element_kinematics(model: Model, scenario: Scenario, options: Options, q, u) -> ElementKinematics:
    """Kinematics stage: frames, Jacobians, path lengths and lengthening speeds (one tree pass)."""
    t = model.topology
    R, o, W, C = K.frames_and_axes(model, q)
    J = K.body_jacobians(t, o, W, C)
    twist = jnp.einsum("bsk,k->bs", J, u)
    # every body-fixed point at once: the muscles' path points, both ends of each ligament, the
    # bodies' mass centres and the load point
    b1 = tuple(i for i, _ in t.ligament_bodies)
    b2 = tuple(j for _, j in t.ligament_bodies)
    nl, n_pts, nb = len(t.ligament_names), len(t.point_body), len(t.body_names)
    lb = options.load_body
    local = [model.muscles.points] + ([model.ligaments.p1, model.ligaments.p2] if nl else []) + [
        model.bodies.com, scenario.load_point[None]]
    owners = tuple(t.point_body) + (b1 + b2 if nl else ()) + tuple(range(nb)) + (lb,)
    xs, vs = K.points_and_velocities(R, o, twist, owners, jnp.concatenate(local))
    com, load_point = xs[-nb - 1:-1], xs[-1]
    xs, vs = xs[:-nb - 1], vs[:-nb - 1]
    x, v = xs[:n_pts], vs[:n_pts]
    # muscles: straight segments between path points; ligaments: from end 1 to end 2
    a = tuple(s[0] for s in t.segments)
    b = tuple(s[1] for s in t.segments)
    owner = tuple(t.point_muscle[s[0]] for s in t.segments)
    xa, xb = K.gather(a, x), K.gather(b, x)
    x1, x2 = xs[n_pts:n_pts + nl], xs[n_pts + nl:]
    ns = len(a)
    lengths, dirs = _unit(jnp.concatenate([xb - xa, x2 - x1]))
    speeds = jnp.sum(dirs * jnp.concatenate([K.gather(b, v) - K.gather(a, v), vs[n_pts + nl:] - vs[n_pts:n_pts + nl]]),
                     axis=-1)
    seg_len, seg_dir, seg_speed = lengths[:ns], dirs[:ns], speeds[:ns]
    lig_len, lig_dir, lig_speed = lengths[ns:], dirs[ns:], speeds[ns:]
    nm = len(t.muscle_names)
    muscle_ls = K.scatter_sum(owner, jnp.stack([seg_len, seg_speed], axis=-1), nm)  # length and speed
    # bushings: deflection of frame 2 in frame 1 and its rate
    if options.bushings and t.bushing_names:
        i1 = jnp.asarray([i for i, _ in t.bushing_bodies], dtype=jnp.int32)
        i2 = jnp.asarray([j for _, j in t.bushing_bodies], dtype=jnp.int32)
        theta = F.bushing.deflection(R[i1], R[i2])
        N = _bushing_N(theta)
        w_rel = jnp.einsum("nji,nj->ni", R[i2], twist[i2, :3] - twist[i1, :3])  # in frame 2
        theta_dot = jnp.einsum("nij,nj->ni", N, w_rel)
    else:
        theta = theta_dot = jnp.zeros((0, 3), dtype=q.dtype)
        N = jnp.zeros((0, 3, 3), dtype=q.dtype)
    return ElementKinematics(
        R=R, o=o, J=J, twist=twist, axis=W, center=C,
        muscle_length=muscle_ls[:, 0], muscle_speed=muscle_ls[:, 1],
        seg_point_a=xa, seg_point_b=xb, seg_dir=seg_dir,
        ligament_length=lig_len, ligament_speed=lig_speed, lig_point_1=x1, lig_point_2=x2, lig_dir=lig_dir,
        com=com, load_point=load_point, bushing_angle=theta, bushing_rate=theta_dot, bushing_N=N)


class ElementForces(eqx.Module):
    """Forces of every element at one state (the analysis reads these)."""

    muscle: muscle_law.MuscleForces | None  # tendon force and its active/passive parts, N
    ligament: Array  # (n_ligaments,) tension, N (zeros when ligaments are off)
    bushing: Array  # (n_bushings, 3) generalized forces on the deflection angles, N m
    gravity: Array  # (n_bodies, 3) weight of each body, N, ground
    external: Array  # (3,) external force, N, ground
    fiber_rate: Array  # (n_fiber,) d fT / dt of compliant tendons (empty otherwise)


def muscle_activation(model: Model, scenario: Scenario, t):
    """Every muscle's activation at time ``t``: the baseline times the model's ``activation``
    factor; with a reflex, from its onset on, a first-order rise towards the reflex level (times
    the ``reflex`` factor) with time constant ``reflex_rise``. At most 1."""
    M = model.muscles
    a = scenario.activation * M.activation_factor
    if scenario.reflex_activation is not None:
        a1 = scenario.reflex_activation * M.reflex_factor
        s = jnp.maximum(t - scenario.reflex_onset, 0.0)
        a = a + (a1 - a) * -jnp.expm1(-s / scenario.reflex_rise)
    return jnp.minimum(a, 1.0)


def muscle_law_args(model: Model, scenario: Scenario, t, kin: ElementKinematics, speed=None):
    """The positional arguments of the muscle laws (``neckjax.forces.muscle``) at ``kin``, with
    the path lengthening speeds ``speed`` (default: the kinematics' own)."""
    M = model.muscles
    return (M.max_isometric_force, M.optimal_fiber_length, M.tendon_slack_length, M.pennation_angle_at_optimal,
            MAX_CONTRACTION_VELOCITY, kin.muscle_length, kin.muscle_speed if speed is None else speed,
            muscle_activation(model, scenario, t))


def ligament_tensions(model: Model, options: Options, kin: ElementKinematics, speed=None):
    """Every ligament's tension (N) at ``kin``, with the lengthening speeds ``speed`` (default:
    the kinematics' own); m_rate 0 where the options turn the rate law off."""
    L = model.ligaments
    m_rate = L.m_rate if options.ligament_rate else jnp.zeros_like(L.m_rate)
    return ligament_force(kin.ligament_length, kin.ligament_speed if speed is None else speed, L.rest_length,
                          L.area, L.toe_strain, L.E_toe, L.E_lin, m_rate, log_base=options.log_base,
                          smooth=options.smooth_ligaments)


def element_forces(model: Model, options: Options, scenario: Scenario, t, kin: ElementKinematics,
                   fiber, base_R=None) -> ElementForces:
    """Forces stage: every force law at the element kinematics ``kin``.

    ``base_R``: orientation of a free torso (the kinematics are then in its frame); a prescribed
    torso motion's is read from the scenario.
    """
    dt = kin.com.dtype
    mf, fiber_rate = None, jnp.zeros_like(fiber)
    if options.muscles != "none":
        common = muscle_law_args(model, scenario, t, kin)
        if options.muscles == "rigid":
            mf = muscle_law.rigid_tendon_force(*common, fiber_damping=scenario.fiber_damping)
        else:
            mf, fiber_rate = muscle_law.compliant_tendon(*common, fiber, fiber_damping=scenario.fiber_damping)
    if options.ligaments:
        lig = ligament_tensions(model, options, kin)
    else:
        lig = jnp.zeros_like(kin.ligament_length)
    if options.bushings and model.topology.bushing_names:
        bus = F.bushing.bushing_torque(kin.bushing_angle, kin.bushing_rate, model.bushings.stiffness,
                                       model.bushings.damping)
    else:
        bus = jnp.zeros_like(kin.bushing_angle)
    g = model.gravity
    f = F.external.load_force(t, scenario.load_t, scenario.load_force)
    if scenario.torso is not None or base_R is not None:  # the kinematics are in the moving torso's frame
        R0 = base_R if base_R is not None else base_motion(scenario.torso, t)[0]
        g = R0.T @ g
        f = f if options.load_frame == "body" else R0.T @ f
    grav = (model.bodies.mass[:, None] * g[None, :] if options.gravity
            else jnp.zeros((len(model.topology.body_names), 3), dtype=dt))
    ext = kin.R[options.load_body] @ f if options.load_frame == "body" else f
    return ElementForces(muscle=mf, ligament=lig, bushing=bus, gravity=grav, external=ext, fiber_rate=fiber_rate)


def body_wrenches(model: Model, options: Options, kin: ElementKinematics, forces: ElementForces):
    """Wrench (moment about the body origin; force) of every element on every body, (n_bodies, 6)."""
    t = model.topology
    nb = len(t.body_names)
    # every point force of every element, summed into the bodies in one segment sum
    bodies = [tuple(range(nb)), (options.load_body,)]
    points = [kin.com, kin.load_point[None]]
    fs = [forces.gravity, forces.external[None]]
    if forces.muscle is not None:
        owner = tuple(t.point_muscle[s[0]] for s in t.segments)
        f = K.gather(owner, forces.muscle.total)[:, None] * kin.seg_dir  # pulls point a towards b
        bodies += [tuple(t.point_body[s[0]] for s in t.segments), tuple(t.point_body[s[1]] for s in t.segments)]
        points += [kin.seg_point_a, kin.seg_point_b]
        fs += [f, -f]
    if options.ligaments and t.ligament_names:
        f = forces.ligament[:, None] * kin.lig_dir
        bodies += [tuple(i for i, _ in t.ligament_bodies), tuple(j for _, j in t.ligament_bodies)]
        points += [kin.lig_point_1, kin.lig_point_2]
        fs += [f, -f]
    bodies = sum(bodies, ())
    x, f = jnp.concatenate(points), jnp.concatenate(fs)
    rows = [K.point_wrench_rows(kin.o, bodies, x, f)]
    if options.bushings and t.bushing_names:
        # couple on body 2 (ground frame): R2 N^T f, and its opposite on body 1 (Simbody LinearBushing)
        i1 = tuple(i for i, _ in t.bushing_bodies)
        i2 = tuple(j for _, j in t.bushing_bodies)
        m2 = jnp.einsum("nij,nkj,nk->ni", K.gather(i2, kin.R), kin.bushing_N, forces.bushing)
        z = jnp.zeros_like(m2)
        rows += [jnp.concatenate([m2, z], -1), jnp.concatenate([-m2, z], -1)]
        bodies = bodies + i2 + i1
    return K.scatter_sum(bodies, jnp.concatenate(rows), nb)  # every wrench summed into the bodies at once


def tree_of(model):
    """The kinematic tree a model moves and the map of its coordinates: ``(tree, P)``, with
    ``P`` None for the 20-DOF model (its coordinates are the tree's) and the constant (24, 6)
    coupler matrix for the coupled variant (:class:`~neckjax.model.coupled.CoupledModel`: the
    tree's coordinates are ``P q``)."""
    return (model.model, model.P) if isinstance(model, CoupledModel) else (model, None)


def stages(t, y: State, model, scenario: Scenario, options: Options):
    """One evaluation of kinematics -> forces -> dynamics, for every variant: a fixed, prescribed
    or free torso, the 20-DOF model and the coupled 6-DOF map. Returns ``(dy, kin, forces, W)``:
    the state's rate and the stages it came from (for outputs that need them:
    :mod:`neckjax.analysis.head`).

    Dynamics: Jacobian dynamics for a fixed torso, and for a prescribed one with the torso's
    velocity and acceleration; the floating-base ABA with the torso's own equation for a free one
    (with a moving torso the kinematics are in its frame); the reduced equations ``(P^T M P) q̈ = P^T (tau - C)``
    for the coupled variant.
    """
    tree, P = tree_of(model)
    q, u = (y.q, y.u) if P is None else (P @ y.q, P @ y.u)
    R0 = torso_lib.quaternion_rotation(y.torso[3:7]) if options.free_torso else None
    kin = element_kinematics(tree, scenario, options, q, u)
    forces = element_forces(tree, options, scenario, t, kin, y.fiber, base_R=R0)
    W = body_wrenches(tree, options, kin, forces)
    tau = jnp.einsum("bsk,bs->k", kin.J, W)
    torso_rate = None
    if P is not None:
        if options.free_torso or scenario.torso is not None:
            raise ValueError("the mortensen6 variant has a fixed torso")
        qdd = dynamics.coupled_accelerations(tree, P, y.q, y.u, tau, scenario.free)
    elif options.free_torso:
        qdd, base_a = dynamics.aba(tree, q, u, tau, free=scenario.free, base_v=y.torso[7:],
                                   base_f=torso_lib.base_wrench(kin.o, W))
        torso_rate = torso_lib.free_derivative(y.torso, base_a)
    elif scenario.torso is None:
        qdd = dynamics.jacobian_dynamics(tree, kin.R, kin.o, kin.J, kin.axis, kin.center, u, tau, free=scenario.free)
    else:
        _, base_v, base_a = base_motion(scenario.torso, t)
        qdd = dynamics.jacobian_dynamics(tree, kin.R, kin.o, kin.J, kin.axis, kin.center, u, tau,
                                         free=scenario.free, base_v=base_v, base_a=base_a)
    return State(q=y.u * scenario.free, u=qdd, fiber=forces.fiber_rate, torso=torso_rate), kin, forces, W


def vector_field(t, y: State, args):
    """diffrax's vector field of every variant: ``args = (model, scenario, options)`` (:func:`stages`)."""
    model, scenario, options = args
    return _derivative(t, y, model, scenario, options)


@eqx.filter_jit
def _derivative(t, y, model, scenario, options):
    # one jit of its own: a solve traces the vector field three times (diffrax's check of the
    # term, the first stage, the stage loop) and its pullback twice more; with the same argument
    # types these reuse one trace. XLA inlines the call, so the compiled program is the same.
    return stages(t, y, model, scenario, options)[0]


def accelerations(t, y: State, model, scenario, options):
    """q̈ with the element kinematics, forces and body wrenches it came from (:func:`stages`)."""
    dy, kin, forces, W = stages(t, y, model, scenario, options)
    return dy.u, kin, forces, W


def initial_state(model, options: Options, scenario: Scenario) -> State:
    """Initial state: q0, u0, and compliant tendons in equilibrium (as OpenSim's equilibrateMuscles)."""
    q0, u0 = scenario.q0, scenario.u0 * scenario.free
    if options.free_torso and scenario.torso_state0 is None:
        raise ValueError("a free torso needs the scenario's torso_state0 (build it with build_scenario)")
    x0 = scenario.torso_state0 if options.free_torso else None
    if options.muscles != "compliant":
        return State(q=q0, u=u0, fiber=jnp.zeros((0,), dtype=q0.dtype), torso=x0)
    tree, P = tree_of(model)
    M = tree.muscles
    lMT, vMT = K.muscle_lengths_and_speeds(tree, *((q0, u0) if P is None else (P @ q0, P @ u0)))
    eq = muscle_law.compliant_tendon_equilibrium(
        M.optimal_fiber_length, M.tendon_slack_length, M.pennation_angle_at_optimal, MAX_CONTRACTION_VELOCITY,
        lMT, vMT, muscle_activation(model, scenario, scenario.ts[0]), fiber_damping=scenario.fiber_damping)
    return State(q=q0, u=u0, fiber=eq.fT, torso=x0)


# diffrax is imported where a solve is built, not with this module: a command that runs a stored
# program (neckjax.core.executables) never needs it, and it is 0.6 s of start-up
SOLVER_NAMES = ("tsit5", "bosh3", "dopri8", "dopri5", "kvaerno5", "ros34pw2")


def make_solver(name: str):
    """A new diffrax solver of the name (one of :data:`SOLVER_NAMES`; "ros34pw2":
    :class:`neckjax.simulate.rosenbrock.RosenbrockRate`)."""
    import diffrax

    if name == "ros34pw2":
        from .rosenbrock import RosenbrockRate, damping_matrices, stage_rates

        return RosenbrockRate(rates=stage_rates, matrices=damping_matrices)
    return {"tsit5": diffrax.Tsit5, "bosh3": diffrax.Bosh3, "dopri8": diffrax.Dopri8, "dopri5": diffrax.Dopri5,
            "kvaerno5": diffrax.Kvaerno5}[name]()


def _diffeqsolve(model: Model, scenario: Scenario, saveat: diffrax.SaveAt, options: Options):
    import diffrax

    y0 = initial_state(model, options, scenario)
    return diffrax.diffeqsolve(
        diffrax.ODETerm(vector_field), make_solver(options.solver), t0=scenario.ts[0], t1=scenario.ts[-1],
        dt0=options.dt0, y0=y0, args=(model, scenario, options), saveat=saveat,
        stepsize_controller=options.controller(scenario),
        max_steps=options.max_steps, throw=False,
        # Reverse mode through diffrax's own adjoint stores every step (checkpoints = max_steps):
        # recomputing the forward pass from sparse checkpoints rounds differently, flips
        # accept/reject decisions of this stability-limited solve, and the adjoint then no longer
        # matches the forward solution (measured: 1-11 % gradient errors).
        adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=options.max_steps))


def solve(model: Model, scenario: Scenario, options: Options):
    import diffrax

    from . import replay

    solver = make_solver(options.solver)
    if options.adjoint == "replay" and isinstance(solver, diffrax.AbstractERK):
        ts, ys, result, stats = replay.replay_solve(
            (model, scenario), solve=functools.partial(_diffeqsolve, options=options), vector_field=vector_field,
            initial=functools.partial(_initial, options=options), solver=solver, args_extra=options)
    else:
        sol = _diffeqsolve(model, scenario, diffrax.SaveAt(ts=scenario.ts), options)
        ts, ys, result, stats = sol.ts, sol.ys, sol.result, sol.stats
    code = jnp.where(result == diffrax.RESULTS.successful, 0,
                     jnp.where(result == diffrax.RESULTS.max_steps_reached, 1, 2))
    return Trajectory(ts=ts, q=ys.q, u=ys.u, fiber=ys.fiber, result=code, num_steps=stats["num_steps"],
                      torso=ys.torso)


def _initial(model, scenario, options):
    return initial_state(model, options, scenario)


@eqx.filter_jit
def simulate(model: Model, scenario: Scenario, options: Options = Options()) -> Trajectory:
    """Integrate one run. Returns a :class:`Trajectory`; check ``trajectory.ok``."""
    return solve(model, scenario, options)


@eqx.filter_jit
def simulate_batch(model: Model, scenario: Scenario, options: Options = Options(),
                   model_batched: bool = False) -> Trajectory:
    """Integrate a batch in one compiled call.

    Args:
        model: one model, or (``model_batched=True``) models of equal topology stacked along a
            leading axis (e.g. ``jax.tree.map(lambda *x: jnp.stack(x), *models)``).
        scenario: scenarios stacked along a leading axis (same shapes in every run).
    """
    in_axes = (eqx.if_array(0) if model_batched else None, eqx.if_array(0))
    return eqx.filter_vmap(lambda m, s: solve(m, s, options), in_axes=in_axes)(model, scenario)


def stack(items):
    """Stack equal-shaped pytrees (models or scenarios) along a new leading axis."""
    return jax.tree.map(lambda *x: jnp.stack(x), *items)
