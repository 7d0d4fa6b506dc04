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
import math
import sys
import time
from pathlib import Path

CHECKPOINT = "checkpoint"
FIT_FILES = ("fitted.json", "history.csv", "report.md", "provenance.json", "loss.png", "fit.png",
             f"{CHECKPOINT}/config.json", f"{CHECKPOINT}/state.npz")  # what a fit writes into --out


@dataclasses.dataclass(frozen=True)
class FitSettings:
    """How to optimize (everything but the problem)."""

    optimizer: str = "lbfgs"
    steps: int = 40  # per start
    starts: int = 1
    lower: float = 0.01
    upper: float = 100.0
    learning_rate: float = 0.05  # adam only
    gtol: float = 1e-9  # stop a start when |dL/dz| falls below this ...
    ftol: float = 1e-12  # ... or the loss itself below this
    seed: int = 0

    def __post_init__(self):
        if self.optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"optimizer must be 'lbfgs' or 'adam', got {self.optimizer!r}")
        if not (0 < self.lower < 1 < self.upper) or not all(map(math.isfinite, (self.lower, self.upper))):
            raise ValueError(f"bounds must satisfy 0 < lower < 1 < upper, got {self.lower}, {self.upper}")
        if self.steps < 1 or self.starts < 1:
            raise ValueError("steps and starts must be at least 1")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning rate must be a positive number, got {self.learning_rate:g}")
        for name in ("gtol", "ftol"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {v:g}")


# --- the problem: loss of the log factors --------------------------------------------------------

@dataclasses.dataclass
class Problem:
    """A fitting problem: ``loss(model)`` for a base model and the keys it scales."""

    kind: str
    keys: tuple[str, ...]
    base: object  # Model
    loss: object  # Callable[[Model], scalar]
    target: object
    options: object  # simulate.Options (log base, smooth law, solver)
    inputs: dict  # name -> path, for provenance
    describe: str
    extra: dict = dataclasses.field(default_factory=dict)


def factors_of(z, settings: FitSettings):
    import jax.numpy as jnp

    lo, hi = math.log(settings.lower), math.log(settings.upper)
    return jnp.exp(lo + (hi - lo) / (1.0 + jnp.exp(-z)))


def z_of(factors, settings: FitSettings):
    import numpy as np

    lo, hi = math.log(settings.lower), math.log(settings.upper)
    p = (np.log(np.asarray(factors, float)) - lo) / (hi - lo)
    return np.log(p / (1.0 - p))


def objective(problem: Problem, settings: FitSettings):
    """Loss as a function of the unconstrained z (n_keys,)."""
    from .model import scale_model

    def f(z):
        fac = factors_of(z, settings)
        return problem.loss(scale_model(problem.base, dict(zip(problem.keys, fac))))

    return f


def build_problem(kind: str, target_path, keys, scenario_path=None, params=None, include_excluded=False,
                  log=print, ratio_column: str = "ratio") -> Problem:
    """Read and validate every input (before anything is written); returns the problem."""
    import numpy as np

    from . import targets as T
    from .io import build_scenario, read_scenarios
    from .model import load_model, scale_model
    from .simulate import Options

    if kind not in T.TARGET_KINDS:
        raise ValueError(f"target kind must be one of {', '.join(T.TARGET_KINDS)}, got {kind!r}")
    keys = tuple(k.strip() for k in keys)
    if not keys or any(not k for k in keys):
        raise ValueError("--fit needs a comma-separated list of keys, e.g. m_rate,E_lin:AF")
    if len(set(keys)) != len(keys):
        raise ValueError("--fit lists a key twice")
    model = load_model(params)
    inputs = {"target": str(target_path)}
    specs = None
    if scenario_path is not None:
        specs, _ = read_scenarios(scenario_path)
        inputs["scenario"] = str(scenario_path)
    elif kind == "kinematics":
        raise ValueError("a kinematics target needs --scenario")
    built = [build_scenario(model, s, f"{scenario_path}[{i}]" if len(specs) > 1 else str(scenario_path))
             for i, s in enumerate(specs)] if specs else []
    options = built[0][1] if built else Options()
    if kind != "kinematics" and len(built) > 1:
        raise ValueError(f"{scenario_path}: a {kind} target takes one scenario (its model options and scale)")
    base = scale_model(model, built[0][2]) if built else model  # the scenario's own scale, then the fit's
    smooth = options.smooth_ligaments

    if kind == "material":
        target = T.read_material_target(target_path, model, include_excluded=include_excluded)
        T.check_keys(kind, keys, model, target)
        loss = lambda m: T.material_loss(m, target, smooth)  # noqa: E731
        describe = f"{len(target.specimens)} force-displacement curves of {len(set(target.elements))} elements"
        if target.skipped:
            describe += (f"; {len(target.skipped)} specimen(s) spanning two levels left out "
                         f"({', '.join(target.skipped)})")
    elif kind == "rate":
        target = T.read_rate_target(target_path, model, ratio_column)
        T.check_keys(kind, keys, model, target)
        loss = lambda m: T.rate_loss(m, target, options.log_base, smooth)  # noqa: E731
        describe = f"{len(target.ratio)} rate ratios (log base {'e' if options.log_base == math.e else '10'})"
    elif kind == "fsu":
        target = T.read_fsu_target(target_path, model)
        T.check_keys(kind, keys, model, target)
        loss = lambda m: T.fsu_loss(m, target, smooth)  # noqa: E731
        describe = f"{len(target.moment)} functional-spinal-unit moments"
    else:
        target, loss, dense = _kinematics_problem(model, specs, built, target_path, keys, scenario_path)
        describe = f"{len(target.runs)} run(s), {len(target.names)} coordinate(s), {target.times.shape[1]} samples each"
    # an unusable problem fails here, before any output exists
    import jax

    val = float(jax.jit(loss)(base))
    if not np.isfinite(val):
        raise ValueError(f"the loss at the start (all factors 1) is not finite ({val}): the scenario's run fails")
    extra = {"initial_loss": val}
    if kind == "kinematics":
        extra["simulate_runs"] = dense
    return Problem(kind, keys, base, loss, target, options, inputs, describe, extra)


def _kinematics_problem(model, specs, built, target_path, keys, scenario_path):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from . import targets as T
    from .model import scale_mask
    from .simulate import _solve, stack

    for k in keys:
        scale_mask(model, k)
    opts = {b[1] for b in built}
    if len(opts) != 1:
        raise ValueError(f"{scenario_path}: all scenarios of a kinematics fit must share model and solver options")
    options = built[0][1]
    target_path = Path(target_path)
    names = [s.get("name", f"run{i:03d}") for i, s in enumerate(specs)]
    if len(specs) == 1 and target_path.is_file():
        files = [target_path]
    elif target_path.is_dir():
        files = []
        for n in names:
            cand = [target_path / n / "trajectory.csv", target_path / f"{n}.csv"]
            hit = [c for c in cand if c.is_file()]
            if not hit:
                raise ValueError(f"{target_path}: no measured trajectory for scenario {n!r} "
                                 f"(expected {n}/trajectory.csv or {n}.csv)")
            files.append(hit[0])
    else:
        raise ValueError(f"{target_path}: a list of scenarios needs a directory of trajectories, one per scenario")
    tabs = [T.read_kinematics_table(f, model, float(b[0].ts[-1])) for f, b in zip(files, built)]
    cols = tabs[0][2]
    for f, tab in zip(files, tabs):
        if tab[2] != cols or tab[0].shape != tabs[0][0].shape:
            raise ValueError(f"{f}: every trajectory of a fit needs the same columns and number of samples")
    times = np.stack([tab[0] for tab in tabs])
    values = np.stack([tab[1] for tab in tabs])
    target = T.KinematicsTarget(times, values, np.array([model.topology.coordinate_index(c) for c in cols]),
                                cols, tuple(names), str(target_path))
    dtype = built[0][0].ts.dtype
    starts_at_zero = {bool(abs(t[0] - float(b[0].ts[0])) < 1e-12) for t, b in zip(times, built)}
    if len(starts_at_zero) != 1:
        raise ValueError(f"{target_path}: the trajectories must all start at the scenario's start, or all after it")
    offset = 0 if starts_at_zero.pop() else 1  # output times: [t0, *target times] unless they start at t0
    scen = stack([_with_output_times(b[0], jnp.concatenate([b[0].ts[:offset], jnp.asarray(t, dtype)]))
                  for b, t in zip(built, times)])
    dense = stack([b[0] for b in built])
    scales = [b[2] for b in built]
    if any(s != scales[0] for s in scales):
        raise ValueError(f"{scenario_path}: all scenarios of a kinematics fit must share one scale")

    def simulate_runs(m):
        return jax.vmap(lambda s: _solve(m, s, options))(scen)

    plot_runs = jax.jit(lambda m: jax.vmap(lambda s: _solve(m, s, options))(dense))
    return target, T.kinematics_loss_fn(target, simulate_runs, offset), lambda m: jax.device_get(plot_runs(m))


def _with_output_times(scenario, ts):
    import equinox as eqx

    return eqx.tree_at(lambda s: s.ts, scenario, ts)


# --- optimization with checkpoints ---------------------------------------------------------------

class FitInterrupted(Exception):
    """Raised by a callback to stop a fit; the checkpoint holds everything done so far."""


def _optimizer(settings: FitSettings):
    import optax

    if settings.optimizer == "lbfgs":
        return optax.lbfgs(linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=20, initial_guess_strategy="one"))
    return optax.adam(settings.learning_rate)


