"""Rigid-body dynamics against OpenSim 4.6 and against themselves.

Reference: tests/data/opensim_dynamics.npz (tests/opensim/make_dynamics_reference.py): 48 random
states of the 20-DOF twin with Table S1 inertias.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DATA

from neckjax import forces as F
from neckjax.dynamics import rigid_body as D

REL = 1e-9


@pytest.fixture(scope="module")
def ref():
    return dict(np.load(DATA / "opensim_dynamics.npz"))


def rel_err(a, b):
    return np.abs(np.asarray(a) - b).max() / np.abs(b).max()


def test_coordinates_match(model, ref):
    assert tuple(ref["coordinates"]) == model.topology.coordinate_names


def test_mass_matrix_equals_opensim(model, ref):
    M = jax.jit(jax.vmap(D.mass_matrix, (None, 0)))(model, ref["q"])
    for k in range(len(M)):
        assert rel_err(M[k], ref["M"][k]) < REL
    assert np.allclose(M, np.swapaxes(M, 1, 2), rtol=0, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(M) > 0)


def test_bias_and_gravity_forces_equal_opensim(model, ref):
    def forces(m, q, u):
        return D.bias_forces(m, q, u, gravity=False), F.gravity_generalized_forces(m, q), D.bias_forces(m, q, u)

    C, G, Cg = jax.jit(jax.vmap(forces, (None, 0, 0)))(model, ref["q"], ref["u"])  # one program
    for k in range(len(C)):
        assert rel_err(C[k], ref["C"][k]) < REL
        assert rel_err(G[k], ref["G"][k]) < REL
        assert rel_err(Cg[k], ref["C"][k] - ref["G"][k]) < REL  # RNEA's gravity = applied gravity


def test_bushing_forces_equal_opensim(model, ref):
    B = jax.jit(jax.vmap(F.bushing_generalized_forces, (None, 0, 0)))(model, ref["q"], ref["u"])
    for k in range(len(B)):
        assert rel_err(B[k], ref["bushing"][k]) < REL


def test_aba_equals_mass_matrix_solve_and_rnea_inverts_it(model, ref):
    """Identities, so three of the reference states (run operation by operation: compiling the
    four algorithms as one program takes longer here)."""
    rng = np.random.default_rng(3)
    for k in range(3):
        q, u = jnp.asarray(ref["q"][k]), jnp.asarray(ref["u"][k])
        tau = jnp.asarray(rng.normal(0, 2, q.shape))
        qdd = D.aba(model, q, u, tau)
        M = D.mass_matrix(model, q)
        expected = jnp.linalg.solve(M, tau - D.bias_forces(model, q, u, gravity=False))
        assert rel_err(qdd, expected) < REL
        assert rel_err(D.rnea(model, q, u, qdd), tau) < REL  # RNEA o ABA = identity


def test_locked_aba_equals_reduced_system(model, ref):
    q, u = jnp.asarray(ref["q"][0]), jnp.asarray(ref["u"][0])
    free = np.ones(20)
    free[[1, 2, 4, 5, 7, 8]] = 0.0
    u = u * free
    tau = jnp.asarray(np.random.default_rng(4).normal(0, 2, 20))
    qdd = D.aba(model, q, u, tau, free=free)
    f = free.astype(bool)
    M = D.mass_matrix(model, q)
    C = D.bias_forces(model, q, u, gravity=False)
    expected = np.linalg.solve(np.asarray(M)[np.ix_(f, f)], np.asarray(tau - C)[f])
    assert np.all(np.asarray(qdd)[~f] == 0)
    assert rel_err(np.asarray(qdd)[f], expected) < REL


def test_kinetic_energy_from_mass_matrix(model, ref):
    q, u = jnp.asarray(ref["q"][1]), jnp.asarray(ref["u"][1])
    # power balance: d/dt KE = u . (tau - C) - ... check u^T M u via RNEA at qdd = u (linear in qdd)
    M = D.mass_matrix(model, q)
    assert abs(D.kinetic_energy(model, q, u) - 0.5 * u @ M @ u) < 1e-14


def _jacobian_qdd(model, q, u, tau, free=None, **base):
    from neckjax.kinematics import chain as K

    R, o, W, C = K.frames_and_axes(model, q)
    return D.jacobian_dynamics(model, R, o, K.body_jacobians(model.topology, o, W, C), W, C, u, tau, free=free,
                               **base)


def test_jacobian_dynamics_satisfies_opensim_equations_and_equals_aba(model, ref):
    """The simulator's fixed-torso dynamics: M qdd + C = tau with OpenSim's M and C at all 48
    reference states, and the same qdd as the ABA (random forces, all dofs free)."""
    rng = np.random.default_rng(5)
    f = jax.jit(jax.vmap(lambda q, u, t: _jacobian_qdd(model, q, u, t)))
    tau = rng.normal(0, 2, ref["q"].shape)
    qdd = np.asarray(f(ref["q"], ref["u"], tau))
    aba = np.asarray(jax.jit(jax.vmap(lambda q, u, t: D.aba(model, q, u, t)))(ref["q"], ref["u"], tau))
    for k in range(len(qdd)):
        residual = ref["M"][k] @ qdd[k] + ref["C"][k] - tau[k]
        assert np.abs(residual).max() / np.abs(tau[k]).max() < REL
        assert rel_err(qdd[k], aba[k]) < REL


def test_locked_jacobian_dynamics_equals_locked_aba(model, ref):
    rng = np.random.default_rng(6)
    for k in range(4):
        free = (rng.random(20) > 0.4).astype(float)
        q, u = jnp.asarray(ref["q"][k]), jnp.asarray(ref["u"][k] * free)
        tau = jnp.asarray(rng.normal(0, 2, 20))
        qdd = _jacobian_qdd(model, q, u, tau, free=free)
        assert np.all(np.asarray(qdd)[free == 0] == 0)
        assert rel_err(qdd, D.aba(model, q, u, tau, free=free)) < REL


def test_moving_root_jacobian_dynamics_equals_aba(model, ref):
    """A prescribed torso (the root's spatial velocity and acceleration): the Jacobian dynamics
    with the root's accelerations equal Featherstone's ABA with a moving base, free and locked,
    and the root's motion matters (the fixed-root answer is far off)."""
    rng = np.random.default_rng(8)
    for k in range(4):
        free = np.ones(20) if k < 2 else (rng.random(20) > 0.4).astype(float)
        q, u = jnp.asarray(ref["q"][k]), jnp.asarray(ref["u"][k] * free)
        tau = jnp.asarray(rng.normal(0, 2, 20))
        base = {"base_v": jnp.asarray(rng.normal(0, 3, 6)), "base_a": jnp.asarray(rng.normal(0, 50, 6))}
        expected = D.aba(model, q, u, tau, free=free, **base)
        assert rel_err(_jacobian_qdd(model, q, u, tau, free=free, **base), expected) < REL
        assert rel_err(D.aba(model, q, u, tau, free=free), expected) > 1e-2


def test_solve_spd_equals_lapack():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(20, 20))
    M = A @ A.T + 0.1 * np.eye(20)  # condition number ~1e4
    b = rng.normal(size=20)
    x = np.asarray(D.solve_spd(jnp.asarray(M), jnp.asarray(b)))
    expected = np.linalg.solve(M, b)
    assert np.abs(x - expected).max() / np.abs(expected).max() < 1e-10
