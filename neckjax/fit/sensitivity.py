"""Sensitivity of the study's results to every ligament E_lin and m_rate and every muscle F0.

``python -m neckjax sensitivity [--cohort DIR] [--subjects ...] --out DIR``: for the selected
runs of the study (by default the cohort's first subject in all six conditions), the derivatives
of the impulse shares (active muscle, passive muscle, ligament; acceleration and deceleration
phases; impulse / external impulse as in ``impulses.csv``) and of the peak head kinematics
(planar angle change, angular velocity, angular acceleration) with respect to the logarithm of
every element's E_lin (80), m_rate (80) and F0 (72), by reverse mode through the solver: one
backward pass per output gives all 232 derivatives. ``d output / d ln p`` is the change of the
output per relative change of the parameter (a group's derivative is the sum over its elements).

The ligament law is the smooth (C2) variant by default (``--law exact`` for eq. 3-4 as written):
the neutral posture puts every element at its rest length, exactly on the exact law's kink, and
the derivative of the discrete solution through that kink is not defined (measured: reverse-mode
tangents of the exact law grow by 10 orders of magnitude over a study run while finite
differences stay O(1); with the smooth law both agree).

Phase boundaries are those of the unperturbed run, held fixed (they are sample indices of a
threshold on the angular acceleration, piecewise constant in the parameters); the derivative is
that of the impulses over these fixed windows.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

KINDS = (("E_lin", "ligaments", "E_lin"), ("m_rate", "ligaments", "m_rate"), ("F0", "muscles", "max_isometric_force"))
SHARE_OUTPUTS = tuple((c, p) for p in ("acceleration", "deceleration") for c in ("active_muscle", "passive_muscle",
                                                                                 "ligament"))
OUTPUT_NAMES = tuple(f"{c} share, {p}" for c, p in SHARE_OUTPUTS) + (
    "peak angle change (rad)", "peak angular velocity (rad/s)", "peak angular acceleration (rad/s^2)")
PHASES = ("acceleration", "deceleration")


def perturb(model, logp: dict):
    """Multiply E_lin, m_rate (per ligament element) and F0 (per muscle) by exp(logp[kind])."""
    import equinox as eqx
    import jax.numpy as jnp

    for kind, comp, field in KINDS:
        old = getattr(getattr(model, comp), field)
        model = eqx.tree_at(lambda m, c=comp, f=field: getattr(getattr(m, c), f), model, old * jnp.exp(logp[kind]))
    return model


def zero_params(model) -> dict:
    import jax.numpy as jnp

    dt = model.ligaments.area.dtype
    n_l, n_m = len(model.topology.ligament_names), len(model.topology.muscle_names)
    return {"E_lin": jnp.zeros(n_l, dt), "m_rate": jnp.zeros(n_l, dt), "F0": jnp.zeros(n_m, dt)}


def trapezoid_weights(t: np.ndarray, i: int, j: int) -> np.ndarray:
    """Weights w with sum(w * x) = trapezoid(x[i:j+1], t[i:j+1])."""
    w = np.zeros_like(t)
    if j > i:
        dt = np.diff(t[i:j + 1])
        w[i:j] += dt / 2
        w[i + 1:j + 1] += dt / 2
    return w


def run_outputs(model, scenario, options, weights, axis, sign):
    """The nine outputs of one run (JAX, differentiable in the model).

    ``weights`` (3, n_t): trapezoid weights of the whole run, the acceleration and deceleration
    phases; ``axis`` one-hot (3,) of the plane's rotation axis; ``sign`` +-1 (impact direction).
    Moments as :func:`neckjax.analysis.metrics.analyse_run` with its default moment arms (eq. 10 for a
    rotation of the head carried rigidly by the neck about T1-C7: no division by the head's angular
    velocity, so the moments are smooth functions of the state).
    """
    import jax
    import jax.numpy as jnp

    from ..analysis.metrics import sample
    from ..simulate.ode import solve

    traj = solve(model, scenario, options)
    s = jax.vmap(sample, in_axes=(None, None, None, 0, 0, 0, 0))(model, scenario, options, traj.ts, traj.q,
                                                                   traj.u, traj.fiber)
    th = sign * jnp.unwrap(s["theta"] @ axis)
    thd = sign * (s["omega"] @ axis)
    al = sign * (s["alpha"] @ axis)
    ma_m = sign * (s["ma_muscle_rigid"] @ axis)  # (n_t, n_muscles): dl/dtheta about the impact's axis
    ma_l = sign * (s["ma_ligament_rigid"] @ axis)
    moments = jnp.stack([
        sign * (s["M_external"] @ axis),
        jnp.sum(-s["muscle_active"] * ma_m, axis=1),
        jnp.sum(-s["muscle_passive"] * ma_m, axis=1),
        jnp.sum(-s["ligament_force"] * ma_l, axis=1),
    ])  # (4, n_t): external, active, passive, ligament
    ext_total = jnp.sum(weights[0] * moments[0])
    shares = (moments[1:] @ weights[1:].T) / ext_total  # (3 contributors, 2 phases)
    peaks = jnp.stack([jnp.max(jnp.abs(th - th[0])), jnp.max(jnp.abs(thd)), jnp.max(jnp.abs(al))])
    ok = traj.result == 0
    out = jnp.concatenate([shares.T.reshape(-1), peaks])  # phase-major, as SHARE_OUTPUTS
    return jnp.where(ok, out, jnp.nan)


@dataclasses.dataclass
class Setup:
    runs: list
    models: object  # stacked
    scenarios: object  # stacked
    options: object
    weights: np.ndarray  # (n_runs, 3, n_t)
    axes: np.ndarray  # (n_runs, 3)
    signs: np.ndarray  # (n_runs,)
    base: object


def setup(base, cohort, subjects=None, conditions=None, options=None, strength_reference="paper", log=print) -> Setup:
    """The selected study runs, their nominal simulation and phase windows."""
    import jax

    from ..analysis import metrics as A
    from ..simulate.ode import Options, simulate_batch, stack
    from ..study import runs as St

    options = options or Options(muscles="rigid")
    ids = list(cohort.subjects["subject"])
    subjects = subjects or ids[:1]
    unknown = [s for s in subjects if s not in ids]
    if unknown:
        raise ValueError(f"unknown subject(s) {unknown}; the cohort has {', '.join(ids)}")
    all_conds = St.MILD_CONDITIONS + St.FOOTBALL_CONDITIONS
    conditions = conditions or all_conds
    bad = [c for c in conditions if c not in all_conds]
    if bad:
        raise ValueError(f"unknown condition(s) {bad}; conditions: {', '.join(all_conds)}")
    sub = dataclasses.replace(cohort, subjects=cohort.subjects[cohort.subjects["subject"].isin(subjects)])
    runs, models, _ = St.build_runs(base, sub, strength_reference, log=log)
    keep = [k for k, r in enumerate(runs) if r.condition in conditions]
    runs, models = [runs[k] for k in keep], [models[k] for k in keep]
    sc = St.scenarios(base, runs)
    ms = stack(models)
    log(f"nominal batch of {len(runs)} runs...")
    traj = jax.device_get(simulate_batch(ms, sc, options, model_batched=True))
    if np.any(np.asarray(traj.result) != 0):
        raise RuntimeError("the nominal runs failed; nothing written")
    s = A.sample_batch(ms, sc, traj, options)
    t = np.asarray(traj.ts[0])
    W, axes, signs = [], [], []
    for k, r in enumerate(runs):
        ax = 2 if r.direction == "extension" else 0
        al = r.sign * np.asarray(s["alpha"][k][:, ax])
        ph = A.phases(t, al, onset=float(r.load_t[0]))
        W.append(np.stack([trapezoid_weights(t, 0, len(t) - 1)] + [trapezoid_weights(t, *ph[p]) for p in PHASES]))
        axes.append(np.eye(3)[ax])
        signs.append(r.sign)
    return Setup(runs, ms, sc, options, np.array(W), np.array(axes), np.array(signs), base)


def outputs_and_jacobian(st: Setup, log=print):
    """Nominal outputs (n_runs, 9) and derivatives {kind: (n_runs, 9, n_elements)} by reverse mode."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    p0 = zero_params(st.base)

    def one(model, scenario, weights, axis, sign):
        f = lambda p: run_outputs(perturb(model, p), scenario, st.options, weights, axis, sign)  # noqa: E731
        y, vjp = jax.vjp(f, p0)
        (jac,) = jax.vmap(vjp)(jnp.eye(y.shape[0], dtype=y.dtype))
        return y, jac

    fn = eqx.filter_jit(eqx.filter_vmap(one, in_axes=(eqx.if_array(0), eqx.if_array(0), 0, 0, 0)))
    t0 = time.perf_counter()
    y, jac = jax.device_get(fn(st.models, st.scenarios, jnp.asarray(st.weights), jnp.asarray(st.axes),
                               jnp.asarray(st.signs)))
    log(f"  outputs and {sum(v.shape[-1] for v in jac.values())} derivatives of {len(st.runs)} runs in "
        f"{time.perf_counter() - t0:.1f} s (compile included)")
    return np.asarray(y), {k: np.asarray(v) for k, v in jac.items()}


