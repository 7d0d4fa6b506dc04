"""Command line: ``python -m neckjax <command>``.

Every command has ``--help``, exits non-zero with a one-line reason on bad input, and writes
nothing partial (outputs are written whole, at the end, and only on success).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

USER_ERRORS = (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)


# Modules that add a command: each defines ``add_parser(subparsers)`` (which sets ``func``) and
# keeps its heavy imports inside the command function, so that ``--help`` stays fast.
COMMAND_MODULES: tuple[str, ...] = ("sweep", "fit", "sensitivity", "export_osim")


class CommandError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _enable_x64(precision: str = "float64"):
    import jax

    jax.config.update("jax_enable_x64", precision == "float64")
    _enable_compilation_cache()


def _enable_compilation_cache():
    """JAX's persistent compilation cache, so a repeated command with the same topology does not
    recompile: directory ``$NECKJAX_COMPILATION_CACHE`` ("off" disables it), by default
    ``$XDG_CACHE_HOME/neckjax/xla`` (``~/.cache/neckjax/xla``). Takes effect before the first compile."""
    import os

    import jax

    d = os.environ.get("NECKJAX_COMPILATION_CACHE", "")
    if d.lower() in ("off", "0", "none", "false"):
        return
    if not d:
        d = str(Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "neckjax" / "xla")
    jax.config.update("jax_compilation_cache_dir", d)
    # every program, the small ones of eager operations too (building a cohort's subjects runs ~90
    # of them at ~20 ms of compilation each; a cached command reads them back instead)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    # JAX does not store executables with host callbacks, and equinox's default runtime checks
    # (diffrax's checks of ts and dt0) are host callbacks. With EQX_ON_ERROR=nan they become NaNs,
    # which the commands report as failed runs; the inputs they check are validated before that.
    # The variable is read when equinox is imported (``neckjax`` imports it), hence both lines.
    if os.environ.setdefault("EQX_ON_ERROR", "nan") == "nan":
        import equinox._errors

        if getattr(equinox._errors, "EQX_ON_ERROR", None) == "raise":
            equinox._errors.EQX_ON_ERROR = "nan"


def _cmd_import_osim(args) -> int:
    from .osim import import_osim

    tables = import_osim(args.osim, args.out, table_s1=args.table_s1)
    n = {k: len(v) for k, v in tables.items()}
    print(f"wrote {args.out}: {n['bodies']} bodies, {n['joints']} joints, {n['coordinates']} coordinates, "
          f"{n['muscles']} muscles ({n['muscle_path_points']} path points), {n['bushings']} bushings")
    return 0


def _cmd_pose_analysis(args) -> int:
    _enable_x64(args.precision)
    from .analysis import pose_analysis
    from .io import read_poses, write_csv_atomic
    from .model import load_model

    model = load_model(args.params)
    q, u = read_poses(args.poses, model.topology.coordinate_names)
    table = pose_analysis(model, q, u)
    write_csv_atomic(table, args.out)
    print(f"wrote {args.out}: {len(table)} poses x {table.shape[1]} columns")
    return 0


def trajectory_table(names, ts, q, u):
    """DataFrame of one run: time, the coordinates (rad), then <coordinate>_speed (rad/s)."""
    import numpy as np
    import pandas as pd

    data = {"time": np.asarray(ts)}
    data.update({n: np.asarray(q)[:, k] for k, n in enumerate(names)})
    data.update({f"{n}_speed": np.asarray(u)[:, k] for k, n in enumerate(names)})
    return pd.DataFrame(data)


def run_scenarios(model, specs, where, log=print):
    """Validate and run scenario dicts, batched by static options; returns [(name, table, steps)].

    Raises CommandError naming the run when any run fails (nothing is returned then).
    """
    import time

    import jax
    import numpy as np

    from .io import build_scenario
    from .model import scale_model
    from .simulate import simulate_batch, stack

    built = []
    for i, spec in enumerate(specs):
        w = f"{where}[{i}]" if len(specs) > 1 else where
        sc, opt, scale = build_scenario(model, spec, w)
        built.append((spec.get("name", f"run{i:03d}"), sc, opt, scale_model(model, scale)))
    names = [b[0] for b in built]
    if len(set(names)) != len(names):
        raise CommandError(f"{where}: scenario names must be unique")
    groups = {}
    for k, (_, sc, opt, _) in enumerate(built):
        key = (opt, jax.tree.map(lambda x: x.shape, sc))
        groups.setdefault(key, []).append(k)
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
                from .torso import torso_table

                table = torso_table(table, traj.torso[j])
            out[k] = (names[k], table, int(traj.num_steps[j]))
    return out


def _cmd_simulate(args) -> int:
    _enable_x64(args.precision)
    import pandas as pd

    from .io import read_scenarios, write_csv_atomic
    from .model import load_model

    specs, is_list = read_scenarios(args.scenario)
    model = load_model(args.params)
    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    if args.variant == "mortensen6":  # the .osim's 6-DOF coupled model (neckjax.coupled)
        from .coupled import run_coupled_scenarios

        results = run_coupled_scenarios(args.params, specs, str(args.scenario), log=log)
    else:
        results = run_scenarios(model, specs, str(args.scenario), log=log)
    out = Path(args.out)
    if not is_list:
        write_csv_atomic(results[0][1], out / "trajectory.csv")
        print(f"wrote {out / 'trajectory.csv'} ({results[0][2]} solver steps)")
        return 0
    for name, table, _ in results:
        write_csv_atomic(table, out / name / "trajectory.csv")
    write_csv_atomic(pd.DataFrame({"name": [r[0] for r in results], "solver_steps": [r[2] for r in results]}),
                     out / "runs.csv")
    print(f"wrote {len(results)} trajectories under {out}/<name>/trajectory.csv and {out / 'runs.csv'}")
    return 0


def parse_scale(text: str) -> dict:
    """``--scale``: a JSON object ``{"KEY": factor}`` (inline, or a file's path; a fitted.json's
    ``loss`` entry is ignored). Keys are checked when applied."""
    import json

    p = Path(text)
    try:
        data = json.loads(p.read_text() if p.is_file() else text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CommandError(f"--scale: neither a JSON object nor a JSON file ({e})") from None
    if not isinstance(data, dict):
        raise CommandError('--scale must be a JSON object like {"m_rate": 0.5}')
    data.pop("loss", None)
    for k, v in data.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise CommandError(f"--scale: factor of {k!r} must be a positive number, got {v!r}")
    return data


def _cmd_study(args) -> int:
    _enable_x64(args.precision)
    import time

    from .cohort_io import default_cohort_dir, read_cohort
    from .model import load_model
    from .simulate import Options
    from .study import run_study, write_study

    t0 = time.perf_counter()
    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    cohort = read_cohort(args.cohort or default_cohort_dir())  # validates everything before simulating
    if cohort.metadata.get("synthetic"):
        log(f"cohort {cohort.metadata.get('name')!r} is SYNTHETIC (generated, not measured); reports say so")
    model = load_model(args.params)
    if args.scale:
        from .model import scale_model

        model = scale_model(model, parse_scale(args.scale))
    opts = Options(muscles=args.muscles, log_base=10.0 if args.log_base == "10" else __import__("math").e)
    try:
        results = run_study(model, cohort, opts, strength_reference=args.strength_reference, log=log,
                            moment_arms=args.moment_arms, planar=args.out_of_plane == "locked")
    except RuntimeError as e:
        raise CommandError(f"{e}; nothing written") from None
    write_study(results, cohort, args.out, log=log)
    print(f"study of {len(cohort.subjects)} subjects ({len(results['runs'])} runs) written to {args.out} "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m neckjax", description="neckjax: differentiable head-neck simulator")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("import-osim", help="convert an OpenSim .osim model into parameter tables",
                       description="Read an OpenSim 4.x .osim model and write neckjax's parameter tables.")
    s.add_argument("osim", type=Path, help="the .osim file")
    s.add_argument("--out", type=Path, required=True, help="output directory for the tables")
    s.add_argument("--table-s1", type=Path, default=None,
                   help="Table S1 masses and inertias (default: params/table_s1.csv)")
    s.set_defaults(func=_cmd_import_osim)

    s = sub.add_parser("pose-analysis", help="muscle and ligament lengths, speeds and moment arms for many poses",
                       description="What OpenSim's MuscleAnalysis gives, for many poses at once. POSES.csv: one "
                                   "row per pose, columns named by coordinate (rad) and optionally "
                                   "<coordinate>_speed (rad/s); missing ones are 0.")
    s.add_argument("poses", type=Path, help="POSES.csv")
    s.add_argument("--out", type=Path, required=True, help="output CSV")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: params/)")
    s.add_argument("--precision", choices=("float64", "float32"), default="float64")
    s.set_defaults(func=_cmd_pose_analysis)

    s = sub.add_parser("simulate", help="forward simulation of one scenario or a batch",
                       description="Integrate SCENARIO.json (one scenario object, or a list run as batches) "
                                   "and write DIR/trajectory.csv (a list: DIR/<name>/trajectory.csv and "
                                   "DIR/runs.csv). Nothing is written unless every run succeeded.")
    s.add_argument("scenario", type=Path, help="SCENARIO.json (format: README, 'Scenarios')")
    s.add_argument("--out", type=Path, required=True, help="output directory")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: params/)")
    s.add_argument("--precision", choices=("float64", "float32"), default="float64")
    s.add_argument("--quiet", action="store_true", help="no progress messages")
    s.add_argument("--variant", choices=("kuo20", "mortensen6"), default="kuo20",
                   help="the paper's 20-DOF model (default) or the .osim's 6-DOF coupled model (README)")
    s.set_defaults(func=_cmd_simulate)

    s = sub.add_parser("study", help="the paper's study: 40 mild + 20 football impacts, impulses, figures",
                       description="Subject-specific models, activation estimation, the 40 mild impacts and "
                                   "20 football impacts of a cohort in vmapped groups over the local devices, moment and angular-impulse "
                                   "analysis, tables and figures (README: 'The study').")
    s.add_argument("--cohort", type=Path, default=None, help="cohort directory (default: the embedded, synthetic one)")
    s.add_argument("--out", type=Path, required=True, help="output directory (replaced as a whole)")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: params/)")
    s.add_argument("--muscles", choices=("rigid", "compliant"), default="rigid")
    s.add_argument("--log-base", choices=("e", "10"), default="e", help="base of the ligament rate law's log")
    s.add_argument("--strength-reference", choices=("paper", "model"), default="paper",
                   help="scale muscle strength against the paper's baseline (69.3 N, 28.6 N) or this model's")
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
    s.set_defaults(func=_cmd_study)

    for name in COMMAND_MODULES:
        importlib.import_module(f"{__package__}.{name}").add_parser(sub)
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


def console_main() -> None:
    raise SystemExit(main())
