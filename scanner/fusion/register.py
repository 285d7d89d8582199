"""Registration of the subject clouds: coarse without a prior, fine ICP, one pose graph.

For every pair of views (i, j):

* coarse: FPFH features on a ``coarse_voxel_mm`` grid, RANSAC on feature matches (mutual
  filter, edge-length and distance checkers) *and* Fast Global Registration, each refined by
  point-to-plane ICP at ``coarse_voxel_mm`` / 2 - two independent solutions.  If both reach a
  good overlap but disagree (> ``ambiguity_mm`` RMS over the cloud), the pair is *ambiguous*
  and not used;
* fine: point-to-plane ICP (Tukey kernel) at ``fine_voxel_mm`` then on the full-resolution
  subject with a correspondence distance of ``fine_dist_mm``;
* the pair is accepted when its fitness (share of the source's points with a partner within
  ``fine_dist_mm``) is at least ``min_fitness``.

A pose graph (views = nodes, view 0 fixed, accepted pairs = edges with their ICP information
matrices) is optimised with open3d's Levenberg-Marquardt ``global_optimization`` so every
overlap constrains the solution (no drifting chain).  Views not connected to view 0 through
accepted pairs are left out and reported.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["PairResult", "RegisterParams", "ViewLevels", "checked_pair", "composed_pair", "prior_pair",
           "refine_joint", "register_views", "self_residual"]

log = logging.getLogger("scanner.fusion.register")


@dataclass(frozen=True)
class RegisterParams:
    """Registration parameters (mm).  Defaults suit faces/heads at 250-600 mm."""

    coarse_voxel_mm: float = 5.0
    mid_voxel_mm: float = 1.5
    mid_iterations: int = 15
    #: the mid ICP stops once an update is below this (mm) and this / 1000 mm (rad): it moves no
    #: point within 1 m of the camera by more than about twice this
    mid_stop_mm: float = 0.001
    fine_dist_mm: float = 0.5
    fine_source_points: int = 12000
    fine_target_points: int = 60000
    fine_iterations: int = 0
    min_coarse_fitness: float = 0.15
    min_fitness: float = 0.3
    ambiguity_mm: float = 2.0
    ransac_iterations: int = 1000
    ransac_confidence: float = 0.999
    #: FGR's iterations (open3d's default 64): on unit-scaled clouds its kernel width stays at
    #: 1 (it only shrinks while above the 1.5-voxel correspondence distance), so the reweighted
    #: least squares converges early; 32 gave the 64 iterations' transformation on every pair of
    #: both bench sessions, in half the time
    fgr_iterations: int = 32
    consistency_mm: float = 0.5
    residual_ratio: float = 3.0
    joint_iterations: int = 6
    joint_points: int = 8000
    joint_dist_mm: float = 0.4
    joint_tol_mm: float = 0.001
    seed: int = 1


@dataclass
class PairResult:
    """One pair: ``T`` maps view ``j``'s points into view ``i``'s frame; ``fitness``: the smaller
    of the shares of j's and i's points (``fine_voxel_mm`` grid) with a partner within 1.5
    voxels; ``rmse_mm``: RMS point-to-plane residual of the full-resolution overlap."""

    i: int
    j: int
    T: np.ndarray
    fitness: float
    rmse_mm: float
    information: np.ndarray
    accepted: bool
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def _cloud(points: np.ndarray, normals: np.ndarray) -> Any:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.normals = o3d.utility.Vector3dVector(normals)
    return pc


class _Levels:
    """The subject of one view at the registration resolutions; normals (computed once per view,
    towards its camera) are carried down (voxel averages)."""

    def __init__(self, points: np.ndarray, normals: np.ndarray, p: RegisterParams,
                 rng: np.random.Generator) -> None:
        full = _cloud(points, normals)
        self.coarse = full.voxel_down_sample(p.coarse_voxel_mm)
        self.coarse.normalize_normals()
        self._fpfh: Any = None
        self._fpfh_radius = 5 * p.coarse_voxel_mm
        self.fine = full.voxel_down_sample(p.mid_voxel_mm)
        self.fine.normalize_normals()

        picked: list[np.ndarray] = []

        def sub(n: int) -> Any:
            idx = np.arange(len(points))
            if len(idx) > n:
                idx = np.sort(rng.choice(len(points), n, replace=False))
            picked.append(idx)
            return _cloud(points[idx], normals[idx])

        self.src = sub(p.fine_source_points)
        self.full = sub(p.fine_target_points)
        #: the subject rows of the ``src`` and ``full`` samples (sorted)
        self.sample_rows = (picked[0], picked[1])
        self._xyz: dict[str, np.ndarray] = {"subject": points}
        self._hashes: dict[tuple[str, float], Any] = {}

    @property
    def fpfh(self) -> Any:
        """The coarse level's FPFH features, computed when a global registration first needs them
        (live fusion registers most views from a pose prior, without features)."""
        if self._fpfh is None:
            import open3d as o3d

            from scanner.fusion.kernels import fpfh

            # the features open3d's compute_fpfh_feature (hybrid search, radius 5 voxels, 100
            # neighbours) gives, from a numba pass on one thread (open3d's took 10x the CPU)
            self._fpfh = o3d.pipelines.registration.Feature()
            self._fpfh.data = fpfh(np.asarray(self.coarse.points), np.asarray(self.coarse.normals),
                                   self._fpfh_radius, 100)
        return self._fpfh

    def xyz(self, level: str) -> np.ndarray:
        """The points (N, 3) of a level (``coarse``, ``fine``, ``src``, ``full``, or ``subject``:
        all of them), numpy, cached."""
        if level not in self._xyz:
            self._xyz[level] = np.asarray(getattr(self, level).points)
        return self._xyz[level]

    def normals(self, level: str) -> np.ndarray:
        """The unit normals (N, 3) of a level (not ``subject``), numpy, cached."""
        key = level + ":normals"
        if key not in self._xyz:
            self._xyz[key] = np.asarray(getattr(self, level).normals)
        return self._xyz[key]

    def hash(self, level: str, tol: float) -> Any:
        """A :class:`scanner.fusion.kernels.PointHash` of a level's points on ``tol`` cells, built
        once per view and distance (every pair of the view reuses it)."""
        from scanner.fusion.kernels import PointHash

        key = (level, float(tol))
        if key not in self._hashes:
            self._hashes[key] = PointHash(self.xyz(level), tol)
        return self._hashes[key]


def _icp(b: _Levels, a: _Levels, level: str, T: np.ndarray, dist: float, iters: int = 30,
         target: str | None = None, tol: tuple[float, float] = (1e-7, 1e-6)) -> np.ndarray:
    """Point-to-plane ICP (Tukey kernel at ``dist``) of b's ``level`` points onto a's ``target``
    level (default the same) from ``T`` (b's frame -> a's); correspondences are the nearest target
    point within ``dist`` from a's cached :class:`~scanner.fusion.kernels.PointHash` (open3d's
    ICP rebuilt the target's k-d tree at every call).  Gauss-Newton on the linearised rotation and
    translation, up to ``iters`` iterations; stops when the update is below ``tol`` (rad, mm).
    Returns the 4x4 pose."""
    from scanner.fusion.kernels import point_to_plane_system

    target = target or level
    src = b.xyz(level)
    h = a.hash(target, dist)
    n_all = a.normals(target)
    T = np.array(T, np.float64)
    for _ in range(iters):
        H, g, found = point_to_plane_system(h, n_all, src, T)  # one numba pass: no temporaries
        if found < 6:
            break
        try:
            dx = -np.linalg.solve(H + 1e-12 * np.trace(H) * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        T = _exp_se3(dx, np.zeros(3)) @ T
        if np.abs(dx[:3]).max() < tol[0] and np.abs(dx[3:]).max() < tol[1]:
            break
    return T


def _moved(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def _overlap(b: _Levels, a: _Levels, level: str, T: np.ndarray, dist: float) -> float:
    """The smaller of both clouds' shares of points (of ``level``) with a partner within
    ``dist`` under T (b's points moved by T into a's frame)."""
    from scanner.fusion.kernels import count_near

    pb, pa = b.xyz(level), a.xyz(level)
    # counts only (a query stops at its first partner): the same shares as the nearest-point
    # queries gave
    f1 = count_near(a.hash(level, dist), _moved(pb, T)) / max(1, len(pb))
    f2 = count_near(b.hash(level, dist), _moved(pa, np.linalg.inv(T))) / max(1, len(pa))
    return min(f1, f2)


def _rms_between(points: np.ndarray, A: np.ndarray, B: np.ndarray) -> float:
    d = points @ (A[:3, :3] - B[:3, :3]).T + (A[:3, 3] - B[:3, 3])
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


#: one view's registration levels (voxel grids, FPFH, samples, cached hashes): built once per view
ViewLevels = _Levels


def register_pair(a: _Levels, b: _Levels, i: int, j: int, p: RegisterParams) -> PairResult:
    """Register view j (source) onto view i (target) without a prior (module docstring)."""
    return _fine_pair(a, b, i, j, p, _coarse_pair(a, b, i, j, p))


def _coarse_pair(a: _Levels, b: _Levels, i: int, j: int, p: RegisterParams) -> tuple:
    """RANSAC and FGR, each refined by a coarse ICP: (best name, T, overlap, other name, T, overlap,
    RMS disagreement of the two solutions over j's coarse points, mm)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    v = p.coarse_voxel_mm
    o3d.utility.random.seed(p.seed + 7919 * i + j)
    # the mutual nearest feature matches, searched once for both global registrations (each of
    # open3d's feature-matching variants searched them itself): what RANSAC's mutual filter keeps
    # (with its fallback to all matches when fewer than 10 % are mutual) and, in the larger
    # cloud's index order, the cross-checked matches FGR starts from - the same results
    corres = np.asarray(reg.correspondences_from_features(b.fpfh, a.fpfh, True, 0.1))
    ransac = reg.registration_ransac_based_on_correspondence(
        b.coarse, a.coarse, o3d.utility.Vector2iVector(corres), 1.5 * v,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
        reg.RANSACConvergenceCriteria(p.ransac_iterations, p.ransac_confidence))
    opt = reg.FastGlobalRegistrationOption(maximum_correspondence_distance=1.5 * v,
                                           iteration_number=p.fgr_iterations)
    if len(corres) == len(b.coarse.points):  # RANSAC's fallback (or all mutual): FGR matches itself
        fgr = reg.registration_fgr_based_on_feature_matching(b.coarse, a.coarse, b.fpfh, a.fpfh, opt)
    else:
        if len(b.coarse.points) < len(a.coarse.points):
            corres = corres[np.argsort(corres[:, 1], kind="stable")]
        fgr = reg.registration_fgr_based_on_correspondence(
            b.coarse, a.coarse, o3d.utility.Vector2iVector(np.ascontiguousarray(corres, np.int32)), opt)
    cands = []
    for name, r in (("ransac", ransac), ("fgr", fgr)):
        Ti = _icp(b, a, "coarse", r.transformation, v, 20)
        cands.append((name, Ti, _overlap(b, a, "coarse", Ti, 0.5 * v)))
    cands.sort(key=lambda c: -c[2])
    (best_name, T0, f0), (other_name, T1, f1) = cands
    pts = b.xyz("coarse")
    return best_name, T0, f0, other_name, T1, f1, _rms_between(pts, T0, T1)


def _confirmed(coarse: tuple, p: RegisterParams) -> bool:
    """Both independent coarse solutions agree and overlap enough: a likely neighbour."""
    return coarse[2] >= p.min_coarse_fitness and coarse[6] <= p.ambiguity_mm


def _fine_pair(a: _Levels, b: _Levels, i: int, j: int, p: RegisterParams, coarse: tuple) -> PairResult:
    best_name, T0, f0, other_name, _t1, f1, disagree = coarse
    extra: dict[str, Any] = {"coarse": best_name, "coarse_fitness": round(f0, 4),
                             "coarse_disagreement_mm": round(disagree, 3)}
    if f0 < p.min_coarse_fitness:  # hopeless pair: no fine stage
        return PairResult(i, j, np.asarray(T0), f0, float("nan"), np.eye(6), False,
                          f"coarse overlap {f0:.3f} below {p.min_coarse_fitness}", extra)
    return _mid_stage(a, b, i, j, p, T0, extra, (f1 > 0.8 * f0, disagree, best_name, other_name, f0, f1))


def composed_pair(a: _Levels, b: _Levels, i: int, j: int, p: RegisterParams, T0: np.ndarray) -> PairResult:
    """The pair's fine stage (overlap pre-check, mid ICP, overlap test) from ``T0``, the relative
    pose composed along other, globally registered pairs, instead of a global registration."""
    return _mid_stage(a, b, i, j, p, np.asarray(T0), {"coarse": "composed"}, None)


def prior_pair(a: _Levels, b: _Levels, i: int, j: int, p: RegisterParams, T0: np.ndarray) -> PairResult:
    """View j onto view i from a pose prior ``T0`` (j's frame -> i's; live fusion: the pose the
    previous views predict) instead of a global registration: point-to-plane ICP on the coarse
    level with correspondences within 4, 2 and 1 ``coarse_voxel_mm`` (a prior some millimetres and
    degrees off converges; FPFH, RANSAC and FGR are not needed), then the fine stage of
    :func:`composed_pair` (overlap pre-check, mid ICP, overlap test).  A prior that is too far off
    fails that test like a pair that does not overlap: the caller then registers globally."""
    v = p.coarse_voxel_mm
    T = np.asarray(T0, np.float64)
    for dist, iters in ((4.0 * v, 10), (2.0 * v, 10), (v, 20)):
        T = _icp(b, a, "coarse", T, dist, iters, tol=_PRIOR_TOL)
    q = _mid_stage(a, b, i, j, p, T, {"coarse": "prior"}, None, _PRIOR_TOL)
    q.note = q.note.replace("composed solution", "solution from the prior")
    return q


#: the ICPs of :func:`prior_pair` stop once an update is below 2e-5 rad and 2 um (2 um at 100 mm):
#: the joint refinement does the fine alignment
_PRIOR_TOL = (2e-5, 2e-3)


def checked_pair(a: _Levels, b: _Levels, i: int, j: int, p: RegisterParams, T: np.ndarray) -> PairResult:
    """View j onto view i at ``T`` as it is (live fusion's loop closures: the pose the registered
    chain gives), checked like the end of the fine stage: accepted when the overlap at
    ``mid_voxel_mm`` is at least ``min_fitness``; its residual and information matrix as there.
    No ICP: the joint refinement over every pair aligns it."""
    T = np.asarray(T, np.float64)
    fit = _overlap(b, a, "fine", T, p.mid_voxel_mm)
    extra: dict[str, Any] = {"coarse": "chain"}
    if fit < p.min_fitness:
        return PairResult(i, j, T, fit, float("nan"), np.eye(6), False,
                          f"overlap {fit:.3f} at the chain's pose below min_fitness {p.min_fitness}", extra)
    point_rms, p2p, info = _fine_stats(b, a, T, p.fine_dist_mm)
    extra["point_rms_mm"] = round(point_rms, 4)
    return PairResult(i, j, T, fit, p2p, info, True, "", extra)


def _mid_stage(a: _Levels, b: _Levels, i: int, j: int, p: RegisterParams, T0: np.ndarray,
               extra: dict[str, Any], amb: tuple | None, tol: tuple[float, float] | None = None
               ) -> PairResult:
    """Pre-check, mid ICP and acceptance from the start pose ``T0``; ``amb``: (second coarse
    solution overlaps nearly as well, their disagreement mm, names, overlaps) or None."""
    # cheap pre-check on the mid level at the start pose: a pair that barely overlaps (views far
    # apart) is rejected before its ICP, which is slow exactly on such pairs
    pre = _overlap(b, a, "fine", T0, 2.0 * p.mid_voxel_mm)
    extra["precheck_overlap"] = round(pre, 4)
    if pre < 0.5 * p.min_fitness:
        return PairResult(i, j, np.asarray(T0), pre, float("nan"), np.eye(6), False,
                          f"overlap {pre:.3f} at the {'composed' if amb is None else 'coarse'} solution "
                          f"below {0.5 * p.min_fitness:.3f}", extra)
    # to about 1 um (p.mid_stop_mm): the joint refinement does the fine alignment from here; a tighter
    # stop only added iterations, and on some pairs a cycle of correspondences at the Tukey
    # kernel's edge (0.3 um steps) ran all of them
    Tm = _icp(b, a, "fine", T0, 2.0 * p.mid_voxel_mm, p.mid_iterations,
              tol=tol or (p.mid_stop_mm / 1000.0, p.mid_stop_mm))
    fit = _overlap(b, a, "fine", Tm, p.mid_voxel_mm)
    ambiguous = amb is not None and amb[0] and fit >= p.min_fitness and amb[1] > p.ambiguity_mm
    if fit < p.min_fitness and not ambiguous:
        return PairResult(i, j, Tm, fit, float("nan"), np.eye(6), False,
                          f"overlap {fit:.3f} below min_fitness {p.min_fitness}", extra)
    if p.fine_iterations > 0:
        T = _icp(b, a, "src", Tm, p.fine_dist_mm, p.fine_iterations, target="full")
    else:  # the joint refinement does the fine alignment
        T = Tm
    point_rms, p2p, info = _fine_stats(b, a, T, p.fine_dist_mm)
    note = ""
    if ambiguous:
        assert amb is not None
        _a, disagree, best_name, other_name, f0, f1 = amb
        note = (f"ambiguous: {best_name} and {other_name} solutions both overlap "
                f"({f0:.2f}, {f1:.2f}) but differ by {disagree:.1f} mm")
    extra["point_rms_mm"] = round(point_rms, 4)
    return PairResult(i, j, T, fit, p2p, info, not ambiguous, note, extra)


def self_residual(a: _Levels, p: RegisterParams) -> float:
    """The residual a perfect registration of a view onto a copy of its own surface would leave:
    the RMS point-to-plane distance of its sampled source points to their nearest point of its
    sampled target that is not in the source sample, within 2 ``fine_dist_mm`` (the target
    sample may hold every point, as far apart as the pixels), as :func:`_fine_stats` counts a
    pair's.  Two noisy samples of one
    surface, like a true pair's: a scale for a pair's residual when no other pair is there to
    compare (live fusion's first pair)."""
    from scanner.fusion.kernels import PointHash

    s_rows, f_rows = a.sample_rows
    other = ~np.isin(f_rows, s_rows, assume_unique=True)  # the target's points not in the source
    full, nrm = a.xyz("full")[other], a.normals("full")[other]
    _d, j = PointHash(full, 2.0 * p.fine_dist_mm).query(a.xyz("src"))  # as sparse as the pixels
    ok = j >= 0
    if int(np.count_nonzero(ok)) < 100:
        return float("nan")
    r = np.einsum("ij,ij->i", a.xyz("src")[ok] - full[j[ok]], nrm[j[ok]])
    return float(np.sqrt(np.mean(r * r)))


def _fine_stats(b: _Levels, a: _Levels, T: np.ndarray, dist: float) -> tuple[float, float, np.ndarray]:
    """At T, from b's sampled source points and their nearest point of a's sampled target within
    ``dist`` (one search, a's hash reused by every pair): the RMS point distance (mm), the RMS
    point-to-plane distance (mm) and the 6 x 6 information matrix of the pair (open3d's
    ``get_information_matrix_from_point_clouds``: rows of the target points' Jacobian)."""
    s = _moved(b.xyz("src"), T)
    d, idx = a.hash("full", dist).query(s)
    ok = idx >= 0
    if not np.any(ok):
        return float("nan"), float("nan"), np.eye(6)
    q = a.xyz("full")[idx[ok]]
    nrm = a.normals("full")[idx[ok]]
    r = np.einsum("ij,ij->i", s[ok] - q, nrm)
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    zero, one = np.zeros(len(q)), np.ones(len(q))
    G = np.concatenate([np.stack([zero, z, -y, one, zero, zero], 1),
                        np.stack([-z, zero, x, zero, one, zero], 1),
                        np.stack([y, -x, zero, zero, zero, one], 1)])
    return float(np.sqrt(np.mean(d[ok] ** 2))), float(np.sqrt(np.mean(r * r))), G.T @ G


def register_views(subjects: list[np.ndarray], normals: list[np.ndarray], p: RegisterParams | None = None,
                   weights: list[np.ndarray] | None = None, levels: list[ViewLevels] | None = None
                   ) -> tuple[list[np.ndarray | None], list[PairResult], dict[str, Any]]:
    """Poses (4x4, view k -> view 0 frame; None = left out), every pair's result and timings.

    ``normals``: unit normals of each subject, towards its camera; ``weights``: per point (N,)
    its trust in [0, 1] for the joint refinement (default 1); ``levels``: each view's
    :class:`ViewLevels` when the caller keeps them (live fusion: built once per view, not per
    pair)."""
    import time

    p = p or RegisterParams()
    t0 = time.perf_counter()
    c0 = time.process_time()
    rng = np.random.default_rng(p.seed)
    if levels is None:
        levels = [_Levels(s, n, p, rng) for s, n in zip(subjects, normals)]
    t1 = time.perf_counter()
    c1 = time.process_time()
    n = len(subjects)
    ij = [(i, j) for i in range(n) for j in range(i + 1, n)]
    coarse: dict[tuple[int, int], tuple] = {}
    done: dict[tuple[int, int], PairResult] = {}
    # 1. neighbours in input order (a session's capture order: the likely overlaps) get the global
    #    registration; 2. if their agreeing, accepted pairs connect every view (and survive the
    #    false-match residual test), every other pair starts from the pose composed along them and
    #    is verified by the mid ICP and the overlap test: no global registration for the pairs
    #    far apart, whose RANSAC runs all its iterations only to find a wrong match
    seq = [(k - 1, k) for k in range(1, n)]
    for i, j in seq:  # one after the other: RANSAC draws from open3d's global, seeded generator
        coarse[i, j] = _coarse_pair(levels[i], levels[j], i, j, p)
    done.update(_each([(i, j) for i, j in seq if _confirmed(coarse[i, j], p)],
                      lambda ij_: _fine_pair(levels[ij_[0]], levels[ij_[1]], ij_[0], ij_[1], p, coarse[ij_])))
    chained = False
    if _connected(n, _plausible([q for q in done.values() if q.accepted], p)):
        tree = _spanning(n, _plausible([q for q in done.values() if q.accepted], p))
        comp = _each([(i, j) for i, j in ij if (i, j) not in done],
                     lambda ij_: composed_pair(levels[ij_[0]], levels[ij_[1]], ij_[0], ij_[1], p,
                                               np.linalg.inv(tree[ij_[0]]) @ tree[ij_[1]]))
        both = [*done.values(), *comp.values()]
        if _connected(n, _plausible([q for q in both if q.accepted], p)):
            done.update(comp)
            chained = True
    if not chained:
        # pairs only between likely neighbours: every pair gets the cheap coarse stage; the mid
        # ICP and the overlap / residual checks run first on the pairs whose two independent
        # coarse solutions (RANSAC, FGR) agree, and on the others only if the confirmed pairs
        # leave a view unconnected to view 0 (far-apart views of a symmetric face find two
        # different wrong matches, which the fine stage would only reject, slowly)
        done = {k: q for k, q in done.items() if k in coarse}
        coarse.update({(i, j): _coarse_pair(levels[i], levels[j], i, j, p) for i, j in ij
                       if (i, j) not in coarse})
        done.update({(i, j): _fine_pair(levels[i], levels[j], i, j, p, coarse[i, j]) for i, j in ij
                     if (i, j) not in done and _confirmed(coarse[i, j], p)})
        if not _connected(n, [q for q in done.values() if q.accepted]):
            done.update({(i, j): _fine_pair(levels[i], levels[j], i, j, p, coarse[i, j]) for i, j in ij
                         if (i, j) not in done})
    pairs = []
    for i, j in ij:
        if (i, j) in done:
            pairs.append(done[i, j])
            continue
        c = coarse[i, j]
        pairs.append(PairResult(i, j, np.asarray(c[1]), c[2], float("nan"), np.eye(6), False,
                                f"not used: its coarse solutions disagree by {c[6]:.1f} mm and the views "
                                f"are connected through pairs whose solutions agree",
                                {"coarse": c[0], "coarse_fitness": round(c[2], 4),
                                 "coarse_disagreement_mm": round(c[6], 3)}))
    t2 = time.perf_counter()
    c2 = time.process_time()
    good = _plausible([q for q in pairs if q.accepted], p, mark=True)
    poses = _optimise(good, subjects, p)
    t3 = time.perf_counter()
    c3 = time.process_time()
    edges = [(q.i, q.j) for q in good if q.accepted and poses[q.i] is not None and poses[q.j] is not None]
    hashes = ({k: levels[k].hash("subject", p.joint_dist_mm) for k in {v for e in edges for v in e}}
              if edges and p.joint_iterations > 0 else None)
    poses = refine_joint(subjects, normals, poses, edges, p, weights, hashes)
    t4 = time.perf_counter()
    c4 = time.process_time()
    timings = {"register_prepare": (t1 - t0) * 1e3, "register_pairs": (t2 - t1) * 1e3,
               "pose_graph": (t3 - t2) * 1e3, "joint_refine": (t4 - t3) * 1e3,
               "cpu": {"register_prepare": c1 - c0, "register_pairs": c2 - c1, "pose_graph": c3 - c2,
                       "joint_refine": c4 - c3}}
    return poses, pairs, timings


def _each(pairs: list[tuple[int, int]], fn: Any) -> dict[tuple[int, int], PairResult]:
    """``{pair: fn(pair)}`` for independent fine stages, on two threads: their ICPs' and overlaps'
    numba passes release the GIL (open3d's calls do not, so the global registrations are not
    threaded); a level's lazily built hash is deterministic, so two threads building the same
    one at once only repeat work, and no stage draws random numbers."""
    if len(pairs) < 2:
        return {k: fn(k) for k in pairs}
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(min(2, os.cpu_count() or 1)) as pool:
        return dict(zip(pairs, pool.map(fn, pairs)))


def _plausible(good: list[PairResult], p: RegisterParams, mark: bool = False) -> list[PairResult]:
    """The accepted pairs less the false matches: with 3 or more pairs, a pair whose residual is
    more than ``residual_ratio`` x the median of the pairs (a mirror-symmetric face slid onto its
    other side overlaps but leaves residuals far above the noise of the true overlaps).
    ``mark``: set those pairs' ``accepted`` to False and say why."""
    if len(good) < 3:
        return list(good)
    med = float(np.median([q.rmse_mm for q in good]))
    out = []
    for q in good:
        if q.rmse_mm > p.residual_ratio * med:
            if mark:
                q.accepted = False
                q.note = (f"residual {q.rmse_mm:.3f} mm is {q.rmse_mm / med:.1f} x the median of the "
                          f"pairs ({med:.3f} mm): a false match")
                log.warning("pair %d-%d rejected: %s", q.i, q.j, q.note)
            continue
        out.append(q)
    return out


def _connected(n: int, good: list[PairResult]) -> bool:
    """Every view reachable from view 0 through ``good`` pairs."""
    return all(T is not None for T in _spanning(n, good))


def _spanning(n: int, good: list[PairResult]) -> list[np.ndarray | None]:
    """Poses along the maximum-overlap spanning tree from view 0 (Prim: each step adds the view
    reached by the best-overlap pair from the views placed so far)."""
    init: list[np.ndarray | None] = [None] * n
    init[0] = np.eye(4)
    while True:
        cross = [q for q in good if (init[q.i] is None) != (init[q.j] is None)]
        if not cross:
            return init
        q = max(cross, key=lambda q: q.fitness)
        if init[q.j] is None:
            init[q.j] = init[q.i] @ q.T
        else:
            init[q.i] = init[q.j] @ np.linalg.inv(q.T)


def _optimise(good: list[PairResult], subjects: list[np.ndarray],
              p: RegisterParams) -> list[np.ndarray | None]:
    """Pose graph over the accepted pairs; a pair that disagrees with the optimised solution by
    more than ``consistency_mm`` (RMS over its source cloud) is rejected and the graph re-solved."""
    n = len(subjects)
    # loop closures first checked against the best-fitness spanning tree: a wrong match that
    # slipped through the overlap test must not pull the whole graph
    tree = _spanning(n, good)
    for q in list(good):
        if tree[q.i] is None or tree[q.j] is None:
            continue
        rel = np.linalg.inv(tree[q.i]) @ tree[q.j]
        d = _rms_between(subjects[q.j][:: max(1, len(subjects[q.j]) // 5000)], rel, q.T)
        if d > 10 * p.consistency_mm:
            q.accepted = False
            q.note = f"inconsistent with the other views ({d:.1f} mm from the chain of better overlaps)"
            log.warning("pair %d-%d rejected: %s", q.i, q.j, q.note)
            good.remove(q)
    while True:
        poses = _graph(_spanning(n, good), good, p)
        worst, wq = 0.0, None
        for q in good:
            if poses[q.i] is None or poses[q.j] is None:
                continue
            rel = np.linalg.inv(poses[q.i]) @ poses[q.j]
            sub = subjects[q.j][:: max(1, len(subjects[q.j]) // 5000)]
            d = _rms_between(sub, rel, q.T)
            q.extra["graph_disagreement_mm"] = round(d, 4)
            if d > worst:
                worst, wq = d, q
        if wq is None or worst <= p.consistency_mm:
            return poses
        wq.accepted = False
        wq.note = f"inconsistent with the other views ({worst:.2f} mm from the pose graph's solution)"
        log.warning("pair %d-%d rejected: %s", wq.i, wq.j, wq.note)
        good = [q for q in good if q is not wq]


def _graph(init: list[np.ndarray | None], good: list[PairResult], p: RegisterParams
           ) -> list[np.ndarray | None]:
    import open3d as o3d

    reg = o3d.pipelines.registration
    n = len(init)
    nodes = [k for k in range(n) if init[k] is not None]
    poses: list[np.ndarray | None] = [None] * n
    if len(nodes) > 1:
        pg = reg.PoseGraph()
        slot = {k: s for s, k in enumerate(nodes)}
        for k in nodes:
            pg.nodes.append(reg.PoseGraphNode(init[k]))
        for q in good:
            if q.i in slot and q.j in slot:
                # edge source=j, target=i: T maps j's frame into i's frame
                pg.edges.append(reg.PoseGraphEdge(slot[q.j], slot[q.i], q.T, q.information, uncertain=False))
        opt = reg.GlobalOptimizationOption(max_correspondence_distance=p.fine_dist_mm,
                                           edge_prune_threshold=0.25, reference_node=0)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            reg.global_optimization(pg, reg.GlobalOptimizationLevenbergMarquardt(),
                                    reg.GlobalOptimizationConvergenceCriteria(), opt)
        ref = np.linalg.inv(np.asarray(pg.nodes[0].pose))
        for k in nodes:
            poses[k] = ref @ np.asarray(pg.nodes[slot[k]].pose)
    else:
        poses[0] = np.eye(4)
    return poses


def _exp_se3(xi: np.ndarray, c: np.ndarray) -> np.ndarray:
    """4x4 of the small motion ``p -> R(w) (p - c) + c + t`` for ``xi = (w, t)`` (rad, mm)."""
    import cv2

    R = cv2.Rodrigues(np.asarray(xi[:3], np.float64).reshape(3, 1))[0]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c - R @ c + xi[3:]
    return T


def refine_joint(subjects: list[np.ndarray], normals: list[np.ndarray], poses: list[np.ndarray | None],
                 edges: list[tuple[int, int]], p: RegisterParams,
                 weights: list[np.ndarray] | None = None, hashes: dict[int, Any] | None = None
                 ) -> list[np.ndarray | None]:
    """Multiway point-to-plane refinement of all poses at once (view 0 fixed).

    Every overlapping pair (``edges``, both directions) contributes its point-to-plane
    residuals ``n_t . (T_s x - T_t y)`` from ``joint_points`` sampled points of the source to
    their nearest target point within ``joint_dist_mm`` (correspondences fixed per iteration,
    Tukey weights at 4.7 x the robust residual scale, times each point's ``weights``); one
    Gauss-Newton step on all 6 (n - 1) pose parameters per iteration, at most ``joint_iterations``
    times: it stops once an update moves no point within 100 mm of the views' centre by more than
    ``joint_tol_mm``.
    Unlike pairwise ICP + pose graph, the pair constraints are not summarised into one relative
    pose each: the residuals are minimised jointly, so the errors of a chain of views do not
    add up.  Views with no pose are left as they are.  ``hashes``: prebuilt
    :class:`scanner.fusion.kernels.PointHash` of view k's subject at ``joint_dist_mm``."""
    from concurrent.futures import ThreadPoolExecutor

    from scanner.fusion.kernels import PointHash, joint_blocks, pair_rows

    n = len(poses)
    live = [k for k in range(n) if poses[k] is not None]
    if len(live) < 2 or not edges or p.joint_iterations <= 0:
        return poses
    rng = np.random.default_rng(p.seed + 17)
    samp = {}
    for k in live:
        m = len(subjects[k])
        idx = np.sort(rng.choice(m, min(m, p.joint_points), replace=False))
        w = np.ones(len(idx)) if weights is None else np.asarray(weights[k], np.float64)[idx]
        samp[k] = (subjects[k][idx], w)
    slot = {k: s for s, k in enumerate(k for k in live if k != 0)}
    T = {k: np.array(poses[k], np.float64) for k in live}
    directed = [(a, b) for i, j in edges for a, b in ((i, j), (j, i))]
    hashes = {k: (hashes or {}).get(k) or PointHash(subjects[k], p.joint_dist_mm)
              for k in {t for _, t in directed}}
    # per-column means: numpy reduces an (N, 3) array along axis 0 about 10x slower
    c = np.mean([T[k][:3, :3] @ np.array([subjects[k][:, a].mean() for a in range(3)]) + T[k][:3, 3]
                 for k in live], axis=0)
    scale = float("nan")

    def rows_of(st: tuple[int, int]) -> tuple | None:
        s_, t_ = st
        x, w = samp[s_]
        # one numba pass: the source moved into the target's frame, its nearest target points,
        # both in the common frame (less c), the target normals and the residuals
        ps, q, nt, r, sel = pair_rows(hashes[t_], normals[t_], x, T[s_], T[t_], c)
        return None if len(sel) < 50 else (s_, t_, ps, q, nt, w[sel], r)

    # the directed pairs' rows on two threads (the kernel releases the GIL); the sums below run
    # in pair order, so the result does not depend on the threads
    pool = ThreadPoolExecutor(min(2, os.cpu_count() or 1)) if len(directed) > 1 else None
    try:
        for _ in range(p.joint_iterations):
            rows = [r for r in (pool.map(rows_of, directed) if pool else map(rows_of, directed))
                    if r is not None]
            if not rows:
                break
            scale = 1.4826 * float(np.median(np.abs(np.concatenate([r[-1] for r in rows])))) + 1e-6
            m6 = 6 * len(slot)
            H = np.zeros((m6, m6))
            g = np.zeros(m6)
            for s_, t_, ps, q, nt, w, r in rows:
                # one numba pass per pair: Tukey weights, both poses' Jacobians and their blocks
                Hss, Hst, Htt, gs, gt = joint_blocks(ps, q, nt, w, r, 4.685 * scale)
                if s_ in slot:
                    a = 6 * slot[s_]
                    g[a:a + 6] += gs
                    H[a:a + 6, a:a + 6] += Hss
                if t_ in slot:
                    b = 6 * slot[t_]
                    g[b:b + 6] += gt
                    H[b:b + 6, b:b + 6] += Htt
                if s_ in slot and t_ in slot:
                    H[a:a + 6, b:b + 6] += Hst
                    H[b:b + 6, a:a + 6] += Hst.T
            H += 1e-9 * np.trace(H) / max(m6, 1) * np.eye(m6)
            dx = -np.linalg.solve(H, g)
            for k, sl in slot.items():
                T[k] = _exp_se3(dx[6 * sl:6 * sl + 6], c) @ T[k]
            # converged: the last update moves no point within 100 mm of the centre by joint_tol_mm
            # (the updates shrink about 4x per iteration: what is left is about a third of it)
            d6 = np.abs(dx).reshape(-1, 6)
            if float(d6[:, 3:].max()) + 100.0 * float(d6[:, :3].max()) < p.joint_tol_mm:
                break
    finally:
        if pool is not None:
            pool.shutdown()
    out = list(poses)
    for k in live:
        out[k] = T[k]
    log.info("joint refinement over %d pairs: residual scale %.4f mm", len(edges), scale)
    return out
