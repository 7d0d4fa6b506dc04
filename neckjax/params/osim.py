"""Import of an OpenSim 4.x model file (.osim) into neckjax's parameter tables.

``neckjax import-osim [PATH] --out DIR`` reads the Mortensen et al. 2018 head-neck
model (the packaged copy without PATH, or any .osim of the same structure) and writes the tables
of ``neckjax/data/params/``:

- ``bodies.csv``       masses and inertias of Table S1 (default), mass centres of the .osim
- ``bodies_osim.csv``  the .osim's own masses and inertias (alternative)
- ``joints.csv``       parent/child bodies and the joint frames (translation, XYZ body-fixed angles)
- ``coordinates.csv``  the transform axes of every CustomJoint: axis, coordinate, linear slope
- ``muscles.csv``      the muscles' parameters and paper muscle group
- ``muscle_path_points.csv``  path points in the (merged) body frames
- ``bushings.csv``     the rotational BushingForces
- ``source.json``      file name, SHA-256 and licence of the source

Bodies welded to another body (ribcage, scapulae and clavicles to the spine; the jaw to the
skull) are merged into it: their path points are re-expressed in its frame and their mass
properties added (``bodies_osim.csv``).
"""

from __future__ import annotations

import hashlib
import json
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd

from ..core import units
from ..core.files import write_csv_atomic, write_text_atomic
from ..core.spatial import np_euler_xyz
from .resources import TABLE_S1_CSV
from .tables import read_xml

# Muscle groups of the paper (Kuo et al., Fig. 2), by .osim name prefix. Multifidus, the paper's
# 15th group, is not in the .osim.
MUSCLE_GROUP_PREFIXES = (
    ("hyoids", ("digastric", "Geniohyoid", "Mylohyoid", "Stylohyoid", "Sterno_hyoid",
                "SternoThyroid", "Omo_hyoid")),
    ("SCM", ("stern_mast", "cleid_mast", "cleid_occ")),
    ("scalenes", ("scalenus",)),
    ("longus_capitis", ("long_cap",)),
    ("longus_colli", ("long_col",)),
    ("trapezius", ("trap_",)),
    ("splenius_capitis", ("splen_cap",)),
    ("splenius_cervicis", ("splen_cerv",)),
    ("semispinalis_capitis", ("semi_cap",)),
    ("semispinalis_cervicis", ("semi_cerv",)),
    ("levator_scapulae", ("levator_scap",)),
    ("longissimus", ("longissi",)),
    ("iliocostalis", ("iliocost",)),
    ("suboccipitals", ("rectcap", "obl_cap")),
)
MUSCLE_GROUPS = tuple(g for g, _ in MUSCLE_GROUP_PREFIXES) + ("multifidus",)

MUSCLE_TAGS = ("Millard2012EquilibriumMuscle", "DeGrooteFregly2016Muscle", "Thelen2003Muscle")


def muscle_group(name: str) -> str:
    """Paper muscle group of an .osim muscle name; ValueError when none matches."""
    for group, prefixes in MUSCLE_GROUP_PREFIXES:
        if name.startswith(prefixes):
            return group
    raise ValueError(f"muscle {name!r} belongs to no known muscle group")


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    h.update(Path(path).read_bytes())
    return h.hexdigest()


def _text(elem: ET.Element, tag: str, where: str) -> str:
    child = elem.find(tag)
    if child is None or child.text is None:
        raise ValueError(f"{where}: missing <{tag}>")
    return child.text.strip()


def _floats(elem: ET.Element, tag: str, where: str, n: int | None = None) -> np.ndarray:
    s = _text(elem, tag, where)
    try:
        v = np.array([float(x) for x in s.split()])
    except ValueError:
        raise ValueError(f"{where}: <{tag}> is not numeric: {s!r}") from None
    if n is not None and v.size != n:
        raise ValueError(f"{where}: <{tag}> needs {n} numbers, has {v.size}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: <{tag}> is not finite: {s!r}")
    return v


def _linear_slope(fn: ET.Element, where: str) -> float:
    """Slope of a TransformAxis function that must be linear through the origin."""
    if fn.tag == "LinearFunction":
        a, b = _floats(fn, "coefficients", where, 2)
    elif fn.tag in ("SimmSpline", "NaturalCubicSpline"):
        x = _floats(fn, "x", where)
        y = _floats(fn, "y", where)
        if x.size != 2 or y.size != 2:
            raise ValueError(f"{where}: only two-point (linear) splines are supported, got {x.size}")
        a = (y[1] - y[0]) / (x[1] - x[0])
        b = y[0] - a * x[0]
    else:
        raise ValueError(f"{where}: unsupported transform function <{fn.tag}>")
    if abs(b) > 1e-12:
        raise ValueError(f"{where}: transform function does not pass through 0 (offset {b})")
    return float(a)


