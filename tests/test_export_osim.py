"""export-osim: the exported OpenSim model equals the neckjax model.

Reference (no OpenSim needed): tests/data/export/<case>.json, a scenario whose "scale" was
applied before the export, and .npz, what OpenSim 4.6 computed on the exported file (ligament
and muscle lengths at random poses; the trajectory, RungeKuttaMerson at accuracy 1e-9), written
by tests/opensim/make_export_reference.py. The tests marked ``opensim`` export afresh and read the
file back in OpenSim, both in processes of their own (tests/opensim/read_exported.py); they are
skipped without the opensim extra.
"""

import dataclasses
import importlib.util
import json
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import DATA, REPO

from neckjax.cli.commands import main
from neckjax.kinematics import chain as K
from neckjax.model.build import scale_model
from neckjax.simulate.ode import simulate
from neckjax.simulate.scenario import build_scenario

CASES = ("passive_posterior_ligaments", "rigid_posterior_ligaments")  # the first is exported afresh below
# OpenSim runs only in subprocesses: the test session never imports it (its libraries and JAX's
# in one process are not a combination these tests should depend on).
# An installed OpenSim is a regular package; the folder tests/opensim (the cross-check scripts) is
# seen as a namespace package named "opensim" when tests/ is on sys.path, so the origin is checked.
_OPENSIM = importlib.util.find_spec("opensim")
needs_opensim = pytest.mark.skipif(
    _OPENSIM is None or _OPENSIM.origin is None, reason="needs the opensim extra"
)
LENGTH_TOL = 1e-12  # m: the same straight lines between the same points (observed ~1e-16)
TRAJ_TOL = 1e-4  # rad, every coordinate and output sample (observed ~4e-7)


def _case(model, name):
    spec = json.loads((DATA / "export" / f"{name}.json").read_text())
    sc, opt, scale = build_scenario(model, spec)
    return spec, sc, opt, scale_model(model, scale), np.load(DATA / "export" / f"{name}.npz")


def _trajectory(case):
    _, sc, opt, scaled, _ = case
    assert not opt.ligament_rate and opt.ligaments  # ligaments on, quasi-static (m_rate = 0)
    traj = simulate(scaled, sc, dataclasses.replace(opt, rtol=1e-8, atol=1e-10))
    assert int(traj.result) == 0
    return np.asarray(traj.q)


@pytest.fixture(scope="module", params=CASES)
def case(model, request):
    return request.param, _case(model, request.param)


@pytest.fixture(scope="module")
def passive_case(model):
    c = _case(model, CASES[0])
    return c, _trajectory(c)


def test_reference_lengths_equal_neckjax(case):
    _, (_, _, _, scaled, ref) = case
    assert tuple(ref["coordinates"]) == scaled.topology.coordinate_names
    lig, mus = map(np.asarray, jax.jit(jax.vmap(lambda q: (K.ligament_lengths(scaled, q), K.muscle_lengths(scaled, q))))(
        ref["poses"]))
    print(f"max |l - l_opensim|: ligaments {np.abs(lig - ref['ligament_length']).max():.1e} m, "
          f"muscles {np.abs(mus - ref['muscle_length']).max():.1e} m")
    np.testing.assert_allclose(lig, ref["ligament_length"], rtol=0, atol=LENGTH_TOL)
    np.testing.assert_allclose(mus, ref["muscle_length"], rtol=0, atol=LENGTH_TOL)
    assert np.ptp(lig, axis=0).max() > 1e-3  # the poses really move the ligaments


def test_reference_trajectory_equals_neckjax(case, passive_case):
    name, c = case
    q = passive_case[1] if name == CASES[0] else _trajectory(c)
    ref = c[4]
    err = np.abs(q - ref["q"]).max()
    print(f"{name}: max |q - q_opensim(exported)| = {err:.2e} rad (motion range {np.ptp(ref['q'], axis=0).max():.2f})")
    assert err < TRAJ_TOL
    assert np.ptp(ref["q"], axis=0).max() > 0.1


def _run(*args):
    """Run a command of this repository in its own process (OpenSim never shares the session)."""
    r = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return r


