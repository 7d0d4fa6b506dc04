"""Prescribed torso motion (sled tests): the torso's translation and rotation as time series.

The torso (T1 and below, the root body) follows a prescribed rigid motion instead of being fixed:
its six coordinates are those of the .osim's ground joint, in its order and meaning,

    spine_tx spine_ty spine_tz   translation of a torso point (m, ground frame; default the
                                 torso's body origin, the ground joint's child frame)
    gndpitch gndroll gndyaw      body-fixed rotations about z, x, y (rad), R = Rz Rx Ry

Each channel is a C2 piecewise cubic in time whose second derivative is piecewise linear between
samples ``t`` and zero outside them (the motion goes on at constant rate before the first and
after the last sample). Given accelerations, the cubic is their exact double integral (from the
initial rates); given displacements or angles, it is their natural cubic spline.

A sled test's channels can be given as such (``build_torso_motion``): a sled pulse
(``sled_acceleration``) with the displacement relative to the sled, in the test's axes and units
(``axes``, ``units``); readings no torso makes (a pulse counted twice, mm read as m, degrees as
radians) are refused.

The dynamics run in the torso's frame: gravity and ground-frame loads are rotated into it, and
the torso's spatial velocity and acceleration enter the dynamics as those of its root
(:func:`neckjax.dynamics.rigid_body.jacobian_dynamics` with ``base_v``, ``base_a``), so the
coordinates ``q`` stay relative to the torso.
"""

from __future__ import annotations

from typing import Annotated, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float
from pydantic import Field

from ..core.schemas import Numbers, Rows, Schema, Vec3, validate
from ..core.spatial import axis_angle

TORSO_COORDINATES = ("spine_tx", "spine_ty", "spine_tz", "gndpitch", "gndroll", "gndyaw")


class TorsoMotion(eqx.Module):
    """Knots of the six torso channels: value, rate and second derivative at each sample time."""

    t: Float[Array, " n_knots"]  # s, increasing
    x: Float[Array, "n_knots 6"]  # m (translations), rad (angles)
    v: Float[Array, "n_knots 6"]  # m/s, rad/s
    a: Float[Array, "n_knots 6"]  # m/s^2, rad/s^2
    point: Float[Array, "3"]  # m, torso frame: the point whose translation the channels give
    # the sled's own translation (m, m/s, m/s^2; ground axes) at the knots, already included in
    # the first three channels (zeros without a sled pulse): positions relative to the sled
    sled: Float[Array, "n_knots 3 3"] | None = None


def rotation(theta):
    """Torso orientation (torso -> ground) of the angles (gndpitch, gndroll, gndyaw): Rz Rx Ry."""
    e = jnp.eye(3, dtype=jnp.result_type(theta))
    return axis_angle(e[2], theta[0]) @ axis_angle(e[0], theta[1]) @ axis_angle(e[1], theta[2])


def _cubic(tk, xk, vk, ak, t):
    """(x, v, a) at ``t`` of the piecewise cubic with knot values, rates and second derivatives."""
    n = tk.shape[0]
    if n == 1:
        dt = t - tk[0]
        return xk[0] + vk[0] * dt, vk[0], jnp.zeros_like(ak[0])
    k = jnp.clip(jnp.searchsorted(tk, t, side="right") - 1, 0, n - 2)
    h = tk[k + 1] - tk[k]
    tau = t - tk[k]  # in [0, h] inside the samples (outside, the ends below apply); no clip, whose
    # derivative in t is 1/2 at a knot
    x0, v0, a0, a1 = xk[k], vk[k], ak[k], ak[k + 1]
    j = (a1 - a0) / h  # jerk of the segment
    x = x0 + v0 * tau + a0 * tau ** 2 / 2 + j * tau ** 3 / 6
    v = v0 + a0 * tau + j * tau ** 2 / 2
    a = a0 + j * tau
    # outside the samples: constant rate from the end knot
    before, after = t < tk[0], t > tk[-1]
    x = jnp.where(before, xk[0] + vk[0] * (t - tk[0]), jnp.where(after, xk[-1] + vk[-1] * (t - tk[-1]), x))
    v = jnp.where(before, vk[0], jnp.where(after, vk[-1], v))
    a = jnp.where(before | after, 0.0, a)
    return x, v, a


