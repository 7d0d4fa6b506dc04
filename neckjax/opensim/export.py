"""Export of a neckjax model (any subject, any ``scale``) as an OpenSim 4.x model file.

``python -m neckjax export-osim --out FILE.osim [--scale JSON] [--params DIR]
[--cohort DIR --subject ID] [--muscles rigid|compliant] [--bushings] [--no-meshes]``

The export starts from the source .osim (its bodies, joints, meshes, coordinate names) and
writes every parameter the neckjax model holds into it, so that the file is the neckjax model:

- masses, mass centres and inertias of the model (Table S1 by default; the welded ribcage,
  scapulae, clavicles and jaw carry none, their body is the merged one);
- joint frames (translation, body-fixed XYZ orientation), rotation axes and the linear
  coordinate functions (``angle = slope * q``) of the 20 free coordinates; the couplers are
  removed and ``pitch1 roll1 aux1jnt_r1 aux1jnt_r2`` and the ground joint are locked at 0;
- the 72 muscles as ``DeGrooteFregly2016Muscle`` (OpenSim's ``replaceMuscles`` mapping, the
  model's F0, l_opt, l_ts, pennation, path points re-attached to the merged bodies), activation
  dynamics ignored (neckjax prescribes activation), rigid or compliant (explicit) tendon;
- the 80 ligament elements as OpenSim ``Ligament`` forces with the quasi-static force-length
  curve of eq. 3 (pcsa_force = A E_lin, a piecewise-linear curve of l / l0). OpenSim's
  ``Ligament`` has no rate dependence: the exported ligaments are neckjax's at m_rate = 0; the
  file says so in a comment at its top. With ``--ligament-rate`` they are instead
  ``ExpressionBasedPointToPointForce`` elements with the whole rate-dependent law (eq. 1-4);
- the rotational bushings with the model's stiffness and damping (applied only with
  ``--bushings``, as neckjax's default is without them), gravity.

Meshes: the .osim's mesh files are copied next to the output (``Geometry/``) so that OpenSim finds
them; ``--no-meshes`` leaves the visual meshes out instead. Meshes are not resized for a scaled
subject (they are visual only).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np

from .elements import ligament_element

WELDED_INTO = {"ribcage": "spine", "rscapula": "spine", "lscapula": "spine", "rclavicle": "spine",
               "lclavicle": "spine", "jaw": "skull"}

RATE_NOTE = ("Exported by neckjax. Ligaments are OpenSim Ligament forces with the quasi-static "
             "force-length law (eq. 3 of Kuo et al.): OpenSim's Ligament has no rate dependence, so "
             "they equal neckjax's ligaments at m_rate = 0, not its rate-dependent law (eq. 4).")
RATE_LAW_NOTE = ("Exported by neckjax. Ligaments are ExpressionBasedPointToPointForce elements with the "
                 "rate-dependent law of Kuo et al. (eq. 1-4, the model's m_rate, logarithm base {base}), "
                 "neckjax's exact (not smoothed) ligament law.")


def euler_xyz_angles(R) -> np.ndarray:
    """Body-fixed X-Y-Z angles (rad) of a rotation matrix: the inverse of ``np_euler_xyz``."""
    R = np.asarray(R, float)
    b = np.arcsin(np.clip(R[0, 2], -1.0, 1.0))
    if abs(np.cos(b)) < 1e-12:
        raise ValueError("joint frame orientation at gimbal lock (|y angle| = 90 deg) cannot be written as XYZ angles")
    a = np.arctan2(-R[1, 2], R[2, 2])
    c = np.arctan2(-R[0, 1], R[0, 0])
    return np.array([a, b, c])


def add_model_ligaments(osim, omodel, model, rate: bool = False, log_base: float = math.e) -> int:
    """Add the model's ligament elements (its own, possibly scaled, parameters): ``Ligament`` forces
    with the quasi-static law, or (``rate``) ``ExpressionBasedPointToPointForce``s with eq. 1-4."""
    t, L = model.topology, model.ligaments
    arr = {k: np.asarray(getattr(L, k), float) for k in ("p1", "p2", "rest_length", "area", "toe_strain",
                                                          "E_toe", "E_lin", "m_rate")}
    bodies = omodel.getBodySet()
    for k, name in enumerate(t.ligament_names):
        b1, b2 = (t.body_names[i] for i in t.ligament_bodies[k])
        omodel.addForce(ligament_element(
            osim, bodies, name, b1, arr["p1"][k], b2, arr["p2"][k], arr["rest_length"][k], arr["area"][k],
            arr["toe_strain"][k], arr["E_toe"][k], arr["E_lin"][k], arr["m_rate"][k], rate=rate, log_base=log_base))
    return len(t.ligament_names)


def linear_function(osim, slope: float):
    """angle = slope * q. OpenSim writes array properties (LinearFunction coefficients, spline
    points) with 6 significant digits but scalar ones in full, so a slope other than 1 is the
    scalar ``scale`` of a MultiplierFunction around the identity."""
    if slope == 1.0:
        return osim.LinearFunction(1.0, 0.0)
    inner = osim.LinearFunction(1.0, 0.0)
    inner.thisown = False  # the MultiplierFunction owns it
    return osim.MultiplierFunction(inner, slope)


def _set_frame(osim, frame, R, p):
    f = osim.PhysicalOffsetFrame.safeDownCast(frame)
    f.set_translation(osim.Vec3(*map(float, p)))
    f.set_orientation(osim.Vec3(*map(float, euler_xyz_angles(R))))


def build_osim_model(model, osim_path=None, muscles: str = "rigid", bushings: bool = False,
                     meshes: bool = True, ligament_rate: bool = False, log_base: float = math.e):
    """The OpenSim model (not yet initialised) of a neckjax :class:`~neckjax.model.build.Model`.

    Args:
        model: the neckjax model (after ``scale_model`` / subject scaling, if any).
        osim_path: the source .osim (structure, names, meshes); the Mortensen 2018 model by default.
        muscles: "rigid" or "compliant" tendons (``ignore_tendon_compliance``).
        bushings: whether the rotational bushings apply their force.
        meshes: keep the visual meshes (False removes them).
        ligament_rate: the ligaments with the rate-dependent law (eq. 1-4) as
            ``ExpressionBasedPointToPointForce``s; false: quasi-static ``Ligament``s.
        log_base: the base of eq. 4's logarithm (e or 10), with ``ligament_rate``.
    """
    from . import twin

    osim = twin.opensim_module()
    if muscles not in ("rigid", "compliant"):
        raise ValueError(f"muscles must be 'rigid' or 'compliant', got {muscles!r}")
    t = model.topology
    om = osim.Model(str(osim_path or twin.DEFAULT_OSIM))
    om.initSystem()
    osim.DeGrooteFregly2016Muscle.replaceMuscles(om)  # on the model as read (it segfaults on an edited one)
    om.finalizeConnections()
    om.set_credits(om.get_credits() + "; exported by neckjax")
    cs = om.getConstraintSet()
    while cs.getSize():
        cs.remove(0)
    # --- coordinates: the model's free ones unlocked at 0, every other one locked at 0 --------
    cset = om.getCoordinateSet()
    names = [cset.get(i).getName() for i in range(cset.getSize())]
    missing = [c for c in t.coordinate_names if c not in names]
    if missing:
        raise ValueError(f"the source .osim has no coordinate(s) {missing}")
    for i in range(cset.getSize()):
        c = cset.get(i)
        c.setDefaultValue(0.0)
        c.setDefaultSpeedValue(0.0)
        c.setDefaultClamped(False)
        c.setDefaultLocked(c.getName() not in t.coordinate_names)
    # --- bodies ------------------------------------------------------------------------------
    B = model.bodies
    mass, com, inertia = (np.asarray(x, float) for x in (B.mass, B.com, B.inertia))
    bset = om.getBodySet()
    for i, name in enumerate(t.body_names):
        if not bset.contains(name):
            raise ValueError(f"the source .osim has no body {name!r}")
        b = bset.get(name)
        I = inertia[i]
        b.setMass(float(mass[i]))
        b.setMassCenter(osim.Vec3(*map(float, com[i])))
        b.setInertia(osim.Inertia(I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]))
    for welded in WELDED_INTO:
        if bset.contains(welded):
            w = bset.get(welded)
            w.setMass(0.0)
            w.setInertia(osim.Inertia(0, 0, 0, 0, 0, 0))
    # --- joints: frames, axes, linear coordinate functions ------------------------------------
    J = model.joints
    arrs = {k: np.asarray(getattr(J, k), float) for k in ("parent_R", "parent_p", "child_R", "child_p", "axis",
                                                            "slope")}
    jset = om.getJointSet()
    for j, jname in enumerate(t.joint_names):
        oj = jset.get(jname)
        pf = osim.PhysicalOffsetFrame.safeDownCast(oj.getParentFrame())
        cf = osim.PhysicalOffsetFrame.safeDownCast(oj.getChildFrame())
        if pf.getParentFrame().getName() != t.body_names[t.parent[j + 1]] or \
                cf.getParentFrame().getName() != t.body_names[j + 1]:
            raise ValueError(f"joint {jname!r} connects other bodies in the source .osim")
        _set_frame(osim, oj.upd_frames(0) if oj.get_frames(0).getName() == oj.getParentFrame().getName()
                   else oj.upd_frames(1), arrs["parent_R"][j], arrs["parent_p"][j])
        _set_frame(osim, oj.upd_frames(1) if oj.get_frames(1).getName() == oj.getChildFrame().getName()
                   else oj.upd_frames(0), arrs["child_R"][j], arrs["child_p"][j])
        st = osim.CustomJoint.safeDownCast(oj).getSpatialTransform()
        for k in range(3):  # rotation1..3: the model's axes of this joint, in the same order
            ta = st.updTransformAxis(k)
            coord = ta.getCoordinateNamesInArray()
            cname = coord.get(0) if coord.getSize() else ""
            dof = t.axis_dof[j][k]
            if (dof >= 0) != (cname in t.coordinate_names) or (dof >= 0 and t.coordinate_names[dof] != cname):
                raise ValueError(f"joint {jname!r} rotation{k + 1}: coordinate {cname!r} does not match the model")
            if dof >= 0:
                ta.set_axis(osim.Vec3(*map(float, arrs["axis"][j, k])))
                ta.set_function(linear_function(osim, float(arrs["slope"][j, k])))
    # --- muscles -----------------------------------------------------------------------------
    from ..forces.muscle_curves import PASSIVE_STRAIN, TENDON_STRAIN
    from ..simulate.ode import MAX_CONTRACTION_VELOCITY

    M = model.muscles
    marr = {k: np.asarray(getattr(M, k), float) for k in ("max_isometric_force", "optimal_fiber_length",
                                                           "tendon_slack_length", "pennation_angle_at_optimal",
                                                           "points")}
    omus = om.getMuscles()
    if omus.getSize() != len(t.muscle_names):
        raise ValueError(f"the source .osim has {omus.getSize()} muscles, the model {len(t.muscle_names)}")
    first = {}
    for i, k in enumerate(t.point_muscle):
        first.setdefault(k, i)
    for k, name in enumerate(t.muscle_names):
        mu = osim.DeGrooteFregly2016Muscle.safeDownCast(omus.get(name))
        mu.set_max_isometric_force(float(marr["max_isometric_force"][k]))
        mu.set_optimal_fiber_length(float(marr["optimal_fiber_length"][k]))
        mu.set_tendon_slack_length(float(marr["tendon_slack_length"][k]))
        mu.set_pennation_angle_at_optimal(float(marr["pennation_angle_at_optimal"][k]))
        mu.set_max_contraction_velocity(MAX_CONTRACTION_VELOCITY)
        mu.set_passive_fiber_strain_at_one_norm_force(PASSIVE_STRAIN)
        mu.set_tendon_strain_at_one_norm_force(TENDON_STRAIN)
        mu.set_ignore_activation_dynamics(True)
        mu.set_ignore_tendon_compliance(muscles == "rigid")
        mu.set_tendon_compliance_dynamics_mode("explicit")
        mu.set_fiber_damping(0.0)
        mu.set_min_control(0.0)
        pps = mu.updGeometryPath().updPathPointSet()
        n_pts = sum(1 for m in t.point_muscle if m == k)
        if pps.getSize() != n_pts:
            raise ValueError(f"muscle {name!r}: {pps.getSize()} path points in the .osim, {n_pts} in the model")
        for i in range(n_pts):
            g = first[k] + i
            pp = osim.PathPoint.safeDownCast(pps.get(i))
            body = t.body_names[t.point_body[g]]
            if pp.getParentFrame().getName() != body:  # on a welded body: re-attach to the merged one
                pp.setParentFrame(bset.get(body))
            pp.set_location(osim.Vec3(*map(float, marr["points"][g])))
    # --- ligaments, bushings, gravity, meshes -------------------------------------------------
    add_model_ligaments(osim, om, model, rate=ligament_rate, log_base=log_base)
    fs = om.getForceSet()
    k_b = {n: i for i, n in enumerate(t.bushing_names)}
    stiff, damp = np.asarray(model.bushings.stiffness, float), np.asarray(model.bushings.damping, float)
    for i in range(fs.getSize()):
        f = fs.get(i)
        if f.getConcreteClassName() == "BushingForce":
            bf = osim.BushingForce.safeDownCast(f)
            if bf.getName() in k_b:
                bf.set_rotational_stiffness(osim.Vec3(*map(float, stiff[k_b[bf.getName()]])))
                bf.set_rotational_damping(osim.Vec3(*map(float, damp[k_b[bf.getName()]])))
            bf.set_appliesForce(bool(bushings))
    om.set_gravity(osim.Vec3(*map(float, np.asarray(model.gravity, float))))
    if not meshes:
        _remove_meshes(osim, om)
    om.finalizeConnections()
    return om


def _remove_meshes(osim, om):
    """Remove the bodies' attached geometry (in this model: the bone meshes only)."""
    for i in range(om.getBodySet().getSize()):
        b = om.getBodySet().get(i)
        prop = b.updPropertyByName("attached_geometry")
        kinds = {b.get_attached_geometry(g).getConcreteClassName() for g in range(prop.size())}
        if kinds - {"Mesh"}:
            raise ValueError(f"body {b.getName()!r} has attached geometry other than meshes: {sorted(kinds)}")
        prop.clear()


