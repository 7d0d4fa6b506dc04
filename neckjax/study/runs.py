"""The paper's study end to end: subject models, activations, the batched runs, impulse analysis.

``run_study(cohort)`` builds, for every subject of a cohort, the subject-specific model, the
relaxed and cocontracted activation sets, the four mild impacts (sagittal extension and coronal
lateral flexion x relaxed and cocontracted; 30 ms zero-force pre-load, then 300 ms) and the two
football impacts (15 ms half-sine, 2000 N peak at the head mass centre, cocontracted), restricts
every run to its plane by default (as the paper; :func:`free_mask`), integrates every run as one queue per local device on a few vmapped lanes (the dearest first), and analyses
every run (:mod:`neckjax.analysis.metrics`).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ..analysis import metrics as A
from ..analysis.metrics import DURATION_S, PRELOAD_S, WINDOW_S
from ..model.build import Model, scale_model
from ..params.cohort_io import Cohort
from ..simulate.ode import Options, Scenario, Trajectory, stack
from . import cohort as C

FOOTBALL = {"peak_N": 2000.0, "duration_s": 0.015}
MILD_CONDITIONS = ("extension_relaxed", "extension_cocontracted", "lateral_relaxed", "lateral_cocontracted")
FOOTBALL_CONDITIONS = ("football_extension", "football_lateral")

# The study's solver settings: the Rosenbrock-W solver that is linearly implicit in the ligaments'
# and muscles' damping (neckjax.simulate.rosenbrock) with diffrax's integral step-size controller
# at rtol 5e-6, its steps ending at the load's sample times. It meets the accuracy contract
# (neckjax.study.accuracy) on all 60 runs with 43 % of the solver steps of Tsit5 at rtol 1e-6, the
# general default (docs/solver.md).
STUDY_SOLVER = {"solver": "ros34pw2", "rtol": 5e-6, "atol": 1e-7, "pcoeff": 0.0, "icoeff": 1.0,
                "load_breakpoints": Options.load_breakpoints}


def study_options(muscles: str = "rigid", **kw) -> Options:
    """The study's :class:`~neckjax.simulate.ode.Options`: :data:`STUDY_SOLVER` and ``muscles``;
    ``kw`` sets other options (or overrides the solver's)."""
    return Options(muscles=muscles, **{**STUDY_SOLVER, **kw})


@dataclass(frozen=True)
class Run:
    subject: str
    condition: str
    direction: str  # "extension" or "lateral"
    state: str  # "relaxed" or "cocontracted"
    sign: float  # +1 when the impact rotates the head positively about the plane axis
    scale: dict
    activation: np.ndarray
    load_t: np.ndarray
    load_force: np.ndarray  # (n, 3) N, ground frame
    free: np.ndarray
    residual: float  # max |static-balance residual| of its activation set, N m


def _direction_vector(direction: str, dominant: str) -> tuple[np.ndarray, float]:
    """Unit push at the head mass centre and the sign of the resulting planar rotation.

    Extension: a posterior push (-x) extends the head (+ rotation about z). Lateral flexion towards
    the non-dominant side: dominant R -> push to the left (-z), which is a negative rotation about x.
    """
    if direction == "extension":
        return np.array([-1.0, 0.0, 0.0]), 1.0
    if dominant == "R":
        return np.array([0.0, 0.0, -1.0]), -1.0
    return np.array([0.0, 0.0, 1.0]), 1.0


def free_mask(model: Model, direction: str, planar: bool = True) -> np.ndarray:
    """1 for the coordinates a run of ``direction`` integrates, 0 for those held at their initial value.

    ``planar`` (the paper: "motion was restricted to the primary motion plane"): only the
    coordinates of the run's plane are free, :data:`neckjax.study.cohort.PLANE_COORDINATES` (extension:
    the rotations about z, lateral: about x); every other coordinate of every level is locked.
    ``planar=False``: every coordinate is free (3-D runs).
    """
    t = model.topology
    if direction not in C.PLANE_COORDINATES:
        raise ValueError(f"direction must be one of {sorted(C.PLANE_COORDINATES)}, got {direction!r}")
    if not planar:
        return np.ones(t.n_dof)
    free = np.zeros(t.n_dof)
    free[[t.coordinate_index(c) for c in C.PLANE_COORDINATES[direction]]] = 1.0
    return free


def mild_load(times, force, direction_vec):
    """Rig force (time 0 = trigger) -> simulation load: trigger at PRELOAD_S - WINDOW_S[0]."""
    t = np.asarray(times) + (PRELOAD_S - WINDOW_S[0])
    keep = t >= PRELOAD_S
    t, f = t[keep], np.asarray(force)[keep]
    return t, f[:, None] * direction_vec[None, :]


def football_load(direction_vec, n=61):
    t = PRELOAD_S + np.linspace(0.0, FOOTBALL["duration_s"], n)
    f = FOOTBALL["peak_N"] * np.sin(np.pi * (t - PRELOAD_S) / FOOTBALL["duration_s"])
    return t, f[:, None] * direction_vec[None, :]


def build_runs(base: Model, cohort: Cohort, strength_reference: str = "paper", log=print, planar: bool = True):
    """Subject models, activation sets and loads of every run of the study (no simulation).

    ``planar``: runs restricted to their plane (default, as the paper) or free in 3-D (:func:`free_mask`).

    ``strength_reference``: "paper" scales F0 by subject strength / the paper's baseline (69.3 N
    flexion, 28.6 N lateral) — the paper's calibration of this model; "model" by subject strength
    / this model's own isometric strength (:func:`neckjax.study.cohort.isometric_strength`).
    """
    L0 = C.neck_length(base)
    runs, models, activations = [], [], []
    baseline = ({"flexion": C.PAPER_BASELINE_STRENGTH["flexion"], "lateral": C.PAPER_BASELINE_STRENGTH["lateral"]}
                if strength_reference == "paper" else
                {p: C.isometric_strength(base, p)["force_N"] for p in ("flexion", "lateral")})
    if strength_reference not in ("paper", "model"):
        raise ValueError(f"strength reference must be 'paper' or 'model', got {strength_reference!r}")
    for row in cohort.subjects.itertuples():
        geo = C.subject_model(base, row.mass_kg, row.neck_length_m, row.sex, reference_neck_length=L0)
        dominant = getattr(row, "dominant_side", "R") or "R"
        for direction, strength in (("extension", row.strength_flexion_N), ("lateral", row.strength_lateral_N)):
            plane = "flexion" if direction == "extension" else "lateral"
            s_F = strength / baseline[plane]
            m = C.scale_strength(geo, s_F)
            vec, sign = _direction_vector(direction, dominant)
            terms = C.balance_terms(m)
            sols = {st: C.estimate_activations(m, st, terms=terms) for st in ("relaxed", "cocontracted")}
            activations += [(row.subject, direction, st, sol) for st, sol in sols.items()]
            conds = [(f"{direction}_{st}", st, *mild_load(*cohort.forces[(row.subject, f"{direction}_{st}")].T, vec))
                     for st in ("relaxed", "cocontracted")]
            conds.append((f"football_{direction}", "cocontracted", *football_load(vec)))
            for cond, st, lt, lf in conds:
                runs.append(Run(subject=row.subject, condition=cond, direction=direction, state=st, sign=sign,
                                scale={"F0": s_F}, activation=sols[st].activation, load_t=lt, load_force=lf,
                                free=free_mask(base, direction, planar), residual=float(np.abs(sols[st].residual).max())))
                models.append(m)
        log(f"  {row.subject}: neck {row.neck_length_m * 1e3:.0f} mm (x{row.neck_length_m / L0:.3f}), "
            f"strength x{row.strength_flexion_N / baseline['flexion']:.2f} / x{row.strength_lateral_N / baseline['lateral']:.2f}")
    return runs, models, activations


def _pad_load(t, f, n):
    """Pad a load to n samples by repeating the last one (interpolation is unchanged)."""
    k = n - len(t)
    return np.concatenate([t, np.full(k, t[-1])]), np.concatenate([f, np.repeat(f[-1:], k, axis=0)])


def scenarios(base: Model, runs: list[Run]) -> Scenario:
    dt = base.joints.axis.dtype
    n = max(len(r.load_t) for r in runs)
    ts = np.linspace(0.0, PRELOAD_S + DURATION_S, int(round((PRELOAD_S + DURATION_S) * 1000)) + 1)
    skull = base.topology.body_index("skull")
    out = []
    for r in runs:
        lt, lf = _pad_load(r.load_t, r.load_force, n)
        out.append(Scenario(q0=jnp.zeros(base.topology.n_dof, dt), u0=jnp.zeros(base.topology.n_dof, dt),
                            activation=jnp.asarray(r.activation, dt), fiber_damping=jnp.asarray(0.0, dt),
                            load_t=jnp.asarray(lt, dt), load_force=jnp.asarray(lf, dt),
                            load_point=base.bodies.com[skull], free=jnp.asarray(r.free, dt), ts=jnp.asarray(ts, dt)))
    return stack(out)


# Typical solver steps per condition (embedded cohort, rigid tendons, 2026-12-14): they only decide
# how the runs are shared out over the devices and in which order they queue (neckjax.batch.lanes.queue_order),
# never a result.
TYPICAL_STEPS = {"extension_relaxed": 2600, "extension_cocontracted": 4500, "lateral_relaxed": 1000,
                 "lateral_cocontracted": 1300, "football_extension": 12000, "football_lateral": 12000}


def _plan(models, scenarios, options, runs, lanes=None):
    """The queue of every run, one per local device on 8 vmapped lanes (CPU), the dearest first and
    the devices given equal work by the typical steps of each condition (the football impacts need
    several times the steps of the mild ones); a run's result depends on the lane width only
    (:func:`neckjax.batch.lanes.integrate_lanes`)."""
    from ..batch.lanes import plan_lanes

    return plan_lanes(models, scenarios, options, keys=[r.condition for r in runs],
                      costs=[TYPICAL_STEPS.get(r.condition) for r in runs], lanes=lanes)


def _shapes_of_trajectory(model, scenarios, options, n: int):
    """Zeros of the shapes and dtypes of the trajectories of ``n`` runs (for compiling the
    analysis before the runs are integrated)."""
    from ..simulate.ode import initial_state

    one = jax.tree.map(lambda x: x[0], scenarios)
    y = jax.eval_shape(lambda s: initial_state(model, options, s), one)
    n_t = np.shape(scenarios.ts)[-1]
    z = lambda k: np.zeros((n, n_t, k), y.q.dtype)  # noqa: E731
    return Trajectory(ts=np.zeros((n, n_t), y.q.dtype), q=z(y.q.shape[-1]), u=z(y.u.shape[-1]),
                      fiber=z(y.fiber.shape[-1]), result=None, num_steps=None)


def run_study(base: Model, cohort: Cohort, options: Options | None = None, strength_reference: str = "paper",
              log=print, moment_arms: str = "rigid", planar: bool = True, lanes: int | None = None):
    """Build, integrate (a queue on vmapped lanes per local device) and analyse the whole study. Returns a dict of
    results.
    ``options``: default :func:`study_options` (rigid tendons, :data:`STUDY_SOLVER`).
    ``moment_arms``: how eq. 10's dl/dtheta is taken (:func:`neckjax.analysis.metrics.analyse_run`).
    ``planar``: every run restricted to its plane (default, as the paper) or free in 3-D (:func:`free_mask`).
    ``lanes``: width of the vmapped solve (default: 8 on CPU, :data:`neckjax.batch.lanes.AUTO_LANES`)."""
    if moment_arms not in A.MOMENT_ARMS:
        raise ValueError(f"moment_arms must be one of {A.MOMENT_ARMS}, got {moment_arms!r}")
    t0 = time.perf_counter()
    options = options or study_options()
    log(f"building {len(cohort.subjects)} subject models and activation sets...")
    runs, models, activations = build_runs(base, cohort, strength_reference, log=log, planar=planar)
    t_build = time.perf_counter() - t0
    log(f"integrating {len(runs)} runs on {len(jax.local_devices())} device(s), queued dearest first "
        f"({options.muscles} muscles, 80 ligaments, {'planar' if planar else 'free 3-D'} runs)...")
    sc = scenarios(base, runs)
    mstack = stack([scale_model(m, {}) for m in models])
    t1 = time.perf_counter()
    # the queue kernel and the analysis' program, compiled side by side (or loaded)
    from ..core.executables import compile_cached_many

    plan = _plan(mstack, sc, options, runs, lanes=lanes)
    kernel, sampler = compile_cached_many(
        [plan.spec, A.sample_program(mstack, sc, _shapes_of_trajectory(base, sc, options, len(runs)), options)],
        plan.devices)
    traj = Trajectory(**plan.finish(kernel))
    t_sim = time.perf_counter() - t1
    failed = [f"{r.subject}/{r.condition}" for r, code in zip(runs, traj.result) if code != 0]
    if failed:
        raise RuntimeError(f"solver failed for {len(failed)} run(s): {', '.join(failed[:5])}")
    log(f"  done in {t_sim:.1f} s (with the analysis' program); solver steps {int(np.min(traj.num_steps))}-{int(np.max(traj.num_steps))}")
    log("analysing moments and impulses...")
    t2 = time.perf_counter()
    results = A.analyse_batch(base, mstack, sc, traj, options, runs, moment_arms=moment_arms, program=sampler)
    t_an = time.perf_counter() - t2
    results["activations"] = activations
    results["runs"] = runs
    results["topology"] = base.topology
    results["muscle_names"] = base.topology.muscle_names
    results["muscle_groups"] = base.topology.muscle_groups
    results["metrics"] = _metrics(results, cohort, runs)
    results["timing_s"] = {"build": t_build, "simulate": t_sim, "analyse": t_an}
    results["options"] = dataclasses.asdict(options)
    results["moment_arms"] = moment_arms
    results["planar"] = planar
    results["models"], results["scenarios"], results["trajectory"] = mstack, sc, traj
    return results


def _metrics(results, cohort, runs):
    """Validation metrics against measured kinematics, where the cohort has them."""
    import pandas as pd

    rows = []
    kin = results["kinematics"]
    for run in runs:
        key = (run.subject, run.condition)
        if key not in cohort.kinematics:
            continue
        meas = cohort.kinematics[key]
        sim = kin[(kin["subject"] == run.subject) & (kin["condition"] == run.condition)]
        for col, j in (("angular_velocity_rad_s", 1), ("angular_acceleration_rad_s2", 2), ("linear_acceleration_m_s2", 3)):
            m = A.validation_metrics(sim["time_s"].values, sim[col].values, meas[:, 0], meas[:, j])
            rows.append((run.subject, run.condition, col, m["pearson_r"], m["nrms"], m["range_error"]))
    return pd.DataFrame(rows, columns=["subject", "condition", "signal", "pearson_r", "nrms", "range_error"])


def markdown_table(df) -> str:
    """A DataFrame as a GitHub markdown table (no extra dependency)."""
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines)


