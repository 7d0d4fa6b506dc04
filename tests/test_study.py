"""The study pipeline on one subject of the embedded cohort: activations, impulses, eq. 10."""

import dataclasses

import numpy as np
import pytest
from conftest import DATA

from neckjax.analysis.metrics import CONTRIBUTORS, PHASES, REFERENCE_JOINT, analyse_run
from neckjax.cli.commands import main
from neckjax.params.cohort_io import default_cohort_dir, read_cohort
from neckjax.study import accuracy as ACC
from neckjax.study import cohort as C
from neckjax.study.runs import run_study

ACCURACY_REFERENCE = DATA / "accuracy" / "study_dopri8.npz"  # scripts/accuracy_reference.py write


@pytest.fixture(scope="module")
def whole_study(model):
    """The default study of the embedded cohort, all 60 runs (slow tier only)."""
    return run_study(model, read_cohort(default_cohort_dir()), log=lambda *a: None)


@pytest.fixture(scope="module")
def one_subject(model):
    """The first subject's six runs, on six lanes: one run per lane (on the default eight, two
    lanes would step for nothing and cost a third more; the lane width changes only rounding,
    which test_impulse_shares_do_not_depend_on_rounding bounds)."""
    coh = read_cohort(default_cohort_dir())
    coh = dataclasses.replace(coh, subjects=coh.subjects.iloc[:1])
    return coh, run_study(model, coh, log=lambda *a: None, lanes=6)


def _least_residual(A, b, lo, hi):
    """The smallest sum |A a + b| over lo <= a <= hi (a linear program of its own, no activation cost)."""
    from scipy.optimize import linprog

    m, n = A.shape
    res = linprog(np.concatenate([np.zeros(n), np.ones(2 * m)]), A_eq=np.hstack([A, np.eye(m), -np.eye(m)]),
                  b_eq=-b, bounds=list(zip(lo, hi)) + [(0, None)] * (2 * m), method="highs")
    assert res.status == 0
    return res.fun


def test_activation_sets_hold_static_balance(model):
    """Relaxed: balance holds exactly. Cocontracted: with SCM fixed at 80 % no activation set in
    [0.01, 1] balances the first coordinate (measured 0.264 N m left); the set found leaves the
    least residual the bounds allow (a separate program minimising only the residual), on that
    coordinate alone."""
    terms = C.balance_terms(model, True, np.e)
    groups = np.array(model.topology.muscle_groups)
    sols = {}
    for state, scm in (("relaxed", 0.2), ("cocontracted", 0.8)):
        sol = sols[state] = C.estimate_activations(model, state, terms=terms)
        assert np.allclose(sol.activation[groups == "SCM"], scm)
        assert np.all((sol.activation >= 0.01 - 1e-12) & (sol.activation <= 1 + 1e-12))
        lo, hi = np.where(groups == "SCM", scm, 0.01), np.where(groups == "SCM", scm, 1.0)
        least = _least_residual(*terms, lo, hi)
        print(state, "total", sol.total, "residual (N m)", np.abs(sol.residual).sum(), "least possible", least)
        assert abs(np.abs(sol.residual).sum() - least) < 1e-9
    assert np.abs(sols["relaxed"].residual).max() < 1e-12
    r = sols["cocontracted"].residual
    assert abs(r[0]) > 0.1 and np.abs(r[1:]).max() < 1e-12
    assert sols["cocontracted"].total > 2 * sols["relaxed"].total


def test_strength_scales_with_f0(model):
    a = C.isometric_strength(model, "flexion")["force_N"]
    b = C.isometric_strength(C.scale_strength(model, 1.5), "flexion")["force_N"]
    assert abs(b / a - 1.5) < 1e-12
    # geometry scaling moves moment and lever arm together: force at the head unchanged
    c = C.isometric_strength(C.scale_geometry(model, 0.9), "lateral")["force_N"]
    assert abs(c / C.isometric_strength(model, "lateral")["force_N"] - 1) < 1e-9


def test_subject_model_scales_neck_length_and_head_mass(model):
    m = C.subject_model(model, mass_kg=70.0, neck_length_m=0.11, sex="F")
    assert abs(C.neck_length(m) - 0.11) < 1e-12
    assert abs(float(m.bodies.mass[-1]) - 0.0668 * 70.0) < 1e-12


