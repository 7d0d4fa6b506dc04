"""Sweeps: plan, rows, streaming and resume (in process, one device), spec errors."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from neckjax.batch import lanes as W_lanes
from neckjax.cli.commands import main
from neckjax.model.build import scale_model
from neckjax.simulate.ode import simulate_batch, stack
from neckjax.simulate.scenario import build_scenario
from neckjax.sweep import chunks as W_chunks
from neckjax.sweep import kept as W_kept
from neckjax.sweep import plan as W_plan
from neckjax.sweep import run as W
from neckjax.sweep import spec as W_spec
from neckjax.sweep import table as W_table


def push(name, direction, peak=60.0):
    t = [0.0, 0.005, 0.012, 0.02]
    f = [[peak * s * d for d in direction] for s in (0.0, 1.0, 1.0, 0.0)]
    return {"name": name, "model": {"muscles": "none", "ligaments": True}, "load": {"t": t, "force": f},
            "t_end": 0.02, "output_dt": 0.002}


def small_spec(**kw):
    spec = {"scenarios": [push("posterior", (-1.0, 0.0, 0.0)), push("lateral", (0.0, 0.0, 1.0))],
            "scale": {"list": [{"E_lin": 1.0}, {"E_lin": 0.5, "m_rate": 2.0}, {"E_lin:ALL": 3.0}]},
            "chunk": 4, "lanes": 2}
    spec.update(kw)
    return spec


def test_scale_points_grid_and_list():
    g = W_spec.scale_points({"grid": {"a": [1, 2], "b": [3, 4, 5]}})
    assert len(g) == 6 and g[0] == {"a": 1.0, "b": 3.0} and g[1] == {"a": 1.0, "b": 4.0} and g[5] == {"a": 2.0, "b": 5.0}
    assert W_spec.scale_points(None) == [{}]
    for bad in ({"grid": {"a": []}}, {"list": [{"a": -1}]}, {"list": [{"a": True}]}, {"grid": {}}, {"both": 1}):
        with pytest.raises(ValueError):
            W_spec.scale_points(bad)


def test_sweep_resumes_to_the_uninterrupted_table(model, tmp_path):
    spec = small_spec()
    full = W.run_sweep(model, spec, tmp_path / "full", log=lambda *a: None)
    assert full["complete"] and full["n_impacts"] == 6 and full["n_chunks"] == 2
    a = pd.read_csv(tmp_path / "full" / "results.csv")
    assert list(a["impact"]) == list(range(6)) and (a["status"] == 0).all()
    assert list(a["condition"]) == ["posterior", "lateral"] * 3
    assert list(a["scale:E_lin"]) == [1.0, 1.0, 0.5, 0.5, 1.0, 1.0]
    assert list(a["scale:E_lin:ALL"]) == [1.0, 1.0, 1.0, 1.0, 3.0, 3.0]
    assert list(a["scale:m_rate"]) == [1.0, 1.0, 2.0, 2.0, 1.0, 1.0]

    # interrupted after the first chunk: the table holds that chunk; a second call finishes it
    part = W.run_sweep(model, spec, tmp_path / "part", log=lambda *a: None, max_chunks=1)
    assert not part["complete"] and part["computed_chunks"] == 1
    assert list(pd.read_csv(tmp_path / "part" / "results.csv")["impact"]) == [0, 1, 2, 3]
    rest = W.run_sweep(model, spec, tmp_path / "part", log=lambda *a: None)
    assert rest["complete"] and rest["computed_chunks"] == 1  # chunk 0 was not recomputed
    assert (tmp_path / "part" / "results.csv").read_bytes() == (tmp_path / "full" / "results.csv").read_bytes()

    # a chunk file that is not whole is recomputed
    bad = tmp_path / "part" / "chunks" / "chunk_000001.csv"
    bad.write_text(bad.read_text().splitlines()[0] + "\n")
    again = W.run_sweep(model, spec, tmp_path / "part", log=lambda *a: None)
    assert again["computed_chunks"] == 1
    assert (tmp_path / "part" / "results.csv").read_bytes() == (tmp_path / "full" / "results.csv").read_bytes()

    # another spec into the same directory is refused
    with pytest.raises(ValueError, match="different sweep"):
        W.run_sweep(model, small_spec(chunk=2), tmp_path / "part", log=lambda *a: None)


@pytest.mark.slow  # compiles simulate_batch and the analysis besides the sweep: ~90 s on two busy cores
def test_rows_equal_direct_runs(model, tmp_path):
    """Each row is its scale point applied to its scenario: peaks equal a run of simulate_batch."""
    spec = small_spec()
    W.run_sweep(model, spec, tmp_path / "s", log=lambda *a: None)
    table = pd.read_csv(tmp_path / "s" / "results.csv")
    for i in (3, 4):  # lateral with E_lin 0.5 and m_rate 2; posterior with E_lin:ALL 3
        p, r = divmod(i, 2)
        sc_spec = dict(spec["scenarios"][r], scale=spec["scale"]["list"][p])
        sc, opt, scale = build_scenario(model, sc_spec)
        m = scale_model(model, scale)
        # a batch as wide as the sweep's lanes (the width, not the other members, shapes the result)
        ms, ss = stack([m] * spec["lanes"]), stack([sc] * spec["lanes"])
        traj = simulate_batch(ms, ss, opt, model_batched=True)
        out = jax.jit(lambda mm, s_, tr, o=opt: W_lanes.summarise(mm, s_, tr, o, False))(ms, ss, traj)
        np.testing.assert_allclose(table.loc[i, list(W_table.PEAK_COLUMNS)].to_numpy(float), np.asarray(out["peaks"][0]),
                                   rtol=1e-12, atol=1e-15)
        assert table.loc[i, "solver_steps"] == int(traj.num_steps[0])
    # the scale factors matter: E_lin:ALL x3 changes the posterior run's peaks
    assert abs(table.loc[4, "peak_omega_rad_s"] - table.loc[0, "peak_omega_rad_s"]) > 1e-6


def test_solver_spec_reaches_the_options(model):
    spec = small_spec(solver={"name": "bosh3", "pcoeff": 0.2, "icoeff": 0.5, "rtol": 1e-5, "load_breakpoints": False})
    opt = W_plan.make_plan(model, spec, log=lambda *a: None).options
    assert (opt.solver, opt.pcoeff, opt.icoeff, opt.rtol, opt.load_breakpoints) == ("bosh3", 0.2, 0.5, 1e-5, False)
    c = opt.controller()
    assert (c.pcoeff, c.icoeff, c.rtol, c.atol) == (0.2, 0.5, 1e-5, opt.atol)
    with_breaks = dataclasses.replace(opt, load_breakpoints=True)
    with pytest.raises(ValueError, match="load's sample times"):
        with_breaks.controller()


def test_cast_to_float32(model):
    sc, _, _ = build_scenario(model, push("p", (-1.0, 0.0, 0.0)))
    m32, s32 = W_lanes.cast(model, jnp.float32), W_lanes.cast(sc, jnp.float32)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves((m32, s32)) if jnp.issubdtype(x.dtype, jnp.floating))
    assert m32.topology == model.topology


def test_cli_spec_errors(tmp_path, capsys):
    cases = [({"scenarios": [push("a", (1, 0, 0))], "bogus": 1}, "unknown field"),
             ({"scenarios": [push("a", (1, 0, 0))], "scale": {"list": [{"E_lin": 0}]}}, "positive"),
             ({"scenarios": [push("a", (1, 0, 0))], "scale": {"list": [{"nope": 2}]}}, "unknown scale key"),
             ({"cohort": "default", "conditions": ["sideways"]}, "conditions[0]: must be one of 'extension_relaxed'"),
             ({"cohort": "default", "scenarios": []}, "either"),
             ({"scenarios": [push("a", (1, 0, 0)), dict(push("b", (1, 0, 0)), t_end=0.04)]}, "output times"),
             ({"scenarios": [push("a", (1, 0, 0))], "precision": "float16"}, "precision"),
             ({"scenarios": [push("a", (1, 0, 0))], "solver": {"pcoeff": -0.1}},
              "solver.pcoeff: must not be negative, got -0.1"),
             ({"scenarios": [push("a", (1, 0, 0))], "solver": {"icoeff": 0}}, "solver.icoeff: must be positive, got 0"),
             ({"scenarios": [push("a", (1, 0, 0))], "solver": {"name": "euler"}},
              "solver.name: must be one of 'tsit5'")]
    for spec, msg in cases:
        p = tmp_path / "spec.json"
        p.write_text(json.dumps(spec))
        assert main(["sweep", str(p), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o" / "results.csv").exists()


def test_sweep_and_study_commands_make_one_host_device_per_core():
    """`python -m neckjax sweep` and `study` set one host device per core unless XLA_FLAGS has a
    count, or the sweep is multi-process; other commands leave it."""
    from neckjax.__main__ import sweep_host_devices

    flag = "--xla_force_host_platform_device_count"
    assert sweep_host_devices(["sweep", "s.json", "--out", "d"], {}, cores=4) == f"{flag}=4"
    assert sweep_host_devices(["sweep", "s.json"], {"XLA_FLAGS": "--xla_dump_to=x"}, cores=2) == \
        f"--xla_dump_to=x {flag}=2"
    assert sweep_host_devices(["sweep", "s.json"], {"XLA_FLAGS": f"{flag}=1"}, cores=4) is None
    assert sweep_host_devices(["sweep", "s.json", "--coordinator", "h:1"], {}, cores=4) is None
    assert sweep_host_devices(["study", "--out", "d"], {}, cores=4) == f"{flag}=4"
    assert sweep_host_devices(["fit", "spec.json"], {}, cores=4) is None
    assert sweep_host_devices(["sweep", "s.json"], {}, cores=1) is None


def test_queue_order_balances_devices_and_lanes():
    # 8 impacts, 2 devices x 5 slots: the dearest first, each to the least loaded device with room
    costs = [100, 5000, 120, 4000, 900, 1000, 130, 110]
    order, counts = W_lanes.queue_order(costs, ["x"] * 8, n_dev=2, slots=5)
    assert sorted(order.tolist()) == list(range(10)) and counts.tolist() == [3, 5]
    # device 0: 5000, 900, then 100 once device 1 is full; the two padding slots (8, 9) last
    assert order.tolist() == [1, 4, 0, 8, 9, 3, 5, 6, 2, 7]
    # unknown costs: like keys together, the devices taking turns
    order, counts = W_lanes.queue_order([None] * 8, list("abababab"), n_dev=2, slots=4)
    assert order.tolist() == [0, 4, 1, 5, 2, 6, 3, 7] and counts.tolist() == [4, 4]
    with pytest.raises(ValueError, match="do not fit"):
        W_lanes.queue_order([None] * 9, ["x"] * 9, n_dev=2, slots=4)
    # one device, 2 lanes: dearest first (5 | 4, then 3, 3, 3) ends at 10; the queue [5, 3, 3, 4, 3]
    # gives lane 0 5 + 4 and lane 1 3 + 3 + 3, both ending at 9
    costs = [5, 4, 3, 3, 3]
    assert W_lanes._lane_finish([0, 1, 2, 3, 4], np.array(costs, float), 2) == (10.0, 8.0)
    order, counts = W_lanes.queue_order(costs, ["x"] * 5, n_dev=1, slots=5, lanes=2)
    assert W_lanes._lane_finish(order.tolist(), np.array(costs, float), 2) == (9.0, 9.0) and counts.tolist() == [5]
    # devices of 3 places: dearest first gives 9 + 4 + 1 | 5 + 4 + 1 (14 | 10); swapping 4 for 1 evens them out
    c = [9, 5, 4, 4, 1, 1]
    devs = W_lanes._split_devices(np.array(c, float), 2, 3)
    assert sorted(sum(c[j] for j in d) for d in devs) == [11, 13] and sorted(map(len, devs)) == [3, 3], devs
    # history: the same base run at the nearest computed scale point
    plan = W_plan.Plan(base_model=None, options=None, runs=[W_plan.BaseRun("", c, None, None) for c in "ab"],
                  points=[{}, {}, {}], scale_keys=())
    seen = {(0, 0): 10, (2, 0): 30, (0, 1): 7}
    assert W_chunks.predicted_steps(plan, [0, 1, 4, 5], seen) == [10.0, 7.0, 30.0, 7.0]
    assert W_chunks.predicted_steps(plan, [0, 1], {}, prior={"a": 5}) == [5.0, None]


def test_queue_order_does_not_change_results(model):
    """A run's result does not depend on its place in the queue or its lane: permuted inputs give
    the same outputs, bit for bit, and padding slots are not integrated."""
    from jax.sharding import Mesh

    spec = small_spec()
    plan = W_plan.make_plan(model, spec, log=lambda *a: None)
    mesh = Mesh(np.array(jax.devices()[:1]), ("batch",))
    compiled, _ = W_chunks.compile_chunk(plan, 4, jnp.float64, mesh, False, 2)
    run = lambda idx, k=4: jax.device_get(compiled(*W_plan.chunk_inputs(plan, idx, jnp.float64),  # noqa: E731
                                                   np.array([k], np.int32)))
    a, b = run([0, 1, 2, 3]), run([3, 0, 1, 2])
    back = np.argsort([3, 0, 1, 2])
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert np.array_equal(np.asarray(x), np.asarray(y)[back])
    assert len({int(s) for s in a["num_steps"]}) > 1  # the four impacts differ
    c = run([0, 1, 2, 3], k=3)  # the last slot is padding
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(c)):
        assert np.array_equal(np.asarray(x)[:3], np.asarray(y)[:3])
    assert int(c["num_steps"][3]) == 0 and int(a["num_steps"][3]) > 0
    # 3 slots on 2 lanes: the summaries of the third slot are computed in a batch of the lane
    # width too (a remainder batch of width 1 rounds differently), so its place does not matter
    compiled, _ = W_chunks.compile_chunk(plan, 3, jnp.float64, mesh, False, 2)
    three = [run([0, 1, 2], k=3), run([1, 2, 0], k=3), run([2, 0, 1], k=3)]
    for perm, out in zip(([0, 1, 2], [1, 2, 0], [2, 0, 1]), three):
        back = np.argsort(perm)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(out)):
            assert np.array_equal(np.asarray(x)[:3], np.asarray(y)[back])


def _three_queued_runs(model):
    """Three runs of the small sweep (their solver steps all differ, measured: the test below
    checks it) and their output times."""
    plan = W_plan.make_plan(model, small_spec(), log=lambda *a: None)
    m, s = W_plan.chunk_inputs(plan, [0, 3, 4], jnp.float64)
    return plan, m, s, np.asarray(s.ts[0])


def test_queue_equals_vmapped_groups(model):
    """Three runs queued on 2 lanes (a lane takes the third run when its first ends) give the
    trajectories of diffrax's own vmapped solve of width 2, bit for bit."""
    from neckjax.simulate.refill import integrate_queue

    plan, m, s, ts = _three_queued_runs(model)
    ys, ts_saved, result, steps = jax.jit(lambda m, s: integrate_queue(m, s, plan.options, 2, ts))(m, s)
    for j in range(3):
        one = lambda x, j=j: np.stack([np.asarray(x)[j]] * 2)  # noqa: E731
        traj = simulate_batch(jax.tree.map(one, m), jax.tree.map(one, s), plan.options, model_batched=True)
        assert np.array_equal(np.asarray(ys.q[j]), np.asarray(traj.q[0]))
        assert np.array_equal(np.asarray(ys.u[j]), np.asarray(traj.u[0]))
        assert np.array_equal(np.asarray(ts_saved[j]), np.asarray(traj.ts[0]))
        assert int(steps[j]) == int(traj.num_steps[0]) and int(result[j]) == 0
    assert len({int(x) for x in steps}) == 3


