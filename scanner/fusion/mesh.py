"""Weighted fusion of the registered views and a watertight, trimmed triangle mesh.

* every subject point gets a normal (PCA over its 20 neighbours, towards its camera) and a
  weight ``confidence * cos^2(viewing angle)`` (angle between the normal and the ray to the
  camera that saw it): grazing and low-confidence points count less;
* the points of all views, in view 0's frame, are averaged on a ``fuse_voxel_mm`` grid (weighted
  mean of position and normal per voxel; a voxel this small holds a flat patch, so averaging
  lowers noise without blurring shape);
* screened Poisson reconstruction (open3d) at the octree depth that gives cells of about
  ``poisson_cell_mm`` makes a closed surface; its vertices farther than ``trim_mm`` from every
  fused point (the surface no view saw) are removed unless ``keep_closed``; vertex normals.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import ParameterError
from scanner.fsutil import atomic_path

__all__ = ["fuse_points", "mean_weight_keep", "mesh_from_points", "mesh_from_sdf", "point_normals",
           "view_normals", "write_mesh"]

log = logging.getLogger("scanner.fusion.mesh")


def point_normals(points: np.ndarray, camera: np.ndarray | None = None, knn: int = 20) -> np.ndarray:
    """Unit normals (N, 3) oriented towards ``camera`` (default: the origin of the points' frame)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn))
    pc.orient_normals_towards_camera_location(np.zeros(3) if camera is None else camera)
    return np.asarray(pc.normals).copy()


def view_normals(points: np.ndarray, pixels: np.ndarray | None, pixel_scale: int = 1
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (N, 3) of one view's points (its camera frame) towards its camera and their
    validity (N,): from the pixel grid when the cloud is organised (``pixels``: one point per
    pixel; a point with fewer than 3 grid neighbours within 2 mm x ``pixel_scale`` - the pixel
    bin factor of a binned view, whose grid neighbours are that much farther apart - has none),
    else PCA over 20 neighbours (open3d k-d tree)."""
    organised = False
    if pixels is not None:  # one point per pixel (a pixel mask: sorting the keys cost 15 ms a view)
        from scanner.fusion.kernels import one_per_pixel

        organised = one_per_pixel(pixels)
    if organised:
        from scanner.fusion.kernels import grid_normals

        return grid_normals(pixels, points, max_dist_mm=2.0 * max(1, int(pixel_scale)))
    return point_normals(points), np.ones(len(points), bool)


def fuse_points(views: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], voxel_mm: float,
                counts: list[Any] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted voxel average of ``(points (N,3) in view frame, normals (N,3) towards that view's
    camera, confidence (N,), pose 4x4)`` per view.

    Returns fused points (M, 3), unit normals (M, 3) in the common frame, the summed weight of
    each fused point (M,) and the number of views that saw it (M,).  ``counts``: per view the raw
    points each point stands for (N,) or None (one each); the list is replaced by one array, the
    raw points of each fused point (M,), for :func:`mean_weight_keep`."""
    from scanner.fusion.kernels import view_weights, voxel_average, voxel_keys_of, weighted_place

    ws = [view_weights(pts, n, conf) for pts, n, conf, _T in views]  # confidence x cos^2
    m = sum(int((w > 1e-3).sum()) for w in ws)
    pts = np.empty((m, 3))
    nrm = np.empty((m, 3))
    w = np.empty(m)
    vid = np.empty(m, np.int64)
    off = 0
    for k, ((p_k, n_k, _c, T), w_k) in enumerate(zip(views, ws)):
        off = weighted_place(p_k, n_k, w_k, np.ascontiguousarray(T, np.float64), k, pts, nrm, w, vid, off)
    lin = voxel_keys_of(pts, float(voxel_mm))

    # one stable sort and one pass (numba) over the voxels' runs, in place of np.unique's inverse
    # and seven bincounts; fused points in voxel-key order, sums in point order as before
    order = np.argsort(lin, kind="stable")
    out = voxel_average(order, lin, pts, nrm, w, vid, len(views))
    if counts is not None:
        # the raw points each fused point stands for: each view's counts in placement order (the
        # points weighted_place kept), summed over the runs of the sorted voxel keys
        c = np.concatenate([np.ones(int((w_k > 1e-3).sum())) if c_k is None else
                            np.asarray(c_k, np.float64)[w_k > 1e-3] for c_k, w_k in zip(counts, ws)])
        ls = lin[order]
        counts.clear()
        counts.append(np.add.reduceat(c[order], np.flatnonzero(np.diff(ls, prepend=ls[0] - 1)))
                      if len(ls) else np.zeros(0))
    return out


def mean_weight_keep(points: np.ndarray, weights: np.ndarray, raw: np.ndarray | None, cell_mm: float,
                     min_mean_weight: float) -> np.ndarray:
    """Which fused points (M,) are kept for the surface: those whose neighbourhood (cells of
    ``cell_mm``) has a mean weight per raw measurement, ``sum w / sum raw`` (``confidence x cos^2``
    of the raw points there), of at least ``min_mean_weight`` x its median over the fused points.
    A quality test, not a quantity test: it does not depend on how finely the views sample the
    surface or on how many views overlap elsewhere (``raw``: the raw points per fused point,
    :func:`fuse_points` ``counts``; None: one each)."""
    if min_mean_weight <= 0 or len(points) == 0:
        return np.ones(len(points), bool)
    from scanner.fusion.kernels import voxel_keys_of

    n = np.ones(len(points)) if raw is None else np.asarray(raw, np.float64)
    lin = voxel_keys_of(np.asarray(points, np.float64), float(cell_mm))
    _u, inv = np.unique(lin, return_inverse=True)
    mean = (np.bincount(inv, weights) / np.maximum(np.bincount(inv, n), 1e-12))[inv]
    return mean >= min_mean_weight * float(np.median(mean))


def mesh_from_points(points: np.ndarray, normals: np.ndarray, cell_mm: float = 0.6, trim_mm: float = 1.0,
                     keep_closed: bool = False, threads: int = 0) -> tuple[Any, dict[str, Any]]:
    """Screened Poisson surface of oriented points; trimmed (module docstring). Returns the open3d
    mesh and facts (depth, closed vertex count, trimmed vertices)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.normals = o3d.utility.Vector3dVector(normals)
    extent = float(np.ptp(points, axis=0).max()) * 1.1
    depth = int(min(12, max(6, math.ceil(math.log2(extent / cell_mm)))))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, _dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pc, depth=depth, scale=1.1, linear_fit=False, n_threads=threads)
    facts: dict[str, Any] = {"poisson_depth": depth, "closed_vertices": len(mesh.vertices)}
    if not keep_closed:
        import open3d as o3d

        v = np.asarray(mesh.vertices)
        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points.astype(np.float32)))
        nns.knn_index()
        _, d2 = nns.knn_search(o3d.core.Tensor(v.astype(np.float32)), 1)
        far = np.sqrt(d2.numpy()[:, 0]) > trim_mm
        mesh.remove_vertices_by_mask(far)
        mesh.remove_unreferenced_vertices()
        # drop small islands the trimming leaves behind
        tri_cl, _, areas = mesh.cluster_connected_triangles()
        tri_cl = np.asarray(tri_cl)
        areas = np.asarray(areas)
        if len(areas) > 1:
            mesh.remove_triangles_by_mask(areas[tri_cl] < 0.01 * areas.max())
            mesh.remove_unreferenced_vertices()
        facts["trimmed_vertices"] = int(far.sum())
    mesh.compute_vertex_normals()
    return mesh, facts


def write_mesh(path: str | Path, mesh: Any) -> Path:
    """Write a mesh atomically: binary PLY (mm), or OBJ / STL by the extension."""
    import open3d as o3d

    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".ply", ".obj", ".stl"):
        raise ParameterError(f"--out {path}: the mesh must be .ply, .obj or .stl")
    if path.is_dir():
        raise ParameterError(f"--out {path}: is a folder, expected a mesh file path")
    with atomic_path(path, suffix=ext) as tmp:
        if ext == ".stl":
            mesh.compute_triangle_normals()
        ok = o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, write_vertex_normals=True)
        if not ok:
            raise OSError(f"open3d could not write {path}")
    return path


def mesh_from_sdf(points: np.ndarray, normals: np.ndarray, weights: np.ndarray, voxel_mm: float = 0.5,
                  radius_mm: float = 1.1, min_weight: float = 0.0, min_support: float = 0.3,
                  min_mean_weight: float = 0.01, raw: np.ndarray | None = None
                  ) -> tuple[Any, dict[str, Any]]:
    """Marching cubes (numba, :func:`scanner.fusion.kernels.marching_cubes`) of the implicit
    moving-least-squares surface of the fused oriented points
    (:func:`scanner.fusion.kernels.splat_sdf`): the surface only exists where fused points are
    (no trimming needed), vertices at the zero crossing of the kernel-weighted signed plane
    distances.  A voxel is used where both

    * its geometric support ``sum_i phi_i`` (one point's kernel = 1 at its centre) is at least
      ``min_support`` (0.3: within about 0.75 ``radius_mm`` of a point - the surface reaches as
      far as the points do, whatever their weights), and
    * its weighted kernel sum is at least ``min_weight`` x the median (0: off, the default).

    Before the splat, the fused points whose neighbourhood's mean weight per raw measurement is
    below ``min_mean_weight`` x the median are left out (:func:`mean_weight_keep`, cells of
    ``radius_mm``; ``raw``: raw points per fused point): only the surface that nothing but very
    grazing or low-confidence measurements saw is dropped, whatever the sampling density."""
    import open3d as o3d

    from scanner.fusion.kernels import marching_cubes, mesh_components, splat_sdf

    keep = mean_weight_keep(points, weights, raw, radius_mm, min_mean_weight)
    dropped = int(len(keep) - np.count_nonzero(keep))
    if dropped:
        points, normals, weights = points[keep], normals[keep], weights[keep]
    keys, sdf, den, geo = splat_sdf(points, normals, weights, voxel_mm, radius_mm)
    pos = den[geo >= min_support]
    thr = float(min_weight * np.median(pos[:: max(1, len(pos) // 100000)])) if len(pos) else np.inf
    used = (den >= thr) & (geo >= min_support)
    # marching cubes over the blocks with a used voxel only (numba, parallel over the blocks; a
    # cell makes triangles when its 8 corners are used), on the signed distance in units of two
    # voxels clipped to [-1, 1] as the TSDF grid open3d's extraction read before
    verts, tri = marching_cubes(keys, np.clip(sdf / np.float32(2.0 * voxel_mm), -1.0, 1.0), used, voxel_mm)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(tri))
    facts: dict[str, Any] = {"mesh_method": "implicit-mls", "voxel_mm": voxel_mm, "blocks": len(keys),
                             "blocks_meshed": int(used.any(axis=1).sum()),
                             "low_weight_points_dropped": dropped}
    tri_cl, areas = mesh_components(verts, tri)
    if len(areas) > 1:
        small = areas[tri_cl] < 0.01 * areas.max()
        facts["island_triangles_removed"] = int(small.sum())
        mesh.remove_triangles_by_mask(small)
        mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return mesh, facts
