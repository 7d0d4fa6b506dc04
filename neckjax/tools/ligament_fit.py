"""Placing the 80 ligaments: attachment pairs fitted to the tables' rest lengths."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..params import resources
from ..params import tables as io
from .ligament_landmarks import Atlas, LowerVertebra, Site, Skull, joint_margin
from .vtp_mesh import (
    MM,
    Mesh,
    border,
    closest_points,
    extreme,
    mirror,
    read_vtp,
    sample_curve,
    section,
    surface_distance,
    within,
)

DEFAULT_GEOMETRY = resources.GEOMETRY_DIR  # the packaged bone meshes of the source .osim
DEFAULT_TABLE = resources.LIGAMENT_TABLES_CSV  # the packaged Tables S2-S3

MAX_OFF_SURFACE = 2.0 * MM  # an attachment may sit this far from its bone surface
W_OFF = 4.0  # 1 mm of the length error taken up off the surface costs like 4 mm of sliding
MIRROR_TOL = 1.0 * MM  # a right-side candidate's mirror image must lie this close to the bone
AF_ANGLE_DEG = 60.0  # annulus fibres: angle from the horizontal (Kuo et al., Supplementary B)
AF_ANGLE_TOL_DEG = 0.05  # accepted deviation of a candidate fibre from AF_ANGLE_DEG

#: mesh file of each body of the model
GEOMETRY_FILES = {"spine": "tlspine.vtp", "cerv7": "rotatedcerv7.vtp", "cerv6": "cerv6.vtp",
                  "cerv5": "cerv5.vtp", "cerv4": "cerv4.vtp", "cerv3": "cerv3.vtp", "cerv2": "cerv2.vtp",
                  "cerv1": "cerv1.vtp", "skull": "skull.vtp"}
#: intervertebral joints below C2: (element joint name, table joint, inferior body, superior body)
LOWER_JOINTS = (("T1C7", "T1-C7", "spine", "cerv7"), ("C7C6", "C7-C6", "cerv7", "cerv6"),
                ("C6C5", "C6-C5", "cerv6", "cerv5"), ("C5C4", "C5-C4", "cerv5", "cerv4"),
                ("C4C3", "C4-C3", "cerv4", "cerv3"), ("C3C2", "C3-C2", "cerv3", "cerv2"))

PARAM_COLUMNS = ("rest_length_mm", "area_mm2", "toe_strain", "E_toe_MPa", "E_lin_MPa", "m_rate")
COLUMNS = ("ligament", "group", "joint", "side", "body1", "x1_m", "y1_m", "z1_m", "body2", "x2_m",
           "y2_m", "z2_m", *PARAM_COLUMNS, "table_joint", "table_ligament", "length_fraction",
           "area_fraction", "landmark1", "landmark2", "neutral_length_mm", "landmark_length_mm")


@dataclass
class Fit:
    """A placed element: ground points (neutral) and the numbers reported for it."""

    p1: np.ndarray
    p2: np.ndarray
    landmark_length: float
    slide: tuple[float, float]  # distance of each final point from its landmark, m
    off: float  # length taken up off the surface, per end, m


def fit_pair(s1: Site, s2: Site, length: float, *, mesh1: Mesh | None = None, mesh2: Mesh | None = None,
             through=None, w_through: float = 1.0, angle_deg: float | None = None,
             mirror_mesh1: Mesh | None = None, mirror_mesh2: Mesh | None = None,
             fixed1: bool = False) -> Fit:
    """Choose attachment points on the two regions so that their distance is ``length``.

    Minimises ``|c1 - a1|^2 + |c2 - a2|^2 + (W_OFF s)^2 [+ w_through e^2]`` over region points
    ``c1``, ``c2`` (``a`` the landmarks, ``s = | |c2 - c1| - length | / 2`` the error per end
    left to take up off the surface, ``e`` the distance of the segment from ``through``), with
    ``s <= MAX_OFF_SURFACE`` and, if ``angle_deg`` is given, the segment's angle from the
    horizontal plane within :data:`AF_ANGLE_TOL_DEG` of it. The remaining error is then taken up
    by moving both ends along the segment (by at most ``MAX_OFF_SURFACE``; only the second end if
    ``fixed1``, which then takes the whole error and ``s`` doubles). Regions of sided sites keep
    only points whose mirror image ``z -> -z`` lies within :data:`MIRROR_TOL` of ``mirror_mesh``
    (the same bone); that distance counts against the end's off-surface allowance, so both the
    right point and its mirror image stay within ``MAX_OFF_SURFACE`` of the bone.
    """
    P, Q = s1.region, s2.region
    pen1, pen2 = np.zeros(len(P)), np.zeros(len(Q))
    if s1.sided and mirror_mesh1 is not None:
        pen1 = surface_distance(mirror_mesh1, mirror(P))
        P, pen1 = P[pen1 <= MIRROR_TOL], pen1[pen1 <= MIRROR_TOL]
    if s2.sided and mirror_mesh2 is not None:
        pen2 = surface_distance(mirror_mesh2, mirror(Q))
        Q, pen2 = Q[pen2 <= MIRROR_TOL], pen2[pen2 <= MIRROR_TOL]
    if len(P) == 0 or len(Q) == 0:
        raise ValueError("no candidate attachment points left (mirror image too far from the mesh)")
    # an end may go off its surface by MAX_OFF_SURFACE, less what its mirror image is off already
    budget1, budget2 = MAX_OFF_SURFACE - pen1, MAX_OFF_SURFACE - pen2
    a1, a2 = s1.landmark, s2.landmark
    c1 = ((P - a1) ** 2).sum(1) + (W_OFF * pen1) ** 2
    c2 = ((Q - a2) ** 2).sum(1) + (W_OFF * pen2) ** 2
    best = (np.inf, None, None)
    fallback = (np.inf, None, None)
    for s in range(0, len(P), 512):
        d = Q[None, :, :] - P[s:s + 512, None, :]
        L = np.linalg.norm(d, axis=-1)
        off = np.abs(L - length) / (1 if fixed1 else 2)
        cost = c1[s:s + 512, None] + c2[None, :] + (W_OFF * off) ** 2
        room = budget2[None, :] if fixed1 else np.minimum(budget1[s:s + 512, None], budget2[None, :])
        ok = off <= room
        if angle_deg is not None:
            ang = np.degrees(np.arcsin(np.abs(d[..., 1]) / np.maximum(L, 1e-12)))
            ok &= np.abs(ang - angle_deg) <= AF_ANGLE_TOL_DEG
        if through is not None:
            cost = cost + w_through * _segment_distance(P[s:s + 512, None, :], Q[None, :, :], through) ** 2
        i = np.unravel_index(np.argmin(np.where(ok, cost, np.inf)), cost.shape)
        if ok[i] and cost[i] < best[0]:
            best = (cost[i], s + i[0], i[1])
        j = np.unravel_index(np.argmin(off - room), off.shape)
        if off[j] - room[j if not fixed1 else (0, j[1])] < fallback[0]:
            fallback = (off[j] - room[j if not fixed1 else (0, j[1])], s + j[0], j[1])
    _, i, j = best if best[1] is not None else fallback
    p1, p2 = P[i].copy(), Q[j].copy()
    L = np.linalg.norm(p2 - p1)
    u = (p2 - p1) / L
    cap = budget2[j] if fixed1 else min(budget1[i], budget2[j])
    half = np.clip((length - L) / (1 if fixed1 else 2), -cap, cap)
    p1, p2 = (p1 if fixed1 else p1 - half * u), p2 + half * u
    return Fit(p1, p2, float(np.linalg.norm(a2 - a1)),
               (float(np.linalg.norm(p1 - a1)), float(np.linalg.norm(p2 - a2))), float(abs(half)))


def _segment_distance(a, b, c):
    ab = b - a
    t = np.clip(((c - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0, 1)
    return np.linalg.norm(a + t[..., None] * ab - c, axis=-1)


# --- the 80 elements ----------------------------------------------------------------------------

def _neutral_transforms(params_dir=None):
    """Body rotations and origins (ground frame) at the neutral posture, from the model built
    without ligaments."""
    import jax
    import jax.numpy as jnp

    from ..kinematics import chain as kinematics
    from ..model import build as model

    d = Path(params_dir) if params_dir is not None else io.PARAMS_DIR
    names = ["bodies", "joints", "coordinates", "muscles", "muscle_path_points", "bushings"]
    tables = {n: io.read_table(d / f"{n}.csv", n) for n in names}
    tables["ligaments"] = pd.DataFrame(columns=list(io.SCHEMAS["ligaments"]))
    with jax.enable_x64(True):
        mdl = model.build_model(tables, dtype=jnp.float64)
        R, p = kinematics.forward_kinematics_by_body(mdl, jnp.zeros(mdl.topology.n_dof, dtype=jnp.float64))
    names = mdl.topology.body_names
    t1c7 = np.asarray(mdl.joints.parent_p[names.index("cerv7") - 1], float)  # joint on the torso
    return {b: (np.asarray(R[i], float), np.asarray(p[i], float)) for i, b in enumerate(names)}, t1c7


def read_ligament_table(path: str | Path) -> pd.DataFrame:
    """Tables S2-S3 (``joint, ligament, rest_length_mm, area_mm2, toe_strain, E_toe_MPa,
    E_lin_MPa, m_rate``), checked: positive values, no duplicate rows."""
    schema = {"joint": "str", "ligament": "str", **{c: "pos" for c in PARAM_COLUMNS}}
    schema["m_rate"] = "nonneg"
    df = io.read_table(path, schema)
    dup = df.duplicated(["joint", "ligament"])
    if dup.any():
        r = df[dup].iloc[0]
        raise ValueError(f"{path}: duplicate row {r['joint']!r} / {r['ligament']!r}")
    return df


@dataclass
class _Element:
    name: str
    group: str
    joint: str
    side: str
    body1: str
    body2: str
    fit: Fit
    table: tuple[str, str]
    text1: str
    text2: str
    length_fraction: float = 1.0
    area_fraction: float = 1.0


def _swap_sides(text: str) -> str:
    """The description of the mirror image: right <-> left, z=+a <-> z=-a."""
    t = text.replace("right", "\0").replace("left", "right").replace("\0", "left")
    return t.replace("z=+", "\0").replace("z=-", "z=+").replace("\0", "z=-")


def _describe(text: str, slide: float, off: float) -> str:
    t = f"{text}; slid {slide / MM:.1f} mm"
    return t + (f", {off / MM:.2f} mm off the bone along the element" if off > 5e-6 else "")


def place_ligaments(geometry_dir: str | Path = DEFAULT_GEOMETRY, table_csv: str | Path = DEFAULT_TABLE,
                    params_dir: str | Path | None = None) -> pd.DataFrame:
    """Place the 80 ligament elements on the bone meshes; one row per element (see ``COLUMNS``).

    Args:
        geometry_dir: folder of the ``.vtp`` bone meshes (``GEOMETRY_FILES``).
        table_csv: Tables S2-S3 of Kuo et al. (``joint, ligament, rest_length_mm, ...``).
        params_dir: the model tables giving the neutral-posture body transforms (``params/``).

    Raises:
        FileNotFoundError, ValueError: missing or malformed mesh or table.
    """
    table = read_ligament_table(table_csv)
    rows = {(r.joint, r.ligament): r for r in table.itertuples()}
    geometry_dir = Path(geometry_dir)
    meshes = {b: read_vtp(geometry_dir / f) for b, f in GEOMETRY_FILES.items()}
    X, t1c7 = _neutral_transforms(params_dir)
    G = {b: meshes[b].transformed(*X[b]) for b in GEOMETRY_FILES}

    def l0(tj, lig, frac=1.0):
        key = (tj, lig)
        if key not in rows:
            raise ValueError(f"{table_csv}: no row for joint {tj!r}, ligament {lig!r}")
        return rows[key].rest_length_mm * MM * frac

    # T1 is the top of the torso mesh: keep what reaches within 35 mm below the T1-C7 joint
    sp = G["spine"]
    top = sp.corners[:, :, 1].max(1) >= t1c7[1] - 35 * MM
    V = {"spine": LowerVertebra("spine", sp.subset(top), y_min=t1c7[1] - 10 * MM)}
    for b in ("cerv7", "cerv6", "cerv5", "cerv4", "cerv3", "cerv2"):
        V[b] = LowerVertebra(b, G[b])
    label = {"spine": "T1", "cerv7": "C7", "cerv6": "C6", "cerv5": "C5", "cerv4": "C4", "cerv3": "C3",
             "cerv2": "C2", "cerv1": "C1", "skull": "skull"}
    out: list[_Element] = []

    def near(points, center, radius):
        r = within(points, center, radius)
        if len(r) == 0:
            raise ValueError(f"no mesh points within {radius / MM:.0f} mm of a landmark at {center}")
        return r

    # ---- lower joints: T1-C7 ... C3-C2 ------------------------------------------------------
    for jn, tj, lo, up in LOWER_JOINTS:
        A, B = V[lo], V[up]
        la, lb = label[lo], label[up]
        w, D = max(A.w_c, B.w_c), max(A.depth, B.depth)
        z_lf = 0.5 * w

        def add(group, side, f, table_lig, t1, t2, **kw):
            out.append(_Element(f"{group}_{jn}" + (f"_{side}" if side else ""), group, jn, side, lo, up, f,
                                (tj, table_lig), t1, t2, **kw))

        # ALL: anterior faces of the bodies, mid-sagittal, from the endplate corners
        a, b = A.corner("AS"), B.corner("AI")
        f = fit_pair(Site(a, near(A.face("A"), a, 6 * MM)), Site(b, near(B.face("A"), b, 6 * MM)),
                     l0(tj, "Anterior Longitudinal Ligament"))
        add("ALL", "", f, "Anterior Longitudinal Ligament",
            f"{la} body antero-superior corner (z=0 section), anterior face",
            f"{lb} body antero-inferior corner (z=0 section), anterior face")
        # PLL: posterior faces of the bodies
        a, b = A.corner("PS"), B.corner("PI")
        f = fit_pair(Site(a, near(A.face("P"), a, 6 * MM)), Site(b, near(B.face("P"), b, 6 * MM)),
                     l0(tj, "Posterior Longitudinal Ligament"))
        add("PLL", "", f, "Posterior Longitudinal Ligament",
            f"{la} body postero-superior corner (z=0 section), posterior face",
            f"{lb} body postero-inferior corner (z=0 section), posterior face")
        # LF: between the laminae, paramedian plane z = w/2
        a, ra = A.lamina("S", z_lf)
        b, rb = B.lamina("I", z_lf)
        f = fit_pair(Site(a, near(ra, a, 6 * MM), True), Site(b, near(rb, b, 6 * MM), True),
                     l0(tj, "Ligamentum Flavum"), mirror_mesh1=A.mesh, mirror_mesh2=B.mesh)
        add("LF", "R", f, "Ligamentum Flavum",
            f"{la} lamina upper edge, canal side (section z=+{z_lf / MM:.1f} mm)",
            f"{lb} lamina lower edge, canal side (section z=+{z_lf / MM:.1f} mm)")
        # CL: across the facet capsule, through its centre
        a, ra = A.facet("S", w, D)
        b, rb = B.facet("I", w, D)
        f = fit_pair(Site(a, near(ra, a, 6 * MM), True), Site(b, near(rb, b, 6 * MM), True),
                     l0(tj, "Capsular Ligament"), through=0.5 * (a + b), mirror_mesh1=A.mesh, mirror_mesh2=B.mesh)
        add("CL", "R", f, "Capsular Ligament", f"{la} superior articular facet (top of the right pillar)",
            f"{lb} inferior articular facet (bottom of the right pillar)")
        # ISL: between the spinous processes, from their mid-length
        a, b = A.spinous_mid("S"), B.spinous_mid("I")
        f = fit_pair(Site(a, near(A.spinous_border("S"), a, 10 * MM)),
                     Site(b, near(B.spinous_border("I"), b, 10 * MM)), l0(tj, "Interspinous Ligament"))
        add("ISL", "", f, "Interspinous Ligament", f"{la} spinous process upper border at mid-length",
            f"{lb} spinous process lower border at mid-length")
        # LN: posterior to the spinous tips
        a, b = A.tip(), B.tip()
        f = fit_pair(Site(a, near(A.spinous_border("P"), a, 30 * MM)),
                     Site(b, near(B.spinous_border("P"), b, 30 * MM)), l0(tj, "Ligamentum Nuchae"))
        add("LN", "", f, "Ligamentum Nuchae", f"{la} spinous tip (most posterior point), posterior border",
            f"{lb} spinous tip (most posterior point), posterior border")
        # AF: anterior annulus fibres at +-60 deg, crossing in the mid-sagittal plane
        L = l0(tj, "Annulus Fibrosus Fibers")
        h = B.corner("AI")[1] - A.corner("AS")[1]
        a0 = max(0.5 * MM, h / (2 * np.tan(np.radians(AF_ANGLE_DEG))))
        la0, lb0 = A.corner("AS", a0), B.corner("AI", -a0)
        best = None
        for z in np.arange(0.5, 8.01, 0.125) * MM:
            fa, fb = A.face("A", z), B.face("A", -z)
            s1 = Site(la0, near(fa, la0, 10 * MM), True)
            s2 = Site(lb0, near(fb, lb0, 10 * MM), True)
            f = fit_pair(s1, s2, L, angle_deg=AF_ANGLE_DEG, mirror_mesh1=A.mesh, mirror_mesh2=B.mesh)
            cost = sum(d ** 2 for d in f.slide) + (W_OFF * f.off) ** 2
            ang = np.degrees(np.arcsin(abs(f.p2[1] - f.p1[1]) / np.linalg.norm(f.p2 - f.p1)))
            if abs(ang - AF_ANGLE_DEG) > AF_ANGLE_TOL_DEG:
                cost = np.inf
            if best is None or cost < best[0]:
                best = (cost, f)
        f = best[1]
        add("AF", "R", f, "Annulus Fibrosus Fibers",
            f"{la} anterior face near the superior endplate, right (section z=+{f.p1[2] / MM:.2f} mm)",
            f"{lb} anterior face near the inferior endplate, left (section z={f.p2[2] / MM:.2f} mm)")

    # ---- upper cervical spine --------------------------------------------------------------
    C2 = V["cerv2"]
    C1 = Atlas(G["cerv1"])
    S = Skull(G["skull"], C1.x_c)
    z_lf2 = 0.5 * C2.w_c
    c1_ifacet, c1_lm = C1.facet("I")
    c1_sfacet, _ = C1.facet("S")

    def add_up(group, jn, side, lo, up, f, tj, table_lig, t1, t2, **kw):
        out.append(_Element(f"{group}_{jn}" + (f"_{side}" if side else ""), group, jn, side, lo, up, f,
                            (tj, table_lig), t1, t2, **kw))

    ant_out = border(C1.anterior, 1, 0, 1.0)
    post_out = border(C1.posterior, 1, 0, -1.0)
    # AAA membrane (ALL_C2C1): C2 anterior face at the atlanto-axial joint level -> C1 anterior arch
    a = C2.face("A")[np.argmin(np.abs(C2.face("A")[:, 1] - c1_ifacet[1]))]
    b = extreme(C1.anterior, (1, -1, 0))
    f = fit_pair(Site(a, near(C2.face("A"), a, 12 * MM)), Site(b, near(C1.anterior, b, 6 * MM)),
                 l0("C2-C1", "Anterior Atlanto-Axial Membrane"))
    add_up("ALL", "C2C1", "", "cerv2", "cerv1", f, "C2-C1", "Anterior Atlanto-Axial Membrane",
           "C2 anterior face at the level of the C1 inferior facets (z=0)",
           "C1 anterior arch antero-inferior corner (z=0)")
    # PAA membrane (LF_C2C1): C1 posterior arch lower border -> C2 lamina upper border below it
    arch1 = min((sample_curve(c) for c in section(C1.mesh, 2, z_lf2)), key=lambda c: c[:, 0].min())
    low1 = border(arch1, 0, 1, -1.0)
    b = low1[np.argmin(low1[:, 1])]
    up2 = border(C2.sagittal(z_lf2)[1], 0, 1, 1.0)
    a = up2[np.argmin(np.abs(up2[:, 0] - b[0]))]
    f = fit_pair(Site(a, near(up2, a, 8 * MM), True), Site(b, near(low1, b, 8 * MM), True),
                 l0("C2-C1", "Posterior Atlanto-Axial Membrane"), mirror_mesh1=C2.mesh, mirror_mesh2=C1.mesh)
    add_up("LF", "C2C1", "R", "cerv2", "cerv1", f, "C2-C1", "Posterior Atlanto-Axial Membrane",
           f"C2 lamina upper border below the C1 arch's lowest point (section z=+{z_lf2 / MM:.1f} mm)",
           f"C1 posterior arch lower border, lowest point (section z=+{z_lf2 / MM:.1f} mm)")
    # CL_C2C1: the lateral atlanto-axial joint; the C1 lateral mass and the C2 pillar meet (the
    # meshes interpenetrate), so the capsule is placed across the joint's lateral margin: the most
    # lateral point where the two surfaces meet, the element running from C2 below it to C1 above
    c = joint_margin(C2.pillar(), c1_lm)
    a, b = closest_points(C2.mesh, c)[0][0], closest_points(C1.mesh, c)[0][0]
    r2 = within(C2.samples, c, 12 * MM)
    r1 = within(c1_lm, c, 12 * MM)
    f = fit_pair(Site(a, r2[r2[:, 1] <= c[1]], True), Site(b, r1[r1[:, 1] >= c[1]], True),
                 l0("C2-C1", "Capsular Ligament"), through=c, w_through=4.0, mirror_mesh1=C2.mesh,
                 mirror_mesh2=C1.mesh)
    add_up("CL", "C2C1", "R", "cerv2", "cerv1", f, "C2-C1", "Capsular Ligament",
           "C2 below the lateral margin of the right lateral atlanto-axial joint",
           "C1 lateral mass above the lateral margin of the joint (line through the margin)")
    # LN_C2C1: C2 spinous tip -> C1 posterior tubercle
    a, b = C2.tip(), C1.posterior[np.argmin(C1.posterior[:, 0])]
    f = fit_pair(Site(a, near(C2.spinous_border("P"), a, 30 * MM)), Site(b, near(post_out, b, 8 * MM)),
                 l0("C2-C1", "Ligamentum Nuchae"))
    add_up("LN", "C2C1", "", "cerv2", "cerv1", f, "C2-C1", "Ligamentum Nuchae",
           "C2 spinous tip (most posterior point), posterior border", "C1 posterior tubercle (most posterior point)")
    # CLT: transverse ligament, two halves: posterior dens (z=0) -> C1 lateral-mass medial tubercle
    y_t = C1.anterior[:, 1].mean()
    dens_back = border(C2.body, 1, 0, -1.0)
    a = dens_back[np.argmin(np.abs(dens_back[:, 1] - y_t))]
    b, rb = C1.medial_wall(y_t, a[0])
    f = fit_pair(Site(a, dens_back[np.abs(dens_back[:, 1] - y_t) <= 3 * MM]),
                 Site(b, near(rb, b, 6 * MM), True), l0("C2-C1", "Cruciate Ligament (Transverse)", 0.5),
                 mirror_mesh2=C1.mesh, fixed1=True)
    add_up("CLT", "C2C1", "R", "cerv2", "cerv1", f, "C2-C1", "Cruciate Ligament (Transverse)",
           "posterior surface of the dens at the level of the C1 anterior arch (z=0)",
           "medial wall of the right C1 lateral mass (tubercle) in the dens' coronal plane",
           length_fraction=0.5)

    # C1-C0
    a = extreme(C1.anterior, (1, 1, 0))
    upper = np.concatenate([ant_out, border(C1.anterior, 0, 1, 1.0)])  # anterior face and upper border
    f = fit_pair(Site(a, near(upper, a, 8 * MM)), Site(S.basion, near(S.midline, S.basion, 12 * MM)),
                 l0("C1-C0", "Anterior Atlanto-Occipital Membrane"))
    add_up("ALL", "C1C0", "", "cerv1", "skull", f, "C1-C0", "Anterior Atlanto-Occipital Membrane",
           "C1 anterior arch antero-superior corner (z=0), upper border", "basion (anterior foramen magnum, z=0)")
    arch = min((sample_curve(c) for c in section(C1.mesh, 2, z_lf2)), key=lambda c: c[:, 0].min())
    a = extreme(arch, (1, 1, 0))
    b = S.rim_point(z_lf2, anterior=False)
    f = fit_pair(Site(a, near(arch, a, 6 * MM), True), Site(b, S.samples(b, 6 * MM), True),
                 l0("C1-C0", "Posterior Atlanto-Occipital Membrane"), mirror_mesh1=C1.mesh, mirror_mesh2=S.bone)
    add_up("LF", "C1C0", "R", "cerv1", "skull", f, "C1-C0", "Posterior Atlanto-Occipital Membrane",
           f"C1 posterior arch upper edge, antero-superior (section z=+{z_lf2 / MM:.1f} mm)",
           f"posterior rim of the foramen magnum (z=+{z_lf2 / MM:.1f} mm)")
    a = c1_sfacet
    b = closest_points(S.bone, a)[0][0]
    f = fit_pair(Site(a, near(c1_lm, a, 8 * MM), True), Site(b, S.samples(b, 8 * MM), True),
                 l0("C1-C0", "Capsular Ligament"), through=0.5 * (a + b), mirror_mesh1=C1.mesh, mirror_mesh2=S.bone)
    add_up("CL", "C1C0", "R", "cerv1", "skull", f, "C1-C0", "Capsular Ligament",
           "C1 superior facet (top of the right lateral mass)", "occipital condyle: skull point nearest the C1 facet")
    occ = S.midline[S.midline[:, 1] >= S.opisthion[1]]
    eop = occ[np.argmin(occ[:, 0])]
    crest = border(occ[occ[:, 1] <= eop[1]], 1, 0, -1.0)
    a = C1.posterior[np.argmin(C1.posterior[:, 0])]
    f = fit_pair(Site(a, near(post_out, a, 8 * MM)), Site(eop, crest), l0("C1-C0", "Ligamentum Nuchae"))
    add_up("LN", "C1C0", "", "cerv1", "skull", f, "C1-C0", "Ligamentum Nuchae",
           "C1 posterior tubercle (most posterior point)",
           "external occipital protuberance (most posterior midline point), along the external occipital crest")

    # C2-C0 via the dens
    tip = C2.body[np.argmax(C2.body[:, 1])]
    f = fit_pair(Site(tip, near(C2.body, tip, 4 * MM)), Site(S.basion, near(S.midline, S.basion, 10 * MM)),
                 l0("C1-C0", "Apical Ligament"))
    add_up("API", "C2C0", "", "cerv2", "skull", f, "C1-C0", "Apical Ligament", "dens tip (z=0)",
           "basion (anterior foramen magnum, z=0)")
    dens = C2.samples[C2.samples[:, 1] >= tip[1] - 6 * MM]
    ring = np.concatenate([sample_curve(c) for c in section(C2.mesh, 1, tip[1] - 3 * MM)])
    a = ring[np.argmax(ring[:, 2])]
    x_al = S.basion[0] - 0.25 * (S.basion[0] - S.opisthion[0])
    cr = S.rim_crossings(0, x_al)
    b = cr[np.argmax(cr[:, 2])]
    f = fit_pair(Site(a, near(dens[dens[:, 2] > 0], a, 5 * MM), True), Site(b, S.samples(b, 6 * MM), True),
                 l0("C1-C0", "Alar Ligament"), mirror_mesh1=C2.mesh, mirror_mesh2=S.bone)
    add_up("AL", "C2C0", "R", "cerv2", "skull", f, "C1-C0", "Alar Ligament",
           "right side of the dens, 3 mm below its tip", "medial occipital condyle: foramen magnum rim, anterior quarter")
    # tectorial membrane: medial band and two lateral bands
    back = C2.face("P")
    a = back[np.argmin(np.abs(back[:, 1] - c1_ifacet[1]))]
    f = fit_pair(Site(a, near(back, a, 20 * MM)), Site(S.basion, near(S.midline, S.basion, 10 * MM)),
                 l0("C1-C0", "Tectorial Membrane"))
    add_up("TM", "C2C0", "M", "cerv2", "skull", f, "C1-C0", "Tectorial Membrane",
           "C2 posterior face at the level of the C1 inferior facets (z=0)", "basion (anterior foramen magnum, z=0)",
           area_fraction=1 / 3)
    z_tm = 0.5 * C2.w_c
    back = C2.face("P", z_tm)
    a = back[np.argmin(np.abs(back[:, 1] - c1_ifacet[1]))]
    b = S.rim_point(0.5 * S.rim[:, 2].max(), anterior=True)
    f = fit_pair(Site(a, near(back, a, 20 * MM), True), Site(b, S.samples(b, 6 * MM), True),
                 l0("C1-C0", "Tectorial Membrane"), mirror_mesh1=C2.mesh, mirror_mesh2=S.bone)
    add_up("TM", "C2C0", "R", "cerv2", "skull", f, "C1-C0", "Tectorial Membrane",
           f"C2 posterior face at the level of the C1 inferior facets (section z=+{z_tm / MM:.1f} mm)",
           "anterior rim of the foramen magnum, halfway to its lateral edge", area_fraction=1 / 3)
    df = _table(out, rows, X)
    df["neutral_length_mm"] = neutral_lengths(df, params_dir)
    return df


def _table(elements: list[_Element], rows: dict, X: dict) -> pd.DataFrame:
    """Rows of the ligament table in body frames; each right element is followed by its mirror
    image ``z -> -z``, the left element."""
    recs = []
    for e in elements:
        R1, o1 = X[e.body1]
        R2, o2 = X[e.body2]
        q1, q2 = R1.T @ (e.fit.p1 - o1), R2.T @ (e.fit.p2 - o2)
        if e.side in ("", "M"):  # mid-sagittal by construction (z = 0 sections): make it exact
            assert abs(q1[2]) < 1e-9 and abs(q2[2]) < 1e-9, e.name
            q1[2] = q2[2] = 0.0
        if e.group == "CLT":
            assert abs(q1[2]) < 1e-9, e.name
            q1[2] = 0.0  # both halves meet on the dens in the mid-sagittal plane
        r = rows[e.table]
        for side, a, b in [(e.side, q1, q2)] + ([("L", mirror(q1), mirror(q2))] if e.side == "R" else []):
            t1, t2 = e.text1, e.text2
            if side == "L":
                t1, t2 = _swap_sides(t1), _swap_sides(t2)
            recs.append({
                "ligament": e.name[:-1] + side if side == "L" else e.name, "group": e.group,
                "joint": e.joint, "side": side,
                "body1": e.body1, "x1_m": a[0], "y1_m": a[1], "z1_m": a[2],
                "body2": e.body2, "x2_m": b[0], "y2_m": b[1], "z2_m": b[2],
                "rest_length_mm": r.rest_length_mm * e.length_fraction, "area_mm2": r.area_mm2 * e.area_fraction,
                "toe_strain": r.toe_strain, "E_toe_MPa": r.E_toe_MPa, "E_lin_MPa": r.E_lin_MPa,
                "m_rate": r.m_rate, "table_joint": e.table[0], "table_ligament": e.table[1],
                "length_fraction": e.length_fraction, "area_fraction": e.area_fraction,
                "landmark1": _describe(t1, e.fit.slide[0], e.fit.off),
                "landmark2": _describe(t2, e.fit.slide[1], e.fit.off),
                "neutral_length_mm": np.nan, "landmark_length_mm": e.fit.landmark_length / MM,
            })
    return pd.DataFrame(recs, columns=list(COLUMNS))


def neutral_lengths(ligaments: pd.DataFrame, params_dir=None) -> np.ndarray:
    """Element lengths (mm) at the neutral posture, computed by the model itself
    (:func:`neckjax.kinematics.chain.ligament_lengths` at q = 0, float64)."""
    import jax
    import jax.numpy as jnp

    from ..kinematics import chain as kinematics
    from ..model import build as model

    d = Path(params_dir) if params_dir is not None else io.PARAMS_DIR
    names = ["bodies", "joints", "coordinates", "muscles", "muscle_path_points", "bushings"]
    tables = {n: io.read_table(d / f"{n}.csv", n) for n in names}
    tables["ligaments"] = ligaments
    with jax.enable_x64(True):
        mdl = model.build_model(tables, dtype=jnp.float64)
        L = kinematics.ligament_lengths(mdl, jnp.zeros(mdl.topology.n_dof, dtype=jnp.float64))
        return np.asarray(L, float) / MM

