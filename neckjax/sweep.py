"""Parameter sweeps: scale factors x subjects x conditions, sharded over devices, streamed, resumable.

``python -m neckjax sweep SPEC.json --out DIR`` runs every combination of

- a **scale point**: multiplicative factors keyed as in scenarios and the fitter
  (``<parameter>`` or ``<parameter>:<group>``, :data:`neckjax.model.SCALE_PARAMETERS`), given as a
  grid (every combination of per-key values) or a list of dicts;
- a **base run**: either a cohort's subject-specific runs (the study's subject models, activation
  sets and loads, :func:`neckjax.study.build_runs`) filtered by subject and condition, or a list
  of scenario objects (the ``simulate`` format) on the base model,

in chunks of a fixed size. Each chunk is one compiled call whose batch axis is sharded over every
device (``jax.shard_map`` over a one-axis mesh: all local devices, and with ``jax.distributed`` all
devices of all processes). Each finished chunk is written at once as its own file
(``DIR/chunks/chunk_<k>.csv``, atomically) and ``DIR/results.csv`` is rebuilt from them, so an
interrupted sweep resumes at the first missing chunk and loses only the chunk in flight; the
chunks are fixed by the spec (recorded in ``DIR/sweep.json``), so a resumed table equals an
uninterrupted one.

Per impact the table holds small outputs only: the scale factors, solver status and steps, peak
head angles (sagittal, about z; coronal, about x), peak angular velocity, angular acceleration
and mass-centre linear acceleration of the skull, and for cohort runs the normalised angular
impulse shares of the study's analysis (:func:`neckjax.analysis.analyse_run`) in the
acceleration and deceleration phases.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SPEC_KEYS = {"scale", "cohort", "subjects", "conditions", "scenarios", "t_end", "output_dt", "muscles",
             "strength_reference", "solver", "chunk", "lanes", "precision", "impulses", "planar"}
SHARE_PHASES = ("acceleration", "deceleration")
SHARE_CONTRIBUTORS = ("active_muscle", "passive_muscle", "ligament", "gravity")
PEAK_COLUMNS = ("peak_angle_z_rad", "peak_angle_x_rad", "peak_omega_rad_s", "peak_alpha_rad_s2", "peak_acc_m_s2")
MAX_AUTO_CHUNK = 64
AUTO_LANES = {"cpu": 8, "gpu": 128, "cuda": 128, "rocm": 128, "tpu": 128}  # impacts per vmapped group
MEMORY_FRACTION = 0.5  # of the memory available (host: MemAvailable; GPU: the device's limit)


# --- the spec -------------------------------------------------------------------------------------

def read_spec(path) -> dict:
    """Read and check a sweep spec (JSON object); ValueError naming the file on bad input."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        spec = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    check_spec(spec, str(path))
    return spec


def check_spec(spec: dict, where: str = "sweep spec") -> None:
    if not isinstance(spec, dict):
        raise ValueError(f"{where}: a sweep spec is a JSON object")
    unknown = set(spec) - SPEC_KEYS
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {sorted(unknown)}; fields: {sorted(SPEC_KEYS)}")
    if ("scenarios" in spec) == ("cohort" in spec):
        raise ValueError(f"{where}: give either \"cohort\" (with optional subjects, conditions) or \"scenarios\"")
    if "scenarios" in spec:
        for k in ("subjects", "conditions", "strength_reference", "muscles", "t_end", "output_dt", "planar"):
            if k in spec:
                raise ValueError(f"{where}: {k!r} belongs to cohort sweeps; scenarios carry their own")
        sc = spec["scenarios"]
        if not isinstance(sc, list) or not sc or not all(isinstance(s, dict) for s in sc):
            raise ValueError(f"{where}: scenarios must be a non-empty list of scenario objects")
    prec = spec.get("precision", "float64")
    if prec not in ("float64", "float32"):
        raise ValueError(f"{where}: precision must be \"float64\" or \"float32\", got {prec!r}")
    chunk = spec.get("chunk", "auto")
    if chunk != "auto" and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise ValueError(f"{where}: chunk must be a positive integer or \"auto\", got {chunk!r}")
    lanes = spec.get("lanes", "auto")
    if lanes != "auto" and (isinstance(lanes, bool) or not isinstance(lanes, int) or lanes < 1):
        raise ValueError(f"{where}: lanes must be a positive integer or \"auto\", got {lanes!r}")
    if not isinstance(spec.get("impulses", True), bool):
        raise ValueError(f"{where}: impulses must be true or false")
    if not isinstance(spec.get("planar", True), bool):
        raise ValueError(f"{where}: planar must be true or false")


def _str_list(value, where: str) -> list[str]:
    """A JSON list of strings (a string where a list is expected is an error, not its characters)."""
    from pydantic import TypeAdapter, ValidationError

    try:
        return TypeAdapter(list[str]).validate_python(value, strict=True)
    except ValidationError:
        raise ValueError(f"{where} must be a list of strings, got {value!r}") from None


def scale_points(spec_scale, where: str = "sweep spec") -> list[dict]:
    """The scale points of ``spec["scale"]``: ``{"grid": {key: [values]}}`` (every combination, the
    last key varying fastest), ``{"list": [{key: factor}, ...]}``, or absent (one point, no scaling)."""
    if spec_scale is None:
        return [{}]
    if not isinstance(spec_scale, dict) or len(spec_scale) != 1 or next(iter(spec_scale)) not in ("grid", "list"):
        raise ValueError(f"{where}: scale must be {{\"grid\": {{key: [values]}}}} or {{\"list\": [{{key: factor}}]}}")
    kind, body = next(iter(spec_scale.items()))
    if kind == "grid":
        if not isinstance(body, dict) or not body:
            raise ValueError(f"{where}: scale.grid must be a non-empty object {{key: [values]}}")
        for k, v in body.items():
            if not isinstance(v, list) or not v:
                raise ValueError(f"{where}: scale.grid.{k} must be a non-empty list of factors")
        keys = list(body)
        points = [dict(zip(keys, combo)) for combo in itertools.product(*(body[k] for k in keys))]
    else:
        if not isinstance(body, list) or not body or not all(isinstance(p, dict) for p in body):
            raise ValueError(f"{where}: scale.list must be a non-empty list of objects {{key: factor}}")
        points = [dict(p) for p in body]
    for i, p in enumerate(points):
        for k, v in p.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{where}: scale factor {k!r} of point {i} must be a positive number, got {v!r}")
        points[i] = {k: float(v) for k, v in p.items()}
    return points


