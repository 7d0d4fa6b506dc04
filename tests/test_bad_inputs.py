"""Bad inputs and faults (docs/bad-inputs.md): output directories, names as paths, resume integrity,
bounded work, strict tables, errors that escape, nonsense. Nothing here integrates a model: where
a command would compute, the computation is replaced by a sentinel that fails the test if reached
too early, so every check is shown to come first."""

import json
import os
import shutil

import numpy as np
import pandas as pd
import pytest
from conftest import OSIM

from neckjax.cli.commands import main
from neckjax.params import tables as io

MANIFEST = ".neckjax-manifest.json"  # neckjax.core.outputs.MANIFEST (imported where used: the tests also run on older code)

USER_FILE = "thesis.txt"


class Computed(Exception):
    """Raised by a sentinel in place of a computation."""


def _sentinel(*a, **k):
    raise Computed("a computation started")


def _user_dir(path):
    path.mkdir(parents=True, exist_ok=True)
    (path / USER_FILE).write_text("years of work\n")
    return path


def _intact(path):
    return (path / USER_FILE).read_text() == "years of work\n"


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error:" in err and "Traceback" not in err, err
    return err


SCENARIO = {"t_end": 0.002, "output_dt": 0.001, "load": {"t": [0.0], "force": [[0.0, 0.0, 0.0]]}}


def _scenario(tmp_path, spec=None):
    p = tmp_path / "scenario.json"
    p.write_text(json.dumps(SCENARIO if spec is None else spec))
    return p


def _rate_target(tmp_path, header="label,rate_mm_s,reference_rate_mm_s,ratio,elements",
                 row="a,100,1,1.5,C7C6"):
    p = tmp_path / "rate.csv"
    p.write_text(f"{header}\n{row}\n")
    return p


# --- 1. output directories: nothing lost ----------------------------------------------------------

def _command(name, tmp_path, out, monkeypatch):
    """argv of ``name`` writing to ``out``, with its computation replaced by the sentinel."""
    import neckjax.fit.command
    import neckjax.fit.sensitivity
    import neckjax.study.runs
    import neckjax.sweep.run

    monkeypatch.setattr(neckjax.study.runs, "run_study", _sentinel)
    monkeypatch.setattr(neckjax.sweep.run, "kept_plan", _sentinel)
    monkeypatch.setattr(neckjax.fit.sensitivity, "setup", _sentinel)
    monkeypatch.setattr(neckjax.fit.command, "build_problem", _sentinel)
    monkeypatch.setattr("neckjax.cli.commands.run_scenarios", _sentinel)
    monkeypatch.setattr("neckjax.params.osim.import_osim", _sentinel)
    monkeypatch.setattr("neckjax.params.tables.read_poses", _sentinel)
    monkeypatch.setattr("neckjax.opensim.export.parse_scale", _sentinel)
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"scenarios": [SCENARIO]}))
    poses = tmp_path / "poses.csv"
    poses.write_text("pitch2\n0.1\n")
    return {
        "study": ["study", "--out", out, "--quiet"],
        "sweep": ["sweep", spec, "--out", out, "--quiet"],
        "simulate": ["simulate", _scenario(tmp_path), "--out", out, "--quiet"],
        "fit": ["fit", "--target", _rate_target(tmp_path), "--fit", "m_rate", "--out", out, "--quiet"],
        "sensitivity": ["sensitivity", "--out", out, "--quiet"],
        "import-osim": ["import-osim", OSIM, "--out", out],
        "pose-analysis": ["pose-analysis", poses, "--out", out],
        "export-osim": ["export-osim", "--out", out],
    }[name]


COMMANDS = ("study", "sweep", "simulate", "fit", "sensitivity", "import-osim", "pose-analysis", "export-osim")


