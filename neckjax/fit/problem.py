"""Fit problems: settings, the parameter factors, the objective of a target."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path


@dataclasses.dataclass(frozen=True)
class FitSettings:
    """How to optimize (everything but the problem)."""

    optimizer: str = "lbfgs"
    steps: int = 40  # per start
    starts: int = 1
    lower: float = 0.01
    upper: float = 100.0
    learning_rate: float = 0.05  # adam only
    gtol: float = 1e-9  # stop a start when |dL/dz| falls below this ...
    ftol: float = 1e-12  # ... or the loss itself below this
    # ... or when the loss has stopped falling: its relative decrease below stall_rtol, or the line
    # search used all its trials without a decrease, in stall_steps steps in a row (the noise floor)
    stall_rtol: float = 1e-6
    stall_steps: int = 2
    seed: int = 0

    def __post_init__(self):
        if self.optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"optimizer must be 'lbfgs' or 'adam', got {self.optimizer!r}")
        if not (0 < self.lower < 1 < self.upper) or not all(map(math.isfinite, (self.lower, self.upper))):
            raise ValueError(f"bounds must satisfy 0 < lower < 1 < upper, got {self.lower}, {self.upper}")
        if self.steps < 1 or self.starts < 1:
            raise ValueError("steps and starts must be at least 1")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning rate must be a positive number, got {self.learning_rate:g}")
        if self.stall_steps < 1:
            raise ValueError(f"stall_steps must be at least 1, got {self.stall_steps}")
        for name in ("gtol", "ftol", "stall_rtol"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {v:g}")


# --- the problem: loss of the log factors --------------------------------------------------------

@dataclasses.dataclass
class Problem:
    """A fitting problem: ``loss(model)`` for a base model and the keys it scales."""

    kind: str
    keys: tuple[str, ...]
    base: object  # Model
    loss: object  # Callable[[Model], scalar]
    target: object
    options: object  # simulate.Options (log base, smooth law, solver)
    inputs: dict  # name -> path, for provenance
    describe: str
    extra: dict = dataclasses.field(default_factory=dict)


def factors_of(z, settings: FitSettings):
    import jax.numpy as jnp

    lo, hi = math.log(settings.lower), math.log(settings.upper)
    return jnp.exp(lo + (hi - lo) / (1.0 + jnp.exp(-z)))


def z_of(factors, settings: FitSettings):
    import numpy as np

    lo, hi = math.log(settings.lower), math.log(settings.upper)
    p = (np.log(np.asarray(factors, float)) - lo) / (hi - lo)
    return np.log(p / (1.0 - p))


def objective(problem: Problem, settings: FitSettings):
    """Loss as a function of the unconstrained z (n_keys,)."""
    from ..model.build import scale_model

    def f(z):
        fac = factors_of(z, settings)
        return problem.loss(scale_model(problem.base, dict(zip(problem.keys, fac))))

    return f


def build_problem(kind: str, target_path, keys, scenario_path=None, params=None, include_excluded=False,
                  log=print, ratio_column: str = "ratio", channels=None) -> Problem:
    """Read and validate every input (before anything is written); returns the problem."""
    import numpy as np

    from ..model.build import load_model, scale_model
    from ..simulate.ode import Options
    from ..simulate.scenario import build_scenario, read_scenarios
    from . import targets as T

    if kind not in T.TARGET_KINDS:
        raise ValueError(f"target kind must be one of {', '.join(T.TARGET_KINDS)}, got {kind!r}")
    keys = tuple(k.strip() for k in keys)
    if not keys or any(not k for k in keys):
        raise ValueError("--fit needs a comma-separated list of keys, e.g. m_rate,E_lin:AF")
    if len(set(keys)) != len(keys):
        raise ValueError("--fit lists a key twice")
    model = load_model(params)
    paths = [Path(p) for p in target_path] if isinstance(target_path, (list, tuple)) else [Path(target_path)]
    if kind != "nbdl" and len(paths) != 1:
        raise ValueError(f"a {kind} target is one file or directory, got {len(paths)}")
    if kind != "nbdl":
        target_path = paths[0]
    inputs = {"target": str(paths[0])} if len(paths) == 1 else {f"target {i + 1}": str(p) for i, p in enumerate(paths)}
    specs = None
    if scenario_path is not None:
        specs, _ = read_scenarios(scenario_path)
        inputs["scenario"] = str(scenario_path)
    elif kind == "kinematics":
        raise ValueError("a kinematics target needs --scenario")
    if kind == "nbdl" and specs is not None and len(specs) != 1:
        raise ValueError(f"{scenario_path}: an nbdl target takes one scenario object (the fields every "
                         "volunteer's run takes, as a calibration's scenario.json)")
    built = [build_scenario(model, s, f"{scenario_path}[{i}]" if len(specs) > 1 else str(scenario_path))
             for i, s in enumerate(specs)] if specs and kind != "nbdl" else []
    options = built[0][1] if built else Options()
    if kind != "kinematics" and len(built) > 1:
        raise ValueError(f"{scenario_path}: a {kind} target takes one scenario (its model options and scale)")
    base = scale_model(model, built[0][2]) if built else model  # the scenario's own scale, then the fit's
    smooth = options.smooth_ligaments

    if kind == "material":
        target = T.read_material_target(target_path, model, include_excluded=include_excluded)
        T.check_keys(kind, keys, model, target)
        loss = lambda m: T.material_loss(m, target, smooth)  # noqa: E731
        describe = f"{len(target.specimens)} force-displacement curves of {len(set(target.elements))} elements"
        if target.skipped:
            describe += (f"; {len(target.skipped)} specimen(s) spanning two levels left out "
                         f"({', '.join(target.skipped)})")
    elif kind == "rate":
        target = T.read_rate_target(target_path, model, ratio_column)
        T.check_keys(kind, keys, model, target)
        loss = lambda m: T.rate_loss(m, target, options.log_base, smooth)  # noqa: E731
        describe = f"{len(target.ratio)} rate ratios (log base {'e' if options.log_base == math.e else '10'})"
    elif kind == "fsu":
        target = T.read_fsu_target(target_path, model)
        T.check_keys(kind, keys, model, target)
        loss = lambda m: T.fsu_loss(m, target, smooth)  # noqa: E731
        describe = f"{len(target.moment)} functional-spinal-unit moments"
    elif kind == "kinematics":
        target, loss, dense = _kinematics_problem(model, specs, built, target_path, keys, scenario_path)
        describe = f"{len(target.runs)} run(s), {len(target.names)} coordinate(s), {target.times.shape[1]} samples each"
    else:
        target, loss, dense, base, options = _nbdl_problem(model, specs, paths, keys, scenario_path,
                                                          channels)
        describe = (f"{len(target.runs)} volunteer(s) ({', '.join(target.runs)}), {', '.join(target.channels)}, "
                    f"{target.times.size} samples each")
    # an unusable problem fails here, before any output exists
    import jax

    val = float(jax.jit(loss)(base))
    if not np.isfinite(val):
        raise ValueError(f"the loss at the start (all factors 1) is not finite ({val}): the scenario's run fails")
    extra = {"initial_loss": val}
    if kind in ("kinematics", "nbdl"):
        extra["simulate_runs"] = dense
    return Problem(kind, keys, base, loss, target, options, inputs, describe, extra)


def _kinematics_problem(model, specs, built, target_path, keys, scenario_path):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ..model.build import scale_mask
    from ..simulate.ode import solve, stack
    from . import targets as T

    for k in keys:
        scale_mask(model, k)
    opts = {b[1] for b in built}
    if len(opts) != 1:
        raise ValueError(f"{scenario_path}: all scenarios of a kinematics fit must share model and solver options")
    options = built[0][1]
    target_path = Path(target_path)
    names = [s.get("name", f"run{i:03d}") for i, s in enumerate(specs)]
    if len(specs) == 1 and target_path.is_file():
        files = [target_path]
    elif target_path.is_dir():
        files = []
        for n in names:
            cand = [target_path / n / "trajectory.csv", target_path / f"{n}.csv"]
            hit = [c for c in cand if c.is_file()]
            if not hit:
                raise ValueError(f"{target_path}: no measured trajectory for scenario {n!r} "
                                 f"(expected {n}/trajectory.csv or {n}.csv)")
            files.append(hit[0])
    else:
        raise ValueError(f"{target_path}: a list of scenarios needs a directory of trajectories, one per scenario")
    tabs = [T.read_kinematics_table(f, model, float(b[0].ts[-1])) for f, b in zip(files, built)]
    cols = tabs[0][2]
    for f, tab in zip(files, tabs):
        if tab[2] != cols or tab[0].shape != tabs[0][0].shape:
            raise ValueError(f"{f}: every trajectory of a fit needs the same columns and number of samples")
    times = np.stack([tab[0] for tab in tabs])
    values = np.stack([tab[1] for tab in tabs])
    target = T.KinematicsTarget(times, values, np.array([model.topology.coordinate_index(c) for c in cols]),
                                cols, tuple(names), str(target_path))
    dtype = built[0][0].ts.dtype
    starts_at_zero = {bool(abs(t[0] - float(b[0].ts[0])) < 1e-12) for t, b in zip(times, built)}
    if len(starts_at_zero) != 1:
        raise ValueError(f"{target_path}: the trajectories must all start at the scenario's start, or all after it")
    offset = 0 if starts_at_zero.pop() else 1  # output times: [t0, *target times] unless they start at t0
    scen = stack([_with_output_times(b[0], jnp.concatenate([b[0].ts[:offset], jnp.asarray(t, dtype)]))
                  for b, t in zip(built, times)])
    dense = stack([b[0] for b in built])
    scales = [b[2] for b in built]
    if any(s != scales[0] for s in scales):
        raise ValueError(f"{scenario_path}: all scenarios of a kinematics fit must share one scale")

    def simulate_runs(m):
        return jax.vmap(lambda s: solve(m, s, options))(scen)

    plot_runs = jax.jit(lambda m: jax.vmap(lambda s: solve(m, s, options))(dense))
    return target, T.kinematics_loss_fn(target, simulate_runs, offset), lambda m: jax.device_get(plot_runs(m))


def _nbdl_problem(model, specs, paths, keys, scenario_path, channels=None):
    """Volunteers' sled tests (``validate nbdl``'s runs) fitted on head channels, in one batch."""
    import jax
    import numpy as np

    from ..model.build import scale_mask, scale_model
    from ..simulate.ode import solve, stack
    from ..study.validate import CALIBRATION_KEYS, read_subject, run_specs
    from . import targets as T

    for k in keys:
        scale_mask(model, k)
    channels = tuple(channels or ("head_y_rot_deg",))
    bad = [c for c in channels if c not in T.NBDL_FIT_CHANNELS]
    if bad or not channels or len(set(channels)) != len(channels):
        raise ValueError(f"nbdl channels must be distinct ones of {', '.join(T.NBDL_FIT_CHANNELS)}, got "
                         f"{', '.join(channels)}")
    base = dict(specs[0]) if specs else {}
    extra = sorted(set(base) - CALIBRATION_KEYS)
    if extra:
        raise ValueError(f"{scenario_path}: field(s) {extra} are set by each volunteer's file; an nbdl scenario "
                         f"takes {', '.join(sorted(CALIBRATION_KEYS))}")
    files = []
    for p in paths:
        files += sorted(p.glob("*.csv")) if p.is_dir() else [p]
    if not files:
        raise ValueError(f"{', '.join(map(str, paths))}: no volunteer files (*.csv)")
    subjects = [read_subject(f) for f in files]
    n = {len(v) for v in subjects}
    if len(n) != 1:
        raise ValueError("the volunteers of one fit need files of the same number of samples")
    built = run_specs(model, files, subjects, base)
    opts = {b[1] for b in built}
    if len(opts) != 1:
        raise ValueError("the volunteers' runs need one set of model and solver options")
    options = built[0][1]
    scale = built[0][2]
    stride = int(round(T.NBDL_FIT_DT / float(built[0][0].ts[1] - built[0][0].ts[0])))
    t_ms = subjects[0]["time_ms"].to_numpy()
    idx = np.arange(0, len(t_ms), stride)
    times = (t_ms[idx] - t_ms[0]) * 1e-3
    values = np.stack([v[list(channels)].to_numpy()[idx] for v in subjects])
    target = T.NBDLTarget(times, values, channels, tuple(f.stem for f in files), ", ".join(map(str, paths)))
    dense = stack([b[0] for b in built])
    scen = stack([_with_output_times(b[0], b[0].ts[idx]) for b in built])

    def simulate_runs(m):
        return jax.vmap(lambda s: solve(m, s, options))(scen)

    def channels_of(m, traj):
        return jax.vmap(lambda s, ts, q: T.nbdl_channels(m, s, ts, q))(scen, traj.ts, traj.q)

    @jax.jit
    def plot_channels(m):
        traj = jax.vmap(lambda s: solve(m, s, options))(dense)
        return traj.ts, jax.vmap(lambda s, ts, q: T.nbdl_channels(m, s, ts, q))(dense, traj.ts, traj.q)

    return (target, T.nbdl_loss_fn(target, simulate_runs, channels_of), lambda m: jax.device_get(plot_channels(m)),
            scale_model(model, scale), options)


def _with_output_times(scenario, ts):
    import equinox as eqx

    return eqx.tree_at(lambda s: s.ts, scenario, ts)