def channels(motion: TorsoMotion, t):
    """(x, v, a) of the six channels at time ``t`` (each (6,)): the piecewise cubic of the knots."""
    return _cubic(motion.t, motion.x, motion.v, motion.a, t)


def sled_translation(motion: TorsoMotion, t):
    """(x, v, a) of the sled at time ``t`` (each (3,), ground axes); zeros without a sled pulse."""
    if motion.sled is None:
        z = jnp.zeros(3, dtype=motion.x.dtype)
        return z, z, z
    return _cubic(motion.t, motion.sled[:, 0], motion.sled[:, 1], motion.sled[:, 2], t)


def torso_pose(motion: TorsoMotion | None, t, dtype=None):
    """Orientation R (torso -> ground) and origin (m, ground) of the torso at time ``t``.

    Ground is the torso's frame at rest: with zero channels the torso origin is at the ground
    origin, and the channels' translation moves ``point`` from its rest position ``point``.
    """
    if motion is None:
        return jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype=dtype)
    x, _, _ = channels(motion, t)
    R = rotation(x[3:])
    return R, motion.point + x[:3] - R @ motion.point


def base_motion(motion: TorsoMotion, t):
    """The torso at time ``t``: orientation R (torso -> ground) and its spatial velocity and
    acceleration (angular; linear of the torso origin), in torso coordinates (Featherstone's
    spatial acceleration: the time derivative of the body-coordinate velocity)."""
    x, v, a = channels(motion, t)
    theta, theta_d, theta_dd = x[3:], v[3:], a[3:]

    def omega_body(th, thd):
        R, Rd = jax.jvp(rotation, (th,), (thd,))
        W = R.T @ Rd
        return jnp.stack([W[2, 1], W[0, 2], W[1, 0]])

    R = rotation(theta)
    w, w_d = jax.jvp(omega_body, (theta, theta_d), (theta_d, theta_dd))
    r = motion.point
    v_P = R.T @ v[:3]  # velocity of the point, torso coordinates
    a_P = R.T @ a[:3] - jnp.cross(w, v_P)  # its spatial acceleration (linear part)
    v_base = jnp.concatenate([w, v_P - jnp.cross(w, r)])
    a_base = jnp.concatenate([w_d, a_P - jnp.cross(w_d, r)])
    return R, v_base, a_base


def _from_accelerations(t, acc, v0):
    """Knots of the exact double integral of piecewise-linear accelerations (x(t0) = 0)."""
    n = t.size
    x, v = np.zeros_like(acc), np.zeros_like(acc)
    v[0] = v0
    for k in range(n - 1):
        h = t[k + 1] - t[k]
        v[k + 1] = v[k] + h * (acc[k] + acc[k + 1]) / 2
        x[k + 1] = x[k] + v[k] * h + h ** 2 * (2 * acc[k] + acc[k + 1]) / 6
    return x, v, acc.copy()


def _from_values(t, val):
    """Knots of the natural cubic spline through the samples."""
    if t.size == 1:
        return val.copy(), np.zeros_like(val), np.zeros_like(val)
    from scipy.interpolate import CubicSpline

    s = CubicSpline(t, val, axis=0, bc_type="natural")
    return val.copy(), s(t, 1), s(t, 2)


# Axes a sled test's channels may be given in: rows [X, Y, Z] (and rotations about X, Y, Z), as
# the model's axes of each (a signed permutation: model vector = P @ sled-axes vector).
AXES = {
    "model": np.eye(3),  # x anterior, y superior, z right (OpenSim)
    # X forward, Y left, Z up (the NBDL data): model x = X, y = Z, z = -Y
    "x-forward-y-left-z-up": np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]),
    # SAE J211: X forward, Y right, Z down: model x = X, y = -Z, z = Y
    "sae-j211": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
}
UNITS = {"time": {"s": 1.0, "ms": 1e-3}, "length": {"m": 1.0, "mm": 1e-3},
         "angle": {"rad": 1.0, "deg": np.pi / 180},
         "acceleration": {"m/s^2": 1.0, "g": 9.80665}}
# Readings no sled test's torso makes, refused as wrong units (a value in mm read as m, degrees
# read as radians, g read as mm/s^2):
MAX_RELATIVE_DISPLACEMENT = 1.0  # m, torso point relative to the sled
MAX_ANGLE = np.pi  # rad, torso rotation from upright
MAX_ACCELERATION = 5000.0  # m/s^2 (about 510 g)



