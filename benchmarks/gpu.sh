#!/usr/bin/env bash
# The GPU measurement, prepared to run in one short call on a machine with one GPU and JAX (CUDA)
# installed: impacts per second of one vmapped batch of the study's impacts against the batch
# size, up to 4096 lanes (`bench_sweep.py curve`), then the study's 40 mild impacts at their own
# lane width (`bench_sweep.py curve --sizes 40`, the full 330 ms window). Both use the sweep's solver
# settings (the general default, rtol 1e-6), as the CPU curve in RESULTS.md does, not the study's.
#
#   benchmarks/gpu.sh [DEST]     # DEST: a folder the JSON results are copied to as well
#
# Packages the machine lacks (pydantic, for one) may lie as wheels in .whl/ at the repository root;
# they are installed into a temporary folder first. The results are
# benchmarks/results/bench_sweep_gpu_curve.json and bench_sweep_gpu_study40.json, each with the
# device named (`machine_info.py`); `python benchmarks/make_results.py` puts them into RESULTS.md.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -d .whl ] && ls .whl/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/neckjax-site .whl/*.whl
  export PYTHONPATH=/tmp/neckjax-site
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
python3 -c "import jax; d = jax.devices(); print(d); assert d[0].platform == 'gpu', 'no GPU: ' + str(d)"
python3 benchmarks/bench_sweep.py curve --sizes 8 64 512 1024 4096 --t-end 0.1 --name gpu_curve
python3 benchmarks/bench_sweep.py curve --sizes 40 --t-end 0.33 --name gpu_study40 \
  --conditions extension_relaxed extension_cocontracted lateral_relaxed lateral_cocontracted
if [ -n "${1:-}" ]; then
  mkdir -p "$1"
  cp benchmarks/results/bench_sweep_gpu_curve.json benchmarks/results/bench_sweep_gpu_study40.json "$1"/
fi
