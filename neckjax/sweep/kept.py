"""Kept plans and remembered solver steps, stored beside JAX's compilation cache."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from .plan import Plan, make_plan


def _kept_dir():
    """``<compilation cache>/sweeps``, or None (cache off, or several processes: nothing is kept)."""
    import jax

    from ..core.executables import executable_dir

    d = executable_dir()
    return d.parent / "sweeps" if d is not None and jax.process_count() == 1 else None


def plan_key(base, spec: dict) -> str | None:
    """The name under which the plan of a cohort ``spec`` is kept: a hash of the spec, of the base
    model's arrays and structure, of every file of the cohort directory, of neckjax's sources and
    of the versions of the libraries that build the runs. None for scenario specs (their plans
    are quick to build) and for a cohort that is not a directory (make_plan reports it)."""
    from importlib import metadata

    import jax

    from ..core.executables import source_fingerprint
    from ..params.cohort_io import default_cohort_dir

    cdir = spec.get("cohort")
    if "scenarios" in spec or not (cdir in (None, "default") or isinstance(cdir, str)):
        return None
    root = default_cohort_dir() if cdir in (None, "default") else Path(cdir)
    if not root.is_dir():
        return None
    h = hashlib.sha256()
    leaves, treedef = jax.tree.flatten(base)
    versions = ";".join(f"{p}={metadata.version(p)}" for p in ("numpy", "scipy", "pandas"))
    for part in (json.dumps(spec, sort_keys=True), str(treedef), source_fingerprint(), versions,
                 str(jax.config.jax_enable_x64)):
        h.update(part.encode())
        h.update(b"\0")
    for x in leaves:
        a = np.asarray(x)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def kept_plan(base, spec: dict, where: str = "sweep spec", log=print) -> tuple[Plan, bool]:
    """:func:`make_plan`, or the plan an earlier call with the same inputs built (:func:`plan_key`),
    kept in ``<compilation cache>/sweeps/``; returns ``(plan, loaded)``. Building the runs of a
    cohort (subject models, activation programs, loads) takes a second or more and needs scipy;
    a kept plan loads in a few hundredths. An unreadable entry is built again."""
    import pickle

    d = _kept_dir()
    key = plan_key(base, spec) if d is not None else None
    path = d / f"plan-{key}.pkl" if key is not None else None
    if path is not None and path.is_file():
        try:
            plan = pickle.loads(path.read_bytes())
            plan.base_model = base
            log(f"sweep: {len(plan.points)} scale point(s) x {len(plan.runs)} base run(s) = {plan.n_impacts} "
                f"impacts ({plan.options.muscles} muscles; runs as built by an earlier call)")
            return plan, True
        except Exception:  # noqa: BLE001  (unreadable or stale entry: built again)
            pass
    plan = make_plan(base, spec, where, log)
    if path is not None:
        import dataclasses

        from ..core.files import write_bytes_atomic

        try:
            write_bytes_atomic(pickle.dumps(dataclasses.replace(plan, base_model=None)), path)
        except Exception:  # noqa: BLE001  (not picklable here, or no room: the sweep still runs)
            pass
    return plan, False


def _steps_file(h: str) -> Path | None:
    d = _kept_dir()
    return d / f"steps-{h}.json" if d is not None else None


def remembered_steps(h: str) -> dict:
    """(point, run) -> solver steps of the impacts of an earlier call of the spec with hash ``h``
    (only a cost prediction for the queue order; never a result)."""
    f = _steps_file(h)
    try:
        return {(int(p), int(r)): int(st) for p, r, st in json.loads(f.read_text())} if f is not None else {}
    except (OSError, ValueError, TypeError):
        return {}


def remember_steps(h: str, seen: dict) -> None:
    f = _steps_file(h)
    if f is None or not seen:
        return
    try:
        from ..core.files import write_text_atomic

        f.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(json.dumps([[p, r, st] for (p, r), st in sorted(seen.items())]), f)
    except OSError:
        pass

