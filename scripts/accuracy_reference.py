"""The reference of the study's accuracy contract (neckjax.study.accuracy), and a check against it.

    python scripts/accuracy_reference.py write [--out tests/data/accuracy/study_dopri8.npz]
    python scripts/accuracy_reference.py check [--ref ...] [--solver tsit5] [--rtol 1e-6 --atol 1e-8] [--pcoeff 0 --icoeff 1]
        [--load-breakpoints on|off] [--save F]

``write`` runs the default study (embedded SYNTHETIC cohort, planar runs, rigid tendons) with
Dopri8 at rtol 1e-10 and writes the compared outputs. ``check`` runs the study with the given
options and prints each error against the reference, its worst run, the contract's bound and the
solver steps, as JSON. Without options it checks the study's own (``neckjax.study.STUDY_SOLVER``);
each given option replaces one of them, so give ``--atol`` with ``--rtol``, and ``--pcoeff 0
--icoeff 1`` for the integral controller.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import os

from neckjax.__main__ import compile_level

os.environ["XLA_FLAGS"] = compile_level(os.environ.get("XLA_FLAGS", ""))  # the commands' compile level

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import neckjax  # noqa: E402
from neckjax.params.cohort_io import default_cohort_dir, read_cohort  # noqa: E402
from neckjax.simulate.ode import Options  # noqa: E402
from neckjax.study import accuracy as ACC  # noqa: E402
from neckjax.study import run_study, study_options  # noqa: E402

DEFAULT_REF = Path(__file__).resolve().parent.parent / "tests" / "data" / "accuracy" / "study_dopri8.npz"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write")
    w.add_argument("--out", type=Path, default=DEFAULT_REF)
    c = sub.add_parser("check")
    c.add_argument("--ref", type=Path, default=DEFAULT_REF)
    for name, typ in (("solver", str), ("rtol", float), ("atol", float), ("pcoeff", float), ("icoeff", float),
                      ("max_steps", int)):
        c.add_argument(f"--{name.replace('_', '-')}", type=typ)
    c.add_argument("--load-breakpoints", choices=("on", "off"),
                   help="end steps at the load's sample times (Options.load_breakpoints)")
    c.add_argument("--lanes", type=int)
    c.add_argument("--save", type=Path, help="also write the compared outputs here (.npz)")
    a = p.parse_args(argv)
    model = neckjax.load_model()
    cohort = read_cohort(default_cohort_dir())
    if a.cmd == "write":
        t0 = time.perf_counter()
        res = run_study(model, cohort, options=Options(muscles="rigid", **ACC.REFERENCE_OPTIONS))
        steps = np.asarray(res["trajectory"].num_steps)
        note = (f"default study, embedded SYNTHETIC cohort, {ACC.REFERENCE_OPTIONS}; solver steps "
                f"{int(steps.min())}-{int(steps.max())}; {time.perf_counter() - t0:.0f} s")
        ACC.save_reference(ACC.contract_outputs(res), a.out, note)
        print(f"wrote {a.out}: {note}")
        return 0
    kw = {k: getattr(a, k) for k in ("solver", "rtol", "atol", "pcoeff", "icoeff", "max_steps")
          if getattr(a, k) is not None}
    if a.load_breakpoints:
        kw["load_breakpoints"] = a.load_breakpoints == "on"
    t0 = time.perf_counter()
    res = run_study(model, cohort, options=study_options(**kw), lanes=a.lanes, log=lambda *x: None)
    wall = time.perf_counter() - t0
    out = ACC.contract_outputs(res)
    if a.save:
        ACC.save_reference(out, a.save, f"default study, {kw or 'default options'}, lanes {a.lanes}")
    err = ACC.contract_errors(out, ACC.load_reference(a.ref))
    steps = np.asarray(res["trajectory"].num_steps)
    print(json.dumps({"options": kw, "lanes": a.lanes, "errors": {k: err[k] for k in ACC.CONTRACT},
                      "bounds": ACC.CONTRACT, "worst": err["worst"],
                      "meets": all(err[k] <= ACC.CONTRACT[k] for k in ACC.CONTRACT),
                      "solver_steps_total": int(steps.sum()), "integration_s": res["timing_s"]["simulate"],
                      "wall_s": wall}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
