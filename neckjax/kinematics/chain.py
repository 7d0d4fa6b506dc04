"""Kinematics: body transforms, points, path lengths and lengthening speeds, moment arms.

All functions are pure in ``(model, q[, u])`` with ``q``, ``u`` of shape ``(n_dof,)`` (the
coordinates, rad, and their rates, rad/s, in ``model.topology.coordinate_names`` order); ``vmap``
them over poses. Velocities are exact directional derivatives (``jax.jvp``) of the positions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..core.spatial import axis_angle, safe_norm
from ..model.build import Model

Q = Float[Array, " n_dof"]


def joint_rotation(model: Model, q: Q, j: int):
    """R_FM of joint ``j``: body-fixed rotations about its axes, angle = slope * q (OpenSim CustomJoint)."""
    J = model.joints
    R = jnp.eye(3, dtype=J.axis.dtype)
    for k, dof in enumerate(model.topology.axis_dof[j]):
        if dof >= 0:
            R = R @ axis_angle(J.axis[j, k], J.slope[j, k] * q[dof])
    return R


def forward_kinematics(model: Model, q: Q) -> tuple[Float[Array, "n_bodies 3 3"], Float[Array, "n_bodies 3"]]:
    """Rotation ``R[b]`` (body -> ground) and origin ``p[b]`` (ground, m) of every body.

    x_ground = R[b] @ x_body + p[b]. The root (torso) is fixed at the ground origin. The frames of
    :func:`frames_and_axes` (composed by pointer doubling, as the vector field has them).
    """
    R, p, _, _ = frames_and_axes(model, q)
    return R, p


def forward_kinematics_by_body(model: Model, q: Q) -> tuple[Float[Array, "n_bodies 3 3"], Float[Array, "n_bodies 3"]]:
    """:func:`forward_kinematics` body by body from the root, parent first: the order the tables'
    generators compose the frames in (``neckjax.tools.ligament_placement``, whose table depends on
    it at round-off). Equal to :func:`forward_kinematics` to round-off; a larger program.
    """
    J = model.joints
    dt = J.axis.dtype
    Rs, ps = [jnp.eye(3, dtype=dt)], [jnp.zeros(3, dtype=dt)]
    for i in range(1, len(model.topology.body_names)):
        j, par = i - 1, model.topology.parent[i]
        # ground <- F (joint frame on the parent)
        R_F = Rs[par] @ J.parent_R[j]
        p_F = Rs[par] @ J.parent_p[j] + ps[par]
        # F <- M (joint rotation), M <- body (inverse of the child offset frame)
        R_M = R_F @ joint_rotation(model, q, j)
        R_B = R_M @ J.child_R[j].T
        p_B = p_F - R_B @ J.child_p[j]
        Rs.append(R_B)
        ps.append(p_B)
    return jnp.stack(Rs), jnp.stack(ps)


def tree_doubling(parent: tuple[int, ...]) -> list[np.ndarray]:
    """Static ancestor indices for :func:`compose_along_tree`: round k holds, for every body, its
    ancestor 2**k levels up (the root, index 0, once past it). ceil(log2(depth)) rounds."""
    anc = np.array([max(a, 0) for a in parent], dtype=np.int32)
    rounds = []
    while np.any(anc != 0):
        rounds.append(anc)
        anc = anc[anc]
    return rounds


def compose_along_tree(parent: tuple[int, ...], R, p):
    """Ground transforms of every body from its transform relative to its parent.

    ``(R[b], p[b])`` maps body b's frame into its parent's (the root's: the identity, fixed at the
    ground origin). Pointer doubling: after round k, ``(R[b], p[b])`` maps b into its ancestor
    2**(k+1) levels up, so a tree of depth d takes ceil(log2(d)) rounds of one batched composition
    each (3 for the 8 vertebrae and skull), where a loop over bodies takes d small products in turn.
    """
    for anc in tree_doubling(parent):
        Ra = R[anc]
        R, p = Ra @ R, jnp.einsum("bij,bj->bi", Ra, p) + p[anc]
    return R, p


def body_points(model: Model, q: Q, bodies: tuple[int, ...], local: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
    """Ground positions of points ``local[k]`` fixed in bodies ``bodies[k]`` (static indices)."""
    R, p = forward_kinematics(model, q)
    return _points(R, p, bodies, local)


def velocity(position_fn, q: Q, u: Q):
    """(value, d value / dt) of ``position_fn(q)`` along the motion ``qdot = u``."""
    return jax.jvp(position_fn, (q,), (u,))


def body_velocities(model: Model, q: Q, u: Q):
    """Angular velocity (ground frame, rad/s) and origin velocity (m/s) of every body."""
    (R, p), (Rd, pd) = velocity(lambda x: forward_kinematics(model, x), q, u)
    W = jnp.einsum("nij,nkj->nik", Rd, R)  # Rdot R^T = skew(omega)
    omega = jnp.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=-1)
    return omega, pd


def skull_com(model: Model, q: Q) -> Float[Array, "3"]:
    """Ground position (m) of the skull's mass centre."""
    b = model.topology.body_index("skull")
    return body_points(model, q, (b,), model.bodies.com[b][None])[0]


