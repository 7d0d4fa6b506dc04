"""python -m neckjax simulate: outputs, batches, and bad input (one line, non-zero, nothing written)."""

import json

import numpy as np
import pandas as pd
import pytest

from neckjax.cli.commands import main
from neckjax.params.resources import example_path

EXAMPLE = json.loads(example_path("posterior_impact").read_text())


def short(**changes):
    s = json.loads(json.dumps(EXAMPLE))
    s.update(t_end=0.02, output_dt=0.002)
    s.update(changes)
    return s


def run(tmp_path, capsys, spec, *flags):
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(spec))
    code = main(["simulate", str(path), "--out", str(tmp_path / "out"), "--quiet", *flags])
    out, err = capsys.readouterr()
    return code, out, err


def test_single_scenario_writes_trajectory(tmp_path, capsys, model):
    code, out, err = run(tmp_path, capsys, short())
    assert code == 0, err
    df = pd.read_csv(tmp_path / "out" / "trajectory.csv")
    names = model.topology.coordinate_names
    assert list(df.columns) == ["time", *names, *[f"{n}_speed" for n in names]]
    np.testing.assert_allclose(df["time"], np.linspace(0, 0.02, 11))
    assert np.all(np.isfinite(df.values))
    # the head tables (neckjax.analysis.head), by default: a row per output sample, one of peaks
    for table, rows in (("head.csv", 11), ("injury.csv", 1)):
        h = pd.read_csv(tmp_path / "out" / table)
        assert len(h) == rows and np.all(np.isfinite(h.select_dtypes("number").values)), table


def test_batch_writes_one_trajectory_per_run(tmp_path, capsys):
    a = short(name="a")
    b = short(name="b", scale={"m_rate": 0.5, "E_lin:ALL": 1.2, "F0:SCM": 0.8})
    c = short(name="c", model={"muscles": "none", "ligaments": True})
    code, out, err = run(tmp_path, capsys, [a, b, c], "--no-head")  # head tables: checked in the single-run test
    assert code == 0, err
    runs = pd.read_csv(tmp_path / "out" / "runs.csv")
    assert list(runs["name"]) == ["a", "b", "c"]
    ta, tb = (pd.read_csv(tmp_path / "out" / n / "trajectory.csv") for n in "ab")
    assert not np.allclose(ta.values, tb.values)  # the scale factors were applied


def _bad_load(**kw):
    s = short()
    s["load"] = {**s["load"], **kw}
    return s


@pytest.mark.parametrize("spec, message", [
    (_bad_load(body="femur"), "unknown body"),
    (short(activation={"default": 0.05, "bogus_muscle": 0.2}), "unknown muscle"),
    (short(initial={"pitch7": 0.1}), "unknown coordinate"),
    (short(locked=["pitch7"]), "unknown coordinate"),
    (short(scale={"E_lin:XYZ": 1.2}), "unknown scale key"),
    (short(scale={"stiffness": 1.2}), "unknown scale key"),
    (_bad_load(t=[0.03, 0.02], force=[[1, 0, 0], [2, 0, 0]]), "must be increasing"),
    (_bad_load(t=[0.03, float("nan")], force=[[1, 0, 0], [2, 0, 0]]), "load.t[1]: must be a finite number, got nan"),
    (short(t_end=-0.3), "t_end: must be positive, got -0.3"),
    (short(model={"muscles": "elastic"}),
     "model.muscles: must be one of 'none', 'rigid' or 'compliant', got 'elastic'"),
    (short(activation={"default": 1.5}), "activation.default: must be <= 1, got 1.5"),
    (short(unknown_field=1), "unknown field"),
])
def test_bad_scenarios(tmp_path, capsys, spec, message):
    code, out, err = run(tmp_path, capsys, spec)
    assert code == 2, err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_bad_json_and_missing_file(tmp_path, capsys):
    (tmp_path / "s.json").write_text("{not json")
    assert main(["simulate", str(tmp_path / "s.json"), "--out", str(tmp_path / "o")]) == 2
    assert main(["simulate", str(tmp_path / "missing.json"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "not valid JSON" in err and "no such file" in err
    assert not (tmp_path / "o").exists()


def test_failed_run_writes_nothing(tmp_path, capsys):
    spec = short()
    code, out, err = run(tmp_path, capsys, [dict(spec, name="ok"), dict(spec, name="bad", solver={"max_steps": 5})])
    assert code == 2 and "run 'bad'" in err and "step limit" in err and "nothing written" in err
    assert not (tmp_path / "out").exists()
