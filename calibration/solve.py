"""Stereo calibration from ChArUco detections: intrinsics, extrinsics, outlier views, rectification.

Units: mm for geometry (board squares, ``T``), px for image errors; frames as in
:mod:`scanner.calib` (``x_right = R @ x_left + T``).

Pipeline (:func:`solve`):

1. Per view, intersect the corner ids seen by *both* cameras (``cv2.stereoCalibrate`` needs the
   same object points in both images); views with fewer than ``min_corners`` common corners,
   or whose corners are collinear, are dropped.
2. Refuse inputs that cannot determine a calibration: fewer than ``min_views`` usable views
   (``too few views``), or poses without enough tilt (fronto-parallel views leave the focal
   length unobservable: ``degenerate poses``).
3. Mono ``cv2.calibrateCameraExtended`` per camera (initial intrinsics and their standard
   deviations: a focal length uncertain by more than ``max_focal_std`` is refused as
   degenerate), then ``cv2.stereoCalibrateExtended`` refining everything jointly.  Single
   corners with a residual over ``corner_outlier_sigma`` robust sigmas are dropped once and
   the solve repeated.
4. Per-view outlier rejection: a view whose RMS error (worse camera) exceeds
   ``outlier_factor`` x the median and ``outlier_floor_px`` is removed and the solve repeated.
5. ``cv2.stereoRectify`` (R1, R2, P1, P2, Q) and the residual epipolar error of the corners
   after rectification (row difference, px).
"""

from __future__ import annotations

import datetime as _dt
import logging
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import cv2
import numpy as np

from calibration.charuco import DEFAULT_BOARD, BoardSpec, Detection
from scanner.calib import ProjectorModel, StereoCalibration
from scanner.errors import CalibrationError

__all__ = [
    "CalibrationResult",
    "Rectification",
    "SolveOptions",
    "StereoView",
    "compare_to_truth",
    "distortion_difference_px",
    "model_difference_px",
    "model_difference_rotation_free_px",
    "rig_model_difference_px",
    "solve",
    "view_tilt_deg",
]

log = logging.getLogger("scanner.calibration.solve")


@dataclass
class StereoView:
    """One view: the board detected in the left and the right image (``name`` for reports)."""

    name: str
    left: Detection
    right: Detection

    def common(self) -> np.ndarray:
        """Corner ids found in both images, sorted."""
        return np.intersect1d(self.left.ids, self.right.ids)


@dataclass(frozen=True)
class SolveOptions:
    """Solver settings (errors in px, angles in degrees)."""

    min_views: int = 8
    min_corners: int = 8
    min_tilted_views: int = 3
    min_tilt_deg: float = 10.0
    outlier_factor: float = 3.0
    outlier_floor_px: float = 0.3
    max_rejected_fraction: float = 0.3
    max_focal_std: float = 0.005
    #: corners whose residual exceeds this many sigma (robust, from the median) are dropped
    #: once and the solve repeated; 0 disables
    corner_outlier_sigma: float = 5.0
    rational_model: bool = False
    #: after the stereo solve, refine everything (intrinsics, extrinsics, view poses) over every
    #: corner each camera saw, not only those both saw (``_bundle_adjust``); 5-coefficient
    #: model only
    refine_all_corners: bool = True
    #: in that refinement, weight each corner by its noise, modelled from its local contrast
    #: (``Detection.contrast``) and fitted to the residuals (the image periphery outside the
    #: projector's flood is dim and its corners noisier)
    weight_by_contrast: bool = False
    #: "joint" (default): mono calibrations start stereoCalibrate, which refines intrinsics
    #: and extrinsics together over the common corners (measured best on the simulator);
    #: "mono_all": intrinsics from each camera's calibration over every corner it saw, then
    #: fixed in the stereo solve.
    intrinsics: str = "joint"


@dataclass
class Rectification:
    """``cv2.stereoRectify`` output (alpha = 0) for the solved calibration."""

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray

    def maps(
        self, calib: StereoCalibration
    ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """Remap tables (x, y float32) for the left and the right image."""
        size = calib.image_size
        m1 = cv2.initUndistortRectifyMap(calib.K1, calib.D1, self.R1, self.P1, size, cv2.CV_32FC1)
        m2 = cv2.initUndistortRectifyMap(calib.K2, calib.D2, self.R2, self.P2, size, cv2.CV_32FC1)
        return m1, m2


@dataclass
class CalibrationResult:
    """A solved calibration with its diagnostics.

    ``per_view``: one dict per input view: ``name``, ``used`` (bool), ``reason`` (why not),
    ``corners`` (common corners), ``rms_left_px`` / ``rms_right_px`` (final model, NaN if the
    view was never solvable), ``tilt_deg``.  ``rms_px``: stereo RMS reprojection error over the
    used views; ``epipolar_rms_px``: row difference of matching corners after rectification.
    """

    calibration: StereoCalibration
    rms_px: float
    per_view: list[dict[str, Any]]
    rectification: Rectification
    epipolar_rms_px: float
    focal_std: tuple[float, float]
    views_used: list[StereoView] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        c = self.calibration
        return {
            "rms_px": self.rms_px,
            "epipolar_rms_px": self.epipolar_rms_px,
            "views_used": sum(1 for v in self.per_view if v["used"]),
            "views_rejected": [
                {"name": v["name"], "reason": v["reason"]} for v in self.per_view if not v["used"]
            ],
            "fx1": float(c.K1[0, 0]),
            "fy1": float(c.K1[1, 1]),
            "fx2": float(c.K2[0, 0]),
            "fy2": float(c.K2[1, 1]),
            "baseline_mm": c.baseline_mm,
            "focal_rel_std": list(self.focal_std),
            "calibration_id": c.calibration_id,
        }


def _guess_K(size: tuple[int, int]) -> np.ndarray:
    w, h = size
    f = 0.9 * w
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def view_tilt_deg(
    obj: np.ndarray, img: np.ndarray, size: tuple[int, int], K: np.ndarray | None = None
) -> float:
    """Board tilt against the optical axis (degrees) from a PnP solve with rough intrinsics
    (focal 0.9 x width unless ``K`` is given): only needs to tell square-on from tilted views."""
    K = _guess_K(size) if K is None else K
    ok, rvec, _ = cv2.solvePnP(
        obj.astype(np.float64), img.astype(np.float64), K, None, flags=cv2.SOLVEPNP_IPPE
    )
    if not ok:
        return float("nan")
    R, _ = cv2.Rodrigues(rvec)
    return math.degrees(math.acos(min(1.0, abs(float(R[2, 2])))))


def _collinear(obj: np.ndarray) -> bool:
    p = obj[:, :2] - obj[:, :2].mean(0)
    s = np.linalg.svd(p, compute_uv=False)
    return bool(s[-1] < 1e-6 * max(s[0], 1e-12) or s[-1] < 5.0)


def _view_rms(obj, img, rvec, tvec, K, D) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, D)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))


