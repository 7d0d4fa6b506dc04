"""Where a two-factor kinematics recovery stops, against the noise floor of its loss.

    python scripts/recovery_noise_floor.py --t-end 0.3 [--ftol 1e-12] [--steps 20] --out DIR

Simulates the posterior impact with m_rate x0.5 and E_lin:AF x1.3 (the "measured" trajectory,
written by ``neckjax simulate``), fits both factors back from 1 with the fitter's defaults (or
``--ftol``), then measures the loss's noise floor: the loss at the true factors, and at four
points 1e-7 (in the optimiser's z) around them. Prints the fit's history with each factor's
relative error and the floor; writes ``DIR/history.csv`` and ``DIR/floor.json``. The table in
docs/fitting.md ("When a start stops") comes from this script at 300 and 200 ms, with the
default ftol and with ``--ftol 0``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from neckjax.cli import main as cli  # noqa: E402
from neckjax.fit.optimizer import optimize  # noqa: E402
from neckjax.fit.problem import FitSettings, build_problem, objective, z_of  # noqa: E402
from neckjax.params.resources import example_path  # noqa: E402

TRUTH = {"m_rate": 0.5, "E_lin:AF": 1.3}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--t-end", type=float, default=0.3)
    p.add_argument("--ftol", type=float, default=FitSettings.ftol)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    spec = json.loads(example_path("posterior_impact").read_text())
    spec["t_end"] = a.t_end
    (a.out / "scenario.json").write_text(json.dumps(spec))
    (a.out / "truth.json").write_text(json.dumps(dict(spec, scale=TRUTH)))
    if cli(["simulate", str(a.out / "truth.json"), "--out", str(a.out / "measured"), "--quiet", "--force"]) != 0:
        raise SystemExit("simulate failed")
    keys = list(TRUTH)
    problem = build_problem("kinematics", a.out / "measured" / "trajectory.csv", keys, a.out / "scenario.json",
                            log=lambda *x: None)
    settings = FitSettings(steps=a.steps, ftol=a.ftol)
    _, _, history, _ = optimize(problem, settings, log=lambda s: print(s, flush=True))
    h = pd.DataFrame(history)
    for k in keys:
        h[f"error[{k}]"] = h[f"factor[{k}]"] / TRUTH[k] - 1
    f = jax.jit(objective(problem, settings))
    zt = z_of(np.array([TRUTH[k] for k in keys]), settings)
    rng = np.random.default_rng(0)
    near = [float(f(jnp.asarray(zt + 1e-7 * rng.standard_normal(len(keys))))) for _ in range(4)]
    floor = {"t_end_s": a.t_end, "ftol": a.ftol, "loss_at_truth": float(f(jnp.asarray(zt))),
             "loss_1e-7_from_truth": near, "steps": len(h), "stop": history[-1]["stop"]}
    pd.set_option("display.width", 200)
    print(h[["step", "loss", "grad_norm", "evaluations", *[f"error[{k}]" for k in keys], "stop"]].to_string())
    print(json.dumps(floor, indent=1))
    h.to_csv(a.out / "history.csv", index=False)
    (a.out / "floor.json").write_text(json.dumps(floor, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
