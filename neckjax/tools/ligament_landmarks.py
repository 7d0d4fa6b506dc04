"""Landmarks of the vertebrae, the atlas and the skull on their meshes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .vtp_mesh import MM, Mesh, border, closest_points, edges, extreme, ray_hits, sample_curve, section, surface_samples


@dataclass
class Site:
    """An attachment: a landmark point and the surface region it may slide over (ground frame at
    the neutral posture, m); ``sided``: a right-side site whose mirror image must fit the left."""

    landmark: np.ndarray
    region: np.ndarray
    sided: bool = False


class LowerVertebra:
    """Landmarks of a vertebra of the lower type (C2-C7, and T1 at the top of the torso mesh).

    From the mid-sagittal section: the body outline (anterior faces, posterior faces, endplate
    corners) and the posterior arch outline (laminae, spinous process). The canal half-width
    ``w_c`` is the smallest ``|z|`` of a vertex lying between the back of the body and the front
    of the arch. Geometry in the ground frame at the neutral posture.
    """

    def __init__(self, name: str, mesh: Mesh, y_min: float = -np.inf):
        self.name, self.mesh, self.y_min = name, mesh, y_min
        self.body, self.arch = self.sagittal(0.0)
        self.x_pw, self.x_aw = self.body[:, 0].min(), self.body[:, 0].max()
        self.x_lam, self.x_tip = self.arch[:, 0].max(), self.arch[:, 0].min()
        self.depth = self.x_pw - self.x_lam  # sagittal depth of the canal
        v = mesh.vertices
        in_canal = ((v[:, 0] > self.x_lam + 1 * MM) & (v[:, 0] < self.x_pw - 1 * MM)
                    & (v[:, 1] >= max(y_min, self.arch[:, 1].min(), self.body[:, 1].min())))
        self.w_c = float(np.min(np.abs(v[in_canal, 2])))
        self.samples = surface_samples(mesh, 0.4 * MM)

    def sagittal(self, z: float):
        """(body outline, arch outline) sampled on the section ``z`` = const: the curves whose
        most anterior / most posterior point is the section's (curves below ``y_min`` dropped)."""
        curves = [sample_curve(c) for c in section(self.mesh, 2, z)]
        curves = [c for c in curves if c[:, 1].max() >= self.y_min]
        body = max(curves, key=lambda c: c[:, 0].max())
        arch = min(curves, key=lambda c: c[:, 0].min())
        return body, arch

    # mid-sagittal landmarks of the body (endplate corners) and the spinous process
    def corner(self, which: str, z: float = 0.0) -> np.ndarray:
        """Corner of the body outline: 'AS' antero-superior, 'AI', 'PS', 'PI'."""
        body = self.body if z == 0.0 else self.sagittal(z)[0]
        d = {"AS": (1, 1, 0), "AI": (1, -1, 0), "PS": (-1, 1, 0), "PI": (-1, -1, 0)}[which]
        return extreme(body, d)

    def face(self, which: str, z: float = 0.0) -> np.ndarray:
        """Anterior ('A') or posterior ('P') face of the body outline at section z."""
        body = self.body if z == 0.0 else self.sagittal(z)[0]
        return border(body, 1, 0, 1.0 if which == "A" else -1.0)

    def spinous_border(self, which: str) -> np.ndarray:
        """Superior ('S'), inferior ('I') or posterior ('P') outline of the spinous process."""
        a = self.arch
        if which == "P":
            return border(a, 1, 0, -1.0)
        return border(a, 0, 1, 1.0 if which == "S" else -1.0)

    def spinous_mid(self, which: str) -> np.ndarray:
        """Point of the superior/inferior spinous border halfway between lamina and tip."""
        b = self.spinous_border(which)
        x_mid = 0.5 * (self.x_lam + self.x_tip)
        return b[np.argmin(np.abs(b[:, 0] - x_mid))]

    def tip(self) -> np.ndarray:
        """Tip of the spinous process: the most posterior point of the mid-sagittal section."""
        return self.arch[np.argmin(self.arch[:, 0])]

    def lamina(self, which: str, z: float):
        """(corner, region) of the lamina in the section ``z``: 'S' its antero-superior corner with
        the canal-facing and upper outlines, 'I' its antero-inferior corner with the canal-facing
        and lower outlines (where the ligamentum flavum attaches)."""
        arch = self.sagittal(z)[1]
        front = border(arch, 1, 0, 1.0)
        edge = border(arch, 0, 1, 1.0 if which == "S" else -1.0)
        return extreme(arch, (1, 1 if which == "S" else -1, 0)), np.concatenate([front, edge])

    def pillar(self, w: float | None = None, depth: float | None = None) -> np.ndarray:
        """Right articular pillar: surface samples with x in [x_lam - 0.4 D, x_pw - 0.3 D] and
        z in [w, w + 1.5 D] (defaults: this vertebra's canal half-width ``w_c`` and depth D), above
        ``y_min``."""
        w = self.w_c if w is None else w
        D = self.depth if depth is None else depth
        S = self.samples
        keep = ((S[:, 0] >= self.x_lam - 0.4 * D) & (S[:, 0] <= self.x_pw - 0.3 * D)
                & (S[:, 2] >= w) & (S[:, 2] <= w + 1.5 * D) & (S[:, 1] >= self.y_min))
        return S[keep]

    def facet(self, which: str, w: float | None = None, depth: float | None = None):
        """(centre, region) of the right superior ('S') or inferior ('I') articular facet: the
        surface point nearest the centroid of the pillar samples within 2 mm of its top/bottom."""
        P = self.pillar(w, depth)
        top = P[:, 1] >= P[:, 1].max() - 2 * MM if which == "S" else P[:, 1] <= P[:, 1].min() + 2 * MM
        c = closest_points(self.mesh, P[top].mean(0))[0][0]
        return c, P


