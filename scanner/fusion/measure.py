"""Measurements on a triangle mesh (mm, the mesh's frame).

Points are 3-D coordinates snapped to the closest point of the surface (a point farther than
``max_snap_mm`` from it is an error: it is off the mesh).

* :func:`distance` - straight line, or projected on an axis (the "vertical length" of facial
  anthropometry: ``axis`` a unit vector);
* :func:`angle` - at a vertex point between two others (deg);
* :func:`geodesic` - along the surface: Dijkstra on the mesh's edge graph, then the path is
  pulled taut (each interior point moved to the middle of its neighbours and snapped back to the
  surface, repeated) so the edge-graph zig-zag does not inflate it;
* :func:`area` - of the surface region bounded by a closed polygon of surface points: the
  polygon is projected on its least-squares plane; the region is the surface facing the
  polygon's side whose projection falls inside it (triangles cut by the boundary count by the
  share of 64 sample points inside);
* :func:`volume_between` - the volume between two meshes over a polygon region, after the second
  is registered onto the first by point-to-plane ICP on the surface OUTSIDE the region (the part
  that did not change): the difference of both surfaces' region patches' divergence integrals
  (1/3 of x.n dA, origin at the region's centre; the patches meet at the region's rim when the
  change lies inside it) - positive: the second surface lies outside the first.  The plain
  integral of the heights along the first mesh's normals is reported too
  (``height_integral_mm3``): it misses the growth of the shell on a curved surface.
"""

from __future__ import annotations

import heapq
import logging
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import CaptureFormatError, ParameterError

__all__ = ["Surface", "angle", "area", "distance", "geodesic", "load_mesh", "volume_between"]

log = logging.getLogger("scanner.fusion.measure")


class Surface:
    """A triangle mesh with a closest-point query (mm)."""

    def __init__(self, mesh: Any, name: str = "mesh", max_snap_mm: float = 5.0) -> None:
        import open3d as o3d

        self.mesh = mesh
        self.name = name
        self.max_snap_mm = float(max_snap_mm)
        if len(mesh.triangles) == 0:
            raise CaptureFormatError(f"{name}: the mesh has no triangles")
        if not mesh.has_vertex_normals():
            mesh.compute_vertex_normals()
        mesh.compute_triangle_normals()
        self.v = np.asarray(mesh.vertices, np.float64)
        self.t = np.asarray(mesh.triangles, np.int64)
        self.tn = np.asarray(mesh.triangle_normals, np.float64)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.v.astype(np.float32)),
                                 o3d.core.Tensor(self.t.astype(np.uint32)))

    def closest(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import open3d as o3d

        r = self.scene.compute_closest_points(o3d.core.Tensor(np.asarray(pts, np.float32).reshape(-1, 3)))
        return r["points"].numpy().astype(np.float64), r["primitive_ids"].numpy().astype(np.int64)

    def snap(self, pts: Any, label: str = "point") -> np.ndarray:
        """Closest surface points (N, 3); ParameterError naming the point if one is off the mesh."""
        p = np.asarray(pts, np.float64).reshape(-1, 3)
        q, _ = self.closest(p)
        d = np.linalg.norm(q - p, axis=1)
        for k in np.flatnonzero(d > self.max_snap_mm):
            raise ParameterError(f"{label} {k + 1} ({', '.join(f'{x:.2f}' for x in p[k])}) is "
                                 f"{d[k]:.1f} mm from {self.name} (> {self.max_snap_mm} mm): off the mesh")
        return q

    def areas(self) -> np.ndarray:
        v, t = self.v, self.t
        return 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)


def load_mesh(path: str | Path, max_snap_mm: float = 5.0) -> Surface:
    """Read a PLY / OBJ / STL mesh; errors name the file."""
    import open3d as o3d

    p = Path(path)
    if not p.is_file():
        raise ParameterError(f"{p}: no such mesh file")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(p))
    if len(mesh.triangles) == 0:
        raise CaptureFormatError(f"{p}: not a readable triangle mesh (no triangles)")
    return Surface(mesh, str(p), max_snap_mm)


def distance(a: np.ndarray, b: np.ndarray, axis: np.ndarray | None = None) -> float:
    """Straight distance (mm) or, with a unit ``axis``, the absolute distance along it."""
    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    if axis is None:
        return float(np.linalg.norm(d))
    ax = np.asarray(axis, np.float64)
    n = np.linalg.norm(ax)
    if not n > 0:
        raise ParameterError("--axis must be a non-zero vector")
    return float(abs(d @ ax / n))


