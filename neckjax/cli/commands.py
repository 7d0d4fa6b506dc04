"""Command line: ``python -m neckjax <command>``.

Every command has ``--help``, exits non-zero with a one-line reason on bad input, and writes
nothing partial (outputs are written whole, at the end, and only on success). Output paths are
checked before anything is computed, and no command deletes a file it did not write
(:mod:`neckjax.core.outputs`).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from ..core.errors import USER_ERRORS, CommandError
from ..core.runtime import enable_x64
from ..simulate.output import trajectory_table
from ..simulate.scenario import parse_scale

# Modules that add a command: each defines ``add_parser(subparsers)`` (which sets ``func``) and
# keeps its heavy imports inside the command function, so that ``--help`` stays fast.
COMMAND_MODULES: tuple[str, ...] = (
    "neckjax.sweep.command",
    "neckjax.fit.command",
    "neckjax.fit.sensitivity",
    "neckjax.opensim.export",
    "neckjax.study.validate",
)


def _cmd_import_osim(args) -> int:
    from ..core.outputs import claim_dir
    from ..params.osim import import_osim
    from ..params.resources import DEFAULT_OSIM

    od = claim_dir(args.out, "import-osim", args.force)
    try:
        tables = import_osim(args.osim or DEFAULT_OSIM, od.staging(), table_s1=args.table_s1)
        od.commit()
    finally:
        od.discard()
    n = {k: len(v) for k, v in tables.items()}
    print(f"wrote {args.out}: {n['bodies']} bodies, {n['joints']} joints, {n['coordinates']} coordinates, "
          f"{n['muscles']} muscles ({n['muscle_path_points']} path points), {n['bushings']} bushings")
    return 0


def _cmd_pose_analysis(args) -> int:
    enable_x64(args.precision)
    from ..analysis.metrics import pose_analysis
    from ..core.files import write_csv_atomic
    from ..core.outputs import claim_file
    from ..model.build import load_model
    from ..params.tables import read_poses

    claim_file(args.out, args.force)
    model = load_model(args.params)
    q, u = read_poses(args.poses, model.topology.coordinate_names)
    table = pose_analysis(model, q, u)
    write_csv_atomic(table, args.out)
    print(f"wrote {args.out}: {len(table)} poses x {table.shape[1]} columns")
    return 0


def run_scenarios(model, specs, where, log=print, ranges=None, head=False):
    """Validate and run scenario dicts, batched by static options; returns
    [(name, table, steps, warning, head table, injury table)] (the last two None without ``head``
    and for a free torso; :mod:`neckjax.analysis.head`).

    ``ranges``: (n_dof, 2) coordinate ranges (:func:`neckjax.params.tables.coordinate_ranges`); a run whose
    coordinates leave them gets a warning ('' otherwise). Raises CommandError naming the run when
    any run fails (nothing is returned then).
    """
    import time

    import jax
    import numpy as np

    from ..model.build import scale_model
    from ..params.tables import check_memory, range_warning, run_bytes, scenario_names
    from ..simulate.ode import simulate_batch, stack
    from ..simulate.scenario import build_scenario

    names = scenario_names(specs, where)
    built = []
    for i, spec in enumerate(specs):
        w = f"{where}[{i}]" if len(specs) > 1 else where
        sc, opt, scale = build_scenario(model, spec, w)
        built.append((names[i], sc, opt, scale_model(model, scale)))
    groups = {}
    for k, (_, sc, opt, _) in enumerate(built):
        key = (opt, jax.tree.map(lambda x: x.shape, sc))
        groups.setdefault(key, []).append(k)
    for (opt, _), idx in groups.items():  # every group's memory, before anything is compiled
        sc = built[idx[0]][1]
        check_memory(run_bytes(model.topology, opt, int(sc.ts.shape[-1]), len(idx), sc.q0.dtype.itemsize),
                     f"{where}: {len(idx)} run(s) of {int(sc.ts.shape[-1])} output samples")
    out = [None] * len(built)
    for (opt, _), idx in groups.items():
        t0 = time.perf_counter()
        log(f"integrating {len(idx)} run(s) ({opt.muscles} muscles, ligaments {'on' if opt.ligaments else 'off'}, "
            f"bushings {'on' if opt.bushings else 'off'})...")
        traj = simulate_batch(stack([built[k][3] for k in idx]), stack([built[k][1] for k in idx]), opt,
                              model_batched=True)
        traj = jax.device_get(traj)
        log(f"  done in {time.perf_counter() - t0:.1f} s (compile included), steps {[int(s) for s in traj.num_steps]}")
        reasons = {1: "the solver reached its step limit", 2: "the solver failed (step size or non-finite state)"}
        for j, k in enumerate(idx):
            finite = np.all(np.isfinite(traj.q[j])) and np.all(np.isfinite(traj.u[j]))
            if traj.result[j] != 0 or not finite:
                why = reasons.get(int(traj.result[j]), "non-finite state")
                raise CommandError(f"run {names[k]!r}: {why}; nothing written")
            table = trajectory_table(model.topology.coordinate_names, traj.ts[j], traj.q[j], traj.u[j])
            if traj.torso is not None:  # free torso: its six coordinates and their rates
                from ..dynamics.torso import torso_table

                table = torso_table(table, traj.torso[j])
            warning = range_warning(np.asarray(traj.q[j]), model.topology.coordinate_names, ranges)
            if warning:  # (also with --quiet: a result to read with care)
                print(f"warning: run {names[k]!r}: {warning}", file=sys.stderr)
            tables = _head_tables(built[k][3], built[k][1], opt, traj, j) if head else (None, None)
            out[k] = (names[k], table, int(traj.num_steps[j]), warning) + tables
    return out


def _head_tables(model, scenario, opt, traj, j):
    """(head.csv, injury.csv) tables of run ``j`` of a batch; (None, None) for a free torso."""
    from ..analysis.head import head_samples, head_table, injury_table

    if opt.free_torso:
        return None, None
    s = head_samples(model, scenario, opt, traj.ts[j], traj.q[j], traj.u[j], traj.fiber[j])
    return head_table(traj.ts[j], s), injury_table(traj.ts[j], s)


def _write_head(result, out: Path) -> None:
    from ..core.files import write_csv_atomic

    if len(result) > 4 and result[4] is not None:  # (the coupled variant has none)
        write_csv_atomic(result[4], out / "head.csv")
        write_csv_atomic(result[5], out / "injury.csv")


def _cmd_simulate(args) -> int:
    enable_x64(args.precision)
    import pandas as pd

    from ..core.files import write_csv_atomic
    from ..core.outputs import claim_dir
    from ..model.build import load_model
    from ..params.tables import scenario_names
    from ..simulate.scenario import read_scenarios

    if args.example is not None:
        from ..params.resources import example_path

        args.scenario = example_path(args.example)
    specs, is_list = read_scenarios(args.scenario)
    names = scenario_names(specs, str(args.scenario)) if is_list else []
    od = claim_dir(args.out, "simulate", args.force,
                   names=[f"{n}/trajectory.csv" for n in names] + ["runs.csv"] if is_list else ["trajectory.csv"])
    model = load_model(args.params)
    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    if args.variant == "mortensen6":  # the .osim's 6-DOF coupled model (neckjax.simulate.coupled)
        from ..simulate.coupled import run_coupled_scenarios

        results = run_coupled_scenarios(args.params, specs, str(args.scenario), log=log)
    else:
        from ..params.tables import coordinate_ranges

        results = run_scenarios(model, specs, str(args.scenario), log=log, head=not args.no_head,
                                ranges=coordinate_ranges(args.params, model.topology.coordinate_names))
    out = Path(args.out)
    try:
        tmp = od.staging()
        if not is_list:
            write_csv_atomic(results[0][1], tmp / "trajectory.csv")
            _write_head(results[0], tmp)
        else:
            for r in results:
                write_csv_atomic(r[1], tmp / r[0] / "trajectory.csv")
                _write_head(r, tmp / r[0])
            write_csv_atomic(pd.DataFrame({"name": [r[0] for r in results], "solver_steps": [r[2] for r in results],
                                           "warning": [r[3] if len(r) > 3 else "" for r in results]}),
                             tmp / "runs.csv")
        od.commit()
    finally:
        od.discard()
    if not is_list:
        print(f"wrote {out / 'trajectory.csv'} ({results[0][2]} solver steps)")
        return 0
    print(f"wrote {len(results)} trajectories under {out}/<name>/trajectory.csv and {out / 'runs.csv'}")
    return 0


def calibration_scale(path, log) -> dict:
    """``study --calibration DIR``: the calibration's ``scale`` (its tissue factors). The study sets
    its own activations, so the calibration's ``activation`` and ``reflex`` do not apply; model
    options other than the study's are refused."""
    from ..study.validate import read_calibration

    cal = read_calibration(path)
    opts = {k: v for k, v in cal.get("model", {}).items() if k not in ("muscles", "log_base")}
    if opts:
        raise CommandError(f"{path}: the study runs its own model options; the calibration sets "
                           f"{', '.join(sorted(opts))}")
    skipped = [k for k in ("activation", "reflex", "initial", "locked", "solver") if k in cal]
    if skipped:
        log(f"calibration {path}: its scale applies; its {', '.join(skipped)} do not (the study sets its own)")
    return dict(cal.get("scale", {}))


