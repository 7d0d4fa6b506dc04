"""The fitter: targets, recovery of known factors, gradients vs finite differences, checkpoints and
resume, and bad input (one-line error, exit 2, no fitted.json)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from neckjax.cli.commands import main
from neckjax.fit import targets as T
from neckjax.fit.optimizer import CHECKPOINT_FILE, FitInterrupted, optimize
from neckjax.fit.problem import FitSettings, build_problem, factors_of, objective
from neckjax.model.build import scale_model
from neckjax.params.resources import PARAMS_DIR, example_path

ROOT = Path(__file__).resolve().parent.parent
# the Mattucci 2012 raw curves (GPL-3.0): the repository's data folder, not in the package
MATTUCCI = ROOT / "data" / "mattucci2012-quasistatic"
# the published Mattucci & Cronin 2015 table, with its citation
MC2015_TABLE = ROOT / "tests" / "data" / "literature" / "mattucci_cronin_2015.md"


def _quiet(*a):
    pass


def test_rate_target_formula(model, tmp_path):
    """The rate loss's model ratio is eq. 4 at the element's m_rate (natural log by default)."""
    p = tmp_path / "rate.csv"
    p.write_text("rate_mm_s,reference_rate_mm_s,ratio,elements\n100,1,1.2,C7C6\n1000,10,1.5,\n300,1,1.3,AF\n"
                 "300,1,1.3,ALL_C3C2\n")
    tg = T.read_rate_target(p, model)
    r = np.asarray(T.rate_ratios(model, tg, math.e))
    m = np.asarray(model.ligaments.m_rate)
    np.testing.assert_allclose(r[0], 1 + m * math.log(10), rtol=1e-14)  # 1 mm/s is below the threshold
    np.testing.assert_allclose(r[1], 1 + m * math.log(100), rtol=1e-14)
    assert [int(x) for x in tg.elements.sum(1)] == [10, 80, 12, 1]
    r10 = np.asarray(T.rate_ratios(model, tg, 10.0))
    np.testing.assert_allclose(r10[1], 1 + m * 2.0, rtol=1e-14)


def test_rate_fit_recovers_known_factor(tmp_path):
    """Synthetic ratios made with m_rate x 0.3 -> the fit returns 0.3."""
    from neckjax.model.build import load_model

    truth = scale_model(load_model(), {"m_rate": 0.3})
    m = float(truth.ligaments.m_rate[truth.topology.ligament_names.index("ALL_C7C6")])
    rows = [(v, 1.0, 1 + m * math.log(v / 10.0)) for v in (20.0, 100.0, 500.0)]
    p = tmp_path / "rate.csv"
    p.write_text("# synthetic: made from the model's own law\nrate_mm_s,reference_rate_mm_s,ratio,elements\n"
                 + "".join(f"{a},{b},{c!r},ALL_C7C6\n" for a, b, c in rows))
    pr = build_problem("rate", p, ["m_rate:ALL_C7C6"], log=_quiet)
    fitted, loss, hist, _ = optimize(pr, FitSettings(steps=60), log=_quiet)
    assert abs(fitted["m_rate:ALL_C7C6"] / 0.3 - 1) < 1e-6, fitted
    assert loss < 1e-14


def test_material_fit_recovers_known_factors(model, tmp_path):
    """Curves made by the element law with E_toe x0.8, toe_strain x1.2, E_lin x1.3 -> recovered."""
    truth = scale_model(model, {"E_toe:ALL": 0.8, "toe_strain:ALL": 1.2, "E_lin:ALL": 1.3})
    rows = []
    for j in ("C3C2", "C5C4", "T1C7"):
        e = f"ALL_{j}"
        k = model.topology.ligament_names.index(e)
        l0 = float(model.ligaments.rest_length[k])
        d = np.linspace(0.0, 0.8 * l0, 40)
        tg = T.MaterialTarget((e,), (e,), d[None], np.zeros((1, 40)), np.ones((1, 40)), "")
        F = np.asarray(T.material_forces(truth, tg))[0]
        rows += [(f"spec_{j}", e, di * 1e3, fi) for di, fi in zip(d, F)]
    p = tmp_path / "curves.csv"
    pd.DataFrame(rows, columns=["specimen", "element", "displacement_mm", "force_N"]).to_csv(p, index=False)
    pr = build_problem("material", p, ["E_toe:ALL", "toe_strain:ALL", "E_lin:ALL"], log=_quiet)
    fitted, loss, _, _ = optimize(pr, FitSettings(steps=200), log=_quiet)
    for key, want in (("E_toe:ALL", 0.8), ("toe_strain:ALL", 1.2), ("E_lin:ALL", 1.3)):
        assert abs(fitted[key] / want - 1) < 1e-5, fitted


def test_mattucci_specimens_map_onto_elements(model):
    """Every Mattucci specimen (not excluded) maps onto its level's element; mm -> m."""
    tg = T.read_material_target(MATTUCCI, model)
    assert len(tg.specimens) > 40
    assert not any("(x)" in s for s in tg.specimens)
    assert {e.split("_")[0] for e in tg.elements} == {"ALL", "PLL", "LF", "CL", "ISL"}
    k = tg.specimens.index("ALL/C080686_C2-C3")
    assert tg.elements[k] == "ALL_C3C2"
    raw = np.loadtxt(MATTUCCI / "ALL" / "no-failure" / "C080686_C2-C3.csv", delimiter=",")
    n = int(tg.mask[k].sum())
    np.testing.assert_array_equal(tg.displacement[k, :n], raw[:, 0] * 1e-3)
    np.testing.assert_array_equal(tg.force[k, :n], raw[:, 1])
    cl = [e for s, e in zip(tg.specimens, tg.elements) if s.startswith("CL/") and "_B_" in s]
    assert cl and all(e.endswith("_L") for e in cl)


