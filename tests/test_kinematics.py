"""Kinematics against OpenSim 4.6 on the same 20-DOF variant, and against finite differences.

Reference: tests/data/opensim_kinematics.npz, written by tests/opensim/make_kinematics_reference.py
(300 random poses, |q| <= 0.25, |u| <= 3).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DATA

from neckjax.kinematics import chain as K

TOL = 1e-9  # m, m/s, and (dimensionless) rotation-matrix entries


@pytest.fixture(scope="module")
def ref():
    return dict(np.load(DATA / "opensim_kinematics.npz"))


def test_reference_names_match(model, ref):
    t = model.topology
    assert tuple(ref["coordinates"]) == t.coordinate_names
    assert tuple(ref["bodies"]) == t.body_names
    assert tuple(ref["muscles"]) == t.muscle_names
    assert len(t.coordinate_names) == 20 and len(t.muscle_names) == 72


@pytest.mark.parametrize("fk", ["forward_kinematics", "forward_kinematics_by_body"])
def test_body_transforms_equal_opensim(model, ref, fk):
    """Both compositions of the frames: by pointer doubling (as the vector field) and body by body
    (as the tables' generators)."""
    R, p = jax.jit(jax.vmap(getattr(K, fk), (None, 0)))(model, ref["q"])
    assert np.abs(R - ref["R"]).max() < TOL
    assert np.abs(p - ref["p"]).max() < TOL


def test_skull_com_equals_opensim(model, ref):
    c = jax.jit(jax.vmap(K.skull_com, (None, 0)))(model, ref["q"])
    assert np.abs(c - ref["skull_com"]).max() < TOL


def test_muscle_lengths_and_speeds_equal_opensim(model, ref):
    L, V = jax.jit(jax.vmap(K.muscle_lengths_and_speeds, (None, 0, 0)))(model, ref["q"], ref["u"])
    assert np.abs(L - ref["muscle_length"]).max() < TOL
    assert np.abs(V - ref["muscle_speed"]).max() < TOL


def test_moment_arms_equal_finite_differences(model, ref):
    h = 1e-6
    # compiled once (eager, the 80 evaluations per pose dispatch operation by operation: ~50 s)
    arms = jax.jit(lambda x: (K.muscle_moment_arms(model, x), K.ligament_moment_arms(model, x)))
    lengths = jax.jit(jax.vmap(lambda x: (K.muscle_lengths(model, x), K.ligament_lengths(model, x))))
    for q in ref["q"][:5]:
        r, rl = arms(jnp.asarray(q))
        E = np.eye(len(q)) * h
        (mp, lp), (mm, lm) = lengths(jnp.asarray(q + E)), lengths(jnp.asarray(q - E))
        fd = -(np.asarray(mp) - np.asarray(mm)).T / (2 * h)
        fdl = -(np.asarray(lp) - np.asarray(lm)).T / (2 * h)
        assert np.abs(r - fd).max() < 1e-8
        assert np.abs(rl - fdl).max() < 1e-8


def test_speeds_equal_finite_differences(model, ref):
    q, u = ref["q"][0], ref["u"][0]
    h = 1e-6
    _, vl = K.ligament_lengths_and_speeds(model, q, u)
    fd = (K.ligament_lengths(model, q + h * u) - K.ligament_lengths(model, q - h * u)) / (2 * h)
    assert np.abs(vl - fd).max() < 1e-8
    w, v = K.body_velocities(model, q, u)
    R0, p0 = K.forward_kinematics(model, q - h * u)
    R1, p1 = K.forward_kinematics(model, q + h * u)
    assert np.abs(v - (p1 - p0) / (2 * h)).max() < 1e-8
    Rd = (R1 - R0) / (2 * h)
    R, _ = K.forward_kinematics(model, q)
    W = np.einsum("nij,nkj->nik", Rd, R)
    assert np.abs(w - np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1)).max() < 1e-8


def test_neutral_pose_is_upright(model):
    R, p = K.forward_kinematics(model, jnp.zeros(20))
    assert np.allclose(R, np.eye(3))
    assert K.skull_com(model, jnp.zeros(20))[1] > p[1][1]  # skull above C7


def test_no_retrace_for_new_parameter_values(model, ref):
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def lengths(m, q):
        return K.muscle_lengths(m, q)

    lengths(model, ref["q"][0])
    other = eqx.tree_at(lambda m: m.muscles.points, model, model.muscles.points * 1.01)
    lengths(other, ref["q"][1])


@pytest.mark.parametrize("parent", [(-1, 0, 1, 2, 3, 4, 5, 6, 7), (-1, 0, 1, 1, 3, 0, 5, 6, 6, 8, 9)])
def test_composition_along_the_tree_equals_the_loop_over_bodies(parent):
    """Pointer doubling (compose_along_tree) against the product body by body, parent first, on the
    model's chain and on a branched tree (random rotations and offsets)."""
    rng = np.random.default_rng(3)
    n = len(parent)
    R = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    R[0], p = np.eye(3), rng.normal(size=(n, 3))
    p[0] = 0.0
    Rs, ps = [np.eye(3)], [np.zeros(3)]
    for b in range(1, n):
        Rs.append(Rs[parent[b]] @ R[b])
        ps.append(Rs[parent[b]] @ p[b] + ps[parent[b]])
    Rd, pd = K.compose_along_tree(parent, jnp.asarray(R), jnp.asarray(p))
    depth = [0] * n
    for b in range(1, n):
        depth[b] = depth[parent[b]] + 1
    assert len(K.tree_doubling(parent)) == int(np.ceil(np.log2(max(depth))))  # 3 rounds for both
    np.testing.assert_allclose(Rd, np.stack(Rs), rtol=0, atol=1e-14)
    np.testing.assert_allclose(pd, np.stack(ps), rtol=0, atol=1e-14)
