"""The study's tables and figures, and its comparison with the paper's findings and the literature.

    python scripts/paper_comparison.py --out results/paper-comparison [--fitted fits/rate-c6c7-shear/fitted.json]
    python scripts/paper_comparison.py --out DIR --study STUDY_DIR [--study-fitted STUDY_DIR]

Runs the default study (planar runs, rigid tendons, tables' m_rate) on the embedded SYNTHETIC cohort
(or ``--cohort``) and writes its outputs to ``OUT/study/``; with ``--fitted`` the same study with
the fitted rate law to ``OUT/study-fitted/``. ``--study`` (``--study-fitted``) reads the outputs
of an earlier ``python -m neckjax study`` instead of running it. Then writes ``OUT/comparison.md``:

- peak head kinematics of every mild condition (planar angular velocity, which in a planar run is
  the resultant, and the planar linear acceleration of the head mass centre, anterior-posterior in
  extension and left-right in lateral flexion, in g) against the mild impacts of Reynier et al. 2020
  (LITERATURE.md section 5), and of the football runs against the median football impact (20 g,
  1700 rad/s^2);
- whether every run has an acceleration and a deceleration phase inside the window;
- the mean (sd) impulse shares of every condition next to the paper's findings, with and without
  the fitted m_rate.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np
import pandas as pd

from neckjax.model.build import load_model, scale_model
from neckjax.params.cohort_io import default_cohort_dir, read_cohort
from neckjax.study import runs as St

G = 9.80665
# Reynier et al. 2020 (LITERATURE.md section 5): mean, sd of peak resultant linear acceleration (g)
# and angular velocity (rad/s), mild lateral impacts
REYNIER = {"relaxed": {"acc_g": (12.1, 1.8), "omega": (7.3, 0.5)},
           "cocontracted": {"acc_g": (12.1, 1.5), "omega": (6.8, 0.7)}}
FOOTBALL_MEDIAN = {"acc_g": 20.0, "alpha": 1700.0}  # instrumented mouthguards, LITERATURE.md section 5
# The paper's findings (Results, Figures 1 and 3): (condition, phase, statement, test on the mean shares in %)
FINDINGS = [
    ("extension_relaxed", "deceleration", "ligaments the largest resistive contributor",
     lambda s: s["ligament"] == min(s.values())),
    ("lateral_relaxed", "deceleration", "passive muscle the largest resistive contributor",
     lambda s: s["passive_muscle"] == min(s.values())),
    ("extension_cocontracted", "acceleration", "active muscle resists with over 30 %", lambda s: s["active_muscle"] <= -30),
    ("lateral_cocontracted", "acceleration", "active muscle resists with over 30 %", lambda s: s["active_muscle"] <= -30),
    ("extension_cocontracted", "deceleration", "active muscle the largest (about -50 %)",
     lambda s: s["active_muscle"] == min(s.values())),
    ("lateral_cocontracted", "deceleration", "active muscle the largest (about -50 %)",
     lambda s: s["active_muscle"] == min(s.values())),
    ("football_extension", "acceleration", "active muscle resists with less than 20 %", lambda s: -20 < s["active_muscle"] < 0),
    ("football_lateral", "acceleration", "active muscle resists with less than 20 %", lambda s: -20 < s["active_muscle"] < 0),
    ("football_extension", "deceleration", "ligaments the largest resistive contributor",
     lambda s: s["ligament"] == min(s.values())),
    ("football_lateral", "deceleration", "ligaments and passive muscle above active muscle",
     lambda s: s["ligament"] < s["active_muscle"] and s["passive_muscle"] < s["active_muscle"]),
]
CONTRIBUTORS = ("active_muscle", "passive_muscle", "ligament", "gravity")


def peak_kinematics(kin: pd.DataFrame) -> pd.DataFrame:
    """Peak |planar linear acceleration| (g), |angular velocity| (rad/s) and |angular acceleration|
    (rad/s^2) of every run in the kinematics window (the study's kinematics.csv), and its phases
    (:func:`neckjax.analysis.metrics.phases`; the window starts at the load's onset and ends with the run)."""
    from neckjax.analysis.metrics import phases

    rows = []
    for (subject, cond), d in kin.groupby(["subject", "condition"], sort=False):
        t, al = d["time_s"].to_numpy(), d["angular_acceleration_rad_s2"].to_numpy()
        ph = phases(t, al, onset=t[0])
        (a0, a1), (d0, d1) = ph["acceleration"], ph["deceleration"]
        rows.append((subject, cond, float(d["linear_acceleration_m_s2"].abs().max() / G),
                     float(d["angular_velocity_rad_s"].abs().max()), float(np.abs(al).max()),
                     a1 > a0 and a1 < len(t) - 1, d1 > d0, 1e3 * (t[a1] - t[a0]), 1e3 * (t[d1] - t[d0])))
    return pd.DataFrame(rows, columns=["subject", "condition", "peak_acc_g", "peak_omega_rad_s", "peak_alpha_rad_s2",
                                       "acceleration_phase", "deceleration_phase", "acceleration_ms",
                                       "deceleration_ms"])


def share_means(imp: pd.DataFrame) -> dict:
    imp = imp[imp["phase"].isin(["acceleration", "deceleration"]) & imp["contributor"].isin(CONTRIBUTORS)]
    g = imp.groupby(["condition", "phase", "contributor"])["normalized"]
    return {k: (100 * v.mean(), 100 * v.std()) for k, v in g}


def kinematics_section(pk: pd.DataFrame) -> list[str]:
    lines = ["## Peak head kinematics against the literature", "",
             "Peak planar linear acceleration of the head mass centre (anterior-posterior in extension, left-right in "
             "lateral flexion; a lower bound of the resultant) and peak angular velocity (in a planar run the "
             "resultant) in the window (-50 to 250 ms), mean (sd) [min-max] over the subjects. Reynier et al. 2020: "
             "peak resultants of mild lateral impacts in 20 volunteers, mean +- sd; 'in range' counts runs within "
             "mean +- 2 sd.", "",
             "| condition | peak acc (g) | Reynier 2020 | in range | peak omega (rad/s) | Reynier 2020 | in range |",
             "|---|---|---|---|---|---|---|"]
    for cond in St.MILD_CONDITIONS:
        d = pk[pk["condition"] == cond]
        st = cond.split("_")[1]
        cells = []
        for col, key in (("peak_acc_g", "acc_g"), ("peak_omega_rad_s", "omega")):
            mu, sd = REYNIER[st][key]
            x = d[col].to_numpy()
            inr = int(np.sum(np.abs(x - mu) <= 2 * sd))
            cells += [f"{x.mean():.1f} ({x.std(ddof=1):.1f}) [{x.min():.1f}-{x.max():.1f}]", f"{mu} +- {sd}",
                      f"{inr}/{len(x)}"]
        lines.append(f"| {cond} | " + " | ".join(cells) + " |")
    lines += ["", "| football condition | peak acc (g) | peak angular acceleration (rad/s^2) | median football impact |",
              "|---|---|---|---|"]
    for cond in St.FOOTBALL_CONDITIONS:
        d = pk[pk["condition"] == cond]
        lines.append(f"| {cond} | {d['peak_acc_g'].mean():.1f} [{d['peak_acc_g'].min():.1f}-{d['peak_acc_g'].max():.1f}]"
                     f" | {d['peak_alpha_rad_s2'].mean():.0f} [{d['peak_alpha_rad_s2'].min():.0f}-"
                     f"{d['peak_alpha_rad_s2'].max():.0f}] | {FOOTBALL_MEDIAN['acc_g']:.0f} g, "
                     f"{FOOTBALL_MEDIAN['alpha']:.0f} rad/s^2 |")
    ok = pk["acceleration_phase"] & pk["deceleration_phase"]
    lines += ["", f"Runs with a non-empty acceleration phase ending inside the window and a non-empty deceleration "
                  f"phase: {int(ok.sum())}/{len(pk)}; acceleration phases {pk['acceleration_ms'].min():.0f}-"
                  f"{pk['acceleration_ms'].max():.0f} ms, deceleration phases {pk['deceleration_ms'].min():.0f}-"
                  f"{pk['deceleration_ms'].max():.0f} ms.", ""]
    return lines


def findings_section(shares: dict, fitted: dict | None, label: str = "fitted m_rate") -> list[str]:
    head = "| condition, phase | paper | neckjax: active / passive / ligament / gravity (%) | agrees |"
    if fitted:
        head += f" {label}: active / passive / ligament / gravity (%) | agrees |"
    lines = ["## Impulse shares against the paper's findings", "",
             "Mean (sd) over the subjects of the normalised angular impulse (% of the run's external impulse; "
             "- = resisting the impact), planar runs, moment arms about the T1-C7 joint centre.", "", head,
             "|" + "---|" * (head.count("|") - 1)]
    for cond, phase, text, test in FINDINGS:
        row = [f"{cond}, {phase}", text]
        for sh in (shares, fitted) if fitted else (shares,):
            s = {c: sh[(cond, phase, c)][0] for c in CONTRIBUTORS}
            row.append(" / ".join(f"{sh[(cond, phase, c)][0]:+.0f} ({sh[(cond, phase, c)][1]:.0f})" for c in CONTRIBUTORS))
            resist = {c: s[c] for c in ("active_muscle", "passive_muscle", "ligament")}
            row.append("yes" if test(resist) else "no")
        lines.append("| " + " | ".join(row) + " |")
    return lines + [""]


def _read(path: Path, name: str) -> pd.DataFrame:
    return pd.read_csv(path / name, comment="#")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--cohort", type=Path, default=None)
    p.add_argument("--fitted", type=Path, default=None, help="a fit's fitted.json (the rate-law comparison)")
    p.add_argument("--study", type=Path, default=None, help="outputs of an earlier study (instead of running it)")
    p.add_argument("--study-fitted", type=Path, default=None, help="outputs of an earlier study with the fitted m_rate")
    p.add_argument("--label", default="fitted m_rate",
                   help="what the second study is (e.g. 'NBDL calibration' for a study --calibration's outputs)")
    p.add_argument("--title", default="The study against the paper and the literature")
    a = p.parse_args()
    cohort = read_cohort(a.cohort or default_cohort_dir())
    a.out.mkdir(parents=True, exist_ok=True)
    studies = {}
    for key, given, scale_file in (("tables", a.study, None), ("fitted", a.study_fitted, a.fitted)):
        if given is not None:
            studies[key] = given
        elif key == "tables" or scale_file is not None:
            base = load_model()
            if scale_file is not None:
                base = scale_model(base, {k: v for k, v in json.loads(scale_file.read_text()).items() if k != "loss"})
            res = St.run_study(base, cohort, log=print)
            studies[key] = a.out / ("study" if key == "tables" else "study-fitted")
            St.write_study(res, cohort, studies[key], log=print)
    pk = peak_kinematics(_read(studies["tables"], "kinematics.csv"))
    pk.to_csv(a.out / "peak_kinematics.csv", index=False, float_format="%.6g")
    shares = share_means(_read(studies["tables"], "impulses.csv"))
    fitted = share_means(_read(studies["fitted"], "impulses.csv")) if "fitted" in studies else None
    synthetic = "**SYNTHETIC cohort**: generated subjects and loads, not measured. " if cohort.synthetic else ""
    lines = [f"# {a.title}", "", synthetic +
             f"Cohort: {cohort.metadata.get('name')} ({len(cohort.subjects)} subjects), 60 planar runs, rigid "
             "tendons, natural-log rate law" + (f"; with the {a.label} alongside." if fitted else "."), ""]
    lines += kinematics_section(pk) + findings_section(shares, fitted, a.label)
    (a.out / "comparison.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