def mesh_files(om) -> list[str]:
    """Mesh file names the OpenSim model refers to."""
    import opensim as osim

    out = []
    for i in range(om.getBodySet().getSize()):
        b = om.getBodySet().get(i)
        for g in range(b.getPropertyByName("attached_geometry").size()):
            geo = b.get_attached_geometry(g)
            if geo.getConcreteClassName() == "Mesh":
                out.append(osim.Mesh.safeDownCast(geo).get_mesh_file())
    return out


def osim_text(om, note: str = RATE_NOTE) -> str:
    """The model's XML with a comment at the top that says what the export holds."""
    import os
    import tempfile

    fd, tmp = tempfile.mkstemp(suffix=".osim")
    os.close(fd)
    try:
        om.printToXML(tmp)
        text = Path(tmp).read_text()
    finally:
        Path(tmp).unlink(missing_ok=True)
    head, sep, rest = text.partition("?>")
    if not sep:
        raise RuntimeError("OpenSim wrote no XML declaration")
    return f"{head}?>\n<!-- {note} -->{rest}"


def export_osim(model, out, osim_path=None, muscles: str = "rigid", bushings: bool = False,
                meshes: bool = True, ligament_rate: bool = False, log_base: float = math.e,
                force: bool = False) -> dict:
    """Write ``model`` as an OpenSim model file ``out`` (and its meshes to ``out``'s ``Geometry/``).

    A mesh file already in ``Geometry/`` with other content is not replaced unless ``force``.
    Returns a summary dict (counts, mesh files copied). Nothing is written when building fails.
    """
    from ..core.files import write_text_atomic
    from . import twin

    out = Path(out)
    if out.suffix != ".osim":
        raise ValueError(f"{out}: the output file must end in .osim")
    src = Path(osim_path or twin.DEFAULT_OSIM)
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no such file (the source .osim)")
    om = build_osim_model(model, src, muscles=muscles, bushings=bushings, meshes=meshes,
                          ligament_rate=ligament_rate, log_base=log_base)
    text = osim_text(om, RATE_LAW_NOTE.format(base="e" if log_base == math.e else "10") if ligament_rate
                     else RATE_NOTE)
    copied = []
    if meshes:
        found = {}
        for name in dict.fromkeys(mesh_files(om)):
            for cand in (src.parent / name, src.parent / "Geometry" / name):
                if cand.is_file():
                    found[name] = cand
                    break
            else:
                raise FileNotFoundError(f"mesh file {name!r} of {src} not found (use --no-meshes to leave meshes out)")
        geo = out.parent / "Geometry"
        if geo.exists() and not geo.is_dir():
            raise ValueError(f"{geo}: a file where the meshes' folder goes (use --no-meshes)")
        for name, cand in found.items():  # checked before any is copied
            dst = geo / name
            if not force and dst.exists() and not (dst.is_file() and dst.read_bytes() == cand.read_bytes()):
                raise ValueError(f"{dst}: exists with other content; nothing written (--force replaces it, "
                                 "--no-meshes leaves meshes out)")
        for name, cand in found.items():
            dst = geo / name
            if not (dst.is_file() and dst.read_bytes() == cand.read_bytes()):
                geo.mkdir(parents=True, exist_ok=True)
                tmp = geo / f".{name}.tmp"
                shutil.copyfile(cand, tmp)
                tmp.replace(dst)
                copied.append(name)
    write_text_atomic(text, out)
    t = model.topology
    return {"coordinates": len(t.coordinate_names), "bodies": len(t.body_names), "muscles": len(t.muscle_names),
            "ligaments": len(t.ligament_names), "bushings": len(t.bushing_names), "meshes_copied": copied}


