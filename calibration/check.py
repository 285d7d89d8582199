"""Does the stored calibration still hold?  (``scanner calibration check``)

Two kinds of evidence, each reported as a check with value, limit, pass/fail and a reason:

* **Board** (if the ChArUco board is in view of both cameras under flood light): the
  epipolar error - RMS row difference (px) of the corners after rectification with the
  calibration (a rotated or shifted camera shows up here directly) - and the scale error:
  corners triangulated with the calibration, distances between neighbouring corners against
  the printed square size (%; a wrong baseline or focal length shows up here).
* **Artefact scan**: a structured-light scan of a known sphere (diameter in mm) fitted by
  least squares: size error (mm) and form (RMS radial residual, mm); or of a plane: flatness
  (RMS residual, mm).  A drifted calibration bends and scales the cloud.

Limits are parameters; defaults suit the simulated unit at 0.3-0.6 m.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from calibration.charuco import DEFAULT_BOARD, BoardSpec, detect
from scanner.calib import StereoCalibration
from scanner.errors import CalibrationError
from scanner.reconstruct import metrology_params

__all__ = [
    "CheckLimits",
    "CheckReport",
    "board_check",
    "fit_plane",
    "fit_sphere",
    "plane_check",
    "run_check",
    "sphere_check",
]

log = logging.getLogger("scanner.calibration.check")


@dataclass(frozen=True)
class CheckLimits:
    epipolar_rms_px: float = 0.25
    scale_error_pct: float = 0.15
    sphere_size_error_mm: float = 0.1
    sphere_form_rms_mm: float = 0.1
    plane_flatness_rms_mm: float = 0.1
    min_board_corners: int = 12


@dataclass
class CheckReport:
    """Every check as ``{"name", "value", "limit", "unit", "pass", "reason"}``."""

    checks: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.checks) and all(c["pass"] for c in self.checks)

    def add(self, name: str, value: float, limit: float, unit: str, good: str, bad: str) -> None:
        passed = bool(np.isfinite(value) and abs(value) <= limit)
        self.checks.append(
            {
                "name": name,
                "value": float(value),
                "limit": float(limit),
                "unit": unit,
                "pass": passed,
                "reason": good if passed else bad,
            }
        )

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "checks": self.checks}


def board_check(
    left: np.ndarray,
    right: np.ndarray,
    calib: StereoCalibration,
    board: BoardSpec = DEFAULT_BOARD,
    limits: CheckLimits | None = None,
    report: CheckReport | None = None,
) -> CheckReport:
    """Epipolar and scale checks from one flood-lit view of the board (see module docstring)."""
    lim = limits or CheckLimits()
    rep = report if report is not None else CheckReport()
    for img, what in ((left, "left"), (right, "right")):
        if np.asarray(img).shape != (calib.image_height, calib.image_width):
            raise CalibrationError(
                f"{what} image is {np.asarray(img).shape[::-1]}, calibration is for "
                f"{calib.image_width}x{calib.image_height}",
                code="wrong_image_size",
            )
    dl, dr = detect(left, board), detect(right, board)
    ids = np.intersect1d(dl.ids, dr.ids)
    if ids.size < lim.min_board_corners:
        raise CalibrationError(
            f"board check: only {ids.size} corners seen by both cameras "
            f"(need {lim.min_board_corners}); hold the board in view",
            code="no_board",
        )
    size = calib.image_size
    R1, R2, P1, P2, _Q, _a, _b = cv2.stereoRectify(
        calib.K1, calib.D1, calib.K2, calib.D2, size, calib.R, calib.T.reshape(3, 1), alpha=0
    )
    pl = cv2.undistortPoints(dl.subset(ids).reshape(-1, 1, 2), calib.K1, calib.D1, R=R1, P=P1).reshape(-1, 2)
    pr = cv2.undistortPoints(dr.subset(ids).reshape(-1, 1, 2), calib.K2, calib.D2, R=R2, P=P2).reshape(-1, 2)
    epi = float(np.sqrt(np.mean((pl[:, 1] - pr[:, 1]) ** 2)))
    rep.add(
        "epipolar_rms",
        epi,
        lim.epipolar_rms_px,
        "px",
        "matching corners lie on the same rectified rows",
        "corners are off their epipolar lines: a camera has moved or the calibration is wrong; recalibrate",
    )
    # triangulate in the left camera frame
    nl = cv2.undistortPoints(dl.subset(ids).reshape(-1, 1, 2), calib.K1, calib.D1).reshape(-1, 2)
    nr = cv2.undistortPoints(dr.subset(ids).reshape(-1, 1, 2), calib.K2, calib.D2).reshape(-1, 2)
    P_l = np.hstack([np.eye(3), np.zeros((3, 1))])
    P_r = np.hstack([calib.R, calib.T.reshape(3, 1)])
    X = cv2.triangulatePoints(P_l, P_r, nl.T, nr.T)
    X = (X[:3] / X[3]).T
    pos = {int(i): k for k, i in enumerate(ids)}
    nx = board.squares_x - 1
    ratios = []
    for i in ids:
        i = int(i)
        for j in (i + 1, i + nx):
            if j in pos and (j != i + 1 or (i % nx) != nx - 1):
                ratios.append(np.linalg.norm(X[pos[i]] - X[pos[j]]) / board.square_mm)
    if not ratios:
        raise CalibrationError("board check: no neighbouring corners to measure the scale", code="no_board")
    scale = (float(np.median(ratios)) - 1.0) * 100.0
    rep.add(
        "scale_error",
        scale,
        lim.scale_error_pct,
        "%",
        "triangulated square size matches the printed board",
        "triangulated board is the wrong size: baseline or focal length drifted; recalibrate",
    )
    return rep


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares sphere (algebraic fit refined by Gauss-Newton): (centre mm, radius mm,
    radial residuals mm)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) < 10:
        raise CalibrationError(f"sphere fit needs >= 10 points, got {len(p)}")
    A = np.hstack([2 * p, np.ones((len(p), 1))])
    b = np.sum(p * p, axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:3]
    r = float(np.sqrt(sol[3] + c @ c))
    for _ in range(10):
        d = p - c
        dist = np.linalg.norm(d, axis=1)
        res = dist - r
        J = np.hstack([-d / dist[:, None], -np.ones((len(p), 1))])
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        c, r = c + step[:3], r + float(step[3])
        if np.linalg.norm(step) < 1e-9:
            break
    return c, r, np.linalg.norm(p - c, axis=1) - r


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares plane: (centroid, unit normal, signed residuals mm)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) < 3:
        raise CalibrationError(f"plane fit needs >= 3 points, got {len(p)}")
    c = p.mean(axis=0)
    _, _, Vt = np.linalg.svd(p - c, full_matrices=False)
    n = Vt[2]
    return c, n, (p - c) @ n


def _trim(res: np.ndarray, frac: float = 0.003) -> np.ndarray:
    """Drop the worst ``frac`` of residuals (VDI/VDE 2634-2 allows 0.3% outliers)."""
    k = int(np.ceil(len(res) * (1 - frac)))
    return np.sort(np.abs(res))[:k]


def sphere_check(
    points: np.ndarray,
    diameter_mm: float,
    limits: CheckLimits | None = None,
    report: CheckReport | None = None,
) -> CheckReport:
    lim = limits or CheckLimits()
    rep = report if report is not None else CheckReport()
    _c, r, res = fit_sphere(points)
    keep = np.abs(res) <= _trim(res).max()
    _c, r, res = fit_sphere(np.asarray(points).reshape(-1, 3)[keep])
    rep.add(
        "sphere_size_error",
        2 * r - diameter_mm,
        lim.sphere_size_error_mm,
        "mm",
        "sphere diameter matches the artefact",
        "scanned sphere has the wrong size: the calibration's scale drifted; recalibrate",
    )
    rep.add(
        "sphere_form_rms",
        float(np.sqrt(np.mean(res**2))),
        lim.sphere_form_rms_mm,
        "mm",
        "sphere is round",
        "scanned sphere is distorted: lens or extrinsic calibration drifted",
    )
    return rep


def plane_check(
    points: np.ndarray, limits: CheckLimits | None = None, report: CheckReport | None = None
) -> CheckReport:
    lim = limits or CheckLimits()
    rep = report if report is not None else CheckReport()
    _c, _n, res = fit_plane(points)
    keep = np.abs(res) <= _trim(res).max()
    _c, _n, res = fit_plane(np.asarray(points).reshape(-1, 3)[keep])
    rep.add(
        "plane_flatness_rms",
        float(np.sqrt(np.mean(res**2))),
        lim.plane_flatness_rms_mm,
        "mm",
        "plane is flat",
        "scanned plane is bent: lens distortion calibration drifted; recalibrate",
    )
    return rep


def run_check(
    scanner: Any,
    *,
    board: BoardSpec = DEFAULT_BOARD,
    artefact: str = "auto",
    sphere_diameter_mm: float = 40.0,
    calibration: StereoCalibration | None = None,
    limits: CheckLimits | None = None,
) -> CheckReport:
    """Check ``scanner``'s calibration (or ``calibration``) against what it sees.

    ``artefact``: ``"board"`` (flood frame with the ChArUco board), ``"sphere"`` / ``"plane"``
    (one structured-light scan of that artefact), or ``"auto"``: the board when it is in view,
    else a scan judged as a plane.
    """
    calib = calibration or scanner.calibration
    rep = CheckReport()
    if artefact in ("board", "auto"):
        left, right = scanner.capture_flood()
        try:
            board_check(left, right, calib, board, limits, rep)
            return rep
        except CalibrationError as exc:
            if artefact == "board" or exc.code != "no_board":
                raise
    if artefact in ("sphere", "plane", "auto"):
        scan = scanner.scan(reconstruct=False)
        rec = scanner.reconstructor(calib, scan.capture.sequence, scan.capture.bit_depth,
                                    metrology_params())
        cloud = rec.reconstruct(scan.capture.left, scan.capture.right).cloud
        pts = np.asarray(cloud.points)
        if artefact == "sphere":
            sphere_check(pts, sphere_diameter_mm, limits, rep)
        else:
            plane_check(pts, limits, rep)
        return rep
    raise CalibrationError(f"unknown check artefact {artefact!r} (board, sphere, plane, auto)")