def test_characteristic_curve_parameters_match_the_literature_table():
    """params/mattucci_cronin_2015.csv is the published table (tests/data/literature, toe and
    linear columns), number for number; the curve is the published formula on each region."""
    df = pd.read_csv(PARAMS_DIR / "mattucci_cronin_2015.csv", comment="#").set_index("ligament")
    rows = [ln for ln in MC2015_TABLE.read_text().splitlines()
            if ln.startswith("| ") and ln.split("|")[1].strip() in T.MATTUCCI_GROUPS]
    assert len(rows) == 5
    for ln in rows:
        cells = [c.strip().replace("\u2212", "-") for c in ln.strip("|").split("|")]
        lig, vals = cells[0], [float(c) for c in cells[1:8]]
        np.testing.assert_array_equal(df.loc[lig, list(T.MC2015_COLUMNS[1:])].to_numpy(float), vals)
        row = df.loc[lig]
        d, F = T.characteristic_curve(row)
        toe = d <= row["d_toe_mm"]
        np.testing.assert_allclose(F[toe], row["C3"] * np.expm1(row["C4"] * d[toe]) * d[toe] ** row["m"], rtol=1e-14)
        np.testing.assert_allclose(F[~toe], row["F_D_N"] + row["C5_N_per_mm"] * (d[~toe] - row["d_toe_mm"]),
                                   rtol=1e-14)
        assert d[-1] == row["d_lin_mm"]


def test_fsu_moment_is_tension_times_length_derivative(model, tmp_path):
    """Eq. 10 moment of a unit = sum F dl/dtheta, checked against central differences of the
    lengths; only the unit's ligaments (no LN) count."""
    from neckjax.kinematics.chain import ligament_lengths

    p = tmp_path / "fsu.csv"
    p.write_text("unit,coordinate,rotation_deg,moment_Nm\nC5C4,aux5jnt_r3,8,1.0\nC2C0,aux1jnt_r3,-15,-1.0\n"
                 "C2C0,yaw1,12,1.0\n")
    tg = T.read_fsu_target(p, model)
    M = np.asarray(jax.jit(lambda m: T.fsu_moments(m, tg))(model))
    L = model.ligaments
    lengths = jax.jit(lambda x: ligament_lengths(model, x))  # one program, not operation by operation
    for k in range(3):
        e = np.eye(model.topology.n_dof)[tg.coordinate[k]]
        th, h = tg.rotation[k], 1e-6
        lp, lm, l0 = (np.asarray(lengths(jnp.asarray(e * x))) for x in (th + h, th - h, th))
        F = np.asarray(T.force_length(l0, L.rest_length, L.area, L.toe_strain, L.E_toe, L.E_lin))
        want = np.sum(tg.elements[k] * F * (lp - lm) / (2 * h))
        assert abs(M[k] - want) <= 1e-7 * abs(want) + 1e-12, (k, M[k], want)
    assert np.sign(M[0]) == np.sign(tg.rotation[0])  # the ligaments resist the rotation
    assert tg.elements[1][[n.startswith("LN_") for n in model.topology.ligament_names]].sum() == 0


