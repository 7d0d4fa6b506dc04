"""Prescribed torso motion (sled tests): against OpenSim 4.6, zero motion, constant acceleration.

OpenSim references: tests/data/torso/<case>.json (the scenario: a torso motion of one segment of
linear accelerations) and .npz (the OpenSim 4.6 twin with its ground joint's six coordinates
prescribed by the same cubics; RungeKuttaMerson at
accuracy 1e-9; coordinates: the 20 of the neck, then the six of the ground joint), written by
tests/opensim/make_torso_reference.py.
"""

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DATA

from neckjax.dynamics.torso import TORSO_COORDINATES, base_motion, build_torso_motion, channels, rotation
from neckjax.simulate.ode import simulate
from neckjax.simulate.scenario import build_scenario

TRAJ_TOL = 1e-4  # rad, every coordinate and output sample (observed ~1e-11)


# The tests share two compilations (fixed torso; a torso motion of two samples): one scenario
# shape, one set of options.
RTOL, ATOL = 1e-10, 1e-12


def _case(name):
    return json.loads((DATA / "torso" / f"{name}.json").read_text())


@pytest.fixture(scope="module")
def fixed_run(model):
    spec = {k: v for k, v in _case("sled_frontal").items() if k != "torso"}
    spec["initial"] = {"pitch2": 0.2, "aux3jnt_r1": -0.05, "pitch2_speed": -1.0}
    sc, opt, _ = build_scenario(model, spec)
    opt = dataclasses.replace(opt, rtol=RTOL, atol=ATOL)
    traj = simulate(model, sc, opt)
    assert int(traj.result) == 0
    return spec, opt, traj


def test_zero_torso_motion_equals_fixed_torso(model, fixed_run):
    spec, opt, fixed = fixed_run
    z = [[0.0, 0.0, 0.0]] * 2
    spec = dict(spec, torso={"t": [0.0, 0.1], "acceleration": z, "angular_acceleration": z})
    sc, _, _ = build_scenario(model, spec)
    traj = simulate(model, sc, opt)
    err = np.abs(np.asarray(traj.q - fixed.q)).max()
    print(f"zero torso motion: max |q - q_fixed| = {err:.1e} rad")
    assert err <= 1e-12


def test_constant_acceleration_equals_inertial_load(model, fixed_run):
    """Torso at constant acceleration a (from 1.5 m/s) = fixed torso with gravity g - a, i.e. the
    inertial force -m a on every body."""
    spec, opt, fixed = fixed_run
    acc = [40.0, -6.0, 15.0]
    sc, _, _ = build_scenario(model, dict(spec, torso={"t": [0.0, 1.0], "acceleration": [acc, acc],
                                                        "velocity": [1.5, 0.0, -0.5]}))
    moving = simulate(model, sc, opt)
    loaded = eqx.tree_at(lambda m: m.gravity, model, model.gravity - jnp.asarray(acc))
    sc0, _, _ = build_scenario(model, spec)
    equivalent = simulate(loaded, sc0, opt)
    err = np.abs(np.asarray(moving.q - equivalent.q)).max()
    effect = np.abs(np.asarray(equivalent.q - fixed.q)).max()
    print(f"constant acceleration: max |q - q_inertial_load| = {err:.1e} rad (effect of the load {effect:.2f} rad)")
    assert err < 1e-7  # the solver's tolerance (rtol 1e-10) over 200 ms; observed ~1e-9
    assert effect > 0.05


@pytest.mark.parametrize("case", ["sled_frontal", pytest.param("sled_lateral_rigid", marks=pytest.mark.slow)])
def test_prescribed_torso_equals_opensim(model, case):
    spec = _case(case)
    ref = np.load(DATA / "torso" / f"{case}.npz")
    n = model.topology.n_dof
    assert tuple(ref["coordinates"]) == model.topology.coordinate_names + TORSO_COORDINATES
    sc, opt, _ = build_scenario(model, spec)
    traj = simulate(model, sc, dataclasses.replace(opt, rtol=RTOL, atol=ATOL))
    assert int(traj.result) == 0
    err = np.abs(np.asarray(traj.q) - ref["q"][:, :n]).max()
    print(f"{case}: max |q - q_opensim| = {err:.1e} rad (motion range {np.ptp(ref['q'][:, :n], axis=0).max():.2f})")
    assert err < TRAJ_TOL
    assert np.ptp(ref["q"][:, :n], axis=0).max() > 0.1
    # OpenSim's prescribed ground-joint coordinates are neckjax's torso channels
    x = np.asarray(jax.vmap(lambda t: channels(sc.torso, t)[0])(jnp.asarray(ref["ts"])))
    np.testing.assert_allclose(x, ref["q"][:, n:], rtol=0, atol=1e-12)


