"""The head-neck model as one pytree: static topology + array parameters.

``load_model()`` builds the paper's 20-DOF model from its parameter tables (packaged in ``neckjax/data/params/``):

- bodies ``spine`` (the torso: T1 and below, with ribcage, scapulae and clavicles welded to it;
  fixed to ground), ``cerv7`` ... ``cerv1``, ``skull`` (jaw welded);
- joints of the .osim, each up to three rotations composed body-fixed in the SpatialTransform
  order (rotation1, rotation2, rotation3), the angle of each axis the .osim's linear function of
  its coordinate (``angle = slope * q``); no couplers;
- the coordinates ``pitch1 roll1 aux1jnt_r1 aux1jnt_r2`` locked at zero, so that C2-C1 turns about
  ``yaw1`` only and C1-skull about ``aux1jnt_r3`` only: 20 degrees of freedom.

Array fields are traced (differentiable, vmappable); names, parent indices and index maps are
static tuples, so two models of equal topology share one compilation.
"""

from __future__ import annotations

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..core import units
from ..core.spatial import np_euler_xyz
from ..params.tables import load_params

LOCKED_20DOF = ("pitch1", "roll1", "aux1jnt_r1", "aux1jnt_r2")
LIGAMENT_GROUPS = ("ALL", "PLL", "LF", "CL", "ISL", "LN", "AF", "CLT", "AL", "API", "TM")


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check(cond, msg):
    if not bool(np.all(cond)):
        raise ValueError(msg)


class Bodies(eqx.Module):
    """Mass properties of the bodies (index 0 is the root, the torso), in body frames."""

    mass: Float[Array, " n_bodies"]  # kg
    com: Float[Array, "n_bodies 3"]  # m
    inertia: Float[Array, "n_bodies 3 3"]  # kg m^2 about the mass centre

    def __check_init__(self):
        if _concrete(self.mass):
            _check(np.asarray(self.mass)[1:] > 0, f"body masses must be positive, got {np.asarray(self.mass)}")
            I = np.asarray(self.inertia)
            _check(np.allclose(I, np.swapaxes(I, -1, -2)), "inertia matrices must be symmetric")
            _check(np.all(np.diagonal(I, axis1=-2, axis2=-1)[1:] > 0), "principal inertias must be positive")


class Joints(eqx.Module):
    """One joint per moving body (``body i`` hangs on ``parent[i]`` through joint ``i - 1``).

    X_ground_child = X_ground_parent * X(parent frame) * R1(q) R2(q) R3(q) * X(child frame)^-1
    """

    parent_R: Float[Array, "n_joints 3 3"]  # joint frame F in the parent body
    parent_p: Float[Array, "n_joints 3"]  # m
    child_R: Float[Array, "n_joints 3 3"]  # joint frame M in the child body
    child_p: Float[Array, "n_joints 3"]  # m
    axis: Float[Array, "n_joints 3 3"]  # rotation axes (rows, unit), in the rotating frame
    slope: Float[Array, "n_joints 3"]  # rad of joint angle per unit of coordinate

    def __check_init__(self):
        if _concrete(self.axis):
            n = np.linalg.norm(np.asarray(self.axis), axis=-1)
            _check(np.allclose(n, 1.0), f"joint axes must be unit vectors, norms {n}")


class Muscles(eqx.Module):
    """Muscle parameters (one entry per muscle) and path points (flattened over all muscles)."""

    max_isometric_force: Float[Array, " n_muscles"]  # N
    optimal_fiber_length: Float[Array, " n_muscles"]  # m
    tendon_slack_length: Float[Array, " n_muscles"]  # m
    pennation_angle_at_optimal: Float[Array, " n_muscles"]  # rad
    points: Float[Array, "n_points 3"]  # m, in the frame of ``Topology.point_body``
    # factors on the scenario's activations (scale keys ``activation``, ``reflex``); 1 as built
    activation_factor: Float[Array, " n_muscles"]  # on the baseline activation
    reflex_factor: Float[Array, " n_muscles"]  # on the reflex activation (scenario ``reflex``)

    def __check_init__(self):
        if _concrete(self.max_isometric_force):
            for name in ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length"):
                v = np.asarray(getattr(self, name))
                _check(v > 0, f"muscle {name} must be positive, got min {v.min()}")
            a = np.asarray(self.pennation_angle_at_optimal)
            _check((a >= 0) & (a < np.pi / 2), "pennation angles must be in [0, pi/2)")