def tables(st: Setup, y, jac):
    """Tidy element-level and ranked group-level tables (pandas)."""
    import pandas as pd

    topo = st.base.topology
    names = {"E_lin": topo.ligament_names, "m_rate": topo.ligament_names, "F0": topo.muscle_names}
    groups = {"E_lin": topo.ligament_groups, "m_rate": topo.ligament_groups, "F0": topo.muscle_groups}
    rows = []
    for k, r in enumerate(st.runs):
        for o, oname in enumerate(OUTPUT_NAMES):
            for kind in names:
                for e, (n, g) in enumerate(zip(names[kind], groups[kind])):
                    rows.append((r.subject, r.condition, oname, float(y[k, o]), kind, f"{kind}:{n}", f"{kind}:{g}",
                                 float(jac[kind][k, o, e])))
    el = pd.DataFrame(rows, columns=["subject", "condition", "output", "value", "kind", "parameter", "group_key",
                                     "d_output_d_ln_parameter"])
    grp = (el.groupby(["subject", "condition", "output", "value", "kind", "group_key"], sort=False)
           ["d_output_d_ln_parameter"].sum().reset_index())
    grp["abs"] = grp["d_output_d_ln_parameter"].abs()
    grp["rank"] = grp.groupby(["subject", "condition", "output"])["abs"].rank(ascending=False, method="first").astype(int)
    grp = grp.sort_values(["subject", "condition", "output", "rank"]).drop(columns="abs")
    return el, grp