def _strong(tree):
    """Drop weak types from a state pytree, so that step(state) -> state keeps one compiled signature."""
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, jnp.asarray(x).dtype), tree)


def make_step(problem: Problem, settings: FitSettings):
    """jit-compiled step(z, state) -> (z_new, state_new, loss(z), grad(z), evaluations): the last is the
    number of value-and-gradient evaluations the step's update made (L-BFGS: its line search's trials)."""
    import equinox as eqx
    import jax
    import optax

    f = objective(problem, settings)
    opt = _optimizer(settings)
    if settings.optimizer == "lbfgs":
        vg = optax.value_and_grad_from_state(f)

        def step(z, state):
            value, grad = vg(z, state=state)
            updates, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=f)
            # the line search's trials; a start's first step also evaluates at z (later steps reuse
            # the value and gradient the previous line search computed there)
            n_eval = optax.tree_utils.tree_get(state, "num_linesearch_steps")
            return optax.apply_updates(z, updates), _strong(state), value, grad, n_eval
    else:
        def step(z, state):
            value, grad = jax.value_and_grad(f)(z)
            updates, state = opt.update(grad, state, z)
            return optax.apply_updates(z, updates), _strong(state), value, grad, 1

    init = lambda z: _strong(opt.init(z))  # noqa: E731
    return eqx.filter_jit(step), init, eqx.filter_jit(jax.value_and_grad(f))