#: one usable view: (index into ``per_view``, the view, object points of the corners both cameras
#: saw (mm), their left and right image points (px))
_Usable = tuple[int, StereoView, np.ndarray, np.ndarray, np.ndarray]
#: per camera (object points mm, image points px) of every corner that camera saw
_MonoPts = tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
#: per view, per camera (object points mm, image points px) as the bundle adjustment takes them
_Obs = list[tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]]


class _StereoModel(NamedTuple):
    """The rig's parameters during the solve: per camera the intrinsics ``K`` (px) and the
    distortion ``D``, and the extrinsics ``x_right = R @ x_left + T`` (``T`` in mm)."""

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray


def _prune_corners(
    usable: list[_Usable],
    mono_pts: list[_MonoPts],
    active: list[int],
    rvecs: Any,
    tvecs: Any,
    model: _StereoModel,
    objp_all: np.ndarray,
    opt: SolveOptions,
    per_view: list[dict[str, Any]],
) -> int:
    """Drop corners with a residual above ``opt.corner_outlier_sigma`` robust sigmas (in either
    camera) from the stereo and mono point lists, in place; returns how many were dropped.
    ``rvecs`` / ``tvecs``: the left-camera pose of each active view under ``model``."""
    K1, D1, K2, D2, R, T = model
    res = []
    for j, k in enumerate(active):
        _i, _v, o, a, b = usable[k]
        Rl, _ = cv2.Rodrigues(np.asarray(rvecs[j]))
        tl = np.asarray(tvecs[j]).ravel()
        pa, _ = cv2.projectPoints(o, rvecs[j], tl, K1, D1)
        rv2, _ = cv2.Rodrigues(R @ Rl)
        pb, _ = cv2.projectPoints(o, rv2, R @ tl + np.asarray(T).ravel(), K2, D2)
        ea = np.linalg.norm(pa.reshape(-1, 2) - a.reshape(-1, 2), axis=1)
        eb = np.linalg.norm(pb.reshape(-1, 2) - b.reshape(-1, 2), axis=1)
        res.append(np.maximum(ea, eb))
    sigma = float(np.median(np.concatenate(res))) / 1.1774  # Rayleigh median -> sigma
    thr = opt.corner_outlier_sigma * max(sigma, 1e-3)
    dropped = 0
    for j, k in enumerate(active):
        keep = res[j] <= thr
        if keep.all() or keep.sum() < opt.min_corners:
            continue
        i, v, o, a, b = usable[k]
        ids = v.common()
        bad_ids = set(ids[~keep].tolist()) if ids.size == keep.size else set()
        usable[k] = (i, v, o[keep], a[keep], b[keep])
        per_view[i]["corners_dropped"] = int((~keep).sum())
        dropped += int((~keep).sum())
        if bad_ids:
            new = []
            for det in (v.left, v.right):
                m = np.array([int(x) not in bad_ids for x in det.ids], bool)
                new.append((objp_all[det.ids[m]].astype(np.float32), det.corners[m].astype(np.float32)))
            mono_pts[k] = (new[0], new[1])
    log.info("dropped %d outlier corners (> %.3f px)", dropped, thr)
    return dropped


def _noise_weights(
    r: np.ndarray, contrast: list[tuple[np.ndarray, np.ndarray]]
) -> tuple[list[tuple[np.ndarray, np.ndarray]], tuple[float, float]]:
    """Per-corner weights 1 / sigma from a noise model fitted to the residuals ``r`` (px, x/y
    interleaved, corners in ``contrast`` order): sigma^2 = (k / contrast)^2 + b^2 per axis, the
    detector's noise falling with the local contrast (shot and read noise over the edge step)
    down to a floor b.  Least squares on the squared residuals; returns (weights, (k, b))."""
    c = np.concatenate([np.r_[u, v] for u, v in contrast])
    e2 = np.mean(r.reshape(-1, 2) ** 2, axis=1)  # per axis
    X = np.stack([1.0 / np.maximum(c, 1.0) ** 2, np.ones_like(c)], axis=1)
    coef, *_ = np.linalg.lstsq(X, e2, rcond=None)
    k2, b2 = float(max(coef[0], 0.0)), float(coef[1])
    b2 = max(b2, 0.05 * float(np.median(e2)), 1e-8)
    w = []
    for u, v in contrast:
        w.append(
            (
                1.0 / np.sqrt(k2 / np.maximum(u, 1.0) ** 2 + b2),
                1.0 / np.sqrt(k2 / np.maximum(v, 1.0) ** 2 + b2),
            )
        )
    return w, (math.sqrt(k2), math.sqrt(b2))


