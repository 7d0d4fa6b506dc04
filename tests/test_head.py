"""Head kinematics and upper-neck loads (neckjax.analysis.head) against independent references: finite
differences of the skull's pose along the motion the model's own q-double-dot gives, a hand
derivation of the static condyle load from the parameter tables, the joint's free axis (a
revolute joint passes no moment about it), and the injury metrics' definitions."""

import numpy as np
import pandas as pd
import pytest

from neckjax.analysis.head import BRIC_CRITICAL, NIJ_CRITICAL, bric, head_samples, hic, nij, skull_pose
from neckjax.params.tables import PARAMS_DIR
from neckjax.simulate.ode import State, accelerations
from neckjax.simulate.scenario import build_scenario

G = 9.80665
TORSO = {"t": [0.0, 0.01, 0.02, 0.04], "point": [-0.0475, 0.3613, 0.0],
         "sled_acceleration": [[0.0, 0.0, 0.0], [-120.0, 0.0, 10.0], [-150.0, 0.0, 0.0], [-30.0, 0.0, 0.0]],
         "displacement": [[0.0, 0.0, 0.0], [0.004, 0.002, 0.0], [0.012, 0.003, 0.001], [0.02, 0.001, 0.0]],
         "rotation": [[0.0, 0.0, 0.0], [-0.05, 0.01, 0.0], [-0.15, 0.02, 0.01], [-0.3, 0.0, 0.0]]}
# muscles, ligaments and bushings on, so that the joint reaction differs from the section load
MODEL = {"muscles": "rigid", "ligaments": True, "bushings": True}


@pytest.fixture(scope="module")
def state(model):
    rng = np.random.default_rng(3)
    n = model.topology.n_dof
    q = rng.normal(0.0, 0.05, n)
    u = rng.normal(0.0, 1.0, n)
    sc, opt, _ = build_scenario(model, {"model": MODEL, "activation": {"default": 0.05}, "torso": TORSO})
    return sc, opt, 0.013, q, u


def _samples(model, sc, opt, t, q, u):
    return {k: v[0] for k, v in head_samples(model, sc, opt, np.array([t]), q[None], u[None]).items()}


def test_head_kinematics_equal_finite_differences_of_the_pose(model, state):
    """Along the path q(t + s) = q + s u + s^2/2 q'' (q'' of the model; u(t + s) = u + s q''),
    Richardson-extrapolated central differences (h = 1e-5 s and 2h, error O(h^4)) of the skull
    pose give the angular velocity and mass-centre velocity, and differences of those (computed
    at the neighbouring states) the angular and linear accelerations."""
    import equinox as eqx
    import jax.numpy as jnp

    sc, opt, t, q, u = state
    # q'' alone: a program of the accelerations without the element outputs compiles in a third of the time
    qdd_at = eqx.filter_jit(lambda t, y, m, s: accelerations(t, y, m, s, opt)[0])
    qdd = np.asarray(qdd_at(jnp.asarray(t), State(q=jnp.asarray(q), u=jnp.asarray(u), fiber=jnp.zeros(0)), model, sc))
    out = _samples(model, sc, opt, t, q, u)
    # a random state has q'' of order 1e4-1e5 rad/s^2 (the vertebrae are light): h well below u / q''
    h = 1e-5
    path = {s: (t + s, q + s * u + s * s / 2 * qdd, u + s * qdd) for s in (-2 * h, -h, 0.0, h, 2 * h)}

    pose_at = eqx.filter_jit(skull_pose)  # compiled once: eager, the prescribed torso's motion is slow

    def pose(s):
        R, c = pose_at(model, sc, jnp.asarray(path[s][0]), jnp.asarray(path[s][1]))
        return np.asarray(R), np.asarray(c)

    def richardson(f):  # d/ds f at s = 0
        d1 = (f(h) - f(-h)) / (2 * h)
        d2 = (f(2 * h) - f(-2 * h)) / (4 * h)
        return (4 * d1 - d2) / 3

    R0 = pose(0.0)[0]
    W = richardson(lambda s: pose(s)[0]) @ R0.T
    w_fd = np.array([W[2, 1], W[0, 2], W[1, 0]])
    v_fd = richardson(lambda s: pose(s)[1])
    near = {s: _samples(model, sc, opt, *path[s]) for s in (-2 * h, -h, h, 2 * h)}
    near[0.0] = out
    alpha_fd = richardson(lambda s: near[s]["omega"])
    a_fd = richardson(lambda s: near[s]["com_vel"])
    errs = {"omega": (out["omega"], w_fd), "com_vel": (out["com_vel"], v_fd), "com_acc": (out["com_acc"], a_fd),
            "alpha": (out["alpha"], alpha_fd)}
    for k, (exact, fd) in errs.items():
        rel = np.abs(exact - fd).max() / np.abs(exact).max()
        print(f"{k}: |exact| {np.abs(exact).max():.4g}, relative gap to differences {rel:.1e}")
    for k, (exact, fd) in errs.items():
        # O(h^4): measured 1e-8 (velocities) and 8e-6 (accelerations) at h = 1e-4 s, 1.4e-12 to 1.5e-11 and
        # 7.4e-10 to 8.3e-10 at h = 1e-5 s
        assert np.abs(exact - fd).max() < 1e-7 * np.abs(exact).max(), k
    assert np.abs(out["com"] - pose(0.0)[1]).max() < 1e-15
    # the head frame's vectors are the ground ones seen from the skull
    assert np.abs(out["com_acc_head"] - R0.T @ out["com_acc"]).max() < 1e-12
    assert np.abs(out["omega_head"] - R0.T @ out["omega"]).max() < 1e-12
    # position on the sled = ground position minus the sled's own translation (rigid sled)
    assert np.abs(out["com_sled"] - out["com"]).max() > 1e-4


