"""Analysis: pose analysis (OpenSim MuscleAnalysis for many poses), moment arms, moments, impulses."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from ..kinematics import chain as K
from ..model.build import Model

PRELOAD_S = 0.03  # zero-force pre-load (s)
DURATION_S = 0.30  # simulated after the pre-load (s)
WINDOW_S = (-0.05, 0.25)  # kinematics window around the rig trigger (s): starts at the pre-load end



@eqx.filter_jit
def _pose_quantities(model: Model, q, u):
    def one(qi, ui):
        lm, vm = K.muscle_lengths_and_speeds(model, qi, ui)
        return dict(muscle_length=lm, muscle_speed=vm, ligament_length=K.ligament_lengths(model, qi),
                    skull_com=K.skull_com(model, qi), moment_arm=K.muscle_moment_arms(model, qi))

    return jax.vmap(one)(q, u)


def pose_analysis(model: Model, q, u, chunk: int = 4096) -> pd.DataFrame:
    """Muscle lengths and lengthening speeds, ligament lengths, skull mass-centre position and
    muscle moment arms for many poses.

    Args:
        q, u: coordinates (rad) and speeds (rad/s), shape ``(n_poses, n_dof)``.

    Returns:
        One row per pose: ``<muscle>_length`` (m), ``<muscle>_speed`` (m/s, lengthening positive),
        ``<ligament>_length`` (m), ``skull_com_x/y/z`` (m, ground), and
        ``<muscle>_moment_arm_<coordinate>`` (m per unit coordinate, ``-dl/dq``).
    """
    t = model.topology
    q, u = np.atleast_2d(np.asarray(q, float)), np.atleast_2d(np.asarray(u, float))
    parts = [jax.device_get(_pose_quantities(model, q[i:i + chunk], u[i:i + chunk])) for i in range(0, len(q), chunk)]
    r = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    cols = {}
    for k, m in enumerate(t.muscle_names):
        cols[f"{m}_length"] = r["muscle_length"][:, k]
    for k, m in enumerate(t.muscle_names):
        cols[f"{m}_speed"] = r["muscle_speed"][:, k]
    for k, lig in enumerate(t.ligament_names):
        cols[f"{lig}_length"] = r["ligament_length"][:, k]
    for k, c in enumerate("xyz"):
        cols[f"skull_com_{c}"] = r["skull_com"][:, k]
    for k, m in enumerate(t.muscle_names):
        for j, c in enumerate(t.coordinate_names):
            cols[f"{m}_moment_arm_{c}"] = r["moment_arm"][:, k, j]
    return pd.DataFrame(cols)


# --- moments and angular impulses of a run (Kuo et al., eq. 10) -------------------------------

CONTRIBUTORS = ("external", "gravity", "active_muscle", "passive_muscle", "ligament")
PHASES = ("pre-motion", "acceleration", "deceleration", "post-motion")
POST_MOTION_ALPHA = 10.0  # rad/s^2: |alpha| below this for the rest of the run = post-motion
REGULARISATION = 1e-3  # eq. 10 ratios use theta_dot / (theta_dot^2 + (1e-3 max|theta_dot|)^2)
# How eq. 10's dl/dtheta is taken: "rigid" = for a rotation dtheta of the head carried rigidly by the
# whole neck about the T1-C7 joint centre (the moments are then those about that point, and their
# impulses sum to the head-neck angular momentum change); "along-run" = the ratio of the sampled
# lengthening speed and head angular velocity along the simulated motion (no balance law holds).
MOMENT_ARMS = ("rigid", "along-run")
REFERENCE_JOINT = "auxt1jnt"  # the reference point of the moments: this joint's centre, fixed in ground


def rigid_chain_moment_arms(topology, kin, P):
    """dl/dtheta of every muscle and ligament, and the levers about ``P`` of the mass centres, for
    a rigid rotation of the moving chain (every body but the torso, body 0) about each ground axis
    through ``P`` (eq. 10 with the whole neck carried by the head).

    A point x on the chain moves by n x (x - P) per unit rotation about n, so a straight segment
    along unit d lengthens by n . ((x_b - P) - (x_a - P)) x d: the moment arms are cross products,
    one column per axis. Returns ``(ma_muscle (n_m, 3), ma_ligament (n_l, 3), lever_com (n_b, 3))``;
    moments are ``-T ma`` for a tension T and ``lever x F`` for a point force (zero lever on the torso).
    """
    dt = kin.o.dtype
    on = lambda bodies: jnp.asarray([b != 0 for b in bodies], dt)[:, None]  # noqa: E731
    pb = topology.point_body
    a = tuple(pb[s[0]] for s in topology.segments)
    b = tuple(pb[s[1]] for s in topology.segments)
    owner = tuple(topology.point_muscle[s[0]] for s in topology.segments)
    seg = jnp.cross(on(b) * (kin.seg_point_b - P) - on(a) * (kin.seg_point_a - P), kin.seg_dir)
    ma_m = K.scatter_sum(owner, seg, len(topology.muscle_names))
    b1 = tuple(i for i, _ in topology.ligament_bodies)
    b2 = tuple(j for _, j in topology.ligament_bodies)
    if topology.ligament_names:
        ma_l = jnp.cross(on(b2) * (kin.lig_point_2 - P) - on(b1) * (kin.lig_point_1 - P), kin.lig_dir)
    else:
        ma_l = jnp.zeros((0, 3), dt)
    lever_com = on(range(len(topology.body_names))) * (kin.com - P)
    return ma_m, ma_l, lever_com


def plane_angles(R):
    """The skull's angles about ground x, y and z (rad): for each axis, the angle of the rotation
    projected onto the plane normal to it, ``atan2(R[k,j] - R[j,k], R[j,j] + R[k,k])``.

    For a rotation about one axis this is the rotation angle about that axis, and the other two
    angles stay exactly zero at any size (a sagittal rotation past 90 degrees leaves the coronal
    angle at 0, where an angle read from one row of R would jump to pi); :func:`numpy.unwrap`
    makes each angle continuous past pi.
    """
    return jnp.stack([jnp.arctan2(R[2, 1] - R[1, 2], R[1, 1] + R[2, 2]),
                      jnp.arctan2(R[0, 2] - R[2, 0], R[2, 2] + R[0, 0]),
                      jnp.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])])


def sample(model, scenario, options, t, q, u, fiber):
    """Everything the analysis needs at one output sample (both planes; selected later)."""
    from ..simulate import ode as S

    y = S.State(q=q, u=u, fiber=fiber)
    qdd = S.vector_field(t, y, (model, scenario, options)).u
    kin = S.element_kinematics(model, scenario, options, q, u)
    fo = S.element_forces(model, options, scenario, t, kin, fiber)
    sk = model.topology.body_index("skull")

    def head(qq, uu):
        k = S.element_kinematics(model, scenario, options, qq, uu)
        R, tw = k.R[sk], k.twist[sk]
        r = R @ model.bodies.com[sk]
        return tw[:3], tw[3:] + jnp.cross(tw[:3], r)  # omega, COM velocity

    (w, vc), (wd, ac) = jax.jvp(head, (q, u), (u, qdd))
    R = kin.R[sk]
    theta = plane_angles(R)
    # angular momentum of the skull about the T1-C7 joint centre (fixed in ground)
    J = model.joints
    j = model.topology.joint_names.index(REFERENCE_JOINT)
    P = J.parent_p[j]
    c = kin.com[sk]
    Ic = R @ model.bodies.inertia[sk] @ R.T
    H = Ic @ w + model.bodies.mass[sk] * jnp.cross(c - P, vc)
    # ... and of the whole moving chain (vertebrae and skull)
    Rb = kin.R[1:]
    wb = kin.twist[1:, :3]
    vb = kin.twist[1:, 3:] + jnp.cross(wb, kin.com[1:] - kin.o[1:])
    Ib = jnp.einsum("nij,njk,nlk->nil", Rb, model.bodies.inertia[1:], Rb)
    H_chain = jnp.sum(jnp.einsum("nij,nj->ni", Ib, wb)
                      + model.bodies.mass[1:, None] * jnp.cross(kin.com[1:] - P, vb), axis=0)
    # powers of every element (W); gravity and the load through the velocities of their points
    twist = kin.twist
    vcom = twist[:, 3:] + jnp.cross(twist[:, :3], kin.com - kin.o)
    lb = options.load_body
    vload = twist[lb, 3:] + jnp.cross(twist[lb, :3], kin.load_point - kin.o[lb])
    # eq. 10 for a rigid rotation of the chain about P: moment arms and moments about each axis
    ma_m, ma_l, lever_com = rigid_chain_moment_arms(model.topology, kin, P)
    lever_load = (lb != 0) * (kin.load_point - P)
    mf = fo.muscle
    out = dict(theta=theta, omega=w, alpha=wd, acc=ac, H=H, H_chain=H_chain,
               P_external=fo.external @ vload, P_gravity=jnp.sum(fo.gravity * vcom),
               M_external=jnp.cross(lever_load, fo.external), M_gravity=jnp.sum(jnp.cross(lever_com, fo.gravity), 0),
               ma_muscle_rigid=ma_m, ma_ligament_rigid=ma_l,
               muscle_length=kin.muscle_length, muscle_speed=kin.muscle_speed,
               ligament_length=kin.ligament_length, ligament_speed=kin.ligament_speed,
               ligament_force=fo.ligament, external=fo.external)
    if mf is not None:
        out.update(muscle_active=mf.active, muscle_passive=mf.passive)
    else:
        z = jnp.zeros_like(kin.muscle_length)
        out.update(muscle_active=z, muscle_passive=z)
    return out


@eqx.filter_jit
def _sample_runs(models, scenarios, options, ts, q, u, fiber, mesh=None):
    """:func:`sample` at every output sample of every run: one run at a time (its samples at
    once), which keeps the intermediate arrays small (2.4 times as fast as all runs at once for
    the study's 60 runs); with a ``mesh``, each of its devices takes an equal share of the runs."""
    per_time = jax.vmap(lambda m, s, *y: sample(m, s, options, *y), in_axes=(None, None, 0, 0, 0, 0))

    def local(*args):
        return jax.lax.map(lambda a: per_time(*a), args)

    if mesh is None:
        return local(models, scenarios, ts, q, u, fiber)
    from jax.sharding import PartitionSpec as P

    return jax.shard_map(local, mesh=mesh, in_specs=P("runs"), out_specs=P("runs"), check_vma=False)(
        models, scenarios, ts, q, u, fiber)


def _sample_inputs(models, scenarios, traj, devices):
    """The arguments of :func:`_sample_runs` for a batch, filled up with copies of its first run
    to a multiple of the devices and shared out over them; ``(args, mesh, n)``."""
    args = (models, scenarios, traj.ts, traj.q, traj.u, traj.fiber)
    n = np.shape(traj.q)[0]
    devices = list(devices or jax.local_devices())
    n_dev = min(len(devices), n) if jax.process_count() == 1 else 1
    fill = -n % n_dev
    arrays, static = eqx.partition(args, eqx.is_array)
    arrays = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[:1], fill, axis=0)]) if fill else x,
                          jax.device_get(arrays))
    mesh = None
    if n_dev > 1:
        from jax.sharding import NamedSharding, PartitionSpec

        mesh = jax.make_mesh((n_dev,), ("runs",), devices=devices[:n_dev])
        arrays = jax.device_put(arrays, NamedSharding(mesh, PartitionSpec("runs")))
    return eqx.combine(arrays, static), mesh, n


