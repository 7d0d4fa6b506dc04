"""Calibration against volunteers: the reflex activation law, the activation scale keys, and the
fitter's ``nbdl`` target (its head channels against ``validate nbdl``'s, its gradient against
central differences), on the first 100 ms of one NBDL volunteer."""

import json

import jax
import numpy as np
import pandas as pd
import pytest
from conftest import REPO

from neckjax.model.build import load_model, scale_model
from neckjax.simulate.ode import muscle_activation
from neckjax.study.validate import T1_FILTER_HZ, lowpass, read_subject, run_specs

SUBJECT = REPO / "data" / "nbdl-15g-frontal" / "subjects" / "PID1636.csv"
REFLEX = {"activation": {"default": 0.6, "SCM": 0.2}, "latency": 0.02, "rise": 0.01}
FAST_REFLEX = {"activation": {"default": 0.6}, "latency": 0.0, "rise": 0.01}  # acts within 80 ms


@pytest.fixture(scope="module")
def model():
    return load_model()


@pytest.fixture(scope="module")
def short_subject(tmp_path_factory):
    """The volunteer's first 100 ms (the pulse starts near 55 ms)."""
    d = pd.read_csv(SUBJECT)
    f = tmp_path_factory.mktemp("nbdl") / "PID1636.csv"
    d[d.time_ms <= 100.0].to_csv(f, index=False)
    return f


def test_reflex_onset_and_activation_law(model, short_subject):
    vals = read_subject(short_subject)
    (sc, _, _), = run_specs(model, [short_subject], [vals], {"reflex": REFLEX})
    # the trigger from the data: the low-passed T1 acceleration's magnitude reaches 1 g
    t = vals.time_ms.to_numpy() * 1e-3
    acc = np.hypot(*(lowpass(vals[c].to_numpy(), 5e-4, T1_FILTER_HZ) for c in ("t1_x_acc_g", "t1_z_acc_g")))
    trigger = t[np.argmax(acc >= 1.0)]
    assert 0.04 < trigger < 0.07
    onset = float(sc.reflex_onset)
    assert onset == pytest.approx(trigger + 0.02, abs=1e-12)
    scm = np.array([g == "SCM" for g in model.topology.muscle_groups])
    level = np.where(scm, 0.2, 0.6)
    assert np.allclose(muscle_activation(model, sc, onset - 1e-3), 0.01, rtol=1e-12)
    a = muscle_activation(model, sc, onset + 0.01)
    assert np.allclose(a, 0.01 + (level - 0.01) * (1 - np.exp(-1.0)), rtol=1e-12)
    # the scale keys: "activation" on the baseline, "reflex" on the reflex level; at most 1
    m2 = scale_model(model, {"activation": 3.0, "reflex:SCM": 2.0, "reflex": 2.0})
    assert np.allclose(muscle_activation(m2, sc, 0.0), 0.03, rtol=1e-12)
    assert np.allclose(muscle_activation(m2, sc, 10.0), np.where(scm, 0.8, 1.0), rtol=1e-9)


@pytest.mark.parametrize("reflex, message", [
    ({"activation": {"nope": 0.5}, "latency": 0.02}, "unknown muscle or muscle group 'nope'"),
    ({"activation": {"default": 0.5}, "latency": 0.02, "trigger_g": 80.0}, "never reaches trigger_g = 80 g"),
    ({"activation": {"default": 1.5}, "latency": 0.02}, "must be <= 1, got 1.5"),
])
def test_bad_reflex_is_an_error(model, short_subject, reflex, message):
    vals = read_subject(short_subject)
    with pytest.raises(ValueError, match=message):
        run_specs(model, [short_subject], [vals], {"reflex": reflex})


def test_reflex_without_torso_starts_at_the_run_start(model):
    from neckjax.simulate.scenario import build_scenario

    sc, _, _ = build_scenario(model, {"reflex": {"activation": {"default": 0.5}, "latency": 0.015}, "t_end": 0.02})
    assert float(sc.reflex_onset) == pytest.approx(0.015)


