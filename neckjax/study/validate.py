"""``python -m neckjax validate nbdl SUBJECT.csv … --out DIR``: the model against volunteers.

Each volunteer's run is driven by its own T1 channels: the sled pulse (T1 X acceleration minus
the second derivative of T1 X displacement, the part of the inertial acceleration that is not
T1's motion on the sled), T1's X and Z displacement relative to the sled and its Y rotation, at
the T1–C7 joint centre (the data do not say where their T1 mount is). Axes of the data: X
forward, Y left, Z up (positive Y rotation = flexion), accelerations inertial in sled axes,
displacements relative to the sled; model: x = X, y = Z, z = −Y (``neckjax.dynamics.torso.AXES``).

Outputs: ``DIR/<stem>/head.csv`` (the input's head channels, columns, units and conventions, at
0.5 ms over the input's times), ``DIR/<stem>/model_head.csv`` and ``injury.csv`` (``neckjax.analysis.head``),
``DIR/scores.csv`` (ISO/TS 18571 of every head channel, with the ``objective-rating-metrics``
package, and the peaks), ``DIR/nbdl.png`` (every channel against the data). Nothing is written
unless every run succeeded; each file is written whole.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

G0 = 9.80665
HEAD_CHANNELS = ("head_x_acc_g", "head_z_acc_g", "head_y_rot_acc_rad_s2", "head_x_disp_mm", "head_z_disp_mm",
                 "head_y_rot_deg")
T1_CHANNELS = ("t1_x_acc_g", "t1_z_acc_g", "t1_x_disp_mm", "t1_z_disp_mm", "t1_y_rot_deg")
COLUMNS = ("time_ms",) + HEAD_CHANNELS + T1_CHANNELS
OUTPUT_DT_MS = 0.5
SCORE_DT = 1e-4  # s: ISO/TS 18571 (and the package) take curves sampled at 10 kHz
# pairs (acceleration column, factor to SI; value column, factor to SI) that must agree as
# acceleration = d^2 value / dt^2 (the data's own conventions): the unit check
CONSISTENCY = (("t1_z_acc_g", G0, "t1_z_disp_mm", 1e-3), ("head_y_rot_acc_rad_s2", 1.0, "head_y_rot_deg", np.pi / 180))
CALIBRATION_KEYS = {"model", "activation", "reflex", "scale", "initial", "locked", "solver"}


def _second_derivative(t, x):
    from scipy.interpolate import CubicSpline

    return CubicSpline(t, x, bc_type="natural")(t, 2)


T1_FILTER_HZ = 100.0  # default low-pass of the T1 channels that drive the model


def lowpass(x, dt, cutoff_hz):
    """Zero-phase 4th-order Butterworth low-pass (scipy ``filtfilt``); ``cutoff_hz`` 0: none."""
    if not cutoff_hz:
        return np.asarray(x, float)
    from scipy.signal import butter, filtfilt

    b, a = butter(4, cutoff_hz, fs=1.0 / dt)
    return filtfilt(b, a, np.asarray(x, float))


def read_subject(path) -> "pd.DataFrame":  # noqa: F821
    """Read and check one volunteer's file; every problem is a one-line ValueError."""
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        df = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a CSV table ({str(e).splitlines()[0]})") from None
    missing = [c for c in COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(missing)} (columns of the NBDL files: "
                         f"{', '.join(COLUMNS)})")
    df = df[list(COLUMNS)]
    vals = df.apply(pd.to_numeric, errors="coerce")
    bad = vals.isna() | ~np.isfinite(vals)
    if bad.values.any():
        i, j = np.argwhere(bad.values)[0]
        raise ValueError(f"{path} row {i + 2}: column {COLUMNS[j]!r} is not a finite number: {df.iat[i, j]!r}")
    if len(vals) < 10:
        raise ValueError(f"{path}: {len(vals)} samples; at least 10 needed")
    t = vals["time_ms"].to_numpy()
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0)) + 1
        raise ValueError(f"{path} row {i + 2}: time_ms must increase ({t[i]} after {t[i - 1]})")
    if np.abs(dt - dt.mean()).max() > 1e-6 * max(dt.mean(), 1e-9) + 1e-9:
        i = int(np.argmax(np.abs(dt - dt.mean()))) + 1
        raise ValueError(f"{path} row {i + 2}: time_ms is not uniformly sampled (step {dt[i - 1]:g} ms, mean "
                         f"{dt.mean():g} ms)")
    span = t[-1] - t[0]
    if span < 1.0:
        raise ValueError(f"{path}: time_ms spans {span:g}: times in seconds, not milliseconds?")
    if abs(dt.mean() - OUTPUT_DT_MS) > 1e-9:
        raise ValueError(f"{path}: samples every {dt.mean():g} ms; the NBDL files (and head.csv) are at "
                         f"{OUTPUT_DT_MS} ms")
    ts = (t - t[0]) * 1e-3
    for acc, fa, val, fv in CONSISTENCY:  # low-passed alike (the displacements are held steps)
        a = lowpass(vals[acc].to_numpy() * fa, ts[1] - ts[0], T1_FILTER_HZ)
        d2 = _second_derivative(ts, lowpass(vals[val].to_numpy() * fv, ts[1] - ts[0], T1_FILTER_HZ))
        if np.abs(a).max() == 0 or np.abs(d2).max() == 0:
            continue
        k = float(a @ d2 / (d2 @ d2))  # least-squares a = k d2
        r = float(np.corrcoef(a, d2)[0, 1])
        if r > 0.8 and not (1 / 3 < k < 3):  # unambiguous: the two agree in shape, not in scale
            raise ValueError(f"{path}: {acc} is {k:.3g} x the second derivative of {val} in the stated units "
                             "(expected 1): one of them is in other units")
    return vals