@pytest.mark.parametrize("command", COMMANDS)
def test_out_with_user_file_refused_before_computing(command, tmp_path, monkeypatch, capsys):
    """Defects 1 and 6: an --out directory holding a user's file is refused (exit 2, one line)
    before any computation, and the file is still there."""
    out = _user_dir(tmp_path / "mine")
    assert main([str(a) for a in _command(command, tmp_path, out, monkeypatch)]) == 2
    _one_line_error(capsys)
    assert _intact(out) and sorted(os.listdir(out)) == [USER_FILE]


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("where", ["file", "parent_file"])
def test_out_that_is_a_file_refused_before_computing(command, where, tmp_path, monkeypatch, capsys):
    """Defect 6: --out an existing file, or below a file: exit 2, one line, before computing, the file kept."""
    f = tmp_path / ("neck.osim" if command == "export-osim" else "result.csv")
    f.write_text("keep\n")
    out = f if where == "file" else f / ("x.osim" if command == "export-osim" else "sub")
    assert main([str(a) for a in _command(command, tmp_path, out, monkeypatch)]) == 2
    _one_line_error(capsys)
    assert f.read_text() == "keep\n"


@pytest.mark.parametrize("command", ["study", "sweep", "simulate", "fit", "sensitivity", "import-osim"])
def test_force_keeps_user_file(command, tmp_path, monkeypatch, capsys):
    """With --force the command may write into the directory; the user's file survives (here the
    computation stops at its sentinel, after the checks)."""
    out = _user_dir(tmp_path / "mine")
    with pytest.raises(Computed):
        main([str(a) for a in _command(command, tmp_path, out, monkeypatch)] + ["--force"])
    assert _intact(out)


def test_file_outputs_with_force_keep_user_file(tmp_path, monkeypatch, capsys):
    """pose-analysis and export-osim write one file: a directory as --out is refused even with
    --force; a file next to the output is never touched."""
    out = _user_dir(tmp_path / "mine")
    for command in ("pose-analysis", "export-osim"):
        assert main([str(a) for a in _command(command, tmp_path, out, monkeypatch)] + ["--force"]) == 2
        assert "is a directory" in _one_line_error(capsys)
        assert _intact(out)
    with pytest.raises(Computed):  # a new file in that directory: allowed, the user's file untouched
        main([str(a) for a in _command("pose-analysis", tmp_path, out / "res.csv", monkeypatch)])
    assert _intact(out)


def test_study_out_dot_keeps_working_directory(tmp_path, monkeypatch, capsys):
    """`study --out .` in a directory with a user's file: refused before simulating, nothing deleted."""
    d = _user_dir(tmp_path / "work")
    monkeypatch.chdir(d)
    argv = _command("study", tmp_path, ".", monkeypatch)
    assert main(argv) == 2
    assert "--force" in _one_line_error(capsys)
    assert _intact(d)


def test_simulate_force_writes_beside_user_file_and_replaces_only_its_own(tmp_path, monkeypatch, capsys):
    """simulate --force into a directory with a user's file: the outputs arrive, the file stays; a
    second call (its own previous output) needs no --force and replaces only what the first wrote."""
    out = _user_dir(tmp_path / "mine")
    table = pd.DataFrame({"time": [0.0, 0.001], "pitch2": [0.0, 0.1]})
    monkeypatch.setattr("neckjax.cli.commands.run_scenarios", lambda model, specs, *a, **k: [
        (s.get("name", f"run{i:03d}"), table, 3, "") for i, s in enumerate(specs)])
    batch = _scenario(tmp_path, [dict(SCENARIO, name="a"), dict(SCENARIO, name="b")])
    assert main(["simulate", str(batch), "--out", str(out), "--quiet", "--force"]) == 0
    assert _intact(out) and (out / "a" / "trajectory.csv").is_file() and (out / "runs.csv").is_file()
    assert json.loads((out / MANIFEST).read_text())["command"] == "simulate"
    batch = _scenario(tmp_path, [dict(SCENARIO, name="c")])
    assert main(["simulate", str(batch), "--out", str(out), "--quiet"]) == 0
    assert _intact(out) and (out / "c" / "trajectory.csv").is_file()
    assert not (out / "a").exists() and not (out / "b").exists()  # its own earlier files, listed, replaced
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".mine.")]  # no temporary left behind


