"""The NBDL calibration: its scenario.json from a fit, and the validation of both models.

    python scripts/nbdl_calibration.py scenario   # fits/nbdl-15g-frontal/scenario.json from the fit
    python scripts/nbdl_calibration.py validate --out results/nbdl   # both models on all four volunteers
    python scripts/nbdl_calibration.py ablation   # which parts of the calibration matter

``scenario`` combines the fit's starting scenario (``fits/data/nbdl_start.json``: the reflex law and
the material fit's factors) with its ``fitted.json`` into the calibration's ``scenario.json``: the
fitted factors multiply the start's (a key of both is multiplied, the others are added), and
the solver's step budget is raised (the stiffer tissues take more explicit steps).

``validate`` runs ``validate nbdl`` on the four volunteers with the model as built and with
``--calibration fits/nbdl-15g-frontal``, then writes ``fits/nbdl-15g-frontal/validation.md`` (the
tables the docs include), ``docs/validation-nbdl-scores.csv``, ``docs/validation-nbdl.png``,
``docs/validation-nbdl-calibrated-scores.csv`` and ``docs/validation-nbdl-calibrated.png``.
The fit saw PID1635, PID1638 and PID1641; PID1636 is held out.

``ablation`` runs the fitted volunteers with parts of the calibration taken away or added one at
a time and writes ``fits/nbdl-15g-frontal/ablation.md``: mean head-rotation rating, mean peak
rotation against the data's and the rotation at 300 ms.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CAL = ROOT / "fits" / "nbdl-15g-frontal"
START = ROOT / "fits" / "data" / "nbdl_start.json"
SUBJECTS = sorted((ROOT / "data" / "nbdl-15g-frontal" / "subjects").glob("PID*.csv"))
HELD_OUT = ("PID1636",)
CHANNELS = ("head_y_rot_deg", "head_y_rot_acc_rad_s2", "head_x_acc_g", "head_z_acc_g", "head_x_disp_mm",
            "head_z_disp_mm")
GOAL = {"head_y_rot_deg": 0.8, "head_y_rot_acc_rad_s2": 0.7, "head_x_acc_g": 0.7, "head_z_acc_g": 0.7}


def write_scenario() -> dict:
    start = json.loads(START.read_text())
    fitted = json.loads((CAL / "fitted.json").read_text())
    fitted.pop("loss", None)
    scale = dict(start.get("scale", {}))
    for k, v in fitted.items():
        scale[k] = scale.get(k, 1.0) * v
    # the calibrated tissues are stiffer: a volunteer may need more explicit steps than the
    # default budget (30000), which bounds the fit's trials, not the calibrated model
    cal = {**start, "scale": scale, "solver": {"max_steps": 300000}}
    (CAL / "scenario.json").write_text(json.dumps(cal, indent=1) + "\n")
    return cal


def _validate(out: Path, calibrated: bool):
    cmd = [sys.executable, "-m", "neckjax", "validate", "nbdl", *map(str, SUBJECTS), "--out", str(out)]
    if calibrated:
        cmd += ["--calibration", str(CAL)]
    subprocess.run(cmd, check=True)


def _scores_table(scores) -> list[str]:
    piv = scores.pivot(index="subject", columns="channel", values="overall")[list(CHANNELS)]
    head = "| subject | " + " | ".join(f"`{c}`" for c in CHANNELS) + " |"
    lines = [head, "|---" * (len(CHANNELS) + 1) + "|"]
    for s, row in piv.iterrows():
        tag = " (held out)" if s in HELD_OUT else ""
        lines.append(f"| {s}{tag} | " + " | ".join(f"{v:.3f}" for v in row) + " |")
    lines.append("| mean | " + " | ".join(f"{v:.3f}" for v in piv.mean()) + " |")
    return lines


def _peaks_table(default, calibrated) -> list[str]:
    lines = ["| subject | data | as built | calibrated | calibrated / data |", "|---|---|---|---|---|"]
    for s in sorted(set(default.subject)):
        d = default[(default.subject == s) & (default.channel == "head_y_rot_deg")].iloc[0]
        c = calibrated[(calibrated.subject == s) & (calibrated.channel == "head_y_rot_deg")].iloc[0]
        tag = " (held out)" if s in HELD_OUT else ""
        lines.append(f"| {s}{tag} | {d.data_peak:.1f}° at {d.data_peak_time_ms:g} ms | {d.model_peak:.1f}° at "
                     f"{d.model_peak_time_ms:g} ms | {c.model_peak:.1f}° at {c.model_peak_time_ms:g} ms | "
                     f"{c.model_peak / c.data_peak:.2f} |")
    return lines


def _goal_lines(calibrated) -> list[str]:
    piv = calibrated.pivot(index="subject", columns="channel", values="overall")
    rot = calibrated[calibrated.channel == "head_y_rot_deg"].set_index("subject")
    out = []
    for subset, name in ((list(HELD_OUT), "held out"), (sorted(set(piv.index) - set(HELD_OUT)), "fitted")):
        met = [f"`{c}` ≥ {g}: {sum(piv.loc[subset, c] >= g)}/{len(subset)}" for c, g in GOAL.items()]
        within = sum(abs(rot.loc[subset, "model_peak"] / rot.loc[subset, "data_peak"] - 1) <= 0.10)
        out.append(f"- {name} ({', '.join(subset)}): " + "; ".join(met)
                   + f"; peak rotation within 10 %: {within}/{len(subset)}.")
    return out


def validate(out: Path) -> None:
    import pandas as pd

    _validate(out / "default", False)
    _validate(out / "calibrated", True)
    default = pd.read_csv(out / "default" / "scores.csv")
    calibrated = pd.read_csv(out / "calibrated" / "scores.csv")
    docs = ROOT / "docs"
    shutil.copyfile(out / "default" / "scores.csv", docs / "validation-nbdl-scores.csv")
    shutil.copyfile(out / "default" / "nbdl.png", docs / "validation-nbdl.png")
    shutil.copyfile(out / "calibrated" / "scores.csv", docs / "validation-nbdl-calibrated-scores.csv")
    shutil.copyfile(out / "calibrated" / "nbdl.png", docs / "validation-nbdl-calibrated.png")
    lines = ["<!-- generated by scripts/nbdl_calibration.py validate; do not edit -->", "",
             "ISO/TS 18571 overall rating, the model as built (Tables S2–S3, every activation 0.01):", "",
             *_scores_table(default), "",
             "The calibrated model (`--calibration fits/nbdl-15g-frontal`):", "", *_scores_table(calibrated), "",
             "Peak head rotation (absolute, sled frame):", "", *_peaks_table(default, calibrated), "",
             "The goal (rating ≥ 0.8 for head rotation, ≥ 0.7 for the angular and linear head "
             "accelerations, peak rotation within 10 %), calibrated model:", "", *_goal_lines(calibrated), ""]
    (CAL / "validation.md").write_text("\n".join(lines))
    print("\n".join(lines))


def _variants(cal: dict) -> dict:
    start = json.loads(START.read_text())
    material = {k: v for k, v in start["scale"].items()}
    fitted = {k: v for k, v in json.loads((CAL / "fitted.json").read_text()).items() if k != "loss"}
    no_reflex = {k: v for k, v in cal.items() if k != "reflex"}
    return {
        "as built": {},
        "material factors only": {"scale": material},
        "reflex only (start level)": {"reflex": start["reflex"]},
        "start: material factors + reflex": start,
        "calibrated": cal,
        "calibrated without the reflex": no_reflex,
        "calibrated without the material factors": {**cal, "scale": {k: v for k, v in cal["scale"].items()
                                                                      if k not in material or k in fitted}},
    }


def ablation() -> None:
    import numpy as np

    from neckjax.core.runtime import enable_x64

    enable_x64("float64")
    from neckjax.model.build import load_model
    from neckjax.study.validate import run_nbdl, scores_table

    cal = json.loads((CAL / "scenario.json").read_text())
    subjects = [p for p in SUBJECTS if p.stem not in HELD_OUT]
    model = load_model()
    lines = ["<!-- generated by scripts/nbdl_calibration.py ablation; do not edit -->", "",
             f"The fitted volunteers ({', '.join(p.stem for p in subjects)}); means over them.", "",
             "| model | head rotation rating | peak rotation, model / data | rotation at 300 ms: model (data) |",
             "|---|---|---|---|"]
    for name, base in _variants(cal).items():
        res = run_nbdl(model, subjects, base, log=lambda *a: None)
        sc = scores_table(res)
        rot = sc[sc.channel == "head_y_rot_deg"]
        end_m = np.mean([r[2].head_y_rot_deg.to_numpy()[-1] for r in res])
        end_d = np.mean([r[1].head_y_rot_deg.to_numpy()[-1] for r in res])
        lines.append(f"| {name} | {rot.overall.mean():.3f} | {(rot.model_peak / rot.data_peak).mean():.2f} | "
                     f"{end_m:.0f}° ({end_d:.0f}°) |")
        print(lines[-1], flush=True)
    (CAL / "ablation.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("scenario", "validate", "ablation"))
    p.add_argument("--out", type=Path, default=ROOT / "results" / "nbdl")
    a = p.parse_args(argv)
    if a.what == "scenario":
        print(json.dumps(write_scenario(), indent=1))
    elif a.what == "validate":
        validate(a.out)
    else:
        ablation()
    return 0


if __name__ == "__main__":
    sys.exit(main())
