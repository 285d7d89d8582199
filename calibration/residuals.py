"""Where over the image a calibration fits its corners: per-corner reprojection errors, binned.

For each used view and camera the board pose is solved (PnP) with the solved intrinsics and
distortion of that camera; the residual of a corner is the distance (px) between where it was
detected and where that pose projects it.  This is the per-camera fit of the lens model over
the image (what an operator checks for a badly modelled periphery), not the stereo bundle
adjustment's own residual: the per-view pose absorbs nothing of the lens model, so a lens
model that fails in a region shows there.
"""

from __future__ import annotations

import logging
from typing import Any

import cv2
import numpy as np

from calibration.charuco import BoardSpec
from calibration.solve import CalibrationResult

__all__ = ["corner_residuals", "error_distribution"]

log = logging.getLogger("scanner.calibration.residuals")


def corner_residuals(result: CalibrationResult, board: BoardSpec) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per camera (left, right): (positions (n, 2) px, residuals (n,) px) of every corner of
    every used view (see the module docstring)."""
    c = result.calibration
    out = []
    for cam, (K, D) in enumerate(((c.K1, c.D1), (c.K2, c.D2))):
        pos, err = [], []
        for view in result.views_used:
            det = view.left if cam == 0 else view.right
            if det.count < 6:
                continue
            obj = board.object_points()[det.ids].astype(np.float64)
            img = det.corners.astype(np.float64)
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, D, flags=cv2.SOLVEPNP_ITERATIVE)
            if not ok:
                log.debug("view %s camera %d: PnP failed, skipped", view.name, cam)
                continue
            proj, _ = cv2.projectPoints(obj, rvec, tvec, K, D)
            pos.append(img)
            err.append(np.linalg.norm(proj.reshape(-1, 2) - img, axis=1))
        if pos:
            out.append((np.concatenate(pos), np.concatenate(err)))
        else:
            out.append((np.zeros((0, 2)), np.zeros(0)))
    return out


def error_distribution(result: CalibrationResult, board: BoardSpec,
                       grid: tuple[int, int] = (5, 8)) -> dict[str, Any]:
    """The residuals over the image as a JSON-able document: ``grid`` (rows, cols of equal
    cells over the image), per camera ``rms_px`` (rows x cols, None where a cell has no corner),
    ``count`` (corners per cell), ``rms_all_px``, ``max_px`` and ``p95_px`` (px)."""
    w, h = result.calibration.image_size
    rows, cols = grid
    doc: dict[str, Any] = {"grid": [rows, cols], "image_size": [w, h]}
    for name, (pos, err) in zip(("left", "right"), corner_residuals(result, board), strict=True):
        if err.size == 0:
            doc[name] = {"rms_px": [[None] * cols for _ in range(rows)], "count": [[0] * cols] * rows,
                         "rms_all_px": None, "max_px": None, "p95_px": None}
            continue
        r = np.clip((pos[:, 1] * rows / h).astype(int), 0, rows - 1)
        q = np.clip((pos[:, 0] * cols / w).astype(int), 0, cols - 1)
        cell = r * cols + q
        n = np.bincount(cell, minlength=rows * cols)
        s2 = np.bincount(cell, weights=err ** 2, minlength=rows * cols)
        rms = np.where(n > 0, np.sqrt(s2 / np.maximum(n, 1)), np.nan).reshape(rows, cols)
        doc[name] = {
            "rms_px": [[None if not np.isfinite(v) else round(float(v), 4) for v in row] for row in rms],
            "count": n.reshape(rows, cols).astype(int).tolist(),
            "rms_all_px": round(float(np.sqrt(np.mean(err ** 2))), 4),
            "max_px": round(float(err.max()), 4),
            "p95_px": round(float(np.percentile(err, 95)), 4),
        }
    return doc