def torso_spec(vals, point, cutoff_hz: float = T1_FILTER_HZ) -> dict:
    """The scenario's ``torso`` of one volunteer, in the data's axes and units.

    The T1 channels are low-passed (``cutoff_hz``; their displacements are held steps, their
    accelerations spiky). The sled pulse is the T1 acceleration minus the second derivative of
    T1's displacement relative to the sled (the natural spline's, the one the drive uses), in X
    and Z, so the torso's inertial acceleration equals the T1 acceleration channels at every
    sample and its position relative to the sled the T1 displacement channels.
    """
    t = (vals["time_ms"].to_numpy() - vals["time_ms"].iloc[0]) * 1e-3
    dt = t[1] - t[0]
    ch = {c: lowpass(vals[c].to_numpy(), dt, cutoff_hz) for c in T1_CHANNELS}
    x_mm, z_mm = ch["t1_x_disp_mm"], ch["t1_z_disp_mm"]
    sled_x = ch["t1_x_acc_g"] - _second_derivative(t, x_mm * 1e-3) / G0
    sled_z = ch["t1_z_acc_g"] - _second_derivative(t, z_mm * 1e-3) / G0
    zero = np.zeros_like(t)
    return {"t": (t * 1e3).tolist(), "axes": "x-forward-y-left-z-up",
            "units": {"time": "ms", "length": "mm", "angle": "deg", "acceleration": "g"},
            "sled_acceleration": np.stack([sled_x, zero, sled_z], 1).tolist(),
            "displacement": np.stack([x_mm, zero, z_mm], 1).tolist(),
            "rotation": np.stack([zero, ch["t1_y_rot_deg"], zero], 1).tolist(),
            "point": [float(x) for x in point]}


def nbdl_head_table(time_ms, samples) -> "pd.DataFrame":  # noqa: F821
    """The model's head channels in the data's columns, units and conventions."""
    import pandas as pd

    rel = samples["com_sled"] - samples["com_sled"][0]
    return pd.DataFrame({
        "time_ms": np.asarray(time_ms),
        "head_x_acc_g": samples["com_acc"][:, 0] / G0,
        "head_z_acc_g": samples["com_acc"][:, 1] / G0,
        "head_y_rot_acc_rad_s2": -samples["alpha"][:, 2],
        "head_x_disp_mm": rel[:, 0] * 1e3,
        "head_z_disp_mm": rel[:, 1] * 1e3,
        "head_y_rot_deg": -np.degrees(samples["angle"][:, 0]),
    })


def _peak(t, x):
    k = int(np.argmax(np.abs(x)))
    return float(x[k]), float(t[k])