def spec_hash(spec: dict) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


# --- the plan: base runs x scale points ----------------------------------------------------------

@dataclass
class BaseRun:
    """One base run (subject x condition, or one scenario): its model, scenario and study run."""

    subject: str
    condition: str
    model: object  # neckjax.model.Model (before the sweep's scale factors)
    scenario: object  # neckjax.simulate.Scenario
    run: object = None  # neckjax.study.Run for cohort runs (impulse analysis), else None


@dataclass
class Plan:
    base_model: object
    options: object  # neckjax.simulate.Options
    runs: list  # BaseRun
    points: list  # scale dicts
    scale_keys: tuple
    meta: dict = field(default_factory=dict)

    @property
    def n_impacts(self) -> int:
        return len(self.runs) * len(self.points)

    def impact(self, i: int) -> tuple[int, int]:
        """(scale point index, base run index) of impact ``i`` (scale point varies slowest)."""
        return divmod(i, len(self.runs))


def _retime(scenario, t_end: float, dt: float):
    import equinox as eqx
    import jax.numpy as jnp

    n = int(round(t_end / dt))
    if n < 1 or abs(n * dt - t_end) > 1e-9 * t_end:
        raise ValueError(f"t_end ({t_end}) must be a positive whole multiple of output_dt ({dt})")
    ts = jnp.asarray(np.linspace(0.0, t_end, n + 1), dtype=scenario.ts.dtype)
    if scenario.ts.ndim == 2:
        ts = jnp.broadcast_to(ts, (scenario.ts.shape[0], ts.size))
    return eqx.tree_at(lambda s: s.ts, scenario, ts)


def _pad_loads(scenarios):
    """Pad every scenario's load to the longest by repeating its last sample (as the study does)."""
    import equinox as eqx
    import jax.numpy as jnp

    n = max(s.load_t.shape[0] for s in scenarios)
    out = []
    for s in scenarios:
        k = n - s.load_t.shape[0]
        if k:
            s = eqx.tree_at(lambda x: (x.load_t, x.load_force), s,
                            (jnp.concatenate([s.load_t, jnp.repeat(s.load_t[-1:], k)]),
                             jnp.concatenate([s.load_force, jnp.repeat(s.load_force[-1:], k, axis=0)])))
        out.append(s)
    return out


def make_plan(base, spec: dict, where: str = "sweep spec", log=print) -> Plan:
    """Validate ``spec`` against the model and build every base run (no simulation)."""
    import jax

    from .io import solver_options
    from .model import scale_mask, scale_model
    from .simulate import Options

    check_spec(spec, where)
    points = scale_points(spec.get("scale"), where)
    keys = tuple(dict.fromkeys(k for p in points for k in p))
    for k in keys:
        scale_mask(base, k)  # ValueError on an unknown key
    solver = spec.get("solver", {})
    if "scenarios" in spec:
        from .io import build_scenario

        from .io import scenario_names

        runs, opts = [], None
        names = scenario_names(spec["scenarios"], f"{where}: scenarios", prefix="scenario")
        for i, s in enumerate(spec["scenarios"]):
            sc, opt, scale0 = build_scenario(base, s, f"{where}: scenarios[{i}]")
            if opts is not None and opt != opts:
                raise ValueError(f"{where}: scenarios[{i}] has other model or solver options than scenarios[0]; "
                                 "a sweep runs one set of options")
            if opts is not None and (sc.ts.shape != runs[0].scenario.ts.shape
                                     or not np.array_equal(np.asarray(sc.ts), np.asarray(runs[0].scenario.ts))):
                raise ValueError(f"{where}: scenarios[{i}] has other output times (t_end, output_dt) than "
                                 "scenarios[0]")
            opts = opt
            name = names[i]
            runs.append(BaseRun(subject="", condition=name, model=scale_model(base, scale0), scenario=sc))
        for r, sc in zip(runs, _pad_loads([r.scenario for r in runs])):
            r.scenario = sc
        meta = {"source": "scenarios"}
    else:
        from . import study as S
        from .cohort_io import default_cohort_dir, read_cohort

        cdir = spec["cohort"]
        if cdir not in (None, "default") and not isinstance(cdir, str):
            raise ValueError(f"{where}: cohort must be \"default\" or a directory")
        cohort = read_cohort(default_cohort_dir() if cdir in (None, "default") else cdir)
        subjects = _str_list(spec.get("subjects", list(cohort.subjects["subject"])), f"{where}: subjects")
        conditions = _str_list(spec.get("conditions", list(S.MILD_CONDITIONS + S.FOOTBALL_CONDITIONS)),
                               f"{where}: conditions")
        all_conds = S.MILD_CONDITIONS + S.FOOTBALL_CONDITIONS
        for c in conditions:
            if c not in all_conds:
                raise ValueError(f"{where}: unknown condition {c!r}; conditions: {', '.join(all_conds)}")
        missing = [s for s in subjects if s not in set(cohort.subjects["subject"])]
        if missing:
            raise ValueError(f"{where}: subject(s) {missing} are not in the cohort")
        if not subjects or not conditions:
            raise ValueError(f"{where}: subjects and conditions must not be empty")
        muscles = spec.get("muscles", "rigid")
        if muscles not in ("rigid", "compliant", "none"):
            raise ValueError(f"{where}: muscles must be \"rigid\", \"compliant\" or \"none\"")
        t_end = spec.get("t_end", S.PRELOAD_S + S.DURATION_S)
        dt = spec.get("output_dt", 0.001)
        for name, v in (("t_end", t_end), ("output_dt", dt)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ValueError(f"{where}: {name} must be a positive number, got {v!r}")
        from .io import check_memory, run_bytes

        n_out = int(round(float(t_end) / float(dt))) + 1
        check_memory(run_bytes(base.topology, muscles, n_out, 1, 8),
                     f"{where}: {n_out} output samples (t_end {float(t_end):g} s / output_dt {float(dt):g} s)")
        sub = cohort.subjects[cohort.subjects["subject"].isin(subjects)]
        from .cohort_io import Cohort

        cohort_sub = Cohort(subjects=sub.reset_index(drop=True), forces=cohort.forces, kinematics=cohort.kinematics,
                            metadata=cohort.metadata, path=cohort.path) if len(sub) != len(cohort.subjects) else cohort
        study_runs, models, _ = S.build_runs(base, cohort_sub, spec.get("strength_reference", "paper"),
                                             log=lambda *a: None, planar=spec.get("planar", True))
        keep = [k for k, r in enumerate(study_runs) if r.condition in conditions]
        order = sorted(keep, key=lambda k: (subjects.index(study_runs[k].subject),
                                            conditions.index(study_runs[k].condition)))
        scs = S.scenarios(base, [study_runs[k] for k in order])
        scs = _retime(scs, float(t_end), float(dt))
        runs = [BaseRun(subject=study_runs[k].subject, condition=study_runs[k].condition, model=models[k],
                        scenario=jax.tree.map(lambda x, j=j: x[j], scs), run=study_runs[k])
                for j, k in enumerate(order)]
        opts = Options(muscles=muscles, **solver_options(solver, where))
        meta = {"source": "cohort", "cohort": cohort.metadata.get("name"),
                "synthetic": bool(cohort.metadata.get("synthetic", False)), "t_end": float(t_end)}
    if solver and "scenarios" in spec:
        import dataclasses

        opts = dataclasses.replace(opts, **solver_options(solver, where))
    log(f"sweep: {len(points)} scale point(s) x {len(runs)} base run(s) = {len(points) * len(runs)} impacts "
        f"({opts.muscles} muscles)")
    return Plan(base_model=base, options=opts, runs=runs, points=points, scale_keys=keys, meta=meta)


# --- what a repeated call keeps: the built runs and the solver steps they took ---------------------

def _kept_dir():
    """``<compilation cache>/sweeps``, or None (cache off, or several processes: nothing is kept)."""
    import jax

    from .executables import executable_dir

    d = executable_dir()
    return d.parent / "sweeps" if d is not None and jax.process_count() == 1 else None


def plan_key(base, spec: dict) -> str | None:
    """The name under which the plan of a cohort ``spec`` is kept: a hash of the spec, of the base
    model's arrays and structure, of every file of the cohort directory, of neckjax's sources and
    of the versions of the libraries that build the runs. None for scenario specs (their plans
    are quick to build) and for a cohort that is not a directory (make_plan reports it)."""
    import jax
    from importlib import metadata

    from .cohort_io import default_cohort_dir
    from .executables import source_fingerprint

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

        from .io import write_bytes_atomic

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
        from .io import write_text_atomic

        f.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(json.dumps([[p, r, st] for (p, r), st in sorted(seen.items())]), f)
    except OSError:
        pass


# --- precision ------------------------------------------------------------------------------------

def cast(tree, dtype):
    """Cast every floating array leaf of a pytree (model, scenario) to ``dtype``."""
    import jax
    import jax.numpy as jnp

    def f(x):
        if isinstance(x, (jax.Array, np.ndarray)) and jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype=dtype)
        return x

    return jax.tree.map(f, tree)