def test_queue_lane_goes_on_after_a_run_exceeds_the_step_budget(model):
    """A step budget that the dearest of the three runs exceeds: it stops there (result 1, outputs
    +inf from then on, as diffrax leaves them) and the lane takes the next run, which is unaffected
    (each run equal to diffrax's own vmapped solve under the same budget, bit for bit)."""
    from neckjax.simulate.refill import integrate_queue

    plan, m, s, ts = _three_queued_runs(model)
    pair = [(jax.tree.map(lambda x, j=j: np.stack([np.asarray(x)[j]] * 2), m),
             jax.tree.map(lambda x, j=j: np.stack([np.asarray(x)[j]] * 2), s)) for j in range(3)]
    steps = [int(simulate_batch(mj, sj, plan.options, model_batched=True).num_steps[0]) for mj, sj in pair]
    opt = dataclasses.replace(plan.options, max_steps=int(np.sort(steps)[1]))
    ys, ts_saved, result, steps2 = jax.jit(lambda m, s: integrate_queue(m, s, opt, 2, ts))(m, s)
    assert sorted(np.asarray(result).tolist()) == [0, 0, 1]
    for j, (mj, sj) in enumerate(pair):
        traj = simulate_batch(mj, sj, opt, model_batched=True)
        assert np.array_equal(np.asarray(ys.q[j]), np.asarray(traj.q[0]))
        assert np.array_equal(np.asarray(ts_saved[j]), np.asarray(traj.ts[0]))
        assert int(steps2[j]) == int(traj.num_steps[0]) and int(result[j]) == int(traj.result[0])