class Atlas:
    """Landmarks of C1: anterior and posterior arches (mid-sagittal section), the ring's centre,
    the lateral masses (facets) and their medial walls."""

    def __init__(self, mesh: Mesh):
        self.mesh = mesh
        curves = [sample_curve(c) for c in section(mesh, 2, 0.0)]
        self.anterior = max(curves, key=lambda c: c[:, 0].max())
        self.posterior = min(curves, key=lambda c: c[:, 0].min())
        self.x_front = self.anterior[:, 0].min()  # inner surface of the anterior arch
        self.x_back = self.posterior[:, 0].max()  # inner surface of the posterior arch
        self.x_c = 0.5 * (self.x_front + self.x_back)
        self.radius = 0.5 * (self.x_front - self.x_back)
        v = mesh.vertices
        mid = np.abs(v[:, 0] - self.x_c) <= 0.25 * self.radius
        self.w_in = float(np.min(np.abs(v[mid, 2])))  # inner half-width of the ring
        self.samples = surface_samples(mesh, 0.4 * MM)

    def lateral_mass(self) -> np.ndarray:
        """Right lateral mass: surface samples with |x - x_c| <= 0.7 r and z in [w_in, w_in + 0.6 r]."""
        S = self.samples
        keep = ((np.abs(S[:, 0] - self.x_c) <= 0.7 * self.radius) & (S[:, 2] >= self.w_in)
                & (S[:, 2] <= self.w_in + 0.6 * self.radius))
        return S[keep]

    def facet(self, which: str):
        """(centre, region) of the right superior ('S') or inferior ('I') facet of the lateral mass."""
        P = self.lateral_mass()
        top = P[:, 1] >= P[:, 1].max() - 2 * MM if which == "S" else P[:, 1] <= P[:, 1].min() + 2 * MM
        return closest_points(self.mesh, P[top].mean(0))[0][0], P

    def medial_wall(self, y: float, x: float):
        """Point of the ring's right inner wall at height ``y`` and coronal plane ``x``, and the
        inner-wall points of the axial sections y +- 2 mm (the region of the transverse ligament's
        tubercle)."""
        walls = []
        for yy in y + np.linspace(-2, 2, 9) * MM:
            pts = np.concatenate([sample_curve(c) for c in section(self.mesh, 1, yy)])
            pts = pts[(pts[:, 2] > 0) & (np.abs(pts[:, 0] - self.x_c) <= self.radius)]
            walls.append(border(pts, 0, 2, -1.0))
        region = np.concatenate(walls)
        at_y = walls[len(walls) // 2]
        return at_y[np.argmin(np.abs(at_y[:, 0] - x))], region


class Skull:
    """Landmarks of the skull base. The mesh closes the foramen magnum with a few large triangles
    (fans spanning the hole): they are found from the triangle hit first by a vertical ray through
    the C1 ring's centre, grown over edge neighbours whose longest edge is at least 0.35 times that
    triangle's. These are not bone and are left out of every region; their boundary is the rim of
    the foramen magnum, basion and opisthion its crossings of the mid-sagittal plane."""

    def __init__(self, mesh: Mesh, x_c: float):
        self.mesh = mesh
        below = mesh.vertices[:, 1].min() - 1.0
        _, hit = ray_hits(mesh, (x_c, below, 0.0), (0.0, 1.0, 0.0))
        if len(hit) == 0:
            raise ValueError("skull mesh: no triangle above the C1 ring's centre (foramen magnum not found)")
        T = mesh.triangles
        edge = np.max(np.linalg.norm(mesh.corners - np.roll(mesh.corners, 1, axis=1), axis=-1), axis=1)
        by_edge: dict = {}
        for i, tri in enumerate(T):
            for e in edges(tri):
                by_edge.setdefault(e, []).append(i)
        t0 = int(hit[0])
        cap, stack = {t0}, [t0]
        while stack:
            for e in edges(T[stack.pop()]):
                for j in by_edge[e]:
                    if j not in cap and edge[j] >= 0.35 * edge[t0]:
                        cap.add(j)
                        stack.append(j)
        inside = np.zeros(len(T), bool)
        inside[list(cap)] = True
        self.bone, self.cap = mesh.subset(~inside), mesh.subset(inside)
        # rim: the boundary edges of the cap, chained into its longest loop
        count: dict = {}
        for i in cap:
            for e in edges(T[i]):
                count[e] = count.get(e, 0) + 1
        nbr: dict = {}
        for (a, b), n in count.items():
            if n == 1:
                nbr.setdefault(a, []).append(b)
                nbr.setdefault(b, []).append(a)
        loops, seen = [], set()
        for start in nbr:
            if start in seen:
                continue
            loop, prev, cur = [start], None, start
            seen.add(start)
            while True:
                nxt = [n for n in nbr[cur] if n != prev and n not in seen]
                if not nxt:
                    break
                prev, cur = cur, nxt[0]
                loop.append(cur)
                seen.add(cur)
            loops.append(loop)
        self.rim = mesh.vertices[max(loops, key=len)]  # ordered, closed
        self.basion = self.rim_point(0.0, anterior=True)
        self.opisthion = self.rim_point(0.0, anterior=False)
        self.midline = np.concatenate([sample_curve(s) for s in section(self.bone, 2, 0.0)])

    def rim_point(self, z: float, anterior: bool) -> np.ndarray:
        """Where the foramen magnum rim crosses the plane ``z`` (anterior or posterior crossing)."""
        out = self.rim_crossings(2, z)
        return out[np.argmax(out[:, 0])] if anterior else out[np.argmin(out[:, 0])]

    def rim_crossings(self, axis: int, value: float) -> np.ndarray:
        """All points where the rim polygon crosses the plane ``x[axis] = value``."""
        r = self.rim
        out = []
        for a, b in zip(r, np.roll(r, -1, axis=0)):
            da, db = a[axis] - value, b[axis] - value
            if da == 0:
                out.append(a)
            elif da * db < 0:
                out.append(a + da / (da - db) * (b - a))
        return np.asarray(out)

    def samples(self, center, radius) -> np.ndarray:
        """Bone surface samples within ``radius`` of ``center``."""
        return surface_samples(self.bone, 0.4 * MM, center, radius)


def joint_margin(lower: np.ndarray, upper: np.ndarray, tol: float = 0.5 * MM) -> np.ndarray:
    """Lateral margin of a joint between two bones given as surface samples (right side): of the
    points where the two surfaces meet (sample pairs within ``tol``, or the closest pairs if they do
    not touch), the most lateral (largest z) pair's midpoint."""
    from scipy.spatial import cKDTree

    d, j = cKDTree(upper).query(lower)
    close = d <= max(tol, d.min() + tol)
    mids = 0.5 * (lower[close] + upper[j[close]])
    return mids[np.argmax(mids[:, 2])]