def _ba_observations(
    active: list[int], mono_pts: list[_MonoPts], usable: list[_Usable], objp_all: np.ndarray
) -> tuple[_Obs, list[tuple[Any, Any]]]:
    """Every corner each camera saw in the active views, as :func:`_bundle_adjust` takes them
    (float64), and each corner's local contrast per camera (None where the detection has none)."""
    key = {(round(float(p[0]), 3), round(float(p[1]), 3)): i for i, p in enumerate(objp_all)}
    obs, con = [], []
    for k in active:
        (o1, p1), (o2, p2) = mono_pts[k]
        obs.append(
            (
                (o1.astype(np.float64), p1.astype(np.float64).reshape(-1, 2)),
                (o2.astype(np.float64), p2.astype(np.float64).reshape(-1, 2)),
            )
        )
        v = usable[k][1]
        cc = []
        for o, det in ((o1, v.left), (o2, v.right)):
            ids = np.array([key[(round(float(q[0]), 3), round(float(q[1]), 3))] for q in o], np.int32)
            cc.append(det.contrast_of(ids) if ids.size else np.zeros(0))
        con.append(tuple(cc))
    return obs, con


def _drop_ba_outliers(
    x: np.ndarray,
    obs: _Obs,
    con: list[tuple[Any, Any]],
    have_contrast: bool,
    active: list[int],
    usable: list[_Usable],
    per_view: list[dict[str, Any]],
    opt: SolveOptions,
) -> tuple[_Obs, list[tuple[Any, Any]]] | None:
    """The observations (and, with ``have_contrast``, the contrasts) without the corners whose
    residual under ``x`` exceeds ``opt.corner_outlier_sigma`` robust sigmas, counted into
    ``per_view``; None when no corner is over."""
    r, _ = _ba_residuals(x, obs, False)
    e = np.linalg.norm(r.reshape(-1, 2), axis=1)
    thr = opt.corner_outlier_sigma * max(float(np.median(e)) / 1.1774, 1e-3)
    if not (e > thr).any():
        return None
    pos = 0
    pruned, pcon = [], []
    for j, ((o1, p1), (o2, p2)) in enumerate(obs):
        k1 = e[pos : pos + len(o1)] <= thr
        pos += len(o1)
        k2 = e[pos : pos + len(o2)] <= thr
        pos += len(o2)
        pruned.append(((o1[k1], p1[k1]), (o2[k2], p2[k2])))
        if have_contrast:
            pcon.append((con[j][0][k1], con[j][1][k2]))
        per_view[usable[active[j]][0]]["corners_dropped"] += int((~k1).sum() + (~k2).sum())
    log.info("all-corner refinement: dropped %d corners over %.3f px", int((e > thr).sum()), thr)
    return pruned, pcon


def _ba_view_rms(x: np.ndarray, obs: _Obs) -> tuple[float, np.ndarray]:
    """RMS reprojection error (px) under ``x`` over every corner, and per view and camera (n, 2)."""
    r, _ = _ba_residuals(x, obs, False)
    e2 = np.sum(r.reshape(-1, 2) ** 2, axis=1)
    pve = np.zeros((len(obs), 2))
    pos = 0
    for j, ((o1, _p1), (o2, _p2)) in enumerate(obs):
        pve[j, 0] = math.sqrt(float(e2[pos : pos + len(o1)].mean())) if len(o1) else float("nan")
        pos += len(o1)
        pve[j, 1] = math.sqrt(float(e2[pos : pos + len(o2)].mean())) if len(o2) else float("nan")
        pos += len(o2)
    return float(math.sqrt(e2.mean())), pve


def _refine_all(
    active: list[int],
    mono_pts: list[_MonoPts],
    per_view: list[dict[str, Any]],
    usable: list[_Usable],
    rvecs: Any,
    tvecs: Any,
    model: _StereoModel,
    opt: SolveOptions,
    objp_all: np.ndarray,
) -> tuple[_StereoModel, float, np.ndarray]:
    """The stereo solution refined over every corner each camera saw (:func:`_bundle_adjust`),
    corners over ``corner_outlier_sigma`` robust sigmas dropped once, then (when the detections
    carry their contrast and ``opt.weight_by_contrast``) solved again with each corner weighted
    by its noise (:func:`_noise_weights`); returns the new model, its RMS (px) and the per-view
    RMS (n, 2) px."""
    K1, D1, K2, D2, R, T = model
    obs, con = _ba_observations(active, mono_pts, usable, objp_all)
    have_contrast = opt.weight_by_contrast and all(c is not None for pair in con for c in pair)
    x0 = np.concatenate(
        [_intr(K1, D1), _intr(K2, D2), cv2.Rodrigues(np.asarray(R))[0].ravel(), np.asarray(T).ravel()]
        + [np.r_[np.asarray(rvecs[j]).ravel(), np.asarray(tvecs[j]).ravel()] for j in range(len(active))]
    )
    x, _ = _bundle_adjust(x0, obs)
    if opt.corner_outlier_sigma > 0:
        pruned = _drop_ba_outliers(x, obs, con, have_contrast, active, usable, per_view, opt)
        if pruned is not None:
            obs, pcon = pruned
            if have_contrast:
                con = pcon
            x, _ = _bundle_adjust(x, obs)
    if have_contrast:
        r, _ = _ba_residuals(x, obs, False)
        w, (kk, bb) = _noise_weights(r, con)
        log.info("corner noise model: sigma^2 = (%.1f DN px / contrast)^2 + (%.3f px)^2", kk, bb)
        x, _ = _bundle_adjust(x, obs, weights=w)
    rms, pve = _ba_view_rms(x, obs)
    K1n, D1n = _KD(x[:_NI])
    K2n, D2n = _KD(x[_NI : 2 * _NI])
    Rn = cv2.Rodrigues(x[2 * _NI : 2 * _NI + 3])[0]
    Tn = x[2 * _NI + 3 : 2 * _NI + 6].reshape(3, 1)
    return _StereoModel(K1n, D1n.reshape(1, -1), K2n, D2n.reshape(1, -1), Rn, Tn), rms, pve


