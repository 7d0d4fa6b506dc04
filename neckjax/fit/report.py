"""A fit's outputs: fitted factors, report, figures and provenance."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from .problem import FitSettings, Problem


def sha256(path: Path) -> str:
    from ..params.tables import sha256_path

    return sha256_path(path)


def _display_path(p) -> str:
    """A path without the machine's part (for reports): the packaged data as ``neckjax/data/...``,
    a path inside the working directory relative to it, any other as given."""
    from ..params.resources import DATA_DIR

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

    from ..params.tables import PARAMS_DIR

    pdir = Path(params) if params else PARAMS_DIR
    vers = {}
    for pkg in ("neckjax", "jax", "jaxlib", "diffrax", "equinox", "optax", "numpy", "pandas", "scipy"):
        try:
            vers[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            vers[pkg] = None
    return {
        "command": ["python", "-m", "neckjax.fit.command", *argv[1:]] if argv[:1] == ["fit"] else ["python", "-m", "neckjax", *argv],
        "date_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
        "inputs": {k: {"path": _display_path(v), "sha256": sha256(Path(v))} for k, v in problem.inputs.items()},
        "params": {"path": _display_path(pdir), "sha256": sha256(pdir)},
        "kind": problem.kind, "keys": list(problem.keys), "settings": dataclasses.asdict(settings),
        "versions": vers,
    }


def _plot_history(history, path):
    from ..core.figures import subplots
    import pandas as pd

    h = pd.DataFrame(history)
    fig, ax = subplots(figsize=(6, 3.6))
    for s, d in h.groupby("start"):
        ax.semilogy(d["step"] + 1, d["loss"].clip(lower=1e-300), marker=".", label=f"start {s + 1}")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _plot_fit(problem: Problem, fitted: dict, path, note: str):
    """Data against the model before (factors 1) and after the fit."""
    from ..core.figures import subplots
    import numpy as np

    from ..model.build import scale_model
    from . import targets as T

    after = scale_model(problem.base, fitted)
    tg, smooth = problem.target, problem.options.smooth_ligaments
    if problem.kind == "material":
        groups = list(dict.fromkeys(e.split("_")[0] for e in tg.elements))
        fig, axes = subplots(1, len(groups), figsize=(3.6 * len(groups), 3.4), squeeze=False)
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
        fig, ax = subplots(figsize=(5.5, 3.8))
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
        fig, ax = subplots(figsize=(5.5, 3.8))
        M0, M1 = (np.asarray(T.fsu_moments(m, tg, smooth)) for m in (problem.base, after))
        x = np.arange(len(tg.moment))
        ax.bar(x - 0.27, tg.moment, 0.27, color="0.6", label="data")
        ax.bar(x, M0, 0.27, color="#e59866", label="tables")
        ax.bar(x + 0.27, M1, 0.27, color="#2874a6", label="fitted")
        ax.set_xticks(x, [f"{u}\n{np.rad2deg(r):.0f}\u00b0" for u, r in zip(tg.units, tg.rotation)], fontsize=7)
        ax.set_ylabel("moment (N m)")
        ax.legend(fontsize=7)
    elif problem.kind == "nbdl":
        fig, ax = _plot_nbdl(problem, after)
    else:
        fig, ax = _plot_kinematics(problem, after)
    if note:
        fig.text(0.5, 0.005, note[:140], ha="center", va="bottom", fontsize=7, color="#b03a2e")
    fig.tight_layout(rect=(0, 0.03 if note else 0, 1, 1))
    fig.savefig(path, dpi=120)


def _plot_kinematics(problem, after):
    from ..core.figures import subplots
    import numpy as np

    tg = problem.target
    sims = problem.extra.get("simulate_runs")
    fig, axes = subplots(1, min(len(tg.names), 4), figsize=(4 * min(len(tg.names), 4), 3.4), squeeze=False)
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


def _plot_nbdl(problem, after):
    from ..core.figures import subplots
    import numpy as np

    from . import targets as T

    tg = problem.target
    sims = problem.extra["simulate_runs"]
    n = len(tg.runs)
    fig, axes = subplots(len(tg.channels), n, figsize=(3.6 * n, 3.0 * len(tg.channels)), squeeze=False,
                         sharex=True)
    runs = [sims(m) for m in (problem.base, after)]
    for i, ch in enumerate(tg.channels):
        c = T.NBDL_FIT_CHANNELS.index(ch)
        for r, name in enumerate(tg.runs):
            ax = axes[i, r]
            ax.plot(tg.times * 1e3, tg.values[r, :, i], color="0.5", lw=1.6, label="data")
            for (ts, y), lab, col in zip(runs, ("factors 1", "fitted"), ("#e59866", "#2874a6")):
                ax.plot(np.asarray(ts[r]) * 1e3, y[r, :, c], color=col, lw=0.9, ls="--" if lab == "factors 1" else "-",
                        label=lab)
            ax.set_title(f"{name}: {ch}", fontsize=9)
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time (ms)")
    axes[0, 0].legend(fontsize=7)
    return fig, axes


def at_bound(factor: float, settings: FitSettings, rel: float = 1e-3) -> bool:
    return abs(math.log(factor / settings.lower)) < rel or abs(math.log(settings.upper / factor)) < rel


def write_results(out: Path, problem: Problem, settings: FitSettings, fitted, loss, history, provenance_dict,
                  note: str = ""):
    """Write fitted.json, history.csv, report.md (+ figures) and provenance.json, each atomically."""
    import pandas as pd

    from ..core.files import write_csv_atomic, write_text_atomic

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
    targets = [v for k, v in problem.inputs.items() if k.startswith("target")]
    lines += [f"- target: {', '.join(f'`{t}`' for t in targets)} ({problem.describe})"]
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
    if "stop" in h:
        lines += ["| start | steps | stopped because |", "|---|---|---|"]
        lines += [f"| {int(r['start']) + 1} | {int(r['step']) + 1} | {r['stop']} |"
                  for _, r in h.iterrows() if isinstance(r["stop"], str) and r["stop"]]
        lines += [""]
    write_text_atomic("\n".join(lines), out / "report.md")
    # fitted.json last: its presence means the fit finished and every other file is whole
    write_text_atomic(json.dumps({**fitted, "loss": loss}, indent=1), out / "fitted.json")


def _rate_summary(problem: Problem, fitted: dict) -> str:
    import numpy as np

    from ..model.build import scale_model

    m0 = np.asarray(problem.base.ligaments.m_rate)
    m1 = np.asarray(scale_model(problem.base, fitted).ligaments.m_rate)
    sel = problem.target.elements.sum(0) > 0
    base = "e (natural)" if problem.options.log_base == math.e else "10"
    return (f"m_rate of the elements the data apply to (log base {base}): tables {m0[sel].min():.3g}-{m0[sel].max():.3g}, "
            f"fitted {m1[sel].min():.4g}-{m1[sel].max():.4g}.")