def sample_program(models, scenarios, traj, options, devices=None) -> tuple:
    """``(fn, args, key)`` of :func:`sample_batch`'s program for
    :func:`neckjax.core.executables.compile_cached`: ``traj`` needs only ``ts``, ``q``, ``u``
    and ``fiber`` of the trajectories' shapes and dtypes (zeros will do), so the program can be
    compiled before the runs are integrated."""
    args, mesh, _ = _sample_inputs(models, scenarios, traj, devices)
    n_dev = 1 if mesh is None else mesh.size
    return (lambda m, s, ts, q, u, f: _sample_runs(m, s, options, ts, q, u, f, mesh=mesh), args,
            f"analysis samples|{options!r}|{n_dev}")


def sample_batch(models, scenarios, traj, options, devices=None, program=None):
    """:func:`sample` over runs x output samples (one program per shapes and options), the runs
    shared out over ``devices`` (default: this process's devices; the batch filled up with
    copies of its first run to a multiple of their number). ``program``: that program compiled
    already (:func:`sample_program`)."""
    (m, s, ts, q, u, fiber), mesh, n = _sample_inputs(models, scenarios, traj, devices)
    out = (program(m, s, ts, q, u, fiber) if program is not None else
           _sample_runs(m, s, options, ts, q, u, fiber, mesh=mesh))
    return jax.tree.map(lambda x: x[:n], jax.device_get(out))