def test_impulse_table(one_subject):
    coh, res = one_subject
    imp = res["impulses"]
    assert list(imp.columns) == ["subject", "condition", "phase", "contributor", "impulse_Nms", "normalized"]
    assert set(imp["contributor"]) == set(CONTRIBUTORS) | {"angular_momentum_change"}
    assert set(imp["phase"]) == set(PHASES)
    assert set(imp["condition"]) == {"extension_relaxed", "extension_cocontracted", "lateral_relaxed",
                                     "lateral_cocontracted", "football_extension", "football_lateral"}
    # the normalisation: the external impulses of a run sum to 1
    ext = imp[imp["contributor"] == "external"].groupby("condition")["normalized"].sum()
    assert np.allclose(ext, 1.0, atol=1e-9)
    # every run is accelerated by the load
    acc = imp[(imp["phase"] == "acceleration") & (imp["contributor"] == "external")]
    assert np.all(acc["normalized"] > 0.5)
    kin = res["kinematics"]
    assert len(kin) == 6 * 300 and kin["time_s"].min() == -0.05 and abs(kin["time_s"].max() - 0.249) < 1e-9


def test_eq10_moment_arms_agree_with_autodiff_along_the_run(one_subject):
    """eq. 10 as the paper applies it, the ratio of sampled length and head-angle changes over an
    interval, against the autodiff moment arm ma = -(dl/dq . qdot) / (dtheta/dq . qdot) averaged
    over the same interval: dl / dtheta = int(-ma thetadot dt) / int(thetadot dt) exactly, so the
    two differ only by the quadrature of the integrals (Simpson over the two 1 ms steps around
    each sample), not by differentiating sampled data (which sharp events such as a muscle's
    lengthening reversing within 3 ms limit to ~1e-2)."""
    coh, res = one_subject
    worst = 0.0
    simpson = lambda f: f[:-2] + 4 * f[1:-1] + f[2:]  # noqa: E731  (the common factor h/3 cancels)
    for k, run in enumerate(res["runs"]):
        sk = {key: v[k] for key, v in res["samples"].items()}
        r = analyse_run(res["t"], sk, run, res["topology"], onset=float(run.load_t[0]), moment_arms="along-run")
        L, th, w = sk["muscle_length"], r["theta"], r["theta_dot"]
        sampled = -(L[2:] - L[:-2]) / (th[2:] - th[:-2])[:, None]
        ad = simpson(r["ma_muscle"] * w[:, None]) / simpson(w)[:, None]
        ok = np.abs(w[1:-1]) > 0.3 * np.abs(w).max()
        worst = max(worst, np.abs(sampled[ok] - ad[ok]).max() / np.abs(r["ma_muscle"]).max())
    print("worst eq.10 vs autodiff disagreement (relative to the largest moment arm):", worst)
    assert worst < 3e-3  # Simpson's rule on 1 kHz samples (measured 1.0e-3)


def test_rigid_moment_arms_are_autodiff_derivatives_of_length(one_subject):
    """The default eq. 10 moment arms (cross products with the lever about the T1-C7 centre)
    against jax.jvp of the element lengths with respect to a rotation of the T1-C7 joint's parent
    frame (which turns the whole neck and head rigidly about that point), at samples along every
    run, for every muscle and ligament and both planar axes."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from neckjax.simulate import ode as S
    from neckjax.simulate.ode import Options

    coh, res = one_subject
    j = res["topology"].joint_names.index(REFERENCE_JOINT)
    opts = Options(muscles="rigid")

    def lengths(model, scenario, q, axis, eps):
        K = jnp.cross(jnp.eye(3), axis)  # row i = e_i x axis, so K @ v = axis x v: K = [axis]_x
        Rn = jax.scipy.linalg.expm(eps * K)
        m = eqx.tree_at(lambda mm: mm.joints.parent_R, model, model.joints.parent_R.at[j].set(Rn @ model.joints.parent_R[j]))
        kin = S.element_kinematics(m, scenario, opts, q, jnp.zeros_like(q))
        return kin.muscle_length, kin.ligament_length

    @jax.jit
    def dl(model, scenario, q, axis):
        return jax.jvp(lambda e: lengths(model, scenario, q, axis, e), (0.0,), (1.0,))[1]

    worst = 0.0
    for k, run in enumerate(res["runs"]):
        m = jax.tree.map(lambda x: x[k], res["models"])
        sc = jax.tree.map(lambda x: x[k], res["scenarios"])
        for i in range(0, len(res["t"]), 55):
            q = jnp.asarray(res["trajectory"].q[k, i])
            for ax in (0, 2):
                dm, dlig = dl(m, sc, q, jnp.eye(3)[ax])
                ma_m = res["samples"]["ma_muscle_rigid"][k, i, :, ax]
                ma_l = res["samples"]["ma_ligament_rigid"][k, i, :, ax]
                worst = max(worst, np.abs(ma_m - dm).max(), np.abs(ma_l - dlig).max())
    print("worst |cross-product moment arm - jvp dl/dtheta| (m):", worst)
    assert worst < 1e-12


def test_closure_is_reported(one_subject):
    """Must show: the contributors' impulses sum to the head-neck angular momentum change about
    the T1-C7 joint centre within 2 % of the external impulse, in every run and phase."""
    coh, res = one_subject
    cl = res["closure"]
    assert len(cl) == 6 * 4
    print(cl.to_string())
    assert np.all(np.isfinite(cl["difference_over_external"]))
    print("worst closure gap / external impulse:", cl["difference_over_external"].abs().max())
    assert cl["difference_over_external"].abs().max() < 0.02
    # the paper's eq. 10 along the run is no balance law: its gap is reported, not bounded
    for k, run in enumerate(res["runs"]):
        sk = {key: v[k] for key, v in res["samples"].items()}
        r = analyse_run(res["t"], sk, run, res["topology"], onset=float(run.load_t[0]), moment_arms="along-run")
        assert np.all(np.isfinite([c[-1] for c in r["closure"]]))


def test_sweep_keeps_what_the_impulses_need(one_subject):
    """The sweep carries only some analysis samples off the device: with just those, analyse_run
    gives the study's rows exactly."""
    from neckjax.batch.lanes import IMPULSE_SAMPLE_KEYS

    coh, res = one_subject
    rows = []
    for k, run in enumerate(res["runs"]):
        sk = {key: res["samples"][key][k] for key in IMPULSE_SAMPLE_KEYS}
        rows += analyse_run(res["t"], sk, run, res["topology"], onset=float(run.load_t[0]))["rows"]
    assert rows == list(res["impulses"].itertuples(index=False, name=None))


