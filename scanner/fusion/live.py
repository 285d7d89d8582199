"""Live fusion: register each cloud of a running daemon's stream as it arrives (docs/fusion.md).

:class:`LiveFusion` takes views one at a time (:meth:`LiveFusion.add`) and keeps, in the FIRST
view's left camera optical frame (mm):

* the subject of each view - :func:`scanner.fusion.views.segment_views` of the new view against
  the last two views received (the static room is what did not move between them; the first
  view alone: the far-plane rule) - and its normals (:func:`scanner.fusion.mesh.view_normals`);
* a pose per view: the new view is registered onto the most recent registered view from a pose
  prior first (:meth:`LiveFusion._priors`: the last motion repeated, then no motion;
  :func:`scanner.fusion.register.prior_pair`, accepted only with a residual within
  ``residual_ratio`` x the median of the pairs so far), and without a prior
  (:func:`scanner.fusion.register.register_views` on the pair) only when that fails; placed by
  that pair, it is checked at the chain's pose against up to ``loop_pairs`` more registered
  views whose viewing direction (camera axis in the first frame) is within ``loop_angle_deg``
  of its own (loop closures, :func:`scanner.fusion.register.checked_pair`).  All accepted pairs
  form one pose graph (open3d Levenberg-Marquardt, view 0 fixed) re-solved after every view,
  and :meth:`LiveFusion.refine` (called by :meth:`LiveFusion.finish`) refines every pose at
  once over every pair, as the offline pipeline does;
* a view that does not register onto any earlier one is reported and left out (it may be
  retried by nothing: the person is asked to turn back); a gap in scan ids (a cloud lost by a
  slow consumer) is reported by :func:`fuse_stream`;
* coverage: the directions the seen surface faces, as yaw sectors about the first view's
  vertical (camera -y) axis; a sector counts once ``sector_area_mm2`` of surface (2 mm grid)
  faces it.  Yaw 0 faces the first camera, > 0 the first frame's +x side.

:meth:`LiveFusion.finish` fuses the registered views (weighted voxel average,
:func:`scanner.fusion.mesh.fuse_points`) and meshes them (:func:`scanner.fusion.mesh.mesh_from_sdf`,
or screened Poisson with ``keep_closed``), as ``scanner fuse`` does offline.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.errors import ScannerError
from scanner.fusion.mesh import fuse_points, mesh_from_points, mesh_from_sdf
from scanner.fusion.register import (
    PairResult,
    ViewLevels,
    checked_pair,
    composed_pair,
    prior_pair,
    refine_joint,
    register_views,
    self_residual,
)
from scanner.fusion.views import View, bin_view, segment_views, subject_normals, view_from_cloud
from scanner.pointcloud import PointCloud

__all__ = ["LiveFusion", "LiveParams", "LiveReport", "cloud_for_fusion", "fuse_stream", "yaw_sectors"]

log = logging.getLogger("scanner.fusion.live")

@dataclass(frozen=True)
class LiveParams:
    """Live-fusion parameters (mm, deg) beyond :class:`scanner.fusion.FuseParams`."""

    loop_pairs: int = 2
    loop_angle_deg: float = 70.0
    consistency_mm: float = 2.5
    sector_deg: float = 30.0
    sector_area_mm2: float = 400.0
    segment_against: int = 2
    #: register a view from a pose prior first (:meth:`LiveFusion._priors`), globally only when that
    #: fails
    use_priors: bool = True
    #: refine each new pair jointly before the pose graph (the final :meth:`LiveFusion.refine`
    #: refines every pose at the end either way)
    refine_pairs: bool = False


@dataclass
class LiveReport:
    """What one added view did: ``registered``, ``note``, coverage so far, work time (ms)."""

    index: int
    name: str
    registered: bool
    note: str
    views_registered: int
    coverage: float
    missing: list[str]
    work_ms: float
    timings_ms: dict[str, float] = field(default_factory=dict)
    pairs: list[dict[str, Any]] = field(default_factory=list)

    def line(self) -> str:
        state = "registered" if self.registered else "NOT registered"
        miss = ", ".join(self.missing) if self.missing else "none"
        return (f"view {self.index} ({self.name}): {state}" + (f" ({self.note})" if self.note else "")
                + f"; {self.views_registered} registered, coverage {100 * self.coverage:.0f} %, "
                f"missing yaw sectors: {miss}; {self.work_ms:.0f} ms")

    def as_dict(self) -> dict[str, Any]:
        return {"index": self.index, "input": self.name, "registered": self.registered, "note": self.note,
                "views_registered": self.views_registered, "coverage": round(self.coverage, 4),
                "missing_yaw_sectors": self.missing, "work_ms": round(self.work_ms, 1),
                "timings_ms": {k: round(v, 1) for k, v in self.timings_ms.items()}, "pairs": self.pairs}


def cloud_for_fusion(cloud: PointCloud) -> PointCloud:
    """A stream cloud (``pixel`` (M, 2) field) with the ``pixel_0``/``pixel_1`` fields of a PLY."""
    f = dict(cloud.fields)
    pix = f.pop("pixel", None)
    if pix is not None and pix.ndim == 2 and pix.shape[1] == 2:
        f["pixel_0"], f["pixel_1"] = pix[:, 0], pix[:, 1]
    return PointCloud(cloud.points, f, dict(cloud.metadata))


def yaw_sectors(normals: np.ndarray, sector_deg: float) -> np.ndarray:
    """Sector index (N,) of unit normals (first frame): yaw about the camera -y axis, 0 facing
    the camera (normal -z), sectors of ``sector_deg`` starting at -180 deg."""
    az = np.degrees(np.arctan2(normals[:, 0], -normals[:, 2]))
    n = round(360.0 / sector_deg)
    return np.minimum(((az + 180.0) / sector_deg).astype(np.int64), n - 1)


class LiveFusion:
    """Incremental registration and coverage of views arriving one by one (module docstring)."""

    def __init__(self, params: Any = None, live: LiveParams | None = None) -> None:
        from scanner.fusion import FuseParams

        params = params or FuseParams()
        self.p = params
        self.lp = live or LiveParams()
        self.views: list[View] = []
        self.subjects: list[np.ndarray] = []
        self.normals: list[np.ndarray] = []
        self.poses: list[np.ndarray | None] = []
        self.levels: list[ViewLevels | None] = []
        self.pairs: list[PairResult] = []
        self.reports: list[LiveReport] = []
        self._cells = np.zeros(0, np.int64)  # (yaw sector, 2 mm cell) keys of the seen surface

    # -- progress -----------------------------------------------------------------------------
    @property
    def registered(self) -> int:
        return sum(T is not None for T in self.poses)

    def coverage(self) -> tuple[float, list[str]]:
        """(share of yaw sectors seen, the missing sectors as "A..B deg")."""
        s = self.lp.sector_deg
        nsec = round(360.0 / s)
        per = np.bincount(self._cells >> 48, minlength=nsec)
        have = [int(c) * 4.0 >= self.lp.sector_area_mm2 for c in per]  # 2 mm cells: 4 mm2 each
        missing = [f"{-180 + k * s:g}..{-180 + (k + 1) * s:g}" for k, h in enumerate(have) if not h]
        return sum(have) / len(have), missing

    def _add_coverage(self, k: int) -> None:
        T = self.poses[k]
        assert T is not None
        step = max(1, len(self.subjects[k]) // 40000)  # a 2 mm grid needs no more points
        pts = self.subjects[k][::step] @ T[:3, :3].T + T[:3, 3]
        nrm = self.normals[k][::step] @ T[:3, :3].T
        sec = yaw_sectors(nrm, self.lp.sector_deg)
        q = np.floor(pts / 2.0).astype(np.int64) & 0xFFFF  # 131 m wrap: unique within a head
        key = (((sec << 16) | q[:, 0]) << 16 | q[:, 1]) << 16 | q[:, 2]
        self._cells = np.union1d(self._cells, key)

    # -- adding views -------------------------------------------------------------------------
    def add_cloud(self, name: str, cloud: PointCloud) -> LiveReport:
        """Add one cloud (its own left camera frame, mm); a bad cloud is reported, not raised."""
        try:
            view = view_from_cloud(name, cloud_for_fusion(cloud))
        except ScannerError as exc:
            return self._skip(name, f"unusable cloud: {exc}")
        return self.add(view)

    def _skip(self, name: str, note: str) -> LiveReport:
        cov, miss = self.coverage()
        r = LiveReport(len(self.reports), name, False, note, self.registered, cov, miss, 0.0)
        self.reports.append(r)
        log.warning("%s skipped: %s", name, note)
        return r

    def add(self, view: View) -> LiveReport:
        """Segment, register and account for one view (module docstring)."""
        t0 = time.perf_counter()
        bin_view(view, getattr(self.p, "pixel_bin_mm", 0.0))
        refs = self.views[-self.lp.segment_against:]
        try:
            segment_views([view, *refs], self.p.cluster_voxel_mm, self.p.static_tol_mm, only=0)
        except ScannerError as exc:
            return self._skip(view.name, f"no subject found: {exc}")
        t1 = time.perf_counter()
        assert view.subject is not None
        n, ok = subject_normals(view)
        view.subject[np.flatnonzero(view.subject)[~ok]] = False
        k = len(self.views)
        self.views.append(view)
        self.subjects.append(view.points[view.subject])
        self.normals.append(n[ok])
        self.poses.append(None)
        # registration levels (voxel grids, FPFH, samples, hashes) once per view, not per pair
        self.levels.append(ViewLevels(self.subjects[k], self.normals[k], self.p.register,
                                      np.random.default_rng(self.p.register.seed + k))
                           if len(self.subjects[k]) >= 1000 else None)
        t2 = time.perf_counter()
        note = ""
        pair_rep: list[dict[str, Any]] = []
        if k == 0 or self.registered == 0:
            if len(self.subjects[k]) < 1000:
                note = f"subject of only {len(self.subjects[k])} points"
            else:
                self.poses[k] = np.eye(4) if k == 0 else None
                if k != 0:
                    note = "the first view was not usable; this one cannot define the frame"
        else:
            note, pair_rep = self._register(k)
        t3 = time.perf_counter()
        if self.poses[k] is not None:
            self._add_coverage(k)
        t4 = time.perf_counter()
        cov, miss = self.coverage()
        r = LiveReport(k, view.name, self.poses[k] is not None, note, self.registered, cov, miss,
                       (t4 - t0) * 1e3, {"segment": (t1 - t0) * 1e3, "normals": (t2 - t1) * 1e3,
                                         "register": (t3 - t2) * 1e3, "coverage": (t4 - t3) * 1e3},
                       pair_rep)
        self.reports.append(r)
        if not r.registered:
            log.warning("%s left out: %s", view.name, note)
        return r

    def _pair(self, i: int, j: int) -> PairResult:
        """Register view j onto view i (no prior); the result's ``i``/``j`` are the view indices."""
        li, lj = self.levels[i], self.levels[j]
        poses, prs, _t = register_views([self.subjects[i], self.subjects[j]],
                                        [self.normals[i], self.normals[j]], self.p.register,
                                        levels=None if li is None or lj is None else [li, lj])
        q = prs[0]
        q.i, q.j = i, j
        if q.accepted and poses[0] is not None and poses[1] is not None:
            # the jointly refined pose (register_views' last step), not the pair's coarser one: the
            # per-pair fine ICP is off by default (RegisterParams.fine_iterations)
            q.T = np.linalg.inv(poses[0]) @ poses[1]
        return q

    def _loop_pair(self, i: int, j: int, T0: np.ndarray) -> PairResult:
        """A loop closure: view j onto view i from ``T0``, the pose the chain gives, verified by the
        mid ICP and the overlap test as offline (no global registration: the chain placed the view
        already), then refined jointly on the pair like :meth:`_pair`."""
        li, lj = self.levels[i], self.levels[j]
        if li is None or lj is None:
            return self._pair(i, j)
        p = self.p.register
        if not self.lp.refine_pairs:
            # the chain's pose checked as it is (overlap, residual): the final refinement over
            # every pair (refine) aligns it; a mid ICP here would only move it within the noise
            q = checked_pair(li, lj, i, j, p, T0)
            self._plausible(q)
            return q
        q = composed_pair(li, lj, i, j, p, T0)
        if q.accepted:
            self._refine_pair(q)
        return q

    def _priors(self, k: int, placed: list[int]) -> list[tuple[str, int, np.ndarray]]:
        """Pose priors for view k onto the most recent registered view i: (name, i, k's frame ->
        i's).  Consecutive views of a turning subject are close in pose: the motion between the
        last two registered views repeated (constant velocity, when they are as many views apart
        as i and k), then i's own pose (no motion)."""
        i = placed[-1]
        out: list[tuple[str, int, np.ndarray]] = []
        if len(placed) >= 2 and k - i == i - placed[-2]:
            Ph, Pi = self.poses[placed[-2]], self.poses[i]
            assert Ph is not None and Pi is not None
            out.append(("constant velocity", i, np.linalg.inv(Ph) @ Pi))
        out.append(("previous pose", i, np.eye(4)))
        return out

    def _plausible(self, q: PairResult) -> bool:
        """The offline false-match rule on one accepted pair: its residual at most
        ``residual_ratio`` x the median of the pairs accepted so far, or, for the first pair, x the
        residual the two views' own noise gives (:func:`scanner.fusion.register.self_residual` of
        each, added in quadrature: a face slid onto its mirror side overlaps but leaves about 10 x
        that).  A pair that fails is marked not accepted, with the reason."""
        if not q.accepted:
            return False
        p = self.p.register
        good = [x.rmse_mm for x in self.pairs if x.accepted and math.isfinite(x.rmse_mm)]
        if good:
            ref, what = float(np.median(good)), "the pairs' median"
        else:
            li, lj = self.levels[q.i], self.levels[q.j]
            if li is None or lj is None:
                return True
            ref, what = math.hypot(self_residual(li, p), self_residual(lj, p)), "the views' own noise"
            if not math.isfinite(ref):
                return True
        if math.isfinite(q.rmse_mm) and q.rmse_mm <= p.residual_ratio * ref:
            return True
        q.accepted = False
        q.note = (f"residual {q.rmse_mm:.3f} mm over {p.residual_ratio:g} x {what} ({ref:.3f} mm): "
                  "a false match")
        return False

    def _prior_anchor(self, k: int, placed: list[int]) -> tuple[PairResult | None, str]:
        """View k registered onto the most recent registered view from a pose prior
        (:meth:`_priors`, :func:`scanner.fusion.register.prior_pair`; refined jointly on the pair
        with ``refine_pairs``); None when no prior's pair passes the overlap test and
        :meth:`_plausible`."""
        p = self.p.register
        if not self.lp.use_priors:
            return None, ""
        why = []
        for name, i, T0 in self._priors(k, placed):
            li, lk = self.levels[i], self.levels[k]
            if li is None or lk is None:
                break
            q = prior_pair(li, lk, i, k, p, T0)
            if self._plausible(q):
                q.extra["prior"] = name
                self._refine_pair(q)
                return q, ""
            why.append(f"{name}: {q.note or 'not accepted'}")
        return None, "; ".join(why)

    def _refine_pair(self, q: PairResult) -> None:
        """The pair's joint refinement (register_views' last step) from its accepted pose."""
        p = self.p.register
        if p.joint_iterations <= 0 or not self.lp.refine_pairs:
            return
        li, lj = self.levels[q.i], self.levels[q.j]
        assert li is not None and lj is not None
        hashes = {0: li.hash("subject", p.joint_dist_mm), 1: lj.hash("subject", p.joint_dist_mm)}
        poses = refine_joint([self.subjects[q.i], self.subjects[q.j]], [self.normals[q.i], self.normals[q.j]],
                             [np.eye(4), q.T], [(0, 1)], p, None, hashes)
        q.T = np.linalg.inv(poses[0]) @ poses[1]

    def _register(self, k: int) -> tuple[str, list[dict[str, Any]]]:
        placed = [i for i in range(k) if self.poses[i] is not None]
        tried: list[PairResult] = []
        anchor, prior_note = self._prior_anchor(k, placed)
        if anchor is not None:
            tried.append(anchor)
        for i in reversed(placed if anchor is None else []):  # the most recent first, then older ones
            q = self._pair(i, k)
            tried.append(q)
            if self._plausible(q):
                anchor = q
                break
            if len(tried) > self.lp.loop_pairs:
                break
        if anchor is None:
            self.pairs.extend(tried)
            notes = "; ".join(f"onto {self.views[q.i].name}: {q.note or 'not accepted'}" for q in tried)
            return f"does not register ({notes})", [self._pair_dict(q) for q in tried]
        T_chain = self.poses[anchor.i] @ anchor.T
        axis = T_chain[:3, 2]
        cands = []
        for i in placed:
            if i == anchor.i or any(q.i == i for q in tried):
                continue
            Ti = self.poses[i]
            ang = math.degrees(math.acos(float(np.clip(Ti[:3, 2] @ axis, -1, 1))))
            if ang <= self.lp.loop_angle_deg:
                cands.append((ang, i))
        good = [anchor]
        sub = self.subjects[k][:: max(1, len(self.subjects[k]) // 5000)]
        for _ang, i in sorted(cands)[: self.lp.loop_pairs]:
            q = self._loop_pair(i, k, np.linalg.inv(self.poses[i]) @ T_chain)
            tried.append(q)
            if not q.accepted:
                continue
            pred = np.linalg.inv(self.poses[i]) @ T_chain
            d = _rms_between(sub, pred, q.T)
            if d > self.lp.consistency_mm:
                q.accepted = False
                q.note = f"inconsistent with the chain ({d:.1f} mm RMS from it)"
                continue
            good.append(q)
        self.pairs.extend(q for q in tried)
        self._solve()
        note = "" if not prior_note else f"registered globally (the pose priors failed: {prior_note})"
        return note, [self._pair_dict(q) for q in tried]

    def _pair_dict(self, q: PairResult) -> dict[str, Any]:
        return {"views": [self.views[q.i].name, self.views[q.j].name], "fitness": round(q.fitness, 4),
                "residual_mm": None if not math.isfinite(q.rmse_mm) else round(q.rmse_mm, 4),
                "accepted": q.accepted, "note": q.note,
                "start": q.extra.get("prior") or q.extra.get("coarse")}

    def _solve(self) -> None:
        """Pose graph over every accepted pair so far (view 0 fixed)."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        good = [q for q in self.pairs if q.accepted]
        # initial poses along the pairs in the order they were accepted (each places a new view)
        init: list[np.ndarray | None] = [None] * len(self.views)
        init[0] = np.eye(4)
        for q in good:
            if init[q.i] is not None and init[q.j] is None:
                init[q.j] = init[q.i] @ q.T
        nodes = [k for k in range(len(init)) if init[k] is not None]
        slot = {k: s for s, k in enumerate(nodes)}
        pg = reg.PoseGraph()
        for k in nodes:
            pg.nodes.append(reg.PoseGraphNode(init[k]))
        for q in good:
            if q.i in slot and q.j in slot:
                pg.edges.append(reg.PoseGraphEdge(slot[q.j], slot[q.i], q.T, q.information, uncertain=False))
        if len(pg.edges) >= 2:
            opt = reg.GlobalOptimizationOption(max_correspondence_distance=self.p.register.fine_dist_mm,
                                               edge_prune_threshold=0.25, reference_node=0)
            with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
                reg.global_optimization(pg, reg.GlobalOptimizationLevenbergMarquardt(),
                                        reg.GlobalOptimizationConvergenceCriteria(), opt)
        ref = np.linalg.inv(np.asarray(pg.nodes[0].pose))
        for k in nodes:
            self.poses[k] = ref @ np.asarray(pg.nodes[slot[k]].pose)

    def refine(self) -> None:
        """All registered poses refined at once over every accepted pair (view 0 fixed):
        :func:`scanner.fusion.register.refine_joint`, as ``scanner fuse`` does offline after its
        pose graph; each view's per-point trust ``confidence x cos^2`` weights its residuals."""
        p = self.p.register
        edges = [(q.i, q.j) for q in self.pairs
                 if q.accepted and self.poses[q.i] is not None and self.poses[q.j] is not None]
        if not edges or p.joint_iterations <= 0:
            return
        trust = []
        for k, v in enumerate(self.views):
            s = self.subjects[k]
            ray = -s / np.maximum(np.linalg.norm(s, axis=1, keepdims=True), 1e-9)
            cos = np.clip(np.einsum("ij,ij->i", self.normals[k], ray), 0, 1)
            trust.append(v.weight()[v.subject] * cos**2)
        hashes = {}
        for k in {e for ij in edges for e in ij}:
            lv = self.levels[k]
            if lv is not None:
                hashes[k] = lv.hash("subject", p.joint_dist_mm)
        self.poses = refine_joint(self.subjects, self.normals, self.poses, edges, p, trust, hashes)

    # -- the mesh -----------------------------------------------------------------------------
    def finish(self) -> Any:
        """Fuse and mesh the registered views; a :class:`scanner.fusion.FusionResult`."""
        from scanner.fusion import FusionError, FusionResult

        if self.registered == 0:
            raise FusionError("no view was registered: nothing to fuse")
        t0 = time.perf_counter()
        self.refine()
        tr = time.perf_counter()
        used = [(self.subjects[k], self.normals[k], v.weight()[v.subject], self.poses[k])
                for k, v in enumerate(self.views) if self.poses[k] is not None]
        raw: list = [None if v.count is None else v.count[v.subject] for k, v in enumerate(self.views)
                     if self.poses[k] is not None]
        fp, fn, fw, seen = fuse_points(used, self.p.fuse_voxel_mm, raw)
        t1 = time.perf_counter()
        if self.p.keep_closed:
            mesh, facts = mesh_from_points(fp, fn, self.p.poisson_cell_mm, self.p.trim_mm, True)
        else:
            mesh, facts = mesh_from_sdf(fp, fn, fw, self.p.mesh_voxel_mm, self.p.mesh_radius_mm,
                                        self.p.mesh_min_weight, self.p.mesh_min_support,
                                        self.p.mesh_min_mean_weight, raw[0])
        t2 = time.perf_counter()
        if len(mesh.triangles) == 0:
            raise FusionError("the fused surface is empty")
        facts["area_mm2"] = round(float(mesh.get_surface_area()), 1)
        facts["fused_points"] = len(fp)
        facts["fused_points_seen_twice"] = int((seen >= 2).sum())
        cov, miss = self.coverage()
        facts["yaw_coverage"] = round(cov, 4)
        facts["missing_yaw_sectors"] = miss
        views = []
        for k, v in enumerate(self.views):
            acc = [q for q in self.pairs if q.accepted and k in (q.i, q.j)]
            rep = next((r for r in self.reports if r.index == k), None)
            views.append({
                "input": v.name, "registered": self.poses[k] is not None,
                "fitness": round(max((q.fitness for q in acc), default=0.0), 4),
                "residual_mm": round(min(q.rmse_mm for q in acc), 4) if acc else None,
                "pose": None if self.poses[k] is None else np.round(self.poses[k], 6).tolist(),
                "segmentation": v.info.get("segmentation"), "note": rep.note if rep else ""})
        pairs = [self._pair_dict(q) for q in self.pairs]
        work = [r.work_ms for r in self.reports if r.work_ms > 0]
        timings = {"views_work_total": float(sum(work)), "joint_refine": (tr - t0) * 1e3,
                   "fuse": (t1 - tr) * 1e3, "mesh": (t2 - t1) * 1e3}
        return FusionResult(mesh, views, pairs, fp, timings, facts)


def _rms_between(points: np.ndarray, A: np.ndarray, B: np.ndarray) -> float:
    d = points @ (A[:3, :3] - B[:3, :3]).T + (A[:3, 3] - B[:3, 3])
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


_REPORTED_EVENTS = ("scan_failed", "fault", "recovered", "lease_expired", "end_of_stream")


def fuse_stream(messages: Iterable[Any], fusion: LiveFusion, *, views: int | None = None,
                until_coverage: float | None = None,
                progress: Callable[[str, dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Feed the clouds of a stream subscription (:class:`scanner.stream.CloudMessage`; event
    dicts are reported) into ``fusion`` until ``views`` have registered or the yaw coverage
    reaches ``until_coverage`` (or the stream ends).  ``progress(text, record)`` is called for
    every view, lost cloud and daemon event.  Returns ``{"lost_scans": [...], "events": [...]}``."""
    from scanner.stream import CloudMessage

    lost: list[int] = []
    events: list[dict[str, Any]] = []
    last: tuple[Any, int] | None = None
    say = progress or (lambda text, rec: None)
    for m in messages:
        if not isinstance(m, CloudMessage):
            if isinstance(m, dict) and m.get("type") in _REPORTED_EVENTS:
                events.append(m)
                say(f"daemon event {m.get('type')}: {m.get('message', '')}".rstrip(": "), {"event": m})
                if m.get("type") == "end_of_stream":
                    break
            continue
        sid, sess = m.scan_id, m.header.get("session")
        if last is not None and last[0] == sess and sid > last[1] + 1:
            gap = list(range(last[1] + 1, sid))
            lost.extend(gap)
            say(f"lost scan(s) {gap[0]}" + (f"..{gap[-1]}" if len(gap) > 1 else "")
                + " (not received: a slow consumer or a failed scan); skipped", {"lost_scans": gap})
        last = (sess, sid)
        r = fusion.add_cloud(f"scan {sid}", m.cloud)
        say(r.line(), r.as_dict())
        if views is not None and fusion.registered >= views:
            break
        if until_coverage is not None and r.coverage >= until_coverage:
            break
    return {"lost_scans": lost, "events": events}
