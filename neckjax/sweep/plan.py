"""Sweep plans: the base runs and scale points of a spec, chunk inputs."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..batch.lanes import cast
from .spec import check_spec, scale_points


@dataclass
class BaseRun:
    """One base run (subject x condition, or one scenario): its model, scenario and study run."""

    subject: str
    condition: str
    model: object  # neckjax.model.build.Model (before the sweep's scale factors)
    scenario: object  # neckjax.simulate.ode.Scenario
    run: object = None  # neckjax.study.runs.Run for cohort runs (impulse analysis), else None


@dataclass
class Plan:
    base_model: object
    options: object  # neckjax.simulate.ode.Options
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

    from ..model.build import scale_mask, scale_model
    from ..simulate.ode import Options
    from ..simulate.scenario import solver_options

    check_spec(spec, where)
    points = scale_points(spec.get("scale"), where)
    keys = tuple(dict.fromkeys(k for p in points for k in p))
    for k in keys:
        scale_mask(base, k)  # ValueError on an unknown key
    solver = spec.get("solver", {})
    if "scenarios" in spec:
        from ..params.tables import scenario_names
        from ..simulate.scenario import build_scenario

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
        from ..analysis import metrics as S_metrics
        from ..params.cohort_io import default_cohort_dir, read_cohort
        from ..study import runs as S

        cdir = spec["cohort"]  # the spec's structure, types and ranges: checked by check_spec
        cohort = read_cohort(default_cohort_dir() if cdir in (None, "default") else cdir)
        subjects = spec.get("subjects", list(cohort.subjects["subject"]))
        conditions = spec.get("conditions", list(S.MILD_CONDITIONS + S.FOOTBALL_CONDITIONS))
        missing = [s for s in subjects if s not in set(cohort.subjects["subject"])]
        if missing:
            raise ValueError(f"{where}: subject(s) {missing} are not in the cohort")
        if not subjects or not conditions:
            raise ValueError(f"{where}: subjects and conditions must not be empty")
        muscles = spec.get("muscles", "rigid")
        t_end = spec.get("t_end", S_metrics.PRELOAD_S + S_metrics.DURATION_S)
        dt = spec.get("output_dt", 0.001)
        from ..params.tables import check_memory, run_bytes

        n_out = int(round(float(t_end) / float(dt))) + 1
        check_memory(run_bytes(base.topology, muscles, n_out, 1, 8),
                     f"{where}: {n_out} output samples (t_end {float(t_end):g} s / output_dt {float(dt):g} s)")
        sub = cohort.subjects[cohort.subjects["subject"].isin(subjects)]
        from ..params.cohort_io import Cohort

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


def chunk_inputs(plan: Plan, indices, dtype):
    """Stacked (models, scenarios) of the impacts ``indices`` in ``dtype`` (host arrays)."""
    import jax

    from ..model.build import scale_model
    from ..simulate.ode import stack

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