_NI = 9  # intrinsics per camera: fx, fy, cx, cy, k1, k2, p1, p2, k3


def _intr(K: np.ndarray, D: np.ndarray) -> np.ndarray:
    return np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.asarray(D, np.float64).ravel()[:5]]


def _KD(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    K = np.array([[x[0], 0.0, x[2]], [0.0, x[1], x[3]], [0.0, 0.0, 1.0]])
    return K, x[4:9].copy()


def _ba_residuals(
    x: np.ndarray,
    obs: list[tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]],
    jac: bool,
    weights: list[tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Residuals (px, projected minus observed, x and y interleaved) of every corner
    each camera saw, and their Jacobian with respect to ``x`` (see :func:`_bundle_adjust`)."""
    n_v = len(obs)
    n_p = 2 * _NI + 6 + 6 * n_v
    K1, D1 = _KD(x[:_NI])
    K2, D2 = _KD(x[_NI : 2 * _NI])
    rR, tR = x[2 * _NI : 2 * _NI + 3], x[2 * _NI + 3 : 2 * _NI + 6]
    res, rows = [], []
    for j, ((o1, p1), (o2, p2)) in enumerate(obs):
        b = 2 * _NI + 6 + 6 * j
        rv, tv = x[b : b + 3], x[b + 3 : b + 6]
        if len(o1):
            pr, J = cv2.projectPoints(o1, rv, tv, K1, D1)
            res.append((pr.reshape(-1, 2) - p1).ravel())
            if jac:
                A = np.zeros((2 * len(o1), n_p))
                A[:, b : b + 6] = J[:, :6]
                A[:, 0:2], A[:, 2:4], A[:, 4:9] = J[:, 6:8], J[:, 8:10], J[:, 10:15]
                rows.append(A)
        if len(o2):
            rc, tc, dr_r1, dr_t1, dr_r2, dr_t2, dt_r1, dt_t1, dt_r2, dt_t2 = cv2.composeRT(rv, tv, rR, tR)
            pr, J = cv2.projectPoints(o2, rc, tc, K2, D2)
            res.append((pr.reshape(-1, 2) - p2).ravel())
            if jac:
                A = np.zeros((2 * len(o2), n_p))
                Jr, Jt = J[:, 0:3], J[:, 3:6]
                A[:, b : b + 3] = Jr @ dr_r1 + Jt @ dt_r1
                A[:, b + 3 : b + 6] = Jr @ dr_t1 + Jt @ dt_t1
                A[:, 2 * _NI : 2 * _NI + 3] = Jr @ dr_r2 + Jt @ dt_r2
                A[:, 2 * _NI + 3 : 2 * _NI + 6] = Jr @ dr_t2 + Jt @ dt_t2
                A[:, _NI : _NI + 2], A[:, _NI + 2 : _NI + 4] = J[:, 6:8], J[:, 8:10]
                A[:, _NI + 4 : _NI + 9] = J[:, 10:15]
                rows.append(A)
    r = np.concatenate(res)
    A_all = np.concatenate(rows) if jac else None
    if weights is not None:
        w = np.repeat(np.concatenate([np.r_[a, b] for a, b in weights]), 2)
        r = r * w
        if A_all is not None:
            A_all *= w[:, None]
    return r, A_all


def _bundle_adjust(
    x0: np.ndarray,
    obs: list[tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]],
    iterations: int = 30,
    weights: list[tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[np.ndarray, float]:
    """Levenberg-Marquardt over both cameras' intrinsics (``_NI`` each), the extrinsics
    (rvec, T) and every view's left-camera pose (rvec, tvec), on *every* corner each camera
    saw (``cv2.stereoCalibrate`` takes only the corners both cameras saw, which leaves the
    image borders that only one camera sees - e.g. the right image's top rows - to
    extrapolation).  Analytic Jacobians from ``cv2.projectPoints`` / ``cv2.composeRT``.
    ``weights``: per corner 1 / sigma (per camera per view), None for equal weights.  Returns
    (parameters, RMS of the unweighted residuals, px)."""
    x = x0.copy()
    r, J = _ba_residuals(x, obs, True, weights)
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(iterations):
        assert J is not None
        A = J.T @ J
        g = J.T @ r
        d = np.sqrt(np.maximum(np.diag(A), 1e-12))
        An = A / d[:, None] / d[None, :]
        improved = False
        for _try in range(8):
            try:
                step = -np.linalg.solve(An + lam * np.eye(len(x)), g / d) / d
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            x_new = x + step
            r_new, _ = _ba_residuals(x_new, obs, False, weights)
            c_new = float(r_new @ r_new)
            if np.isfinite(c_new) and c_new < cost:
                rel = (cost - c_new) / max(cost, 1e-12)
                x, cost = x_new, c_new
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or rel < 1e-10:
            break
        r, J = _ba_residuals(x, obs, True, weights)
    r, _ = _ba_residuals(x, obs, False)
    return x, float(np.sqrt(np.mean(np.sum(r.reshape(-1, 2) ** 2, axis=1))))


def _view_record(v: StereoView, ids: np.ndarray) -> dict[str, Any]:
    """The ``per_view`` entry of a view before the solve (see :class:`CalibrationResult`)."""
    return {
        "name": v.name,
        "used": False,
        "reason": "",
        "corners": int(ids.size),
        "left_corners": v.left.count,
        "right_corners": v.right.count,
        "rms_left_px": float("nan"),
        "rms_right_px": float("nan"),
        "tilt_deg": float("nan"),
        "corners_dropped": 0,
    }


def _too_few_corners_reason(v: StereoView, ids: np.ndarray, opt: SolveOptions) -> str:
    """Why a view with fewer than ``opt.min_corners`` common corners is not used."""
    if v.left.count and v.right.count:
        return f"only {ids.size} corners seen by both cameras (need {opt.min_corners})"
    return "board not found in " + (
        "both images"
        if not v.left.count and not v.right.count
        else "the left image"
        if not v.left.count
        else "the right image"
    )


def _collect_views(
    views: list[StereoView], size: tuple[int, int], objp_all: np.ndarray, opt: SolveOptions
) -> tuple[list[dict[str, Any]], list[_Usable], list[_MonoPts]]:
    """Step 1: one ``per_view`` record per view (the reason filled in for those dropped), the
    usable views (enough non-collinear common corners; their tilt recorded) and, per usable
    view, every corner each camera saw."""
    per_view: list[dict[str, Any]] = []
    usable: list[_Usable] = []
    mono_pts: list[_MonoPts] = []
    for v in views:
        ids = v.common()
        rec = _view_record(v, ids)
        per_view.append(rec)
        if ids.size < opt.min_corners:
            rec["reason"] = _too_few_corners_reason(v, ids, opt)
            continue
        obj = objp_all[ids].astype(np.float32)
        if _collinear(obj.astype(np.float64)):
            rec["reason"] = "corners are (nearly) collinear"
            continue
        il = v.left.subset(ids).astype(np.float32)
        ir = v.right.subset(ids).astype(np.float32)
        rec["tilt_deg"] = view_tilt_deg(obj, il, size)
        usable.append((len(per_view) - 1, v, obj, il, ir))
        mono_pts.append(
            (
                (objp_all[v.left.ids].astype(np.float32), v.left.corners.astype(np.float32)),
                (objp_all[v.right.ids].astype(np.float32), v.right.corners.astype(np.float32)),
            )
        )
    return per_view, usable, mono_pts


def _check_determinable(
    usable: list[_Usable], per_view: list[dict[str, Any]], n_views: int, opt: SolveOptions
) -> None:
    """Step 2: CalibrationError (``too_few_views`` / ``degenerate_poses``) when the usable views
    cannot determine a calibration (fewer than ``opt.min_views``, too few tilted poses)."""
    if len(usable) < opt.min_views:
        raise CalibrationError(
            f"too few views: {len(usable)} usable stereo view(s) of the board out of {n_views}, "
            f"need at least {opt.min_views} (each with >= {opt.min_corners} corners seen by both cameras)",
            code="too_few_views",
        )
    tilts = np.array([per_view[i]["tilt_deg"] for i, *_ in usable])
    n_tilted = int(np.sum(tilts >= opt.min_tilt_deg))
    if n_tilted < opt.min_tilted_views:
        raise CalibrationError(
            f"degenerate poses: only {n_tilted} view(s) tilt the board by >= {opt.min_tilt_deg:.0f} deg "
            f"(max tilt {np.nanmax(tilts):.1f} deg); fronto-parallel views cannot determine the focal "
            f"length: tilt the board 20-45 deg in different directions",
            code="degenerate_poses",
        )


def _mono_intrinsics(
    active: list[int],
    usable: list[_Usable],
    mono_pts: list[_MonoPts],
    size: tuple[int, int],
    opt: SolveOptions,
    flags: int,
    crit: tuple[int, int, float],
) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[float]]:
    """Step 3a: each camera's mono calibration over the active views (the common corners, or
    with ``intrinsics="mono_all"`` every corner it saw): its (K, D) and its focal length's
    relative standard deviation; CalibrationError when the focal length is undetermined."""
    obj = [usable[k][2] for k in active]
    il = [usable[k][3] for k in active]
    ir = [usable[k][4] for k in active]
    stds = []
    mono = []
    for cam, pts in enumerate((il, ir)):
        if opt.intrinsics == "mono_all":
            mo = [mono_pts[k][cam][0] for k in active]
            mp = [mono_pts[k][cam][1] for k in active]
        else:
            mo, mp = obj, pts
        try:
            _rms, K, D, _rv, _tv, std_in, _se, _pve = cv2.calibrateCameraExtended(
                mo, mp, size, None, None, flags=flags, criteria=crit
            )
        except cv2.error as exc:
            raise CalibrationError(f"mono calibration failed: {exc.err}") from exc
        std_in = np.asarray(std_in).ravel()
        stds.append(max(std_in[0] / K[0, 0], std_in[1] / K[1, 1]))
        mono.append((K, D))
    if max(stds) > opt.max_focal_std or not all(np.all(np.isfinite(m[0])) for m in mono):
        raise CalibrationError(
            f"degenerate poses: the focal length is undetermined (relative std "
            f"{max(stds):.2%}); add views with the board tilted in different directions",
            code="degenerate_poses",
        )
    return mono, stds


def _stereo_calibrate(
    active: list[int],
    usable: list[_Usable],
    mono: list[tuple[np.ndarray, np.ndarray]],
    size: tuple[int, int],
    opt: SolveOptions,
    flags: int,
    crit: tuple[int, int, float],
) -> tuple[float, _StereoModel, Any, Any, np.ndarray]:
    """Step 3b: ``cv2.stereoCalibrateExtended`` over the active views' common corners, started
    from (or, with ``intrinsics="mono_all"``, fixed to) the mono intrinsics; returns the RMS
    (px), the model, each view's left-camera pose (rvecs, tvecs) and the per-view RMS (n, 2) px."""
    obj = [usable[k][2] for k in active]
    il = [usable[k][3] for k in active]
    ir = [usable[k][4] for k in active]
    try:
        (rms, K1, D1, K2, D2, R, T, _E, _F, rvecs, tvecs, pve) = cv2.stereoCalibrateExtended(
            obj,
            il,
            ir,
            mono[0][0],
            mono[0][1],
            mono[1][0],
            mono[1][1],
            size,
            None,
            None,
            flags=flags
            | (cv2.CALIB_FIX_INTRINSIC if opt.intrinsics == "mono_all" else cv2.CALIB_USE_INTRINSIC_GUESS),
            criteria=crit,
        )
    except cv2.error as exc:
        raise CalibrationError(f"stereo calibration failed: {exc.err}") from exc
    return rms, _StereoModel(K1, D1, K2, D2, R, T), rvecs, tvecs, np.asarray(pve).reshape(-1, 2)


@dataclass
class _Solution:
    """The stereo solve after outlier rejection: the views kept (``active``, indices into the
    usable views) and those rejected with the reason, the RMS (px), the model, the kept views'
    left-camera poses, their RMS (n, 2) px and the focal lengths' relative std per camera."""

    active: list[int]
    rejected: dict[int, str]
    rms: float
    model: _StereoModel
    rvecs: Any
    tvecs: Any
    pve: np.ndarray
    stds: list[float]


def _solve_rejecting_outliers(
    usable: list[_Usable],
    mono_pts: list[_MonoPts],
    per_view: list[dict[str, Any]],
    size: tuple[int, int],
    opt: SolveOptions,
    objp_all: np.ndarray,
) -> _Solution:
    """Steps 3-4: mono then stereo solve, repeated once after dropping outlier corners
    (:func:`_prune_corners`) and then after dropping the single worst outlier view, until no view
    is over the limit, ``max_rejected_fraction`` are rejected or ``min_views`` would be undercut."""
    flags = cv2.CALIB_RATIONAL_MODEL if opt.rational_model else 0
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    active = list(range(len(usable)))
    max_reject = int(opt.max_rejected_fraction * len(usable))
    rejected: dict[int, str] = {}
    pruned = False
    while True:
        mono, stds = _mono_intrinsics(active, usable, mono_pts, size, opt, flags, crit)
        rms, model, rvecs, tvecs, pve = _stereo_calibrate(active, usable, mono, size, opt, flags, crit)
        worst = pve.max(axis=1)
        med = float(np.median(worst))
        limit = max(opt.outlier_factor * med, opt.outlier_floor_px)
        if not pruned and opt.corner_outlier_sigma > 0:
            # single bad corners first (a view is not thrown away for one corner), then views
            pruned = True
            if _prune_corners(usable, mono_pts, active, rvecs, tvecs, model, objp_all, opt, per_view):
                continue
        bad = [active[j] for j in np.argsort(-worst) if worst[j] > limit]
        if not bad or len(rejected) >= max_reject or len(active) - 1 < opt.min_views:
            break
        k = bad[0]  # drop the single worst view and solve again
        rejected[k] = f"outlier: {worst[active.index(k)]:.3f} px > {limit:.3f} px (3x median)"
        log.info("rejecting view %s: %s", usable[k][1].name, rejected[k])
        active.remove(k)
    if not (np.all(np.isfinite(model.K1)) and np.all(np.isfinite(model.T)) and np.isfinite(rms)):
        raise CalibrationError("stereo calibration diverged (non-finite result)")
    return _Solution(active, rejected, rms, model, rvecs, tvecs, pve, stds)


def _record_view_errors(
    per_view: list[dict[str, Any]],
    usable: list[_Usable],
    sol: _Solution,
    model: _StereoModel,
    pve: np.ndarray,
) -> None:
    """Fill in ``per_view``: the used views with their RMS ``pve`` (n, 2) px, the rejected ones
    with the reason and their errors under the final ``model``."""
    K1, D1, K2, D2, R, T = model
    for j, k in enumerate(sol.active):
        rec = per_view[usable[k][0]]
        rec["used"] = True
        rec["rms_left_px"], rec["rms_right_px"] = float(pve[j, 0]), float(pve[j, 1])
    R2w = np.asarray(R)
    for k, why in sol.rejected.items():
        i, _v, o, a, b = usable[k]
        rec = per_view[i]
        rec["reason"] = why
        # errors of the rejected view under the final model (pose from the left camera)
        ok, rv, tv = cv2.solvePnP(o, a, K1, D1)
        if ok:
            rec["rms_left_px"] = _view_rms(o, a, rv, tv, K1, D1)
            Rl, _ = cv2.Rodrigues(rv)
            rv2, _ = cv2.Rodrigues(R2w @ Rl)
            rec["rms_right_px"] = _view_rms(o, b, rv2, R2w @ tv.ravel() + np.asarray(T).ravel(), K2, D2)


def _make_calibration(
    size: tuple[int, int],
    model: _StereoModel,
    rms: float,
    n_views: int,
    board: BoardSpec,
    projector: ProjectorModel | None,
    metadata: dict[str, str] | None,
) -> StereoCalibration:
    """The :class:`StereoCalibration` of ``model`` with its metadata (date, RMS px, views, board,
    source; ``metadata`` wins)."""
    meta = {
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "rms_px": f"{rms:.4f}",
        "views": str(n_views),
        "board": f"{board.squares_x}x{board.squares_y} {board.square_mm}mm/{board.marker_mm}mm "
        f"{board.dictionary}{' legacy' if board.legacy else ''}",
        "source": "scanner calibrate (ChArUco)",
    }
    meta.update(metadata or {})
    return StereoCalibration(
        size[0],
        size[1],
        model.K1,
        np.asarray(model.D1).ravel(),
        model.K2,
        np.asarray(model.D2).ravel(),
        model.R,
        np.asarray(model.T).ravel(),
        projector,
        meta,
    )


def _rectify(
    calib: StereoCalibration, usable: list[_Usable], active: list[int]
) -> tuple[Rectification, float]:
    """Step 5: ``cv2.stereoRectify`` (alpha = 0) and the epipolar RMS (px): the row difference of
    the active views' common corners after rectification."""
    size = calib.image_size
    R1, R2r, P1, P2, Q, _r1, _r2 = cv2.stereoRectify(
        calib.K1, calib.D1, calib.K2, calib.D2, size, calib.R, calib.T.reshape(3, 1), alpha=0
    )
    dys = []
    for k in active:
        _, _, _o, a, b = usable[k]
        ua = cv2.undistortPoints(a.reshape(-1, 1, 2), calib.K1, calib.D1, R=R1, P=P1).reshape(-1, 2)
        ub = cv2.undistortPoints(b.reshape(-1, 1, 2), calib.K2, calib.D2, R=R2r, P=P2).reshape(-1, 2)
        dys.append(ua[:, 1] - ub[:, 1])
    epi = float(np.sqrt(np.mean(np.concatenate(dys) ** 2)))
    return Rectification(R1, R2r, P1, P2, Q), epi


def solve(
    views: list[StereoView],
    image_size: tuple[int, int],
    board: BoardSpec = DEFAULT_BOARD,
    options: SolveOptions | None = None,
    *,
    projector: ProjectorModel | None = None,
    metadata: dict[str, str] | None = None,
) -> CalibrationResult:
    """Calibrate the stereo pair from ``views`` (see the module docstring for the steps).

    ``image_size`` is (width, height) px; ``projector`` (kept as given) and ``metadata`` are
    copied into the result.  Raises :class:`CalibrationError` naming the problem when the views
    cannot give a trustworthy calibration.
    """
    opt = options or SolveOptions()
    size = (int(image_size[0]), int(image_size[1]))
    objp_all = board.object_points()
    per_view, usable, mono_pts = _collect_views(views, size, objp_all, opt)
    _check_determinable(usable, per_view, len(views), opt)
    sol = _solve_rejecting_outliers(usable, mono_pts, per_view, size, opt, objp_all)
    model, rms, pve = sol.model, sol.rms, sol.pve
    if opt.refine_all_corners and not opt.rational_model:
        model, rms, pve = _refine_all(
            sol.active, mono_pts, per_view, usable, sol.rvecs, sol.tvecs, model, opt, objp_all
        )
    _record_view_errors(per_view, usable, sol, model, pve)
    calib = _make_calibration(size, model, rms, len(sol.active), board, projector, metadata)
    rect, epi = _rectify(calib, usable, sol.active)
    return CalibrationResult(
        calib,
        float(rms),
        per_view,
        rect,
        epi,
        (float(sol.stds[0]), float(sol.stds[1])),
        [usable[k][1] for k in sol.active],
    )


def _grid(size: tuple[int, int], step: int) -> np.ndarray:
    w, h = size
    us = np.unique(np.r_[np.arange(0, w, step), w - 1]).astype(np.float64)
    vs = np.unique(np.r_[np.arange(0, h, step), h - 1]).astype(np.float64)
    u, v = np.meshgrid(us, vs)
    return np.stack([u.ravel(), v.ravel()], axis=1)


def model_difference_px(
    K_true: np.ndarray,
    D_true: np.ndarray,
    K_est: np.ndarray,
    D_est: np.ndarray,
    size: tuple[int, int],
    step: int = 8,
) -> np.ndarray:
    """Pixel distance between where the true and the estimated lens model image the same ray,
    on a dense grid (every ``step`` px, image border included) over the whole image.  Returns
    the (n,) distances in px (ray through each grid pixel under the true model, re-imaged with
    the estimate)."""
    pts = _grid(size, step)
    est, _ = cv2.projectPoints(_rays(pts, K_true, D_true), np.zeros(3), np.zeros(3), K_est, D_est)
    return np.linalg.norm(est.reshape(-1, 2) - pts, axis=1)


def _rays(pts: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, D, criteria=crit).reshape(-1, 2)
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)