# --- command line -----------------------------------------------------------------------------

def parse_scale(text: str | None) -> dict:
    """``--scale``: a JSON object ``{key: factor}`` of positive factors, or the name of a JSON file holding
    one (a fitted.json's ``loss`` entry is ignored)."""
    if not text:
        return {}
    p = Path(text)
    src = p.read_text() if not text.lstrip().startswith("{") and p.is_file() else text
    try:
        scale = json.loads(src)
    except json.JSONDecodeError as e:
        raise ValueError(f"--scale: not a JSON object or JSON file ({e})") from None
    from ..core.schemas import validate
    from ..simulate.schemas import SCALE

    if isinstance(scale, dict):
        scale.pop("loss", None)  # a fitted.json's final loss
    return {k: float(v) for k, v in validate(SCALE, scale, "--scale").items()}


def _cmd_export_osim(args) -> int:
    from ..core.errors import CommandError
    from ..core.runtime import enable_x64

    enable_x64("float64")
    from ..core.outputs import claim_file
    from ..model.build import load_model, scale_mask, scale_model

    claim_file(args.out, args.force, suffix=".osim")  # before anything is built
    scale = parse_scale(args.scale)
    model = load_model(args.params)
    for key in scale:
        scale_mask(model, key)
    if (args.cohort is None) != (args.subject is None):
        raise CommandError("--cohort and --subject go together")
    try:  # after the checks of the arguments, which need no OpenSim
        import opensim  # noqa: F401
    except ImportError:
        raise CommandError("export-osim needs OpenSim: pip install 'neckjax[opensim]'") from None
    if args.subject is not None:
        from ..params.cohort_io import read_cohort
        from ..study.cohort import subject_model

        cohort = read_cohort(args.cohort)
        rows = cohort.subjects[cohort.subjects["subject"] == args.subject]
        if len(rows) != 1:
            raise CommandError(f"--subject: no subject {args.subject!r} in {args.cohort}; subjects: "
                               f"{', '.join(cohort.subject_ids)}")
        r = rows.iloc[0]
        model = subject_model(model, float(r["mass_kg"]), float(r["neck_length_m"]), str(r["sex"]))
    model = scale_model(model, {k: float(v) for k, v in scale.items()})
    info = export_osim(model, args.out, osim_path=args.osim, muscles=args.muscles, bushings=args.bushings,
                       meshes=not args.no_meshes, ligament_rate=args.ligament_rate, force=args.force)
    lig = ("ExpressionBasedPointToPointForce ligaments (rate-dependent, eq. 1-4)" if args.ligament_rate else
           "Ligament (quasi-static: OpenSim's Ligament has no rate dependence; --ligament-rate for eq. 1-4)")
    print(f"wrote {args.out}: {info['coordinates']} coordinates, {info['muscles']} DeGrooteFregly2016Muscle, "
          f"{info['ligaments']} {lig}, "
          f"{info['bushings']} bushings ({'on' if args.bushings else 'off'})"
          + (f"; copied {len(info['meshes_copied'])} mesh file(s) to {Path(args.out).parent / 'Geometry'}"
             if info["meshes_copied"] else ""))
    return 0