def test_base_motion_equals_finite_differences():
    """Spatial velocity and acceleration of the torso origin, with the translation given at an
    offset point, against central differences of its pose."""
    rng = np.random.default_rng(3)
    t = np.array([0.0, 0.05, 0.08, 0.15])
    spec = {"t": t.tolist(), "displacement": (rng.normal(size=(4, 3)) * 0.05).tolist(),
            "angular_acceleration": (rng.normal(size=(4, 3)) * 20).tolist(), "angular_velocity": [0.4, -0.2, 0.3],
            "point": [0.01, 0.35, -0.02]}
    motion = build_torso_motion(spec)
    r = motion.point

    def origin_pose(s):
        x, _, _ = channels(motion, s)
        R = rotation(x[3:])
        return R, x[:3] - R @ r

    def body_velocity(s, h=1e-6):
        (R1, p1), (R0, p0) = origin_pose(s + h), origin_pose(s - h)
        R = origin_pose(s)[0]
        W = R.T @ (R1 - R0) / (2 * h)
        return np.concatenate([[W[2, 1], W[0, 2], W[1, 0]], R.T @ (p1 - p0) / (2 * h)])

    for s in (0.03, 0.1, 0.2):  # inside two segments, and after the last sample
        _, v, a = base_motion(motion, s)
        np.testing.assert_allclose(np.asarray(v), body_velocity(s), rtol=0, atol=1e-8)
        h = 1e-4
        a_fd = (body_velocity(s + h) - body_velocity(s - h)) / (2 * h)
        np.testing.assert_allclose(np.asarray(a), a_fd, rtol=0, atol=1e-5 * max(1.0, np.abs(a_fd).max()))
    assert np.abs(np.asarray(base_motion(motion, 0.03)[2])).max() > 1.0


def test_channels_integrate_accelerations_and_interpolate_displacements():
    rng = np.random.default_rng(4)
    t = np.array([0.0, 0.01, 0.03, 0.04, 0.1])
    acc = rng.normal(size=(5, 3)) * 50
    disp = rng.normal(size=(5, 3)) * 0.02
    m = build_torso_motion({"t": t.tolist(), "acceleration": acc.tolist(), "velocity": [1.0, 0.0, -2.0],
                            "rotation": disp.tolist()})
    # translation: x'' is the linear interpolation of the samples; x(0) = 0, x'(0) = velocity
    fine = np.linspace(0.0, 0.1, 20001)
    a_lin = np.stack([np.interp(fine, t, acc[:, k]) for k in range(3)], -1)
    v_num = np.array([1.0, 0.0, -2.0]) + np.concatenate([np.zeros((1, 3)), np.cumsum(
        (a_lin[1:] + a_lin[:-1]) / 2 * np.diff(fine)[:, None], 0)])
    x_num = np.concatenate([np.zeros((1, 3)), np.cumsum((v_num[1:] + v_num[:-1]) / 2 * np.diff(fine)[:, None], 0)])
    ev = jax.vmap(lambda s: channels(m, s))(jnp.asarray(fine))
    np.testing.assert_allclose(np.asarray(ev[2][:, :3]), a_lin, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(ev[1][:, :3]), v_num, rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(ev[0][:, :3]), x_num, rtol=0, atol=1e-8)
    # rotation: natural cubic spline through the samples
    from scipy.interpolate import CubicSpline

    spl = CubicSpline(t, disp, axis=0, bc_type="natural")
    np.testing.assert_allclose(np.asarray(ev[0][:, 3:]), spl(fine), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ev[2][:, 3:]), spl(fine, 2), rtol=0, atol=1e-8)
    # outside the samples: constant rate, no acceleration
    x, _, a = channels(m, 0.2)
    np.testing.assert_allclose(np.asarray(a), 0.0)
    np.testing.assert_allclose(np.asarray(x), np.asarray(m.x[-1] + m.v[-1] * 0.1), rtol=1e-14)


@pytest.mark.parametrize("torso, message", [
    ({"t": [0.0, 0.1], "acceleration": [[0, 0, 0]] * 2, "displacement": [[0, 0, 0]] * 2}, "not both"),
    ({"t": [0.0, 0.1], "acceleration": [[0, 0, 0]]}, "one [x, y, z] per time"),
    ({"t": [0.1, 0.0], "rotation": [[0, 0, 0]] * 2}, "increasing"),
    ({"t": [0.0], "rotation": [[0, 0, 0]], "angular_velocity": [1, 0, 0]}, "goes with"),
    ({"t": [0.0], "jerk": [[0, 0, 0]]}, "unknown field"),
    ({"t": [0.0, 0.1], "acceleration": [[0, 0, float("nan")]] * 2}, "finite"),
    ({"acceleration": [[0, 0, 0]]}, "torso.t"),
])
def test_bad_torso_fields_are_rejected(model, torso, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        build_scenario(model, {"torso": torso})


def test_base_motion_gradients_equal_finite_differences():
    """d (R, v, a) / d (knot values, rates, accelerations, point) of the torso motion, fwd and rev."""
    from jax.test_util import check_grads

    rng = np.random.default_rng(5)
    motion = build_torso_motion({"t": [0.0, 0.04, 0.1], "acceleration": (rng.normal(size=(3, 3)) * 30).tolist(),
                                 "angular_acceleration": (rng.normal(size=(3, 3)) * 10).tolist(),
                                 "angular_velocity": [0.3, -0.1, 0.2], "point": [0.0, 0.3, 0.01]})

    def f(x, v, a, point):
        m = eqx.tree_at(lambda mm: (mm.x, mm.v, mm.a, mm.point), motion, (x, v, a, point))
        R, vb, ab = base_motion(m, 0.07)
        return jnp.concatenate([R.ravel(), vb, ab])

    check_grads(jax.jit(f), (motion.x, motion.v, motion.a, motion.point), order=1, modes=("fwd", "rev"), eps=1e-6,
                atol=1e-6, rtol=1e-6)  # compiled, not operation by operation