def distortion_difference_px(
    K_true: np.ndarray,
    D_true: np.ndarray,
    K_est: np.ndarray,
    D_est: np.ndarray,
    size: tuple[int, int],
    step: int = 8,
) -> np.ndarray:
    """Difference of the two lens-distortion corrections, in px, on a dense grid over the whole
    image: at each pixel p, ``|(p - K_e undist_e(p)) - (p - K_t undist_t(p))|``, the displacement
    each model's distortion applies there (the pinhole part is taken out of each model)."""
    pts = _grid(size, step)
    ide = _rays(pts, K_est, D_est) @ K_est.T
    idt = _rays(pts, K_true, D_true) @ K_true.T
    return np.linalg.norm(ide[:, :2] - idt[:, :2], axis=1)


def model_difference_rotation_free_px(
    K_true: np.ndarray,
    D_true: np.ndarray,
    K_est: np.ndarray,
    D_est: np.ndarray,
    size: tuple[int, int],
    step: int = 8,
) -> np.ndarray:
    """Like :func:`model_difference_px` after the best rotation of the camera frame (Kabsch on the
    rays): a principal-point error traded against the camera's orientation (a near gauge freedom
    that the extrinsics absorb) is taken out, lens errors are not."""
    pts = _grid(size, step)
    rt = _rays(pts, K_true, D_true)
    re_ = _rays(pts, K_est, D_est)
    a = rt / np.linalg.norm(rt, axis=1, keepdims=True)
    b = re_ / np.linalg.norm(re_, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(a.T @ b)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    Rb = (U @ S @ Vt).T
    est, _ = cv2.projectPoints(rt @ Rb.T, np.zeros(3), np.zeros(3), K_est, D_est)
    return np.linalg.norm(est.reshape(-1, 2) - pts, axis=1)


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def rig_model_difference_px(
    est: StereoCalibration, truth: StereoCalibration, step: int = 8
) -> tuple[np.ndarray, np.ndarray, float]:
    """Reprojection difference of the whole stereo model against the truth, per camera, on a
    dense grid (every ``step`` px, borders included) over the whole image, up to one rotation
    of the rig.

    For each grid pixel p of camera c, the true model's ray through p (in the true left-camera
    frame, via the true extrinsic rotation) is re-imaged by the estimated model of camera c (its
    K, D and extrinsic rotation); the result's distance to p is the difference (px).  A single
    rotation Q of the estimated rig against the true one (Kabsch over the rays of both cameras)
    is taken out first: the left camera's frame is the rig's reference, so its orientation is a
    free gauge that a reconstruction or a rectification (which picks its own R1, R2) absorbs.
    Nothing per camera is absorbed: a principal point traded against one camera's orientation
    shows unless the estimated extrinsics carry the same rotation.  Rays are directions (points
    at infinity), so the baseline does not enter (``baseline_rel_error`` covers it).  Returns
    (left differences, right differences, rotation of Q in degrees)."""
    pts = _grid(truth.image_size, step)
    cams = (
        (truth.K1, truth.D1, np.eye(3), est.K1, est.D1, np.eye(3)),
        (truth.K2, truth.D2, truth.R, est.K2, est.D2, est.R),
    )
    true_dirs = [_unit(_rays(pts, Kt, Dt)) @ Rt for Kt, Dt, Rt, _, _, _ in cams]  # rows R^T d
    est_dirs = [_unit(_rays(pts, Ke, De)) @ Re for _, _, _, Ke, De, Re in cams]
    a, b = np.concatenate(true_dirs), np.concatenate(est_dirs)
    U, _, Vt = np.linalg.svd(a.T @ b)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    Q = (U @ S @ Vt).T  # est direction ~ Q @ true direction
    out = []
    for (_, _, _, Ke, De, Re), d in zip(cams, true_dirs):
        proj, _ = cv2.projectPoints((d @ Q.T) @ Re.T, np.zeros(3), np.zeros(3), Ke, De)
        out.append(np.linalg.norm(proj.reshape(-1, 2) - pts, axis=1))
    ang = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(Q)) - 1) / 2))))
    return out[0], out[1], ang