def phases(t, alpha, onset):
    """Index ranges [start, end] of the four phases from the signed planar angular acceleration.

    pre-motion: before the load starts (``onset``); acceleration: from the onset until alpha
    first turns negative after its largest positive value; deceleration: from there until alpha
    stays below 10 rad/s^2 in magnitude; post-motion: the rest (may be empty).
    """
    n = len(t)
    i0 = min(int(np.searchsorted(t, onset)), n - 1)
    ipk = i0 + int(np.argmax(alpha[i0:]))
    neg = np.where(alpha[ipk:] < 0)[0]
    i1 = ipk + int(neg[0]) if len(neg) else n - 1
    big = np.where(np.abs(alpha[i1:]) >= POST_MOTION_ALPHA)[0]
    i2 = min(i1 + int(big[-1]) + 1, n - 1) if len(big) else i1
    return {"pre-motion": (0, i0), "acceleration": (i0, i1), "deceleration": (i1, i2), "post-motion": (i2, n - 1)}


def eq10_ratio(num, theta_dot, eps):
    """num / theta_dot, regularised where theta_dot ~ 0 (the ratio of eq. 10 along the run).
    ``num`` (n_t,) or (n_t, n_elements); ``theta_dot`` (n_t,)."""
    w = theta_dot / (theta_dot ** 2 + eps ** 2)
    return num * (w[:, None] if np.ndim(num) == 2 else w)


