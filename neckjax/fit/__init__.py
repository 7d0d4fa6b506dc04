"""Fitting parameter factors to targets with optax, and the sensitivity analysis."""

from .command import FIT_FILES, add_arguments, add_parser, fit_inputs, run  # noqa: F401
from .optimizer import CHECKPOINT, CHECKPOINT_FILE, FitInterrupted, make_step, optimize, start_points  # noqa: F401
from .problem import FitSettings, Problem, build_problem, factors_of, objective, z_of  # noqa: F401
from .report import at_bound, provenance, write_results  # noqa: F401
