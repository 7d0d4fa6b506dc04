"""The optimisation: optax steps, start points, checkpoints and resuming."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from .problem import FitSettings, Problem, factors_of, objective, z_of

CHECKPOINT = "checkpoint"


class FitInterrupted(Exception):
    """Raised by a callback to stop a fit; the checkpoint holds everything done so far."""


LINESEARCH_STEPS = 20  # the most trials of one L-BFGS line search


def _optimizer(settings: FitSettings):
    import optax

    if settings.optimizer == "lbfgs":
        return optax.lbfgs(linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=LINESEARCH_STEPS,
                                                                     initial_guess_strategy="one"))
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

    from ..core.files import write_bytes_atomic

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


def stop_reason(settings: FitSettings, history: list[dict]) -> str:
    """Why the current start stops after its last step in ``history`` ("" = it goes on).

    Besides the step limit, ``gtol`` and ``ftol``: the loss has stopped falling. Its relative
    decrease was below ``stall_rtol`` (or the line search used all its trials) in each of the last
    ``stall_steps`` steps: the fit is at the noise floor of its loss, where further steps only
    repeat line searches without progress.
    """
    import numpy as np

    row = history[-1]
    if not np.isfinite(row["loss"]):
        return "non-finite loss"
    if row["loss"] < settings.ftol:
        return f"loss below ftol {settings.ftol:g}"
    if row["grad_norm"] < settings.gtol:
        return f"gradient norm below gtol {settings.gtol:g}"
    rows = [r for r in history if r["start"] == row["start"]]
    n = settings.stall_steps
    if len(rows) > n:
        losses = np.array([r["loss"] for r in rows[-n - 1:]])
        best_before = np.minimum.accumulate(losses)[:-1]
        stalled = (best_before - losses[1:]) <= settings.stall_rtol * np.abs(best_before)
        exhausted = [settings.optimizer == "lbfgs" and r["evaluations"] >= LINESEARCH_STEPS for r in rows[-n:]]
        if all(s or e for s, e in zip(stalled, exhausted)):
            return (f"stalled: loss fell by less than {settings.stall_rtol:g} (relative) or the line search "
                    f"found no decrease in {n} steps in a row")
    if row["step"] + 1 >= settings.steps:
        return f"step limit {settings.steps}"
    return ""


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
        row["stop"] = stop_reason(settings, history)
        if row["stop"]:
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
        if row["stop"]:
            log(f"start {s + 1} stopped: {row['stop']}")
        if callback is not None:
            callback(s, row["step"], value)
    # the best point's loss, evaluated once more (the last step's update is never wasted this way)
    best_z = jnp.asarray(ck["best_z"], dtype)
    val, _ = value_and_grad(best_z)
    fac = np.asarray(factors_of(best_z, settings))
    return dict(zip(problem.keys, map(float, fac))), float(val), history, ck

