"""export-osim: the exported OpenSim model equals the neckjax model.

Reference (no OpenSim needed): tests/data/export/<case>.json, a scenario whose "scale" was
applied before the export, and .npz, what OpenSim 4.6 computed on the exported file (ligament
and muscle lengths at random poses; the trajectory, RungeKuttaMerson at accuracy 1e-9), written
by tests/opensim/make_export_reference.py. The tests marked ``opensim`` export afresh and read the
file back in OpenSim; they are skipped without the opensim extra.
"""

import dataclasses
import json

import jax
import numpy as np
import pytest
from conftest import DATA

from neckjax import kinematics as K
from neckjax.cli import main
from neckjax.io import build_scenario
from neckjax.model import scale_model
from neckjax.simulate import simulate

CASES = ("passive_posterior_ligaments", "rigid_posterior_ligaments")  # the first is exported afresh below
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
    lig = np.asarray(jax.vmap(lambda q: K.ligament_lengths(scaled, q))(ref["poses"]))
    mus = np.asarray(jax.vmap(lambda q: K.muscle_lengths(scaled, q))(ref["poses"]))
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


@pytest.mark.opensim
def test_exported_file_loads_and_agrees(tmp_path, passive_case):
    """Export afresh, load in OpenSim with its log captured: no warnings, same lengths, same
    muscle parameters, same run."""
    osim = pytest.importorskip("opensim")
    from neckjax import twin
    from neckjax.export_osim import RATE_NOTE
    from neckjax.forces.muscle import PASSIVE_STRAIN, TENDON_STRAIN

    (spec, _, _, scaled, _), neckjax_trajectory = passive_case
    out = tmp_path / "sub" / "neck.osim"
    assert main(["export-osim", "--out", str(out), "--scale", json.dumps(spec["scale"])]) == 0
    text = out.read_text()
    assert RATE_NOTE in text and text.count("<Ligament ") == 80 and text.count("<DeGrooteFregly2016Muscle ") == 72
    assert "<CoordinateCouplerConstraint" not in text
    osim.Logger.setLevelString("warn")
    sink = osim.StringLogSink()
    osim.Logger.addSink(sink)
    try:
        m = osim.Model(str(out))
        s = m.initSystem()
    finally:
        osim.Logger.removeSink(sink)
        osim.Logger.setLevelString("error")
    assert sink.getString() == "", sink.getString()
    t = scaled.topology
    assert twin.free_coordinates(m) == list(t.coordinate_names)
    M = {k: np.asarray(getattr(scaled.muscles, k)) for k in ("max_isometric_force", "optimal_fiber_length",
                                                              "tendon_slack_length", "pennation_angle_at_optimal")}
    for k, name in enumerate(t.muscle_names):
        mu = osim.DeGrooteFregly2016Muscle.safeDownCast(m.getMuscles().get(name))
        got = (mu.get_max_isometric_force(), mu.get_optimal_fiber_length(), mu.get_tendon_slack_length(),
               mu.get_pennation_angle_at_optimal())
        np.testing.assert_allclose(got, [M[c][k] for c in M], rtol=1e-15)
        assert (mu.get_max_contraction_velocity(), mu.get_passive_fiber_strain_at_one_norm_force(),
                mu.get_tendon_strain_at_one_norm_force()) == (10.0, PASSIVE_STRAIN, TENDON_STRAIN)
        assert mu.get_ignore_tendon_compliance() and mu.get_ignore_activation_dynamics()
    poses = np.random.default_rng(1).uniform(-0.3, 0.3, (10, t.n_dof))
    fs = m.getForceSet()
    for q in poses:
        twin.set_state(m, s, t.coordinate_names, q)
        lo = np.array([osim.Ligament.safeDownCast(fs.get(n)).getLength(s) for n in t.ligament_names])
        np.testing.assert_allclose(lo, np.asarray(K.ligament_lengths(scaled, q)), rtol=0, atol=LENGTH_TOL)
    run = {k: v for k, v in spec.items() if k != "scale"}
    run["t_end"] = 0.1  # shorter than the reference run: this one integrates in OpenSim each time
    ts, q, _, _ = twin.simulate_twin(run, osim_path=out, exported=True, coordinate_names=list(t.coordinate_names))
    n = ts.size
    err = np.abs(neckjax_trajectory[:n] - q).max()
    print(f"fresh export, 100 ms: max |q - q_opensim| = {err:.2e} rad")
    assert err < TRAJ_TOL


def test_export_rejects_bad_scale_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "neck.osim"
    pytest.importorskip("opensim")
    assert main(["export-osim", "--out", str(out), "--scale", '{"E_lin:NOPE": 1.2}']) == 2
    assert "NOPE" in capsys.readouterr().err
    assert main(["export-osim", "--out", str(out), "--scale", '{"E_lin": -1}']) == 2
    assert main(["export-osim", "--out", str(tmp_path / "neck.txt")]) == 2
    assert not any(tmp_path.iterdir())


def test_export_cli_help_needs_no_opensim():
    with pytest.raises(SystemExit) as e:
        main(["export-osim", "--help"])
    assert e.value.code == 0


@pytest.mark.opensim
def test_exported_subject_model_equals_neckjax(tmp_path, model):
    """A cohort subject (geometry and masses scaled): masses and lengths as neckjax's subject model."""
    osim = pytest.importorskip("opensim")
    from neckjax import twin
    from neckjax.cohort import subject_model
    from neckjax.cohort_io import default_cohort_dir, read_cohort

    cohort = read_cohort(default_cohort_dir())
    row = cohort.subjects.iloc[0]
    out = tmp_path / "subject.osim"
    assert main(["export-osim", "--out", str(out), "--no-meshes", "--cohort", str(default_cohort_dir()),
                 "--subject", str(row["subject"])]) == 0
    sub = subject_model(model, float(row["mass_kg"]), float(row["neck_length_m"]), str(row["sex"]))
    m = osim.Model(str(out))
    s = m.initSystem()
    t = sub.topology
    masses = np.array([m.getBodySet().get(b).getMass() for b in t.body_names])
    np.testing.assert_allclose(masses, np.asarray(sub.bodies.mass), rtol=1e-15)
    fs, ms = m.getForceSet(), m.getMuscles()
    for q in np.random.default_rng(2).uniform(-0.3, 0.3, (5, t.n_dof)):
        twin.set_state(m, s, t.coordinate_names, q)
        lo = np.array([osim.Ligament.safeDownCast(fs.get(n)).getLength(s) for n in t.ligament_names])
        mo = np.array([ms.get(n).getLength(s) for n in t.muscle_names])
        np.testing.assert_allclose(lo, np.asarray(K.ligament_lengths(sub, q)), rtol=0, atol=LENGTH_TOL)
        np.testing.assert_allclose(mo, np.asarray(K.muscle_lengths(sub, q)), rtol=0, atol=LENGTH_TOL)
    assert abs(masses[-1] - float(model.bodies.mass[-1])) > 1e-3  # the subject really differs
    assert "<Mesh" not in out.read_text()