def chunk_inputs(plan: Plan, indices, dtype):
    """Stacked (models, scenarios) of the impacts ``indices`` in ``dtype`` (host arrays)."""
    import jax

    from .model import scale_model
    from .simulate import stack

    models, scs = [], []
    cache = {}
    for i in indices:
        p, r = plan.impact(int(i))
        key = (p, r)
        if key not in cache:
            cache[key] = scale_model(plan.runs[r].model, plan.points[p])
        models.append(cache[key])
        scs.append(plan.runs[r].scenario)
    m, s = stack(models), stack(scs)
    return jax.device_get(cast(m, dtype)), jax.device_get(cast(s, dtype))


# --- the per-impact kernel -------------------------------------------------------------------------

# what analyse_run (default moment arms) reads of the analysis samples; the rest stays on the device
IMPULSE_SAMPLE_KEYS = ("theta", "omega", "alpha", "acc", "H_chain", "M_external", "M_gravity", "ma_muscle_rigid",
                       "ma_ligament_rigid", "muscle_active", "muscle_passive", "ligament_force")


def summarise_one(model, scenario, traj, options, impulses: bool):
    """Outputs of one impact (jax): status, steps, peaks, and the samples the impulses need."""
    import jax
    import jax.numpy as jnp

    from .analysis import _sample

    smp = jax.vmap(_sample, in_axes=(None, None, None, 0, 0, 0, 0))(model, scenario, options, traj.ts, traj.q,
                                                                     traj.u, traj.fiber)
    th = jnp.unwrap(smp["theta"], axis=0)
    d = jnp.abs(th - th[:1])
    peaks = jnp.stack([jnp.max(d[:, 2]), jnp.max(d[:, 0]),
                       jnp.max(jnp.linalg.norm(smp["omega"], axis=-1)),
                       jnp.max(jnp.linalg.norm(smp["alpha"], axis=-1)),
                       jnp.max(jnp.linalg.norm(smp["acc"], axis=-1))])
    # the coordinates' extremes, checked against the model's ranges on the host (rows_of_chunk)
    out = {"peaks": peaks, "result": traj.result, "num_steps": traj.num_steps,
           "q_min": jnp.min(traj.q, axis=0), "q_max": jnp.max(traj.q, axis=0)}
    if impulses:
        out["samples"] = {k: smp[k] for k in IMPULSE_SAMPLE_KEYS}
    return out


def summarise(model, scenario, traj, options, impulses: bool):
    """:func:`summarise_one` over a batch (leading axis of every argument)."""
    import jax

    return jax.vmap(lambda m, s, t: summarise_one(m, s, t, options, impulses))(model, scenario, traj)


TRAJECTORY_FIELDS = ("ts", "q", "u", "fiber", "result", "num_steps")