def _frame_transform(translation: np.ndarray, orientation: np.ndarray):
    """(R, p) of an offset frame in its parent: p_parent = R p_frame + translation."""
    return np_euler_xyz(orientation), translation


def parse_osim(path: str | Path) -> dict:
    """Read an .osim file into plain Python/numpy structures (no unit conversion needed: SI)."""
    path = Path(path)
    root = read_xml(path, ".osim")
    model = root.find("Model")
    if root.tag != "OpenSimDocument" or model is None:
        raise ValueError(f"{path}: not an OpenSim model document (no <OpenSimDocument><Model>)")
    where = str(path)

    bodies = {}
    for b in model.iter("Body"):
        name = b.get("name")
        w = f"{where}: body {name!r}"
        inertia = _floats(b, "inertia", w, 6)
        bodies[name] = dict(
            mass=float(_floats(b, "mass", w, 1)[0]),
            com=_floats(b, "mass_center", w, 3),
            inertia=inertia,
            meshes=[m.find("mesh_file").text for m in b.iter("Mesh") if m.find("mesh_file") is not None],
        )
    if not bodies:
        raise ValueError(f"{path}: the model has no bodies")

    def frames_of(j, w):
        out = {}
        fr = j.find("frames")
        if fr is None:
            raise ValueError(f"{w}: missing <frames>")
        for f in fr:
            parent = _text(f, "socket_parent", w).split("/")[-1]
            out[f.get("name")] = dict(
                body=parent,
                translation=_floats(f, "translation", w, 3),
                orientation=_floats(f, "orientation", w, 3),
            )
        return out

    joints, welds = [], []
    for tag in ("CustomJoint", "WeldJoint", "PinJoint", "BallJoint", "FreeJoint"):
        for j in model.iter(tag):
            name = j.get("name")
            w = f"{where}: joint {name!r}"
            frames = frames_of(j, w)
            pf = _text(j, "socket_parent_frame", w)
            cf = _text(j, "socket_child_frame", w)
            if pf not in frames or cf not in frames:
                raise ValueError(f"{w}: parent/child frame not among the joint's frames")
            rec = dict(name=name, parent=frames[pf], child=frames[cf])
            if tag == "WeldJoint":
                welds.append(rec)
                continue
            if tag != "CustomJoint":
                raise ValueError(f"{w}: unsupported joint type <{tag}>")
            coords = {}
            for c in j.iter("Coordinate"):
                cw = f"{w}: coordinate {c.get('name')!r}"
                coords[c.get("name")] = dict(
                    default=float(_floats(c, "default_value", cw, 1)[0]),
                    range=_floats(c, "range", cw, 2),
                    locked=_text(c, "locked", cw) == "true",
                    clamped=_text(c, "clamped", cw) == "true",
                )
            axes = []
            st = j.find("SpatialTransform")
            if st is None:
                raise ValueError(f"{w}: missing <SpatialTransform>")
            for ta in st:
                aw = f"{w}: {ta.get('name')}"
                kind = "rotation" if ta.get("name", "").startswith("rotation") else "translation"
                fn = list(ta)[-1]
                cnode = ta.find("coordinates")
                cname = cnode.text.strip() if cnode is not None and cnode.text else ""
                axis = _floats(ta, "axis", aw, 3)
                if not cname:
                    if fn.tag != "Constant" or abs(float(_text(fn, "value", aw))) > 0:
                        raise ValueError(f"{aw}: only zero constant axes without a coordinate are supported")
                    continue
                if cname not in coords:
                    raise ValueError(f"{aw}: coordinate {cname!r} is not a coordinate of the joint")
                axes.append(dict(transform_axis=ta.get("name"), kind=kind, axis=axis,
                                 coordinate=cname, slope=_linear_slope(fn, aw)))
            rec.update(coordinates=coords, axes=axes)
            joints.append(rec)

    muscles = []
    for tag in MUSCLE_TAGS:
        for m in model.iter(tag):
            name = m.get("name")
            w = f"{where}: muscle {name!r}"
            pps = m.find("GeometryPath/PathPointSet/objects")
            if pps is None:
                raise ValueError(f"{w}: missing path points")
            points = []
            for p in pps:
                if p.tag != "PathPoint":
                    raise ValueError(f"{w}: unsupported path point type <{p.tag}>")
                points.append(dict(
                    name=p.get("name"),
                    body=_text(p, "socket_parent_frame", w).split("/")[-1],
                    location=_floats(p, "location", w, 3),
                ))
            if len(points) < 2:
                raise ValueError(f"{w}: a path needs at least two points")
            if m.find("GeometryPath/PathWrapSet/objects") is not None and len(m.find("GeometryPath/PathWrapSet/objects")):
                raise ValueError(f"{w}: wrapping surfaces are not supported")
            muscles.append(dict(
                name=name,
                max_isometric_force=float(_floats(m, "max_isometric_force", w, 1)[0]),
                optimal_fiber_length=float(_floats(m, "optimal_fiber_length", w, 1)[0]),
                tendon_slack_length=float(_floats(m, "tendon_slack_length", w, 1)[0]),
                pennation_angle_at_optimal=float(_floats(m, "pennation_angle_at_optimal", w, 1)[0]),
                points=points,
            ))

    bushings = []
    for bf in model.iter("BushingForce"):
        name = bf.get("name")
        w = f"{where}: bushing {name!r}"
        bushings.append(dict(
            name=name,
            frame1=_text(bf, "socket_frame1", w).split("/")[-1],
            frame2=_text(bf, "socket_frame2", w).split("/")[-1],
            rotational_stiffness=_floats(bf, "rotational_stiffness", w, 3),
            rotational_damping=_floats(bf, "rotational_damping", w, 3),
            translational_stiffness=_floats(bf, "translational_stiffness", w, 3),
            translational_damping=_floats(bf, "translational_damping", w, 3),
        ))

    couplers = []
    for c in model.iter("CoordinateCouplerConstraint"):
        w = f"{where}: constraint {c.get('name')!r}"
        fn = c.find("coupled_coordinates_function")
        if fn is None or not len(fn):
            raise ValueError(f"{w}: missing coupled_coordinates_function")
        fn = fn[0]
        couplers.append(dict(
            name=c.get("name"),
            independent=_text(c, "independent_coordinate_names", w),
            dependent=_text(c, "dependent_coordinate_name", w),
            x=_floats(fn, "x", w), y=_floats(fn, "y", w), function=fn.tag,
        ))

    gravity = _floats(model, "gravity", where, 3)
    for b, _ in [(w["child"]["body"], 0) for w in welds] + [(j["child"]["body"], 0) for j in joints]:
        if b not in bodies:
            raise ValueError(f"{path}: joint child {b!r} is not a body")
    return dict(bodies=bodies, joints=joints, welds=welds, muscles=muscles, bushings=bushings,
                couplers=couplers, gravity=gravity, name=model.get("name"))