def analyse_run(t, s, run, model_topology, onset, moment_arms: str = "rigid"):
    """Moments, impulses per phase and group, and head kinematics of one run (numpy).

    ``s``: this run's slice of :func:`sample_batch`. Planar angle: about z (sagittal runs) or x
    (coronal), signed so that the impact direction is positive. Eq. 10: the moment arm of a
    force element is ma = dl/dtheta, signed here as -dl/dtheta so that moment = tension x ma is
    positive when it turns the head the impact's way.

    ``moment_arms="rigid"`` (default): dtheta is a rotation of the head carried rigidly by the
    whole neck about the T1-C7 joint centre P; the moments are the moments about P of the forces
    on the head-neck chain (elements between two vertebrae give none), and over any interval their
    impulses sum to the change of the chain's angular momentum about P (Euler's law: P is fixed
    and the T1-C7 joint's reaction passes through it). ``"along-run"``: -l_dot/theta_dot along
    the simulated motion and, for point forces, power over theta_dot; these sum to the kinetic
    energy rate over theta_dot, which is no angular momentum balance of a many-body neck.
    """
    if moment_arms not in MOMENT_ARMS:
        raise ValueError(f"moment_arms must be one of {MOMENT_ARMS}, got {moment_arms!r}")
    ax = 2 if run.direction == "extension" else 0
    sg = run.sign
    th = sg * np.unwrap(s["theta"][:, ax])  # continuous through +-pi (football runs may turn that far)
    thd = sg * s["omega"][:, ax]
    al = sg * s["alpha"][:, ax]
    if moment_arms == "rigid":
        ma_m = -sg * s["ma_muscle_rigid"][:, :, ax]  # (n_t, n_muscles)
        ma_l = -sg * s["ma_ligament_rigid"][:, :, ax]
        ext, grav = sg * s["M_external"][:, ax], sg * s["M_gravity"][:, ax]
        H = sg * s["H_chain"][:, ax]
    else:
        eps = REGULARISATION * np.abs(thd).max()
        ma_m = eq10_ratio(-s["muscle_speed"], thd, eps)
        ma_l = eq10_ratio(-s["ligament_speed"], thd, eps)
        ext, grav = eq10_ratio(s["P_external"], thd, eps), eq10_ratio(s["P_gravity"], thd, eps)
        H = sg * s["H"][:, ax]
    moments = {
        "external": ext,
        "gravity": grav,
        "active_muscle_elements": s["muscle_active"] * ma_m,
        "passive_muscle_elements": s["muscle_passive"] * ma_m,
        "ligament_elements": s["ligament_force"] * ma_l,
    }
    moments["active_muscle"] = moments["active_muscle_elements"].sum(1)
    moments["passive_muscle"] = moments["passive_muscle_elements"].sum(1)
    moments["ligament"] = moments["ligament_elements"].sum(1)
    ph = phases(t, al, onset)
    ext_total = np.trapezoid(moments["external"], t)
    rows, grows, closure = [], [], []
    groups_m = sorted(set(model_topology.muscle_groups))
    groups_l = list(dict.fromkeys(model_topology.ligament_groups))
    for name, (i, j) in ph.items():
        sl = slice(i, j + 1)
        total = 0.0
        for c in CONTRIBUTORS:
            imp = float(np.trapezoid(moments[c][sl], t[sl])) if j > i else 0.0
            total += imp
            rows.append((run.subject, run.condition, name, c, imp, imp / ext_total))
        dH = float(H[j] - H[i])
        rows.append((run.subject, run.condition, name, "angular_momentum_change", dH, dH / ext_total))
        closure.append((run.subject, run.condition, name, total, dH, (total - dH) / abs(ext_total)))
        for kind, key, names, groups in (("active_muscle", "active_muscle_elements", model_topology.muscle_names, model_topology.muscle_groups),
                                         ("passive_muscle", "passive_muscle_elements", model_topology.muscle_names, model_topology.muscle_groups),
                                         ("ligament", "ligament_elements", model_topology.ligament_names, model_topology.ligament_groups)):
            for g in (groups_m if kind != "ligament" else groups_l):
                cols = np.array([x == g for x in groups])
                imp = float(np.trapezoid(moments[key][sl][:, cols].sum(1), t[sl])) if j > i else 0.0
                grows.append((run.subject, run.condition, name, kind, g, imp, imp / ext_total))
    # head kinematics in the rig's time base, -50 ms ... 250 ms at 1 kHz
    lin = sg * s["acc"][:, 0 if run.direction == "extension" else 2] * (-1 if run.direction == "extension" else 1)
    return dict(rows=rows, group_rows=grows, closure=closure, moments=moments, theta=th, theta_dot=thd,
                alpha=al, lin_acc=lin, phases=ph, ext_total=ext_total, ma_muscle=ma_m, ma_ligament=ma_l)