def make_kernel(options, mesh, impulses: bool, ts, lanes: int, trajectories: bool = False):
    """jit(shard_map(integrate + summarise)) over the mesh's ``batch`` axis (``trajectories``: the
    solutions themselves, as a dict of :data:`TRAJECTORY_FIELDS`, instead of the summaries).

    The kernel takes ``(models, scenarios, counts)``: each device integrates the first
    ``counts[d]`` impacts of its shard (the rest are padding, never integrated) as one queue on
    ``lanes`` vmapped lanes (:func:`neckjax.refill.integrate_queue`: a lane that finishes an
    impact takes the next). The vectorised code depends on the lane width (XLA reduces in a
    different order at another batch size, and this stability-limited solve turns last-bit
    differences into other step decisions), so a fixed width is what makes an impact's result
    independent of the chunk size, its place in the queue, the number of devices and of processes.
    The output times ``ts`` (shared by every impact of a sweep) are a compile-time constant.
    """
    import jax
    import jax.numpy as jnp
    from jax.sharding import PartitionSpec as P

    from .simulate import Trajectory

    ts = np.asarray(ts)

    def local(models, scenarios, counts):
        from .refill import integrate_queue  # (and diffrax) when traced, not for a stored program

        ys, ts_saved, result, num_steps = integrate_queue(models, scenarios, options, lanes, ts, n_run=counts[0])
        traj = Trajectory(ts=ts_saved, q=ys.q, u=ys.u, fiber=ys.fiber, result=result, num_steps=num_steps)
        if trajectories:  # (empty fields, e.g. rigid tendons' fiber states, are left out)
            return {f: getattr(traj, f) for f in TRAJECTORY_FIELDS if getattr(traj, f).size}
        # summarised in batches of the lane width, the last one filled up with copies of the first
        # impact: lax.map would do a remainder in a batch of another width, which rounds differently
        # (an impact's peaks then depended on its place in the chunk; found 2026-12-17)
        n_slot = jax.tree.leaves(scenarios)[0].shape[0]
        fill = -n_slot % lanes
        grow = lambda x: jnp.concatenate([x, jnp.repeat(x[:1], fill, axis=0)])  # noqa: E731
        out = jax.lax.map(lambda a: summarise_one(*a, options, impulses),
                          jax.tree.map(grow, (models, scenarios, traj)), batch_size=lanes)
        return jax.tree.map(lambda x: x[:n_slot], out)

    return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(P("batch"), P("batch"), P("batch")),
                                 out_specs=P("batch"), check_vma=False))  # no collectives inside


def device_mesh(devices=None):
    """A one-axis mesh ``batch`` over ``devices`` (default: every device of every process)."""
    import jax

    devices = list(devices or jax.devices())
    return jax.make_mesh((len(devices),), ("batch",), devices=devices)


def _to_global(tree, mesh):
    """Host arrays (the whole batch, identical in every process) -> arrays sharded over the mesh."""
    import jax
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    sharding = NamedSharding(mesh, P("batch"))
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx]), tree)


def _to_host(tree):
    import jax

    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def memory_budget_bytes() -> tuple[int, str]:
    """(bytes usable by one chunk per device, where the number comes from)."""
    import jax

    d = jax.local_devices()[0]
    stats = None
    try:
        stats = d.memory_stats()
    except Exception:  # noqa: BLE001  (backends without memory statistics)
        stats = None
    if stats and stats.get("bytes_limit"):
        return int(MEMORY_FRACTION * stats["bytes_limit"]), f"{d.platform} bytes_limit"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
                return int(MEMORY_FRACTION * avail / len(jax.local_devices())), "host MemAvailable"
    except OSError:
        pass
    return 2 ** 31, "assumed 2 GiB"


_COMPILED: dict = {}  # compiled kernels of this process, by everything that shapes them