class Ligaments(eqx.Module):
    """Ligament elements, paper eq. 1-4; parameters in SI."""

    p1: Float[Array, "n_ligaments 3"]  # m, attachment on body1
    p2: Float[Array, "n_ligaments 3"]  # m, attachment on body2
    rest_length: Float[Array, " n_ligaments"]  # m (l0)
    area: Float[Array, " n_ligaments"]  # m^2
    toe_strain: Float[Array, " n_ligaments"]  # 1
    E_toe: Float[Array, " n_ligaments"]  # Pa
    E_lin: Float[Array, " n_ligaments"]  # Pa
    m_rate: Float[Array, " n_ligaments"]  # 1

    def __check_init__(self):
        if _concrete(self.area):
            for name in ("rest_length", "area", "toe_strain", "E_toe", "E_lin"):
                v = np.asarray(getattr(self, name))
                _check(v > 0, f"ligament {name} must be positive, got min {v.min() if v.size else None}")
            _check(np.asarray(self.m_rate) >= 0, "ligament m_rate must not be negative")


class Bushings(eqx.Module):
    """Rotational BushingForces between body frames (OpenSim ``BushingForce``)."""

    stiffness: Float[Array, "n_bushings 3"]  # N m / rad about x, y, z
    damping: Float[Array, "n_bushings 3"]  # N m s / rad

    def __check_init__(self):
        if _concrete(self.stiffness):
            _check(np.asarray(self.stiffness) >= 0, "bushing stiffness must not be negative")
            _check(np.asarray(self.damping) >= 0, "bushing damping must not be negative")


class Topology(eqx.Module):
    """Everything static: names, tree, index maps. Hashable (tuples only)."""

    body_names: tuple[str, ...]
    parent: tuple[int, ...]  # parent body of each body; -1 for the root
    joint_names: tuple[str, ...]  # joint i-1 moves body i
    axis_dof: tuple[tuple[int, int, int], ...]  # per joint, the dof index of each axis; -1 locked
    coordinate_names: tuple[str, ...]  # the free coordinates, in dof order
    muscle_names: tuple[str, ...]
    muscle_groups: tuple[str, ...]
    point_body: tuple[int, ...]  # body of each muscle path point
    point_muscle: tuple[int, ...]  # muscle of each path point (points of a muscle are contiguous)
    ligament_names: tuple[str, ...]
    ligament_groups: tuple[str, ...]
    ligament_bodies: tuple[tuple[int, int], ...]
    bushing_names: tuple[str, ...]
    bushing_bodies: tuple[tuple[int, int], ...]

    @property
    def n_dof(self) -> int:
        return len(self.coordinate_names)

    @property
    def segments(self) -> tuple[tuple[int, int], ...]:
        """Consecutive path-point pairs (a, b) of the same muscle."""
        pm = self.point_muscle
        return tuple((i, i + 1) for i in range(len(pm) - 1) if pm[i] == pm[i + 1])

    def body_index(self, name: str) -> int:
        try:
            return self.body_names.index(name)
        except ValueError:
            raise ValueError(f"unknown body {name!r}; bodies: {', '.join(self.body_names)}") from None

    def coordinate_index(self, name: str) -> int:
        try:
            return self.coordinate_names.index(name)
        except ValueError:
            raise ValueError(f"unknown coordinate {name!r}; coordinates: {', '.join(self.coordinate_names)}") from None

    def muscle_index(self, name: str) -> int:
        try:
            return self.muscle_names.index(name)
        except ValueError:
            raise ValueError(f"unknown muscle {name!r}") from None


class Model(eqx.Module):
    """The head-neck model: one pytree of arrays with its static topology."""

    bodies: Bodies
    joints: Joints
    muscles: Muscles
    ligaments: Ligaments
    bushings: Bushings
    gravity: Float[Array, "3"]  # m/s^2, ground frame
    topology: Topology = eqx.field(static=True)

    def __check_init__(self):
        t = self.topology
        nb = len(t.body_names)
        if _concrete(self.bodies.mass):
            _check(np.shape(self.bodies.mass) == (nb,), "bodies.mass has the wrong length")
            _check(np.shape(self.joints.axis)[0] == nb - 1, "one joint per moving body is required")
            _check(np.shape(self.muscles.max_isometric_force) == (len(t.muscle_names),), "muscle arrays mismatch")
            _check(np.shape(self.muscles.points)[0] == len(t.point_body), "path point arrays mismatch")
            _check(np.shape(self.ligaments.area) == (len(t.ligament_names),), "ligament arrays mismatch")
        for i, p in enumerate(t.parent):
            _check(p < i, f"body {t.body_names[i]!r}: parents must come before children")