class TorsoUnits(Schema):
    """Units of a torso motion's series (SI by default)."""

    time: Literal[tuple(UNITS["time"])] = Field("s", description="Unit of t.")
    length: Literal[tuple(UNITS["length"])] = Field("m", description="Unit of displacement, velocity "
                                                    "(per time unit) and point.")
    angle: Literal[tuple(UNITS["angle"])] = Field("rad", description="Unit of rotation, angular_velocity and "
                                                  "angular_acceleration (per time unit, squared).")
    acceleration: Literal[tuple(UNITS["acceleration"])] = Field("m/s^2", description="Unit of acceleration and "
                                                                "sled_acceleration.")


class TorsoSpec(Schema):
    """A prescribed torso motion (sled tests): translation and rotation of the torso as time series,
    one [x, y, z] row per time in each series. Either part may be left out. Outside the samples the
    torso moves on at constant rates."""

    t: Annotated[Numbers, Field(min_length=1)] = Field(description="Sample times (s), increasing.")
    acceleration: Rows = Field(None, description="Translation as accelerations (m/s^2, ground frame; linear "
                               "between samples, zero outside them), integrated exactly twice from velocity. "
                               "Not with displacement or sled_acceleration.")
    displacement: Rows = Field(None, description="Translation as displacements (m; their natural cubic spline); "
                               "relative to the sled when sled_acceleration is given.")
    velocity: Vec3 = Field(None, description="Rate of the translation at t[0] (m/s; with acceleration only), "
                           "default [0, 0, 0].")
    angular_acceleration: Rows = Field(None, description="Rotation as second derivatives of the three angles "
                                       "(rad/s^2), from angular_velocity, upright at t[0]. Not with rotation.")
    rotation: Rows = Field(None, description="Rotation as the three angles from upright (rad; their natural "
                           "cubic spline).")
    angular_velocity: Vec3 = Field(None, description="Rates of the angles at t[0] (rad/s; with "
                                   "angular_acceleration only), default [0, 0, 0].")
    point: Vec3 = Field([0.0, 0.0, 0.0], description="The point whose translation is given (m, the model's torso "
                        "frame). The T1-C7 joint centre is [-0.0475, 0.3613, 0].")
    sled_acceleration: Rows = Field(None, description="The sled pulse (inertial): the torso moves with the sled "
                                    "plus displacement.")
    axes: Literal[tuple(AXES)] = Field("model", description="What a row's X, Y, Z are: the model's axes (x "
                                       "anterior, y superior, z right), X forward Y left Z up (the NBDL data) or "
                                       "SAE J211 (X forward, Y right, Z down); rotations are about those axes.")
    units: TorsoUnits = Field(default_factory=TorsoUnits, description="Units of the series (SI by default).")



