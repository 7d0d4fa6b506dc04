"""Sharded sweeps equal unsharded ones (float64, 1e-12): two host CPU devices, in a subprocess
(XLA_FLAGS must be set before jax is imported)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TEST_XLA_FLAGS

from neckjax.__main__ import compile_level

SCRIPT = r'''
import sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import pandas as pd
import neckjax
from neckjax import sweep as W
sys.path.insert(0, sys.argv[2])
from test_sweep import small_spec

assert len(jax.devices()) == 2, jax.devices()
model = neckjax.load_model()
out = sys.argv[1]
spec = small_spec(chunk=4, lanes=2)  # 2 chunks; the second is padded
two = W.run_sweep(model, spec, out + "/two", log=lambda *a: None)
one = W.run_sweep(model, spec, out + "/one", log=lambda *a: None, devices=jax.devices()[:1])
assert two["devices"] == 2 and one["devices"] == 1
a = pd.read_csv(out + "/two/results.csv")
b = pd.read_csv(out + "/one/results.csv")
assert list(a.columns) == list(b.columns) and len(a) == len(b) == 6
num = [c for c in a.columns if a[c].dtype.kind in "fi"]
for c in num:
    x, y = a[c].to_numpy(float), b[c].to_numpy(float)
    assert np.array_equal(np.isnan(x), np.isnan(y)), c
    x, y = x[~np.isnan(x)], y[~np.isnan(y)]
    assert np.all(np.abs(x - y) <= 1e-12 * np.maximum(1.0, np.abs(y))), (c, x, y)
assert (a["condition"] == b["condition"]).all() and (a["status"] == 0).all()
print("max abs diff", max(float(np.nanmax(np.abs(a[c].to_numpy(float) - b[c].to_numpy(float)), initial=0.0))
                          for c in num))
'''


@pytest.mark.slow  # two sweeps compiled and run in a subprocess with two devices (~25 s)
def test_sharded_equals_unsharded(tmp_path):
    # the commands' compile level (neckjax.__main__.compile_level), which a script does not set
    # itself, and the tests' emitters (conftest.py)
    env = dict(os.environ, XLA_FLAGS=compile_level(f"--xla_force_host_platform_device_count=2 {TEST_XLA_FLAGS}"),
               NECKJAX_COMPILATION_CACHE="off")
    tests = Path(__file__).resolve().parent
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), str(tests)], env=env, capture_output=True,
                       text=True, timeout=600, cwd=tests.parent)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "max abs diff" in r.stdout
