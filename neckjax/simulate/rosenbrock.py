"""A Rosenbrock-W solver that is linearly implicit in the elements' damping.

The ligaments' rate law (eq. 4) makes each loaded ligament a steep damper just above 10 mm/s,
and the muscles' force-velocity curves damp too; on vertebrae of a few kg cm² that damping sets
the solve's stiff eigenvalues (to −1.9e5 /s in a football impact), so an explicit solver's steps
are bounded by its stability, not by its accuracy (docs/solver.md). A Rosenbrock-W method stays
of its order with *any* matrix in place of the Jacobian, so this one uses only the stiff part of
the Jacobian, in the speeds' equations:

    d(q̈)/du ≈ A = −M⁻¹ K,     K = Σ_e J_eᵀ diag(∂F_e/∂v_e) J_e,

with ``M`` the mass matrix, ``J_e`` the lengthening speeds' Jacobians (elements × n_dof) of the
ligaments and of rigid-tendon muscles, and ``∂F/∂v`` each element's tension slope with its
lengthening speed, all at the step's start. The coordinates' and fibres' equations are explicit
(their block of W is the identity). Each stage solves with ``S = M + h γ K``, symmetric positive
definite:

    k_q,i = h q̇(Y_i),      k_u,i = S⁻¹ (h M ü(Y_i) − h K Σ_{j<i} γ_ij k_u,j),
    Y_i = y₀ + Σ_{j<i} α_ij k_j,      y₁ = y₀ + Σ b_i k_i.

The method is ROS34PW2 (Rang and Angermann, BIT 45, 2005; the coefficients as PETSc's
``TSROSWRA34PW2`` tabulates them): four stages, order 3, L-stable, stiffly accurate, with an
embedded method of order 2 for the step-size control and a dense output of order 3. For a
non-autonomous vector field the time column of W is zero, which a W-method allows.

Fixed or locked dofs: ``M`` and ``K`` are masked as :func:`neckjax.dynamics.rigid_body.jacobian_dynamics`
masks ``M`` (a locked dof's row and column are the identity's and zero), so locked dofs stay at
rest. The fixed-torso 20-dof model only (no prescribed or free torso, no coupled variant).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..dynamics import rigid_body as dynamics
from ..forces import muscle as muscle_law
from ..kinematics import chain as K_

GAMMA = 4.3586652150845900e-01
# alpha (propagation, strictly lower), gamma (off-diagonal, strictly lower), b, the embedded b
ALPHA = np.array([[0.0, 0.0, 0.0, 0.0],
                  [8.7173304301691801e-01, 0.0, 0.0, 0.0],
                  [8.4457060015369423e-01, -1.1299064236484185e-01, 0.0, 0.0],
                  [0.0, 0.0, 1.0, 0.0]])
GAMMAS = np.array([[0.0, 0.0, 0.0, 0.0],
                   [-8.7173304301691801e-01, 0.0, 0.0, 0.0],
                   [-9.0338057013044082e-01, 5.4180672388095326e-02, 0.0, 0.0],
                   [2.4212380706095346e-01, -1.2232505839045147e+00, 5.4526025533510214e-01, 0.0]])
B = np.array([2.4212380706095346e-01, -1.2232505839045147e+00, 1.5452602553351020e+00, 4.3586652150845900e-01])
B_EMBEDDED = np.array([3.7810903145819369e-01, -9.6042292212423178e-02, 5.0000000000000000e-01,
                       2.1793326075422950e-01])
# dense output: y(t0 + s h) = y0 + sum_i (sum_j DENSE[i, j] s^(j+1)) k_i
DENSE = np.array([[1.0564298455794094, -1.3864882699759573, 0.5721822314575016],
                  [2.296429974281067, -8.262611700275677, 4.742931142090097],
                  [-1.307599564525376, 7.250979895056055, -4.398120075195578],
                  [-1.045260255335102, 2.398120075195581, -0.9169932983520199]])
STAGE_TIMES = ALPHA.sum(axis=1)


class RosenbrockInterpolation(diffrax.AbstractLocalInterpolation):
    """ROS34PW2's dense output inside one step, from its four stage increments ``k``."""

    t0: jax.Array
    t1: jax.Array
    y0: object
    k: object  # the state's pytree, each leaf with a leading stage axis (4, ...)

    def evaluate(self, t0, t1=None, left=True):
        del left
        if t1 is not None:
            return jax.tree.map(lambda a, b: b - a, self.evaluate(t0), self.evaluate(t1))
        s = jnp.asarray((t0 - self.t0) / (self.t1 - self.t0))
        w = jnp.asarray(DENSE, s.dtype) @ jnp.stack([s, s * s, s * s * s])  # (4,)
        return jax.tree.map(lambda y, k: y + jnp.tensordot(w, k, axes=1), self.y0, self.k)