def build_torso_motion(spec: dict, where: str = "scenario", dtype=None) -> TorsoMotion:
    """Validate a scenario's ``"torso"`` object and build its :class:`TorsoMotion`.

    Fields: ``t`` (increasing); translation as ``acceleration`` (inertial) or ``displacement``
    (ground frame; relative to the sled when ``sled_acceleration`` is given), of ``point`` ([x, y,
    z] m in the model's torso frame, default [0, 0, 0], the torso origin); ``sled_acceleration``:
    the sled pulse (inertial; the torso moves with the sled plus ``displacement``); rotation as
    ``angular_acceleration`` or ``rotation``: second derivatives or values of the torso's rotation
    angles from upright; ``velocity`` / ``angular_velocity`` ([3], rates at t[0], with
    accelerations only; default 0). One row of 3 per time. ``axes``: what a row's X, Y, Z are
    (:data:`AXES`; rotations are about those axes, carried to the model's z, x, y and composed
    R = Rz Rx Ry there); ``units``: of time, length, angle, acceleration (:data:`UNITS`; SI by
    default). Missing translation or rotation: none.
    """
    # the given series, the defaults of the rest (point, axes, units)
    spec = {k: v for k, v in validate(TorsoSpec, spec, where, "torso").model_dump().items() if v is not None}
    P = AXES[spec["axes"]]
    factor = {k: UNITS[k][u] for k, u in spec["units"].items()}
    f_t, f_l, f_a, f_acc = factor["time"], factor["length"], factor["angle"], factor["acceleration"]
    t = np.asarray(spec["t"], dtype=float) * f_t
    if np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0)) + 1
        raise ValueError(f"{where}: torso.t must be increasing (sample {i}: {t[i]} after {t[i - 1]})")
    if "sled_acceleration" in spec and "acceleration" in spec:
        raise ValueError(f"{where}: torso: give sled_acceleration with a displacement relative to the sled, or the "
                         "inertial acceleration (which already holds the sled pulse), not both")
    # scale of each series to SI: (translation, rotation) x (values, rates, second derivatives)
    scales = {"acceleration": f_acc, "displacement": f_l, "velocity": f_l / f_t, "sled_acceleration": f_acc,
              "angular_acceleration": f_a / f_t ** 2, "rotation": f_a, "angular_velocity": f_a / f_t}

    def series(key):
        arr = np.asarray(spec[key], dtype=float)
        if arr.shape[0] != t.size:
            raise ValueError(f"{where}: torso.{key} must hold one [x, y, z] per time ({t.size}), got {arr.shape[0]}")
        return (arr * scales[key]) @ P.T

    parts = []
    for acc_key, val_key, rate_key in (("acceleration", "displacement", "velocity"),
                                       ("angular_acceleration", "rotation", "angular_velocity")):
        if acc_key in spec and val_key in spec:
            raise ValueError(f"{where}: torso: give {acc_key} or {val_key}, not both")
        if rate_key in spec and acc_key not in spec:
            raise ValueError(f"{where}: torso.{rate_key} goes with torso.{acc_key} (a spline of "
                             f"{val_key} sets its own rates)")
        if acc_key in spec:
            v0 = np.asarray(spec.get(rate_key, [0.0, 0.0, 0.0]), dtype=float)
            parts.append(_from_accelerations(t, series(acc_key), P @ (v0 * scales[rate_key])))
        elif val_key in spec:
            parts.append(_from_values(t, series(val_key)))
        else:
            z = np.zeros((t.size, 3))
            parts.append((z, z, z))
    if spec["axes"] != "model":  # rows: angles about X, Y, Z, now about the model's x, y, z -> (gndpitch, gndroll,
        # gndyaw) about z, x, y. In the model's axes the rows are the ground joint's coordinates themselves.
        parts[1] = tuple(p[:, [2, 0, 1]] for p in parts[1])
    if "sled_acceleration" in spec:
        sled = _from_accelerations(t, series("sled_acceleration"), np.zeros(3))
        if np.abs(parts[0][0]).max() > MAX_RELATIVE_DISPLACEMENT:
            raise ValueError(f"{where}: torso.displacement relative to the sled reaches "
                             f"{np.abs(parts[0][0]).max():.3g} m (over {MAX_RELATIVE_DISPLACEMENT} m): wrong units? "
                             "(torso.units.length: \"mm\")")
        parts[0] = tuple(a + b for a, b in zip(parts[0], sled))
    else:
        sled = (np.zeros((t.size, 3)),) * 3
    if np.abs(parts[1][0]).max() > MAX_ANGLE:
        raise ValueError(f"{where}: torso rotation reaches {np.abs(parts[1][0]).max():.3g} rad (over 180 deg): "
                         "degrees read as radians? (torso.units.angle: \"deg\")")
    for name, arr in (("acceleration", parts[0][2]), ("angular_acceleration", parts[1][2])):
        if name == "acceleration" and np.abs(arr).max() > MAX_ACCELERATION:
            raise ValueError(f"{where}: torso acceleration reaches {np.abs(arr).max():.3g} m/s^2 (over "
                             f"{MAX_ACCELERATION:g}): wrong units? (torso.units.acceleration: \"g\")")
    point = np.asarray(spec["point"], dtype=float)
    if np.abs(point).max() > 1.0:
        raise ValueError(f"{where}: torso.point is in metres in the model's torso frame, got {point.tolist()}")

    def f(x):
        return jnp.asarray(x, dtype=dtype)

    return TorsoMotion(t=f(t), x=f(np.hstack([parts[0][0], parts[1][0]])), v=f(np.hstack([parts[0][1], parts[1][1]])),
                       a=f(np.hstack([parts[0][2], parts[1][2]])), point=f(point), sled=f(np.stack(sled, axis=1)))


# --- free torso (6 DOF) -------------------------------------------------------------------------
# State of a free torso, 13 numbers: origin position p (3, m, ground), unit quaternion (w, x, y, z)
# of the orientation (torso -> ground), spatial velocity in torso coordinates: angular velocity
# (3, rad/s) and velocity of the origin (3, m/s).


