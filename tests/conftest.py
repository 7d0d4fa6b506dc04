import os
from pathlib import Path

# The commands' persistent compilation cache stays off in the tests (commands run in-process here;
# the cache is exercised by the sweep tests in subprocesses and measured in benchmarks/). A cache
# for the test session would shorten a first run only by programs compiled twice in it, and JAX
# does not store the solver programs (their equinox runtime checks are host callbacks); the
# costliest repeated one, the static-balance terms, is kept in the process by neckjax.study.cohort. It
# would also switch on neckjax's own program store and kept sweep plans under the tests.
os.environ.setdefault("NECKJAX_COMPILATION_CACHE", "off")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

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
