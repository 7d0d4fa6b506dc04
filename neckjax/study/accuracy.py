"""The study's accuracy contract: how close its outputs must be to a tight reference solution.

A solver, step-size controller, tolerance, precision or formulation may be neckjax's default when
the study it runs meets :data:`CONTRACT` against the reference: the 60 runs of the default study
integrated with Dopri8 at rtol 1e-10, its steps ending at the load's sample times
(``scripts/accuracy_reference.py`` writes it). The outputs compared are

- every coordinate of every run at every output sample (1 ms), in rad;
- every impulse share (acceleration and deceleration phases, every contributor), in percentage
  points of the run's external impulse;
- every run's peak head angle, angular velocity, angular acceleration and linear acceleration
  over the analysis window, relative to the reference peak.

    out = contract_outputs(run_study(model, cohort))
    errors = contract_errors(out, load_reference(path))     # the largest error of each kind
    assert all(errors[k] <= CONTRACT[k] for k in CONTRACT)
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

CONTRACT = {"trajectory_rad": 1e-4, "share_points": 0.2, "peak_relative": 1e-3}
REFERENCE_OPTIONS = {"solver": "dopri8", "rtol": 1e-10, "atol": 1e-12, "max_steps": 400_000, "load_breakpoints": True}
PEAK_SIGNALS = ("angle_rad", "angular_velocity_rad_s", "angular_acceleration_rad_s2", "linear_acceleration_m_s2")


def contract_outputs(results: dict) -> dict:
    """The compared outputs of a study's results (:func:`neckjax.study.run_study`), keyed by run
    ``subject/condition``: ``q`` (runs, samples, coordinates), ``shares`` (a Series of percentage
    points indexed by run, phase and contributor) and ``peaks`` (runs x :data:`PEAK_SIGNALS`)."""
    import pandas as pd

    runs = [f"{r.subject}/{r.condition}" for r in results["runs"]]
    imp = results["impulses"]
    imp = imp[imp["phase"].isin(["acceleration", "deceleration"]) & (imp["contributor"] != "external")]
    shares = imp.assign(run=imp["subject"] + "/" + imp["condition"]).set_index(
        ["run", "phase", "contributor"])["normalized"] * 100.0
    kin = results["kinematics"]
    kin = kin.assign(run=kin["subject"] + "/" + kin["condition"])
    peaks = kin.groupby("run")[list(PEAK_SIGNALS)].agg(lambda x: np.abs(x).max()).reindex(runs)
    return {"runs": runs, "q": np.asarray(results["trajectory"].q), "shares": shares.sort_index(),
            "peaks": pd.DataFrame(peaks, index=pd.Index(runs, name="run"))}


def contract_errors(out: dict, ref: dict, runs: list[str] | None = None) -> dict:
    """The largest error of each kind in :data:`CONTRACT`, of ``out`` against ``ref`` (both from
    :func:`contract_outputs`), over ``runs`` (default: every run of ``out``; each must be in ``ref``).
    Also ``worst``: the run and output where each largest error sits."""
    runs = list(out["runs"]) if runs is None else list(runs)
    missing = [r for r in runs if r not in ref["runs"]]
    if missing:
        raise ValueError(f"runs not in the reference: {missing[:5]}")
    i_out = [out["runs"].index(r) for r in runs]
    i_ref = [ref["runs"].index(r) for r in runs]
    dq = np.abs(out["q"][i_out] - ref["q"][i_ref])
    k = np.unravel_index(np.argmax(dq), dq.shape)
    s_out = out["shares"][out["shares"].index.get_level_values("run").isin(runs)]
    s_ref = ref["shares"].reindex(s_out.index)
    if s_ref.isna().any():
        raise ValueError("the reference lacks impulse shares of these runs")
    ds = (s_out - s_ref).abs()
    p_out, p_ref = out["peaks"].loc[runs], ref["peaks"].loc[runs]
    dp = (p_out - p_ref).abs() / p_ref.abs()
    pk = dp.stack().idxmax()
    return {"trajectory_rad": float(dq.max()), "share_points": float(ds.max()), "peak_relative": float(dp.max().max()),
            "worst": {"trajectory_rad": f"{runs[k[0]]}, coordinate {k[2]}, sample {k[1]}",
                      "share_points": "/".join(map(str, ds.idxmax())), "peak_relative": f"{pk[0]}, {pk[1]}"}}


def save_reference(out: dict, path: Path, note: str) -> None:
    """Write :func:`contract_outputs` to one compressed ``.npz`` (``note``: how it was made)."""
    shares = out["shares"].reset_index()
    buf = io.BytesIO()
    np.savez_compressed(buf, runs=np.array(out["runs"]), q=out["q"],
                        share_run=shares["run"].to_numpy(str), share_phase=shares["phase"].to_numpy(str),
                        share_contributor=shares["contributor"].to_numpy(str),
                        share_points=shares["normalized"].to_numpy(float),
                        peaks=out["peaks"].to_numpy(float), peak_signals=np.array(PEAK_SIGNALS),
                        note=np.array(note))
    from ..core.files import write_bytes_atomic

    write_bytes_atomic(buf.getvalue(), Path(path))


def load_reference(path: Path) -> dict:
    """Read what :func:`save_reference` wrote, in the form of :func:`contract_outputs`."""
    import pandas as pd

    with np.load(path) as d:
        runs = [str(r) for r in d["runs"]]
        idx = pd.MultiIndex.from_arrays([d["share_run"], d["share_phase"], d["share_contributor"]],
                                        names=["run", "phase", "contributor"])
        return {"runs": runs, "q": np.array(d["q"]),
                "shares": pd.Series(d["share_points"], index=idx, name="normalized").sort_index(),
                "peaks": pd.DataFrame(d["peaks"], index=pd.Index(runs, name="run"),
                                      columns=[str(c) for c in d["peak_signals"]]),
                "note": str(d["note"])}