def summary_table(impulses):
    """Mean and sd over subjects of the normalized impulses, per condition, phase and contributor."""
    g = impulses.groupby(["condition", "phase", "contributor"], sort=False)["normalized"]
    return g.agg(["mean", "std", "count"]).reset_index()


def _closure_sentence(moment_arms, closure) -> str:
    d = closure["difference_over_external"].abs()
    if moment_arms == "rigid":
        what = ("Moment arms: eq. 10 for a rotation of the head carried rigidly by the neck about the T1-C7 joint "
                "centre, so moments are about that point. Closure (sum of contributors - change of the head-neck "
                "angular momentum about it, / external impulse)")
    else:
        what = ("Moment arms: eq. 10 along the simulated motion (-l_dot / theta_dot), which is no balance law. "
                "Gap (sum of contributors - change of the head's angular momentum about the T1-C7 joint centre, "
                "/ external impulse)")
    return f"{what}: median {d.median():.2g}, max {d.max():.2g}."


# the files a study writes (study --out checks them before it computes)
STUDY_FILES = ("impulses.csv", "group_impulses.csv", "closure.csv", "kinematics.csv", "summary.csv", "activations.csv",
               "activation_residuals.csv", "metrics.csv", "fig1_impulses.png", "fig2_moments.png",
               "fig3_football.png", "study.json", "report.md")


