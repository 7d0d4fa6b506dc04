"""Bone meshes: reading VTK PolyData (.vtp), closest points, sections and borders."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..params import tables as io

MM = 1e-3


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh: ``vertices`` (n, 3), m; ``triangles`` (k, 3) vertex indices."""

    vertices: np.ndarray
    triangles: np.ndarray

    def transformed(self, R, p) -> "Mesh":
        """The mesh with ``x -> R x + p`` applied to its vertices."""
        return Mesh(self.vertices @ np.asarray(R, float).T + np.asarray(p, float), self.triangles)

    def subset(self, keep) -> "Mesh":
        """The mesh of the triangles ``keep`` (bool mask or indices); vertices are kept."""
        return Mesh(self.vertices, self.triangles[keep])

    @property
    def corners(self) -> np.ndarray:
        """(k, 3, 3) corner coordinates of every triangle."""
        return self.vertices[self.triangles]


def _floats(text, path, what):
    try:
        return np.array((text or "").split(), dtype=float)
    except ValueError:
        raise ValueError(f"{path}: {what} holds a non-numeric value") from None


def read_vtp(path: str | Path) -> Mesh:
    """Read a VTK XML PolyData file (``.vtp``, ascii) into a triangle mesh (polygons are fanned).

    Raises:
        FileNotFoundError: no such file.
        ValueError: not ascii VTK PolyData, or points/polygons missing or inconsistent.
    """
    path = Path(path)
    root = io.read_xml(path, "VTK")
    piece = root.find("./PolyData/Piece")
    if root.tag != "VTKFile" or root.get("type") != "PolyData" or piece is None:
        raise ValueError(f"{path}: not a VTK PolyData file")
    pts = piece.find("./Points/DataArray")
    conn = piece.find("./Polys/DataArray[@Name='connectivity']")
    offs = piece.find("./Polys/DataArray[@Name='offsets']")
    if pts is None or conn is None or offs is None:
        raise ValueError(f"{path}: missing Points or Polys (connectivity, offsets)")
    for a in (pts, conn, offs):
        if a.get("format", "ascii") != "ascii":
            raise ValueError(f"{path}: only ascii DataArrays are supported")
    v = _floats(pts.text, path, "Points")
    n_points = int(piece.get("NumberOfPoints", -1))
    if v.size == 0 or v.size % 3 or (n_points >= 0 and v.size != 3 * n_points) or not np.all(np.isfinite(v)):
        raise ValueError(f"{path}: Points must be {n_points} finite 3-vectors, got {v.size} values")
    v = v.reshape(-1, 3)
    c, o = _floats(conn.text, path, "connectivity"), _floats(offs.text, path, "offsets")
    if c.size == 0 or o.size == 0 or np.any(c != np.round(c)) or np.any(o != np.round(o)):
        raise ValueError(f"{path}: polygon connectivity/offsets missing or not integers")
    c, o = c.astype(int), o.astype(int)
    sizes = np.diff(np.r_[0, o])
    if o[-1] != c.size or np.any(sizes < 3) or c.min() < 0 or c.max() >= len(v):
        raise ValueError(f"{path}: inconsistent polygons (offsets end {o[-1]}, {c.size} indices, "
                         f"{len(v)} points)")
    tris = []
    for poly in np.split(c, o[:-1]):
        tris.extend((poly[0], poly[k], poly[k + 1]) for k in range(1, len(poly) - 1))
    return Mesh(v, np.asarray(tris, dtype=int))


def closest_points(mesh: Mesh, points, chunk: int = 128):
    """Closest points of the mesh surface to ``points`` (n, 3) and their distances (n,).

    Exact point-triangle distance (Ericson, *Real-Time Collision Detection*, 5.1.5), vectorised.
    """
    P = np.atleast_2d(np.asarray(points, float))
    T = mesh.corners
    A, B, C = T[:, 0], T[:, 1], T[:, 2]
    AB, AC = B - A, C - A
    best = np.empty_like(P)
    dist = np.empty(len(P))
    for s in range(0, len(P), chunk):
        p = P[s:s + chunk, None, :]  # (c, 1, 3)
        ap, bp, cp = p - A, p - B, p - C
        d1, d2 = (ap * AB).sum(-1), (ap * AC).sum(-1)
        d3, d4 = (bp * AB).sum(-1), (bp * AC).sum(-1)
        d5, d6 = (cp * AB).sum(-1), (cp * AC).sum(-1)
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        with np.errstate(divide="ignore", invalid="ignore"):
            den = va + vb + vc
            v_in, w_in = vb / den, vc / den
            t_ab = d1 / (d1 - d3)
            t_ac = d2 / (d2 - d6)
            t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        # barycentric (v, w) of the closest point, region by region (later regions win)
        v = np.where(np.isfinite(v_in), v_in, 0.0)
        w = np.where(np.isfinite(w_in), w_in, 0.0)
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        v, w = np.where(m, 1 - t_bc, v), np.where(m, t_bc, w)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        v, w = np.where(m, 0.0, v), np.where(m, t_ac, w)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        v, w = np.where(m, t_ab, v), np.where(m, 0.0, w)
        m = (d6 >= 0) & (d5 <= d6)
        v, w = np.where(m, 0.0, v), np.where(m, 1.0, w)
        m = (d3 >= 0) & (d4 <= d3)
        v, w = np.where(m, 1.0, v), np.where(m, 0.0, w)
        m = (d1 <= 0) & (d2 <= 0)
        v, w = np.where(m, 0.0, v), np.where(m, 0.0, w)
        v, w = np.nan_to_num(v), np.nan_to_num(w)
        q = A + v[..., None] * AB + w[..., None] * AC  # (c, k, 3)
        d = np.linalg.norm(q - p, axis=-1)
        k = np.argmin(d, axis=1)
        r = np.arange(len(k))
        best[s:s + chunk] = q[r, k]
        dist[s:s + chunk] = d[r, k]
    return best, dist


