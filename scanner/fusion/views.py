"""Loading views and separating the subject from the static background and stray points.

A *view* is one point cloud in its own left camera optical frame (mm): a PLY written by
``scanner reconstruct`` / ``scan`` / ``record`` or a capture folder (reconstructed here).

Segmentation (:func:`segment_views`), general, no depth tuned to a scene:

1. each view is binned on a ``cluster_voxel_mm`` grid and the occupied voxels are clustered by
   connectivity (DBSCAN, eps = 2.5 voxels): a subject in front of a room is separated from it
   by the depth gap along the rays;
2. a cluster is *background* if it stays put across views: most of its voxels have a point of
   another view within ``static_tol_mm`` in the raw camera frame (the subject moved, the room
   did not).  With a single view, a cluster is background if it is a plane (RMS to its
   least-squares plane < 1 % of its extent) lying behind every other cluster;
3. the subject is the largest remaining cluster; every other cluster (strays, other objects) is
   dropped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import CaptureFormatError, ParameterError
from scanner.pointcloud import PointCloud, read_ply

__all__ = ["View", "bin_view", "load_view", "load_views", "pixel_footprint", "segment_views",
           "subject_normals", "voxel_keys"]

log = logging.getLogger("scanner.fusion.views")


@dataclass
class View:
    """One input: ``points`` (N, 3) float64 mm in its own camera frame, ``confidence`` (N,) in
    [0, 1], and after segmentation ``subject`` (N,) bool."""

    name: str
    points: np.ndarray
    confidence: np.ndarray
    pixels: np.ndarray | None = None
    subject: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)
    #: what :func:`segment_views` derived from the points alone (clusters, hashes), kept for
    #: later calls on the same view (live fusion segments each new view against earlier ones)
    cache: dict[Any, Any] = field(default_factory=dict, repr=False)
    #: how many raw points each point stands for (N,) after :func:`bin_view`; None: one each
    count: np.ndarray | None = None
    #: after :func:`bin_view`: -1 for a block point (the organised binned grid), else the row of
    #: the block point a kept, not averaged point belongs to (it takes that point's normal)
    parent: np.ndarray | None = None

    def pixel_scale(self) -> int:
        """The pixel bin factor of :func:`bin_view` (1: not binned)."""
        return int((self.info.get("pixel_bin") or {}).get("factor", 1))

    def weight(self) -> np.ndarray:
        """Per point its confidence times the raw points it stands for (N,)."""
        return self.confidence if self.count is None else self.confidence * self.count


def load_view(path: str | Path) -> View:
    """Read a cloud PLY or reconstruct a capture folder; errors name the input."""
    p = Path(path)
    if p.is_dir():
        from scanner.capture import read_capture
        from scanner.reconstruct import reconstruct_capture

        try:
            cloud = reconstruct_capture(read_capture(p)).cloud
        except (OSError, ValueError) as exc:
            raise CaptureFormatError(f"{p}: cannot read the capture folder ({exc})") from exc
    elif p.is_file():
        try:
            cloud = read_ply(p)
        except (OSError, ValueError, KeyError) as exc:
            raise CaptureFormatError(f"{p}: not a readable point cloud PLY ({exc})") from exc
    else:
        raise ParameterError(f"{p}: no such cloud PLY or capture folder")
    return view_from_cloud(p.name if p.is_file() else str(p), cloud)


def load_views(paths: list[str | Path]) -> list[View]:
    """:func:`load_view` of each input, in order; cloud PLYs on two threads (reading a file and
    numpy's copies release the GIL), capture folders one after the other (a reconstruction uses
    both cores itself).  The first input that fails raises, as :func:`load_view` would."""
    ps = [Path(x) for x in paths]
    if len(ps) < 2 or not all(p.is_file() for p in ps):
        return [load_view(p) for p in ps]
    import os
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(min(2, os.cpu_count() or 1)) as pool:
        return list(pool.map(load_view, ps))


def view_from_cloud(name: str, cloud: PointCloud) -> View:
    raw = np.asarray(cloud.points)
    # finiteness on the stored (float32) values; no masked copies when every point is finite
    ok = np.isfinite(raw).all(axis=1) if raw.ndim == 2 and len(raw) else np.zeros(len(raw), bool)
    n_ok = int(np.count_nonzero(ok))
    if n_ok == 0:
        raise CaptureFormatError(f"{name}: the cloud is empty (no finite points)")
    sel = slice(None) if n_ok == len(raw) else ok
    pts = np.asarray(raw[sel], np.float64)
    conf = cloud.fields.get("confidence")
    conf = np.ones(n_ok) if conf is None else np.clip(np.asarray(conf[sel], np.float64), 0, 1)
    pix = None
    if "pixel_0" in cloud.fields and "pixel_1" in cloud.fields:
        pix = np.stack([cloud.fields["pixel_0"][sel], cloud.fields["pixel_1"][sel]], 1)
    if n_ok < 1000:
        raise CaptureFormatError(f"{name}: only {n_ok} points, too few to register (>= 1000)")
    return View(name, pts, conf, pix)


def pixel_footprint(view: View) -> float:
    """Median distance (mm) between horizontally adjacent pixels' points of an organised view (the
    points in raster order, as ``scanner reconstruct`` writes them; pairs over 2 mm apart, depth
    jumps, left out); nan when the view has no pixels or too few such pairs."""
    if view.pixels is None or len(view.points) < 2:
        return float("nan")
    step = max(1, len(view.points) // 20000)  # a sample of consecutive pairs is plenty for a median
    k = np.arange(0, len(view.points) - 1, step)
    a = view.pixels[k].astype(np.int64)
    b = view.pixels[k + 1].astype(np.int64)
    nb = k[(b[:, 0] == a[:, 0] + 1) & (b[:, 1] == a[:, 1])]
    if len(nb) < 1000:
        return float("nan")
    d = np.linalg.norm(view.points[nb + 1] - view.points[nb], axis=1)
    d = d[d < 2.0]
    return float(np.median(d)) if len(d) >= 1000 else float("nan")


def bin_view(view: View, target_mm: float, tol_mm: float = 1.5) -> int:
    """Bin an organised view whose pixels are finer than ``target_mm`` on the surface: blocks of
    b x b pixels, b = round(``target_mm`` / :func:`pixel_footprint`).  A block's points within
    ``target_mm`` of its median-depth point are averaged into one point (confidence-weighted)
    that carries their count (:attr:`View.count`: the fusion's weights and its noise averaging
    are as before); its other points within ``tol_mm`` (a grazing slope, where the block spans
    more than ``target_mm``) are kept as they are, so the surface keeps its sampling there
    (:attr:`View.parent`: they take their block point's normal); points beyond ``tol_mm`` (another
    surface: an occluding edge) are left out, not blended.  Work that scales with the points
    (segmentation, normals, registration, fusion) then runs on about b^2 fewer.  Returns b (1:
    nothing done)."""
    if target_mm <= 0 or view.pixels is None or view.count is not None:
        return 1
    fp = pixel_footprint(view)
    if not np.isfinite(fp) or fp <= 0:
        return 1
    b = int(min(4, max(1, round(target_mm / fp))))
    if b == 1:
        return 1
    from scanner.fusion.kernels import pixel_bins

    raw = len(view.points)
    pts, conf, cnt, pix, par = pixel_bins(view.pixels, view.points, view.confidence, b, target_mm, tol_mm)
    view.points, view.confidence, view.count, view.pixels, view.parent = pts, conf, cnt, pix, par
    view.cache.clear()
    view.info["pixel_bin"] = {"factor": b, "footprint_mm": round(fp, 4), "raw_points": raw,
                              "block_points": int(np.count_nonzero(par < 0)),
                              "kept_points": int(np.count_nonzero(par >= 0))}
    return b


def subject_normals(view: View) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals towards the camera (S, 3) of the view's subject points and their validity
    (S,): :func:`scanner.fusion.mesh.view_normals` on the organised grid; after :func:`bin_view`,
    on the block points' grid, each kept point taking its block point's normal."""
    from scanner.fusion.mesh import view_normals

    assert view.subject is not None
    sub = view.subject
    if view.parent is None:
        return view_normals(view.points[sub], None if view.pixels is None else view.pixels[sub])
    assert view.pixels is not None
    grid = sub & (view.parent < 0)
    n_g, ok_g = view_normals(view.points[grid], view.pixels[grid], view.pixel_scale())
    nrm = np.zeros((len(view.points), 3))
    ok = np.zeros(len(view.points), bool)
    nrm[grid] = n_g
    ok[grid] = ok_g
    kept = np.flatnonzero(sub & (view.parent >= 0))
    par = view.parent[kept]
    nrm[kept] = nrm[par]
    ok[kept] = ok[par]  # False too when the block point is not in the subject
    return nrm[sub], ok[sub]