def test_kept_plan_is_the_built_plan(model, tmp_path, monkeypatch):
    """A cohort sweep's runs are kept in the compilation cache: the second call loads the plan
    the first built (the same chunk inputs, bit for bit); another cohort file, an unreadable
    entry or no cache builds it again. The solver steps of a call are kept as the next call's
    queue costs."""
    import shutil

    from neckjax.params.cohort_io import default_cohort_dir

    cohort = tmp_path / "cohort"
    shutil.copytree(default_cohort_dir(), cohort)
    spec = {"cohort": str(cohort), "subjects": ["SYN01"], "conditions": ["lateral_relaxed", "extension_cocontracted"]}
    monkeypatch.delenv("NECKJAX_COMPILATION_CACHE")  # neckjax's switch, off in the tests, follows JAX's cache here
    was = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        assert W_kept.kept_plan(model, spec, log=lambda *a: None)[1] is False  # no cache: nothing kept
        assert W_kept._kept_dir() is None
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "cache"))
        logs = []
        a, loaded_a = W_kept.kept_plan(model, spec, log=logs.append)
        b, loaded_b = W_kept.kept_plan(model, spec, log=logs.append)
        assert (loaded_a, loaded_b) == (False, True) and "built by an earlier call" in logs[-1]
        assert b.base_model is model and b.n_impacts == a.n_impacts == 2
        for x, y in zip(jax.tree.leaves(W_plan.chunk_inputs(a, [0, 1], jnp.float64)),
                        jax.tree.leaves(W_plan.chunk_inputs(b, [0, 1], jnp.float64))):
            assert np.array_equal(np.asarray(x), np.asarray(y))
        assert [r.run.condition for r in b.runs] == ["lateral_relaxed", "extension_cocontracted"]
        assert np.array_equal(b.runs[1].run.activation, a.runs[1].run.activation)
        # another cohort: another key
        subjects = cohort / "subjects.csv"
        subjects.write_text(subjects.read_text() + "\n")  # other bytes, the same subjects
        assert W_kept.kept_plan(model, spec, log=lambda *a: None)[1] is False
        assert W_kept.kept_plan(model, spec, log=lambda *a: None)[1] is True
        for f in (tmp_path / "cache" / "sweeps").glob("plan-*.pkl"):
            f.write_bytes(b"not a plan")
        assert W_kept.kept_plan(model, spec, log=lambda *a: None)[1] is False
        # the steps of a call: the next call's costs
        assert W_kept.remembered_steps("abc") == {}
        W_kept.remember_steps("abc", {(0, 1): 1200, (2, 0): 40})
        assert W_kept.remembered_steps("abc") == {(0, 1): 1200, (2, 0): 40}
    finally:
        jax.config.update("jax_compilation_cache_dir", was)