def compare_to_truth(est: StereoCalibration, truth: StereoCalibration, step: int = 8) -> dict[str, float]:
    """Errors of ``est`` against the simulator's true rig, on a dense grid (``step`` px) over the
    whole image: relative focal errors, baseline error, rotation error (deg), principal point
    errors (px), the distortion difference (px, :func:`distortion_difference_px`), the full
    lens-model difference (px, :func:`model_difference_px`) and the same up to a camera
    rotation (:func:`model_difference_rotation_free_px`)."""
    size = truth.image_size
    out: dict[str, float] = {}
    rel = []
    for tag, Kt, Dt, Ke, De in (
        ("left", truth.K1, truth.D1, est.K1, est.D1),
        ("right", truth.K2, truth.D2, est.K2, est.D2),
    ):
        rel += [abs(Ke[0, 0] / Kt[0, 0] - 1), abs(Ke[1, 1] / Kt[1, 1] - 1)]
        out[f"principal_point_error_{tag}_px"] = float(np.hypot(*(Ke[:2, 2] - Kt[:2, 2])))
        dd = distortion_difference_px(Kt, Dt, Ke, De, size, step)
        out[f"distortion_diff_max_{tag}_px"] = float(dd.max())
        out[f"distortion_diff_p99_{tag}_px"] = float(np.percentile(dd, 99))
        out[f"model_diff_max_{tag}_px"] = float(model_difference_px(Kt, Dt, Ke, De, size, step).max())
        out[f"model_diff_rotfree_max_{tag}_px"] = float(
            model_difference_rotation_free_px(Kt, Dt, Ke, De, size, step).max()
        )
    rl, rr, q = rig_model_difference_px(est, truth, step)
    for tag, d in (("left", rl), ("right", rr)):
        out[f"rig_diff_max_{tag}_px"] = float(d.max())
        out[f"rig_diff_p99_{tag}_px"] = float(np.percentile(d, 99))
    out["rig_gauge_rotation_deg"] = q
    dR = est.R @ truth.R.T
    ang = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(dR) - 1) / 2))))
    out.update(
        {
            "focal_rel_error_max": float(max(rel)),
            "baseline_rel_error": float(abs(est.baseline_mm / truth.baseline_mm - 1)),
            "baseline_mm": est.baseline_mm,
            "baseline_true_mm": truth.baseline_mm,
            "T_error_mm": float(np.linalg.norm(est.T - truth.T)),
            "rotation_error_deg": ang,
        }
    )
    return out