def voxel_keys(points: np.ndarray, voxel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(unique voxel index per point (N,), centroid of each occupied voxel (M, 3))."""
    q = np.floor(points / voxel_mm).astype(np.int64)
    q -= q.min(axis=0)
    dims = q.max(axis=0) + 1
    lin = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    _, inv, counts = np.unique(lin, return_inverse=True, return_counts=True)
    cent = np.zeros((len(counts), 3))
    for c in range(3):
        cent[:, c] = np.bincount(inv, weights=points[:, c], minlength=len(counts)) / counts
    return inv, cent


def _clusters(points: np.ndarray, voxel_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(voxel index per point, voxel centroids, cluster label per voxel): voxels connected within
    2.5 voxels."""
    from scanner.fusion.kernels import voxel_components, voxel_runs

    cells, inv, cent, _dims = voxel_runs(points, voxel_mm)
    lab = voxel_components(cells, 2.5)
    sizes = np.bincount(lab)
    lab = np.where(sizes[lab] >= 4, lab, -1)  # fewer than 4 voxels: scattered points
    return inv, cent, lab


def _is_far_plane(c: np.ndarray, others: list[np.ndarray]) -> bool:
    mu = c.mean(axis=0)
    _, s, _ = np.linalg.svd(c - mu, full_matrices=False)
    extent = float(np.ptp(c, axis=0).max())
    rms = float(s[-1] / np.sqrt(len(c)))
    behind = all(float(np.median(np.linalg.norm(c, axis=1))) > float(np.median(np.linalg.norm(o, axis=1)))
                 for o in others)
    return rms < 0.01 * extent and behind and len(others) > 0


def segment_views(views: list[View], cluster_voxel_mm: float = 3.0, static_tol_mm: float = 1.5,
                  static_share: float = 0.6, only: int | None = None) -> None:
    """Set ``view.subject`` of every view (module docstring); ``view.info["segmentation"]``.
    ``only``: segment that view alone, the others serving as references (live fusion: the new
    view against the last ones received)."""
    from scanner.fusion.kernels import PointHash, near_mask

    cents, labels, invs = [], [], []
    key = ("clusters", float(cluster_voxel_mm))
    todo = [v for v in views if key not in v.cache]
    if len(todo) > 1:  # per view and independent: two threads (the numba passes release the GIL)
        import os
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(2, os.cpu_count() or 1)) as pool:
            for v, c in zip(todo, pool.map(lambda v: _clusters(v.points, cluster_voxel_mm), todo)):
                v.cache[key] = c
    for v in views:
        if key not in v.cache:
            v.cache[key] = _clusters(v.points, cluster_voxel_mm)
        inv, cent, lab = v.cache[key]
        cents.append(cent)
        invs.append(inv)
        labels.append(lab)
    for i, v in enumerate(views):
        if only is not None and i != only:
            continue
        lab = labels[i]
        ids = [k for k in np.unique(lab) if k >= 0]
        if not ids:
            raise CaptureFormatError(f"{v.name}: no connected surface found (only scattered points)")
        others = [cents[j] for j in range(len(views)) if j != i]
        static_ids: list[int] = []
        if others:
            near = np.zeros(len(cents[i]), int)
            for j, o in enumerate(views):
                if j == i:
                    continue
                hk = ("centroid_hash", float(cluster_voxel_mm), float(static_tol_mm))
                if hk not in o.cache:
                    o.cache[hk] = PointHash(cents[j], static_tol_mm)
                near += near_mask(o.cache[hk], cents[i])  # a partner within the tolerance
            still = near >= max(1, int(np.ceil(0.5 * len(others))))
            for k in ids:
                if float(still[lab == k].mean()) > static_share:
                    static_ids.append(k)
        if len(views) == 1 or len(static_ids) == len(ids):
            static_ids = []
            sizes = {k: int((lab == k).sum()) for k in ids}
            for k in ids:
                rest = [cents[i][lab == m] for m in ids if m != k and sizes[m] > 0.05 * sizes[k]]
                if sizes[k] > 50 and _is_far_plane(cents[i][lab == k], rest):
                    static_ids.append(k)
        live = [k for k in ids if k not in static_ids]
        if not live:
            raise CaptureFormatError(f"{v.name}: only static background, no subject")
        sizes = {k: int((lab == k).sum()) for k in live}
        best = max(live, key=lambda k: sizes[k])
        keep = [k for k in live if k == best]  # strays and other objects dropped
        vox_subject = np.isin(lab, keep)
        v.subject = vox_subject[invs[i]]
        v.info["segmentation"] = {
            "clusters": len(ids), "background_clusters": len(static_ids),
            "dropped_clusters": len(live) - len(keep),
            "subject_points": int(v.subject.sum()), "points": len(v.points),
        }
        log.info("%s: %d clusters, %d background, subject %d of %d points", v.name, len(ids),
                 len(static_ids), int(v.subject.sum()), len(v.points))
