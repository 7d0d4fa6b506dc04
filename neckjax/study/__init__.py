"""The paper's study: subject models of a cohort, activation estimation, the impacts, tables."""

from .runs import (  # noqa: F401
    FOOTBALL,
    FOOTBALL_CONDITIONS,
    MILD_CONDITIONS,
    Run,
    STUDY_FILES,
    STUDY_SOLVER,
    TYPICAL_STEPS,
    build_runs,
    football_load,
    free_mask,
    markdown_table,
    mild_load,
    run_study,
    scenarios,
    study_options,
    summary_table,
    write_study,
)