def score_channel(t_ms, data, model) -> dict:
    """ISO/TS 18571 ratings of ``model`` against ``data`` (the reference), at 10 kHz."""
    from objective_rating_metrics.rating import ISO18571

    t = (np.asarray(t_ms) - t_ms[0]) * 1e-3
    n = int(round(t[-1] / SCORE_DT)) + 1
    tt = np.arange(n) * SCORE_DT
    ref = np.stack([tt, np.interp(tt, t, data)], 1)
    cmp = np.stack([tt, np.interp(tt, t, model)], 1)
    iso = ISO18571(reference_curve=ref, comparison_curve=cmp)
    return {"corridor": iso.corridor_rating(), "phase": iso.phase_rating(), "magnitude": iso.magnitude_rating(),
            "slope": iso.slope_rating(), "overall": iso.overall_rating()}


def figure(results) -> bytes:
    """Every head channel of every volunteer: data (solid) and model (dashed). PNG bytes."""
    import io

    from ..core.figures import subplots

    fig, axes = subplots(3, 2, figsize=(11, 10), sharex=True)
    for i, (stem, data, model) in enumerate(results):
        color = f"C{i}"
        for ax, ch in zip(axes.T.ravel(), HEAD_CHANNELS):
            ax.plot(data["time_ms"], data[ch], color=color, lw=1.2, label=f"{stem} data" if ch == HEAD_CHANNELS[0] else None)
            ax.plot(model["time_ms"], model[ch], color=color, lw=1.2, ls="--",
                    label=f"{stem} model" if ch == HEAD_CHANNELS[0] else None)
            ax.set_title(ch, fontsize=10)
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time (ms)")
    fig.legend(loc="lower center", ncol=4, fontsize=8)
    fig.suptitle("NBDL 15 g frontal: volunteers (solid) and neckjax driven by their T1 (dashed)")
    fig.tight_layout(rect=(0, 0.06, 1, 0.97))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


def read_calibration(path) -> dict:
    """``--calibration DIR``: ``DIR/scenario.json``, the scenario fields every run takes."""
    from ..core.files import read_json

    f = Path(path) / "scenario.json"
    data = read_json(f, "no such file (the calibrated model's scenario fields)")
    if not isinstance(data, dict) or set(data) - CALIBRATION_KEYS:
        bad = sorted(set(data) - CALIBRATION_KEYS) if isinstance(data, dict) else data
        raise ValueError(f"{f}: unknown field(s) {bad}; fields: {sorted(CALIBRATION_KEYS)}")
    return data


def run_specs(model, paths, subjects, base: dict, cutoff_hz: float = T1_FILTER_HZ):
    """Each volunteer's run: ``base`` (a calibration's fields) with the volunteer's window and T1
    drive (at the T1-C7 joint centre). Returns ``[(scenario, options, scale)]``."""
    from ..simulate.scenario import build_scenario

    point = np.asarray(model.joints.parent_p[0], float)  # the T1-C7 joint centre, torso frame
    built = []
    for p, vals in zip(paths, subjects):
        t = vals["time_ms"].to_numpy()
        span = round((t[-1] - t[0]) * 1e-3, 10)
        spec = dict(base, name=Path(p).stem, t_end=span, output_dt=OUTPUT_DT_MS * 1e-3,
                    torso=torso_spec(vals, point, cutoff_hz))
        built.append(build_scenario(model, spec, str(p)))
    return built


def run_nbdl(model, paths, base: dict | None = None, log=print, cutoff_hz: float = T1_FILTER_HZ):
    """Run every volunteer; returns [(stem, data, model head table, model_head, injury)]."""
    import jax

    from ..analysis.head import head_samples, head_table, injury_table
    from ..model.build import scale_model
    from ..simulate.ode import simulate_batch, stack

    base = dict(base or {})
    stems = [Path(p).stem for p in paths]
    if len(set(stems)) != len(stems):
        raise ValueError("the subjects' file names (stems) must be unique: each names its output folder")
    subjects = [read_subject(p) for p in paths]
    built = [(sc, opt, scale_model(model, scale)) for sc, opt, scale in run_specs(model, paths, subjects, base,
                                                                                  cutoff_hz)]
    groups = {}
    for k, (sc, opt, _) in enumerate(built):
        groups.setdefault((opt, jax.tree.map(lambda x: x.shape, sc)), []).append(k)
    out = [None] * len(built)
    for (opt, _), idx in groups.items():
        log(f"integrating {len(idx)} volunteer(s)...")
        traj = jax.device_get(simulate_batch(stack([built[k][2] for k in idx]), stack([built[k][0] for k in idx]),
                                             opt, model_batched=True))
        for j, k in enumerate(idx):
            if traj.result[j] != 0 or not np.all(np.isfinite(traj.q[j])):
                raise RuntimeError(f"run {stems[k]!r}: the solver failed (code {int(traj.result[j])}); nothing written")
            log(f"  {stems[k]}: {int(traj.num_steps[j])} steps; head kinematics...")
            s = head_samples(built[k][2], built[k][0], opt, traj.ts[j], traj.q[j], traj.u[j], traj.fiber[j])
            t_ms = subjects[k]["time_ms"].to_numpy()
            out[k] = (stems[k], subjects[k], nbdl_head_table(t_ms, s), head_table(traj.ts[j], s),
                      injury_table(traj.ts[j], s))
    return out


