"""The OpenSim twin: the same model variant built in OpenSim 4.6, for cross-checks.

Needs the ``opensim`` extra (``pip install "neckjax[opensim]"``); neckjax never imports it at run
time. The twin follows DESIGN.md, "Checking against OpenSim": the source .osim with its
couplers removed, ``pitch1 roll1 aux1jnt_r1 aux1jnt_r2`` (and the ground joint) locked at 0,
the masses and inertias of the chosen bodies table set, coordinate clamping off.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..model.build import LOCKED_20DOF
from ..params.resources import DEFAULT_OSIM  # noqa: F401  (the packaged source .osim)
from ..params.tables import PARAMS_DIR, read_table


def opensim_module():
    try:
        import opensim
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the OpenSim twin needs the opensim extra: pip install 'neckjax[opensim]'") from e
    opensim.Logger.setLevelString("error")
    return opensim


def build_twin(osim_path: str | Path = DEFAULT_OSIM, bodies_csv: str | Path | None = PARAMS_DIR / "bodies.csv",
               locked: tuple[str, ...] = LOCKED_20DOF, keep_couplers: bool = False):
    """Return ``(model, state)`` of the OpenSim twin, system initialised, all coordinates at 0."""
    osim = opensim_module()
    m = osim.Model(str(osim_path))
    if not keep_couplers:
        cs = m.getConstraintSet()
        while cs.getSize():
            cs.remove(0)
    cset = m.getCoordinateSet()
    ground_joint = m.getJointSet().get("spine")
    ground_coords = {ground_joint.get_coordinates(i).getName() for i in range(ground_joint.numCoordinates())}
    for i in range(cset.getSize()):
        c = cset.get(i)
        c.setDefaultValue(0.0)
        c.setDefaultSpeedValue(0.0)
        c.setDefaultClamped(False)
        c.setDefaultLocked(c.getName() in ground_coords or c.getName() in locked)
    if bodies_csv is not None:
        bodies = read_table(bodies_csv, "bodies")
        for r in bodies.itertuples():
            b = m.getBodySet().get(r.body)
            b.setMass(float(r.mass_kg))
            b.setMassCenter(osim.Vec3(r.com_x_m, r.com_y_m, r.com_z_m))
            b.setInertia(osim.Inertia(r.Ixx_kgm2, r.Iyy_kgm2, r.Izz_kgm2, r.Ixy_kgm2, r.Ixz_kgm2, r.Iyz_kgm2))
            if r.body == "spine":  # the torso row of the table is the whole welded torso
                for n in ("ribcage", "rscapula", "lscapula", "rclavicle", "lclavicle"):
                    w = m.getBodySet().get(n)
                    w.setMass(0.0)
                    w.setInertia(osim.Inertia(0, 0, 0, 0, 0, 0))
    state = m.initSystem()
    return m, state


def free_coordinates(model) -> list[str]:
    """Names of the twin's unlocked coordinates, in the model's coordinate order."""
    cset = model.getCoordinateSet()
    return [cset.get(i).getName() for i in range(cset.getSize()) if not cset.get(i).getDefaultLocked()]


def set_state(model, state, names, q, u=None):
    """Set coordinates ``names`` to ``q`` (and speeds to ``u``) in an OpenSim state."""
    cset = model.getCoordinateSet()
    for k, n in enumerate(names):
        c = cset.get(n)
        c.setValue(state, float(q[k]), False)
        c.setSpeedValue(state, 0.0 if u is None else float(u[k]))
    model.realizeVelocity(state)


def transform(frame, state):
    """(R, p) of an OpenSim frame in ground as numpy arrays."""
    T = frame.getTransformInGround(state)
    R = np.array([[T.R().get(i, j) for j in range(3)] for i in range(3)])
    p = np.array([T.p().get(i) for i in range(3)])
    return R, p


def vec3(v) -> np.ndarray:
    return np.array([v.get(i) for i in range(3)])


def apply_scenario(model, spec: dict, coordinate_names, com_skull=None, exported: bool = False):
    """Configure an OpenSim twin (before ``initSystem``) for a neckjax scenario dict.

    Supports what both simulators share: muscles none/rigid/compliant (DeGroote-Fregly, activation
    dynamics ignored, constant activation), bushings on/off, gravity, a point load on a body in the
    ground frame, locked coordinates, ligaments off, quasi-static (``ligament_rate`` false: OpenSim
    ``Ligament``s) or rate-dependent (the default, as in neckjax: ``ExpressionBasedPointToPointForce``s
    with eq. 1-4, the exact law — not ``smooth_ligaments``). ``exported``: the
    model is a ``python -m neckjax export-osim`` file, which already holds its ligaments (of the law
    it was exported with, which must be the scenario's) and muscles.
    """
    osim = opensim_module()
    opts = spec.get("model", {})
    rate = bool(opts.get("ligament_rate", True))
    if opts.get("ligaments", True) and opts.get("smooth_ligaments", False):
        raise ValueError("the OpenSim twin has the exact ligament law only, not model.smooth_ligaments")
    if opts.get("ligaments", True) and not exported:
        add_ligaments(model, rate=rate, log_base=math.e if opts.get("log_base", "e") == "e" else 10.0)
    if opts.get("ligaments", True) and exported:
        fs = model.getForceSet()
        kinds = {fs.get(i).getConcreteClassName() for i in range(fs.getSize())}
        have = "ExpressionBasedPointToPointForce" if rate else "Ligament"
        if have not in kinds:
            raise ValueError(f"the exported model has no {have} forces: export it with"
                             f"{'' if rate else 'out'} --ligament-rate for model.ligament_rate {rate}")
        if rate and opts.get("log_base", "e") != "e":
            raise ValueError("export-osim --ligament-rate writes the natural logarithm: model.log_base must be \"e\"")
    mode = opts.get("muscles", "rigid")
    fs = m_forces = model.getForceSet()  # noqa: F841
    for i in range(fs.getSize()):
        f = fs.get(i)
        if f.getConcreteClassName() == "BushingForce":
            f.set_appliesForce(bool(opts.get("bushings", False)))
        if f.getConcreteClassName() in ("Ligament", "ExpressionBasedPointToPointForce"):
            f.set_appliesForce(bool(opts.get("ligaments", True)))
    if mode == "none":
        for i in range(m_forces.getSize()):
            f = m_forces.get(i)
            if "Muscle" in f.getConcreteClassName():
                f.set_appliesForce(False)
    else:
        if not exported:
            osim.DeGrooteFregly2016Muscle.replaceMuscles(model)
        act = spec.get("activation", {})
        ctrl = osim.PrescribedController()
        ctrl.setName("constant_activation")
        muscles = model.getMuscles()
        for i in range(muscles.getSize()):
            mu = osim.DeGrooteFregly2016Muscle.safeDownCast(muscles.get(i))
            name = mu.getName()
            mu.set_ignore_activation_dynamics(True)
            mu.set_ignore_tendon_compliance(mode == "rigid")
            mu.set_tendon_compliance_dynamics_mode("explicit")
            mu.set_fiber_damping(float(opts.get("fiber_damping", 0.0)))
            mu.set_min_control(0.0)
            a = act.get(name, act.get(_group_of(name), act.get("default", 0.01)))
            mu.set_default_activation(float(a))
            ctrl.addActuator(mu)
            ctrl.prescribeControlForActuator(name, osim.Constant(float(a)))
        model.addController(ctrl)
    if not opts.get("gravity", True):
        model.set_gravity(osim.Vec3(0, 0, 0))
    load = spec.get("load")
    if load:
        if load.get("frame", "ground") != "ground":
            raise ValueError("the twin supports loads in the ground frame only")
        body = model.getBodySet().get(load.get("body", "skull"))
        pf = osim.PrescribedForce("external_load", body)
        pf.setPointIsInGlobalFrame(False)
        pf.setForceIsInGlobalFrame(True)
        point = load.get("point", "com")
        p = body.getMassCenter() if point == "com" else osim.Vec3(*point)
        pf.setPointFunctions(osim.Constant(p.get(0)), osim.Constant(p.get(1)), osim.Constant(p.get(2)))
        t, force = _zero_outside(load["t"], load["force"])
        fx, fy, fz = (list(force[:, k]) for k in range(3))
        funcs = [osim.PiecewiseLinearFunction() for _ in range(3)]
        for fn, vals in zip(funcs, (fx, fy, fz)):
            for ti, v in zip(t, vals):
                fn.addPoint(float(ti), float(v))
        pf.setForceFunctions(funcs[0], funcs[1], funcs[2])
        model.addForce(pf)
    if "torso" in spec:
        prescribe_torso(model, spec["torso"])
    if opts.get("torso", "fixed") == "free":  # the ground joint's six coordinates, unlocked
        from ..dynamics.torso import TORSO_COORDINATES

        for name in TORSO_COORDINATES:
            model.getCoordinateSet().get(name).setDefaultLocked(False)
    for c in spec.get("locked", []):
        model.getCoordinateSet().get(c).setDefaultLocked(True)
    for k, v in spec.get("initial", {}).items():
        if k.endswith("_speed"):
            model.getCoordinateSet().get(k[:-6]).setDefaultSpeedValue(float(v))
        else:
            model.getCoordinateSet().get(k).setDefaultValue(float(v))


LOAD_EDGE = 1e-9  # s: the ramp that stands for the load's jump to and from zero at its first and last sample


def _zero_outside(t, force):
    """Samples for an OpenSim ``PiecewiseLinearFunction`` (which extrapolates its end segments) that
    give neckjax's load: linear between the samples, zero before the first and after the last
    (a jump there becomes a ramp of ``LOAD_EDGE``; flat ends 1 s long stop the extrapolation)."""
    t, force = list(map(float, t)), np.asarray(force, float).reshape(len(t), 3)
    zero = np.zeros((1, 3))
    lead = [t[0] - 1.0] + ([t[0] - LOAD_EDGE] if np.any(force[0]) else [])
    tail = ([t[-1] + LOAD_EDGE] if np.any(force[-1]) else []) + [t[-1] + 1.0]
    f = np.concatenate([np.repeat(zero, len(lead), 0), force, np.repeat(zero, len(tail), 0)])
    return lead + t + tail, f


def _group_of(name):
    from ..params.osim import muscle_group

    return muscle_group(name)


def simulate_twin(spec: dict, osim_path=DEFAULT_OSIM, bodies_csv=PARAMS_DIR / "bodies.csv",
                  accuracy: float = 1e-9, coordinate_names=None, exported: bool = False,
                  keep_couplers: bool = False, locked: tuple[str, ...] = LOCKED_20DOF):
    """Run a neckjax scenario dict in the OpenSim twin (``exported``: in an exported model file,
    ``osim_path``, as it is; ``keep_couplers=True, locked=()``: the .osim's own coupled model).

    Returns ``(ts, q, u)`` at the scenario's output times (``t_end``, ``output_dt``), and the
    wall time of the integration alone.
    """
    import time

    osim = opensim_module()
    if exported:
        m = osim.Model(str(osim_path))
    else:
        m, _ = build_twin(osim_path, bodies_csv, locked=locked, keep_couplers=keep_couplers)
    names = coordinate_names or free_coordinates(m)
    apply_scenario(m, spec, names, exported=exported)
    s = m.initSystem()
    if spec.get("model", {}).get("muscles", "rigid") != "none":
        m.equilibrateMuscles(s)
    t_end = float(spec.get("t_end", 0.3))
    dt = float(spec.get("output_dt", 0.001))
    ts = np.linspace(0.0, t_end, int(round(t_end / dt)) + 1)
    manager = osim.Manager(m)
    manager.setIntegratorMethod(osim.Manager.IntegratorMethod_RungeKuttaMerson)
    manager.setIntegratorAccuracy(accuracy)
    s.setTime(0.0)
    manager.initialize(s)
    cset = m.getCoordinateSet()
    q = np.zeros((ts.size, len(names)))
    u = np.zeros_like(q)
    t0 = time.perf_counter()
    for i, ti in enumerate(ts):
        st = s if i == 0 else manager.integrate(float(ti))
        for k, n in enumerate(names):
            q[i, k] = cset.get(n).getValue(st)
            u[i, k] = cset.get(n).getSpeedValue(st)
    return ts, q, u, time.perf_counter() - t0


def add_ligaments(model, ligaments_csv=PARAMS_DIR / "ligaments.csv", rate: bool = False, log_base: float = math.e):
    """Add the ligament elements of ``ligaments_csv`` (before ``initSystem``).

    ``rate`` false: OpenSim ``Ligament`` forces with the quasi-static force-length law (eq. 2-3),
    ``pcsa_force * f(l / l0)`` with pcsa_force = A E_lin and f the piecewise-linear curve through
    (0, 0), (1, 0), (1 + eps_toe, E_toe eps_toe / E_lin) and on with slope 1, i.e. neckjax at
    m_rate = 0. ``rate`` true: the paper's rate-dependent law (eq. 1-4, the table's m_rate) as
    ``ExpressionBasedPointToPointForce``s (OpenSim's ``Ligament`` has no rate dependence).
    """
    from .elements import ligament_element

    osim = opensim_module()
    lig = read_table(ligaments_csv, "ligaments")
    for r in lig.itertuples():
        model.addForce(ligament_element(
            osim, model.getBodySet(), r.ligament, r.body1, (r.x1_m, r.y1_m, r.z1_m), r.body2, (r.x2_m, r.y2_m, r.z2_m),
            r.rest_length_mm * 1e-3, r.area_mm2 * 1e-6, r.toe_strain, r.E_toe_MPa * 1e6, r.E_lin_MPa * 1e6,
            r.m_rate, rate=rate, log_base=log_base))
    return lig


def prescribe_torso(model, torso: dict):
    """Prescribe the ground joint's six coordinates (before ``initSystem``) for a scenario's torso
    motion of one segment given by accelerations: each channel is then the cubic
    x(t) = v0 t + a0 t^2 / 2 + (a1 - a0) t^3 / (6 T), an OpenSim ``PolynomialFunction``, valid
    for 0 <= t <= T (run no longer than T)."""
    from ..dynamics.torso import TORSO_COORDINATES

    osim = opensim_module()
    t = torso.get("t", [])
    if len(t) != 2 or t[0] != 0.0 or set(torso) - {"t", "acceleration", "angular_acceleration", "velocity",
                                                    "angular_velocity"}:
        raise ValueError("the twin supports torso motions of one segment from t = 0 given by accelerations")
    T = float(t[1])
    rows = []
    for acc, vel in (("acceleration", "velocity"), ("angular_acceleration", "angular_velocity")):
        a = np.asarray(torso.get(acc, [[0.0] * 3] * 2), float)
        v0 = np.asarray(torso.get(vel, [0.0] * 3), float)
        rows += [((a[1, k] - a[0, k]) / (6 * T), a[0, k] / 2, v0[k], 0.0) for k in range(3)]
    cset = model.getCoordinateSet()
    for name, c in zip(TORSO_COORDINATES, rows):
        coord = cset.get(name)
        coord.setDefaultLocked(False)
        coord.setDefaultValue(0.0)
        coord.setDefaultSpeedValue(float(c[2]))
        coord.setDefaultIsPrescribed(True)
        coord.set_prescribed_function(osim.PolynomialFunction(osim.Vector(list(map(float, c)))))
