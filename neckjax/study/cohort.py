"""Subject-specific models, isometric strength and activation estimation (Kuo et al., Methods).

- ``neck_length``: the model's C7-T1 to atlanto-occipital joint distance at the neutral posture.
- ``subject_model``: geometry scaled uniformly by neck length (joint offsets, mass centres, path
  points, attachments, muscle optimal fibre and tendon slack lengths, ligament rest lengths, so
  that every element keeps its neutral strain), masses by the subject's head mass (body mass x
  de Leva's head-neck fraction) and inertias by mass x length^2. All subjects share one topology.
- ``isometric_strength``: the force at the skull mass centre that balances the fully activated
  flexors (or lateral flexors) at the neutral posture (see the function for the definition).
- ``estimate_activations``: the paper's relaxed / cocontracted activation sets by linear
  programming (scipy's HiGHS): min (relaxed) or max (cocontracted) total activation holding the
  head and neck in static balance under gravity, SCM fixed at 20 % / 80 %.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..forces import gravity_generalized_forces
from ..forces import muscle as muscle_law
from ..forces.ligament import ligament_force
from ..kinematics import chain as K
from ..model.build import Model
from ..simulate import ode as S

# de Leva 1996 (J Biomech 29:1223-1230, Table 4): head and neck mass as a fraction of body mass.
HEAD_NECK_MASS_FRACTION = {"F": 0.0668, "M": 0.0694}
# Coordinates in the plane of each run type (sagittal: rotations about z; coronal: about x).
SAGITTAL = ("pitch2", "aux7jnt_r3", "aux6jnt_r3", "aux5jnt_r3", "aux4jnt_r3", "aux3jnt_r3", "aux1jnt_r3")
CORONAL = ("roll2", "aux7jnt_r1", "aux6jnt_r1", "aux5jnt_r1", "aux4jnt_r1", "aux3jnt_r1")
# The free coordinates of a planar run of each direction (neckjax.study.runs.free_mask); the others are locked.
PLANE_COORDINATES = {"extension": SAGITTAL, "lateral": CORONAL}
PAPER_BASELINE_STRENGTH = {"flexion": 69.3, "lateral": 28.6}  # N, Kuo et al. (Methods)
SCM_ACTIVATION = {"relaxed": 0.2, "cocontracted": 0.8}
MIN_ACTIVATION = 0.01  # the .osim's minimum activation


_forward_kinematics = eqx.filter_jit(K.forward_kinematics)  # one compiled call, not ~100 eager operations


def neck_length(model: Model) -> float:
    """Distance (m) from the T1-C7 joint centre to the atlanto-occipital (C1-skull) joint centre."""
    t = model.topology
    R, p = _forward_kinematics(model, jnp.zeros(t.n_dof, dtype=model.joints.axis.dtype))
    J = model.joints

    def centre(joint):
        j = t.joint_names.index(joint)
        par = t.parent[j + 1]
        return R[par] @ J.parent_p[j] + p[par]

    return float(jnp.linalg.norm(centre("aux1jnt") - centre("auxt1jnt")))


def scale_geometry(model: Model, s: float) -> Model:
    """Scale every length of the model by ``s`` (uniform, about the torso origin)."""
    leaves = [lambda m: m.joints.parent_p, lambda m: m.joints.child_p, lambda m: m.bodies.com,
              lambda m: m.muscles.points, lambda m: m.muscles.optimal_fiber_length,
              lambda m: m.muscles.tendon_slack_length, lambda m: m.ligaments.p1, lambda m: m.ligaments.p2,
              lambda m: m.ligaments.rest_length]
    for get in leaves:
        model = eqx.tree_at(get, model, get(model) * s)
    return model


def scale_masses(model: Model, s_mass: float, s_length: float) -> Model:
    """Masses x s_mass, inertias x s_mass s_length^2 (the torso is fixed; it is scaled alike)."""
    model = eqx.tree_at(lambda m: m.bodies.mass, model, model.bodies.mass * s_mass)
    return eqx.tree_at(lambda m: m.bodies.inertia, model, model.bodies.inertia * (s_mass * s_length ** 2))


def scale_strength(model: Model, s: float) -> Model:
    return eqx.tree_at(lambda m: m.muscles.max_isometric_force, model, model.muscles.max_isometric_force * s)


def _muscle_generalized_forces(model: Model, q, activation):
    """(n_muscles, n_dof): generalized force of each muscle, isometric (v = 0), rigid tendon, split
    into active (at ``activation``) and passive parts."""
    M = model.muscles
    lMT = K.muscle_lengths(model, q)
    mf = muscle_law.rigid_tendon_force(M.max_isometric_force, M.optimal_fiber_length, M.tendon_slack_length,
                                       M.pennation_angle_at_optimal, S.MAX_CONTRACTION_VELOCITY, lMT,
                                       jnp.zeros_like(lMT), activation)
    r = K.muscle_moment_arms(model, q)  # -dl/dq: tau = r^T F
    return r * mf.active[:, None], r * mf.passive[:, None]


_muscle_generalized_forces_program = eqx.filter_jit(_muscle_generalized_forces)  # (as _forward_kinematics)


def isometric_strength(model: Model, plane: str) -> dict:
    """Isometric strength in sagittal ``"flexion"`` or coronal ``"lateral"`` flexion (to the right).

    The neck is held rigid at the neutral posture (every coordinate locked but the base joint's
    in-plane rotation, ``pitch2`` or ``roll2``), the muscles that flex it in that direction are
    fully activated (isometric, rigid tendon), and the strength is their moment about the
    C7-T1 joint divided by the height of the skull mass centre above that joint: the force at the
    head that holds them. This is the usual reading of a neck-strength test (moment = force x
    lever arm); the paper's own numbers (69.3 N, 28.6 N) came from an OpenSim skull constraint
    whose set-up it does not describe, and are not reproduced by this definition (README).

    Returns: ``{"force_N", "moment_Nm", "lever_m", "muscles"}`` (muscles: boolean mask).
    """
    t = model.topology
    dt = model.joints.axis.dtype
    q0 = jnp.zeros(t.n_dof, dtype=dt)
    coord = "pitch2" if plane == "flexion" else "roll2"
    if plane not in ("flexion", "lateral"):
        raise ValueError(f"plane must be 'flexion' or 'lateral', got {plane!r}")
    k = t.coordinate_index(coord)
    j = t.joint_names.index("auxt1jnt")
    slope = float(model.joints.slope[j, list(t.axis_dof[j]).index(k)])
    act, _ = _muscle_generalized_forces_program(model, q0, jnp.ones(len(t.muscle_names), dtype=dt))
    moment = np.asarray(act)[:, k] / slope  # N m about the joint axis, per muscle
    # flexion is a negative rotation about z (pitch2 > 0 extends); right lateral flexion is +x
    use = moment < 0 if plane == "flexion" else moment > 0
    R, p = _forward_kinematics(model, q0)
    centre = R[0] @ model.joints.parent_R[j] @ jnp.zeros(3) + model.joints.parent_p[j]
    skull = t.body_index("skull")
    lever = float((R[skull] @ model.bodies.com[skull] + p[skull] - centre)[1])
    M = float(abs(moment[use].sum()))
    return {"force_N": M / lever, "moment_Nm": M, "lever_m": lever, "muscles": use}


@dataclass(frozen=True)
class ActivationSolution:
    activation: np.ndarray  # (n_muscles,)
    residual: np.ndarray  # (n_dof,) N m, generalized force left unbalanced
    status: str
    total: float


@eqx.filter_jit
def _balance_terms(model: Model, ligaments: bool, log_base: float):
    """(A (n_dof, n_muscles), b (n_dof,)) of the static balance A a + b = 0 at the neutral posture:
    A the generalized forces of each muscle fully activated, b those of the passive muscles,
    gravity and (``ligaments``) the ligaments at rest (one compiled call for every subject model
    of a topology)."""
    t = model.topology
    dt = model.joints.axis.dtype
    q0 = jnp.zeros(t.n_dof, dtype=dt)
    act, pas = _muscle_generalized_forces(model, q0, jnp.ones(len(t.muscle_names), dtype=dt))
    b = pas.sum(0) + gravity_generalized_forces(model, q0)
    if ligaments and t.ligament_names:
        L = model.ligaments
        length = K.ligament_lengths(model, q0)
        F = ligament_force(length, jnp.zeros_like(length), L.rest_length, L.area, L.toe_strain, L.E_toe, L.E_lin,
                           L.m_rate, log_base=log_base)
        b = b + K.ligament_moment_arms(model, q0).T @ F
    return act.T, b


_BALANCE_PROGRAMS: dict = {}


def balance_terms(model: Model, ligaments: bool = True, log_base: float = np.e):
    """(A, b) of the static balance A a + b = 0 at the neutral posture (numpy): the generalized
    forces of each muscle's full activation, and those of passive muscle, ligaments and gravity.

    With a compilation cache (the commands set one) the compiled program is kept on disk
    (:func:`neckjax.core.executables.compile_cached`): a repeated command loads it instead of tracing
    it again (1.4 s of a cached sweep's start-up, 2026-12-16; the terms are bit for bit the same).
    """
    import jax

    from ..core.executables import compile_cached, executable_dir

    ligaments, log_base = bool(ligaments), float(log_base)
    arrays, static = eqx.partition(model, eqx.is_array)
    key = (ligaments, log_base, jax.tree.structure(arrays), tuple((x.shape, x.dtype) for x in jax.tree.leaves(arrays)))
    if executable_dir() is None:
        # compiled once per process and kept here, where jax.clear_caches (which the test suite
        # calls after each file) does not drop it: a study or sweep set-up needs it for every subject
        key += (repr(jax.tree.leaves(static)),)
        if key not in _BALANCE_PROGRAMS:
            _BALANCE_PROGRAMS[key] = jax.jit(lambda a: _balance_terms(eqx.combine(a, static), ligaments, log_base)
                                             ).lower(arrays).compile()
        return tuple(np.asarray(x) for x in _BALANCE_PROGRAMS[key](arrays))
    if key not in _BALANCE_PROGRAMS:
        _BALANCE_PROGRAMS[key] = compile_cached(
            lambda a: _balance_terms(eqx.combine(a, static), ligaments, log_base), (arrays,),
            f"balance terms|{ligaments}|{log_base!r}|{jax.tree.leaves(static)!r}", jax.devices()[:1])
    return tuple(np.asarray(x) for x in _BALANCE_PROGRAMS[key](arrays))


def estimate_activations(model: Model, state: str, ligaments: bool = True, log_base: float = np.e,
                         terms=None) -> ActivationSolution:
    """Static-balance activations at the neutral posture (linear program, scipy HiGHS).

    Balance: sum_i a_i tau_i(active) + tau(passive muscle) + tau(ligaments) + tau(gravity) = 0 on
    every free coordinate, a_i in [0.01, 1], SCM (stern_mast, cleid_mast, cleid_occ, both sides)
    fixed at 20 % (``"relaxed"``: minimise sum a) or 80 % (``"cocontracted"``: maximise sum a).
    Equality is relaxed by non-negative slacks with a large cost, so the program is always
    feasible; the residual of every solution is returned. ``terms``: :func:`balance_terms` of
    this model with these ``ligaments`` and ``log_base``, when they are already at hand.
    """
    from scipy.optimize import linprog  # here, not with the module: 0.6 s of import

    if state not in SCM_ACTIVATION:
        raise ValueError(f"muscle state must be 'relaxed' or 'cocontracted', got {state!r}")
    t = model.topology
    n = len(t.muscle_names)
    A, b = terms if terms is not None else balance_terms(model, ligaments, log_base)
    scm = np.array([g == "SCM" for g in t.muscle_groups])
    lo = np.where(scm, SCM_ACTIVATION[state], MIN_ACTIVATION)
    hi = np.where(scm, SCM_ACTIVATION[state], 1.0)
    m = A.shape[0]
    # variables [a (n), s_plus (m), s_minus (m)];  A a + s+ - s- = -b
    sign = 1.0 if state == "relaxed" else -1.0
    penalty = 1e4
    c = np.concatenate([sign * np.ones(n), penalty * np.ones(2 * m)])
    A_eq = np.hstack([A, np.eye(m), -np.eye(m)])
    bounds = [(lo[i], hi[i]) for i in range(n)] + [(0, None)] * (2 * m)
    res = linprog(c, A_eq=A_eq, b_eq=-b, bounds=bounds, method="highs")
    if res.status != 0:
        raise ValueError(f"activation estimation ({state}) failed: {res.message}")
    a = res.x[:n]
    return ActivationSolution(activation=a, residual=A @ a + b, status=res.message, total=float(a.sum()))


def subject_model(model: Model, mass_kg: float, neck_length_m: float, sex: str,
                  reference_neck_length: float | None = None) -> Model:
    """Geometry scaled to the subject's neck length and masses to the subject's head mass."""
    if sex not in HEAD_NECK_MASS_FRACTION:
        raise ValueError(f"sex must be F or M, got {sex!r}")
    L0 = reference_neck_length or neck_length(model)
    s_L = neck_length_m / L0
    head = float(model.bodies.mass[model.topology.body_index("skull")])
    s_M = HEAD_NECK_MASS_FRACTION[sex] * mass_kg / head
    return scale_masses(scale_geometry(model, s_L), s_M, s_L)