def test_nbdl_channels_equal_validate_head_table(model, short_subject):
    """The fitter's head channels (pose only) against ``validate nbdl``'s head.csv columns (the
    jvp path of neckjax.analysis.head), on one trajectory."""
    from neckjax.analysis.head import head_samples
    from neckjax.fit.targets import NBDL_FIT_CHANNELS, nbdl_channels
    from neckjax.simulate.ode import simulate
    from neckjax.study.validate import nbdl_head_table

    vals = read_subject(short_subject)
    (sc, opt, scale), = run_specs(model, [short_subject], [vals], {"reflex": REFLEX})
    m = scale_model(model, scale)
    tr = simulate(m, sc, opt)
    head = nbdl_head_table(vals.time_ms.to_numpy(), head_samples(m, sc, opt, tr.ts, tr.q, tr.u, tr.fiber))
    y = np.asarray(jax.jit(nbdl_channels)(m, sc, tr.ts, tr.q))
    for k, c in enumerate(NBDL_FIT_CHANNELS):
        ref = head[c].to_numpy()
        assert np.abs(ref).max() > 1.0  # the head has moved: rotation in deg, displacement in mm
        np.testing.assert_allclose(y[:, k], ref, rtol=0, atol=1e-10 * np.abs(ref).max())


@pytest.mark.slow  # about 110 s on two cores: the replay gradient's compilation and five tight solves
def test_nbdl_loss_gradient_equals_central_differences(tmp_path):
    """The fitter's gradient of the nbdl loss (three head channels, the reflex on) against fourth-order
    central differences along one direction that moves both keys, within 1e-5 relative: the first
    80 ms of the volunteer (the reflex without latency), the C1-smooth ligament law and a tight
    tolerance, as in test_fit's kinematics gradient check."""
    from neckjax.fit.problem import FitSettings, build_problem, objective
    from test_fit import fourth_order_difference, initial_loss_program

    d = pd.read_csv(SUBJECT)
    short_subject = tmp_path / "PID1636.csv"
    d[d.time_ms <= 80.0].to_csv(short_subject, index=False)
    scen = tmp_path / "scenario.json"
    scen.write_text(json.dumps({"reflex": FAST_REFLEX, "model": {"smooth_ligaments": True},
                                "solver": {"rtol": 1e-12, "atol": 1e-14, "max_steps": 200000}}))
    pr = build_problem("nbdl", [str(short_subject)], ["reflex", "E_lin"], str(scen),
                       channels=["head_y_rot_deg", "head_x_disp_mm", "head_z_disp_mm"], log=lambda *a: None)
    settings = FitSettings()
    z0 = np.array([0.05, -0.05])
    g = np.asarray(jax.jit(jax.grad(objective(pr, settings)))(z0))
    assert np.all(np.abs(g) > 0), g
    v = np.array([0.6, -0.8])
    f = initial_loss_program(pr, settings)
    fd = fourth_order_difference(lambda s: f(z0 + s[0] * v), np.zeros(1), 2e-4)[0]
    np.testing.assert_allclose(g @ v, fd, rtol=1e-5)


def test_study_takes_a_calibrations_scale_and_refuses_its_model_options(tmp_path):
    from neckjax.cli.commands import calibration_scale
    from neckjax.core.errors import CommandError

    (tmp_path / "scenario.json").write_text(json.dumps({"reflex": REFLEX, "scale": {"E_lin": 2.0, "m_rate": 0.5}}))
    said = []
    assert calibration_scale(tmp_path, said.append) == {"E_lin": 2.0, "m_rate": 0.5}
    assert len(said) == 1 and "reflex do not" in said[0]
    (tmp_path / "scenario.json").write_text(json.dumps({"model": {"bushings": True}}))
    with pytest.raises(CommandError, match="the calibration sets bushings"):
        calibration_scale(tmp_path, said.append)
