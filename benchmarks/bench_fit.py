"""Cost of one fit step against a forward batch: the gradient of a 40-run trajectory loss with
respect to every ligament parameter, by reverse mode through the solver.

    python benchmarks/bench_fit.py [--runs 40] [--muscles rigid]

The 40 impacts of ``bench_batch.py`` (mild posterior and lateral half-sine pushes, 300 ms),
float64. Forward: the compiled batch (``simulate_batch``) and the compiled loss. Gradient:
``jax.value_and_grad`` of the loss (mean squared coordinate error against a reference batch) with
respect to log-factors on all six parameters of all 80 ligament elements (480 numbers), i.e.
the fitter's step without its line search. Compile and run times are reported separately.
Results go to ``benchmarks/results/bench_fit.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from datetime import date
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from bench_batch import OUT, build, impact_spec, machine  # noqa: E402

import neckjax  # noqa: E402
from neckjax.simulate.ode import simulate_batch, solve  # noqa: E402

FIELDS = ("rest_length", "area", "toe_strain", "E_toe", "E_lin", "m_rate")


def perturbed(model, logf):
    lig = model.ligaments
    for k, f in enumerate(FIELDS):
        lig = eqx.tree_at(lambda L, f=f: getattr(L, f), lig, getattr(lig, f) * jnp.exp(logf[k]))
    return eqx.tree_at(lambda m: m.ligaments, model, lig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=40)
    p.add_argument("--muscles", choices=("rigid", "compliant"), default="rigid")
    p.add_argument("--out", type=Path, default=OUT / "bench_fit.json")
    a = p.parse_args(argv)
    model = neckjax.load_model()
    sc, opt = build(model, [impact_spec(k, muscles=a.muscles) for k in range(a.runs)])
    target = jax.block_until_ready(simulate_batch(model, sc, opt)).q  # the factors-1 batch as "data"
    n_lig = len(model.topology.ligament_names)
    x0 = jnp.full((len(FIELDS), n_lig), 0.01)  # a point off the optimum (1 % on every parameter)

    def loss(logf):
        m = perturbed(model, logf)
        q = jax.vmap(lambda s: solve(m, s, opt).q)(sc)
        return jnp.mean((q - target) ** 2)

    res = {"date": date.today().isoformat(), "machine": machine(), "precision": "float64", "runs": a.runs,
           "muscles": a.muscles, "parameters": int(x0.size)}
    for name, fn in (("forward", jax.jit(loss)), ("value_and_grad", jax.jit(jax.value_and_grad(loss)))):
        t0 = time.perf_counter()
        compiled = fn.lower(x0).compile()
        tc = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(x0))
        tr = time.perf_counter() - t0
        res[name] = {"compile_s": tc, "run_s": tr}
        print(name, json.dumps(res[name]), flush=True)
    res["gradient_over_forward"] = res["value_and_grad"]["run_s"] / res["forward"]["run_s"]
    print(json.dumps({"gradient_over_forward": res["gradient_over_forward"]}))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
