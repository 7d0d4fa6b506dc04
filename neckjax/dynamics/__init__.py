"""Rigid-body dynamics (ABA, RNEA, mass matrix, Jacobian dynamics) and the torso's motion."""

from .rigid_body import (  # noqa: F401
    aba,
    bias_forces,
    coupled_accelerations,
    jacobian_dynamics,
    kinetic_energy,
    links,
    mass_matrix,
    rnea,
    solve_spd,
)