def _require(df, col, values, what, path):
    known = set(df[col])
    bad = [v for v in values if v not in known]
    if bad:
        raise ValueError(f"{path}: unknown {what} {bad}")


def build_model(tables: dict, locked: tuple[str, ...] = LOCKED_20DOF, dtype=None) -> Model:
    """Build and validate a :class:`Model` from the parameter tables (see :func:`neckjax.params.tables.load_params`)."""
    f = (lambda x: jnp.asarray(np.asarray(x, dtype=np.float64), dtype=dtype)) if dtype else (
        lambda x: jnp.asarray(np.asarray(x, dtype=np.float64)))
    bodies_df, joints_df, coords_df = tables["bodies"], tables["joints"], tables["coordinates"]

    # tree: the root is the child of the ground joint; then joints in file order (parents first)
    root_rows = joints_df[joints_df["parent_body"] == "ground"]
    if len(root_rows) != 1:
        raise ValueError("joints table: exactly one joint must have parent_body 'ground'")
    body_names = [root_rows.iloc[0]["child_body"]]
    jrows = []
    pending = [r for r in joints_df.to_dict("records") if r["parent_body"] != "ground"]
    while pending:
        ready = [r for r in pending if r["parent_body"] in body_names]
        if not ready:
            raise ValueError(f"joints table: bodies {[r['child_body'] for r in pending]} are not connected to the root")
        for r in ready:
            body_names.append(r["child_body"])
            jrows.append(r)
        pending = [r for r in pending if r not in ready]
    parent = (-1,) + tuple(body_names.index(r["parent_body"]) for r in jrows)
    missing = [b for b in body_names if b not in set(bodies_df["body"])]
    if missing:
        raise ValueError(f"bodies table: no row for bodies {missing}")
    # coordinates: rotation axes of the moving joints, in table order; locked ones dropped
    axis_dof, axes, slopes, names = [], [], [], []
    all_coords = set(coords_df["coordinate"])
    bad_lock = [c for c in locked if c not in all_coords]
    if bad_lock:
        raise ValueError(f"unknown coordinate(s) to lock: {bad_lock}")
    for r in jrows:
        rows = coords_df[(coords_df["joint"] == r["joint"])]
        if (rows["kind"] != "rotation").any():
            raise ValueError(f"joint {r['joint']!r}: translational coordinates are not supported")
        if len(rows) > 3:
            raise ValueError(f"joint {r['joint']!r}: at most three rotation axes")
        dofs, ax, sl = [], [], []
        for _, c in rows.iterrows():
            a = np.array([c["axis_x"], c["axis_y"], c["axis_z"]], float)
            if np.linalg.norm(a) == 0:
                raise ValueError(f"coordinates table: joint {r['joint']!r} axis of {c['coordinate']!r} is zero")
            ax.append(a / np.linalg.norm(a))
            sl.append(c["slope"])
            if c["coordinate"] in locked:
                dofs.append(-1)
            else:
                if c["coordinate"] in names:
                    raise ValueError(f"coordinate {c['coordinate']!r} drives more than one axis")
                dofs.append(len(names))
                names.append(c["coordinate"])
        while len(dofs) < 3:  # pad with locked identity rotations
            dofs.append(-1)
            ax.append(np.eye(3)[len(ax)])
            sl.append(0.0)
        axis_dof.append(tuple(dofs))
        axes.append(ax)
        slopes.append(sl)

    def frame(r, side):
        R = np_euler_xyz([r[f"{side}_rx_rad"], r[f"{side}_ry_rad"], r[f"{side}_rz_rad"]])
        p = np.array([r[f"{side}_x_m"], r[f"{side}_y_m"], r[f"{side}_z_m"]])
        return R, p

    pf = [frame(r, "parent") for r in jrows]
    cf = [frame(r, "child") for r in jrows]
    root = root_rows.iloc[0]
    if any(abs(root[f"{s}_{c}"]) > 0 for s in ("parent", "child") for c in ("x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad")):
        raise ValueError("the ground joint must have identity frames (the torso is fixed at the origin)")
    joints = Joints(parent_R=f([R for R, _ in pf]), parent_p=f([p for _, p in pf]),
                    child_R=f([R for R, _ in cf]), child_p=f([p for _, p in cf]),
                    axis=f(axes), slope=f(slopes))

    b = bodies_df.set_index("body").loc[body_names]
    inertia = np.stack([[[r.Ixx_kgm2, r.Ixy_kgm2, r.Ixz_kgm2], [r.Ixy_kgm2, r.Iyy_kgm2, r.Iyz_kgm2],
                         [r.Ixz_kgm2, r.Iyz_kgm2, r.Izz_kgm2]] for r in b.itertuples()])
    bodies = Bodies(mass=f(b["mass_kg"].values), com=f(b[["com_x_m", "com_y_m", "com_z_m"]].values), inertia=f(inertia))

    def body_idx(name, where):
        if name not in body_names:
            raise ValueError(f"{where}: unknown body {name!r}; bodies: {', '.join(body_names)}")
        return body_names.index(name)

    mus, pts = tables["muscles"], tables["muscle_path_points"]
    _require(mus, "muscle", list(dict.fromkeys(pts["muscle"])), "muscle(s) in muscle_path_points", "muscles table")
    point_body, point_muscle, points = [], [], []
    for k, m in enumerate(mus["muscle"]):
        mp = pts[pts["muscle"] == m].sort_values("point")
        if len(mp) < 2:
            raise ValueError(f"muscle_path_points table: muscle {m!r} needs at least two points")
        for r in mp.itertuples():
            point_body.append(body_idx(r.body, f"muscle_path_points table, muscle {m!r}"))
            point_muscle.append(k)
            points.append([r.x_m, r.y_m, r.z_m])
    muscles = Muscles(max_isometric_force=f(mus["max_isometric_force_N"].values),
                      optimal_fiber_length=f(mus["optimal_fiber_length_m"].values),
                      tendon_slack_length=f(mus["tendon_slack_length_m"].values),
                      pennation_angle_at_optimal=f(mus["pennation_angle_at_optimal_rad"].values),
                      points=f(points), activation_factor=f(np.ones(len(mus))),
                      reflex_factor=f(np.ones(len(mus))))

    lig = tables["ligaments"]
    bad_groups = sorted(set(lig["group"]) - set(LIGAMENT_GROUPS))
    if bad_groups:
        raise ValueError(f"ligaments table: unknown ligament group(s) {bad_groups}; groups: {LIGAMENT_GROUPS}")
    ligaments = Ligaments(
        p1=f(lig[["x1_m", "y1_m", "z1_m"]].values), p2=f(lig[["x2_m", "y2_m", "z2_m"]].values),
        rest_length=f(lig["rest_length_mm"].values * units.MM), area=f(lig["area_mm2"].values * units.MM2),
        toe_strain=f(lig["toe_strain"].values), E_toe=f(lig["E_toe_MPa"].values * units.MPA),
        E_lin=f(lig["E_lin_MPa"].values * units.MPA), m_rate=f(lig["m_rate"].values))

    bus = tables["bushings"]
    bushings = Bushings(stiffness=f(bus[[f"k_{c}_Nm_per_rad" for c in "xyz"]].values),
                        damping=f(bus[[f"d_{c}_Nms_per_rad" for c in "xyz"]].values))

    topology = Topology(
        body_names=tuple(body_names), parent=parent, joint_names=tuple(r["joint"] for r in jrows),
        axis_dof=tuple(axis_dof), coordinate_names=tuple(names),
        muscle_names=tuple(mus["muscle"]), muscle_groups=tuple(mus["group"]),
        point_body=tuple(point_body), point_muscle=tuple(point_muscle),
        ligament_names=tuple(lig["ligament"]), ligament_groups=tuple(lig["group"]),
        ligament_bodies=tuple((body_idx(r.body1, f"ligaments table, {r.ligament}"),
                               body_idx(r.body2, f"ligaments table, {r.ligament}")) for r in lig.itertuples()),
        bushing_names=tuple(bus["bushing"]),
        bushing_bodies=tuple((body_idx(r.frame1, f"bushings table, {r.bushing}"),
                              body_idx(r.frame2, f"bushings table, {r.bushing}")) for r in bus.itertuples()),
    )
    return Model(bodies=bodies, joints=joints, muscles=muscles, ligaments=ligaments, bushings=bushings,
                 gravity=f([0.0, -units.GRAVITY, 0.0]), topology=topology)