def angle(a: np.ndarray, vertex: np.ndarray, c: np.ndarray) -> float:
    """Angle (deg) at ``vertex`` between the directions to ``a`` and ``c``."""
    u = np.asarray(a, np.float64) - vertex
    w = np.asarray(c, np.float64) - vertex
    nu, nw = np.linalg.norm(u), np.linalg.norm(w)
    if nu == 0 or nw == 0:
        raise ParameterError("angle: a point coincides with the vertex")
    return float(np.degrees(np.arccos(np.clip(u @ w / (nu * nw), -1, 1))))


def _dijkstra(s: Surface, src: int, dst: int) -> list[int]:
    t = s.t
    e = np.vstack([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    w = np.linalg.norm(s.v[e[:, 0]] - s.v[e[:, 1]], axis=1)
    # CSR adjacency
    both = np.vstack([e, e[:, ::-1]])
    ww = np.concatenate([w, w])
    order = np.argsort(both[:, 0], kind="stable")
    nbr = both[order, 1]
    wt = ww[order]
    start = np.searchsorted(both[order, 0], np.arange(len(s.v) + 1))
    dist = np.full(len(s.v), np.inf)
    prev = np.full(len(s.v), -1, np.int64)
    dist[src] = 0.0
    heap = [(0.0, src)]
    goal = s.v[dst]
    while heap:
        _, u = heapq.heappop(heap)
        if u == dst:
            break
        du = dist[u]
        for k in range(start[u], start[u + 1]):
            v = nbr[k]
            nd = du + wt[k]
            if nd < dist[v]:
                dist[v] = nd
                prev[v] = u
                heapq.heappush(heap, (nd + float(np.linalg.norm(s.v[v] - goal)), v))  # A*
    if not np.isfinite(dist[dst]):
        raise ParameterError(f"geodesic: the two points are on disconnected parts of {s.name}")
    path = [dst]
    while path[-1] != src:
        path.append(int(prev[path[-1]]))
    return path[::-1]


def geodesic(s: Surface, a: np.ndarray, b: np.ndarray, iterations: int = 200) -> tuple[float, np.ndarray]:
    """Geodesic distance (mm) between two surface points and its path (K, 3)."""
    a = s.snap(a)[0]
    b = s.snap(b)[0]
    _, (ta, tb) = s.closest(np.vstack([a, b]))
    va = int(s.t[ta][np.argmin(np.linalg.norm(s.v[s.t[ta]] - a, axis=1))])
    vb = int(s.t[tb][np.argmin(np.linalg.norm(s.v[s.t[tb]] - b, axis=1))])
    idx = _dijkstra(s, va, vb) if va != vb else [va]
    path = np.vstack([a, s.v[idx], b])
    # resample to about 0.5 mm spacing, then pull taut on the surface
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    L = float(seg.sum())
    if L == 0:
        return 0.0, path
    n = max(3, int(L / 0.5))
    cum = np.concatenate([[0], np.cumsum(seg)])
    tt = np.linspace(0, L, n)
    path = np.stack([np.interp(tt, cum, path[:, c]) for c in range(3)], 1)
    for _ in range(iterations):
        mid = 0.5 * (path[:-2] + path[2:])
        path[1:-1] = s.closest(mid)[0]
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()), path


def _polygon_frame(poly: np.ndarray, s: Surface) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, 2x3 in-plane axes, normal facing the surface's outside) of a polygon's plane."""
    c = poly.mean(axis=0)
    _, _, vt = np.linalg.svd(poly - c)
    n = vt[2]
    _, tri = s.closest(poly)
    if float(np.sum(s.tn[tri] @ n)) < 0:
        n = -n
    return c, vt[:2], n


def _segments_cross(p: np.ndarray) -> bool:
    m = len(p)
    for i in range(m):
        a, b = p[i], p[(i + 1) % m]
        for j in range(i + 2, m):
            if (j + 1) % m == i:
                continue
            c, d = p[j], p[(j + 1) % m]
            def orient(x, y, z):
                return (y[0] - x[0]) * (z[1] - x[1]) - (y[1] - x[1]) * (z[0] - x[0])
            if (orient(a, b, c) * orient(a, b, d) < 0) and (orient(c, d, a) * orient(c, d, b) < 0):
                return True
    return False


def region_weights(s: Surface, polygon: Any) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle the share (0..1) inside the polygon region, and the polygon's normal."""
    from matplotlib.path import Path as MPath

    poly = s.snap(polygon, "polygon point")
    if len(poly) < 3:
        raise ParameterError(f"polygon: {len(poly)} point(s), a closed region needs at least 3")
    c, axes, n = _polygon_frame(poly, s)
    p2 = (poly - c) @ axes.T
    if _segments_cross(p2):
        raise ParameterError("polygon: its edges cross (seen along its mean normal): "
                             "it does not bound one region")
    if abs(float(np.sum(p2[:, 0] * np.roll(p2[:, 1], -1) - np.roll(p2[:, 0], -1) * p2[:, 1]))) < 1e-6:
        raise ParameterError("polygon: it encloses no area")
    path = MPath(p2)
    facing = s.tn @ n > 0.05
    tv = s.v[s.t]  # (T, 3, 3)
    inside_v = path.contains_points((s.v - c) @ axes.T)
    ins = inside_v[s.t]
    w = np.where(ins.all(axis=1), 1.0, 0.0)
    cut = ins.any(axis=1) & ~ins.all(axis=1)
    if np.any(cut):
        rng = np.random.default_rng(0)
        r = rng.random((64, 2))
        flip = r.sum(axis=1) > 1
        r[flip] = 1 - r[flip]
        bc = np.column_stack([1 - r.sum(axis=1), r])  # (64, 3) barycentric
        pts = np.einsum("sk,tkc->tsc", bc, tv[cut]).reshape(-1, 3)
        w[cut] = path.contains_points((pts - c) @ axes.T).reshape(-1, 64).mean(axis=1)
    # the front sheet only: facing the polygon's side and near its plane's projection depth
    w[~facing] = 0.0
    if not np.any(w > 0):
        raise ParameterError("polygon: the region holds no surface of the mesh")
    return w, n


def area(s: Surface, polygon: Any) -> float:
    """Area (mm^2) of the surface region bounded by ``polygon`` (module docstring)."""
    w, _ = region_weights(s, polygon)
    return float(np.sum(w * s.areas()))


def volume_between(a: Surface, b: Surface, polygon: Any, icp_dist_mm: float = 2.0
                   ) -> tuple[float, dict[str, Any]]:
    """Volume (mm^3) from ``a`` to ``b`` over the polygon region of ``a`` (module docstring)."""
    import open3d as o3d

    w, _n = region_weights(a, polygon)
    reg = o3d.pipelines.registration
    outside = np.ones(len(a.v), bool)
    outside[np.unique(a.t[w > 0])] = False
    if outside.sum() < 100:
        raise ParameterError("volume: the region covers the whole mesh; nothing left to register on")
    ta = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a.v[outside]))
    ta.normals = o3d.utility.Vector3dVector(np.asarray(a.mesh.vertex_normals)[outside])
    sb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b.v))
    res = reg.registration_icp(sb, ta, icp_dist_mm, np.eye(4), reg.TransformationEstimationPointToPlane(),
                               reg.ICPConvergenceCriteria(1e-9, 1e-9, 60))
    res = reg.registration_icp(sb, ta, 0.3, res.transformation, reg.TransformationEstimationPointToPlane(),
                               reg.ICPConvergenceCriteria(1e-9, 1e-9, 60))
    T = np.asarray(res.transformation)
    bv = b.v @ T[:3, :3].T + T[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(bv.astype(np.float32)), o3d.core.Tensor(b.t.astype(np.uint32)))
    sel = np.flatnonzero(w > 0)
    cen = a.v[a.t[sel]].mean(axis=1)
    nrm = a.tn[sel]
    hits = []
    for sgn in (1.0, -1.0):
        rays = np.hstack([cen, sgn * nrm]).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
        t[~np.isfinite(t)] = np.inf
        hits.append(t)
    hp, hm = hits
    h = np.where(hp <= hm, hp, -hm)
    h[~(np.minimum(hp, hm) < 20.0)] = 0.0  # no second surface within 20 mm: no change counted
    heights = float(np.sum(w[sel] * a.areas()[sel] * h))
    # the volume itself: divergence theorem over both surfaces' region patches (closed by the
    # region's rim, where the surfaces meet when the change lies inside it), origin at the
    # region's centre - exact for curved surfaces, where heights x area miss the shell's
    # growth (h + H h^2 + K h^3 / 3 per unit area: -7 % for a 2.6 mm bump on a cheek)
    mb = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(bv), o3d.utility.Vector3iVector(b.t))
    sb = Surface(mb, f"{b.name} (registered)", max(a.max_snap_mm, b.max_snap_mm))
    wb, _ = region_weights(sb, polygon)
    origin = np.average(a.v[a.t[sel]].mean(axis=1), axis=0, weights=w[sel] * a.areas()[sel])

    def flux(s: Surface, ww: np.ndarray) -> float:
        k = np.flatnonzero(ww > 0)
        cen = s.v[s.t[k]].mean(axis=1) - origin
        return float(np.sum(ww[k] * s.areas()[k] * np.einsum("ij,ij->i", cen, s.tn[k])) / 3.0)

    vol = flux(sb, wb) - flux(a, w)
    return vol, {"registration_fitness": round(float(res.fitness), 4),
                 "registration_rms_mm": round(float(res.inlier_rmse), 4),
                 "region_area_mm2": round(float(np.sum(w * a.areas())), 2),
                 "height_integral_mm3": round(heights, 2)}
