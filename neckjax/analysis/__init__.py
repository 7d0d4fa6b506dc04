"""Analysis of trajectories: poses, moments, angular impulses, phases; their figures."""

from .metrics import (  # noqa: F401
    CONTRIBUTORS,
    MOMENT_ARMS,
    PHASES,
    POST_MOTION_ALPHA,
    REFERENCE_JOINT,
    REGULARISATION,
    analyse_batch,
    analyse_run,
    eq10_ratio,
    phases,
    pose_analysis,
    rigid_chain_moment_arms,
    sample_batch,
    validation_metrics,
)