def quaternion_rotation(qt):
    """Rotation matrix of a (normalised here) quaternion (w, x, y, z)."""
    w, x, y, z = qt / jnp.sqrt(jnp.sum(qt * qt))
    return jnp.stack([jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
                      jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
                      jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])])


def rotation_quaternion(R):
    """Unit quaternion (w, x, y, z) of a rotation matrix (numpy; Shepperd's method)."""
    R = np.asarray(R, float)
    tr = np.trace(R)
    k = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if k == 0:
        w = np.sqrt(1 + tr) / 2
        q = [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]
    else:
        i, j, n = k - 1, k % 3, (k + 1) % 3
        s = np.sqrt(1 + R[i, i] - R[j, j] - R[n, n]) * 2
        q = [0.0] * 4
        q[0] = (R[n, j] - R[j, n]) / s
        q[1 + i] = s / 4
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + n] = (R[n, i] + R[i, n]) / s
    q = np.asarray(q)
    return q if q[0] >= 0 else -q


def angles(R):
    """(gndpitch, gndroll, gndyaw) of a torso orientation R = Rz Rx Ry (|gndroll| < 90 deg)."""
    return jnp.stack([jnp.arctan2(-R[0, 1], R[1, 1]), jnp.arcsin(jnp.clip(R[2, 1], -1.0, 1.0)),
                      jnp.arctan2(-R[2, 0], R[2, 2])])


def _omega_body(theta, theta_d):
    R, Rd = jax.jvp(rotation, (theta,), (theta_d,))
    W = R.T @ Rd
    return jnp.stack([W[2, 1], W[0, 2], W[1, 0]])


def free_initial_state(values, rates):
    """The 13-number free-torso state of the torso coordinates (``TORSO_COORDINATES`` order) and
    their rates: ground position and angles, their time derivatives."""
    values, rates = jnp.asarray(values), jnp.asarray(rates)
    R = rotation(values[3:])
    qt = jnp.asarray(rotation_quaternion(np.asarray(R)), dtype=values.dtype)
    w = _omega_body(values[3:], rates[3:])
    return jnp.concatenate([values[:3], qt, w, R.T @ rates[:3]])


def free_derivative(state, base_a):
    """d state / dt of a free torso with spatial acceleration ``base_a`` (torso coordinates).

    p' = R v, quaternion' = q (0, w) / 2, and the body-coordinate velocity's derivative is the
    spatial acceleration (Featherstone)."""
    qt, w, v = state[3:7], state[7:10], state[10:13]
    R = quaternion_rotation(qt)
    s, x = qt[0], qt[1:]
    q_dot = 0.5 * jnp.concatenate([-(x @ w)[None], s * w + jnp.cross(x, w)])
    return jnp.concatenate([R @ v, q_dot, base_a])


def free_coordinates(state):
    """Torso coordinates and their rates (each (6,), ``TORSO_COORDINATES`` order) of a free-torso
    state: ground position and angles (gndpitch gndroll gndyaw), their time derivatives."""
    R = quaternion_rotation(state[3:7])
    th = angles(R)
    E = jax.jacfwd(lambda thd: _omega_body(th, thd))(jnp.zeros(3, dtype=state.dtype))
    return (jnp.concatenate([state[:3], th]),
            jnp.concatenate([R @ state[10:13], jnp.linalg.solve(E, state[7:10])]))


def base_wrench(o, W):
    """Total wrench about the torso origin (moment; force) of body wrenches ``W`` (n_bodies, 6;
    moment about each body origin ``o``; force), all in torso coordinates."""
    return jnp.concatenate([jnp.sum(W[:, :3] + jnp.cross(o, W[:, 3:]), axis=0), jnp.sum(W[:, 3:], axis=0)])


def torso_table(table, states):
    """Append a free torso's coordinates (``TORSO_COORDINATES``: m, rad) and ``<name>_speed``
    (m/s, rad/s) to a trajectory table, from its states (n_out, 13)."""
    x, v = jax.vmap(free_coordinates)(jnp.asarray(states))
    x, v = np.asarray(x), np.asarray(v)
    table = table.copy()
    for k, n in enumerate(TORSO_COORDINATES):
        table[n] = x[:, k]
    for k, n in enumerate(TORSO_COORDINATES):
        table[f"{n}_speed"] = v[:, k]
    return table
