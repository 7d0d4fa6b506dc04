"""Figures (matplotlib, no pyplot): ligament placement is in ligament_placement; study figures here."""

from __future__ import annotations

import numpy as np

from ..core.figures import subplots
from .metrics import CONTRIBUTORS

COLORS = {"external": "#444444", "gravity": "#999999", "active_muscle": "#c0392b", "passive_muscle": "#e59866",
          "ligament": "#2874a6", "angular_momentum_change": "#27ae60"}


def _label(fig, synthetic: bool):
    if synthetic:
        fig.text(0.5, 0.005, "SYNTHETIC COHORT: generated subjects and loads, not measured data",
                 ha="center", va="bottom", fontsize=8, color="#b03a2e")


def impulse_shares(impulses, path, synthetic: bool):
    """Figure 1: normalized angular impulses by contributor, acceleration and deceleration phases."""
    conds = list(dict.fromkeys(impulses["condition"]))
    fig, axes = subplots(2, (len(conds) + 1) // 2, figsize=(4.2 * ((len(conds) + 1) // 2), 7.5), sharey=True)
    for ax, cond in zip(axes.flat, conds):
        d = impulses[(impulses["condition"] == cond) & impulses["contributor"].isin(CONTRIBUTORS)]
        for k, phase in enumerate(("acceleration", "deceleration")):
            g = d[d["phase"] == phase].groupby("contributor")["normalized"]
            mean, sd = g.mean().reindex(CONTRIBUTORS), g.std().reindex(CONTRIBUTORS)
            x = np.arange(len(CONTRIBUTORS)) + (k - 0.5) * 0.38
            ax.bar(x, mean, 0.36, yerr=sd, color=[COLORS[c] for c in CONTRIBUTORS], alpha=1.0 if k == 0 else 0.55,
                   edgecolor="k", linewidth=0.4, capsize=2, label=phase)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xticks(range(len(CONTRIBUTORS)), [c.replace("_", "\n") for c in CONTRIBUTORS], fontsize=7)
        ax.set_title(cond.replace("_", " "), fontsize=10)
    axes.flat[0].set_ylabel("angular impulse / external impulse")
    axes.flat[0].legend(fontsize=7, title="solid: acceleration, light: deceleration", title_fontsize=7)
    fig.suptitle("Angular impulse contributions (mean \u00b1 sd over subjects)")
    _label(fig, synthetic)
    fig.tight_layout(rect=(0, 0.02, 1, 0.97))
    fig.savefig(path, dpi=130)


def moment_histories(per_run, runs, t, topology, path, subject, conditions, synthetic: bool, by="type"):
    """Figure 2/3: moment time histories of one subject, by contributor type or by group."""
    picks = [(k, r) for k, r in enumerate(runs) if r.subject == subject and r.condition in conditions]
    fig, axes = subplots(1, len(picks), figsize=(6 * len(picks), 4.2), squeeze=False)
    for ax, (k, run) in zip(axes[0], picks):
        m = per_run[k]["moments"]
        tt = (t - 0.08) * 1e3
        if by == "type":
            for c in CONTRIBUTORS:
                ax.plot(tt, m[c], color=COLORS[c], label=c.replace("_", " "))
        else:
            for kind, key, names in (("active", "active_muscle_elements", topology.muscle_groups),
                                     ("passive", "passive_muscle_elements", topology.muscle_groups),
                                     ("ligament", "ligament_elements", topology.ligament_groups)):
                groups = list(dict.fromkeys(names))
                tot = {g: m[key][:, [n == g for n in names]].sum(1) for g in groups}
                for g in sorted(groups, key=lambda g: -np.abs(tot[g]).max())[:4]:
                    ax.plot(tt, tot[g], ls={"active": "-", "passive": "--", "ligament": ":"}[kind],
                            label=f"{g} ({kind})")
            ax.plot(tt, m["external"], color="k", lw=1.2, label="external")
        for name, (i, j) in per_run[k]["phases"].items():
            if name in ("acceleration", "deceleration") and j > i:
                ax.axvspan(tt[i], tt[j], color="#f4d03f" if name == "acceleration" else "#aed6f1", alpha=0.25)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlim(-50, 250)
        ax.set_xlabel("time from trigger (ms)")
        ax.set_ylabel("moment (N m), + = impact direction")
        ax.set_title(f"{subject} {run.condition.replace('_', ' ')}", fontsize=10)
        ax.legend(fontsize=6, ncol=2)
    _label(fig, synthetic)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=130)
