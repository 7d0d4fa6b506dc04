"""Rigid-body dynamics of the head-neck tree: ABA, RNEA and the mass matrix (Featherstone 2008),
and the same forward dynamics from the ground-frame body Jacobians (the simulator's fixed-torso path).

Each joint's free rotation axes become a chain of revolute "links": the link of an axis is the
frame after its rotation, massless except the joint's last free axis, which carries the child
body. The equations of motion are

    M(q) qdd + C(q, qd) = tau

where ``tau`` holds every applied generalized force, gravity included (neckjax maps gravity,
muscles, ligaments, bushings and external loads to ``tau`` in :mod:`neckjax.forces`), so the
algorithms here take no gravity unless ``gravity=True`` is asked for (tests, analysis).

Spatial vectors are (angular; linear) in link coordinates; ``X_up[i]`` transforms motion vectors
from the parent link's frame to link i's (Featherstone's notation throughout).

Locking: ``free`` (n_dof,) of 0/1 welds the dofs with 0 at their current angle inside ABA (their
articulated inertia is passed on whole, their acceleration is zero): the exact dynamics of the
reduced model, without recompiling for each set of locked coordinates.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..core.spatial import axis_angle, crf, crm, mcI, xform
from ..kinematics import chain as K
from ..model.build import Model


def links(model: Model):
    """The revolute chain of the model: per dof, parent dof (static), tree transform, axis, inertia.

    Returns:
        parent: tuple of the parent link of each dof (-1 = the fixed root body, ground).
        X_T: list of (E, r) from the parent link frame to this dof's pre-rotation frame.
        S: (n_dof, 6) motion subspace (slope * axis; 0) of each dof in its link frame.
        I: list of (6, 6) spatial inertias of each link (zeros for massless links).
        axis, slope: (n_dof, 3) unit axes and (n_dof,) slopes: the joint angle is slope * q.
    """
    t, J, B = model.topology, model.joints, model.bodies
    dt = J.axis.dtype
    n = t.n_dof
    parent, X_T, S, I = [None] * n, [None] * n, [None] * n, [None] * n
    axis, slope = [None] * n, [None] * n
    last_link = {0: -1}  # body -> link that carries it (root: -1)
    for i in range(1, len(t.body_names)):
        j, pb = i - 1, t.parent[i]
        free = [(k, d) for k, d in enumerate(t.axis_dof[j]) if d >= 0]
        if not free:
            raise NotImplementedError(f"joint {t.joint_names[j]!r} has no free axis (welded bodies unsupported)")
        # parent link frame L -> joint frame F
        if pb == 0:
            R_LF, p_LF = J.parent_R[j], J.parent_p[j]
        else:
            jp = pb - 1
            R_LF = J.child_R[jp].T @ J.parent_R[j]
            p_LF = J.child_R[jp].T @ (J.parent_p[j] - J.child_p[jp])
        prev = last_link[pb]
        for n_k, (k, d) in enumerate(free):
            parent[d] = prev
            if n_k == 0:
                X_T[d] = (R_LF.T, p_LF)
            else:
                X_T[d] = (jnp.eye(3, dtype=dt), jnp.zeros(3, dtype=dt))
            S[d] = jnp.concatenate([J.slope[j, k] * J.axis[j, k], jnp.zeros(3, dtype=dt)])
            axis[d], slope[d] = J.axis[j, k], J.slope[j, k]
            I[d] = jnp.zeros((6, 6), dtype=dt)
            prev = d
        # the child body hangs on its joint's last free link (frame M): x_B = R_c x_M + p_c
        Rc, pc = J.child_R[j], J.child_p[j]
        com_M = Rc.T @ (B.com[i] - pc)
        I_M = Rc.T @ B.inertia[i] @ Rc
        I[prev] = mcI(B.mass[i], com_M, I_M)
        last_link[i] = prev
    for d in range(n):
        if parent[d] is not None and parent[d] >= d:
            raise ValueError("links must be ordered parents first")
    return tuple(parent), X_T, jnp.stack(S), I, jnp.stack(axis), jnp.stack(slope)


def _X_up(q, X_T, axis, slope, d):
    """Motion transform parent link -> link d: X_T, then the rotation slope*q about the axis."""
    E_T, r_T = X_T[d]
    R = axis_angle(axis[d], slope[d] * q[d])  # link frame = pre-rotation frame rotated by R
    return xform(R.T @ E_T, r_T)


def aba(model: Model, q, qd, tau, free=None, base_v=None, base_a=None, base_f=None):
    """Forward dynamics qdd = M^-1 (tau - C) by the articulated-body algorithm.

    Args:
        q, qd, tau: coordinates, rates, applied generalized forces, shape (n_dof,).
        free: optional (n_dof,) mask; dofs with 0 are locked (qdd = 0; they must have qd = 0).
        base_v, base_a: optional (6,) spatial velocity and acceleration of a moving root body (a
            prescribed torso motion), in root coordinates; ``tau`` must then hold the applied
            forces computed in the root's frame. None: the root is fixed (an inertial frame).
        base_f: a floating root (free torso, Featherstone's floating-base ABA): the generalized
            force of the root's six velocity coordinates, i.e. the total applied wrench on every
            body about the root origin (moment; force), root coordinates, with ``base_v`` its
            spatial velocity. Then ``base_a`` is solved for and ``(qdd, base_a)`` is returned.
    """
    parent, X_T, S, I, axis, slope = links(model)
    n = len(parent)
    dt = S.dtype
    m = jnp.ones(n, dtype=dt) if free is None else jnp.asarray(free, dtype=dt)
    Xup, v, c, IA, pA = [None] * n, [None] * n, [None] * n, [None] * n, [None] * n
    floating = base_f is not None
    if floating:
        B = model.bodies
        I0 = mcI(B.mass[0], B.com[0], B.inertia[0])
        IA0, pA0 = I0, crf(base_v) @ (I0 @ base_v) - base_f
    # --- pass 1: velocities, bias accelerations, rigid-body inertias (root to leaves) ---------
    for i in range(n):
        Xup[i] = _X_up(q, X_T, axis, slope, i)
        vJ = S[i] * qd[i]
        if parent[i] >= 0:
            v[i] = Xup[i] @ v[parent[i]] + vJ
        else:
            v[i] = vJ if base_v is None else Xup[i] @ base_v + vJ
        c[i] = crm(v[i]) @ vJ
        IA[i] = I[i]
        pA[i] = crf(v[i]) @ (I[i] @ v[i])
    # --- pass 2: articulated inertias and bias forces (leaves to root) ------------------------
    U, d, u = [None] * n, [None] * n, [None] * n
    for i in reversed(range(n)):
        U[i] = IA[i] @ S[i]
        d[i] = S[i] @ U[i]
        u[i] = tau[i] - S[i] @ pA[i]
        if parent[i] >= 0:
            Ia = IA[i] - m[i] * jnp.outer(U[i], U[i]) / d[i]
            pa = pA[i] + Ia @ c[i] + m[i] * U[i] * u[i] / d[i]
            IA[parent[i]] = IA[parent[i]] + Xup[i].T @ Ia @ Xup[i]
            pA[parent[i]] = pA[parent[i]] + Xup[i].T @ pa
        elif floating:
            Ia = IA[i] - m[i] * jnp.outer(U[i], U[i]) / d[i]
            pa = pA[i] + Ia @ c[i] + m[i] * U[i] * u[i] / d[i]
            IA0 = IA0 + Xup[i].T @ Ia @ Xup[i]
            pA0 = pA0 + Xup[i].T @ pa
    if floating:
        base_a = -jnp.linalg.solve(IA0, pA0)
    # --- pass 3: accelerations (root to leaves) -----------------------------------------------
    a, qdd = [None] * n, [None] * n
    for i in range(n):
        if parent[i] >= 0:
            a_p = Xup[i] @ a[parent[i]]
        else:
            a_p = jnp.zeros(6, dtype=dt) if base_a is None else Xup[i] @ base_a
        a_i = a_p + c[i]
        qdd[i] = m[i] * (u[i] - U[i] @ a_i) / d[i]
        a[i] = a_i + S[i] * qdd[i]
    return (jnp.stack(qdd), base_a) if floating else jnp.stack(qdd)


def rnea(model: Model, q, qd, qdd, gravity: bool = False):
    """Inverse dynamics tau = M qdd + C (+ gravity's -tau_g when ``gravity``), recursive Newton-Euler."""
    parent, X_T, S, I, axis, slope = links(model)
    n = len(parent)
    dt = S.dtype
    a0 = jnp.concatenate([jnp.zeros(3, dtype=dt), -model.gravity]) if gravity else jnp.zeros(6, dtype=dt)
    Xup, v, a, f = [None] * n, [None] * n, [None] * n, [None] * n
    for i in range(n):
        Xup[i] = _X_up(q, X_T, axis, slope, i)
        vJ = S[i] * qd[i]
        if parent[i] < 0:
            v[i] = vJ
            a[i] = Xup[i] @ a0 + S[i] * qdd[i]
        else:
            v[i] = Xup[i] @ v[parent[i]] + vJ
            a[i] = Xup[i] @ a[parent[i]] + S[i] * qdd[i] + crm(v[i]) @ vJ
        f[i] = I[i] @ a[i] + crf(v[i]) @ (I[i] @ v[i])
    tau = [None] * n
    for i in reversed(range(n)):
        tau[i] = S[i] @ f[i]
        if parent[i] >= 0:
            f[parent[i]] = f[parent[i]] + Xup[i].T @ f[i]
    return jnp.stack(tau)


def mass_matrix(model: Model, q):
    """Joint-space inertia matrix M(q) (n_dof, n_dof): d tau / d qdd of RNEA (exact: tau is linear in qdd)."""
    z = jnp.zeros_like(q)
    return jax.jacfwd(lambda a: rnea(model, q, z, a))(z)


def bias_forces(model: Model, q, qd, gravity: bool = True):
    """C(q, qd) (+ the gravity term): RNEA at zero acceleration."""
    return rnea(model, q, qd, jnp.zeros_like(q), gravity=gravity)


def kinetic_energy(model: Model, q, qd):
    """1/2 qd^T M(q) qd (J)."""
    return 0.5 * qd @ (mass_matrix(model, q) @ qd)


def _mass_matrix(B, R, J):
    """M = sum_b Jw^T Ic Jw + m Jc^T Jc from the body Jacobians ``J`` and frames ``R``; with the
    stacked Jacobians (angular; mass centre) ``Jcat``, the mass centres' offsets ``r`` and the
    inertias ``Ic`` about them (ground)."""
    dt = J.dtype
    r = jnp.einsum("bij,bj->bi", R, B.com)  # origin -> mass centre, ground
    Ic = jnp.einsum("bij,bjk,blk->bil", R, B.inertia, R)  # about the mass centre, ground
    Jw, Jv = J[:, :3], J[:, 3:]
    Jc = Jv + jnp.cross(jnp.swapaxes(Jw, 1, 2), r[:, None, :]).swapaxes(1, 2)  # mass-centre velocity
    # M as one product: the stacked Jacobians and the block-diagonal inertia diag(Ic, m 1)
    Jcat = jnp.concatenate([Jw, Jc], axis=1)  # (n_bodies, 6, n_dof)
    z = jnp.zeros_like(Ic)
    Lam = jnp.concatenate([jnp.concatenate([Ic, z], -1),
                           jnp.concatenate([z, B.mass[:, None, None] * jnp.eye(3, dtype=dt)], -1)], -2)
    M = jnp.einsum("bsk,bsl->kl", Jcat, jnp.einsum("bst,btl->bsl", Lam, Jcat))
    return M, Jcat, r, Ic


def jacobian_mass_matrix(model: Model, R, J, free=None):
    """The mass matrix of :func:`jacobian_dynamics` (fixed root) from the frames and body
    Jacobians; with ``free``, masked as that function masks it (a locked dof's row and column
    are the identity's)."""
    M = _mass_matrix(model.bodies, R, J)[0]
    return M if free is None else _lock(M, jnp.asarray(free, J.dtype))


def _lock(M, f):
    """M with a locked dof's (f = 0) row and column those of the identity."""
    return M * f[:, None] * f[None, :] + jnp.diag(1.0 - f)


def jacobian_dynamics(model: Model, R, o, J, W, C, u, tau, free=None, base_v=None, base_a=None):
    """Forward dynamics qdd = M^-1 (tau - C) of the tree from its kinematics in the root's frame:
    a fixed root (ground), or a root moving as prescribed (``base_v``, ``base_a``).

    The same equations as :func:`aba`, assembled from the body Jacobians instead of a recursion
    (every step is one batched operation over bodies or dofs, which is what makes it cheap under
    XLA for this 20-dof chain):

        M = sum_b J_b^T Lambda_b J_b,   C = sum_b J_b^T w_b,

    with ``Lambda_b`` the spatial inertia of body b about its origin and ``w_b`` its Newton-Euler
    wrench (about the origin) at the velocity-product accelerations ``Jdot_b u``. These follow from
    the axes: axis k turns with the frame it is fixed in, ``Wdot_k = Omega_k x W_k``, and its centre
    moves with the joint's parent body. ``M`` is solved by :func:`solve_spd`.

    Args:
        R, o, W, C: body frames, dof axes and centres (:func:`neckjax.kinematics.chain.frames_and_axes`).
        J: body Jacobians (:func:`neckjax.kinematics.chain.body_jacobians`).
        u, tau: coordinate rates and applied generalized forces (gravity included), (n_dof,).
        free: optional (n_dof,) 0/1 mask; dofs with 0 are locked (qdd = 0; they must have u = 0).
        base_v, base_a: optional (6,) spatial velocity and acceleration of a moving root (a
            prescribed torso; angular; linear of its origin), root coordinates, as :func:`aba`
            takes them. The kinematics are then relative to the root, in its coordinates, and
            each body's inertial accelerations gain the root's: for the mass centre at r_c with
            relative velocity v_c, a0 + alpha0 x r_c + omega0 x (omega0 x r_c) + 2 omega0 x v_c
            (a0 the classical acceleration of the root's origin); for the angular acceleration,
            alpha0 + omega0 x w (w the relative angular velocity), and omega0 + w in the gyroscopic term.
    """
    B = model.bodies
    path, joint_parent, before = K.tree_paths(model.topology)
    dt = J.dtype
    path, before = jnp.asarray(path, dt), jnp.asarray(before, dt)
    twist = jnp.einsum("bsk,k->bs", J, u)
    w, v = twist[:, :3], twist[:, 3:]
    M, Jcat, r, Ic = _mass_matrix(B, R, J)
    # velocity-product accelerations Jdot u: angular (alpha0) and of each origin (a0)
    wp, vp, op = w[joint_parent], v[joint_parent], o[joint_parent]
    Om = wp + before @ (W * u[:, None])  # angular velocity of the frame each axis is fixed in
    dW = jnp.cross(Om, W)
    dC = vp + jnp.cross(wp, C - op)  # velocity of each axis centre
    pu = path * u[None, :]
    alpha0 = pu @ dW
    a0 = jnp.einsum("bk,bki->bi", pu, jnp.cross(dW[None], o[:, None] - C[None])
                    + jnp.cross(W[None], v[:, None] - dC[None]))
    ac0 = a0 + jnp.cross(alpha0, r) + jnp.cross(w, jnp.cross(w, r))
    w_in = w
    if base_v is not None:  # the root's motion: its frame is not inertial
        om0, al0 = base_v[:3], base_a[:3]
        acc0 = base_a[3:] + jnp.cross(om0, base_v[3:])  # classical acceleration of the root's origin
        rc, vc = o + r, v + jnp.cross(w, r)  # mass centres and their velocities relative to the root
        ac0 = (ac0 + acc0 + jnp.cross(al0, rc) + jnp.cross(om0, jnp.cross(om0, rc))
               + 2.0 * jnp.cross(om0, vc))
        alpha0 = alpha0 + al0 + jnp.cross(om0, w)
        w_in = w + om0
    Nc = jnp.einsum("bij,bj->bi", Ic, alpha0) + jnp.cross(w_in, jnp.einsum("bij,bj->bi", Ic, w_in))
    bias = jnp.einsum("bsk,bs->k", Jcat, jnp.concatenate([Nc, B.mass[:, None] * ac0], -1))
    rhs = tau - bias
    if free is not None:
        f = jnp.asarray(free, dt)
        M = _lock(M, f)
        rhs = rhs * f
    return solve_spd(M, rhs)


def solve_spd(M, b):
    """x = M^-1 b for a symmetric positive definite M: Gauss-Jordan elimination without pivoting
    (none is needed for SPD matrices), one pivot per turn of a loop, so the program holds one
    elimination step however large M is.

    Not LAPACK: jaxlib's CPU LAPACK kernels spread a vmapped batch over the host's thread pool and
    wait for it, which deadlocks when every pool thread is running a device's program (one host
    device per core, as ``neckjax.sweep.run`` uses).
    """
    return _gauss_jordan(M, b[:, None])[:, 0]


def solve_spd_many(M, B):
    """X = M^-1 B for a symmetric positive definite M and columns B, (n, m): :func:`solve_spd`
    with every column at once."""
    return _gauss_jordan(M, B)


def _gauss_jordan(M, B):
    n = M.shape[-1]
    rows = jnp.arange(n)

    def eliminate(k, A):
        r = jax.lax.dynamic_index_in_dim(A, k, 0, keepdims=False)
        r = r / jax.lax.dynamic_index_in_dim(r, k, 0, keepdims=False)  # pivot row, normalised
        col = jax.lax.dynamic_index_in_dim(A, k, 1, keepdims=False)
        # one elementwise operation: the pivot row, the others less their multiple of it (an
        # update of row k in place would add a copy of A and index checks to every turn)
        return jnp.where((rows == k)[:, None], r[None, :], A - col[:, None] * r[None, :])

    A = jax.lax.fori_loop(0, n, eliminate, jnp.concatenate([M, B], axis=1))
    return A[:, n:]


def coupled_accelerations(model: Model, P, q, qd, tau_full, free):
    """q̈ of the independent coordinates of a tree whose coordinates are ``P q`` (the coupled 6-DOF
    map, :mod:`neckjax.model.coupled`): ``(P^T M P) q̈ = P^T (tau - C)``, locked ones held at 0.
    ``tau_full``: the generalized forces of the tree's coordinates."""
    qf, uf = P @ q, P @ qd
    zf = jnp.zeros_like(qf)
    MP = jax.jacfwd(lambda a: rnea(model, qf, zf, P @ a))(jnp.zeros_like(q))  # (n_full, n) = M P
    C = rnea(model, qf, uf, zf)
    Mr = P.T @ MP
    rhs = P.T @ (tau_full - C)
    Mr = free[:, None] * Mr * free[None, :] + jnp.diag(1.0 - free)
    return jnp.linalg.solve(Mr, free * rhs)
