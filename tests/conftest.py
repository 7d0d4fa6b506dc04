import os
from pathlib import Path

# The commands' persistent compilation cache stays off in the tests (commands run in-process here;
# the cache is exercised by the sweep tests in subprocesses and measured in benchmarks/).
os.environ.setdefault("NECKJAX_COMPILATION_CACHE", "off")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

from neckjax import resources  # noqa: E402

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