@pytest.mark.parametrize("subjects", [["SYN01", "SYN02"], pytest.param(None, marks=pytest.mark.slow)])
def test_cohort_sweep_extension_runs_are_planar(model, tmp_path, subjects):
    """Must show: a sweep of the default cohort reports peak_angle_x_rad = 0 (exactly) for every
    extension run; with "planar": false the same runs leave the sagittal plane. The first 100 ms
    (the pre-load and the first 20 ms of the rig pulse, which reaches its 50 N trigger at 80 ms)
    keep it cheap: the locking holds from the first step. Two subjects in the default tier, all
    ten in the slow tier."""
    spec = {"cohort": "default", "conditions": ["extension_relaxed", "extension_cocontracted", "football_extension"],
            "t_end": 0.1, "output_dt": 0.002, "impulses": False}
    if subjects:
        spec["subjects"] = subjects
    n = 3 * (len(subjects) if subjects else 10)
    spec["lanes"] = min(n, 8)  # one run per lane where there are fewer runs than the default eight
    W.run_sweep(model, spec, tmp_path / "planar", log=lambda *a: None)
    a = pd.read_csv(tmp_path / "planar" / "results.csv", comment="#")
    assert len(a) == n and (a["status"] == 0).all()
    assert (a["peak_angle_x_rad"] == 0.0).all()
    assert (a["peak_angle_z_rad"] > 1e-3).all()  # they do move in the plane
    W.run_sweep(model, dict(spec, planar=False), tmp_path / "free", log=lambda *a: None)
    b = pd.read_csv(tmp_path / "free" / "results.csv", comment="#")
    print("free 3-D runs: peak_angle_x_rad", b["peak_angle_x_rad"].min(), "-", b["peak_angle_x_rad"].max())
    assert len(b) == n and (b["peak_angle_x_rad"] > 0.0).all()
