"""A sweep over two worker processes (jax.distributed, one CPU device each) equals a one-process run."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from conftest import TEST_XLA_FLAGS

from neckjax.sweep import run as W

sys.path.insert(0, os.path.dirname(__file__))
from test_sweep import small_spec  # noqa: E402


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # three processes compiling: ~2 min on two cores
def test_two_processes_equal_one(model, tmp_path):
    spec = small_spec(chunk=4, lanes=2)
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count=1 {TEST_XLA_FLAGS}", NECKJAX_COMPILATION_CACHE="off")
    addr = f"127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen([sys.executable, "-m", "neckjax", "sweep", str(tmp_path / "spec.json"), "--out",
                               str(tmp_path / "dist"), "--coordinator", addr, "--num-processes", "2",
                               "--process-id", str(i)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    # meanwhile, the same sweep in this process on one device
    W.run_sweep(model, spec, tmp_path / "single", log=lambda *a: None)
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, e[-3000:]
    assert "2 process(es)" in outs[0][1] and "written to" in outs[0][0]
    meta = json.loads((tmp_path / "dist" / "sweep.json").read_text())
    assert meta["processes"] == 2 and meta["devices"] == 2
    a = pd.read_csv(tmp_path / "dist" / "results.csv")
    b = pd.read_csv(tmp_path / "single" / "results.csv")
    assert list(a.columns) == list(b.columns) and len(a) == len(b) == 6
    for c in a.columns:
        if a[c].dtype.kind in "fi":
            x, y = a[c].to_numpy(float), b[c].to_numpy(float)
            assert np.array_equal(np.isnan(x), np.isnan(y)), c
            x, y = x[~np.isnan(x)], y[~np.isnan(y)]
            assert np.all(np.abs(x - y) <= 1e-12 * np.maximum(1.0, np.abs(y))), c
        else:
            assert (a[c].fillna("") == b[c].fillna("")).all(), c