def _points(R, p, bodies, local):
    idx = jnp.asarray(bodies, dtype=jnp.int32)
    return jnp.einsum("nij,nj->ni", R[idx], local) + p[idx]


def path_lengths_from_frames(model: Model, R, p) -> Float[Array, " n_muscles"]:
    """Muscle path lengths from body frames ``(R, p)`` of :func:`forward_kinematics`."""
    t = model.topology
    x = _points(R, p, t.point_body, model.muscles.points)
    seg = t.segments
    a = jnp.asarray([s[0] for s in seg], dtype=jnp.int32)
    b = jnp.asarray([s[1] for s in seg], dtype=jnp.int32)
    owner = jnp.asarray([t.point_muscle[s[0]] for s in seg], dtype=jnp.int32)
    return jax.ops.segment_sum(safe_norm(x[b] - x[a]), owner, num_segments=len(t.muscle_names))


def ligament_lengths_from_frames(model: Model, R, p) -> Float[Array, " n_ligaments"]:
    """Ligament element lengths from body frames ``(R, p)``."""
    t = model.topology
    if not t.ligament_names:
        return jnp.zeros((0,), dtype=R.dtype)
    x1 = _points(R, p, tuple(b for b, _ in t.ligament_bodies), model.ligaments.p1)
    x2 = _points(R, p, tuple(b for _, b in t.ligament_bodies), model.ligaments.p2)
    return safe_norm(x2 - x1)


def muscle_lengths(model: Model, q: Q) -> Float[Array, " n_muscles"]:
    """Muscle-tendon path lengths (m): sums of the straight segments between path points."""
    return path_lengths_from_frames(model, *forward_kinematics(model, q))


def ligament_lengths(model: Model, q: Q) -> Float[Array, " n_ligaments"]:
    """Ligament element lengths (m), straight lines between the two attachments."""
    return ligament_lengths_from_frames(model, *forward_kinematics(model, q))


def muscle_lengths_and_speeds(model: Model, q: Q, u: Q):
    """Muscle path lengths (m) and lengthening speeds (m/s, lengthening positive)."""
    return velocity(lambda x: muscle_lengths(model, x), q, u)


def ligament_lengths_and_speeds(model: Model, q: Q, u: Q):
    """Ligament element lengths (m) and lengthening speeds (m/s, lengthening positive)."""
    return velocity(lambda x: ligament_lengths(model, x), q, u)


def muscle_moment_arms(model: Model, q: Q) -> Float[Array, "n_muscles n_dof"]:
    """Moment arms r = -dl/dq (m per unit coordinate) of every muscle about every coordinate."""
    return -jax.jacfwd(lambda x: muscle_lengths(model, x))(q)


def ligament_moment_arms(model: Model, q: Q) -> Float[Array, "n_ligaments n_dof"]:
    """Moment arms r = -dl/dq of every ligament element about every coordinate."""
    return -jax.jacfwd(lambda x: ligament_lengths(model, x))(q)


# --- explicit Jacobians (the simulator's fast path) -------------------------------------------

def tree_paths(topology):
    """Static structure of the revolute chain (numpy).

    Returns:
        path (n_bodies, n_dof): 1 where dof k lies between the root and body b.
        joint_parent (n_dof,): the parent body of the joint each dof belongs to.
        before (n_dof, n_dof): 1 where dof j precedes dof k in the same joint (its rotation comes first).
    """
    t = topology
    nb, n = len(t.body_names), t.n_dof
    path, before = np.zeros((nb, n)), np.zeros((n, n))
    joint_parent = np.zeros(n, dtype=np.int32)
    for i in range(1, nb):
        j, par = i - 1, t.parent[i]
        mine = [d for d in t.axis_dof[j] if d >= 0]
        path[i] = path[par]
        path[i, mine] = 1.0
        for a, d in enumerate(mine):
            joint_parent[d] = par
            before[d, mine[:a]] = 1.0
    return path, joint_parent, before


