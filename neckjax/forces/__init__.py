"""Force elements: force along a path (muscles, ligaments), a couple between two body frames
(bushings), a point force (external load) or a field (gravity).

The vector field maps every element's force to body wrenches and generalized forces
(``neckjax.simulate.ode.body_wrenches``). The maps here are independent ones by virtual power,
computed as vector-Jacobian products (``jax.vjp``), for the static balance and the checks:

- gravity:                       tau = -(dV/dq),  V = -sum m g . c
- bushing couple f (on angles):  tau = (dtheta/dq)^T f
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..kinematics import chain as K
from ..model.build import Model
from . import (  # noqa: F401  (the submodules, as attributes of the package)
    bushing,
    external,
    gravity,
    ligament,
)

__all__ = ["gravity_generalized_forces", "bushing_generalized_forces", "bushing_deflections", "body_coms", "potential_energy"]


def body_coms(model: Model, q):
    """Ground positions of all mass centres (n_bodies, 3)."""
    return K.body_points(model, q, tuple(range(len(model.topology.body_names))), model.bodies.com)


def gravity_generalized_forces(model: Model, q):
    """tau_g = -dV/dq with V the gravitational potential energy."""
    return -jax.grad(lambda x: gravity.gravity_energy(model.bodies.mass, body_coms(model, x), model.gravity))(q)


def bushing_deflections(model: Model, q):
    """Euler-angle deflections (n_bushings, 3) of every bushing (OpenSim BushingForce)."""
    t = model.topology
    R, _ = K.forward_kinematics(model, q)
    i1 = jnp.asarray([a for a, _ in t.bushing_bodies], dtype=jnp.int32)
    i2 = jnp.asarray([b for _, b in t.bushing_bodies], dtype=jnp.int32)
    return bushing.deflection(R[i1], R[i2])


def bushing_generalized_forces(model: Model, q, u):
    """Generalized forces of the rotational bushings: tau = (dtheta/dq)^T (-k theta - c theta_dot)."""
    if not model.topology.bushing_names:
        return jnp.zeros_like(q)
    (theta, pullback), theta_dot = jax.vjp(lambda x: bushing_deflections(model, x), q), \
        jax.jvp(lambda x: bushing_deflections(model, x), (q,), (u,))[1]
    f = bushing.bushing_torque(theta, theta_dot, model.bushings.stiffness, model.bushings.damping)
    return pullback(f)[0]


def potential_energy(model: Model, q, bushings: bool = True):
    """Gravity (+ bushing spring) potential energy (J), for conservation checks."""
    V = gravity.gravity_energy(model.bodies.mass, body_coms(model, q), model.gravity)
    if bushings and model.topology.bushing_names:
        V = V + bushing.bushing_energy(bushing_deflections(model, q), model.bushings.stiffness)
    return V
