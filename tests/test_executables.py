"""Compiled programs kept on disk (neckjax.core.executables): stored, loaded, keyed, recompiled when bad."""

import json
import os
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TEST_XLA_FLAGS

from neckjax.core.executables import Prefetch, compile_cached, compile_cached_many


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


def test_programs_compiled_side_by_side_are_stored_and_loaded(tmp_path):
    """compile_cached_many: two new programs, compiled side by side, each gives its function's
    result and is stored; a second call loads both; with one of them stored, only the other is
    compiled."""
    args = (Params(jnp.arange(3.0), "ab"), jnp.linspace(-1.0, 1.0, 3))
    other = (Params(jnp.arange(3.0), "abc"), args[1])
    dev = jax.devices()[:1]
    double = jax.jit(lambda p, x: {"y": 2.0 * program(p, x)["y"]})
    specs = [(program, args, "k"), (double, other, "k2")]
    first = compile_cached_many(specs, dev, directory=tmp_path)
    assert not any(p.loaded for p in first) and len(list(tmp_path.glob("*.bin"))) == 2
    again = compile_cached_many(specs, dev, directory=tmp_path)
    assert all(p.loaded for p in again)
    mixed = compile_cached_many([specs[0], (double, args, "k2")], dev, directory=tmp_path)
    assert [p.loaded for p in mixed] == [True, False] and len(list(tmp_path.glob("*.bin"))) == 3
    assert np.array_equal(mixed[1](*args)["y"], 2.0 * program(*args)["y"])
    for progs in (first, again):
        assert np.array_equal(progs[0](*args)["y"], program(*args)["y"])
        assert np.array_equal(progs[1](*other)["y"], 2.0 * program(*other)["y"])


def test_prefetch_loads_the_program_its_hint_led_to(tmp_path):
    args = (Params(jnp.arange(3.0), "ab"), jnp.linspace(-1.0, 1.0, 3))
    dev = jax.devices()[:1]
    assert Prefetch("h", dev, directory=tmp_path).path is None  # nothing remembered yet
    first = compile_cached(program, args, "k", dev, directory=tmp_path, prefetch=Prefetch("h", dev, tmp_path))
    assert not first.loaded
    pre = Prefetch("h", dev, directory=tmp_path)
    assert pre.path == next(tmp_path.glob("*.bin"))
    again = compile_cached(program, args, "k", dev, directory=tmp_path, prefetch=pre)
    assert again.loaded and again.prefetched
    assert np.array_equal(again(*args)["y"], program(*args)["y"])
    # the hint's program is not this key's: not used, and the hint now names the new program
    other = (Params(jnp.arange(3.0), "abc"), args[1])
    pre = Prefetch("h", dev, directory=tmp_path)
    third = compile_cached(program, other, "k", dev, directory=tmp_path, prefetch=pre)
    assert not third.loaded and not third.prefetched
    assert Prefetch("h", dev, directory=tmp_path).path != pre.path
    assert float(third(*other)["y"][0]) == 3.0


SPEC = {"scenarios": [{"name": "posterior", "model": {"muscles": "none", "ligaments": True},
                       "load": {"t": [0.0, 0.005, 0.012, 0.02], "force": [[0, 0, 0], [-60, 0, 0], [-60, 0, 0], [0, 0, 0]]},
                       "t_end": 0.02, "output_dt": 0.002}],
        "scale": {"list": [{"E_lin": 1.0}, {"E_lin": 0.5}]}, "chunk": 2, "lanes": 2}