def test_output_dir_force_deletes_only_listed_files(tmp_path):
    """The shared helper: --force over another command's output deletes the files its manifest
    lists, never a file it does not list (even one named like an output)."""
    from neckjax.core.outputs import MANIFEST as name
    from neckjax.core.outputs import claim_dir

    assert name == MANIFEST
    out = _user_dir(tmp_path / "d")
    (out / "old.csv").write_text("1\n")
    (out / MANIFEST).write_text(json.dumps({"command": "study", "files": ["old.csv", "../outside.txt"]}))
    (tmp_path / "outside.txt").write_text("x")
    with pytest.raises(ValueError, match="output of `study`"):
        claim_dir(out, "simulate")
    od = claim_dir(out, "simulate", force=True)
    (od.staging() / "trajectory.csv").write_text("t\n")
    od.commit()
    assert sorted(os.listdir(out)) == sorted([MANIFEST, USER_FILE, "trajectory.csv"])
    assert (tmp_path / "outside.txt").exists() and _intact(out)
    # a user's file where an output goes: refused even with --force
    (out / USER_FILE).rename(out / "runs.csv")
    with pytest.raises(ValueError, match="not written by neckjax"):
        claim_dir(out, "simulate", force=True, names=["runs.csv"])
    # in-place writing (sweep, fit): start afresh removes only its own files
    od = claim_dir(tmp_path / "s", "sweep")
    od.open_in_place()
    (od.out / "chunks").mkdir()
    (od.out / "chunks" / "c0.csv").write_text("x")
    od.record("chunks/c0.csv")
    (od.out / USER_FILE).write_text("years of work\n")
    od.start_afresh()
    assert sorted(os.listdir(od.out)) == sorted([MANIFEST, USER_FILE])


# --- 2. scenario names ----------------------------------------------------------------------------

@pytest.mark.parametrize("name, message", [("../../x", "name must be"), ("runs.csv", "reserved"), (7, "got 7"),
                                           (".", "name must be"), ("a/b", "name must be"), ("", "name must be")])