def start_points(n_keys: int, settings: FitSettings):
    import numpy as np

    rng = np.random.default_rng(settings.seed)
    lo, hi = math.log(settings.lower) / 2, math.log(settings.upper) / 2
    pts = [np.ones(n_keys)]
    for _ in range(settings.starts - 1):
        pts.append(np.exp(rng.uniform(lo, hi, n_keys)))
    return [z_of(p, settings) for p in pts]


CHECKPOINT_FILE = "state.npz"  # the one file of a step's checkpoint: optimizer state, progress, history


def _save_checkpoint(ckdir: Path, ck: dict, history: list[dict]):
    """One file, written atomically: the optimizer state, the iterate, the progress and the history
    (a kill at any moment leaves the previous step's checkpoint or this one, never a mix)."""
    import io as _io

    import jax
    import numpy as np

    from .io import write_bytes_atomic

    leaves = jax.tree.leaves(ck["state"])
    arrays = {f"leaf{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays.update(z=np.asarray(ck["z"]), best_z=np.asarray(ck["best_z"]))
    progress = {k: ck[k] for k in ("start", "step", "best_loss", "best_start", "done", "elapsed_s")}
    arrays["progress_json"] = np.frombuffer(json.dumps(progress).encode(), dtype=np.uint8)
    arrays["history_json"] = np.frombuffer(json.dumps(history).encode(), dtype=np.uint8)
    buf = _io.BytesIO()
    np.savez(buf, **arrays)
    write_bytes_atomic(buf.getvalue(), ckdir / CHECKPOINT_FILE)


def _load_checkpoint(ckdir: Path, state_template):
    import jax
    import jax.numpy as jnp
    import numpy as np

    with np.load(ckdir / CHECKPOINT_FILE) as d:
        leaves, treedef = jax.tree.flatten(state_template)
        state = jax.tree.unflatten(treedef, [jnp.asarray(d[f"leaf{i}"], dtype=leaf.dtype)
                                             for i, leaf in enumerate(leaves)])
        z, best_z = np.array(d["z"]), np.array(d["best_z"])
        prog = json.loads(d["progress_json"].tobytes().decode())
        hist = json.loads(d["history_json"].tobytes().decode())
    return dict(prog, state=state, z=z, best_z=best_z), hist


def optimize(problem: Problem, settings: FitSettings, ckdir: Path | None = None, resume: bool = False,
             log=print, callback=None):
    """Run the fit (all starts), checkpointing after every step. Returns (best factors, loss, history).

    ``callback(start, step, loss)`` is called after each step's checkpoint; it may raise
    :class:`FitInterrupted` (or the user may press Ctrl-C) and ``resume=True`` continues.
    """
    import jax.numpy as jnp
    import numpy as np

    step, init, value_and_grad = make_step(problem, settings)
    starts = start_points(len(problem.keys), settings)
    dtype = problem.base.ligaments.area.dtype
    history: list[dict] = []
    ck = None
    if resume and ckdir is not None and (ckdir / CHECKPOINT_FILE).is_file():
        ck, history = _load_checkpoint(ckdir, init(jnp.asarray(starts[0], dtype)))
        log(f"resuming at start {ck['start'] + 1}, step {ck['step']} ({len(history)} steps done)")
    if ck is None:
        z0 = jnp.asarray(starts[0], dtype)
        ck = dict(start=0, step=0, z=z0, state=init(z0), best_z=np.asarray(z0), best_loss=float("inf"),
                  best_start=0, done=False, elapsed_s=0.0)
    t_run = time.perf_counter() - ck["elapsed_s"]
    while not ck["done"]:
        s = ck["start"]
        z, state = jnp.asarray(ck["z"], dtype), ck["state"]
        t0 = time.perf_counter()
        z_new, state_new, value, grad, n_eval = step(z, state)
        value, gnorm = float(value), float(jnp.linalg.norm(grad))
        dt = time.perf_counter() - t0
        fac = np.asarray(factors_of(z, settings))
        row = {"start": s, "step": ck["step"], "loss": value, "grad_norm": gnorm, "step_s": dt,
               "evaluations": int(n_eval) + (ck["step"] == 0 and settings.optimizer == "lbfgs"),
               **{f"factor[{k}]": float(v) for k, v in zip(problem.keys, fac)}}
        history.append(row)
        if np.isfinite(value) and value < ck["best_loss"]:
            ck.update(best_loss=value, best_z=np.asarray(z), best_start=s)
        ck["step"] += 1
        finished = (ck["step"] >= settings.steps or gnorm < settings.gtol or value < settings.ftol
                    or not np.isfinite(value))
        if finished:
            if s + 1 < len(starts):
                z1 = jnp.asarray(starts[s + 1], dtype)
                ck.update(start=s + 1, step=0, z=z1, state=init(z1))
            else:
                ck["done"] = True
        else:
            ck.update(z=z_new, state=state_new)
        ck["elapsed_s"] = time.perf_counter() - t_run
        if ckdir is not None:
            _save_checkpoint(ckdir, ck, history)
        log(f"start {s + 1}/{len(starts)} step {row['step'] + 1:>3}/{settings.steps}  loss {value:.4e}  "
            f"|grad| {gnorm:.2e}  {1.0 / max(dt, 1e-9):.2f} steps/s  "
            + " ".join(f"{k}={v:.5g}" for k, v in zip(problem.keys, fac)))
        if callback is not None:
            callback(s, row["step"], value)
    # the best point's loss, evaluated once more (the last step's update is never wasted this way)
    best_z = jnp.asarray(ck["best_z"], dtype)
    val, _ = value_and_grad(best_z)
    fac = np.asarray(factors_of(best_z, settings))
    return dict(zip(problem.keys, map(float, fac))), float(val), history, ck


# --- outputs ---------------------------------------------------------------------------------------

def _sha256(path: Path) -> str:
    from .io import sha256_path

    return sha256_path(path)


def fit_inputs(problem: Problem, params=None) -> dict:
    """What a resumed fit must find unchanged: every input file's hash, the parameter tables'
    (``--params``, default the package's) and neckjax's version."""
    from . import __version__
    from .io import PARAMS_DIR

    inputs = {k: {"path": str(v), "sha256": _sha256(Path(v))} for k, v in problem.inputs.items()}
    pdir = Path(params) if params else PARAMS_DIR
    inputs["params"] = {"path": str(params) if params else "(default parameter tables)", "sha256": _sha256(pdir)}
    inputs["neckjax"] = {"path": "neckjax version", "sha256": __version__}
    return inputs


def _display_path(p) -> str:
    """A path without the machine's part (for reports): the packaged data as ``neckjax/data/...``,
    a path inside the working directory relative to it, any other as given."""
    from .resources import DATA_DIR

    q = Path(p).resolve()
    for base, prefix in ((DATA_DIR, Path("neckjax") / "data"), (Path.cwd().resolve(), Path())):
        try:
            return str(prefix / q.relative_to(base))
        except ValueError:
            pass
    return str(p)


def provenance(problem: Problem, settings: FitSettings, argv, params=None) -> dict:
    import platform
    from datetime import datetime, timezone
    from importlib import metadata

    from .io import PARAMS_DIR

    pdir = Path(params) if params else PARAMS_DIR
    vers = {}
    for pkg in ("neckjax", "jax", "jaxlib", "diffrax", "equinox", "optax", "numpy", "pandas", "scipy"):
        try:
            vers[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            vers[pkg] = None
    return {
        "command": ["python", "-m", "neckjax.fit", *argv[1:]] if argv[:1] == ["fit"] else ["python", "-m", "neckjax", *argv],
        "date_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
        "inputs": {k: {"path": _display_path(v), "sha256": _sha256(Path(v))} for k, v in problem.inputs.items()},
        "params": {"path": _display_path(pdir), "sha256": _sha256(pdir)},
        "kind": problem.kind, "keys": list(problem.keys), "settings": dataclasses.asdict(settings),
        "versions": vers,
    }


def _plot_history(history, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    h = pd.DataFrame(history)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for s, d in h.groupby("start"):
        ax.semilogy(d["step"] + 1, d["loss"].clip(lower=1e-300), marker=".", label=f"start {s + 1}")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_fit(problem: Problem, fitted: dict, path, note: str):
    """Data against the model before (factors 1) and after the fit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from . import targets as T
    from .model import scale_model

    after = scale_model(problem.base, fitted)
    tg, smooth = problem.target, problem.options.smooth_ligaments
    if problem.kind == "material":
        groups = list(dict.fromkeys(e.split("_")[0] for e in tg.elements))
        fig, axes = plt.subplots(1, len(groups), figsize=(3.6 * len(groups), 3.4), squeeze=False)
        F0, F1 = (np.asarray(T.material_forces(m, tg, smooth)) for m in (problem.base, after))
        for ax, g in zip(axes[0], groups):
            for k, e in enumerate(tg.elements):
                if e.split("_")[0] != g:
                    continue
                n = int(tg.mask[k].sum())
                d = tg.displacement[k, :n] * 1e3
                ax.plot(d, tg.force[k, :n], color="0.6", lw=0.8)
                ax.plot(d, F0[k, :n], color="#e59866", lw=0.8, ls="--")
                ax.plot(d, F1[k, :n], color="#2874a6", lw=0.9)
            ax.set_title(g)
            ax.set_xlabel("displacement (mm)")
        axes[0, 0].set_ylabel("force (N)")
        axes[0, 0].plot([], [], color="0.6", label="data")
        axes[0, 0].plot([], [], color="#e59866", ls="--", label="tables (factors 1)")
        axes[0, 0].plot([], [], color="#2874a6", label="fitted")
        axes[0, 0].legend(fontsize=7)
    elif problem.kind == "rate":
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        v = np.geomspace(1.0, 1000.0, 200) * 1e-3
        for m, lab, c in ((problem.base, "tables (factors 1)", "#e59866"), (after, "fitted", "#2874a6")):
            sel = tg.elements.sum(0) > 0
            mr = np.asarray(m.ligaments.m_rate)[sel]
            fv = 1 + np.outer(np.maximum(np.log(v / T.QUASI_STATIC_RATE), 0), mr) / math.log(problem.options.log_base)
            ax.fill_between(v * 1e3, fv.min(1), fv.max(1), color=c, alpha=0.3)
            ax.plot(v * 1e3, np.median(fv, 1), color=c, label=f"{lab}: f_V(v) (median, range over elements)")
        ax.plot(tg.rate * 1e3, tg.ratio, "ko", label="data: ratio to reference rate")
        ax.set_xscale("log")
        ax.set_xlabel("rate (mm/s)")
        ax.set_ylabel("force factor")
        ax.legend(fontsize=7)
    elif problem.kind == "fsu":
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        M0, M1 = (np.asarray(T.fsu_moments(m, tg, smooth)) for m in (problem.base, after))
        x = np.arange(len(tg.moment))
        ax.bar(x - 0.27, tg.moment, 0.27, color="0.6", label="data")
        ax.bar(x, M0, 0.27, color="#e59866", label="tables")
        ax.bar(x + 0.27, M1, 0.27, color="#2874a6", label="fitted")
        ax.set_xticks(x, [f"{u}\n{np.rad2deg(r):.0f}\u00b0" for u, r in zip(tg.units, tg.rotation)], fontsize=7)
        ax.set_ylabel("moment (N m)")
        ax.legend(fontsize=7)
    else:
        fig, ax = _plot_kinematics(problem, after)
    if note:
        fig.text(0.5, 0.005, note[:140], ha="center", va="bottom", fontsize=7, color="#b03a2e")
    fig.tight_layout(rect=(0, 0.03 if note else 0, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_kinematics(problem, after):
    import matplotlib.pyplot as plt
    import numpy as np

    tg = problem.target
    sims = problem.extra.get("simulate_runs")
    fig, axes = plt.subplots(1, min(len(tg.names), 4), figsize=(4 * min(len(tg.names), 4), 3.4), squeeze=False)
    order = np.argsort(-np.abs(tg.values).max(axis=(0, 1)))[:4]
    trajs = [sims(m) for m in (problem.base, after)] if sims else []
    for ax, c in zip(axes[0], order):
        for r in range(len(tg.runs)):
            ax.plot(tg.times[r], tg.values[r, :, c], color="0.5", lw=1.6, label="data" if r == 0 else None)
            for tr, lab, col in zip(trajs, ("factors 1", "fitted"), ("#e59866", "#2874a6")):
                ax.plot(tr.ts[r], tr.q[r, :, tg.columns[c]], color=col, lw=0.9,
                        ls="--" if lab == "factors 1" else "-", label=lab if r == 0 else None)
        ax.set_title(tg.names[c])
        ax.set_xlabel("time (s)")
    axes[0, 0].set_ylabel("rad")
    axes[0, 0].legend(fontsize=7)
    return fig, axes


def at_bound(factor: float, settings: FitSettings, rel: float = 1e-3) -> bool:
    return abs(math.log(factor / settings.lower)) < rel or abs(math.log(settings.upper / factor)) < rel


def write_results(out: Path, problem: Problem, settings: FitSettings, fitted, loss, history, provenance_dict,
                  note: str = ""):
    """Write fitted.json, history.csv, report.md (+ figures) and provenance.json, each atomically."""
    import pandas as pd

    from .io import write_csv_atomic, write_text_atomic

    out.mkdir(parents=True, exist_ok=True)
    _plot_history(history, out / "loss.png")
    _plot_fit(problem, fitted, out / "fit.png", note)
    write_csv_atomic(pd.DataFrame(history), out / "history.csv")
    write_text_atomic(json.dumps(provenance_dict, indent=1), out / "provenance.json")
    h = pd.DataFrame(history)
    best = h.loc[h["loss"].idxmin()] if len(h) else None
    lines = [f"# Fit: {problem.kind} target", ""]
    if note:
        lines += [f"**Note on the data:** {note}", ""]
    lines += [f"- target: `{problem.inputs['target']}` ({problem.describe})"]
    if "scenario" in problem.inputs:
        lines += [f"- scenario: `{problem.inputs['scenario']}`"]
    lines += [f"- keys: {', '.join(f'`{k}`' for k in problem.keys)}; bounds [{settings.lower:g}, {settings.upper:g}], "
              f"optimizer {settings.optimizer}, {settings.starts} start(s), at most {settings.steps} steps each",
              f"- loss at factors 1: {problem.extra['initial_loss']:.6g}; final loss: {loss:.6g} "
              f"({len(history)} steps, {h['step_s'].sum():.1f} s)", "", "| key | fitted factor |", "|---|---|"]
    lines += [f"| `{k}` | {v:.6g}{' (at a bound)' if at_bound(v, settings) else ''} |" for k, v in fitted.items()]
    if problem.kind == "rate":
        lines += ["", _rate_summary(problem, fitted)]
    lines += ["", "![loss history](loss.png)", "", "![data and model](fit.png)", ""]
    if best is not None:
        lines += [f"Best step: start {int(best['start']) + 1}, step {int(best['step']) + 1}.", ""]
    write_text_atomic("\n".join(lines), out / "report.md")
    # fitted.json last: its presence means the fit finished and every other file is whole
    write_text_atomic(json.dumps({**fitted, "loss": loss}, indent=1), out / "fitted.json")


def _rate_summary(problem: Problem, fitted: dict) -> str:
    import numpy as np

    from .model import scale_model

    m0 = np.asarray(problem.base.ligaments.m_rate)
    m1 = np.asarray(scale_model(problem.base, fitted).ligaments.m_rate)
    sel = problem.target.elements.sum(0) > 0
    base = "e (natural)" if problem.options.log_base == math.e else "10"
    return (f"m_rate of the elements the data apply to (log base {base}): tables {m0[sel].min():.3g}-{m0[sel].max():.3g}, "
            f"fitted {m1[sel].min():.4g}-{m1[sel].max():.4g}.")


# --- command line ----------------------------------------------------------------------------------

def add_arguments(s: argparse.ArgumentParser):
    s.add_argument("--scenario", type=Path, default=None,
                   help="SCENARIO.json: the run(s) for a kinematics target; for the other kinds its model "
                        "options (log_base, smooth_ligaments) and scale")
    s.add_argument("--target", type=Path, default=None, help="the data (README, 'Fitting': file formats)")
    s.add_argument("--target-kind", choices=("material", "rate", "fsu", "kinematics"), default=None,
                   help="default: kinematics with --scenario and a CSV with a 'time' column, rate with a "
                        "'rate_mm_s' column, fsu with 'rotation_deg', material otherwise")
    s.add_argument("--fit", dest="keys", default=None, help="comma list of scale keys, e.g. m_rate,E_lin:AF")
    s.add_argument("--out", type=Path, default=None, help="output directory")
    s.add_argument("--resume", type=Path, default=None, help="continue the interrupted fit in this directory")
    s.add_argument("--optimizer", choices=("lbfgs", "adam"), default="lbfgs")
    s.add_argument("--steps", type=int, default=FitSettings.steps, help="steps per start (default %(default)s)")
    s.add_argument("--starts", type=int, default=1, help="number of starts (first: all factors 1)")
    s.add_argument("--bounds", type=float, nargs=2, default=(FitSettings.lower, FitSettings.upper),
                   metavar=("LOWER", "UPPER"), help="bounds of every factor (default %(default)s)")
    s.add_argument("--learning-rate", type=float, default=FitSettings.learning_rate, help="adam only")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--include-excluded", action="store_true",
                   help="material: also the curves marked (x), which Mattucci & Cronin excluded")
    s.add_argument("--ratio-column", default="ratio",
                   help="rate: the column to fit (e.g. ratio_q1, ratio_q3); rows without a value are left out")
    s.add_argument("--note", default="", help="a line on the data for the report (e.g. that they are synthetic)")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: packaged tables)")
    s.add_argument("--quiet", action="store_true")
    from .outputs import add_force_argument

    add_force_argument(s)


def _guess_kind(target: Path) -> str:
    if target.is_file():
        try:
            head = target.read_text(errors="replace").splitlines()
        except OSError:
            head = []
        cols = next((ln for ln in head if ln.strip() and not ln.startswith("#")), "").split(",")
        cols = [c.strip() for c in cols]
        if "rate_mm_s" in cols:
            return "rate"
        if "rotation_deg" in cols:
            return "fsu"
        if "time" in cols:
            return "kinematics"
    return "material"


def run(args) -> int:
    from .cli import CommandError, _enable_x64

    _enable_x64("float64")
    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    argv = list(getattr(args, "argv", []))
    from .outputs import claim_dir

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
                from . import __version__

                if rec["sha256"] != __version__:
                    raise CommandError(f"{out}: the fit started with neckjax {rec['sha256']}, this is "
                                       f"{__version__}; start a new fit")
                continue
            path = Path(rec["path"]) if name != "params" else (Path(a["params"]) if a["params"] else None)
            if name == "params":
                from .io import PARAMS_DIR

                path = path or PARAMS_DIR
            if _sha256(path) != rec["sha256"]:
                raise CommandError(f"{rec['path']}: the {name} changed since the fit started; start a new fit")
        if "params" not in cfg["inputs"]:
            raise CommandError(f"{out}: the checkpoint has no fingerprint of the parameter tables (an older "
                               "neckjax); start a new fit")
        problem = build_problem(a["kind"], a["target"], a["keys"], a["scenario"], a["params"],
                                a["include_excluded"], log, a["ratio_column"])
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
        kind = args.target_kind or _guess_kind(args.target)
        settings = FitSettings(optimizer=args.optimizer, steps=args.steps, starts=args.starts,
                               lower=args.bounds[0], upper=args.bounds[1], learning_rate=args.learning_rate,
                               seed=args.seed)
        keys = args.keys.split(",")
        problem = build_problem(kind, args.target, keys, args.scenario, args.params, args.include_excluded, log,
                                args.ratio_column)
        from . import targets as T

        note = args.note
        fnote = T.file_note(Path(args.target))
        if not note and "synthetic" in fnote.lower():
            note = fnote  # a synthetic target says so in every report made from it
        cfg = {"args": {"kind": kind, "target": str(args.target), "keys": list(problem.keys),
                        "scenario": str(args.scenario) if args.scenario else None,
                        "params": str(args.params) if args.params else None,
                        "include_excluded": args.include_excluded, "note": note,
                        "ratio_column": args.ratio_column},
               "settings": dataclasses.asdict(settings), "argv": argv,
               "inputs": fit_inputs(problem, args.params)}
        from .io import write_text_atomic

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


def main(argv=None) -> int:
    from .cli import main as cli_main

    argv = list(sys.argv[1:] if argv is None else argv)
    return cli_main(["fit", *argv])


if __name__ == "__main__":
    raise SystemExit(main())