def scores_table(results):
    import pandas as pd

    rows = []
    for stem, data, head, _, _ in results:
        t = data["time_ms"].to_numpy()
        for ch in HEAD_CHANNELS:
            d, m = data[ch].to_numpy(), head[ch].to_numpy()
            dp, dt = _peak(t, d)
            mp, mt = _peak(t, m)
            rows.append({"subject": stem, "channel": ch, **score_channel(t, d, m), "data_peak": dp,
                         "data_peak_time_ms": dt, "model_peak": mp, "model_peak_time_ms": mt})
    return pd.DataFrame(rows)


def _cmd_validate(args) -> int:
    from ..core.errors import CommandError
    from ..core.files import write_bytes_atomic, write_csv_atomic
    from ..core.runtime import enable_x64
    from ..model.build import load_model
    from ..simulate.scenario import parse_scale

    enable_x64("float64")
    try:
        import objective_rating_metrics  # noqa: F401
    except ImportError:
        raise CommandError("validate needs the objective-rating-metrics package (pip install 'neckjax[validate]')") \
            from None
    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    base = read_calibration(args.calibration) if args.calibration else {}
    if args.scale:
        base["scale"] = {**base.get("scale", {}), **parse_scale(args.scale)}
    for p in args.subjects:  # every file checked before anything runs
        read_subject(p)
    model = load_model(args.params)
    try:
        results = run_nbdl(model, args.subjects, base, log=log, cutoff_hz=args.t1_filter_hz)
    except RuntimeError as e:
        raise CommandError(str(e)) from None
    scores = scores_table(results)
    png = figure([(r[0], r[1], r[2]) for r in results])
    out = Path(args.out)
    for stem, _, head, model_head, injury in results:
        write_csv_atomic(head, out / stem / "head.csv")
        write_csv_atomic(model_head, out / stem / "model_head.csv")
        write_csv_atomic(injury, out / stem / "injury.csv")
    write_csv_atomic(scores, out / "scores.csv", float_format="%.6g")
    write_bytes_atomic(png, out / "nbdl.png")
    print(scores.pivot(index="subject", columns="channel", values="overall").to_string(float_format="%.3f"))
    print(f"wrote {len(results)} subjects under {out}/<stem>/head.csv, {out / 'scores.csv'}, {out / 'nbdl.png'}")
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("validate", help="the model against measured volunteers (NBDL 15 g frontal sled tests)",
                       description="Run each volunteer driven by its own T1 channels and score the head channels "
                                   "against the data (ISO/TS 18571). Files in the format of "
                                   "data/nbdl-15g-frontal/subjects/ (README there).")
    s.add_argument("dataset", choices=("nbdl",), help="the data set (its file format and conventions)")
    s.add_argument("subjects", nargs="+", type=Path, help="SUBJECT.csv files")
    s.add_argument("--out", type=Path, required=True, help="output directory")
    s.add_argument("--calibration", type=Path, default=None,
                   help="a calibration folder: its scenario.json (model options, activation, scale, initial) "
                        "is applied to every run")
    s.add_argument("--scale", default=None, help="factors on the model (JSON or a file such as a fit's fitted.json)")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: the packaged one)")
    s.add_argument("--t1-filter-hz", type=float, default=T1_FILTER_HZ,
                   help=f"low-pass cutoff of the T1 drive channels (zero-phase 4th-order Butterworth; default "
                        f"{T1_FILTER_HZ:g} Hz, 0: none)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd_validate)
