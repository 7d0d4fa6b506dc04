"""Head kinematics and injury metrics of a run: ``head.csv`` and ``injury.csv``.

Every quantity is computed from the run's states and the model's own accelerations: at each
output sample the vector field gives q̈, and the skull's pose in ground — the torso's prescribed
pose (``neckjax.dynamics.torso``) composed with the forward kinematics — is differentiated exactly along
(t, q, u) → (1, u, q̈) with ``jax.jvp``; nothing is differenced between samples.

Frames: ground is the model's (x anterior, y superior, z right, OpenSim), the torso's frame at
rest; for a sled test it is the inertial frame that moves at the sled's initial velocity, with
axes the sled's (the sled does not rotate). The head frame is the skull body's frame (x anterior,
y superior, z right at the neutral pose). Angles: the skull's orientation relative to its
orientation at q = 0 with the torso upright, as body-fixed rotations about ground z, x, y
(R = Rz Rx Ry): ``head_angle_z`` is the sagittal angle (positive = extension, chin up),
``head_angle_x`` the coronal one (positive = lateral bending to the right), ``head_angle_y`` the
axial one (positive = turning to the left).

Upper-neck loads at the occipital condyles (the C1–skull joint centre), from Newton–Euler of the
skull: ``neck_*`` is the whole load the neck passes to the head (inertia minus gravity and the
external load: what a load cell cutting the neck under the skull reads, muscles and ligaments
included); ``reaction_*`` is the joint reaction alone (also minus the muscles, ligaments and
bushings on the skull; OpenSim's JointReaction of the C1–skull joint on the child). Both in the
head frame, as the force and moment the neck exerts on the head (moment about the condyles).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from ..dynamics.torso import angles, sled_translation, torso_pose
from ..kinematics import chain as K
from ..simulate.ode import Options, Scenario, State, accelerations

G0 = 9.80665  # m/s^2, one g

# BrIC critical angular velocities (rad/s) about the head's anterior (x), lateral and superior
# axes (Takhounts et al. 2013, Stapp Car Crash J. 57)
BRIC_CRITICAL = {"x": 66.25, "lateral": 56.45, "superior": 42.87}
# Nij intercepts of FMVSS 208 for the mid-size adult male (N, N m)
NIJ_CRITICAL = {"tension": 6806.0, "compression": 6160.0, "flexion": 310.0, "extension": 135.0}


def _vee(W):
    return jnp.stack([W[2, 1], W[0, 2], W[1, 0]])


def skull_index(model) -> int:
    return model.topology.body_names.index("skull")


def skull_pose(model, scenario: Scenario, t, q):
    """Skull orientation (skull -> ground) and mass centre (m, ground) at time ``t``."""
    s = skull_index(model)
    R, o = K.forward_kinematics(model, q)
    Rt, p0 = torso_pose(scenario.torso, t, dtype=q.dtype)
    return Rt @ R[s], p0 + Rt @ (R[s] @ model.bodies.com[s] + o[s])


def _rates(model, scenario, t, q, u, qdd):
    """Pose, angular velocity and acceleration (ground), mass-centre velocity and acceleration."""
    one = jnp.ones_like(t)

    def omega_and_velocity(t_, q_, u_):
        (R, c), (Rd, cd) = jax.jvp(lambda a, b: skull_pose(model, scenario, a, b), (t_, q_), (one, u_))
        return _vee(Rd @ R.T), cd

    (R, c) = skull_pose(model, scenario, t, q)
    (w, v), (alpha, acc) = jax.jvp(omega_and_velocity, (t, q, u), (one, u, qdd))
    return R, c, w, v, alpha, acc


def _neck_loads(model, scenario, options, t, kin, forces, W, R, w, alpha, acc):
    """Force and moment (about the condyles) of the neck on the skull, ground axes: the whole
    section load and the joint reaction."""
    s = skull_index(model)
    B = model.bodies
    Rt, _ = torso_pose(scenario.torso, t, dtype=acc.dtype)
    oc_local = model.joints.child_p[s - 1]  # the C1-skull joint centre, skull frame
    oc = kin.R[s] @ oc_local + kin.o[s]  # torso axes
    # applied on the skull, torso axes, moments about the condyles
    F_all = W[s, 3:]
    M_all = W[s, :3] + jnp.cross(kin.o[s] - oc, F_all)
    F_ge = forces.gravity[s]
    M_ge = jnp.cross(kin.com[s] - oc, F_ge)
    if options.load_body == s:
        F_ge = F_ge + forces.external
        M_ge = M_ge + jnp.cross(kin.load_point - oc, forces.external)
    # inertial side (ground)
    c_minus_oc = R @ (B.com[s] - oc_local)
    Ic = R @ B.inertia[s] @ R.T
    F_in = B.mass[s] * acc
    M_in = Ic @ alpha + jnp.cross(w, Ic @ w) + jnp.cross(c_minus_oc, F_in)
    return F_in - Rt @ F_ge, M_in - Rt @ M_ge, F_in - Rt @ F_all, M_in - Rt @ M_all


def _sample(model, scenario, options, t, q, u, fiber):
    qdd, kin, forces, W = accelerations(t, State(q=q, u=u, fiber=fiber), model, scenario, options)
    R, c, w, v, alpha, acc = _rates(model, scenario, t, q, u, qdd)
    Fn, Mn, Fr, Mr = _neck_loads(model, scenario, options, t, kin, forces, W, R, w, alpha, acc)
    sled_x = sled_translation(scenario.torso, t)[0] if scenario.torso is not None else jnp.zeros(3, q.dtype)
    s = skull_index(model)
    R_neutral = K.forward_kinematics(model, jnp.zeros_like(q))[0][s]
    local = lambda x: R.T @ x  # noqa: E731
    return dict(angle=angles(R @ R_neutral.T), omega=w, omega_head=local(w), alpha=alpha, alpha_head=local(alpha),
                com=c, com_sled=c - sled_x, com_vel=v, com_acc=acc, com_acc_head=local(acc),
                neck_force=local(Fn), neck_moment=local(Mn), reaction_force=local(Fr), reaction_moment=local(Mr))


@eqx.filter_jit
def _samples(model, scenario, options, ts, q, u, fiber):
    return jax.vmap(lambda t, a, b, c: _sample(model, scenario, options, t, a, b, c))(ts, q, u, fiber)


def head_samples(model, scenario: Scenario, options: Options, ts, q, u, fiber=None) -> dict:
    """Head kinematics and neck loads at every sample of one run (arrays (n, 3) per key)."""
    if options.free_torso:
        raise ValueError("head kinematics of a free torso are not available yet (prescribed or fixed torso only)")
    ts = jnp.asarray(ts)
    fiber = jnp.zeros((ts.shape[0], 0), ts.dtype) if fiber is None else jnp.asarray(fiber)
    out = _samples(model, scenario, options, ts, jnp.asarray(q), jnp.asarray(u), fiber)
    return {k: np.asarray(v) for k, v in out.items()}


HEAD_COLUMNS = {  # key -> (column prefix, axes)
    "angle": ("head_angle", ("z", "x", "y")),
    "omega": ("head_omega", "xyz"), "alpha": ("head_alpha", "xyz"),
    "omega_head": ("head_omega_local", "xyz"), "alpha_head": ("head_alpha_local", "xyz"),
    "com": ("head_com", "xyz"), "com_sled": ("head_com_sled", "xyz"), "com_vel": ("head_com_vel", "xyz"),
    "com_acc": ("head_com_acc", "xyz"), "com_acc_head": ("head_com_acc_local", "xyz"),
    "neck_force": ("neck_force", "xyz"), "neck_moment": ("neck_moment", "xyz"),
    "reaction_force": ("reaction_force", "xyz"), "reaction_moment": ("reaction_moment", "xyz"),
}


def head_table(ts, samples: dict) -> pd.DataFrame:
    """``head.csv``: time (s), then every quantity (SI: rad, rad/s, rad/s^2, m, m/s, m/s^2, N, N m)."""
    data = {"time": np.asarray(ts)}
    for key, (prefix, ax) in HEAD_COLUMNS.items():
        for k, a in enumerate(ax):
            data[f"{prefix}_{a}"] = samples[key][:, k]
    return pd.DataFrame(data)


# --- injury metrics -----------------------------------------------------------------------------

def hic(t, a_g, window: float = 0.015):
    """HIC over windows up to ``window`` s of the resultant acceleration ``a_g`` (g) sampled at
    ``t`` (s): max (t2 - t1) [mean of a over t1..t2]^2.5, the mean by the trapezoid rule between
    samples. Returns (HIC, t1, t2)."""
    t, a = np.asarray(t, float), np.asarray(a_g, float)
    cum = np.concatenate([[0.0], np.cumsum(np.diff(t) * (a[1:] + a[:-1]) / 2)])
    best, i1, i2 = 0.0, 0, 0
    for i in range(t.size - 1):
        j = np.arange(i + 1, np.searchsorted(t, t[i] + window * (1 + 1e-12), side="right"))
        if j.size == 0:
            continue
        d = t[j] - t[i]
        mean = np.maximum((cum[j] - cum[i]) / d, 0.0)
        h = d * mean ** 2.5
        k = int(np.argmax(h))
        if h[k] > best:
            best, i1, i2 = float(h[k]), i, int(j[k])
    return best, float(t[i1]), float(t[i2])


def bric(omega_head):
    """BrIC of the head-frame angular velocity (n, 3; rad/s; x anterior, y superior, z right)."""
    w = np.abs(np.asarray(omega_head, float)).max(axis=0)
    return float(np.sqrt((w[0] / BRIC_CRITICAL["x"]) ** 2 + (w[2] / BRIC_CRITICAL["lateral"]) ** 2
                         + (w[1] / BRIC_CRITICAL["superior"]) ** 2))


def nij(force_head, moment_head):
    """Nij of the upper-neck load (force and moment of the neck on the head, head frame, (n, 3)).

    Axial force: tension positive, ``-F_y`` (tension pulls the head towards the neck);
    sagittal moment: flexion positive, ``M_z`` (the neck resists a flexing head with an extending
    moment on it, about +z). Returns the largest of the four (NTE, NTF, NCE, NCF) over time, its
    name, its time index, and the per-sample series (tension, flexion moment, Nij)."""
    Fz = -np.asarray(force_head, float)[:, 1]
    My = np.asarray(moment_head, float)[:, 2]
    Fc = np.where(Fz >= 0, NIJ_CRITICAL["tension"], NIJ_CRITICAL["compression"])
    Mc = np.where(My >= 0, NIJ_CRITICAL["flexion"], NIJ_CRITICAL["extension"])
    n = np.abs(Fz) / Fc + np.abs(My) / Mc
    k = int(np.argmax(n))
    kind = ("NT" if Fz[k] >= 0 else "NC") + ("F" if My[k] >= 0 else "E")
    return float(n[k]), kind, k, (Fz, My, n)


def injury_table(ts, samples: dict) -> pd.DataFrame:
    """``injury.csv``: one row of HIC15 (with its window), BrIC, Nij (kind and time) and the peak
    upper-neck tension, compression, flexion and extension moments (at the condyles)."""
    ts = np.asarray(ts)
    a = np.linalg.norm(samples["com_acc"], axis=1) / G0
    h, t1, t2 = hic(ts, a)
    n, kind, k, (Fz, My, _) = nij(samples["neck_force"], samples["neck_moment"])
    return pd.DataFrame([{
        "HIC15": h, "HIC15_t1": t1, "HIC15_t2": t2, "peak_head_acc_g": float(a.max()),
        "BrIC": bric(samples["omega_head"]), "Nij": n, "Nij_kind": kind, "Nij_time": float(ts[k]),
        "neck_tension_N": float(max(Fz.max(), 0.0)), "neck_compression_N": float(max(-Fz.min(), 0.0)),
        "neck_flexion_Nm": float(max(My.max(), 0.0)), "neck_extension_Nm": float(max(-My.min(), 0.0)),
    }])