def test_scenario_names_checked_before_simulating(name, message, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("neckjax.simulate.ode.simulate_batch", _sentinel)
    batch = _scenario(tmp_path, [dict(SCENARIO, name=name), dict(SCENARIO, name="ok")])
    assert main(["simulate", str(batch), "--out", str(tmp_path / "o" / "out"), "--quiet"]) == 2
    assert message in _one_line_error(capsys)
    assert not (tmp_path / "o").exists() and not (tmp_path / "x").exists()


def test_duplicate_names_and_sweep_names(tmp_path, monkeypatch, capsys, model):
    monkeypatch.setattr("neckjax.simulate.ode.simulate_batch", _sentinel)
    batch = _scenario(tmp_path, [dict(SCENARIO, name="a"), dict(SCENARIO, name="a")])
    assert main(["simulate", str(batch), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "used twice" in _one_line_error(capsys)
    from neckjax.sweep.plan import make_plan

    with pytest.raises(ValueError, match="name must be"):
        make_plan(model, {"scenarios": [dict(SCENARIO, name="../x")]}, log=lambda *a: None)


# --- 3. resume integrity ------------------------------------------------------------------------

def _small_cohort(tmp_path):
    from neckjax.params.cohort_io import default_cohort_dir

    d = tmp_path / "cohort"
    shutil.copytree(default_cohort_dir(), d, ignore=shutil.ignore_patterns("*.png"))
    return d


def test_resumed_sweep_refused_after_cohort_or_params_change(tmp_path, monkeypatch, model):
    """A sweep killed after its first chunk (its directory as it then is), resumed after a cohort
    force file changed, or with other parameter tables: refused with a one-line reason before
    anything is built; unchanged, it goes on (to the sentinel standing in for the compilation)."""
    import neckjax.sweep.run as W
    import neckjax.sweep.spec as W_spec
    from neckjax.model.build import scale_model

    cohort = _small_cohort(tmp_path)
    spec = {"cohort": str(cohort), "subjects": ["SYN01"], "conditions": ["extension_relaxed"], "t_end": 0.01}
    out = tmp_path / "sweep"
    out.mkdir()
    inputs = W.sweep_inputs(model, spec) if hasattr(W, "sweep_inputs") else {}
    (out / "sweep.json").write_text(json.dumps({"spec_hash": W_spec.spec_hash(spec), "spec": spec, "inputs": inputs,
                                                "chunk": 1, "lanes": 1, "n_impacts": 1, "n_chunks": 1}))
    (out / MANIFEST).write_text(json.dumps({"command": "sweep", "files": ["sweep.json"]}))
    monkeypatch.setattr(W, "kept_plan", _sentinel)  # the checks come before the runs are built
    with pytest.raises(Computed):  # same inputs: resumed
        W.run_sweep(model, spec, out, log=lambda *a: None)
    with pytest.raises(ValueError, match=r"base model \(parameter tables, --params\) changed"):
        W.run_sweep(scale_model(model, {"m_rate": 0.5}), spec, out, log=lambda *a: None)
    f = cohort / "forces" / "SYN01_extension_relaxed.csv"
    f.write_text(f.read_text().replace("0.000\n", "0.001\n", 1))
    with pytest.raises(ValueError, match="cohort's files changed") as e:
        W.run_sweep(model, spec, out, log=lambda *a: None)
    assert len(str(e.value).splitlines()) == 1
    with pytest.raises(Computed):  # --force: its files go, it starts afresh
        W.run_sweep(model, spec, out, log=lambda *a: None, force=True)
    assert not (out / "sweep.json").exists()


def test_fit_resume_checks_params(tmp_path, monkeypatch, capsys):
    """A fit interrupted after a checkpoint, resumed after its --params changed: refused (one line)."""
    import neckjax.fit.command as F
    import neckjax.fit.optimizer as F_optimizer
    from neckjax.params.tables import PARAMS_DIR

    params = tmp_path / "params"
    shutil.copytree(PARAMS_DIR, params, ignore=shutil.ignore_patterns("*.png"))

    def interrupted(problem, settings, ckdir, **k):  # one checkpoint, then Ctrl-C
        F_optimizer._save_checkpoint(ckdir, _fake_checkpoint(), [])
        raise KeyboardInterrupt

    monkeypatch.setattr(F, "optimize", interrupted)
    out = tmp_path / "fit"
    argv = ["fit", "--target", str(_rate_target(tmp_path)), "--fit", "m_rate", "--out", str(out), "--quiet",
            "--params", str(params)]
    assert main(argv) == 130
    capsys.readouterr()
    monkeypatch.setattr(F, "optimize", _sentinel)
    (params / "muscles.csv").write_text("# edited\n" + (params / "muscles.csv").read_text())
    assert main(["fit", "--resume", str(out), "--quiet"]) == 2
    assert "params changed" in _one_line_error(capsys)


def _fake_checkpoint():
    return dict(start=0, step=3, z=np.array([0.5]), state=(np.array([1.0, 2.0]), np.array(7)), best_z=np.array([0.4]),
                best_loss=0.25, best_start=0, done=False, elapsed_s=1.5)


def test_fit_checkpoint_is_one_atomic_file(tmp_path, monkeypatch):
    """Each step's checkpoint is one file, replaced once: a kill leaves the old step or the new one."""
    import neckjax.fit.optimizer as F_optimizer

    replaced, orig = [], os.replace
    monkeypatch.setattr(os, "replace", lambda a, b: (replaced.append(os.path.basename(b)), orig(a, b)))
    ck, hist = _fake_checkpoint(), [{"start": 0, "step": 0, "loss": 1.0}, {"start": 0, "step": 1, "loss": 0.5}]
    F_optimizer._save_checkpoint(tmp_path, ck, hist)
    assert replaced == [F_optimizer.CHECKPOINT_FILE] and os.listdir(tmp_path) == [F_optimizer.CHECKPOINT_FILE]
    got, got_hist = F_optimizer._load_checkpoint(tmp_path, (np.zeros(2), np.array(0)))
    assert got_hist == hist and got["step"] == 3 and got["best_loss"] == 0.25
    np.testing.assert_array_equal(got["state"][0], [1.0, 2.0])
    np.testing.assert_array_equal(got["z"], [0.5])


# --- 4. bounded work ----------------------------------------------------------------------------

def test_unbounded_run_refused_with_estimate_and_limit(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("neckjax.simulate.ode.simulate_batch", _sentinel)
    spec = dict(SCENARIO, t_end=1e6)
    assert main(["simulate", str(_scenario(tmp_path, spec)), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = _one_line_error(capsys)
    assert "1000000001 output samples" in err and "needs about" in err and "GiB of memory, more than the limit" in err
    # the limit is overridable: a 2 ms run refused under a 1 KiB limit, its estimate stated
    monkeypatch.setenv("NECKJAX_MEMORY_LIMIT", "1K")
    assert main(["simulate", str(_scenario(tmp_path)), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "1 KiB (NECKJAX_MEMORY_LIMIT)" in _one_line_error(capsys)


def test_memory_estimate_counts_samples_states_lanes(model):
    """run_bytes: 3 x samples x (1 + state) x lanes x bytes + (12 n + n^2) x lanes x bytes."""
    t = model.topology
    n = 2 * t.n_dof
    assert io.run_bytes(t, "rigid", 1001, 4, 8) == 3 * 1001 * (1 + n) * 4 * 8 + (12 * n + n * n) * 4 * 8
    nc = n + len(t.muscle_names)
    assert io.run_bytes(t, "compliant", 11, 1, 4) == 3 * 11 * (1 + nc) * 4 + (12 * nc + nc * nc) * 4


def test_sweep_cohort_t_end_bounded(tmp_path, model):
    from neckjax.sweep.plan import make_plan

    spec = {"cohort": str(_small_cohort(tmp_path)), "subjects": ["SYN01"], "t_end": 1e6}
    with pytest.raises(ValueError, match="needs about .* of memory"):
        make_plan(model, spec, log=lambda *a: None)


# --- 5. strict tables -----------------------------------------------------------------------------

def test_misspelt_rate_column_refused(tmp_path, model):
    from neckjax.fit.targets import read_rate_target

    with pytest.raises(ValueError, match="unknown column 'elemnts' \\(did you mean 'elements'\\?\\)"):
        read_rate_target(_rate_target(tmp_path, header="label,rate_mm_s,reference_rate_mm_s,ratio,elemnts"), model)
    assert read_rate_target(_rate_target(tmp_path), model).elements.sum() < 80  # spelt right: C7C6 only


def test_misspelt_cohort_column_refused(tmp_path):
    from neckjax.params.cohort_io import read_cohort

    d = _small_cohort(tmp_path)
    text = (d / "subjects.csv").read_text()
    (d / "subjects.csv").write_text(text.replace("dominant_side", "dominant_sid"))
    with pytest.raises(ValueError, match="'dominant_sid' \\(did you mean 'dominant_side'\\?\\)"):
        read_cohort(d)


def test_ragged_rows_refused_and_comments_read_alike(tmp_path, model):
    names = model.topology.coordinate_names
    p = tmp_path / "poses.csv"
    p.write_text("pitch2,yaw1\n0.1,0.2,0.3\n")
    with pytest.raises(ValueError, match="line 2: 3 value\\(s\\) for 2 column\\(s\\)"):
        io.read_poses(p, names)
    p.write_text("# poses of a test\npitch2,yaw1\n  # an indented comment\n0.1,0.2\n")
    q, _ = io.read_poses(p, names)
    assert q[0, names.index("pitch2")] == 0.1 and q[0, names.index("yaw1")] == 0.2 and q.shape[0] == 1
    t = tmp_path / "muscles.csv"  # the parameter tables: the same reader
    lines = (io.PARAMS_DIR / "muscles.csv").read_text().splitlines()
    lines[1] += ",1"  # one value too many in the first data row
    t.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="ragged"):
        io.read_table(t, "muscles")


# --- 7. nonsense ------------------------------------------------------------------------------------

@pytest.mark.parametrize("rate", ["-1", "0", "nan"])
def test_non_positive_learning_rate_refused(rate, tmp_path, monkeypatch, capsys):
    import neckjax.fit.command as F

    monkeypatch.setattr(F, "build_problem", _sentinel)
    argv = ["fit", "--target", str(_rate_target(tmp_path)), "--fit", "m_rate", "--out", str(tmp_path / "o"),
            "--optimizer", "adam", "--learning-rate", rate, "--quiet"]
    assert main(argv) == 2
    assert "learning rate must be a positive number" in _one_line_error(capsys)


def test_run_leaving_coordinate_ranges_is_flagged(tmp_path, monkeypatch, capsys, model):
    """A run whose coordinates leave the .osim's ranges: a warning line and runs.csv's warning column."""
    import jax.numpy as jnp

    import neckjax.simulate.ode as S

    t = model.topology
    k = t.coordinate_names.index("aux7jnt_r3")  # T1-C7 flexion-extension: the .osim couples it to pitch2

    def fake_batch(models, scs, opt, model_batched=False):
        n, n_t = scs.ts.shape
        q = np.zeros((n, n_t, t.n_dof))
        q[0, -1, k] = 14.0  # rad
        return S.Trajectory(ts=scs.ts, q=jnp.asarray(q), u=jnp.zeros_like(q), fiber=jnp.zeros((n, n_t, 0)),
                            result=jnp.zeros(n, int), num_steps=jnp.ones(n, int))

    monkeypatch.setattr(S, "simulate_batch", fake_batch)
    batch = _scenario(tmp_path, [dict(SCENARIO, name="hard"), dict(SCENARIO, name="soft")])
    assert main(["simulate", str(batch), "--out", str(tmp_path / "out"), "--quiet", "--no-head"]) == 0
    err = capsys.readouterr().err
    # its range: the coupler's image of pitch2's [-0.576, 0.838] rad (slope 0.32638 / 1.74533)
    lo, hi = np.array([-0.57595865315799999, 0.83775804095700002]) * 0.32637699999999997 / 1.74533
    assert "warning: run 'hard'" in err and f"aux7jnt_r3 reaches 14 rad outside [{lo:.4g}, {hi:.4g}]" in err
    runs = pd.read_csv(tmp_path / "out" / "runs.csv", keep_default_na=False)
    assert "aux7jnt_r3" in runs["warning"][0] and runs["warning"][1] == ""


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_plane_angles_do_not_jump_to_pi(axis):
    """A rotation about one ground axis, past 90 degrees: that axis's angle is the rotation angle and
    the other two stay 0 (an angle read from one row of R, as before, jumped to pi: a sweep's
    peak_angle_x_rad of a sagittal rotation past 90 degrees was exactly pi)."""
    from neckjax.analysis.metrics import plane_angles

    for a in (0.3, 1.8, 3.0, -2.5):
        c, s = np.cos(a), np.sin(a)
        i, j = [k for k in range(3) if k != axis]
        R = np.eye(3)
        R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
        if axis == 1:
            R = R.T  # the y rotation: z to x
        want = np.zeros(3)
        want[axis] = a
        np.testing.assert_allclose(np.asarray(plane_angles(R)), want, rtol=0, atol=1e-15)


def test_messages_show_plain_numbers(tmp_path):
    from neckjax.params.cohort_io import read_cohort

    d = _small_cohort(tmp_path)
    f = d / "forces" / "SYN01_extension_relaxed.csv"
    lines = f.read_text().splitlines()
    data = [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")][1:]
    lines[data[2]], lines[data[3]] = lines[data[3]], lines[data[2]]
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError) as e:
        read_cohort(d)
    assert "not increasing" in str(e.value) and "np.float64" not in str(e.value)


def test_string_where_list_expected(tmp_path, model):
    from neckjax.sweep.plan import make_plan

    spec = {"cohort": str(_small_cohort(tmp_path)), "subjects": "SYN01"}
    with pytest.raises(ValueError, match="subjects: must be a list of strings, got 'SYN01'"):
        make_plan(model, spec, log=lambda *a: None)
