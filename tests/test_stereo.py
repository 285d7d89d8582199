"""Stereo building blocks: rectification geometry, edge-aware remap and phase filter."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from scanner.errors import ParameterError
from scanner.stereo import (
    Rectification,
    remap_phase,
    remove_outliers,
    sg_coefficients,
    smooth_phase,
    smooth_phase_sg,
)
from scanner.stereo.rectify import source_rows
from tests.synth import small_rig


@pytest.fixture(scope="module")
def rect_and_calib():
    calib = small_rig()
    return Rectification.from_calibration(calib), calib


def test_rectified_positions_follow_the_lens_model(rect_and_calib) -> None:
    rect, calib = rect_and_calib
    rng = np.random.default_rng(0)
    X = np.stack([rng.uniform(-60, 60, 200), rng.uniform(-40, 40, 200), rng.uniform(300, 600, 200)], 1)
    uv1, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), calib.K1, calib.D1)
    uv1 = uv1.reshape(-1, 2)
    W, H = calib.image_size
    inside = (uv1[:, 0] > 1) & (uv1[:, 0] < W - 2) & (uv1[:, 1] > 1) & (uv1[:, 1] < H - 2)
    X, uv1 = X[inside], uv1[inside]
    # rectified coordinates of the 3D point (ideal pinhole after R1)
    Xr = X @ rect.R1.T
    ur = rect.f * Xr[:, 0] / Xr[:, 2] + rect.cx1
    vr = rect.f * Xr[:, 1] / Xr[:, 2] + rect.cy
    # the table holds integer pixels: compare at the nearest pixel with the local derivative
    u0 = np.rint(uv1[:, 0]).astype(int)
    v0 = np.rint(uv1[:, 1]).astype(int)
    du = rect.left_u[v0, u0 + 1] - rect.left_u[v0, u0]
    dv = rect.left_v[v0 + 1, u0] - rect.left_v[v0, u0]
    pred_u = rect.left_u[v0, u0] + du * (uv1[:, 0] - u0)
    pred_v = rect.left_v[v0, u0] + dv * (uv1[:, 1] - v0)
    assert np.abs(pred_u - ur).max() < 0.02
    assert np.abs(pred_v - vr).max() < 0.02
    # the right camera: the rectified map sends the point's rectified position to its pixel
    Xr2 = (X @ calib.R.T + calib.T) @ rect.R2.T
    u2 = rect.f * Xr2[:, 0] / Xr2[:, 2] + rect.cx2
    v2 = rect.f * Xr2[:, 1] / Xr2[:, 2] + rect.cy
    np.testing.assert_allclose(v2, vr, atol=1e-6)  # rows are epipolar lines
    uvr, _ = cv2.projectPoints(X, cv2.Rodrigues(calib.R)[0], calib.T, calib.K2, calib.D2)
    qx, qy = u2.astype(np.float32)[None], v2.astype(np.float32)[None]
    mx = cv2.remap(rect.right_map_x, qx, qy, cv2.INTER_LINEAR)
    my = cv2.remap(rect.right_map_y, qx, qy, cv2.INTER_LINEAR)
    assert np.abs(mx[0] - uvr[:, 0, 0]).max() < 0.05
    assert np.abs(my[0] - uvr[:, 0, 1]).max() < 0.05
    # disparity gives depth
    d = (ur - rect.cx1) - (u2 - rect.cx2)
    np.testing.assert_allclose(rect.f * rect.baseline_mm / d, Xr[:, 2], rtol=1e-9)


def test_remap_is_bilinear_and_never_blends_across_jumps() -> None:
    H, W = 20, 40
    ph = np.tile(np.arange(W, dtype=np.float32) * 0.3, (H, 1))
    ph[:, 25:] += 10.0  # an occlusion jump
    ph[5, 5] = np.nan
    mx = np.tile(np.arange(W, dtype=np.float32) + 0.25, (H, 1))
    my = np.tile((np.arange(H, dtype=np.float32) + 0.5)[:, None], (1, W))
    out = remap_phase(ph, mx, my, max_step_rad=1.0)
    np.testing.assert_allclose(out[10, 2:20], (np.arange(2, 20) + 0.25) * 0.3, rtol=1e-5)
    assert np.isnan(out[10, 24])  # the cell across the jump
    assert np.isnan(out[4, 4]) and np.isnan(out[5, 5]) and np.isnan(out[4, 5])
    assert not np.isnan(out[10, 26])
    with pytest.raises(ParameterError):
        remap_phase(ph.astype(np.float64), mx, my, 1.0)


def test_remap_skips_only_rows_whose_source_rows_are_empty() -> None:
    """With the source-row ranges (Rectification.source_rows), a rectified row is set NaN
    without a look at its pixels when its source rows hold no valid phase: the result equals
    the full per-pixel remap, also for maps with NaN / inf / out-of-image positions."""
    rs = np.random.RandomState(9)
    H, W, Hr, Wr = 60, 80, 47, 90
    skipped = 0
    for _ in range(40):
        ph = (np.arange(W)[None, :] * 0.4 + rs.normal(0, 0.01, (H, W))).astype(np.float32)
        ph[rs.rand(H) < 0.6] = np.nan  # empty source rows
        ph[rs.rand(H, W) < 0.2] = np.nan
        my = (rs.uniform(-5, H + 5) + rs.uniform(-3, 3) * np.linspace(-1, 1, Wr)[None, :]
              + np.arange(Hr)[:, None] * rs.uniform(0.5, 1.5)).astype(np.float32)
        mx = rs.uniform(-5, W + 5, (Hr, Wr)).astype(np.float32)
        my[rs.rand(Hr, Wr) < 0.05] = np.nan
        my[rs.rand(Hr, Wr) < 0.02] = np.inf
        rows = source_rows(my, H)
        assert rows.dtype == np.int32 and rows.min() >= 0 and rows.max() <= H - 1
        full = remap_phase(ph, mx, my, 1.0)
        np.testing.assert_array_equal(remap_phase(ph, mx, my, 1.0, rows=rows), full)
        empty = ~np.isfinite(ph).any(1)
        skipped += sum(bool(empty[r0:r1 + 1].all()) for r0, r1 in rows)
    assert skipped > 0  # the skip was exercised
    with pytest.raises(ParameterError):
        remap_phase(ph, mx, my, 1.0, rows=rows + H)


def test_smoothing_is_unbiased_on_ramps_and_cuts_noise() -> None:
    rng = np.random.default_rng(1)
    H, W = 60, 80
    yy, xx = np.mgrid[0:H, 0:W]
    ramp = (0.31 * xx + 0.02 * yy).astype(np.float32)
    np.testing.assert_allclose(smooth_phase(ramp, 2, 1.0)[5:-5, 5:-5], ramp[5:-5, 5:-5], atol=1e-4)
    noisy = (ramp + rng.normal(0, 0.02, ramp.shape)).astype(np.float32)
    sm = smooth_phase(noisy, 2, 1.0)
    assert np.std((sm - ramp)[5:-5, 5:-5]) < 0.25 * 0.02
    # at a jump the window is not clean: values there stay symmetric averages (no blending)
    step = ramp.copy()
    step[:, 40:] += 5.0
    out = smooth_phase(step, 2, 1.0)
    np.testing.assert_allclose(out[:, 38:42], step[:, 38:42], atol=1e-4)


def test_smoothing_bias_is_bounded_on_curved_phase() -> None:
    H, W = 30, 200
    x = np.arange(W, dtype=np.float64)
    curved = np.tile(0.3 * x + 0.004 * (x - 100) ** 2, (H, 1)).astype(np.float32)  # Phi_xx = 0.008
    box = smooth_phase(curved, 2, 5.0)  # no curvature gate: bias = Phi_xx * var(window) = 0.008 rad
    gated = smooth_phase(curved, 2, 5.0, kappa_rad=0.002)
    sl = (slice(5, -5), slice(5, -5))
    assert np.abs(box - curved)[sl].mean() == pytest.approx(0.008, rel=0.05)
    assert np.abs(gated - curved)[sl].max() < 0.004  # falls back to the 3-mean (bias 2/3 * 0.004)


def test_sg_filter_is_exact_on_curved_phase_and_matches_a_numpy_convolution() -> None:
    rng = np.random.default_rng(3)
    H, W = 60, 90
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    # a convex surface's phase: quadratic + cubic terms and a cross term (exact for the SG fit)
    f = (0.3 * xx + 0.2 * yy + 0.004 * (xx - 45) ** 2 + 0.003 * (yy - 30) ** 2
         + 0.002 * (xx - 45) * (yy - 30) + 1e-5 * (xx - 45) ** 3).astype(np.float32)
    out = smooth_phase_sg(f, 6, 1.5)
    sl = (slice(6, -6), slice(6, -6))
    assert np.abs(out - f)[sl].max() < 2e-5  # the 5 x 5 box is off by Phi_xx + Phi_yy = 0.014 rad here
    assert np.abs(smooth_phase(f, 2, 1.5) - f)[sl].mean() > 0.01
    # numpy reference on noisy data in the clean interior: separable convolution with the weights
    noisy = (f + rng.normal(0, 0.02, f.shape)).astype(np.float32)
    c = sg_coefficients(6)[6]
    w = np.r_[c[:0:-1], c]
    ref = np.apply_along_axis(lambda r: np.convolve(r, w, "same"), 1, noisy.astype(np.float64))
    ref = np.apply_along_axis(lambda r: np.convolve(r, w, "same"), 0, ref)
    sm = smooth_phase_sg(noisy, 6, 1.5)
    inner = (slice(12, -12), slice(12, -12))
    np.testing.assert_allclose(sm[inner], ref[inner], atol=2e-4)
    # noise: a 13-tap fit passes 0.175 of the white-noise variance per axis: 2-D std 0.175 sigma
    assert np.std((sm - f)[inner]) < 0.2 * 0.02


def test_sg_filter_never_blends_across_jumps_or_kinks() -> None:
    H, W = 20, 120
    x = np.arange(W, dtype=np.float64)
    ramp = np.tile(0.3 * x, (H, 1)).astype(np.float32)
    step = ramp.copy()
    step[:, 60:] += 5.0  # a jump larger than tau: windows stop at it
    out = smooth_phase_sg(step, 8, 1.0)
    np.testing.assert_allclose(out[:, 50:70], step[:, 50:70], atol=1e-4)
    # a kink (two slopes, like a mixed silhouette pixel strip): the gate falls back to the 3-mean
    kink = np.tile(np.where(x < 60, 0.3 * x, 18.0 + 0.9 * (x - 60)), (H, 1)).astype(np.float32)
    free = smooth_phase_sg(kink, 8, 5.0)
    gated = smooth_phase_sg(kink, 8, 5.0, kappa_rad=0.01)
    assert np.abs(free - kink)[:, 55:65].max() > 0.1
    assert np.abs(gated - kink)[:, 52:68].max() <= 0.6 / 3 + 1e-4  # 3-mean at the corner only
    # a step between two rows under tau (a fold seen steeply, as under a lip or a chin): the
    # vertical pass keeps the rows at the step (the 3-mean would be off by a third of the step)
    # and, with the step gate off, takes the 3-mean there as before
    fold = np.tile(0.3 * x[:60], (40, 1)).astype(np.float32)
    fold[20:] += 0.5
    kept = smooth_phase_sg(fold, 8, 1.0, kappa_rad=0.01)
    np.testing.assert_allclose(kept[18:22], fold[18:22], atol=1e-4)
    mixed = smooth_phase_sg(fold, 8, 1.0, kappa_rad=0.01, step_gate_v=np.inf)
    np.testing.assert_allclose(np.abs(mixed - fold)[19:21], 0.5 / 3, atol=1e-4)
    # the same along a row (a step in x under tau): the horizontal pass's gate keeps it
    xfold = np.tile(0.3 * x[:120] + np.where(x[:120] >= 60, 0.8, 0.0), (20, 1)).astype(np.float32)
    np.testing.assert_allclose(smooth_phase_sg(xfold, 8, 1.5, kappa_rad=0.01)[:, 58:62], xfold[:, 58:62],
                               atol=1e-4)
    xmixed = smooth_phase_sg(xfold, 8, 1.5, kappa_rad=0.01, step_gate_h=np.inf)
    np.testing.assert_allclose(np.abs(xmixed - xfold)[:, 59:61], 0.8 / 3, atol=1e-4)
    # a step under the gates' floor (rad) is left to the 3-mean, however small the kink gate
    small = np.tile(0.3 * x[:60], (40, 1)).astype(np.float32)
    small[20:] += 0.1  # 3-mean off by 0.033 rad < STEP_FLOOR_V_RAD
    np.testing.assert_allclose(np.abs(smooth_phase_sg(small, 8, 1.0, kappa_rad=0.001) - small)[19:21],
                               0.1 / 3, atol=1e-4)
    # on smooth (noisy) phase the step gates change nothing
    rng = np.random.default_rng(5)
    smooth = (fold[:20] + rng.normal(0, 0.01, fold[:20].shape)).astype(np.float32)
    np.testing.assert_array_equal(smooth_phase_sg(smooth, 8, 1.0, kappa_rad=0.05),
                                  smooth_phase_sg(smooth, 8, 1.0, kappa_rad=0.05, step_gate_h=np.inf,
                                                  step_gate_v=np.inf))
    # NaN stays NaN and invalid neighbours shrink the window instead of poisoning it
    holes = ramp.copy()
    holes[10, 30] = np.nan
    o = smooth_phase_sg(holes, 8, 1.0)
    assert np.isnan(o[10, 30])
    np.testing.assert_allclose(o[10, 25:30], ramp[10, 25:30], atol=1e-4)


def test_outlier_removal_drops_isolated_points() -> None:
    pts = np.full((20, 20, 3), np.nan, np.float32)
    pts[5:15, 5:15] = (0.0, 0.0, 400.0)
    pts[10, 10, 2] = 420.0  # a spike
    pts[2, 2] = (0, 0, 400.0)  # isolated
    keep = remove_outliers(pts, 1, 1.5, 3)
    assert not keep[10, 10] and not keep[2, 2]
    assert keep[6, 6] and keep[5, 5]  # a corner has 3 supporting neighbours
    assert not keep[0, 0]


def test_rectification_rejects_vertical_rigs() -> None:
    from dataclasses import replace

    calib = small_rig()
    R = cv2.Rodrigues(np.array([0.0, 0.0, math.pi / 2]))[0] @ calib.R
    with pytest.raises(Exception, match=r"right|baseline"):
        Rectification.from_calibration(replace(calib, R=R, T=np.array([0.0, -60.0, 0.0])))


def _ref_sg_pass(img: np.ndarray, R: int, tau: np.float32, kappa: float, A: np.ndarray,
                 B: np.ndarray) -> np.ndarray:
    """One pass (along axis 1) of the growing-window SG rule, tap by tap in float32 numpy: the
    window of a pixel grows while both new steps are <= tau and stays stopped after."""
    H, W = img.shape
    x = np.arange(W)
    pad = np.full((H, W + 2 * R + 2), np.nan, np.float32)
    pad[:, R + 1:R + 1 + W] = img

    def at(off: int) -> np.ndarray:
        return pad[:, R + 1 + off:R + 1 + off + W]

    c = img
    alive = np.isfinite(c)
    s0 = np.zeros_like(c)
    s2 = np.zeros_like(c)
    acc1 = np.zeros_like(c)
    m = np.zeros(c.shape, np.int64)
    zero = np.float32(0)
    for k in range(1, R + 1):
        a, b, a1, b1 = at(-k), at(k), at(-k + 1), at(k - 1)
        with np.errstate(invalid="ignore"):
            alive &= (x >= k) & (x < W - k) & (np.abs(a - a1) <= tau) & (np.abs(b - b1) <= tau)
        d = np.where(alive, (a - c) + (b - c), zero)
        s0 = s0 + d
        s2 = s2 + np.float32(k * k) * d
        m += alive
        if k == 1:
            acc1 = s0.copy()
    acc = A[m] * s0 - B[m] * s2
    m3 = acc1 * np.float32(1.0 / 3.0)
    kink = (m >= 2) & (np.abs(acc - m3).astype(np.float64) > kappa)
    return c + np.where(kink, m3, acc)


@pytest.mark.parametrize("radius", [3, 4, 8, 9])
def test_sg_filter_is_the_growing_window_rule_bit_for_bit(radius) -> None:
    """The kernel (four taps per pass over a row where the window allows, single taps near the
    borders) equals the rule evaluated tap by tap in numpy, on phase with holes, a jump, NaN
    borders and noise, rows and columns near the image edge included."""
    from scanner.stereo.phase_filter import _sg_ab

    rng = np.random.default_rng(7)
    H, W = 47, 83
    yy, xx = np.mgrid[0:H, 0:W]
    f = (0.3 * xx + 0.1 * yy + 0.002 * (xx - 40) ** 2 + rng.normal(0, 0.02, (H, W))).astype(np.float32)
    f[10:16, 30:41] = np.nan
    f[:, :3] = np.nan
    f[30:, 60:] += 2.5  # a jump > tau
    f[rng.random((H, W)) < 0.02] = np.nan
    A, B = _sg_ab(radius)
    for kappa in (1e9, 0.03):
        got = smooth_phase_sg(f, radius, 1.0, kappa)
        h = _ref_sg_pass(f, radius, np.float32(1.0), kappa, A, B)
        ref = _ref_sg_pass(np.ascontiguousarray(h.T), radius, np.float32(1.0), kappa, A, B).T
        assert np.isfinite(got).sum() > 0.8 * H * W
        assert got.tobytes() == np.ascontiguousarray(ref).tobytes()