def _read_exported(tmp_path, osim_file, poses, scenario=None):
    np.save(tmp_path / "poses.npy", poses)
    args = [str(REPO / "tests" / "opensim" / "read_exported.py"), str(osim_file), str(tmp_path / "poses.npy"),
            str(tmp_path / "read.npz")]
    if scenario is not None:
        (tmp_path / "scenario.json").write_text(json.dumps(scenario))
        args.append(str(tmp_path / "scenario.json"))
    _run(*args)
    return np.load(tmp_path / "read.npz")


def _check_muscles(model, params):
    from neckjax.forces.muscle_curves import PASSIVE_STRAIN, TENDON_STRAIN

    M = model.muscles
    expected = np.stack([np.asarray(x) for x in (M.max_isometric_force, M.optimal_fiber_length,
                                                 M.tendon_slack_length, M.pennation_angle_at_optimal)], -1)
    np.testing.assert_allclose(params[:, :4], expected, rtol=1e-15)
    np.testing.assert_array_equal(params[:, 4:], np.broadcast_to([10.0, PASSIVE_STRAIN, TENDON_STRAIN, 1.0, 1.0],
                                                                  (len(expected), 5)))


@pytest.mark.opensim
@needs_opensim
def test_exported_file_loads_and_agrees(tmp_path, passive_case):
    """Export afresh (the command), read it in OpenSim: no warnings, same lengths, same muscle
    parameters, same run."""
    from neckjax.opensim.export import RATE_NOTE

    (spec, _, _, scaled, _), neckjax_trajectory = passive_case
    out = tmp_path / "sub" / "neck.osim"
    _run("-m", "neckjax", "export-osim", "--out", str(out), "--scale", json.dumps(spec["scale"]))
    text = out.read_text()
    assert RATE_NOTE in text and text.count("<Ligament ") == 80 and text.count("<DeGrooteFregly2016Muscle ") == 72
    assert "<CoordinateCouplerConstraint" not in text
    t = scaled.topology
    poses = np.random.default_rng(1).uniform(-0.3, 0.3, (10, t.n_dof))
    run = dict(spec, t_end=0.1)  # shorter than the reference run: this one integrates in OpenSim each time
    got = _read_exported(tmp_path, out, poses, run)
    assert str(got["log"]) == "", str(got["log"])
    assert tuple(got["coordinates"]) == t.coordinate_names
    lig = np.asarray(jax.vmap(lambda q: K.ligament_lengths(scaled, q))(poses))
    np.testing.assert_allclose(got["ligament_length"], lig, rtol=0, atol=LENGTH_TOL)
    _check_muscles(scaled, got["muscle_params"])
    err = np.abs(neckjax_trajectory[:got["ts"].size] - got["q"]).max()
    print(f"fresh export, 100 ms: max |q - q_opensim| = {err:.2e} rad")
    assert err < TRAJ_TOL


def test_export_rejects_bad_scale_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "neck.osim"
    imported = "opensim" in sys.modules
    assert main(["export-osim", "--out", str(out), "--scale", '{"E_lin:NOPE": 1.2}']) == 2
    assert "NOPE" in capsys.readouterr().err
    assert main(["export-osim", "--out", str(out), "--scale", '{"E_lin": -1}']) == 2
    assert main(["export-osim", "--out", str(tmp_path / "neck.txt")]) == 2
    assert not any(tmp_path.iterdir())
    assert ("opensim" in sys.modules) == imported  # the arguments were checked before OpenSim was needed


def test_export_cli_help_needs_no_opensim():
    with pytest.raises(SystemExit) as e:
        main(["export-osim", "--help"])
    assert e.value.code == 0