def load_model(params_dir: str | Path | None = None, *, inertias: str = "table_s1",
               locked: tuple[str, ...] = LOCKED_20DOF, dtype=None) -> Model:
    """Load the paper's 20-DOF head-neck model from its parameter tables.

    Args:
        params_dir: directory of the parameter tables (the packaged ``neckjax/data/params/`` by default).
        inertias: ``"table_s1"`` (masses and inertias of the paper's Table S1, the default) or
            ``"osim"`` (the .osim's own, with the non-physical vertebral inertias).
        locked: coordinates locked at zero (the paper's 20-DOF variant by default).
        dtype: array dtype (default: jax's default float, float64 when x64 is enabled).
    """
    if inertias not in ("table_s1", "osim"):
        raise ValueError(f"inertias must be 'table_s1' or 'osim', got {inertias!r}")
    tables = load_params(params_dir, bodies="bodies" if inertias == "table_s1" else "bodies_osim")
    return build_model(tables, locked=locked, dtype=dtype)


# --- multiplicative parameter scaling (scenario "scale", fitter KEYS) ---------------------------
# key parameter -> (component, field, element kind)
SCALE_PARAMETERS = {
    "E_toe": ("ligaments", "E_toe", "ligament"),
    "E_lin": ("ligaments", "E_lin", "ligament"),
    "toe_strain": ("ligaments", "toe_strain", "ligament"),
    "rest_length": ("ligaments", "rest_length", "ligament"),
    "area": ("ligaments", "area", "ligament"),
    "m_rate": ("ligaments", "m_rate", "ligament"),
    "F0": ("muscles", "max_isometric_force", "muscle"),
    "l_opt": ("muscles", "optimal_fiber_length", "muscle"),
    "l_ts": ("muscles", "tendon_slack_length", "muscle"),
    "activation": ("muscles", "activation_factor", "muscle"),
    "reflex": ("muscles", "reflex_factor", "muscle"),
    "bushing_k": ("bushings", "stiffness", "bushing"),
    "bushing_d": ("bushings", "damping", "bushing"),
}