def _cmd_study(args) -> int:
    enable_x64(args.precision)
    import time

    from ..core.outputs import claim_dir
    from ..model.build import load_model
    from ..params.cohort_io import default_cohort_dir, read_cohort
    from ..study.runs import STUDY_FILES, run_study, study_options, write_study

    t0 = time.perf_counter()
    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    od = claim_dir(args.out, "study", args.force, names=STUDY_FILES)  # before anything is computed
    cohort = read_cohort(args.cohort or default_cohort_dir())  # validates everything before simulating
    if cohort.metadata.get("synthetic"):
        log(f"cohort {cohort.metadata.get('name')!r} is SYNTHETIC (generated, not measured); reports say so")
    model = load_model(args.params)
    from ..model.build import scale_model

    if args.calibration:
        model = scale_model(model, calibration_scale(args.calibration, log))
    if args.scale:  # on top of the calibration's
        model = scale_model(model, parse_scale(args.scale))
    if args.precision == "float32":
        log("float32: the study's accuracy contract is measured for float64 only")
    opts = study_options(args.muscles, log_base=10.0 if args.log_base == "10" else __import__("math").e)
    try:
        results = run_study(model, cohort, opts, strength_reference=args.strength_reference, log=log,
                            moment_arms=args.moment_arms, planar=args.out_of_plane == "locked")
    except RuntimeError as e:
        raise CommandError(f"{e}; nothing written") from None
    write_study(results, cohort, od, log=log)
    print(f"study of {len(cohort.subjects)} subjects ({len(results['runs'])} runs) written to {args.out} "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from ..core.outputs import add_force_argument

    p = argparse.ArgumentParser(prog="python -m neckjax", description="neckjax: differentiable head-neck simulator")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("import-osim", help="convert an OpenSim .osim model into parameter tables",
                       description="Read an OpenSim 4.x .osim model and write neckjax's parameter tables.")
    s.add_argument("osim", type=Path, nargs="?", default=None,
                   help="the .osim file (default: the packaged source model, Mortensen et al. 2018)")
    s.add_argument("--out", type=Path, required=True, help="output directory for the tables")
    s.add_argument("--table-s1", type=Path, default=None,
                   help="Table S1 masses and inertias (default: the packaged params/table_s1.csv)")
    add_force_argument(s)
    s.set_defaults(func=_cmd_import_osim)

    s = sub.add_parser("pose-analysis", help="muscle and ligament lengths, speeds and moment arms for many poses",
                       description="What OpenSim's MuscleAnalysis gives, for many poses at once. POSES.csv: one "
                                   "row per pose, columns named by coordinate (rad) and optionally "
                                   "<coordinate>_speed (rad/s); missing ones are 0.")
    s.add_argument("poses", type=Path, help="POSES.csv")
    s.add_argument("--out", type=Path, required=True, help="output CSV")
    s.add_argument("--force", action="store_true", help="replace an existing output CSV")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: packaged tables)")
    s.add_argument("--precision", choices=("float64", "float32"), default="float64")
    s.set_defaults(func=_cmd_pose_analysis)

    from ..params.resources import example_names

    s = sub.add_parser("simulate", help="forward simulation of one scenario or a batch",
                       description="Integrate SCENARIO.json (one scenario object, or a list run as batches) "
                                   "or a packaged example, and write DIR/trajectory.csv (a list: "
                                   "DIR/<name>/trajectory.csv and DIR/runs.csv). Nothing is written unless "
                                   "every run succeeded.")
    what = s.add_mutually_exclusive_group(required=True)
    what.add_argument("scenario", type=Path, nargs="?", default=None, metavar="SCENARIO",
                      help="SCENARIO.json (format: README, 'Scenarios')")
    what.add_argument("--example", choices=example_names(), default=None, metavar="NAME",
                      help="run a packaged example scenario instead: " + ", ".join(example_names()))
    s.add_argument("--out", type=Path, required=True, help="output directory")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: packaged tables)")
    s.add_argument("--precision", choices=("float64", "float32"), default="float64")
    s.add_argument("--quiet", action="store_true", help="no progress messages")
    s.add_argument("--variant", choices=("kuo20", "mortensen6"), default="kuo20",
                   help="the paper's 20-DOF model (default) or the .osim's 6-DOF coupled model (README)")
    add_force_argument(s)
    s.add_argument("--no-head", action="store_true",
                   help="no head.csv and injury.csv (head kinematics, neck loads, HIC15, BrIC, Nij)")
    s.set_defaults(func=_cmd_simulate)

    s = sub.add_parser("study", help="the paper's study: 40 mild + 20 football impacts, impulses, figures",
                       description="Subject-specific models, activation estimation, the 40 mild impacts and "
                                   "20 football impacts of a cohort in vmapped groups over the local devices, moment and angular-impulse "
                                   "analysis, tables and figures (README: 'The study').")
    s.add_argument("--cohort", type=Path, default=None, help="cohort directory (default: the embedded, synthetic one)")
    s.add_argument("--out", type=Path, required=True,
                   help="output directory (a previous study's files are replaced, nothing else)")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: packaged tables)")
    s.add_argument("--muscles", choices=("rigid", "compliant"), default="rigid")
    s.add_argument("--log-base", choices=("e", "10"), default="e", help="base of the ligament rate law's log")
    s.add_argument("--strength-reference", choices=("paper", "model"), default="paper",
                   help="scale muscle strength against the paper's baseline (69.3 N, 28.6 N) or this model's")
    s.add_argument("--calibration", type=Path, default=None,
                   help="a calibration folder (validate nbdl's, e.g. fits/nbdl-15g-frontal): its scale factors "
                        "apply to the base model; --scale multiplies on top")
    s.add_argument("--scale", default=None, help='factors on the base model before the subjects are made, as the '
                                                 'scenario "scale": JSON (e.g. \'{"m_rate": 0.07}\') or a file '
                                                 '(a fit\'s fitted.json)')
    s.add_argument("--moment-arms", choices=("rigid", "along-run"), default="rigid",
                   help="eq. 10's dl/dtheta for a rotation of the head carried rigidly by the neck about T1-C7 "
                        "(default: moments about that point, impulses close on the head-neck angular momentum) "
                        "or along the simulated motion (README: 'Moment arms')")
    s.add_argument("--out-of-plane", choices=("locked", "free"), default="locked",
                   help="locked (default, as the paper): every run moves in its plane only, the other coordinates "
                        "of every level held at their initial value; free: every coordinate free (3-D runs)")
    s.add_argument("--precision", choices=("float64", "float32"), default="float64")
    s.add_argument("--quiet", action="store_true")
    add_force_argument(s)
    s.set_defaults(func=_cmd_study)

    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return int(args.func(args) or 0)
    except (CommandError, *USER_ERRORS) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"{parser.prog} {args.command}: error: {msg}", file=sys.stderr)
        return 2
