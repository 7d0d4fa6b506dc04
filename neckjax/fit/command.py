"""Fit multiplicative parameter factors to data by gradients through the model.

``python -m neckjax.fit --scenario S.json --target T --fit KEYS --out DIR`` (the same as
``python -m neckjax fit ...``). KEYS are the scenario ``scale`` keys (``m_rate``,
``E_lin:AF``, ...), one factor each, optimized in log space inside bounds: the factor is
``exp(lo + (hi - lo) * sigmoid(z))`` with ``lo, hi = log(lower), log(upper)``, so the optimizer
works on an unconstrained ``z`` and every iterate is inside the bounds.

Optimizer: L-BFGS (optax, zoom line search) by default: the problems are small (one to a few
dozen factors), deterministic and smooth almost everywhere, where a quasi-Newton method
converges in tens of iterations; each iteration costs one value-and-gradient evaluation (plus
line-search evaluations). Adam (``--optimizer adam``) is there for rough losses.

Several starts: the first from all factors 1, the others log-uniform in the inner half of the
bounds (seeded); the best end point wins. After every step the fit's state goes to
``DIR/checkpoint/`` (optimizer state, history, configuration with input hashes), so that
``--resume DIR`` continues an interrupted fit exactly where it stopped. The results
(``fitted.json``, ``history.csv``, ``report.md`` + figures, ``provenance.json``) are written
only when the fit has finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from .optimizer import CHECKPOINT, CHECKPOINT_FILE, optimize
from .problem import FitSettings, Problem, build_problem
from .report import at_bound, provenance, sha256, write_results

FIT_FILES = ("fitted.json", "history.csv", "report.md", "provenance.json", "loss.png", "fit.png",
             f"{CHECKPOINT}/config.json", f"{CHECKPOINT}/state.npz")  # what a fit writes into --out


# --- the problem: loss of the log factors --------------------------------------------------------


# --- optimization with checkpoints ---------------------------------------------------------------


# --- outputs ---------------------------------------------------------------------------------------


def fit_inputs(problem: Problem, params=None) -> dict:
    """What a resumed fit must find unchanged: every input file's hash, the parameter tables'
    (``--params``, default the package's) and neckjax's version."""
    from .. import __version__
    from ..params.tables import PARAMS_DIR

    inputs = {k: {"path": str(v), "sha256": sha256(Path(v))} for k, v in problem.inputs.items()}
    pdir = Path(params) if params else PARAMS_DIR
    inputs["params"] = {"path": str(params) if params else "(default parameter tables)", "sha256": sha256(pdir)}
    inputs["neckjax"] = {"path": "neckjax version", "sha256": __version__}
    return inputs


# --- command line ----------------------------------------------------------------------------------

def add_arguments(s: argparse.ArgumentParser):
    s.add_argument("--scenario", type=Path, default=None,
                   help="SCENARIO.json: the run(s) for a kinematics target; for the other kinds its model "
                        "options (log_base, smooth_ligaments) and scale")
    s.add_argument("--target", type=Path, nargs="+", default=None,
                   help="the data (docs/fitting.md: file formats); nbdl: one or more volunteers' files or folders")
    s.add_argument("--target-kind", choices=("material", "rate", "fsu", "kinematics", "nbdl"), default=None,
                   help="default: nbdl with a 'head_y_rot_deg' column, kinematics with --scenario and a CSV with a "
                        "'time' column, rate with a 'rate_mm_s' column, fsu with 'rotation_deg', material otherwise")
    s.add_argument("--channels", default=None,
                   help="nbdl: comma list of head channels to fit (head_y_rot_deg, head_x_disp_mm, head_z_disp_mm; "
                        "default head_y_rot_deg)")
    s.add_argument("--fit", dest="keys", default=None, help="comma list of scale keys, e.g. m_rate,E_lin:AF")
    s.add_argument("--out", type=Path, default=None, help="output directory")
    s.add_argument("--resume", type=Path, default=None, help="continue the interrupted fit in this directory")
    s.add_argument("--optimizer", choices=("lbfgs", "adam"), default="lbfgs")
    s.add_argument("--steps", type=int, default=FitSettings.steps, help="steps per start (default %(default)s)")
    s.add_argument("--starts", type=int, default=1, help="number of starts (first: all factors 1)")
    s.add_argument("--bounds", type=float, nargs=2, default=(FitSettings.lower, FitSettings.upper),
                   metavar=("LOWER", "UPPER"), help="bounds of every factor (default %(default)s)")
    s.add_argument("--learning-rate", type=float, default=FitSettings.learning_rate, help="adam only")
    s.add_argument("--ftol", type=float, default=FitSettings.ftol,
                   help="a start stops when its loss falls below this: the loss's noise floor, where one is "
                        "known (default %(default)s)")
    s.add_argument("--gtol", type=float, default=FitSettings.gtol,
                   help="a start stops when its gradient norm falls below this (default %(default)s)")
    s.add_argument("--stall-rtol", type=float, default=FitSettings.stall_rtol,
                   help="a start stops when its loss falls by less than this (relative) in --stall-steps "
                        "steps in a row (default %(default)s)")
    s.add_argument("--stall-steps", type=int, default=FitSettings.stall_steps, help="(default %(default)s)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--include-excluded", action="store_true",
                   help="material: also the curves marked (x), which Mattucci & Cronin excluded")
    s.add_argument("--ratio-column", default="ratio",
                   help="rate: the column to fit (e.g. ratio_q1, ratio_q3); rows without a value are left out")
    s.add_argument("--note", default="", help="a line on the data for the report (e.g. that they are synthetic)")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: packaged tables)")
    s.add_argument("--quiet", action="store_true")
    from ..core.outputs import add_force_argument

    add_force_argument(s)


def _guess_kind(target: Path) -> str:
    if target.is_file():
        try:
            head = target.read_text(errors="replace").splitlines()
        except OSError:
            head = []
        cols = next((ln for ln in head if ln.strip() and not ln.startswith("#")), "").split(",")
        cols = [c.strip() for c in cols]
        if "head_y_rot_deg" in cols:
            return "nbdl"
        if "rate_mm_s" in cols:
            return "rate"
        if "rotation_deg" in cols:
            return "fsu"
        if "time" in cols:
            return "kinematics"
    return "material"


def run(args) -> int:
    from ..core.errors import CommandError
    from ..core.runtime import enable_x64

    enable_x64("float64")
    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    argv = list(getattr(args, "argv", []))
    from ..core.outputs import claim_dir

    force = bool(getattr(args, "force", False))
    if args.resume is not None:
        out = Path(args.resume)
        if not out.is_dir():
            raise CommandError(f"{out}: no interrupted fit to resume (no such directory)")
        od = claim_dir(out, "fit", force)
        cfg_path = out / CHECKPOINT / "config.json"
        if not od.resumable or not cfg_path.is_file() or not (out / CHECKPOINT / CHECKPOINT_FILE).is_file():
            raise CommandError(f"{out}: no interrupted fit to resume (no {CHECKPOINT}/config.json and "
                               f"{CHECKPOINT}/{CHECKPOINT_FILE} of a fit)")
        cfg = json.loads(cfg_path.read_text())
        a = cfg["args"]
        for name, rec in cfg["inputs"].items():
            if name == "neckjax":
                from .. import __version__

                if rec["sha256"] != __version__:
                    raise CommandError(f"{out}: the fit started with neckjax {rec['sha256']}, this is "
                                       f"{__version__}; start a new fit")
                continue
            path = Path(rec["path"]) if name != "params" else (Path(a["params"]) if a["params"] else None)
            if name == "params":
                from ..params.tables import PARAMS_DIR

                path = path or PARAMS_DIR
            if sha256(path) != rec["sha256"]:
                raise CommandError(f"{rec['path']}: the {name} changed since the fit started; start a new fit")
        if "params" not in cfg["inputs"]:
            raise CommandError(f"{out}: the checkpoint has no fingerprint of the parameter tables (an older "
                               "neckjax); start a new fit")
        problem = build_problem(a["kind"], a["target"], a["keys"], a["scenario"], a["params"],
                                a["include_excluded"], log, a["ratio_column"], a.get("channels"))
        settings = FitSettings(**cfg["settings"])
        note, argv = a["note"], cfg["argv"]
        od.open_in_place()
    else:
        if args.target is None or args.keys is None or args.out is None:
            raise CommandError("--target, --fit and --out are required (or --resume DIR)")
        out = Path(args.out)
        od = claim_dir(out, "fit", force, names=FIT_FILES)  # before anything is computed
        if od.resumable and not force and (out / "fitted.json").exists():
            raise CommandError(f"{out}: holds a finished fit (fitted.json); choose another --out (or --force)")
        if od.resumable and not force and (out / CHECKPOINT).exists():
            raise CommandError(f"{out}: holds an unfinished fit; continue it with --resume {out} (or --force)")
        kind = args.target_kind or _guess_kind(args.target[0])
        if kind != "nbdl" and len(args.target) != 1:
            raise CommandError(f"--target: a {kind} target is one file or directory")
        channels = args.channels.split(",") if args.channels else None
        settings = FitSettings(optimizer=args.optimizer, steps=args.steps, starts=args.starts,
                               lower=args.bounds[0], upper=args.bounds[1], learning_rate=args.learning_rate,
                               ftol=args.ftol, gtol=args.gtol, stall_rtol=args.stall_rtol,
                               stall_steps=args.stall_steps, seed=args.seed)
        keys = args.keys.split(",")
        target = [str(t) for t in args.target] if kind == "nbdl" else str(args.target[0])
        problem = build_problem(kind, target, keys, args.scenario, args.params, args.include_excluded, log,
                                args.ratio_column, channels)
        from . import targets as T

        note = args.note
        fnote = T.file_note(Path(args.target[0]))
        if not note and "synthetic" in fnote.lower():
            note = fnote  # a synthetic target says so in every report made from it
        cfg = {"args": {"kind": kind, "target": target, "keys": list(problem.keys), "channels": channels,
                        "scenario": str(args.scenario) if args.scenario else None,
                        "params": str(args.params) if args.params else None,
                        "include_excluded": args.include_excluded, "note": note,
                        "ratio_column": args.ratio_column},
               "settings": dataclasses.asdict(settings), "argv": argv,
               "inputs": fit_inputs(problem, args.params)}
        from ..core.files import write_text_atomic

        od.open_in_place()
        if od.resumable:  # --force over a previous fit: its files go
            od.start_afresh()
        write_text_atomic(json.dumps(cfg, indent=1), out / CHECKPOINT / "config.json")
        od.record(f"{CHECKPOINT}/config.json", f"{CHECKPOINT}/{CHECKPOINT_FILE}")
    log(f"fitting {', '.join(problem.keys)} to {problem.describe}; loss at factors 1: "
        f"{problem.extra['initial_loss']:.4e}")
    try:
        fitted, loss, history, _ = optimize(problem, settings, out / CHECKPOINT, resume=args.resume is not None,
                                            log=log)
    except KeyboardInterrupt:
        print(f"interrupted; everything so far is in {out / CHECKPOINT}; continue with "
              f"python -m neckjax.fit --resume {out}", file=sys.stderr)
        return 130
    try:  # the results in a temporary sibling, moved into place; the checkpoint's files go then
        write_results(od.staging(), problem, settings, fitted, loss, history,
                      provenance(problem, settings, argv, cfg["args"]["params"]), note)
        od.commit()
    finally:
        od.discard()
    print(f"fitted {', '.join(f'{k}={v:.6g}' for k, v in fitted.items())} (loss {loss:.4e}); wrote {out}/fitted.json, "
          "history.csv, report.md, provenance.json")
    for k, v in fitted.items():
        if at_bound(v, settings):
            print(f"warning: {k} ended at a bound ({v:.4g}); widen --bounds", file=sys.stderr)
    return 0


def add_parser(sub):
    s = sub.add_parser("fit", help="fit parameter factors to data (material, rate, fsu or kinematics targets)",
                       description=__doc__.split("\n\n")[0] + " Same as python -m neckjax.fit.")
    add_arguments(s)
    s.set_defaults(func=run)


