"""The sweep's table: rows of a finished chunk, chunk files, the rebuilt results.csv."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .plan import Plan

SHARE_PHASES = ("acceleration", "deceleration")
SHARE_CONTRIBUTORS = ("active_muscle", "passive_muscle", "ligament", "gravity")
PEAK_COLUMNS = ("peak_angle_z_rad", "peak_angle_x_rad", "peak_omega_rad_s", "peak_alpha_rad_s2", "peak_acc_m_s2")


def rows_of_chunk(plan: Plan, indices, out, impulses: bool, ranges=None):
    """One dict per impact of a finished chunk (numpy). ``ranges``: (n_dof, 2) coordinate ranges
    (:func:`neckjax.params.tables.coordinate_ranges`); the ``warning`` column says which coordinates of an
    impact leave them ('' when none does)."""
    from ..analysis.metrics import analyse_run
    from ..params.tables import range_warning

    rows = []
    for j, i in enumerate(indices):
        p, r = plan.impact(int(i))
        br = plan.runs[r]
        row = {"impact": int(i), "scale_point": p, "subject": br.subject, "condition": br.condition}
        for k in plan.scale_keys:
            row[f"scale:{k}"] = plan.points[p].get(k, 1.0)
        status = int(out["result"][j])
        peaks = np.asarray(out["peaks"][j], dtype=np.float64)
        ok = status == 0 and bool(np.all(np.isfinite(peaks)))
        if status == 0 and not ok:
            status = 2  # non-finite state without a solver error code
        row["status"] = status
        row["solver_steps"] = int(out["num_steps"][j])
        for c, v in zip(PEAK_COLUMNS, peaks):
            row[c] = float(v) if ok else float("nan")
        if ranges is not None and "q_min" in out:
            q = np.stack([np.asarray(out["q_min"][j]), np.asarray(out["q_max"][j])])
            row["warning"] = range_warning(q, plan.base_model.topology.coordinate_names, ranges) if ok else ""
        if impulses and br.run is not None:
            shares = {(ph, c): float("nan") for ph in SHARE_PHASES for c in SHARE_CONTRIBUTORS}
            if ok:
                s = {k: np.asarray(v[j], dtype=np.float64) for k, v in out["samples"].items()}
                t = np.asarray(br.scenario.ts, dtype=np.float64)
                if np.all(np.isfinite(np.concatenate([np.ravel(v) for v in s.values()]))):
                    with np.errstate(all="ignore"):
                        res = analyse_run(t, s, br.run, plan.base_model.topology, onset=float(br.run.load_t[0]))
                    for subj, cond, ph, c, imp, norm in res["rows"]:
                        if (ph, c) in shares:
                            shares[(ph, c)] = float(norm)
            for (ph, c), v in shares.items():
                row[f"share_{ph}_{c}"] = v
        rows.append(row)
    return rows


# --- the driver -----------------------------------------------------------------------------------

def chunk_path(out: Path, k: int) -> Path:
    return out / "chunks" / f"chunk_{k:06d}.csv"


def done_chunks(out: Path, n_chunks: int, chunk: int, n_impacts: int) -> np.ndarray:
    import pandas as pd

    done = np.zeros(n_chunks, dtype=bool)
    for k in range(n_chunks):
        p = chunk_path(out, k)
        if p.is_file():
            try:
                df = pd.read_csv(p)
            except (pd.errors.ParserError, pd.errors.EmptyDataError):
                continue
            expect = list(range(k * chunk, min((k + 1) * chunk, n_impacts)))
            done[k] = list(df["impact"]) == expect
    return done


def steps_on_disk(plan: Plan, out: Path, n_chunks: int, done) -> dict:
    """(point, run) -> solver steps of the impacts of the finished chunks (lane order of a resumed sweep)."""
    import pandas as pd

    seen = {}
    for k in np.flatnonzero(done):
        df = pd.read_csv(chunk_path(out, int(k)), usecols=["impact", "solver_steps"])
        seen.update({plan.impact(int(i)): int(st) for i, st in zip(df["impact"], df["solver_steps"])})
    return seen


def rebuild_table(out: Path, n_chunks: int):
    import pandas as pd

    from ..core.files import write_csv_atomic

    parts = [pd.read_csv(chunk_path(out, k)) for k in range(n_chunks) if chunk_path(out, k).is_file()]
    table = pd.concat(parts, ignore_index=True).sort_values("impact", kind="stable")
    write_csv_atomic(table, out / "results.csv")
    return table