class RosenbrockRate(diffrax.AbstractAdaptiveSolver):
    """ROS34PW2, linearly implicit in the damping (module docstring).

    ``rates(t, y, args) -> (dy, aux)``: the vector field at a state and what ``matrices`` needs
    of its evaluation (:func:`stage_rates`); ``matrices(t, y, args, aux) -> (M, K)``: the masked
    mass and damping matrices there (:func:`damping_matrices`). The four stages run in one loop,
    the first also forming the matrices, so the program holds one evaluation of the vector field.
    """

    rates: Callable = eqx.field(static=True)
    matrices: Callable = eqx.field(static=True)
    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = RosenbrockInterpolation

    def order(self, terms):
        return 3

    def error_order(self, terms):
        return 3

    def init(self, terms, t0, t1, y0, args):
        return None

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        h = t1 - t0
        alpha, gammas = jnp.asarray(ALPHA, h.dtype), jnp.asarray(GAMMAS, h.dtype)
        times = jnp.asarray(STAGE_TIMES, h.dtype)
        n = y0.u.shape[-1]

        def stage(i, carry):
            ks, M, K, Sinv = carry
            Yi = jax.tree.map(lambda y, k: y + jnp.tensordot(alpha[i], k, axes=1), y0, ks)
            ti = t0 + times[i] * h
            f, aux = self.rates(ti, Yi, args)

            def first():  # the step's matrices, at its start (stage 1: Yi = y0)
                M, K = self.matrices(ti, Yi, args, aux)
                return M, K, _inverse_spd(M + (h * float(GAMMA)) * K)

            M, K, Sinv = jax.lax.cond(i == 0, first, lambda: (M, K, Sinv))
            # k_i from the stage's vector field f and sum_j gamma_ij k_u,j
            ku = Sinv @ (h * (M @ f.u) - h * (K @ jnp.tensordot(gammas[i], ks.u, axes=1)))
            k = eqx.tree_at(lambda s: s.u, jax.tree.map(lambda x: h * x, f), ku)
            return jax.tree.map(lambda a, x: a.at[i].set(x), ks, k), M, K, Sinv

        ks = jax.tree.map(lambda y: jnp.zeros((4,) + y.shape, y.dtype), y0)
        eye = jnp.eye(n, dtype=y0.u.dtype)
        ks = jax.lax.fori_loop(0, 4, stage, (ks, eye, eye, eye))[0]
        b, e = jnp.asarray(B, h.dtype), jnp.asarray(B - B_EMBEDDED, h.dtype)
        y1 = jax.tree.map(lambda y, k: y + jnp.tensordot(b, k, axes=1), y0, ks)
        y_error = jax.tree.map(lambda k: jnp.tensordot(e, k, axes=1), ks)
        dense_info = {"y0": y0, "k": ks}
        return y1, y_error, dense_info, None, diffrax.RESULTS.successful


def _speed_rows(kin, bodies_a, xa, bodies_b, xb, d):
    """d(d · (v_b − v_a))/d(body twists): for points ``xa`` on ``bodies_a`` and ``xb`` on
    ``bodies_b`` and unit vectors ``d`` (n, 3), the rows (n, n_bodies * 6) that the stacked body
    Jacobians turn into lengthening-speed Jacobians. A point x on body b moves with
    J_v[b] u + (J_ω[b] u) × (x − o_b), so d · v = (r × d) · ω + d · v_o: the 6-vector (r × d, d)
    in body b's slot."""
    nb = kin.J.shape[0]

    def rows(bodies, x):
        w = jnp.concatenate([jnp.cross(x - K_.gather(bodies, kin.o), d), d], axis=-1)  # (n, 6)
        onehot = jnp.asarray(np.eye(nb)[list(bodies)], w.dtype)  # (n, n_bodies), a constant
        return (onehot[:, :, None] * w[:, None, :]).reshape(len(bodies), nb * 6)

    return rows(bodies_b, xb) - rows(bodies_a, xa)