def compile_chunk(plan: Plan, chunk: int, dtype, mesh, impulses: bool, lanes: int, prefetch=None):
    """Lower and compile the kernel for a chunk size (or take the program ``prefetch`` loaded,
    :class:`neckjax.executables.Prefetch`); returns (compiled, bytes per impact or None)."""
    import jax

    idx = [i % plan.n_impacts for i in range(chunk)]
    m, s = chunk_inputs(plan, idx, dtype)
    ts = np.asarray(plan.runs[0].scenario.ts)
    key = (plan.options, tuple(d.id for d in mesh.devices.flat), impulses, ts.tobytes(), ts.dtype.str, chunk, lanes,
           np.dtype(dtype).str, jax.tree.structure((m, s)), tuple(x.shape for x in jax.tree.leaves((m, s))))
    if key not in _COMPILED:
        from .executables import compile_cached

        kernel = make_kernel(plan.options, mesh, impulses, ts, lanes)
        disk_key = f"sweep queue kernel|{plan.options!r}|{impulses}|{ts.tobytes().hex()}|{ts.dtype.str}|{lanes}"
        counts = np.full(mesh.devices.size, chunk // mesh.devices.size, dtype=np.int32)
        _COMPILED[key] = compile_cached(kernel, (_to_global(m, mesh), _to_global(s, mesh), _to_global(counts, mesh)),
                                        disk_key, list(mesh.devices.flat), prefetch=prefetch)
    compiled = _COMPILED[key]
    per = None
    try:
        ma = compiled.memory_analysis()
        if ma is not None:
            total = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
            per = total / max(1, chunk // mesh.devices.size)  # per device
    except Exception:  # noqa: BLE001  (memory analysis is not offered everywhere)
        per = None
    return compiled, per


# --- which impact runs in which lane ---------------------------------------------------------------

def predicted_steps(plan: Plan, indices, seen: dict, prior: dict | None = None) -> list:
    """Solver steps expected of each impact: those of its base run at the nearest scale point
    already computed (``seen``: (point, run) -> steps), else ``prior[condition]``, else None."""
    by_run: dict = {}
    for (p, r), steps in seen.items():
        by_run.setdefault(r, []).append((p, steps))
    out = []
    for i in indices:
        p, r = plan.impact(int(i))
        near = min(by_run.get(r, []), key=lambda ps: (abs(ps[0] - p), ps[0]), default=None)
        guess = (prior or {}).get(plan.runs[r].condition) if near is None else near[1]
        out.append(None if guess is None else float(guess))
    return out


def queue_order(costs, keys, n_dev: int, slots: int, lanes: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``(order, counts)``: the chunk slot of every impact (``order[pos]`` = index into ``costs``)
    and the number of impacts each device integrates.

    Each device holds ``slots`` positions and integrates its impacts as one queue on ``lanes``
    lanes (:func:`neckjax.refill.integrate_queue`: the first ``lanes`` impacts start at once, a
    lane that finishes takes the next, lanes finishing together in lane order), so a device takes
    as long as its busiest lane. With ``costs`` (predicted solver steps, None where unknown), the
    impacts are shared out dearest first, each to the device with the least work and room, then
    swapped between the busiest and the idlest device while that evens their work out; each
    device queues its impacts dearest first, then exchanges two places of its queue while that
    lets its lanes finish sooner (:func:`_lane_finish`: the busiest lane first, then the next).
    Without any costs, ``keys`` (e.g. the condition) gather like impacts together and the devices
    take turns. Positions beyond ``len(costs)`` impacts are padding: they come last on their
    device and are not integrated (``counts``). The order does not change any impact's result,
    only the lane width shapes the vectorised code (tested).
    """
    n = len(keys)
    if n > n_dev * slots:
        raise ValueError(f"{n} impacts do not fit {n_dev} devices x {slots} slots")
    known = [c for c in costs if c is not None]
    if known:
        fill = float(np.mean(known))
        c = np.array([fill if x is None else x for x in costs], dtype=float)
        queues = [_order_queue(sorted(q, key=lambda j: (-c[j], j)), c, lanes) for q in _split_devices(c, n_dev, slots)]
    else:
        load, queues = [0] * n_dev, [[] for _ in range(n_dev)]
        for j in sorted(range(n), key=lambda j: (keys[j], j)):
            d = min((d for d in range(n_dev) if len(queues[d]) < slots), key=lambda d: (load[d], d))
            queues[d].append(j)
            load[d] += 1
    counts = np.array([len(q) for q in queues], dtype=np.int32)
    pad = iter(range(n, n_dev * slots))
    order = [j for q in queues for j in q + [next(pad) for _ in range(slots - len(q))]]
    return np.array(order, dtype=np.int64), counts


def _split_devices(c: np.ndarray, n_dev: int, slots: int) -> list:
    """Impacts of costs ``c`` shared out over ``n_dev`` devices of ``slots`` places each: dearest
    first to the device with the least work and room, then one-for-one swaps (or moves into a free
    place) between the busiest and the idlest device while they even the two out."""
    work, devs = np.zeros(n_dev), [[] for _ in range(n_dev)]
    for j in sorted(range(len(c)), key=lambda j: (-c[j], j)):
        d = min((d for d in range(n_dev) if len(devs[d]) < slots), key=lambda d: (work[d], d))
        devs[d].append(j)
        work[d] += c[j]
    for _ in range(4 * len(c) if len(c) <= 256 else 0):  # quadratic per swap: small chunks only
        hi, lo = int(np.argmax(work)), int(np.argmin(work))
        gap, best = work[hi] - work[lo], None
        for x in devs[hi]:
            for y in devs[lo] + ([None] if len(devs[lo]) < slots else []):
                delta = c[x] - (0.0 if y is None else c[y])
                if 0 < delta < gap and (best is None or abs(gap - 2 * delta) < best[0]):
                    best = (abs(gap - 2 * delta), x, y)
        if best is None:
            break
        _, x, y = best
        devs[hi].remove(x)
        devs[lo].append(x)
        work[hi] += (0.0 if y is None else c[y]) - c[x]
        work[lo] += c[x] - (0.0 if y is None else c[y])
        if y is not None:
            devs[lo].remove(y)
            devs[hi].append(y)
    return devs


def _lane_finish(queue, c: np.ndarray, lanes: int) -> tuple:
    """When each lane finishes ``queue`` (costs ``c``), latest first: the first ``lanes`` impacts
    start at once, a lane that finishes takes the next, lanes finishing together in lane order."""
    import heapq

    free = [(0.0, k) for k in range(lanes)]
    for j in queue:
        t, k = heapq.heappop(free)
        heapq.heappush(free, (t + c[j], k))
    return tuple(sorted((t for t, _ in free), reverse=True))


def _order_queue(queue: list, c: np.ndarray, lanes: int, passes: int = 10) -> list:
    """``queue`` with two places exchanged at a time while that makes its lanes finish sooner
    (the later finishes compared first, :func:`_lane_finish`); queues longer than 64 stay as
    they are (the search is cubic in the length)."""
    q, n = list(queue), len(queue)
    if n > 64 or n <= lanes:
        return q
    best = _lane_finish(q, c, lanes)
    for _ in range(passes):
        better = False
        for i in range(n):
            for j in range(i + 1, n):
                if c[q[i]] == c[q[j]]:
                    continue
                q[i], q[j] = q[j], q[i]
                f = _lane_finish(q, c, lanes)
                if f < best:
                    best, better = f, True
                else:
                    q[i], q[j] = q[j], q[i]
        if not better:
            break
    return q


def pack_queues(items: list, costs: list, keys: list, chunk: int, n_dev: int, lanes: int = 1):
    """``(padded, order, counts)``: ``items`` filled up to ``chunk`` with copies of the last one
    (padding, not integrated), and the slot order and per-device counts of :func:`queue_order`,
    so that slot ``pos`` holds ``padded[order[pos]]``."""
    order, counts = queue_order(list(costs), list(keys), n_dev, chunk // n_dev, lanes)
    return list(items) + [items[-1]] * (chunk - len(items)), order, counts


def integrate_lanes(models, scenarios, options, keys, costs=None, lanes: int | None = None, devices=None):
    """Integrate stacked runs (models and scenarios along a leading axis, one output grid) as
    one queue per device on ``lanes`` lanes, shared out by ``costs`` / ``keys``
    (:func:`queue_order`) over ``devices`` (default: the local devices); the trajectories (numpy,
    a dict of :data:`TRAJECTORY_FIELDS`) come back in the input order. As in a sweep, a run's
    result depends on the lane width only, not on the other runs, their order or the number of
    devices."""
    import jax

    from .executables import compile_cached

    devices = list(devices or jax.local_devices())
    mesh = device_mesh(devices)
    n = len(keys)
    lanes = lanes or AUTO_LANES.get(devices[0].platform, AUTO_LANES["cpu"])
    chunk = -(-n // len(devices)) * len(devices)
    padded, order, counts = pack_queues(list(range(n)), list(costs) if costs is not None else [None] * n,
                                        list(keys), chunk, len(devices), lanes)
    rows = np.asarray([padded[j] for j in order])
    take = lambda x: np.asarray(x)[rows]  # noqa: E731
    args = (_to_global(jax.tree.map(take, models), mesh), _to_global(jax.tree.map(take, scenarios), mesh),
            _to_global(counts, mesh))
    ts = np.asarray(scenarios.ts[0])
    kernel = make_kernel(options, mesh, False, ts, lanes, trajectories=True)
    program = compile_cached(kernel, args, f"trajectory queue kernel|{options!r}|{ts.tobytes().hex()}|{lanes}",
                             devices)
    out = jax.device_get(program(*args))
    back = np.argsort(order)
    out = {k: np.asarray(v)[back][:n] for k, v in out.items()}
    if "fiber" not in out:
        out["fiber"] = np.zeros(out["q"].shape[:2] + (0,), dtype=out["q"].dtype)
    return out


# --- host-side rows -----------------------------------------------------------------------------

def rows_of_chunk(plan: Plan, indices, out, impulses: bool, ranges=None):
    """One dict per impact of a finished chunk (numpy). ``ranges``: (n_dof, 2) coordinate ranges
    (:func:`neckjax.io.coordinate_ranges`); the ``warning`` column says which coordinates of an
    impact leave them ('' when none does)."""
    from .analysis import analyse_run
    from .io import range_warning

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

def _chunk_path(out: Path, k: int) -> Path:
    return out / "chunks" / f"chunk_{k:06d}.csv"


def _done_chunks(out: Path, n_chunks: int, chunk: int, n_impacts: int) -> np.ndarray:
    import pandas as pd

    done = np.zeros(n_chunks, dtype=bool)
    for k in range(n_chunks):
        p = _chunk_path(out, k)
        if p.is_file():
            try:
                df = pd.read_csv(p)
            except (pd.errors.ParserError, pd.errors.EmptyDataError):
                continue
            expect = list(range(k * chunk, min((k + 1) * chunk, n_impacts)))
            done[k] = list(df["impact"]) == expect
    return done


def _steps_on_disk(plan: Plan, out: Path, n_chunks: int, done) -> dict:
    """(point, run) -> solver steps of the impacts of the finished chunks (lane order of a resumed sweep)."""
    import pandas as pd

    seen = {}
    for k in np.flatnonzero(done):
        df = pd.read_csv(_chunk_path(out, int(k)), usecols=["impact", "solver_steps"])
        seen.update({plan.impact(int(i)): int(st) for i, st in zip(df["impact"], df["solver_steps"])})
    return seen


def _rebuild_table(out: Path, n_chunks: int):
    import pandas as pd

    from .io import write_csv_atomic

    parts = [pd.read_csv(_chunk_path(out, k)) for k in range(n_chunks) if _chunk_path(out, k).is_file()]
    table = pd.concat(parts, ignore_index=True).sort_values("impact", kind="stable")
    write_csv_atomic(table, out / "results.csv")
    return table


def _fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def start_prefetch(spec: dict, devices):
    """Start loading, in the background, the program ``spec`` led to last time on ``devices``
    (:class:`neckjax.executables.Prefetch`); the command line does it before it loads the model."""
    from .executables import Prefetch

    devices = list(devices)
    return Prefetch(f"sweep|{spec_hash(spec)}|{[d.id for d in devices]}", devices)


def sweep_inputs(base, spec: dict) -> dict:
    """Fingerprints of everything besides the spec that shapes a row: neckjax's version, the base
    model (its arrays and structure: the parameter tables, ``--params``) and, for a cohort sweep,
    every file of the cohort directory. A resumed sweep must find the same."""
    import jax

    from . import __version__
    from .io import sha256_path

    h = hashlib.sha256()
    leaves, treedef = jax.tree.flatten(base)
    h.update(str(treedef).encode())
    for x in leaves:
        a = np.asarray(x)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    out = {"neckjax": __version__, "model": h.hexdigest()}
    if "cohort" in spec:
        from .cohort_io import default_cohort_dir

        cdir = spec["cohort"]
        root = default_cohort_dir() if cdir in (None, "default") else Path(str(cdir))
        out["cohort"] = sha256_path(root)
    return out


INPUT_WORDS = {"neckjax": "the neckjax version", "model": "the base model (parameter tables, --params)",
               "cohort": "the cohort's files"}


def _resume_mismatch(meta: dict, h: str, inputs: dict) -> str:
    """Why a sweep recorded as ``meta`` cannot be resumed with spec hash ``h`` and ``inputs`` ('' if it can)."""
    if meta.get("spec_hash") != h:
        return f"holds a different sweep (spec hash {meta.get('spec_hash')}, this spec {h})"
    old = meta.get("inputs")
    if not isinstance(old, dict):
        return "holds a sweep without input fingerprints (made by an older neckjax)"
    changed = [k for k in sorted(set(old) | set(inputs)) if old.get(k) != inputs.get(k)]
    if changed:
        return ("holds this sweep, but " + " and ".join(INPUT_WORDS.get(k, k) for k in changed)
                + " changed since it started (its rows would mix old and new inputs)")
    return ""


def run_sweep(base, spec: dict, out, log=None, max_chunks: int | None = None, devices=None, prefetch=None,
              force: bool = False, params=None) -> dict:
    """Run (or resume) a sweep into ``out``; returns a summary dict.

    ``out`` is claimed first (:func:`neckjax.outputs.claim_dir`): a directory holding other files
    is refused unless ``force``; a previous sweep is resumed when its spec and inputs
    (:func:`sweep_inputs`) are the same, else refused (``force``: its files are replaced).

    ``max_chunks``: stop after computing this many chunks (for tests; the sweep is resumable).
    ``devices``: the devices to shard over (default: all devices of all processes).
    ``prefetch``: a :func:`start_prefetch` of this spec on these devices, started earlier.
    ``params``: the parameter tables ``base`` was loaded from (default: the package's), for the
    coordinate ranges an impact is checked against (the ``warning`` column).
    In a multi-process run (``jax.distributed``) every process calls this with the same spec;
    process 0 alone reads and writes ``out``.
    """
    import jax
    import jax.numpy as jnp

    from .io import write_text_atomic

    from .outputs import claim_dir

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    out = Path(out)
    writer = jax.process_index() == 0
    od = claim_dir(out, "sweep", force) if writer else None  # before anything is built
    if od is not None:
        out = od.out
    t_start = time.perf_counter()
    dtype = jnp.float32 if spec.get("precision", "float64") == "float32" else jnp.float64
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise ValueError("float64 sweeps need jax_enable_x64 (the command line enables it)")
    impulses = bool(spec.get("impulses", True))
    mesh = device_mesh(devices)
    n_dev = mesh.devices.size
    h = spec_hash(spec)
    # a previous sweep in out: resumed only with the same spec and inputs (checked before anything is built)
    meta_path = out / "sweep.json"
    inputs = sweep_inputs(base, spec)
    from .io import coordinate_ranges

    ranges = coordinate_ranges(params, base.topology.coordinate_names)
    meta = None
    if writer:
        if od.resumable and meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text())
            except ValueError:
                meta = {}
            why = _resume_mismatch(meta, h, inputs) if isinstance(meta, dict) else "holds an unreadable sweep.json"
            if why and not force:
                raise ValueError(f"{out}: {why}; choose another --out, or pass --force to start it afresh")
            if why:
                od.start_afresh()
                meta = None
        od.open_in_place()
        if meta is None and od.resumable:  # a sweep's files without its sweep.json: nothing to resume
            od.start_afresh()
    # the program this spec ran last time loads in the background while the plan is built
    prefetch = prefetch or start_prefetch(spec, list(mesh.devices.flat))
    plan, _ = kept_plan(base, spec, log=log if writer else (lambda *a: None))
    impulses = impulses and plan.meta.get("source") == "cohort"  # scenarios have no impact plane
    n = plan.n_impacts
    lanes = spec.get("lanes", "auto")
    if lanes == "auto":
        lanes = AUTO_LANES.get(mesh.devices.flat[0].platform, AUTO_LANES["cpu"])
    auto = spec.get("chunk", "auto") == "auto"
    resumed = False
    if meta is not None:
        chunk, lanes, resumed = int(meta["chunk"]), int(meta["lanes"]), True
    elif auto:  # as many impacts per device as memory and MAX_AUTO_CHUNK allow, no more than the sweep needs
        budget, _ = memory_budget_bytes()
        slots = max(1, min(MAX_AUTO_CHUNK // n_dev, int(budget // _guess_bytes_per_impact(plan, dtype, impulses)),
                           math.ceil(n / n_dev)))
        chunk = slots * n_dev
    else:
        chunk = int(spec["chunk"])
    if jax.process_count() > 1:  # process 0 decides (it alone reads DIR)
        from jax.experimental import multihost_utils

        chunk, lanes, resumed = (int(x) for x in multihost_utils.broadcast_one_to_all(
            np.array([chunk, lanes, int(resumed)], dtype=np.int64)))
        resumed = bool(resumed)
    if chunk % n_dev:
        raise ValueError(f"chunk ({chunk}) must be a multiple of the number of devices ({n_dev})")
    from .io import check_memory, run_bytes

    n_out = int(plan.runs[0].scenario.ts.shape[-1])
    check_memory(run_bytes(base.topology, plan.options, n_out, chunk, np.dtype(dtype).itemsize),  # before compiling
                 f"sweep: a chunk of {chunk} impact(s) of {n_out} output samples")
    t0 = time.perf_counter()
    compiled, per_impact = compile_chunk(plan, chunk, dtype, mesh, impulses, lanes, prefetch)
    budget, budget_src = memory_budget_bytes()
    while (not resumed and auto and per_impact is not None and per_impact * (chunk // n_dev) > budget
           and chunk > n_dev):
        chunk = max(n_dev, (chunk // 2) // n_dev * n_dev)
        compiled, per_impact = compile_chunk(plan, chunk, dtype, mesh, impulses, lanes)
    t_compile = time.perf_counter() - t0
    n_chunks = math.ceil(n / chunk)
    if writer and not resumed:
        write_text_atomic(json.dumps({"spec_hash": h, "spec": spec, "inputs": inputs, "chunk": chunk, "lanes": lanes,
                                      "n_impacts": n, "n_chunks": n_chunks, "devices": n_dev,
                                      "processes": jax.process_count(), "precision": str(np.dtype(dtype)),
                                      "options": _options_dict(plan.options), "plan": plan.meta}, indent=1) + "\n",
                          meta_path)
        od.record("sweep.json")
    done = _done_chunks(out, n_chunks, chunk, n) if writer else np.zeros(n_chunks, dtype=bool)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        done = np.asarray(multihost_utils.broadcast_one_to_all(done.astype(np.int32))).astype(bool)
    todo = [k for k in range(n_chunks) if not done[k]]
    if writer:
        mem = f", {per_impact / 2**20:.1f} MiB per impact ({budget_src})" if per_impact else ""
        log(f"sweep: {n} impacts in {n_chunks} chunk(s) of {chunk} over {n_dev} device(s), a queue of "
            f"{chunk // n_dev} on {lanes} lanes each "
            f"({jax.process_count()} process(es)), {np.dtype(dtype)}; "
            f"{'program loaded' if getattr(compiled, 'loaded', False) else 'compiled'} in {t_compile:.1f} s"
            f"{' (after loading in the background)' if getattr(compiled, 'prefetched', False) else ''}{mem}; "
            f"{int(done.sum())} chunk(s) already done")
    timing = []
    computed = 0
    # (point, run) -> solver steps: of this sweep's finished chunks, else of an earlier call of the spec
    seen = {**remembered_steps(h), **_steps_on_disk(plan, out, n_chunks, done)} if writer else {}
    if plan.meta.get("source") == "cohort":  # before any is computed: the study's typical steps per condition
        from .study import TYPICAL_STEPS as prior
    else:
        prior = None
    t_loop = time.perf_counter()
    done_impacts = sum(min((k + 1) * chunk, n) - k * chunk for k in range(n_chunks) if done[k])
    for k in todo:
        if max_chunks is not None and computed >= max_chunks:
            break
        tc = time.perf_counter()
        indices = [k * chunk + j for j in range(chunk)]
        real = [i for i in indices if i < n]
        padded, order, counts = pack_queues(real, predicted_steps(plan, real, seen, prior),
                                            [plan.runs[plan.impact(i)[1]].condition for i in real], chunk, n_dev,
                                            lanes)
        if jax.process_count() > 1:  # process 0's order (it alone read the finished chunks' steps)
            from jax.experimental import multihost_utils

            order = np.asarray(multihost_utils.broadcast_one_to_all(order))
            counts = np.asarray(multihost_utils.broadcast_one_to_all(counts))
            padded = [int(i) for i in multihost_utils.broadcast_one_to_all(np.asarray(padded, dtype=np.int64))]
        m, s = chunk_inputs(plan, [padded[j] for j in order], dtype)
        res = _to_host(compiled(_to_global(m, mesh), _to_global(s, mesh), _to_global(counts, mesh)))
        n_real = len(real)
        back = np.argsort(order)
        res = jax.tree.map(lambda x, n_real=n_real: np.asarray(x)[back][:n_real], res)
        for i, steps in zip(real, res["num_steps"]):
            seen[plan.impact(i)] = int(steps)
        if writer:
            import pandas as pd

            from .io import write_csv_atomic

            rows = rows_of_chunk(plan, real, res, impulses, ranges)
            write_csv_atomic(pd.DataFrame(rows), _chunk_path(out, k))
            _rebuild_table(out, n_chunks)
            od.record(str(_chunk_path(out, k).relative_to(out)), "results.csv")
        wall = time.perf_counter() - tc
        computed += 1
        done_impacts += len(real)
        timing.append({"chunk": k, "impacts": len(real), "wall_s": wall, "impacts_per_s": len(real) / wall})
        if writer:
            el = time.perf_counter() - t_loop
            rate = sum(t["impacts"] for t in timing) / el
            eta = (n - done_impacts) / rate if rate > 0 else float("inf")
            log(f"sweep: chunk {k + 1}/{n_chunks}: {len(real)} impacts in {wall:.1f} s ({len(real) / wall:.2f} "
                f"impacts/s); {done_impacts}/{n} done ({100 * done_impacts / n:.0f} %), "
                f"{rate:.2f} impacts/s overall, ETA {_fmt_s(eta)}")
    complete = done_impacts == n
    if writer and computed:
        remember_steps(h, seen)  # the next call's queue costs
    if writer and n_chunks and not _chunk_path(out, 0).parent.is_dir():
        _chunk_path(out, 0).parent.mkdir(parents=True, exist_ok=True)
    if writer and complete and not (out / "results.csv").is_file():
        _rebuild_table(out, n_chunks)
        od.record("results.csv")
    if writer and timing:
        import pandas as pd

        from .io import write_csv_atomic

        tpath = out / "timing.csv"
        prev = pd.read_csv(tpath) if tpath.is_file() else None
        df = pd.DataFrame(timing)
        write_csv_atomic(pd.concat([prev, df], ignore_index=True) if prev is not None else df, tpath)
        od.record("timing.csv")
    return {"n_impacts": n, "chunk": chunk, "lanes": lanes, "n_chunks": n_chunks, "devices": n_dev, "complete": complete,
            "computed_chunks": computed, "compile_s": t_compile, "bytes_per_impact": per_impact,
            "wall_s": time.perf_counter() - t_start, "timing": timing}


def _options_dict(opt):
    import dataclasses

    return {k: (v if not isinstance(v, float) or math.isfinite(v) else str(v)) for k, v in dataclasses.asdict(opt).items()}


def _guess_bytes_per_impact(plan: Plan, dtype, impulses: bool) -> float:
    """A generous estimate before compiling: outputs and per-sample analysis intermediates."""
    t = plan.base_model.topology
    n_out = int(plan.runs[0].scenario.ts.shape[-1])
    n_state = 2 * t.n_dof + (len(t.muscle_names) if plan.options.muscles == "compliant" else 0)
    per_sample = 3 * n_state + 6 * (len(t.muscle_names) + len(t.ligament_names)) + 30 * len(t.body_names) * t.n_dof
    return 4.0 * n_out * per_sample * np.dtype(dtype).itemsize


# --- command line ------------------------------------------------------------------------------------

def add_parser(subparsers) -> None:
    s = subparsers.add_parser(
        "sweep", help="parameter sweep: scale factors x subjects x conditions, sharded, resumable",
        description="Run every scale point of SPEC.json on every base run (cohort subjects x conditions, or "
                    "scenarios), in chunks sharded over all devices; results stream to DIR/results.csv and an "
                    "interrupted sweep resumes where it stopped (README: 'Sweeps').")
    s.add_argument("spec", type=Path, help="SPEC.json (format: README, 'Sweeps')")
    s.add_argument("--out", type=Path, required=True, help="output directory (resumed when it holds this sweep)")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: packaged tables)")
    s.add_argument("--coordinator", default=None,
                   help="multi-process run: coordinator HOST:PORT for jax.distributed (with --num-processes, "
                        "--process-id); every process runs the same command")
    s.add_argument("--num-processes", type=int, default=None)
    s.add_argument("--process-id", type=int, default=None)
    s.add_argument("--quiet", action="store_true", help="no progress messages")
    from .outputs import add_force_argument

    add_force_argument(s)
    s.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args) -> int:
    spec = read_spec(args.spec)
    from .cli import CommandError, _enable_x64
    from .outputs import claim_dir

    if not args.coordinator:  # the output directory first (process 0 checks it again in run_sweep)
        claim_dir(args.out, "sweep", args.force)

    _enable_x64("float64")  # float32 sweeps cast their own inputs
    import jax

    if args.coordinator or args.num_processes or args.process_id is not None:
        if not (args.coordinator and args.num_processes and args.process_id is not None):
            raise CommandError("--coordinator, --num-processes and --process-id go together")
        if not 0 <= args.process_id < args.num_processes:
            raise CommandError("--process-id must lie in [0, --num-processes)")
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)
    # loading the stored program (1-2 s, GIL released) starts before the imports and the model
    prefetch = start_prefetch(spec, device_mesh().devices.flat)
    from .model import load_model

    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    model = load_model(args.params)
    res = run_sweep(model, spec, args.out, log=log, prefetch=prefetch, force=args.force, params=args.params)
    if jax.process_index() == 0:
        print(f"sweep of {res['n_impacts']} impacts ({res['n_chunks']} chunks of {res['chunk']}, {res['devices']} "
              f"device(s)) written to {args.out / 'results.csv'} in {res['wall_s']:.0f} s")
    return 0
