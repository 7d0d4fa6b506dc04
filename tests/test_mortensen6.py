"""The Mortensen 6-DOF coupled variant (``neckjax.simulate.coupled``) against OpenSim 4.6 on the .osim.

References: tests/data/mortensen6/<case>.json (scenario; ``initial`` names independent
coordinates) and .npz (OpenSim 4.6 on the unmodified .osim: couplers kept, no coordinate locked
but the ground joint's, Table S1 inertias, clamping off; RungeKuttaMerson at accuracy 1e-9; all 24
rotation coordinates), written by tests/opensim/make_mortensen6_reference.py.
"""

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
from conftest import DATA

from neckjax.cli.commands import main
from neckjax.model.coupled import INDEPENDENT, coupling_matrix, load_coupled_model
from neckjax.params.tables import PARAMS_DIR, read_table
from neckjax.simulate.coupled import build_coupled_scenario, simulate_coupled

TRAJ_TOL = 1e-4  # rad, all 24 coordinates, every output sample (observed ~3e-7)


@pytest.fixture(scope="module")
def cm():
    return load_coupled_model()


@pytest.mark.parametrize("case", ["passive_posterior", pytest.param("rigid_lateral", marks=pytest.mark.slow)])
def test_trajectories_equal_opensim(cm, case):
    spec = json.loads((DATA / "mortensen6" / f"{case}.json").read_text())
    ref = np.load(DATA / "mortensen6" / f"{case}.npz")
    assert tuple(ref["coordinates"]) == cm.model.topology.coordinate_names
    sc, opt, _ = build_coupled_scenario(cm, spec)
    traj = simulate_coupled(cm, sc, dataclasses.replace(opt, rtol=1e-8, atol=1e-10))
    assert int(traj.result) == 0
    q = np.asarray(traj.q) @ np.asarray(cm.P).T
    err = np.abs(q - ref["q"]).max()
    print(f"mortensen6 {case}: max |q - q_opensim| = {err:.1e} rad over 24 coordinates "
          f"(motion range {np.ptp(ref['q'], axis=0).max():.2f} rad)")
    assert err < TRAJ_TOL
    assert np.ptp(ref["q"], axis=0).max() > 0.1


def test_coupling_matrix_is_the_osim_couplers(cm):
    full = cm.model.topology.coordinate_names
    assert cm.independent == INDEPENDENT and len(full) == 24
    P = np.asarray(cm.P)
    couplers = read_table(PARAMS_DIR / "couplers.csv", dict.fromkeys(
        ("constraint", "independent", "dependent", "function"), "str") | {"x": "float", "y": "float"})
    assert couplers["constraint"].nunique() == 18
    for _, rows in couplers.groupby("constraint"):
        d, i = full.index(rows["dependent"].iloc[0]), INDEPENDENT.index(rows["independent"].iloc[0])
        assert P[d, i] == pytest.approx(rows["y"].iloc[1] / rows["x"].iloc[1], rel=1e-15)
        assert np.count_nonzero(P[d]) == 1
    for k, n in enumerate(INDEPENDENT):
        np.testing.assert_array_equal(P[full.index(n)], np.eye(6)[k])


def test_nonlinear_or_chained_couplers_are_rejected():
    full = ("a", "b", "c")
    three = pd.DataFrame({"constraint": ["k"] * 3, "independent": ["a"] * 3, "dependent": ["b"] * 3,
                          "function": ["SimmSpline"] * 3, "x": [-1.0, 0.0, 1.0], "y": [-1.0, 0.0, 2.0]})
    with pytest.raises(ValueError, match="two-point"):
        coupling_matrix(three, full)
    chained = pd.DataFrame({"constraint": ["k", "k", "m", "m"], "independent": ["a", "a", "b", "b"],
                            "dependent": ["b", "b", "c", "c"], "function": ["SimmSpline"] * 4,
                            "x": [-1.0, 1.0] * 2, "y": [-0.5, 0.5] * 2})
    with pytest.raises(ValueError, match="driven by coupled"):
        coupling_matrix(chained, full)


def test_cli_variant_writes_all_coordinates_and_rejects_coupled_ones(tmp_path, cm, capsys):
    # the OpenSim case at the OpenSim test's tolerances: the command compiles no program of its own
    spec = json.loads((DATA / "mortensen6" / "passive_posterior.json").read_text())
    spec["solver"] = {"rtol": 1e-8, "atol": 1e-10}
    path = tmp_path / "s.json"
    path.write_text(json.dumps(spec))
    assert main(["simulate", str(path), "--out", str(tmp_path / "out"), "--variant", "mortensen6", "--quiet"]) == 0
    df = pd.read_csv(tmp_path / "out" / "trajectory.csv")
    names = cm.model.topology.coordinate_names
    assert list(df.columns) == ["time", *names, *[f"{n}_speed" for n in names]]
    P = np.asarray(cm.P)
    q = df[list(names)].to_numpy()
    np.testing.assert_allclose(q, q[:, [names.index(n) for n in INDEPENDENT]] @ P.T, rtol=0, atol=1e-15)
    spec["initial"] = {"aux5jnt_r3": 0.1}
    path.write_text(json.dumps(spec))
    assert main(["simulate", str(path), "--out", str(tmp_path / "bad"), "--variant", "mortensen6"]) == 2
    assert "coupled coordinate" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