def test_joint_reaction_passes_no_moment_about_the_joint_axis(model, state):
    """The C1-skull joint turns freely about its axis: the joint reaction's moment about the
    condyles has no component along that axis, while the section load's (muscles and ligaments
    included) has."""
    sc, opt, t, q, u = state
    out = _samples(model, sc, opt, t, q, u)
    j = model.topology.body_names.index("skull") - 1
    k = [i for i, d in enumerate(model.topology.axis_dof[j]) if d >= 0]
    assert len(k) == 1
    axis = np.asarray(model.joints.child_R[j]) @ np.asarray(model.joints.axis[j, k[0]])  # skull frame
    along = out["reaction_moment"] @ axis
    section = out["neck_moment"] @ axis
    print(f"moment along the joint axis: reaction {along:.2e} N m, section {section:.3g} N m")
    assert abs(along) < 1e-9 * max(1.0, np.abs(out["reaction_moment"]).max())
    assert abs(section) > 0.1


def test_static_condyle_load_by_hand(model):
    """Torso fixed, every coordinate locked at neutral, no load: the neck holds the skull's weight,
    F = m g up, M = (c - oc) x (m g up) about the condyles, from the parameter tables."""
    names = list(model.topology.coordinate_names)
    sc, opt, _ = build_scenario(model, {"model": {"muscles": "none", "ligaments": False}, "locked": names})
    out = _samples(model, sc, opt, 0.0, np.zeros(len(names)), np.zeros(len(names)))
    bodies = pd.read_csv(PARAMS_DIR / "bodies.csv").set_index("body")
    joints = pd.read_csv(PARAMS_DIR / "joints.csv").set_index("joint")
    m = float(bodies.loc["skull", "mass_kg"])
    com = bodies.loc["skull", ["com_x_m", "com_y_m", "com_z_m"]].to_numpy(float)
    assert joints.loc["aux1jnt", "child_body"] == "skull"
    assert not joints.loc["aux1jnt", ["child_rx_rad", "child_ry_rad", "child_rz_rad"]].to_numpy(float).any()
    oc = joints.loc["aux1jnt", ["child_x_m", "child_y_m", "child_z_m"]].to_numpy(float)  # skull frame
    # neutral skull orientation in ground: the model's (the tables' frames); weight in skull axes
    import jax.numpy as jnp

    R, _ = skull_pose(model, sc, 0.0, jnp.zeros(len(names)))
    up = np.asarray(R).T @ np.array([0.0, m * G, 0.0])
    assert np.abs(out["neck_force"] - up).max() < 1e-12
    assert np.abs(out["neck_moment"] - np.cross(com - oc, up)).max() < 1e-12
    n, kind, _, (Fz, My, _) = nij(out["neck_force"][None], out["neck_moment"][None])
    assert Fz[0] == pytest.approx(-up[1]) and kind[:2] == "NC"  # compression of the weight
    assert n == pytest.approx(abs(Fz[0]) / NIJ_CRITICAL["compression"] + abs(My[0]) / NIJ_CRITICAL[
        "flexion" if My[0] >= 0 else "extension"])


def test_hic_of_a_rectangular_pulse_and_brute_force():
    t = np.arange(0, 1001) * 1e-4
    a = np.where((t >= 0.02 - 1e-9) & (t <= 0.03 + 1e-9), 50.0, 0.0)
    h, t1, t2 = hic(t, a)
    assert h == pytest.approx(0.01 * 50 ** 2.5, rel=1e-12)
    assert (t1, t2) == (pytest.approx(0.02), pytest.approx(0.03))
    # random signal: every window up to 15 ms, trapezoid integrals
    rng = np.random.default_rng(0)
    t = np.arange(0, 240) * 2e-4
    a = np.abs(rng.normal(30, 20, t.size))
    best = 0.0
    for i in range(t.size):
        for j in range(i + 1, t.size):
            if t[j] - t[i] > 0.015 + 1e-12:
                break
            mean = np.trapezoid(a[i:j + 1], t[i:j + 1]) / (t[j] - t[i])
            best = max(best, (t[j] - t[i]) * mean ** 2.5)
    assert hic(t, a)[0] == pytest.approx(best, rel=1e-12)


def test_bric_and_nij_definitions():
    w = np.array([[10.0, -3.0, 20.0], [-30.0, 1.0, 5.0]])  # head frame: x anterior, y superior, z right
    expected = np.sqrt((30 / BRIC_CRITICAL["x"]) ** 2 + (3 / BRIC_CRITICAL["superior"]) ** 2
                       + (20 / BRIC_CRITICAL["lateral"]) ** 2)
    assert bric(w) == pytest.approx(expected, rel=1e-14)
    # tension 1000 N (the neck pulls the head down: -y) with a flexion moment 50 N m (+z on the head)
    F = np.array([[0.0, -1000.0, 0.0], [0.0, 500.0, 0.0]])
    M = np.array([[0.0, 0.0, 50.0], [0.0, 0.0, -20.0]])
    n, kind, k, _ = nij(F, M)
    assert (kind, k) == ("NTF", 0)
    assert n == pytest.approx(1000 / 6806 + 50 / 310)