def tornado(grp, output, path, synthetic: bool, top: int = 12):
    """Tornado plot: the largest group derivatives of one output, one bar per condition."""
    from ..core.figures import subplots

    d = grp[grp["output"] == output]
    mean = d.groupby("group_key")["d_output_d_ln_parameter"].apply(lambda x: x.abs().mean())
    keys = list(mean.sort_values(ascending=False).index[:top])[::-1]
    conds = list(dict.fromkeys(d["condition"]))
    fig, ax = subplots(figsize=(7.5, 0.35 * len(keys) * max(1, len(conds) / 3) + 1.6))
    h = 0.8 / len(conds)
    for c, cond in enumerate(conds):
        v = d[d["condition"] == cond].groupby("group_key")["d_output_d_ln_parameter"].mean().reindex(keys)
        ax.barh(np.arange(len(keys)) + (c - (len(conds) - 1) / 2) * h, v.to_numpy(), h, label=cond.replace("_", " "))
    ax.axvline(0, color="k", lw=0.6)
    ax.set_yticks(range(len(keys)), keys, fontsize=8)
    ax.set_xlabel(f"d ({output}) / d ln(parameter)")
    ax.legend(fontsize=7)
    ax.set_title(f"Sensitivity of the {output}", fontsize=10)
    if synthetic:
        fig.text(0.5, 0.005, "SYNTHETIC COHORT: generated subjects and loads, not measured data", ha="center",
                 va="bottom", fontsize=7, color="#b03a2e")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=120)


def _figures() -> list[tuple[str, str]]:
    """(output, file name) of the report's tornado figures."""
    return [(o, "tornado_" + o.split(" (")[0].replace(",", "").replace(" ", "_") + ".png")
            for o in (OUTPUT_NAMES[5], OUTPUT_NAMES[3], OUTPUT_NAMES[0], OUTPUT_NAMES[6])]


