"""import-osim and pose-analysis from the command line, good and bad input."""

import json
import shutil
import warnings

import jax
import numpy as np
import pandas as pd
import pytest
from conftest import OSIM

from neckjax.cli.commands import main
from neckjax.kinematics import chain as K
from neckjax.params import resources
from neckjax.params.osim import sha256

PARAMS = resources.PARAMS_DIR
GENERATED = ["bodies", "bodies_osim", "joints", "coordinates", "muscles", "muscle_path_points", "bushings", "couplers"]


def run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_import_osim_reproduces_params(tmp_path, capsys):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        code, out, err = run(["import-osim", OSIM, "--out", tmp_path], capsys)
    assert code == 0, err
    flagged = sorted(str(x.message).split()[4] for x in w if "triangle inequality" in str(x.message))
    assert flagged == ["cerv4", "cerv5", "cerv6"]
    for stem in GENERATED:
        new = pd.read_csv(tmp_path / f"{stem}.csv")
        old = pd.read_csv(PARAMS / f"{stem}.csv")
        pd.testing.assert_frame_equal(new, old, check_exact=False, rtol=0, atol=1e-15)
    src = json.loads((tmp_path / "source.json").read_text())
    assert src["sha256"] == sha256(OSIM) == json.loads((PARAMS / "source.json").read_text())["sha256"]
    assert src["sha256"] in (PARAMS / "README.md").read_text()


def test_import_osim_tables_content():
    m = pd.read_csv(PARAMS / "muscles.csv")
    assert len(m) == 72 and m["group"].nunique() == 14
    b = pd.read_csv(PARAMS / "bodies.csv").set_index("body")
    assert b.loc["skull", "mass_kg"] == 4.30 and abs(b.loc["skull", "Izz_kgm2"] - 226.1e-4) < 1e-15
    assert abs(b.loc["cerv7", "Iyy_kgm2"] - 26.0e-4) < 1e-15  # SI axis -> y
    c = pd.read_csv(PARAMS / "coordinates.csv")
    assert set(c["coordinate"]) >= {"pitch2", "roll2", "yaw2", "yaw1", "aux1jnt_r3"}


@pytest.mark.parametrize("content", ["<OpenSimDocument><Model name='x'>", "not xml at all", "<Other/>"])
def test_import_osim_malformed(tmp_path, capsys, content):
    bad = tmp_path / "bad.osim"
    bad.write_text(content)
    out = tmp_path / "out"
    code, _, err = run(["import-osim", bad, "--out", out], capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "error" in err and "Traceback" not in err
    assert not out.exists()


def test_import_osim_missing_file(tmp_path, capsys):
    code, _, err = run(["import-osim", tmp_path / "none.osim", "--out", tmp_path / "o"], capsys)
    assert code == 2 and "no such file" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_pose_analysis(tmp_path, capsys, model):
    rng = np.random.default_rng(1)
    names = model.topology.coordinate_names
    q = rng.uniform(-0.2, 0.2, (7, len(names)))
    poses = pd.DataFrame(q, columns=names).drop(columns=["yaw2"])  # a missing coordinate is 0
    poses["pitch2_speed"] = 1.5
    poses.to_csv(tmp_path / "poses.csv", index=False)
    code, out, err = run(["pose-analysis", tmp_path / "poses.csv", "--out", tmp_path / "res.csv"], capsys)
    assert code == 0, err
    res = pd.read_csv(tmp_path / "res.csv")
    assert len(res) == 7
    t = model.topology
    expected_cols = ([f"{m}_length" for m in t.muscle_names] + [f"{m}_speed" for m in t.muscle_names]
                     + [f"{lig}_length" for lig in t.ligament_names] + ["skull_com_x", "skull_com_y", "skull_com_z"]
                     + [f"{m}_moment_arm_{c}" for m in t.muscle_names for c in names])
    assert list(res.columns) == expected_cols
    q[:, names.index("yaw2")] = 0.0
    u = np.zeros_like(q)
    u[:, names.index("pitch2")] = 1.5
    # one program, not operation by operation
    L, V, Ll, com, r = jax.jit(lambda x, v: (*K.muscle_lengths_and_speeds(model, x, v), K.ligament_lengths(model, x),
                                             K.skull_com(model, x), K.muscle_moment_arms(model, x)))(q[3], u[3])
    np.testing.assert_allclose(res.loc[3, [f"{m}_length" for m in t.muscle_names]].values.astype(float), L, rtol=0, atol=1e-15)
    np.testing.assert_allclose(res.loc[3, [f"{m}_speed" for m in t.muscle_names]].values.astype(float), V, rtol=0, atol=1e-15)
    np.testing.assert_allclose(res.loc[3, [f"{x}_length" for x in t.ligament_names]].values.astype(float),
                               Ll, rtol=0, atol=1e-15)
    np.testing.assert_allclose(res.loc[3, ["skull_com_x", "skull_com_y", "skull_com_z"]].values.astype(float),
                               com, rtol=0, atol=1e-15)
    np.testing.assert_allclose(res.loc[3, "stern_mast_moment_arm_aux1jnt_r3"], r[t.muscle_index("stern_mast"), -1], atol=1e-15)


@pytest.mark.parametrize("csv, message", [
    ("pitch2,bogus\n0.1,0.2\n", "unknown coordinate"),
    ("pitch2,yaw1\n0.1,abc\n", "row 1"),
    ("pitch2\n0.1\nnan\n", "row 2"),
    ("pitch2\n", "no poses"),
])
def test_pose_analysis_bad_poses(tmp_path, capsys, csv, message):
    (tmp_path / "poses.csv").write_text(csv)
    code, _, err = run(["pose-analysis", tmp_path / "poses.csv", "--out", tmp_path / "res.csv"], capsys)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "res.csv").exists()


def _params_copy(tmp_path):
    d = tmp_path / "params"
    shutil.copytree(PARAMS, d)
    return d


@pytest.mark.parametrize("table, edit, message", [
    ("muscles", lambda df: df.drop(columns=["tendon_slack_length_m"]), "missing column"),
    ("ligaments", lambda df: df.assign(area_mm2=df["area_mm2"].where(df.index != 4, -1.0)), "must be positive"),
    ("ligaments", lambda df: df.assign(E_lin_MPa=df["E_lin_MPa"].where(df.index != 7, -2.0)), "must be positive"),
    ("bodies", lambda df: df.assign(mass_kg=df["mass_kg"].astype(str).where(df.index != 2, "heavy")), "not a finite number"),
    ("muscle_path_points", lambda df: df.assign(body=df["body"].where(df.index != 0, "femur")), "unknown body"),
])
def test_pose_analysis_bad_params(tmp_path, capsys, table, edit, message):
    d = _params_copy(tmp_path)
    df = pd.read_csv(d / f"{table}.csv", comment="#")
    edit(df).to_csv(d / f"{table}.csv", index=False)
    (tmp_path / "poses.csv").write_text("pitch2\n0.1\n")
    code, _, err = run(["pose-analysis", tmp_path / "poses.csv", "--out", tmp_path / "res.csv", "--params", d], capsys)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "res.csv").exists()


def test_help_exits_cleanly(capsys):
    for cmd in (["--help"], ["import-osim", "--help"], ["pose-analysis", "--help"]):
        with pytest.raises(SystemExit) as e:
            main(cmd)
        assert e.value.code == 0