def _merge_welds(osim: dict):
    """Map every body to the body it is welded into, with the transform into that body's frame.

    Returns ``{body: (root_body, R, p)}`` with ``x_root = R x_body + p``.
    """
    weld_of = {}
    for w in osim["welds"]:
        Rp, pp = _frame_transform(w["parent"]["translation"], w["parent"]["orientation"])
        Rc, pc = _frame_transform(w["child"]["translation"], w["child"]["orientation"])
        # x_parent = Rp (Rc^T (x_child - pc)) + pp
        R = Rp @ Rc.T
        weld_of[w["child"]["body"]] = (w["parent"]["body"], R, pp - R @ pc)
    out = {}
    for b in osim["bodies"]:
        R, p, cur = np.eye(3), np.zeros(3), b
        while cur in weld_of:
            parent, R1, p1 = weld_of[cur]
            R, p, cur = R1 @ R, R1 @ p + p1, parent
        out[b] = (cur, R, p)
    return out


def _inertia_matrix(v6):
    ixx, iyy, izz, ixy, ixz, iyz = v6
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def _triangle_violations(ixx, iyy, izz, tol=0.0):
    return [(a, b, c) for a, b, c in ((ixx, iyy, izz), (iyy, izz, ixx), (izz, ixx, iyy)) if a + b < c - tol]