def analyse_batch(base, models, scenarios, traj, options, runs, moment_arms: str = "rigid", program=None):
    """Analyse every run of a study batch (torso fixed to ground). Returns DataFrames and per-run
    arrays; ``moment_arms`` as :func:`analyse_run`; ``program``: the samples' program compiled
    already (:func:`sample_program`)."""
    import pandas as pd

    if options.free_torso or scenarios.torso is not None:
        raise ValueError("the moment analysis takes moments about the T1-C7 joint centre fixed in ground: "
                         "it needs the torso fixed")
    if options.bushings:
        raise ValueError("the moment analysis has no bushing contributor: run the study with bushings off")
    s = sample_batch(models, scenarios, traj, options, program=program)
    t = np.asarray(traj.ts[0])
    topo = base.topology
    rows, grows, closure, kin_rows, per_run = [], [], [], [], []
    win = (t >= PRELOAD_S - 1e-9) & (t < PRELOAD_S + (WINDOW_S[1] - WINDOW_S[0]) - 1e-9)
    for k, run in enumerate(runs):
        sk = jax.tree.map(lambda x: np.asarray(x[k]), s)
        r = analyse_run(t, sk, run, topo, onset=float(run.load_t[0]), moment_arms=moment_arms)
        rows += r["rows"]
        grows += r["group_rows"]
        closure += r["closure"]
        for ti, th, w, al, a in zip(t[win] - PRELOAD_S + WINDOW_S[0], r["theta"][win], r["theta_dot"][win],
                                    r["alpha"][win], r["lin_acc"][win]):
            kin_rows.append((run.subject, run.condition, round(float(ti), 6), th, w, al, a))
        per_run.append(r)
    return dict(
        impulses=pd.DataFrame(rows, columns=["subject", "condition", "phase", "contributor", "impulse_Nms", "normalized"]),
        group_impulses=pd.DataFrame(grows, columns=["subject", "condition", "phase", "type", "group", "impulse_Nms",
                                                    "normalized"]),
        closure=pd.DataFrame(closure, columns=["subject", "condition", "phase", "sum_of_contributors_Nms",
                                               "angular_momentum_change_Nms", "difference_over_external"]),
        kinematics=pd.DataFrame(kin_rows, columns=["subject", "condition", "time_s", "angle_rad",
                                                   "angular_velocity_rad_s", "angular_acceleration_rad_s2",
                                                   "linear_acceleration_m_s2"]),
        samples=s, per_run=per_run, t=t)


def validation_metrics(t_sim, x_sim, t_exp, x_exp):
    """Pearson r, NRMS (eq. S1) and range error (eq. S2) of a simulated vs measured signal, on the
    simulated sample times (measured data resampled by linear interpolation)."""
    xe = np.interp(t_sim, t_exp, x_exp)
    rng = xe.max() - xe.min()
    r = float(np.corrcoef(xe, x_sim)[0, 1])
    nrms = float(np.sqrt(np.mean((xe - x_sim) ** 2)) / rng)
    range_error = float((rng - (x_sim.max() - x_sim.min())) / rng)
    return {"pearson_r": r, "nrms": nrms, "range_error": range_error}
