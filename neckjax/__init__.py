"""neckjax: a differentiable JAX simulator of the human head and neck for head-impact research.

The public names below are imported on first use, so ``import neckjax`` is quick and starts
neither JAX nor anything else. ``neckjax.simulate`` is the module of the simulator (its function
of one run is ``neckjax.simulate.simulate``; a batch is ``neckjax.simulate_batch``).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> the submodule that defines it
_EXPORTS = {
    # the model
    "LOCKED_20DOF": "model", "Model": "model", "build_model": "model", "load_model": "model",
    "scale_model": "model",
    # tables and scenarios
    "load_params": "io", "read_table": "io", "read_scenarios": "io", "build_scenario": "io",
    # the simulator
    "Options": "simulate", "Scenario": "simulate", "Trajectory": "simulate", "simulate_batch": "simulate",
    "stack": "simulate",
    # cohorts and the study
    "Cohort": "cohort_io", "read_cohort": "cohort_io", "default_cohort_dir": "cohort_io",
    "run_study": "study", "write_study": "study",
    # sweeps
    "read_spec": "sweep", "run_sweep": "sweep",
    # packaged data
    "example_names": "resources", "example_path": "resources",
}
# submodules reachable as attributes (imported on first use)
_SUBMODULES = ("analysis", "cohort", "cohort_io", "dynamics", "fit", "io", "kinematics", "model", "resources",
               "sensitivity", "simulate", "study", "sweep", "targets")

__all__ = sorted([*_EXPORTS, *_SUBMODULES])


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted({*globals(), *__all__})