def _row(step, loss, evaluations=1, grad_norm=1.0):
    return dict(start=0, step=step, loss=loss, grad_norm=grad_norm, evaluations=evaluations)


def test_stop_reason():
    """A start stops at the step limit, gtol, ftol, a non-finite loss, or after stall_steps steps
    in a row without progress (relative decrease below stall_rtol, or an exhausted line search);
    a step with progress in between resets the count."""
    from neckjax.fit.optimizer import LINESEARCH_STEPS, stop_reason

    st = FitSettings(steps=10)
    assert stop_reason(st, [_row(0, 1.0), _row(1, 0.5)]) == ""
    assert stop_reason(st, [_row(0, 1.0), _row(1, 1e-13)]).startswith("loss below ftol")
    assert stop_reason(st, [_row(0, 1.0), _row(1, 0.5, grad_norm=1e-10)]).startswith("gradient norm below")
    assert stop_reason(st, [_row(0, float("nan"))]) == "non-finite loss"
    assert stop_reason(st, [_row(k, 2.0 ** -k) for k in range(10)]) == "step limit 10"
    flat = [_row(0, 1.0), _row(1, 1e-3), _row(2, 1e-3 * (1 - 1e-8)), _row(3, 1e-3 * (1 - 2e-8))]
    assert stop_reason(st, flat[:3]) == ""  # one flat step is not yet a stall
    assert stop_reason(st, flat).startswith("stalled")
    assert stop_reason(st, flat[:3] + [_row(3, 1e-4)]) == ""  # progress resets it
    # a line search that used every trial counts as no progress, even with a small decrease
    ls = [_row(0, 1.0), _row(1, 0.5, LINESEARCH_STEPS), _row(2, 0.49, LINESEARCH_STEPS)]
    assert stop_reason(st, ls).startswith("stalled")
    assert stop_reason(FitSettings(steps=10, optimizer="adam"), ls) == ""
    assert stop_reason(FitSettings(steps=10, stall_steps=3), flat) == ""


def test_fit_resume_equals_uninterrupted(tmp_path):
    """Interrupt after 3 steps, resume from the checkpoint: same history and result, bit for bit."""
    tgt = ROOT / "fits" / "data" / "rate_c6c7_shear.csv"
    st = FitSettings(steps=12, starts=2)
    pr = build_problem("rate", tgt, ["m_rate"], log=_quiet)
    want, wloss, whist, _ = optimize(pr, st, tmp_path / "a", log=_quiet)

    def stop(start, step, loss):
        if start == 0 and step == 2:
            raise FitInterrupted

    with pytest.raises(FitInterrupted):
        optimize(pr, st, tmp_path / "b", log=_quiet, callback=stop)
    with np.load(tmp_path / "b" / CHECKPOINT_FILE) as ck:  # the checkpoint: one file
        assert len(json.loads(ck["history_json"].tobytes())) == 3
    got, gloss, ghist, _ = optimize(pr, st, tmp_path / "b", resume=True, log=_quiet)
    assert got == want and gloss == wloss
    pd.testing.assert_frame_equal(pd.DataFrame(ghist).drop(columns="step_s"),
                                  pd.DataFrame(whist).drop(columns="step_s"))


def test_fit_cli_writes_results_and_resumes(tmp_path, capsys):
    """`python -m neckjax fit` on the rate data: outputs, report, provenance; --resume of a
    finished fit is refused, of an interrupted one continues."""
    out = tmp_path / "fit"
    tgt = ROOT / "fits" / "data" / "rate_c6c7_shear.csv"
    assert main(["fit", "--target", str(tgt), "--fit", "m_rate", "--out", str(out), "--quiet"]) == 0
    fitted = json.loads((out / "fitted.json").read_text())
    # the stored fit of the same data (fits/rate-c6c7-shear, the same settings): the same minimum
    stored = json.loads((ROOT / "fits" / "rate-c6c7-shear" / "fitted.json").read_text())
    assert set(fitted) == set(stored) == {"m_rate", "loss"}
    # measured: equal bit for bit; 1e-9 leaves room for round-off of another JAX or BLAS
    assert abs(fitted["m_rate"] / stored["m_rate"] - 1) < 1e-9 and abs(fitted["loss"] / stored["loss"] - 1) < 1e-9
    for f in ("history.csv", "report.md", "provenance.json", "loss.png", "fit.png"):
        assert (out / f).is_file(), f
    assert not (out / "checkpoint").exists()
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["inputs"]["target"]["sha256"] and prov["versions"]["jax"]
    assert main(["fit", "--target", str(tgt), "--fit", "m_rate", "--out", str(out), "--quiet"]) == 2
    assert "finished fit" in capsys.readouterr().err