def add_parser(subparsers) -> None:
    s = subparsers.add_parser(
        "export-osim", help="write the model (any subject, any scale) as an OpenSim 4.x .osim file",
        description="Write the neckjax model as an OpenSim 4.x model: the 20-DOF joints, the model's masses and "
                    "inertias, DeGrooteFregly2016 muscles and the 80 ligaments as OpenSim Ligament forces with "
                    "the quasi-static force-length law (OpenSim's Ligament has no rate dependence: they equal "
                    "neckjax at m_rate = 0), or with --ligament-rate as ExpressionBasedPointToPointForce "
                    "elements with the rate-dependent law (eq. 1-4). Needs the opensim extra.")
    s.add_argument("--out", type=Path, required=True, help="output FILE.osim (meshes go to its folder's Geometry/)")
    s.add_argument("--scale", default=None,
                   help='scale factors as a JSON object (\'{"E_lin:ALL": 1.2}\') or a JSON file; keys as a '
                        "scenario's \"scale\"")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: packaged tables)")
    s.add_argument("--cohort", type=Path, default=None, help="cohort directory (with --subject)")
    s.add_argument("--subject", default=None, help="export this cohort subject's scaled model")
    s.add_argument("--muscles", choices=("rigid", "compliant"), default="rigid", help="tendon model")
    s.add_argument("--bushings", action="store_true", help="the rotational bushings apply force")
    s.add_argument("--no-meshes", action="store_true", help="leave the visual meshes out")
    s.add_argument("--ligament-rate", action="store_true",
                   help="ligaments with the rate-dependent law (eq. 1-4, natural logarithm) as "
                        "ExpressionBasedPointToPointForce elements instead of quasi-static Ligament forces")
    s.add_argument("--osim", type=Path, default=None, help="source .osim (default: the Mortensen 2018 model)")
    s.add_argument("--force", action="store_true",
                   help="replace an existing FILE.osim (and mesh files of other content in Geometry/)")
    s.set_defaults(func=_cmd_export_osim)