def frames_and_axes(model: Model, q: Q):
    """Body frames, and the ground-frame axis and centre of every dof, in one pass over the tree.

    Every axis rotation of every joint is formed at once (Rodrigues on all joints' axes), and so
    are their products within each joint; the products along the tree take ceil(log2(depth))
    batched rounds (:func:`compose_along_tree`).

    Returns:
        R (n_bodies, 3, 3), o (n_bodies, 3): as :func:`forward_kinematics`.
        W (n_dof, 3): world axis of each dof times its slope (angular velocity per unit rate).
        C (n_dof, 3): origin of each dof's joint frame (a point on its axis, fixed in the parent body).
    """
    t, J = model.topology, model.joints
    dt = J.axis.dtype
    dof = np.asarray(t.axis_dof, dtype=np.int32)  # (n_joints, 3), -1 = locked axis
    angle = J.slope * jnp.where(dof >= 0, q[np.maximum(dof, 0)], 0.0)
    A = axis_angle(J.axis, angle)  # (n_joints, 3, 3, 3): each axis's rotation
    # prefix products within a joint: the frame each axis is fixed in, relative to the joint frame
    P1 = A[:, 0]
    P2 = P1 @ A[:, 1]
    local_axes = jnp.stack([J.axis[:, 0], jnp.einsum("jab,jb->ja", P1, J.axis[:, 1]),
                            jnp.einsum("jab,jb->ja", P2, J.axis[:, 2])], axis=1)  # (n_joints, 3, 3)
    R_MB = P2 @ A[:, 2] @ jnp.swapaxes(J.child_R, 1, 2)  # joint frame F -> body
    # each body relative to its parent (joint j moves body j + 1), then along the tree
    R_loc = J.parent_R @ R_MB
    p_loc = J.parent_p - jnp.einsum("jab,jb->ja", R_loc, J.child_p)
    Rs, ps = compose_along_tree(t.parent, jnp.concatenate([jnp.eye(3, dtype=dt)[None], R_loc]),
                                jnp.concatenate([jnp.zeros((1, 3), dtype=dt), p_loc]))
    par = np.asarray(t.parent[1:], dtype=np.int32)
    RF = Rs[par] @ J.parent_R  # the joint frames F on the parents, ground
    cs = jnp.einsum("jab,jb->ja", Rs[par], J.parent_p) + ps[par]
    axes = jnp.einsum("jab,jkb->jka", RF, local_axes) * J.slope[..., None]  # (n_joints, 3, 3)
    jk = [(j, k) for j in range(dof.shape[0]) for k in range(3) if dof[j, k] >= 0]
    order = np.argsort([dof[j, k] for j, k in jk])
    jj = np.asarray([jk[m][0] for m in order], dtype=np.int32)
    kk = np.asarray([jk[m][1] for m in order], dtype=np.int32)
    return Rs, ps, axes[jj, kk], cs[jj]


def body_jacobians(topology, o, W, C):
    """Geometric Jacobians (n_bodies, 6, n_dof) from :func:`frames_and_axes`: the twist of each body
    (angular velocity; velocity of its origin), ground frame, per unit coordinate rate:
    J[b, :, k] = (w_k; w_k x (o_b - c_k)) for the dofs k between the root and b."""
    path = jnp.asarray(tree_paths(topology)[0], dtype=o.dtype)
    nb, n = path.shape
    lin = jnp.cross(W[None, :, :], o[:, None, :] - C[None, :, :])  # (nb, n, 3)
    Jac = jnp.concatenate([jnp.broadcast_to(W[None], (nb, n, 3)), lin], axis=-1) * path[:, :, None]
    return jnp.swapaxes(Jac, 1, 2)


def gather(idx: tuple[int, ...], x):
    """x[idx] along the first axis, for a static index tuple."""
    return x[np.asarray(idx, dtype=np.int32)]


def scatter_sum(idx: tuple[int, ...], x, n: int):
    """Sum rows of x into n bins by the static index tuple (segment_sum)."""
    return jax.ops.segment_sum(x, np.asarray(idx, dtype=np.int32), num_segments=n)


def points_and_velocities(R, o, twist, bodies: tuple[int, ...], local):
    """Ground positions and velocities of body-fixed points; ``twist`` (n_bodies, 6) = J @ u."""
    r = jnp.einsum("nij,nj->ni", gather(bodies, R), local)
    tw = gather(bodies, twist)
    return r + gather(bodies, o), tw[:, 3:] + jnp.cross(tw[:, :3], r)


def point_wrench_rows(o, bodies: tuple[int, ...], x, f):
    """The wrench (moment about the body origin; force) of each point force ``f`` (N, ground) at
    ``x`` on ``bodies``, shape (n, 6), before :func:`scatter_sum` adds them into the bodies."""
    return jnp.concatenate([jnp.cross(x - gather(bodies, o), f), f], axis=-1)


def point_wrenches(o, bodies: tuple[int, ...], x, f, n_bodies: int):
    """Sum point forces ``f`` (N, ground) at ``x`` on ``bodies`` into body wrenches (moment about the
    body origin; force), shape (n_bodies, 6)."""
    return scatter_sum(bodies, point_wrench_rows(o, bodies, x, f), n_bodies)
