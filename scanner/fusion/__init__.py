"""Multi-view head model: segmentation, registration, weighted fusion, mesh, measurements.

A workflow-layer consumer of point clouds (docs/fusion.md).  Frames and units: every input is in
its own left camera optical frame (mm); the output is in the FIRST input's frame (mm).

:func:`fuse` runs the pipeline on :class:`~scanner.fusion.views.View` objects (see
:func:`~scanner.fusion.views.load_view`); :mod:`scanner.fusion.measure` measures a mesh.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.errors import ScannerError
from scanner.fusion.mesh import fuse_points, mesh_from_points, mesh_from_sdf, write_mesh
from scanner.fusion.register import PairResult, RegisterParams, register_views
from scanner.fusion.views import (
    View,
    bin_view,
    load_view,
    load_views,
    segment_views,
    subject_normals,
    view_from_cloud,
)

__all__ = [
    "FuseParams",
    "FusionError",
    "FusionResult",
    "PairResult",
    "RegisterParams",
    "View",
    "fuse",
    "load_view",
    "load_views",
    "view_from_cloud",
    "write_mesh",
]

log = logging.getLogger("scanner.fusion")


class FusionError(ScannerError):
    """The views cannot be fused (no overlap, first view unregistrable...)."""

    code = "fusion_failed"


@dataclass(frozen=True)
class FuseParams:
    """Fusion parameters (mm); see docs/fusion.md for the defaults' reasons."""

    register: RegisterParams = field(default_factory=RegisterParams)
    #: an organised view whose pixels are finer than this on the surface is binned to about it
    #: (views.bin_view; 0: never)
    pixel_bin_mm: float = 0.5
    cluster_voxel_mm: float = 3.0
    static_tol_mm: float = 1.5
    fuse_voxel_mm: float = 0.4
    mesh_voxel_mm: float = 0.5
    mesh_radius_mm: float = 1.1
    mesh_min_support: float = 0.3
    #: the weighted kernel sum's floor, x its median (0: off; the rule before mesh_min_mean_weight)
    mesh_min_weight: float = 0.0
    #: fused points whose neighbourhood's mean weight per raw measurement (confidence x cos^2) is
    #: below this x its median are left out of the mesh (mesh.mean_weight_keep)
    mesh_min_mean_weight: float = 0.01
    poisson_cell_mm: float = 0.6
    trim_mm: float = 1.0
    keep_closed: bool = False


@dataclass
class FusionResult:
    """The mesh (open3d TriangleMesh, mm, view 0's frame) and the per-view report."""

    mesh: Any
    views: list[dict[str, Any]]
    pairs: list[dict[str, Any]]
    fused_points: np.ndarray
    timings_ms: dict[str, float]
    facts: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        return {"views": self.views, "pairs": self.pairs, "vertices": len(self.mesh.vertices),
                "triangles": len(self.mesh.triangles), "registered": sum(v["registered"] for v in self.views),
                **self.facts, "timings_ms": {k: round(v, 1) for k, v in self.timings_ms.items()}}


def fuse(views: list[View], params: FuseParams | None = None) -> FusionResult:
    """Segment, register (no prior), fuse and mesh ``views``; view 0 defines the frame."""
    p = params or FuseParams()
    if len(views) < 1:
        raise FusionError("no input views")
    t0 = time.perf_counter()
    c0 = time.process_time()
    for v in views:
        bin_view(v, p.pixel_bin_mm)
    t0b = time.perf_counter()
    c0b = time.process_time()
    segment_views(views, p.cluster_voxel_mm, p.static_tol_mm)
    t1 = time.perf_counter()
    c1 = time.process_time()
    normals = []
    for v in views:
        n, ok = subject_normals(v)
        v.subject[np.flatnonzero(v.subject)[~ok]] = False  # isolated pixels: no normal, dropped
        normals.append(n[ok])
    subjects = [v.points[v.subject] for v in views]
    t1n = time.perf_counter()
    c1n = time.process_time()
    from scanner.fusion.kernels import view_weights

    # confidence x count x cos^2 of the viewing angle (the fusion's weights), one numba pass a view
    trust = [view_weights(subjects[k], normals[k], v.weight()[v.subject]) for k, v in enumerate(views)]
    poses, pairs, treg = register_views(subjects, normals, p.register, trust)
    t2 = time.perf_counter()
    c2 = time.process_time()
    creg = treg.pop("cpu")
    if len(views) > 1 and all(T is None for T in poses[1:]):
        raise FusionError("no view overlaps the first one ("
                          + "; ".join(f"{views[q.j].name} -> {views[q.i].name}: {q.note}" for q in pairs)
                          + ")")
    rep = []
    for k, v in enumerate(views):
        best = [q for q in pairs if k in (q.i, q.j)]
        acc = [q for q in best if q.accepted]
        rep.append({
            "input": v.name, "registered": poses[k] is not None,
            "fitness": round(max((q.fitness for q in acc), default=0.0), 4),
            "residual_mm": round(min((q.rmse_mm for q in acc), default=float("nan")), 4) if acc else None,
            "pose": None if poses[k] is None else np.round(poses[k], 6).tolist(),
            "segmentation": v.info.get("segmentation"),
            "note": "" if poses[k] is not None or k == 0 else
                    "left out: " + ("; ".join(q.note for q in best if q.note) or "not connected to view 0"),
        })
        if poses[k] is None:
            log.warning("%s left out: %s", v.name, rep[-1]["note"])
    used = [(subjects[k], normals[k], v.weight()[v.subject], poses[k])
            for k, v in enumerate(views) if poses[k] is not None]
    raw: list = [None if v.count is None else v.count[v.subject] for k, v in enumerate(views)
                 if poses[k] is not None]
    fp, fn, fw, seen = fuse_points(used, p.fuse_voxel_mm, raw)
    t3 = time.perf_counter()
    c3 = time.process_time()
    if p.keep_closed:
        mesh, facts = mesh_from_points(fp, fn, p.poisson_cell_mm, p.trim_mm, True)
    else:
        mesh, facts = mesh_from_sdf(fp, fn, fw, p.mesh_voxel_mm, p.mesh_radius_mm, p.mesh_min_weight,
                                    p.mesh_min_support, p.mesh_min_mean_weight, raw[0])
    t4 = time.perf_counter()
    c4 = time.process_time()
    facts["area_mm2"] = round(float(mesh.get_surface_area()), 1)
    facts["fused_points"] = len(fp)
    facts["fused_points_seen_twice"] = int((seen >= 2).sum())
    timings = {"bin": (t0b - t0) * 1e3, "segment": (t1 - t0b) * 1e3, "normals": (t1n - t1) * 1e3, **treg,
               "fuse": (t3 - t2) * 1e3,
               "mesh": (t4 - t3) * 1e3, "total": (t4 - t0) * 1e3}
    # CPU time of the process (all threads) per step: on a shared machine the wall clock is not
    # a measure of the work
    cpu = {"bin": c0b - c0, "segment": c1 - c0b, "normals": c1n - c1, **creg, "fuse": c3 - c2,
           "mesh": c4 - c3, "total": c4 - c0}
    facts["cpu_ms"] = {k: round(v * 1e3, 1) for k, v in cpu.items()}
    prs = [{"views": [views[q.i].name, views[q.j].name], "fitness": round(q.fitness, 4),
            "residual_mm": round(q.rmse_mm, 4), "accepted": q.accepted, "note": q.note, **q.extra}
           for q in pairs]
    return FusionResult(mesh, rep, prs, fp, timings, facts)
