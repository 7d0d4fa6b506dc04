"""Compiled programs kept on disk (neckjax.executables): stored, loaded, keyed, recompiled when bad."""

import json
import os
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from neckjax.executables import compile_cached


class Params(eqx.Module):
    a: jax.Array
    name: str = eqx.field(static=True)


@jax.jit
def program(p, x):
    return {"y": p.a * jnp.sin(x) + len(p.name), "n": jnp.sum(x > 0)}


def test_stored_program_is_loaded_and_gives_the_same_result(tmp_path):
    args = (Params(jnp.arange(3.0), "ab"), jnp.linspace(-1.0, 1.0, 3))
    first = compile_cached(program, args, "k", jax.devices()[:1], directory=tmp_path)
    files = list(tmp_path.glob("*.bin"))
    assert not first.loaded and len(files) == 1
    again = compile_cached(program, args, "k", jax.devices()[:1], directory=tmp_path)
    assert again.loaded
    a, b, ref = first(*args), again(*args), program(*args)
    assert all(np.array_equal(a[k], ref[k]) and np.array_equal(b[k], ref[k]) for k in ref)
    # another static field, another caller key: other programs, compiled afresh
    other = (Params(jnp.arange(3.0), "abc"), args[1])
    assert not compile_cached(program, other, "k", jax.devices()[:1], directory=tmp_path).loaded
    assert float(compile_cached(program, other, "k", jax.devices()[:1], directory=tmp_path)(*other)["y"][0]) == 3.0
    assert not compile_cached(program, args, "k2", jax.devices()[:1], directory=tmp_path).loaded
    assert len(list(tmp_path.glob("*.bin"))) == 3
    # a damaged entry is compiled again and replaced
    files[0].write_bytes(b"not a program")
    fixed = compile_cached(program, args, "k", jax.devices()[:1], directory=tmp_path)
    assert not fixed.loaded and np.array_equal(fixed(*args)["y"], ref["y"])
    assert compile_cached(program, args, "k", jax.devices()[:1], directory=tmp_path).loaded


SPEC = {"scenarios": [{"name": "posterior", "model": {"muscles": "none", "ligaments": True},
                       "load": {"t": [0.0, 0.005, 0.012, 0.02], "force": [[0, 0, 0], [-60, 0, 0], [-60, 0, 0], [0, 0, 0]]},
                       "t_end": 0.02, "output_dt": 0.002}],
        "scale": {"list": [{"E_lin": 1.0}, {"E_lin": 0.5}]}, "chunk": 2, "lanes": 2}


def test_repeated_sweep_command_loads_its_program(tmp_path):
    """The second `python -m neckjax sweep` with the same spec loads the stored program and writes the
    same table, byte for byte."""
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(SPEC))
    env = dict(os.environ, NECKJAX_COMPILATION_CACHE=str(tmp_path / "cache"),
               XLA_FLAGS="--xla_force_host_platform_device_count=1")
    repo = Path(__file__).resolve().parent.parent
    for out in ("a", "b"):
        r = subprocess.run([sys.executable, "-m", "neckjax", "sweep", str(spec), "--out", str(tmp_path / out)],
                           env=env, cwd=repo, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        assert ("loaded" in r.stderr) == (out == "b"), r.stderr
    assert len(list((tmp_path / "cache" / "executables").glob("*.bin"))) == 1
    assert (tmp_path / "a" / "results.csv").read_bytes() == (tmp_path / "b" / "results.csv").read_bytes()
