"""The triangulation's trinocular check (scanner.stereo.triangulate) against OpenCV's projector
model: a point is kept exactly where its projector x (cv2.projectPoints) lies within the
tolerance of the x its phase names; the points themselves do not depend on the check."""

from __future__ import annotations

import math

import cv2
import numpy as np

from scanner.stereo import Rectification
from scanner.stereo.triangulate import ProjectorCheck, triangulate
from tests.synth import small_rig


def test_the_projector_check_keeps_the_points_on_their_stripe() -> None:
    calib = small_rig()
    assert calib.projector is not None
    rect = Rectification.from_calibration(calib)
    H, W = rect.left_u.shape
    rng = np.random.default_rng(5)
    d = rng.uniform(60.0, 140.0, (H, W))  # disparity (px): points about 250-600 mm away
    xr = (rect.left_u - (rect.cx1 - rect.cx2) - d).astype(np.float32)
    xr[rng.random((H, W)) < 0.05] = np.nan
    spans = np.zeros((H, 2), np.int32)
    spans[:, 1] = W
    spans[7] = (30, W - 40)  # a row whose ends hold no match
    xr[7, :30] = np.nan
    xr[7, W - 40:] = np.nan
    dR = np.zeros((1, 1), np.float32)
    plain, _ = triangulate(xr, rect, dR, 0.0, 1.0, 5000.0, spans=spans)
    have = np.isfinite(plain[..., 0])
    assert have.mean() > 0.9
    # the projector x of every point by OpenCV's model, then a decoded phase that names it give
    # or take up to twice the tolerance: about half the points are off their stripe
    pc = ProjectorCheck.from_calibration(calib, 16.0, 0.0, 1.5)
    assert pc is not None
    P = calib.projector
    X = plain[have].astype(np.float64)
    rv, _ = cv2.Rodrigues(np.asarray(P.R, np.float64))
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rv, np.asarray(P.T, np.float64), P.K, P.D)
    xe = uv[:, 0, 0] + 0.5
    off = rng.uniform(-3.0, 3.0, len(xe))
    phase = np.full((H, W), np.nan, np.float32)
    phase[have] = ((xe + off - pc.phase_origin) / pc.phase_scale).astype(np.float32)
    xd = phase[have].astype(np.float64) * pc.phase_scale + pc.phase_origin
    err = np.abs(xe - xd)
    pts, resid = triangulate(xr, rect, dR, 0.0, 1.0, 5000.0, phase=phase, projector=pc, spans=spans)
    kept = np.isfinite(pts[..., 0])
    assert not (kept & ~have).any()
    # the kernel projects the float64 point before it is stored in float32: leave out the points
    # within 1e-3 px of the tolerance
    sure = np.abs(err - pc.tolerance_px) > 1e-3
    assert np.array_equal(kept[have][sure], (err <= pc.tolerance_px)[sure])
    assert 0.3 < kept[have].mean() < 0.7
    assert np.array_equal(pts[kept], plain[kept])  # a kept point is the point
    assert np.all(np.isnan(pts[~kept]))
    assert np.all(resid[have] == 0.0) and np.all(np.isnan(resid[~have]))
    assert math.isclose(float(np.nanmax(np.abs(err[kept[have]]))), pc.tolerance_px, abs_tol=0.05)