def test_bad_cohort_stops_before_simulating(tmp_path, capsys):
    import shutil

    bad = tmp_path / "cohort"
    shutil.copytree(default_cohort_dir(), bad)
    f = bad / "forces" / "SYN03_lateral_relaxed.csv"
    lines = f.read_text().splitlines()
    lines[5] = lines[5].split(",")[0] + ",nan"
    f.write_text("\n".join(lines) + "\n")
    code = main(["study", "--cohort", str(bad), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "SYN03_lateral_relaxed.csv" in err and "row" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_runs_stay_in_their_plane(one_subject, model):
    """Must show: in the default (planar) study every coordinate outside a run's plane stays exactly
    at its initial value, and its speed exactly 0, at every output sample; the in-plane ones move."""
    from neckjax.study.runs import free_mask

    coh, res = one_subject
    traj, sc = res["trajectory"], res["scenarios"]
    for k, run in enumerate(res["runs"]):
        free = free_mask(model, run.direction)
        assert np.array_equal(np.asarray(sc.free[k]), free)
        locked = free == 0
        q, u = np.asarray(traj.q[k]), np.asarray(traj.u[k])
        assert locked.sum() == model.topology.n_dof - len(C.PLANE_COORDINATES[run.direction])
        assert np.array_equal(q[:, locked], np.broadcast_to(np.asarray(sc.q0[k])[locked], q[:, locked].shape))
        assert np.all(u[:, locked] == 0.0)
        assert np.abs(q[:, ~locked]).max() > 1e-3  # the run does move in its plane
    # the free 3-D option frees every coordinate
    assert np.all(free_mask(model, "extension", planar=False) == 1.0)
    with pytest.raises(ValueError):
        free_mask(model, "axial")


def _phase_bounds_ok(res):
    """(subject, condition) of every run whose acceleration or deceleration phase is empty or not
    over before the end of the window (the run's last sample)."""
    bad = []
    n = len(res["t"])
    for run, r in zip(res["runs"], res["per_run"]):
        (a0, a1), (d0, d1) = r["phases"]["acceleration"], r["phases"]["deceleration"]
        if not (a1 > a0 and d1 > d0 and a1 < n - 1):
            bad.append((run.subject, run.condition, r["phases"]))
    return bad


def test_every_run_accelerates_and_decelerates(one_subject):
    """Must show (first subject here; every subject in the slow test below): every run of the
    default study has a non-empty acceleration phase that ends inside the window and a non-empty
    deceleration phase after it."""
    coh, res = one_subject
    assert _phase_bounds_ok(res) == []


@pytest.mark.slow  # the whole default study: 60 runs (~1-2 min on two cores)
def test_every_run_of_the_default_study_accelerates_and_decelerates(whole_study):
    res = whole_study
    assert len(res["runs"]) == 60
    assert _phase_bounds_ok(res) == []


def _share_table(res):
    """Impulse shares (percentage points of the run's external impulse) of every run, phase
    (acceleration, deceleration) and contributor."""
    imp = res["impulses"]
    imp = imp[imp["phase"].isin(["acceleration", "deceleration"]) & (imp["contributor"] != "external")]
    return imp.set_index(["subject", "condition", "phase", "contributor"])["normalized"] * 100.0


def _rounding_check(model, cohort, base, variants=("rtol 1e-8", "2 lanes")):
    """Shares of ``base`` (the study's solver) against rtol 1e-8 (8 lanes) and against 2 lanes
    (the study's solver): the largest move per condition, in percentage points."""
    from neckjax.simulate.ode import Options

    ref = _share_table(base)
    moves = {}
    for name, kw in (("rtol 1e-8", dict(options=Options(muscles="rigid", rtol=1e-8, atol=1e-10, max_steps=200_000))),
                     ("2 lanes", dict(lanes=2))):
        if name not in variants:
            continue
        other = _share_table(run_study(model, cohort, log=lambda *a: None, **kw))
        d = (other - ref).abs()
        moves[name] = d.groupby(level="condition").max()
        print(name, "largest share move per condition (points):", moves[name].round(4).to_dict())
    return moves


def test_impulse_shares_do_not_depend_on_rounding(model, one_subject):
    """Must show (first subject here, every subject in the slow test below): the impulse shares
    move by less than 0.2 percentage points between lane widths 6 and 2 here, 8 and 2 there (which
    round differently, docs/sweeps.md), in every condition. The tolerance half of the check (the study's solver
    against another tolerance) is the accuracy contract's here
    (test_first_subject_meets_the_accuracy_contract: against Dopri8 at rtol 1e-10); the slow test
    runs both."""
    coh, res = one_subject
    moves = _rounding_check(model, coh, res, variants=("2 lanes",))
    for name, d in moves.items():
        assert len(d) == 6 and (d < 0.2).all(), (name, d.to_dict())
    assert list(moves) == ["2 lanes"]


@pytest.mark.slow  # three whole default studies (~5 min on two cores)
def test_impulse_shares_of_every_subject_do_not_depend_on_rounding(model, whole_study):
    coh = read_cohort(default_cohort_dir())
    for name, d in _rounding_check(model, coh, whole_study).items():
        assert len(d) == 6 and (d < 0.2).all(), (name, d.to_dict())


def _meets_contract(res, kinds=tuple(ACC.CONTRACT)):
    err = ACC.contract_errors(ACC.contract_outputs(res), ACC.load_reference(ACCURACY_REFERENCE))
    print({k: f"{err[k]:.3g} (bound {ACC.CONTRACT[k]:g}; worst {err['worst'][k]})" for k in ACC.CONTRACT})
    for k in kinds:
        assert err[k] <= ACC.CONTRACT[k], (k, err[k], err["worst"][k])


def test_first_subject_meets_the_accuracy_contract(one_subject):
    """The accuracy contract (neckjax.study.accuracy): the study's solver (STUDY_SOLVER) against
    Dopri8 at rtol 1e-10 on the first subject's six runs: every coordinate within 1e-4 rad at
    every 1 ms sample, every impulse share within 0.2 percentage points, every peak head kinematic
    within 1e-3 relative (measured on all 60 runs: 4.4e-5 rad, 3.9e-4 points, 4.1e-5)."""
    _, res = one_subject
    assert len(res["runs"]) == 6
    _meets_contract(res)


@pytest.mark.slow  # uses the whole default study (shared with the tests above)
def test_default_study_meets_the_accuracy_contract(whole_study):
    """Must show: all 60 runs of the default study (neckjax.study.STUDY_SOLVER) meet the whole
    contract (measured: 4.4e-5 rad, 3.9e-4 points, 4.1e-5 relative; docs/solver.md)."""
    assert len(whole_study["runs"]) == 60
    _meets_contract(whole_study)


def test_contract_errors_see_a_moved_output():
    """The comparison itself: the reference against itself is exact; one coordinate moved by
    2e-4 rad, one share by 0.3 points or one peak by 0.2 % is found, at its run."""
    ref = ACC.load_reference(ACCURACY_REFERENCE)
    assert len(ref["runs"]) == 60 and "dopri8" in ref["note"]
    err = ACC.contract_errors(ref, ref)
    assert all(err[k] == 0.0 for k in ACC.CONTRACT)
    moved = dict(ref, q=ref["q"].copy(), shares=ref["shares"].copy(), peaks=ref["peaks"].copy())
    moved["q"][7, 100, 3] += 2e-4
    moved["shares"].iloc[11] += 0.3
    moved["peaks"].iloc[5, 2] *= 1.002
    err = ACC.contract_errors(moved, ref)
    assert abs(err["trajectory_rad"] - 2e-4) < 1e-12 and err["worst"]["trajectory_rad"].startswith(ref["runs"][7])
    assert abs(err["share_points"] - 0.3) < 1e-9
    assert abs(err["peak_relative"] - 2e-3) < 1e-9 and err["worst"]["peak_relative"].startswith(ref["runs"][5])
