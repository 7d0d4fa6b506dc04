import os
from pathlib import Path

# neckjax's own switch stays off in the tests: commands run in-process here and keep no programs
# or sweep plans of their own (neckjax.core.executables; exercised by the sweep and executables
# tests in subprocesses, measured in benchmarks/). JAX's persistent compilation cache is on for the
# test session instead (pytest_configure): one directory for all test processes, removed at the
# end, so that a program compiled twice in a session (in another test process, or after a module's
# jax.clear_caches) is compiled once. JAX does not store programs with host callbacks, and equinox's
# runtime checks (diffrax's checks of ts and dt0) are host callbacks unless EQX_ON_ERROR=nan, which
# the commands set too (neckjax.__main__); it must be set before equinox is imported.
os.environ.setdefault("NECKJAX_COMPILATION_CACHE", "off")
os.environ.setdefault("EQX_ON_ERROR", "nan")
# The tests compile at the commands' XLA compile level (neckjax.__main__.compile_level), with XLA's
# CPU fusion emitters off (its older loop emitters), before JAX starts; the test processes' command
# subprocesses inherit both. Backend compilation is most of the default run's time: the emitters
# off compile a solver program about 35 % faster, which takes about a quarter off the default run
# on the 2-core development machine. The programs run up to 20 % slower that way (a 300 ms batch;
# benchmarks/RESULTS.md, the vector field), so the commands keep XLA's default emitters; results
# agree to round-off.
from neckjax.__main__ import compile_level  # noqa: E402

TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false"
_flags = compile_level(os.environ.get("XLA_FLAGS", ""))
os.environ["XLA_FLAGS"] = _flags if "xla_cpu_use_fusion_emitters" in _flags else f"{_flags} {TEST_XLA_FLAGS}"

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

_SESSION_CACHE = "NECKJAX_TEST_SESSION_XLA_CACHE"


def pytest_configure(config):
    import tempfile

    if _SESSION_CACHE not in os.environ:  # the controlling process; its test processes inherit it
        os.environ[_SESSION_CACHE] = tempfile.mkdtemp(prefix="neckjax-tests-xla-")
        config._neckjax_session_cache = os.environ[_SESSION_CACHE]
    jax.config.update("jax_compilation_cache_dir", os.environ[_SESSION_CACHE])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def pytest_unconfigure(config):
    import shutil

    d = getattr(config, "_neckjax_session_cache", None)
    if d:
        shutil.rmtree(d, ignore_errors=True)
        del os.environ[_SESSION_CACHE]


from neckjax.params import resources  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"
OSIM = resources.DEFAULT_OSIM  # the packaged source .osim


@pytest.fixture(scope="session")
def model():
    import neckjax

    return neckjax.load_model()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module: a full run compiles dozens of large
    solver programs in one process; XLA aborted once during a late compile of such a run on the
    development machine (not reproducible in isolation, cause unknown), so the process is kept small."""
    yield
    jax.clear_caches()


# The files that take longest (study runs, fits and gradients through whole impacts, sweeps and
# their subprocesses) run first, so that the test processes (-n auto, a file to one process) end
# together rather than waiting on one long file started last.
LONG_FILES = ("test_study.py", "test_fit.py", "test_simulate.py", "test_sensitivity.py", "test_sweep.py",
              "test_executables.py", "test_sweep_sharded.py", "test_export_osim.py", "test_cohort_io.py",
              "test_torso.py", "test_mortensen6.py", "test_free_torso.py", "test_cli_foundation.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its order