def import_osim(path: str | Path, out: str | Path, table_s1: str | Path | None = None) -> dict:
    """Convert an .osim model into neckjax's parameter tables in directory ``out``.

    Args:
        path: the .osim file.
        out: output directory (created); files are written only after the whole model parsed.
        table_s1: Table S1 masses and inertias (``params/table_s1.csv`` by default).

    Returns:
        dict of the DataFrames written, keyed by file stem.
    """
    osim = parse_osim(path)
    merged = _merge_welds(osim)
    main_bodies = [b for b in osim["bodies"] if merged[b][0] == b]
    # Moving bodies in tree order (parents first): the CustomJoint children.
    joints = osim["joints"]
    child_of = {j["child"]["body"]: j for j in joints}
    order, frontier = [], [b for b in main_bodies if child_of.get(b, {"parent": {"body": "ground"}})["parent"]["body"] == "ground"]
    while frontier:
        b = frontier.pop(0)
        order.append(b)
        frontier += [j["child"]["body"] for j in joints if merged.get(j["parent"]["body"], ("ground",))[0] == b]
    if set(order) != set(main_bodies):
        raise ValueError(f"{path}: bodies {sorted(set(main_bodies) - set(order))} are not connected to ground")

    def in_main(body, x):
        root, R, p = merged[body]
        return root, R @ np.asarray(x) + p

    # --- bodies (.osim composite mass properties) ---------------------------------------------
    rows_osim = []
    for b in order:
        parts = [n for n in osim["bodies"] if merged[n][0] == b]
        m_tot, c_tot, I_tot = 0.0, np.zeros(3), np.zeros((3, 3))
        for n in parts:
            bd = osim["bodies"][n]
            m_tot += bd["mass"]
            c_tot += bd["mass"] * in_main(n, bd["com"])[1]
        c_tot = c_tot / m_tot if m_tot > 0 else osim["bodies"][b]["com"]
        for n in parts:
            bd = osim["bodies"][n]
            _, R, _ = merged[n]
            c = in_main(n, bd["com"])[1] - c_tot
            I_tot += R @ _inertia_matrix(bd["inertia"]) @ R.T + bd["mass"] * (c @ c * np.eye(3) - np.outer(c, c))
        rows_osim.append(dict(body=b, mass_kg=m_tot, com_x_m=c_tot[0], com_y_m=c_tot[1], com_z_m=c_tot[2],
                              Ixx_kgm2=I_tot[0, 0], Iyy_kgm2=I_tot[1, 1], Izz_kgm2=I_tot[2, 2],
                              Ixy_kgm2=I_tot[0, 1], Ixz_kgm2=I_tot[0, 2], Iyz_kgm2=I_tot[1, 2],
                              merged=" ".join(p for p in parts if p != b)))
    bodies_osim = pd.DataFrame(rows_osim)

    # --- bodies (Table S1 masses and inertias, .osim mass centres) ----------------------------
    from .tables import read_table

    s1_path = Path(table_s1) if table_s1 is not None else TABLE_S1_CSV
    s1 = read_table(s1_path, {"body": "str", "mass_kg": "nonneg", "I_AP_kgcm2": "nonneg", "I_LR_kgcm2": "nonneg",
                              "I_SI_kgcm2": "nonneg"})
    missing = set(order) - set(s1["body"])
    if missing:
        raise ValueError(f"{s1_path}: no Table S1 row for bodies {sorted(missing)}")
    rows = []
    for b in order:
        r = s1.loc[s1["body"] == b].iloc[0]
        # Table S1: AP -> x, SI -> y, LR -> z (OpenSim axes)
        ixx, iyy, izz = (r["I_AP_kgcm2"] * units.KG_CM2, r["I_SI_kgcm2"] * units.KG_CM2, r["I_LR_kgcm2"] * units.KG_CM2)
        o = bodies_osim.loc[bodies_osim["body"] == b].iloc[0]
        note = ""
        if _triangle_violations(ixx, iyy, izz):
            note = "Table S1 moments violate the triangle inequality"
            warnings.warn(f"Table S1 inertia of {b} violates the triangle inequality "
                          f"(Ixx={ixx:.3g}, Iyy={iyy:.3g}, Izz={izz:.3g} kg m^2); kept as published",
                          stacklevel=2)
        rows.append(dict(body=b, mass_kg=float(r["mass_kg"]), com_x_m=o["com_x_m"], com_y_m=o["com_y_m"],
                         com_z_m=o["com_z_m"], Ixx_kgm2=ixx, Iyy_kgm2=iyy, Izz_kgm2=izz,
                         Ixy_kgm2=0.0, Ixz_kgm2=0.0, Iyz_kgm2=0.0, note=note))
    bodies = pd.DataFrame(rows)

    # --- joints and coordinates ---------------------------------------------------------------
    jrows, crows = [], []
    for b in order:
        j = child_of[b]
        pb, pt = j["parent"]["body"], j["parent"]["translation"]
        pr = j["parent"]["orientation"]
        if pb != "ground":
            root, R, p = merged[pb]
            if pb != root:
                raise ValueError(f"{path}: joint {j['name']!r} hangs on welded body {pb!r} (unsupported)")
        cb = j["child"]["body"]
        jrows.append(dict(joint=j["name"], parent_body=pb, child_body=cb,
                          parent_x_m=pt[0], parent_y_m=pt[1], parent_z_m=pt[2],
                          parent_rx_rad=pr[0], parent_ry_rad=pr[1], parent_rz_rad=pr[2],
                          child_x_m=j["child"]["translation"][0], child_y_m=j["child"]["translation"][1],
                          child_z_m=j["child"]["translation"][2], child_rx_rad=j["child"]["orientation"][0],
                          child_ry_rad=j["child"]["orientation"][1], child_rz_rad=j["child"]["orientation"][2]))
        for a in j["axes"]:
            c = j["coordinates"][a["coordinate"]]
            crows.append(dict(joint=j["name"], transform_axis=a["transform_axis"], kind=a["kind"],
                              coordinate=a["coordinate"], axis_x=a["axis"][0], axis_y=a["axis"][1],
                              axis_z=a["axis"][2], slope=a["slope"], default_value=c["default"],
                              range_min=c["range"][0], range_max=c["range"][1],
                              locked_in_osim=c["locked"], clamped_in_osim=c["clamped"]))
    joints_df, coords_df = pd.DataFrame(jrows), pd.DataFrame(crows)

    # --- muscles ------------------------------------------------------------------------------
    mrows, prows = [], []
    for m in osim["muscles"]:
        mrows.append(dict(muscle=m["name"], group=muscle_group(m["name"]),
                          max_isometric_force_N=m["max_isometric_force"],
                          optimal_fiber_length_m=m["optimal_fiber_length"],
                          tendon_slack_length_m=m["tendon_slack_length"],
                          pennation_angle_at_optimal_rad=m["pennation_angle_at_optimal"]))
        for i, p in enumerate(m["points"]):
            if p["body"] not in merged:
                raise ValueError(f"{path}: muscle {m['name']!r} path point on unknown body {p['body']!r}")
            root, x = in_main(p["body"], p["location"])
            prows.append(dict(muscle=m["name"], point=i, point_name=p["name"], osim_body=p["body"],
                              body=root, x_m=x[0], y_m=x[1], z_m=x[2]))
    muscles_df, points_df = pd.DataFrame(mrows), pd.DataFrame(prows)

    brows = []
    for bf in osim["bushings"]:
        for k in ("frame1", "frame2"):
            if bf[k] not in merged or merged[bf[k]][0] != bf[k]:
                raise ValueError(f"{path}: bushing {bf['name']!r} {k} {bf[k]!r} must be a moving body frame")
        if np.any(bf["translational_stiffness"]) or np.any(bf["translational_damping"]):
            raise ValueError(f"{path}: bushing {bf['name']!r} has translational terms (unsupported)")
        ks, ds = bf["rotational_stiffness"], bf["rotational_damping"]
        brows.append(dict(bushing=bf["name"], frame1=bf["frame1"], frame2=bf["frame2"],
                          k_x_Nm_per_rad=ks[0], k_y_Nm_per_rad=ks[1], k_z_Nm_per_rad=ks[2],
                          d_x_Nms_per_rad=ds[0], d_y_Nms_per_rad=ds[1], d_z_Nms_per_rad=ds[2]))
    bushings_df = pd.DataFrame(brows)

    cprows = []
    for c in osim["couplers"]:
        for x, y in zip(c["x"], c["y"]):
            cprows.append(dict(constraint=c["name"], independent=c["independent"], dependent=c["dependent"],
                               function=c["function"], x=x, y=y))
    couplers_df = pd.DataFrame(cprows, columns=["constraint", "independent", "dependent", "function", "x", "y"])

    source = dict(file=Path(path).name, sha256=sha256(path), model=osim["name"],
                  gravity_m_s2=osim["gravity"].tolist(),
                  licence="MIT (Mortensen, Vasavada & Merryweather 2018; see params/README.md)",
                  table_s1=s1_path.name)

    tables = dict(bodies=bodies, bodies_osim=bodies_osim, joints=joints_df, coordinates=coords_df,
                  muscles=muscles_df, muscle_path_points=points_df, bushings=bushings_df,
                  couplers=couplers_df)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for stem, df in tables.items():
        write_csv_atomic(df, out / f"{stem}.csv")
    write_text_atomic(json.dumps(source, indent=2) + "\n", out / "source.json")
    return tables
