"""Rotations and 6D spatial algebra (Featherstone, *Rigid Body Dynamics Algorithms*, ch. 2).

Spatial vectors are ordered (angular; linear). A Plücker transform ``X`` from frame A to frame B
is kept as the pair ``(E, r)``: ``E`` rotates A coordinates into B coordinates and ``r`` is the
origin of B expressed in A (Featherstone's ``X = rot(E) xlt(r)``).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def skew(v):
    """Cross-product matrix: ``skew(v) @ w == cross(v, w)``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


def axis_angle(axis, angle):
    """Rotation matrix of a right-handed rotation by ``angle`` (rad) about unit ``axis`` (Rodrigues);
    batched: ``axis`` (..., 3), ``angle`` (...) -> (..., 3, 3)."""
    K = skew(axis)
    s, c = jnp.sin(angle)[..., None, None], jnp.cos(angle)[..., None, None]
    return jnp.eye(3, dtype=K.dtype) + s * K + (1.0 - c) * (K @ K)


def np_axis_angle(axis, angle):
    a = np.asarray(axis, float)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def np_euler_xyz(angles):
    """Body-fixed X-Y-Z rotation (OpenSim's PhysicalOffsetFrame ``orientation``), numpy."""
    a = np.asarray(angles, float)
    return np_axis_angle([1, 0, 0], a[0]) @ np_axis_angle([0, 1, 0], a[1]) @ np_axis_angle([0, 0, 1], a[2])


def euler_xyz(angles):
    """Body-fixed X-Y-Z rotation matrix, jax."""
    e = jnp.eye(3, dtype=jnp.result_type(angles))
    return axis_angle(e[0], angles[0]) @ axis_angle(e[1], angles[1]) @ axis_angle(e[2], angles[2])


def safe_norm(v, axis=-1, eps=1e-30):
    """Euclidean norm with a finite gradient at zero (double-where)."""
    sq = jnp.sum(v * v, axis=axis)
    ok = sq > eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


# --- spatial algebra ----------------------------------------------------------------------------

def crm(v):
    """Spatial motion cross product matrix ``v×`` (6x6)."""
    w, u = v[:3], v[3:]
    W, U = skew(w), skew(u)
    Z = jnp.zeros((3, 3), dtype=W.dtype)
    return jnp.block([[W, Z], [U, W]])


def crf(v):
    """Spatial force cross product matrix ``v×*`` = -crm(v)^T."""
    return -crm(v).T


def xform(E, r):
    """6x6 Plücker motion transform ``rot(E) xlt(r)``."""
    Z = jnp.zeros((3, 3), dtype=E.dtype)
    return jnp.block([[E, Z], [-E @ skew(r), E]])


def mcI(m, c, Ic):
    """6x6 spatial inertia of a body of mass ``m``, mass centre ``c`` and inertia ``Ic`` about it."""
    C = skew(c)
    return jnp.block([[Ic + m * C @ C.T, m * C], [m * C.T, m * jnp.eye(3, dtype=Ic.dtype)]])