def scale_mask(model: Model, key: str) -> tuple[tuple[str, str], np.ndarray]:
    """Resolve a scale key ``<parameter>`` or ``<parameter>:<group or element>``.

    Returns ``((component, field), mask)`` with mask (n_elements,) of 0/1. ValueError on a bad key.
    """
    t = model.topology
    param, _, target = key.partition(":")
    if param not in SCALE_PARAMETERS:
        raise ValueError(f"unknown scale key {key!r}: parameter {param!r} is not one of "
                         f"{', '.join(SCALE_PARAMETERS)}")
    comp, field, kind = SCALE_PARAMETERS[param]
    names, groups = {"ligament": (t.ligament_names, t.ligament_groups),
                     "muscle": (t.muscle_names, t.muscle_groups),
                     "bushing": (t.bushing_names, t.bushing_names)}[kind]
    if not target:
        mask = np.ones(len(names))
    elif target in groups:
        mask = np.array([g == target for g in groups], float)
    elif target in names:
        mask = np.array([n == target for n in names], float)
    else:
        raise ValueError(f"unknown scale key {key!r}: {target!r} is no {kind} group or {kind} of the model")
    return (comp, field), mask


def scale_model(model: Model, scale: dict) -> Model:
    """Multiply model parameters by factors ``{key: factor}`` (differentiable in the factors).

    Keys are ``<parameter>`` (all elements) or ``<parameter>:<group>`` / ``<parameter>:<element>``
    (see ``SCALE_PARAMETERS``); several keys on the same parameter multiply.
    """
    for key, factor in scale.items():
        (comp, field), mask = scale_mask(model, key)
        if _concrete(factor):
            f = np.asarray(factor, float)
            if f.shape != () or not np.isfinite(f) or f <= 0:
                raise ValueError(f"scale factor of {key!r} must be a positive number, got {factor!r}")
        old = getattr(getattr(model, comp), field)
        m = jnp.asarray(mask, dtype=old.dtype).reshape((-1,) + (1,) * (old.ndim - 1))
        new = old * (1.0 + m * (jnp.asarray(factor, dtype=old.dtype) - 1.0))
        model = eqx.tree_at(lambda mdl, c=comp, fl=field: getattr(getattr(mdl, c), fl), model, new)
    return model
