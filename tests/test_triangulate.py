"""The triangulation's trinocular check (scanner.stereo.triangulate) against OpenCV's projector
model: a point is kept exactly where its projector x (cv2.projectPoints) lies within the
tolerance of the x its phase names; the points themselves do not depend on the check."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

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


@pytest.mark.parametrize("unmatched", [0.05, 0.7])  # the dense rows' kernel, the sparse rows' one
def test_the_lr_residual_is_the_nan_aware_bilinear_back_match_bit_for_bit(unmatched) -> None:
    """The LR check's back-match: the right-to-left disparity map ``dR`` read bilinearly at each
    pixel's right position (rectified v from the left pixel), a NaN sample or a zero weight left
    out, none where the weight that counts is under 0.5 or the cell leaves the image; the
    residual is |back-match - disparity| within the tolerance.  A numpy reference in the same
    order of float64 operations gives the kernel's residuals bit for bit."""
    calib = small_rig()
    rect = Rectification.from_calibration(calib)
    H, W = rect.left_u.shape
    rng = np.random.default_rng(9)
    d = rng.uniform(60.0, 140.0, (H, W))
    xr = (rect.left_u - (rect.cx1 - rect.cx2) - d).astype(np.float32)
    xr[rng.random((H, W)) < unmatched] = np.nan
    xr[3, :10] = -4.0  # left of the right image
    xr[5, -10:] = 1e6  # right of it
    Wr, Hr = rect.rect_size_right
    dR = (rng.uniform(60.0, 140.0, (Hr, Wr))).astype(np.float32)
    dR[rng.random((Hr, Wr)) < 0.15] = np.nan
    dR[::13] = np.nan  # whole rows: cells whose valid weight falls under 0.5
    tol = 30.0
    _, resid = triangulate(xr, rect, dR, tol, 1.0, 1e5)
    # reference
    xs = xr.astype(np.float64)
    vr = rect.left_v
    with np.errstate(invalid="ignore"):
        fi, fj = np.floor(xs), np.floor(vr)
        ok = (fi >= 0) & (fi + 1 < Wr) & (fj >= 0) & (fj + 1 < Hr)
    i0 = np.where(ok, fi, 0).astype(np.int64)
    j0 = np.where(ok, fj, 0).astype(np.int64)
    fx, fy = xs - i0, vr - j0
    sw = np.zeros((H, W))
    sd = np.zeros((H, W))
    for jj, ii in ((0, 0), (0, 1), (1, 0), (1, 1)):
        w = (fx if ii else 1.0 - fx) * (fy if jj else 1.0 - fy)
        q = dR[j0 + jj, i0 + ii].astype(np.float64)
        use = ok & ~np.isnan(q) & (w > 0)
        sw = sw + np.where(use, w, 0.0)
        sd = sd + np.where(use, w * q, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        bm = np.where(ok & (sw >= 0.5), sd / sw, np.nan)
        disp = (rect.left_u - rect.cx1) - (xs - rect.cx2)
        r = np.abs(bm - disp)
        ref = np.where(r <= tol, r.astype(np.float32), np.float32(np.nan))
    assert np.isfinite(ref).mean() > 0.3 * (1 - unmatched) and np.isnan(ref).mean() > 0.1
    assert resid.tobytes() == ref.astype(np.float32).tobytes()