@pytest.mark.slow  # two `sweep` commands end to end, in subprocesses (~20 s)
def test_repeated_sweep_command_loads_its_program(tmp_path):
    """The second `python -m neckjax sweep` with the same spec loads the stored program and writes the
    same table, byte for byte."""
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(SPEC))
    env = dict(os.environ, NECKJAX_COMPILATION_CACHE=str(tmp_path / "cache"),
               XLA_FLAGS=f"--xla_force_host_platform_device_count=1 {TEST_XLA_FLAGS}")
    repo = Path(__file__).resolve().parent.parent
    for out in ("a", "b"):
        r = subprocess.run([sys.executable, "-m", "neckjax", "sweep", str(spec), "--out", str(tmp_path / out)],
                           env=env, cwd=repo, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        assert ("loaded" in r.stderr) == (out == "b"), r.stderr
        assert ("in the background" in r.stderr) == (out == "b"), r.stderr  # Prefetch: the spec's program
    assert len(list((tmp_path / "cache" / "executables").glob("*.bin"))) == 1
    assert (tmp_path / "a" / "results.csv").read_bytes() == (tmp_path / "b" / "results.csv").read_bytes()


STEP = r'''
import pickle, sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from neckjax.core.executables import compile_cached, program_key

cache, mode = sys.argv[1], sys.argv[2]
jax.config.update("jax_compilation_cache_dir", cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

@jax.jit
def program(x):
    return {"y": jnp.cumsum(jnp.sin(x) * jnp.arange(x.shape[0])) + jnp.float32(1.5)}

args = (jnp.linspace(-1.0, 1.0, 7, dtype=jnp.float32),)
ref = np.cumsum(np.sin(np.asarray(args[0])) * np.arange(7)) + 1.5
exe = Path(cache) / "executables"
leaves, treedef = jax.tree.flatten(args)
flat = jax.jit(lambda *xs: program(*jax.tree.unflatten(treedef, xs)))  # as compile_cached lowers it
if mode == "jax-cache":  # JAX's persistent cache holds the program, neckjax's store does not
    flat.lower(*leaves).compile()
elif mode == "broken":  # what storing an executable read back from JAX's cache gives
    from jax.experimental.serialize_executable import serialize
    payload, i, o = serialize(flat.lower(*leaves).compile())
    exe.mkdir(exist_ok=True)
    (exe / f"{program_key('k', args, jax.devices()[:1])}.bin").write_bytes(pickle.dumps((payload, i, o)))
else:
    hits = []
    if mode == "use-after-other":  # JAX has looked at its persistent cache already in this process
        jax.jit(lambda x: x * 2.0 + 1.0)(args[0]).block_until_ready()
        jax.monitoring.register_event_listener(lambda name, **kw: hits.append(name) if name in (
            "/jax/compilation_cache/compile_requests_use_cache", "/jax/compilation_cache/cache_hits") else None)
    p = compile_cached(program, args, "k", jax.devices()[:1])
    assert not hits, f"the program to be stored went through JAX's cache: {hits}"
    y = np.asarray(p(*args)["y"])
    assert np.allclose(y, ref, rtol=1e-6), (y, ref)
    print("loaded" if p.loaded else "compiled")
'''


def _step(tmp_path, mode):
    script = tmp_path / "step.py"
    script.write_text(STEP)
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count=1 {TEST_XLA_FLAGS}")
    env.pop("NECKJAX_COMPILATION_CACHE", None)  # the script sets JAX's cache itself; the tests' "off" would stop the store
    r = subprocess.run([sys.executable, str(script), str(tmp_path / "cache"), mode], env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout.strip()


def test_program_in_jax_cache_is_stored_whole(tmp_path):
    """A program JAX's persistent cache already holds (a new key over an unchanged program, as after
    an edit elsewhere in neckjax) is compiled afresh for storing, so that the next process can run it:
    an executable read back from JAX's cache serializes without all its functions."""
    _step(tmp_path, "jax-cache")
    assert _step(tmp_path, "use") == "compiled"
    assert _step(tmp_path, "use") == "loaded"


def test_program_in_jax_cache_is_stored_whole_after_other_compilations(tmp_path):
    """The same when the process has compiled other programs first (as a command does before its
    kernel): JAX decides once per process whether its cache is in use, so switching it off for the
    compilation to be stored must reset that decision, or the stored program comes from the cache."""
    _step(tmp_path, "jax-cache")
    assert _step(tmp_path, "use-after-other") == "compiled"
    assert _step(tmp_path, "use") == "loaded"


def test_stored_program_that_cannot_run_is_compiled_again(tmp_path):
    """A stored program that loads but fails on its first call (NOT_FOUND) is compiled afresh, the
    call repeated and the entry replaced."""
    _step(tmp_path, "jax-cache")
    _step(tmp_path, "broken")
    assert _step(tmp_path, "use") == "compiled"
    assert _step(tmp_path, "use") == "loaded"