@pytest.mark.parametrize("case", ["unknown_key", "key_not_for_kind", "columns", "nan", "empty", "unsorted"])
def test_fit_bad_input(case, tmp_path, capsys):
    out = tmp_path / "out"
    scen = example_path("posterior_impact")
    args = {"unknown_key": ["--target", str(ROOT / "fits" / "data" / "rate_c6c7_shear.csv"), "--fit", "m_rat"],
            "key_not_for_kind": ["--target", str(ROOT / "fits" / "data" / "rate_c6c7_shear.csv"), "--fit", "F0"]}
    if case in ("columns", "nan", "unsorted"):
        t = np.linspace(0, 0.3, 7)
        df = pd.DataFrame({"time": t, "aux1jnt_r3": 0.1 * t, "pitch2": 0.0 * t})
        if case == "columns":
            df = df.rename(columns={"pitch2": "not_a_coordinate"})
        if case == "nan":
            df.loc[3, "aux1jnt_r3"] = np.nan
        if case == "unsorted":
            df.loc[3, "time"] = 0.01
        p = tmp_path / "target.csv"
        df.to_csv(p, index=False)
        args[case] = ["--scenario", str(scen), "--target", str(p), "--fit", "m_rate"]
    if case == "empty":
        d = tmp_path / "curves" / "ALL" / "no-failure"
        d.mkdir(parents=True)
        (d / "D1_C3-C4.csv").write_text("0,0\n")
        args[case] = ["--target", str(tmp_path / "curves"), "--fit", "E_lin:ALL"]
    assert main(["fit", *args[case], "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0], err
    want = {"unknown_key": "m_rat", "key_not_for_kind": "does not act", "columns": "not_a_coordinate",
            "nan": "row 4", "empty": "empty curve", "unsorted": "row 4"}[case]
    assert want in err[0], err
    assert not out.exists()


def write_recovery_files(d, t_end=None, head=True):
    """A posterior impact simulated with m_rate x0.5 and E_lin:AF x1.3 (the 'measured'
    trajectory, ``d/measured/trajectory.csv``), written by the simulate command, and the same
    scenario without the factors (``d/scenario.json``); ``t_end``: a shorter impact; ``head=False``:
    without the head tables (``--no-head``), which a kinematics target does not read."""
    spec = json.loads((example_path("posterior_impact")).read_text())
    if t_end is not None:
        spec["t_end"] = t_end
    (d / "scenario.json").write_text(json.dumps(spec))
    truth = dict(spec, scale={"m_rate": 0.5, "E_lin:AF": 1.3})
    (d / "truth.json").write_text(json.dumps(truth))
    assert main(["simulate", str(d / "truth.json"), "--out", str(d / "measured"), "--quiet",
                 *([] if head else ["--no-head"])]) == 0
    return d


@pytest.fixture(scope="module")
def recovery_files(tmp_path_factory):
    """The whole 300 ms recovery case (:func:`write_recovery_files`)."""
    return write_recovery_files(tmp_path_factory.mktemp("recovery"))


def initial_loss_program(pr, settings):
    """The loss of z evaluated with the program build_problem compiled for the initial loss (jax.jit
    of the same function) on the scaled model: one forward program for the differences."""
    loss_at = jax.jit(pr.loss)
    model_at = jax.jit(lambda z: scale_model(pr.base, dict(zip(pr.keys, factors_of(z, settings)))))
    return lambda z: loss_at(model_at(jnp.asarray(z)))


def fourth_order_difference(f, x, h):
    """Central differences of order h^4 along each axis: (-f(x+2h) + 8f(x+h) - 8f(x-h) + f(x-2h)) / 12h."""
    out = []
    for e in np.eye(len(x)):
        fp2, fp1, fm1, fm2 = (float(f(x + c * h * e)) for c in (2, 1, -1, -2))
        out.append((-fp2 + 8 * fp1 - 8 * fm1 + fm2) / (12 * h))
    return np.array(out)


@pytest.mark.parametrize("t_end, per_key", [(0.06, False), pytest.param(0.3, True, marks=pytest.mark.slow)])
def test_kinematics_gradient_equals_central_differences(t_end, per_key, tmp_path):
    """The fitter's gradient (reverse mode through the solve) against central differences of the
    same loss, float64: within 1e-5 relative. The default run fits a 60 ms impact (the first 30 ms
    of the load; the references are causal, so a shorter window is the same check) along one
    direction that moves every key (four solves instead of twelve); the slow tier all 300 ms, key
    by key. C1-smooth ligament law (the
    exact law's kinks sit at the rest lengths, where the neutral posture puts every element, and
    make the derivative of the discrete solution ill-defined) and a tight tolerance, so that the
    differences are not drowned by the adaptive solver's noise (~rtol / h; h = 2e-4, where the
    fourth-order truncation error of this C2 loss is ~1e-6): rtol 1e-10 in the default run
    (noise ~5e-7; measured gap 4e-7), 1e-12 in the slow one. The differences evaluate the loss
    with the program build_problem compiled for the initial loss."""
    d = write_recovery_files(tmp_path, t_end, head=False)
    spec = json.loads((d / "scenario.json").read_text())
    spec["model"]["smooth_ligaments"] = True
    tol = 1e-12 if per_key else 1e-10
    spec["solver"] = {"rtol": tol, "atol": tol / 100, "max_steps": 200000}
    (tmp_path / "scenario_smooth.json").write_text(json.dumps(spec))
    pr = build_problem("kinematics", d / "measured" / "trajectory.csv", ["m_rate", "E_lin:AF", "F0:SCM"],
                       tmp_path / "scenario_smooth.json", log=_quiet)
    settings = FitSettings()
    z0 = jnp.array([0.05, -0.05, 0.02])
    g = np.asarray(jax.jit(jax.grad(objective(pr, settings)))(z0))
    assert np.all(np.abs(g) > 0), g  # every key moves the loss in this window
    f = initial_loss_program(pr, settings)
    if per_key:
        fd = fourth_order_difference(f, z0, 2e-4)
        np.testing.assert_allclose(g, fd, rtol=1e-5)
    else:
        v = np.array([0.6, -0.5, 0.62]) / np.linalg.norm([0.6, -0.5, 0.62])
        fd = fourth_order_difference(lambda s: f(z0 + s[0] * v), np.zeros(1), 2e-4)[0]
        print("gradient", g, "directional derivative: reverse mode", g @ v, "differences", fd)
        np.testing.assert_allclose(g @ v, fd, rtol=1e-5)


@pytest.mark.slow  # ten L-BFGS steps through 300 ms impacts (~10 min on two cores)
def test_kinematics_recovery_from_the_command_line(recovery_files, capsys):
    """Must-show: fit m_rate and E_lin:AF from all factors 1 to the trajectory simulated with
    x0.5 and x1.3 -> both recovered within 2 % (measured: better than 1e-4)."""
    d = recovery_files
    out = d / "fit"
    assert main(["fit", "--scenario", str(d / "scenario.json"), "--target", str(d / "measured" / "trajectory.csv"),
                 "--fit", "m_rate,E_lin:AF", "--out", str(out), "--steps", "15", "--quiet"]) == 0
    fitted = json.loads((out / "fitted.json").read_text())
    assert abs(fitted["m_rate"] / 0.5 - 1) < 0.02, fitted
    assert abs(fitted["E_lin:AF"] / 1.3 - 1) < 0.02, fitted
    assert fitted["loss"] < 1e-8
    # it stopped by itself at the noise floor, not at the step limit, and says why
    h = pd.read_csv(out / "history.csv", keep_default_na=False)
    assert len(h) < 15 and h["stop"].iloc[-1].startswith(("stalled", "gradient", "loss below")), h["stop"].iloc[-1]
    assert (h["stop"].iloc[:-1] == "").all()
    assert "stopped because" in (out / "report.md").read_text()