def ligament_speed_jacobian(topology, kin):
    """d(lengthening speed)/du of every ligament, (n_ligaments, n_dof): dir · (v₂ − v₁), each end's
    6-vector (:func:`_speed_rows`) times its body's Jacobian."""
    def end(bodies, x):
        w = jnp.concatenate([jnp.cross(x - K_.gather(bodies, kin.o), kin.lig_dir), kin.lig_dir], axis=-1)
        return jnp.einsum("ns,nsk->nk", w, K_.gather(bodies, kin.J))

    return (end(tuple(j for _, j in topology.ligament_bodies), kin.lig_point_2)
            - end(tuple(i for i, _ in topology.ligament_bodies), kin.lig_point_1))


def muscle_speed_jacobian(topology, kin):
    """d(path lengthening speed)/du of every muscle, (n_muscles, n_dof): the sum over its
    straight segments of dir · (v_b − v_a)."""
    a = tuple(topology.point_body[s[0]] for s in topology.segments)
    b = tuple(topology.point_body[s[1]] for s in topology.segments)
    owner = tuple(topology.point_muscle[s[0]] for s in topology.segments)
    rows = K_.scatter_sum(owner, _speed_rows(kin, a, kin.seg_point_a, b, kin.seg_point_b, kin.seg_dir),
                          len(topology.muscle_names))
    return rows @ kin.J.reshape(-1, kin.J.shape[-1])


def stage_rates(t, y, args):
    """``(dy, kin)``: the vector field at state ``y`` and the element kinematics it came from."""
    from .ode import stages, tree_of

    model, scenario, options = args
    _, P = tree_of(model)
    if P is not None or options.free_torso or scenario.torso is not None:
        raise ValueError("the Rosenbrock solver takes the 20-dof model with a fixed torso")
    dy, kin, _, _ = stages(t, y, model, scenario, options)
    return dy, kin


def damping_matrices(t, y, args, kin):
    """``(M, K)`` at state ``y`` from its element kinematics ``kin`` (module docstring): the masked
    mass matrix and the damping matrix ``K = Σ J_eᵀ diag(∂F/∂v) J_e`` of the ligaments and of
    rigid-tendon muscles (their tensions' slopes with their lengthening speeds: the rate law's
    derivative, zero below its 10 mm/s threshold and for slack ligaments; the muscles'
    force-velocity curve and fibre damping), as one product over all the elements."""
    from .ode import ligament_tensions, muscle_law_args, tree_of

    model, scenario, options = args
    tree, _ = tree_of(model)
    M = dynamics.jacobian_mass_matrix(tree, kin.R, kin.J, free=scenario.free)
    topo = tree.topology
    slope = lambda force, v: jax.jvp(force, (v,), (jnp.ones_like(v),))[1]  # elementwise laws
    Js, cs = [], []
    if options.ligaments and topo.ligament_names:
        cs.append(slope(lambda v: ligament_tensions(tree, options, kin, v), kin.ligament_speed))
        Js.append(ligament_speed_jacobian(topo, kin))
    if options.muscles == "rigid":
        cs.append(slope(lambda v: muscle_law.rigid_tendon_force(*muscle_law_args(tree, scenario, t, kin, v),
                                                                fiber_damping=scenario.fiber_damping).total,
                        kin.muscle_speed))
        Js.append(muscle_speed_jacobian(topo, kin))
    if not Js:
        return M, jnp.zeros_like(M)
    Je, c = jnp.concatenate(Js), jnp.concatenate(cs)
    f = scenario.free
    return M, ((Je * c[:, None]).T @ Je) * f[:, None] * f[None, :]


def first_stage(t, y, args):
    """``(dy, M, K)`` at state ``y``: :func:`stage_rates` and :func:`damping_matrices`, the
    solver's first stage."""
    dy, kin = stage_rates(t, y, args)
    return (dy, *damping_matrices(t, y, args, kin))


def _inverse_spd(S):
    """S⁻¹ of a symmetric positive definite S: Gauss-Jordan elimination without pivoting on
    [S | I] (:func:`neckjax.dynamics.rigid_body.solve_spd` with every column of I at once)."""
    return dynamics.solve_spd_many(S, jnp.eye(S.shape[-1], dtype=S.dtype))
