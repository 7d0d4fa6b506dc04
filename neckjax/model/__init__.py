"""The model pytree: building it from the tables, scaling factors, the coupled 6-DOF map."""

from .build import (  # noqa: F401
    Bodies,
    Bushings,
    Joints,
    LIGAMENT_GROUPS,
    LOCKED_20DOF,
    Ligaments,
    Model,
    Muscles,
    SCALE_PARAMETERS,
    Topology,
    build_model,
    load_model,
    scale_mask,
    scale_model,
)