def test_rate_ligament_expression_is_the_law(model):
    """The expression of ``--ligament-rate`` (and of the twin's rate-dependent ligaments), read as
    Lepton reads it (``max``, ``log``, arithmetic: the same in Python), equals
    ``forces.ligament.ligament_force`` for all 80 elements over strains through both kinks and
    speeds through the 10 mm/s threshold, with m_rate tripled so that the rate term is large."""
    import math

    from neckjax.forces.ligament import QUASI_STATIC_RATE, ligament_force
    from neckjax.opensim.elements import rate_ligament_expression

    L = model.ligaments
    arr = {k: np.asarray(getattr(L, k), float) for k in ("rest_length", "area", "toe_strain", "E_toe", "E_lin",
                                                          "m_rate")}
    arr["m_rate"] = 3.0 * arr["m_rate"]
    strain = np.concatenate([np.linspace(-0.05, 0.6, 27), [0.0, 1e-9]])
    speed = np.concatenate([np.linspace(-0.2, 2.0, 23), QUASI_STATIC_RATE * np.array([1.0, 1.0 + 1e-9, 0.999, 1.5])])
    worst = 0.0
    col = {n: v[:, None, None] for n, v in arr.items()}  # element, strain, speed
    d_all = col["rest_length"] * (1.0 + strain[None, :, None])
    for base in (math.e, 10.0):
        want_all = np.asarray(ligament_force(d_all, speed[None, None, :], col["rest_length"], col["area"],
                                             col["toe_strain"], col["E_toe"], col["E_lin"], col["m_rate"],
                                             log_base=base))
        for k in range(len(arr["rest_length"])):
            law = {n: float(v[k]) for n, v in arr.items()}
            expr = rate_ligament_expression(**law, log_base=base)
            assert set(expr) <= set("0123456789.e+-*/()dotmaxlg,") and "**" not in expr, expr
            code = compile(expr, "<expression>", "eval")
            d, want = d_all[k], want_all[k]
            got = np.vectorize(lambda dd, v: eval(code, {"__builtins__": {}},  # noqa: S307 - our own expression
                                                  {"max": max, "log": math.log, "d": dd, "ddot": v}))(d, speed[None, :])
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
            worst = max(worst, float(np.abs(got - want).max()))
    assert want.max() > 100.0  # forces of hundreds of N were compared
    print(f"max |F_expression - F_neckjax| = {worst:.1e} N")


@pytest.mark.opensim
@needs_opensim
def test_export_with_rate_ligaments(tmp_path):
    """``--ligament-rate``: 80 ExpressionBasedPointToPointForce ligaments, no Ligament, the note says so."""
    from neckjax.opensim.export import RATE_LAW_NOTE

    out = tmp_path / "rate.osim"
    r = _run("-m", "neckjax", "export-osim", "--out", str(out), "--no-meshes", "--ligament-rate")
    text = out.read_text()
    assert RATE_LAW_NOTE.format(base="e") in text and "rate-dependent" in r.stdout
    assert text.count("<ExpressionBasedPointToPointForce ") == 80 and "<Ligament " not in text


@pytest.mark.opensim
@needs_opensim
def test_exported_subject_model_equals_neckjax(tmp_path, model):
    """A cohort subject (geometry and masses scaled): masses and lengths as neckjax's subject model."""
    from neckjax.params.cohort_io import default_cohort_dir, read_cohort
    from neckjax.study.cohort import subject_model

    cohort = read_cohort(default_cohort_dir())
    row = cohort.subjects.iloc[0]
    out = tmp_path / "subject.osim"
    _run("-m", "neckjax", "export-osim", "--out", str(out), "--no-meshes", "--cohort", str(default_cohort_dir()),
         "--subject", str(row["subject"]))
    sub = subject_model(model, float(row["mass_kg"]), float(row["neck_length_m"]), str(row["sex"]))
    t = sub.topology
    poses = np.random.default_rng(2).uniform(-0.3, 0.3, (5, t.n_dof))
    got = _read_exported(tmp_path, out, poses)
    assert str(got["log"]) == "", str(got["log"])
    np.testing.assert_allclose(got["masses"], np.asarray(sub.bodies.mass), rtol=1e-15)
    lig = np.asarray(jax.vmap(lambda q: K.ligament_lengths(sub, q))(poses))
    mus = np.asarray(jax.vmap(lambda q: K.muscle_lengths(sub, q))(poses))
    np.testing.assert_allclose(got["ligament_length"], lig, rtol=0, atol=LENGTH_TOL)
    np.testing.assert_allclose(got["muscle_length"], mus, rtol=0, atol=LENGTH_TOL)
    _check_muscles(sub, got["muscle_params"])
    assert abs(got["masses"][-1] - float(model.bodies.mass[-1])) > 1e-3  # the subject really differs
    assert "<Mesh" not in out.read_text()