def write_study(results: dict, cohort: Cohort, out, log=print, force: bool = False):
    """Write the study's tables, figures and report into ``out`` (all or nothing): a directory
    path or a claimed :class:`neckjax.core.outputs.OutputDir` (:func:`neckjax.core.outputs.claim_dir`, which
    refuses a directory holding other files unless ``force``; nothing but a previous study's files
    is ever replaced)."""
    import json

    import pandas as pd

    from .. import __version__
    from ..analysis import plots
    from ..core.outputs import OutputDir, claim_dir

    od = out if isinstance(out, OutputDir) else claim_dir(out, "study", force, names=STUDY_FILES)
    out = od.out
    tmp = od.staging()
    try:
        synthetic = bool(cohort.metadata.get("synthetic", False))
        note = ("# SYNTHETIC COHORT: subjects and loads were generated (see the cohort's README), not measured\n"
                if synthetic else "")

        def csv(df, name):
            with open(tmp / name, "w") as f:
                f.write(note)
                df.to_csv(f, index=False, float_format="%.6g")

        csv(results["impulses"], "impulses.csv")
        csv(results["group_impulses"], "group_impulses.csv")
        csv(results["closure"], "closure.csv")
        csv(results["kinematics"], "kinematics.csv")
        summary = summary_table(results["impulses"])
        csv(summary, "summary.csv")
        topo_names = results["muscle_names"]
        act_rows, res_rows = [], []
        for subject, direction, state, sol in results["activations"]:
            act_rows += [(subject, direction, state, m, g, a) for m, g, a in zip(topo_names, results["muscle_groups"],
                                                                               sol.activation)]
            res_rows.append((subject, direction, state, sol.total, float(np.abs(sol.residual).max()), sol.status))
        csv(pd.DataFrame(act_rows, columns=["subject", "direction", "state", "muscle", "group", "activation"]),
            "activations.csv")
        csv(pd.DataFrame(res_rows, columns=["subject", "direction", "state", "total_activation",
                                            "max_balance_residual_Nm", "solver_status"]), "activation_residuals.csv")
        if results.get("metrics") is not None and len(results["metrics"]):
            csv(results["metrics"], "metrics.csv")
        plots.impulse_shares(results["impulses"], tmp / "fig1_impulses.png", synthetic)
        first = results["runs"][0].subject
        plots.moment_histories(results["per_run"], results["runs"], results["t"], results["topology"],
                               tmp / "fig2_moments.png", first, ("extension_relaxed", "lateral_relaxed"), synthetic,
                               by="group")
        plots.moment_histories(results["per_run"], results["runs"], results["t"], results["topology"],
                               tmp / "fig3_football.png", first, FOOTBALL_CONDITIONS, synthetic, by="type")
        meta = {"neckjax": __version__, "cohort": cohort.metadata, "options": results["options"],
                "timing_s": results["timing_s"], "runs": len(results["runs"]),
                "moment_arms": results.get("moment_arms", "rigid"), "planar": results.get("planar", True),
                "moment_reference": "T1-C7 joint centre (auxt1jnt), fixed in ground"}
        (tmp / "study.json").write_text(json.dumps(meta, indent=1, default=str) + "\n")
        shares = summary[summary["phase"].isin(["acceleration", "deceleration"])
                         & summary["contributor"].isin(["active_muscle", "passive_muscle", "ligament", "gravity"])]
        pivot = shares.pivot_table(index=["condition", "phase"], columns="contributor", values="mean", sort=False)
        closure = results["closure"]
        lines = ["# neckjax study report", ""]
        if synthetic:
            lines += ["**SYNTHETIC COHORT** — the subjects and impact forces were generated, not measured "
                      f"({cohort.metadata.get('description', '')[:300]}...). Numbers below say what this model does "
                      "with these inputs, not what happened to people.", ""]
        lines += [f"Cohort: {cohort.metadata.get('name')} ({len(cohort.subjects)} subjects); runs: "
                  f"{len(results['runs'])}; muscles: {results['options']['muscles']}; "
                  f"timing: build {results['timing_s']['build']:.0f} s, simulate {results['timing_s']['simulate']:.0f} s, "
                  f"analyse {results['timing_s']['analyse']:.0f} s.", "",
                  "Mean normalized angular impulse (contributor impulse / external impulse of the run; "
                  "+ = in the impact direction):", "", markdown_table(pivot.round(3).reset_index()), "",
                  _closure_sentence(results.get("moment_arms", "rigid"), closure), "",
                  "Figures: fig1_impulses.png, fig2_moments.png, fig3_football.png."]
        (tmp / "report.md").write_text("\n".join(lines) + "\n")
        od.commit()
    finally:
        od.discard()
    log(f"wrote {out}/: impulses.csv, group_impulses.csv, summary.csv, kinematics.csv, activations.csv, figures, report.md")