def run(args) -> int:
    from ..core.errors import CommandError
    from ..core.runtime import enable_x64

    enable_x64("float64")
    from ..core.files import write_csv_atomic, write_text_atomic
    from ..core.outputs import claim_dir
    from ..model.build import load_model
    from ..params.cohort_io import default_cohort_dir, read_cohort
    from ..simulate.ode import Options
    from ..study.runs import markdown_table

    t0 = time.perf_counter()
    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    od = claim_dir(args.out, "sensitivity", args.force,
                   names=("sensitivity.csv", "sensitivity_elements.csv", "report.md", *(fn for _, fn in _figures())))
    cohort = read_cohort(args.cohort or default_cohort_dir())
    synthetic = bool(cohort.metadata.get("synthetic"))
    base = load_model(args.params)
    subjects = None if not args.subjects else (list(cohort.subjects["subject"]) if args.subjects == "all"
                                                 else args.subjects.split(","))
    conditions = args.conditions.split(",") if args.conditions else None
    try:
        opts = Options(muscles=args.muscles, smooth_ligaments=args.law == "smooth")
        st = setup(base, cohort, subjects, conditions, opts, log=log)
        log(f"derivatives of {len(OUTPUT_NAMES)} outputs x {len(st.runs)} runs by reverse mode...")
        y, jac = outputs_and_jacobian(st, log)
    except RuntimeError as e:
        raise CommandError(f"{e}") from None
    if not np.all(np.isfinite(y)) or not all(np.all(np.isfinite(v)) for v in jac.values()):
        raise CommandError("a run failed under differentiation (non-finite outputs); nothing written")
    el, grp = tables(st, y, jac)
    out = Path(args.out)
    tmp = od.staging()
    try:
        write_csv_atomic(el, tmp / "sensitivity_elements.csv")
        write_csv_atomic(grp, tmp / "sensitivity.csv")
        figs = _figures()
        for o, fn in figs:
            tornado(grp, o, tmp / fn, synthetic)
        lines = ["# Sensitivity of the study's results", ""]
        if synthetic:
            lines += [f"**SYNTHETIC COHORT** ({cohort.metadata.get('name')}): generated subjects and loads, not "
                      "measured data.", ""]
        lines += [f"Runs: {', '.join(sorted({r.subject for r in st.runs}))} x "
                  f"{', '.join(dict.fromkeys(r.condition for r in st.runs))} ({st.options.muscles} tendons, "
                  f"{'smooth (C2)' if st.options.smooth_ligaments else 'exact'} ligament law). "
                  "Derivatives d output / d ln p by reverse mode through the solver; a group's is the sum over "
                  "its elements; phase windows held at the unperturbed run's.", ""]
        for o, fn in figs:
            top = (grp[grp["output"] == o].assign(a=lambda d: d["d_output_d_ln_parameter"].abs())
                   .groupby("group_key")["a"].mean().sort_values(ascending=False).head(8))
            lines += [f"## {o}", "", markdown_table(top.rename("mean |d/d ln p| over runs").reset_index()), "",
                      f"![{o}]({fn})", ""]
        write_text_atomic("\n".join(lines), tmp / "report.md")
        od.commit()
    finally:
        od.discard()
    print(f"sensitivity of {len(OUTPUT_NAMES)} outputs x {len(st.runs)} runs to 232 parameters written to {out} "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


def add_parser(sub):
    s = sub.add_parser("sensitivity", help="gradients of the study's impulse shares and peak kinematics wrt "
                                           "every E_lin, m_rate and F0",
                       description=__doc__.split("\n\n")[1].replace("\n", " "))
    s.add_argument("--cohort", type=Path, default=None, help="cohort directory (default: the embedded, synthetic one)")
    s.add_argument("--subjects", default=None, help="comma list of subject ids, or 'all' (default: the first)")
    s.add_argument("--conditions", default=None, help="comma list (default: the four mild and two football)")
    s.add_argument("--muscles", choices=("rigid", "compliant"), default="rigid")
    s.add_argument("--law", choices=("smooth", "exact"), default="smooth",
                   help="ligament law: the smooth (C2) variant (default; derivatives are defined) or eq. 3-4 as written")
    s.add_argument("--out", type=Path, required=True,
                   help="output directory (a previous sensitivity's files are replaced, nothing else)")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: packaged tables)")
    s.add_argument("--quiet", action="store_true")
    from ..core.outputs import add_force_argument

    add_force_argument(s)
    s.set_defaults(func=run)
