"""Free torso (6 DOF): against OpenSim 4.6 with the twin's ground joint free.

Reference: tests/data/torso/free_posterior.json (``"model": {"torso": "free"}``, initial torso
rates, a push on the skull, gravity) and .npz (the OpenSim 4.6 twin with its ground joint's six
coordinates unlocked, RungeKuttaMerson at accuracy 1e-9; coordinates: the 20 of the neck, then
the six of the ground joint), written by tests/opensim/make_torso_reference.py.
"""

import dataclasses
import json

import jax
import numpy as np
import pytest
from conftest import DATA

from neckjax.cli.commands import main
from neckjax.dynamics.torso import TORSO_COORDINATES, free_coordinates
from neckjax.model.build import scale_model
from neckjax.simulate.ode import simulate_batch, stack
from neckjax.simulate.scenario import build_scenario

TRAJ_TOL = 1e-4  # rad (and m for the torso translation), every output sample (observed ~5e-9)
RTOL, ATOL = 1e-10, 1e-12


def _case(name):
    return json.loads((DATA / "torso" / f"{name}.json").read_text())


def test_free_torso_equals_opensim(model):
    """Free torso (6 DOF) thrown with initial rates, a push on the skull, gravity: neck and torso
    coordinates and speeds against the OpenSim twin with its ground joint free."""
    spec = _case("free_posterior")
    ref = np.load(DATA / "torso" / "free_posterior.npz")
    n = model.topology.n_dof
    sc, opt, _ = build_scenario(model, spec)
    assert opt.free_torso
    # a batch of one, as `simulate` runs it: the command test below uses the same program
    batch = simulate_batch(stack([scale_model(model, {})]), stack([sc]), dataclasses.replace(opt, rtol=RTOL, atol=ATOL),
                           model_batched=True)
    traj = jax.tree.map(lambda x: x[0], batch)
    assert int(traj.result) == 0
    x, v = (np.asarray(a) for a in jax.vmap(free_coordinates)(traj.torso))
    err_q = np.abs(np.asarray(traj.q) - ref["q"][:, :n]).max()
    err_t = np.abs(x - ref["q"][:, n:]).max()
    err_v = np.abs(v - ref["u"][:, n:]).max()
    print(f"free torso: max |q - q_opensim| neck {err_q:.1e} rad, torso {err_t:.1e} (m, rad), "
          f"torso rates {err_v:.1e}; torso range {np.ptp(ref['q'][:, n:], axis=0).round(3)}")
    assert err_q < TRAJ_TOL and err_t < TRAJ_TOL and err_v < 1e-3
    assert np.ptp(ref["q"][:, n:], axis=0).min() > 1e-3 and np.ptp(ref["q"][:, :n], axis=0).max() > 0.1


def test_free_torso_cli_writes_torso_columns(tmp_path):
    spec = _case("free_posterior")
    spec["solver"] = {"rtol": RTOL, "atol": ATOL}  # the OpenSim case's program (the test above)
    path = tmp_path / "free.json"
    path.write_text(json.dumps(spec))
    assert main(["simulate", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    import pandas as pd

    df = pd.read_csv(tmp_path / "out" / "trajectory.csv")
    assert list(df.columns[-12:]) == list(TORSO_COORDINATES) + [f"{c}_speed" for c in TORSO_COORDINATES]
    assert df["gndroll"].iloc[0] == pytest.approx(0.1, abs=1e-15)
    assert df["spine_tx_speed"].iloc[0] == pytest.approx(1.5, abs=1e-12)
    assert df["spine_tx"][np.isclose(df["time"], 0.01)].item() == pytest.approx(0.015, rel=0.05)


@pytest.mark.parametrize("spec, message", [
    ({"model": {"torso": "floating"}}, "fixed"),
    ({"model": {"torso": "free"}, "torso": {"t": [0.0]}}, "prescribed"),
    ({"initial": {"gndpitch": 0.1}}, "need model.torso"),
    ({"model": {"torso": "free"}, "initial": {"gndroll": 2.0}}, "gndroll"),
])
def test_bad_free_torso_scenarios_are_rejected(model, spec, message):
    with pytest.raises(ValueError, match=message):
        build_scenario(model, spec)


def test_torso_orientation_conversions():
    """Quaternion <-> matrix (every branch of Shepperd's method), angles of R = Rz Rx Ry, and the
    free-torso state of given coordinates and rates back to them."""
    import jax.numpy as jnp

    from neckjax.core.spatial import np_axis_angle
    from neckjax.dynamics import torso as T

    rng = np.random.default_rng(0)
    mats = [np.asarray(T.rotation(jnp.asarray([rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)])))
            for _ in range(200)]
    mats += [np_axis_angle(a, np.pi - 1e-9) for a in np.eye(3)]  # near half turns: the other branches
    for R in mats:
        q = T.rotation_quaternion(R)
        assert abs(np.linalg.norm(q) - 1) < 1e-14
        np.testing.assert_allclose(np.asarray(T.quaternion_rotation(jnp.asarray(q))), R, rtol=0, atol=1e-14)
    th = jnp.asarray([0.3, -0.2, 2.5])
    np.testing.assert_allclose(np.asarray(T.angles(T.rotation(th))), np.asarray(th), rtol=0, atol=1e-14)
    x0, v0 = jnp.asarray([0.1, 0.2, 0.3, 0.3, -0.2, 0.5]), jnp.asarray([1.0, 2.0, 3.0, 0.4, 0.5, -0.6])
    x, v = T.free_coordinates(T.free_initial_state(x0, v0))
    np.testing.assert_allclose(np.asarray(x), np.asarray(x0), rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(v), np.asarray(v0), rtol=0, atol=1e-13)


def test_free_torso_stages_gradients_equal_finite_differences():
    """Quaternion kinematics and the torso wrench sum, fwd and rev against finite differences."""
    import jax.numpy as jnp
    from jax.test_util import check_grads

    from neckjax.dynamics import torso as T

    rng = np.random.default_rng(6)
    state = T.free_initial_state(jnp.asarray(rng.normal(size=6) * 0.3), jnp.asarray(rng.normal(size=6)))
    # each function compiled (its derivatives too), not run operation by operation
    check_grads(jax.jit(T.free_derivative), (state, jnp.asarray(rng.normal(size=6))), order=1,
                modes=("fwd", "rev"), eps=1e-6, atol=1e-6, rtol=1e-6)
    check_grads(jax.jit(lambda s: jnp.concatenate([c for c in T.free_coordinates(s)])), (state,), order=1,
                modes=("fwd", "rev"), eps=1e-6, atol=1e-6, rtol=1e-6)
    check_grads(jax.jit(T.base_wrench), (jnp.asarray(rng.normal(size=(9, 3))), jnp.asarray(rng.normal(size=(9, 6)))),
                order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-6, rtol=1e-6)
