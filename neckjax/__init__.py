"""neckjax: a differentiable JAX simulator of the human head and neck for head-impact research.

The public names below are imported on first use, so ``import neckjax`` is quick and starts
neither JAX nor anything else. ``neckjax.simulate.ode`` is the module of the simulator (its function
of one run is ``neckjax.simulate.ode.simulate``; a batch is ``neckjax.simulate_batch``).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> the submodule that defines it
_EXPORTS = {
    # the model
    "LOCKED_20DOF": "model.build", "Model": "model.build", "build_model": "model.build", "load_model": "model.build",
    "scale_model": "model.build",
    # tables and scenarios
    "load_params": "params.tables", "read_table": "params.tables", "read_scenarios": "simulate.scenario", "build_scenario": "simulate.scenario",
    # the simulator
    "Options": "simulate.ode", "Scenario": "simulate.ode", "Trajectory": "simulate.ode", "simulate_batch": "simulate.ode",
    "stack": "simulate.ode",
    # cohorts and the study
    "Cohort": "params.cohort_io", "read_cohort": "params.cohort_io", "default_cohort_dir": "params.cohort_io",
    "run_study": "study.runs", "study_options": "study.runs", "write_study": "study.runs",
    # sweeps
    "read_spec": "sweep.spec", "run_sweep": "sweep.run",
    # packaged data
    "example_names": "params.resources", "example_path": "params.resources",
}
# submodules reachable as attributes (imported on first use)
_SUBMODULES = ("analysis", "dynamics", "fit", "kinematics", "model", "simulate", "study", "sweep")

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