def surface_distance(mesh: Mesh, points) -> np.ndarray:
    """Distance (m) of each point to the mesh surface."""
    return closest_points(mesh, points)[1]


def surface_samples(mesh: Mesh, spacing: float, center=None, radius: float = np.inf) -> np.ndarray:
    """Points on the triangles about ``spacing`` apart (barycentric grids), optionally only
    those within ``radius`` of ``center``."""
    T = mesh.corners
    if center is not None and np.isfinite(radius):
        lo, hi = T.min(1), T.max(1)
        near = np.all((lo <= np.asarray(center) + radius) & (hi >= np.asarray(center) - radius), axis=1)
        T = T[near]
    if len(T) == 0:
        return np.zeros((0, 3))
    edge = np.max(np.linalg.norm(T - np.roll(T, 1, axis=1), axis=-1), axis=1)
    n = np.maximum(1, np.ceil(edge / spacing).astype(int))
    out = []
    for k in np.unique(n):
        i, j = np.mgrid[0:k + 1, 0:k + 1]
        keep = i + j <= k
        u, w = i[keep] / k, j[keep] / k
        t = T[n == k]
        out.append((t[:, None, 0] + u[None, :, None] * (t[:, None, 1] - t[:, None, 0])
                    + w[None, :, None] * (t[:, None, 2] - t[:, None, 0])).reshape(-1, 3))
    S = np.unique(np.round(np.concatenate(out), 9), axis=0)
    if center is not None:
        S = S[np.linalg.norm(S - np.asarray(center), axis=1) <= radius]
    return S


def section(mesh: Mesh, axis: int, value: float) -> list[np.ndarray]:
    """Intersection of the mesh with the plane ``x[axis] = value``: one array of segments
    (k, 2, 3) per connected curve (closed loops for a closed mesh)."""
    v, tri = mesh.vertices, mesh.triangles
    d = v[:, axis] - value
    pos = d > 0
    s = pos[tri]
    cut = tri[s.any(1) & ~s.all(1)]
    segs, keys = [], []
    for t in cut:
        pts, ks = [], []
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            if pos[a] != pos[b]:
                f = d[a] / (d[a] - d[b])
                pts.append(v[a] + f * (v[b] - v[a]))
                ks.append((min(a, b), max(a, b)))
        segs.append(pts)
        keys.append(ks)
    parent: dict = {}

    def find(x):
        root = x
        while parent.setdefault(root, root) != root:
            root = parent[root]
        parent[x] = root
        return root

    for a, b in keys:
        parent[find(a)] = find(b)
    labels = [find(k[0]) for k in keys]
    segs = np.asarray(segs).reshape(-1, 2, 3)
    order = list(dict.fromkeys(labels))
    return [segs[[i for i, lab in enumerate(labels) if lab == root]] for root in order]


def sample_curve(segments: np.ndarray, spacing: float = 0.1 * MM) -> np.ndarray:
    """Points along section segments (k, 2, 3), about ``spacing`` apart."""
    out = []
    for a, b in segments:
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        out.append(a + np.linspace(0, 1, n + 1)[:, None] * (b - a))
    return np.unique(np.round(np.concatenate(out), 9), axis=0) if out else np.zeros((0, 3))


def border(points: np.ndarray, along: int, across: int, sign: float, bin_width: float = 0.25 * MM):
    """The outline of a section on one side: per bin of ``points[:, along]``, the point with the
    largest ``sign * points[:, across]`` (e.g. along=y, across=x, sign=+1: the anterior face)."""
    if len(points) == 0:
        return points
    b = np.floor(points[:, along] / bin_width).astype(int)
    out = []
    for k in np.unique(b):
        p = points[b == k]
        out.append(p[np.argmax(sign * p[:, across])])
    return np.asarray(out)


def extreme(points: np.ndarray, direction) -> np.ndarray:
    """The point of ``points`` farthest along ``direction``."""
    return points[np.argmax(points @ np.asarray(direction, float))]


def within(points, center, radius):
    return points[np.linalg.norm(points - center, axis=1) <= radius]


def mirror(x):
    return np.asarray(x, float) * np.array([1.0, 1.0, -1.0])


def ray_hits(mesh: Mesh, origin, direction):
    """Ray parameters ``t >= 0`` of all intersections of ``origin + t direction`` with the mesh
    (Moller-Trumbore), sorted, and the triangles hit."""
    T = mesh.corners
    e1, e2 = T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]
    d = np.asarray(direction, float)
    h = np.cross(d, e2)
    a = (e1 * h).sum(1)
    ok = np.abs(a) > 1e-15
    f = np.where(ok, 1.0 / np.where(ok, a, 1.0), 0.0)
    s = np.asarray(origin, float) - T[:, 0]
    u = f * (s * h).sum(1)
    q = np.cross(s, e1)
    v = f * (q @ d)
    t = f * (q * e2).sum(1)
    hit = np.flatnonzero(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0))
    order = np.argsort(t[hit])
    return t[hit][order], hit[order]


def edges(tri):
    return [tuple(sorted((int(a), int(b)))) for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0]))]

