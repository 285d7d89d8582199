"""Stereo from unwrapped phase: rectification, sub-pixel phase matching, triangulation.

Frames and units.  The calibration maps the left camera to the right one with
``x_right = R x_left + T`` (mm).  Rectification (``cv2.stereoRectify``) rotates both cameras by
``R1`` / ``R2`` into a common frame whose rows are epipolar lines; it is used for *searching*
only.  Points are reported in the LEFT camera's optical frame and for the ORIGINAL (distorted)
left pixel grid: every valid left pixel (u, v) gets the point on its own viewing ray, so a cloud
is a per-pixel depth map of the left image, which is what ground truth and consumers index by.

Pipeline (all numba kernels, parallel over rows, GIL released):

1. :func:`smooth_phase` - optional separable box filter of the unwrapped phase that only
   averages full, jump-free windows (symmetric windows keep it unbiased on linear ramps).
2. :func:`remap_phase` - the right camera's unwrapped phase resampled onto its rectified grid
   by bilinear interpolation that never blends across invalid pixels or phase jumps.
3. :func:`match_left` - for each left pixel, its rectified position ``(ur, vr)`` (exact, through
   the lens model) and phase ``p``; on the right rectified image at height ``vr`` (bilinear
   between rows) the sub-pixel ``xr`` where the phase crosses ``p`` is found by walking from
   the neighbour's disparity (phase is monotonic along a row on smooth surfaces) or, failing
   that, by a scan over the allowed disparity range that takes the unique crossing.
4. Left-right consistency: the right rectified pixels are matched back into the left
   rectified phase (:func:`match_rows`); a left match whose back-match disagrees by more than
   ``lr_tolerance_px`` is an occlusion or a false match and is dropped.
5. :func:`triangulate` - depth from disparity in the rectified frame, point along the left
   pixel's ray in the left camera frame.
6. :func:`remove_outliers` - points without enough neighbours at a consistent depth go.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from scanner.calib import StereoCalibration
from scanner.errors import CalibrationError, ParameterError

__all__ = [
    "ProjectorCheck",
    "Rectification",
    "compact",
    "match_left",
    "match_rows",
    "reject_grazing",
    "remap_phase",
    "remove_outliers",
    "sg_coefficients",
    "smooth_phase",
    "smooth_phase_sg",
    "triangulate",
]

log = logging.getLogger("scanner.stereo")

_CRIT = (3, 200, 1e-12)  # cv2.TERM_CRITERIA_COUNT | EPS

#: kernels run serial, vectorisable loops over row bands; the bands are spread over numba's
#: threads (coarse grain keeps scheduling overhead low on small shared machines)
NCHUNKS = 8

#: how far (px) the matcher may extrapolate the phase past the last valid sample of a row
EDGE_PX = 1.0


def _undistort(pts: np.ndarray, K: np.ndarray, D: np.ndarray, R: np.ndarray | None = None,
               P: np.ndarray | None = None) -> np.ndarray:
    import cv2

    src = np.ascontiguousarray(pts.reshape(-1, 1, 2), np.float64)
    out = cv2.undistortPoints(src, K, D, None, R, P, _CRIT)
    return out.reshape(pts.shape)


@dataclass
class Rectification:
    """Rectification of a stereo calibration (computed once per calibration).

    Rectified cameras share focal length ``f`` (px) and row centre ``cy``; ``cx1`` / ``cx2``
    are chosen so each rectified image holds its whole original image.  Disparity
    ``d = (u1 - cx1) - (u2 - cx2) = f * baseline / Z_rect``.

    ``left_u`` / ``left_v``: (H, W) float64 rectified position of every original left pixel;
    ``right_map_x`` / ``right_map_y`` (and ``left_map_*``): float32 maps from the rectified grids
    to original pixel coordinates (``cv2.initUndistortRectifyMap``); ``R1``: left camera ->
    rectified frame rotation.
    """

    image_size: tuple[int, int]
    R1: np.ndarray
    R2: np.ndarray
    f: float
    cy: float
    cx1: float
    cx2: float
    baseline_mm: float
    rect_size_left: tuple[int, int]
    rect_size_right: tuple[int, int]
    left_u: np.ndarray
    left_v: np.ndarray
    left_map_x: np.ndarray
    left_map_y: np.ndarray
    right_map_x: np.ndarray
    right_map_y: np.ndarray

    @classmethod
    def from_calibration(cls, calib: StereoCalibration, *, margin_px: int = 2) -> Rectification:
        import cv2

        W, H = calib.image_size
        R1, R2, P1, P2, _Q, _r1, _r2 = cv2.stereoRectify(
            calib.K1, calib.D1, calib.K2, calib.D2, (W, H), calib.R, calib.T.reshape(3, 1),
            flags=0, alpha=-1)
        f = float(P1[0, 0])
        if not (math.isfinite(f) and f > 0):
            raise CalibrationError("stereo rectification failed (focal length not finite)")
        # rectified frame: right camera centre on the -x... compute baseline from P2
        tx = float(P2[0, 3]) / float(P2[0, 0])
        baseline = -tx
        if abs(abs(baseline) - calib.baseline_mm) > 0.01 * calib.baseline_mm + 1e-6:
            raise CalibrationError(
                f"rectification baseline {baseline:.3f} mm disagrees with |T| = {calib.baseline_mm:.3f} mm "
                "(is the calibration vertical?)")
        if baseline <= 0:
            raise CalibrationError("the right camera is not to the right of the left one (T_x >= 0)")
        # bounding boxes of the originals in rectified coordinates (P with cx = cy = 0)
        P0 = np.array([[f, 0, 0], [0, f, 0], [0, 0, 1]], np.float64)
        n = 64
        us = np.linspace(0, W - 1, n)
        vs = np.linspace(0, H - 1, n)
        border = np.concatenate([np.stack([us, np.zeros(n)], 1), np.stack([us, np.full(n, H - 1.0)], 1),
                                 np.stack([np.zeros(n), vs], 1), np.stack([np.full(n, W - 1.0), vs], 1)])
        b1 = _undistort(border, calib.K1, calib.D1, R1, P0)
        b2 = _undistort(border, calib.K2, calib.D2, R2, P0)
        ymin = math.floor(min(b1[:, 1].min(), b2[:, 1].min())) - margin_px
        ymax = math.ceil(max(b1[:, 1].max(), b2[:, 1].max())) + margin_px
        x1min, x1max = math.floor(b1[:, 0].min()) - margin_px, math.ceil(b1[:, 0].max()) + margin_px
        x2min, x2max = math.floor(b2[:, 0].min()) - margin_px, math.ceil(b2[:, 0].max()) + margin_px
        cy = -float(ymin)
        cx1 = -float(x1min)
        cx2 = -float(x2min)
        Hr = int(ymax - ymin + 1)
        W1, W2 = int(x1max - x1min + 1), int(x2max - x2min + 1)
        if not (0 < Hr <= 4 * H and 0 < W1 <= 4 * W and 0 < W2 <= 4 * W):
            raise CalibrationError(f"rectified images would be {W1}/{W2}x{Hr} px: calibration implausible")
        P1n = np.array([[f, 0, cx1, 0], [0, f, cy, 0], [0, 0, 1, 0]], np.float64)
        P2n = np.array([[f, 0, cx2, 0], [0, f, cy, 0], [0, 0, 1, 0]], np.float64)
        m1x, m1y = cv2.initUndistortRectifyMap(calib.K1, calib.D1, R1, P1n, (W1, Hr), cv2.CV_32FC1)
        m2x, m2y = cv2.initUndistortRectifyMap(calib.K2, calib.D2, R2, P2n, (W2, Hr), cv2.CV_32FC1)
        uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        lr = _undistort(np.stack([uu, vv], -1), calib.K1, calib.D1, R1, P1n[:, :3])
        return cls((W, H), R1, R2, f, cy, cx1, cx2, baseline, (W1, Hr), (W2, Hr),
                   np.ascontiguousarray(lr[..., 0]), np.ascontiguousarray(lr[..., 1]),
                   m1x, m1y, m2x, m2y)

    def disparity_range(self, z_min_mm: float, z_max_mm: float) -> tuple[float, float]:
        """Disparity (px) for the working range ``[z_min, z_max]`` (mm, rectified depth)."""
        return self.f * self.baseline_mm / z_max_mm, self.f * self.baseline_mm / z_min_mm


# --------------------------------------------------------------------------------------------
# kernels


@njit(cache=True, nogil=True)
def _smooth_h_rows(phase, r, tau, kappa, out, y0, y1):  # pragma: no cover - numba
    _H, W = phase.shape
    n = 2 * r + 1
    s = np.empty(W, np.float32)
    s1 = np.empty(W, np.float32)
    bad = np.empty(W, np.bool_)
    bad1 = np.empty(W, np.bool_)
    for y in range(y0, y1):
        row = phase[y]
        for x in range(W):
            s[x] = 0.0
            s1[x] = 0.0
            bad[x] = x < r or x >= W - r
            bad1[x] = x < 1 or x >= W - 1
        for k in range(-r, r + 1):
            lim = tau * abs(k)
            lo = max(0, -k)
            hi = min(W, W - k)
            for x in range(lo, hi):
                q = row[x + k]
                b = not (abs(q - row[x]) <= lim)  # NaN compares false -> bad
                s[x] += q
                bad[x] |= b
                if k >= -1 and k <= 1:
                    s1[x] += q
                    bad1[x] |= b
        o = out[y]
        for x in range(W):
            m1 = s1[x] / 3.0
            if not bad[x] and abs(s[x] / n - m1) <= kappa:
                o[x] = s[x] / n
            elif not bad1[x]:
                o[x] = m1
            else:
                o[x] = np.nan


@njit(cache=True, nogil=True)
def _smooth_v_rows(phase, hs, r, tau, kappa, out, y0, y1):  # pragma: no cover - numba
    H, W = phase.shape
    n = 2 * r + 1
    s = np.empty(W, np.float32)
    s1 = np.empty(W, np.float32)
    bad = np.empty(W, np.bool_)
    bad1 = np.empty(W, np.bool_)
    for y in range(y0, y1):
        h = hs[y]
        for x in range(W):
            s[x] = 0.0
            s1[x] = 0.0
            bad[x] = y < r or y >= H - r
            bad1[x] = y < 1 or y >= H - 1
        for k in range(-r, r + 1):
            yy = y + k
            if yy < 0 or yy >= H:
                continue
            lim = tau * abs(k)
            q = hs[yy]
            for x in range(W):
                b = not (abs(q[x] - h[x]) <= lim)
                s[x] += q[x]
                bad[x] |= b
                if k >= -1 and k <= 1:
                    s1[x] += q[x]
                    bad1[x] |= b
        o = out[y]
        p = phase[y]
        for x in range(W):
            m1 = s1[x] / 3.0
            # full clean window with little curvature -> 2D mean; else the 3-mean; else the
            # horizontal mean; else the raw value (every choice is a symmetric average)
            if not bad[x] and abs(s[x] / n - m1) <= kappa:
                o[x] = s[x] / n
            elif not bad1[x]:
                o[x] = m1
            elif not np.isnan(h[x]):
                o[x] = h[x]
            else:
                o[x] = p[x]


@njit(cache=True, nogil=True, inline="always")
def _pick5(q0, q1, c, q3, q4, tau, kappa, nanv):  # pragma: no cover - numba
    """5-tap clean-window choice of the r = 2 filter (see :func:`smooth_phase`)."""
    ok1 = abs(q1 - c) <= tau and abs(q3 - c) <= tau
    ok2 = ok1 and abs(q0 - c) <= 2 * tau and abs(q4 - c) <= 2 * tau
    m1 = (q1 + c + q3) * np.float32(1.0 / 3.0)
    m2 = (q0 + q1 + c + q3 + q4) * np.float32(0.2)
    if ok2 and abs(m2 - m1) <= kappa:
        return m2
    if ok1:
        return m1
    return nanv


@njit(cache=True, nogil=True)
def _smooth_h_rows_r2(phase, tau, kappa, out, y0, y1):  # pragma: no cover - numba
    W = phase.shape[1]
    nan = np.float32(np.nan)
    for y in range(y0, y1):
        row = phase[y]
        o = out[y]
        o[0] = nan
        o[1] = nan
        o[W - 2] = nan
        o[W - 1] = nan
        for x in range(2, W - 2):
            c = row[x]
            if c != c:
                o[x] = nan
                continue
            o[x] = _pick5(row[x - 2], row[x - 1], c, row[x + 1], row[x + 2], tau, kappa, nan)


@njit(cache=True, nogil=True)
def _smooth_v_rows_r2(phase, hs, tau, kappa, out, y0, y1):  # pragma: no cover - numba
    H, W = phase.shape
    for y in range(y0, y1):
        o = out[y]
        p = phase[y]
        h = hs[y]
        if y < 2 or y >= H - 2:
            for x in range(W):
                o[x] = h[x] if h[x] == h[x] else p[x]
            continue
        a = hs[y - 2]
        b = hs[y - 1]
        d = hs[y + 1]
        e = hs[y + 2]
        for x in range(W):
            c = h[x]
            if c != c:
                o[x] = p[x]  # horizontal window not clean: raw value (NaN stays NaN)
                continue
            o[x] = _pick5(a[x], b[x], c, d[x], e[x], tau, kappa, c)


@njit(cache=True, nogil=True, parallel=True)
def _smooth_par(phase, r, tau, kappa, hs, out, nchunks):  # pragma: no cover - numba
    H = phase.shape[0]
    for c in prange(nchunks):
        if r == 2:
            _smooth_h_rows_r2(phase, tau, kappa, hs, c * H // nchunks, (c + 1) * H // nchunks)
        else:
            _smooth_h_rows(phase, r, tau, kappa, hs, c * H // nchunks, (c + 1) * H // nchunks)
    for c in prange(nchunks):
        if r == 2:
            _smooth_v_rows_r2(phase, hs, tau, kappa, out, c * H // nchunks, (c + 1) * H // nchunks)
        else:
            _smooth_v_rows(phase, hs, r, tau, kappa, out, c * H // nchunks, (c + 1) * H // nchunks)


def smooth_phase(phase: np.ndarray, radius: int, tau_rad: float = 1.5,
                 kappa_rad: float = 1e9) -> np.ndarray:
    """Separable box filter of unwrapped phase over clean (valid, jump-free), nearly linear windows.

    Each pass (horizontal, then vertical) uses the (2r+1) mean where the window is clean and
    differs from the 3-mean by at most ``kappa_rad`` (i.e. the phase is close to linear there:
    for a quadratic the difference is (r(r+1) - 2) / 6 times the second difference, so this
    bounds the filter's bias on curved surfaces and silhouettes), else the 3-mean, else the
    raw value.  Every output is a symmetric average, unbiased on locally linear phase.
    ``tau_rad``: largest phase step (rad per pixel of distance) accepted inside a window.
    ``phase``: float32 (H, W), NaN = invalid.
    """
    _check_map("phase", phase)
    if radius <= 0:
        return phase
    hs = np.empty_like(phase)
    out = np.empty_like(phase)
    _smooth_par(phase, int(radius), float(tau_rad), float(kappa_rad), hs, out, NCHUNKS)
    return out


def sg_coefficients(max_radius: int) -> np.ndarray:
    """Quadratic (= cubic, the window being symmetric) Savitzky-Golay smoothing weights.

    Row ``m`` holds the weights of the taps ``k = 0..m`` of the (2m+1)-tap least-squares
    quadratic fit evaluated at its centre (``w_-k = w_k``); row 1 is the 3-mean (a quadratic
    through 3 points would be the identity), row 0 the identity.  float32 (R+1, R+1).
    """
    R = int(max_radius)
    c = np.zeros((R + 1, R + 1), np.float64)
    c[0, 0] = 1.0
    if R >= 1:
        c[1, :2] = 1.0 / 3.0
    for m in range(2, R + 1):
        k = np.arange(m + 1, dtype=np.float64)
        den = (2 * m + 1) * (4 * m * m + 4 * m - 3)
        c[m, : m + 1] = (3.0 * (3 * m * m + 3 * m - 1) - 15.0 * k * k) / den
    return c.astype(np.float32)


def _sg_ab(max_radius: int) -> tuple[np.ndarray, np.ndarray]:
    """``A_m, B_m`` (float32, m = 0..R) with the SG tap weight ``w_k = A_m - B_m k^2`` (k >= 1)."""
    R = int(max_radius)
    A = np.zeros(R + 1, np.float32)
    B = np.zeros(R + 1, np.float32)
    if R >= 1:
        A[1] = 1.0 / 3.0
    for m in range(2, R + 1):
        den = (2 * m + 1) * (4 * m * m + 4 * m - 3)
        A[m] = 3.0 * (3 * m * m + 3 * m - 1) / den
        B[m] = 15.0 / den
    return A, B


@njit(cache=True, nogil=True, inline="always")
def _sg_value(acc1, acc, m, kappa):  # pragma: no cover - numba
    """The SG offset ``acc`` unless the window is >= 5 taps and it differs from the 3-mean
    offset ``acc1 / 3`` by more than ``kappa`` (a kink, not a smooth curve), then the 3-mean."""
    m3 = acc1 * np.float32(1.0 / 3.0)
    if m >= 2 and abs(acc - m3) > kappa:
        return m3
    return acc


@njit(cache=True, nogil=True)
def _sg_h_rows(phase, R, tau, kappa, A, B, out, y0, y1):  # pragma: no cover - numba
    """Horizontal SG pass (see :func:`smooth_phase_sg`): the window grows one tap per side
    while both new steps are <= tau (NaN fails); weights ``A_m - B_m k^2`` (k >= 1)."""
    W = phase.shape[1]
    for y in range(y0, y1):
        row = phase[y]
        o = out[y]
        for x in range(W):
            c = row[x]
            if c != c:
                o[x] = c
                continue
            m = 0
            s0 = np.float32(0.0)
            s2 = np.float32(0.0)
            acc1 = np.float32(0.0)
            while m < R and x - m - 1 >= 0 and x + m + 1 < W:
                a = row[x - m - 1]
                b = row[x + m + 1]
                if not (abs(a - row[x - m]) <= tau and abs(b - row[x + m]) <= tau):
                    break
                m += 1
                d = (a - c) + (b - c)
                s0 += d
                s2 += np.float32(m * m) * d
                if m == 1:
                    acc1 = d
            o[x] = c + _sg_value(acc1, A[m] * s0 - B[m] * s2, m, kappa)


@njit(cache=True, nogil=True)
def _sg_v_rows(hs, R, tau, kappa, A, B, out, y0, y1):  # pragma: no cover - numba
    """Vertical SG pass over the horizontal result ``hs`` (same rules)."""
    H, W = hs.shape
    for y in range(y0, y1):
        o = out[y]
        h = hs[y]
        for x in range(W):
            c = h[x]
            if c != c:
                o[x] = c
                continue
            m = 0
            s0 = np.float32(0.0)
            s2 = np.float32(0.0)
            acc1 = np.float32(0.0)
            while m < R and y - m - 1 >= 0 and y + m + 1 < H:
                a = hs[y - m - 1, x]
                b = hs[y + m + 1, x]
                if not (abs(a - hs[y - m, x]) <= tau and abs(b - hs[y + m, x]) <= tau):
                    break
                m += 1
                d = (a - c) + (b - c)
                s0 += d
                s2 += np.float32(m * m) * d
                if m == 1:
                    acc1 = d
            o[x] = c + _sg_value(acc1, A[m] * s0 - B[m] * s2, m, kappa)


@njit(cache=True, nogil=True, parallel=True)
def _sg_par(phase, R, tau, kappa, A, B, hs, out, nchunks):  # pragma: no cover - numba
    H = phase.shape[0]
    for c in prange(nchunks):
        _sg_h_rows(phase, R, tau, kappa, A, B, hs, c * H // nchunks, (c + 1) * H // nchunks)
    for c in prange(nchunks):
        _sg_v_rows(hs, R, tau, kappa, A, B, out, c * H // nchunks, (c + 1) * H // nchunks)


def smooth_phase_sg(phase: np.ndarray, radius: int, tau_rad: float = 1.5,
                    kappa_rad: float = 1e9) -> np.ndarray:
    """Separable quadratic Savitzky-Golay filter of unwrapped phase over clean windows.

    Each pass (horizontal, then vertical) fits a quadratic by least squares to the largest
    symmetric window of at most ``2 radius + 1`` taps that is valid and jump-free (every step
    between neighbours <= ``tau_rad``) and takes its centre value; a 3-tap window gives the
    3-mean, none the raw value.  Exact on phase that is locally a cubic in each axis, so a
    curved surface is not pulled inward or outward (a box mean is biased by
    ``Phi_xx * r (r + 1) / 6``).  Noise (std per axis): an 11-tap fit passes 0.46 of white
    noise (a 5-tap box 0.45), 17 taps 0.36, so 17 x 17 is 1.5x quieter than the 5 x 5 box
    without its curvature bias.  Kink gate: where a (>= 5-tap) fit differs from the 3-mean by
    more than ``kappa_rad`` (a crease or a mixed-pixel strip at a silhouette, where a smooth fit
    would spread the error), the 3-mean is used.  ``phase``: float32 (H, W), NaN = invalid.
    """
    _check_map("phase", phase)
    if radius <= 0:
        return phase
    A, B = _sg_ab(int(radius))
    hs = np.empty_like(phase)
    out = np.empty_like(phase)
    _sg_par(phase, int(radius), float(tau_rad), float(kappa_rad), A, B, hs, out, NCHUNKS)
    return out


@njit(cache=True, nogil=True, parallel=True)
def _remap_kernel(src, mx, my, max_step, out):  # pragma: no cover - numba
    Hr = mx.shape[0]
    for c in prange(NCHUNKS):
        _remap_rows(src, mx, my, max_step, out, c * Hr // NCHUNKS, (c + 1) * Hr // NCHUNKS)


@njit(cache=True, nogil=True)
def _remap_rows(src, mx, my, max_step, out, y0, y1):  # pragma: no cover - numba
    H, W = src.shape
    Wr = mx.shape[1]
    for y in range(y0, y1):
        for x in range(Wr):
            sx = mx[y, x]
            sy = my[y, x]
            out[y, x] = np.nan
            if not (sx >= 0.0 and sy >= 0.0 and sx <= W - 1 and sy <= H - 1):
                continue
            x0 = min(int(sx), W - 2)
            y0 = min(int(sy), H - 2)
            fx = sx - x0
            fy = sy - y0
            a = src[y0, x0]
            b = src[y0, x0 + 1]
            c = src[y0 + 1, x0]
            d = src[y0 + 1, x0 + 1]
            if math.isnan(a) or math.isnan(b) or math.isnan(c) or math.isnan(d):
                continue
            lo = min(min(a, b), min(c, d))
            hi = max(max(a, b), max(c, d))
            if hi - lo > max_step:
                continue
            out[y, x] = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def remap_phase(phase: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, max_step_rad: float) -> np.ndarray:
    """Resample ``phase`` (float32 (H, W), NaN invalid) at ``(map_x, map_y)`` (float32 px).

    Bilinear, but only where all four neighbours are valid and span at most ``max_step_rad``;
    elsewhere NaN (never a blend across an edge or phase jump).
    """
    _check_map("phase", phase)
    if map_x.shape != map_y.shape or map_x.dtype != np.float32 or map_y.dtype != np.float32:
        raise ParameterError("maps must be float32 arrays of one shape")
    out = np.empty(map_x.shape, np.float32)
    _remap_kernel(phase, map_x, map_y, float(max_step_rad), out)
    return out


@njit(cache=True, nogil=True, inline="always")
def _rowval(Rm, j0, t, x):  # pragma: no cover - numba
    a = Rm[j0, x]
    if t == 0.0:
        return a
    b = Rm[j0 + 1, x]
    return a + (b - a) * t


@njit(cache=True, nogil=True)
def _edge(Rm, j0, t, p, i, a, b, lo, hi, gmax, edge):  # pragma: no cover - numba
    """At the edge of valid data (one of a = R[i], b = R[i+1] is NaN) extrapolate the phase
    linearly by at most ``edge`` px (default EDGE_PX) from the last two valid samples
    (silhouettes: the outermost right pixels are lost to the 2 x 2 remap, and a grazing strip
    of the left image maps there)."""
    if not math.isnan(a) and math.isnan(b) and p > a and i - 1 >= lo:
        a0 = _rowval(Rm, j0, t, i - 1)
        g = a - a0
        if g > 0.0 and g <= gmax:
            f = (p - a) / g
            if f <= edge:
                return i + f
    elif math.isnan(a) and not math.isnan(b) and p < b and i + 2 <= hi:
        b1 = _rowval(Rm, j0, t, i + 2)
        g = b1 - b
        if g > 0.0 and g <= gmax:
            f = (b - p) / g
            if f <= edge:
                return i + 1 - f
    return -1.0


@njit(cache=True, nogil=True)
def _walk(Rm, j0, t, p, i, lo, hi, gmax, max_walk, edge):  # pragma: no cover - numba
    """Walk from column i along the (row-interpolated) phase to the bracket holding p."""
    if i < lo:
        i = lo
    if i >= hi:
        i = hi - 1
    a = _rowval(Rm, j0, t, i)
    b = _rowval(Rm, j0, t, i + 1)
    for _ in range(max_walk):
        if math.isnan(a) or math.isnan(b):
            return _edge(Rm, j0, t, p, i, a, b, lo, hi, gmax, edge)
        if a <= p and p <= b:
            if b - a <= gmax and b > a:
                return i + (p - a) / (b - a)
            return -1.0
        if p < a:
            if i <= lo:
                return -1.0
            i -= 1
            b = a
            a = _rowval(Rm, j0, t, i)
        else:
            if i + 1 >= hi:
                return -1.0
            i += 1
            a = b
            b = _rowval(Rm, j0, t, i + 1)
    return -1.0


@njit(cache=True, nogil=True)
def _find_crossing(Rm, T, p0, binw, j0, t, p, xg, xlo, xhi, gmax, max_walk, edge):  # pragma: no cover
    """Sub-pixel x in [xlo, xhi) where the (row-interpolated) phase crosses p; -1 if none.

    First a short walk from the guess ``xg`` (the neighbour's disparity; skipped when
    ``max_walk`` is 0), then a walk from the row's phase index ``T`` (first column of a
    monotonic bracket covering each phase bin of width ``binw`` above ``p0``)."""
    Wr = Rm.shape[1]
    lo = max(xlo, 0)
    hi = min(xhi, Wr - 1)
    if hi <= lo:
        return -1.0
    if max_walk > 0:
        xs = _walk(Rm, j0, t, p, math.floor(xg), lo, hi, gmax, max_walk, edge)
        if xs >= 0.0:
            return xs
    nb = T.shape[1]
    kb = int((p - p0) / binw)
    if kb < 0 or kb >= nb:
        return -1.0
    start = T[j0, kb]
    if start < 0 and kb + 1 < nb:
        start = T[j0, kb + 1]
    if start < 0:
        return -1.0
    if start < lo or start >= hi:
        return -1.0
    return _walk(Rm, j0, t, p, start, lo, hi, gmax, 12, edge)


@njit(cache=True, nogil=True)
def _table_rows(Rm, p0, binw, gmax, T, y0, y1):  # pragma: no cover - numba
    Wr = Rm.shape[1]
    nb = T.shape[1]
    for y in range(y0, y1):
        for k in range(nb):
            T[y, k] = -1
        row = Rm[y]
        for x in range(Wr - 1):
            a = row[x]
            b = row[x + 1]
            if not (b > a and b - a <= gmax):  # NaN -> false
                continue
            k0 = max(math.ceil((a - p0) / binw), 0)
            k1 = min(math.floor((b - p0) / binw), nb - 1)
            for k in range(k0, k1 + 1):
                if T[y, k] < 0:
                    T[y, k] = x


@njit(cache=True, nogil=True, parallel=True)
def _table_kernel(Rm, p0, binw, gmax, T):  # pragma: no cover - numba
    H = Rm.shape[0]
    for c in prange(NCHUNKS):
        _table_rows(Rm, p0, binw, gmax, T, c * H // NCHUNKS, (c + 1) * H // NCHUNKS)


def phase_index(rect_phase: np.ndarray, gmax: float, binw: float) -> tuple[np.ndarray, float]:
    """Per rectified row, the first column of a monotonic bracket covering each phase bin.

    Returns (table int32 (rows, bins), phase of bin 0).  Lets the matcher jump straight to a
    phase instead of scanning the row (O(1) per pixel, also for pixels with no match).
    """
    finite = rect_phase[np.isfinite(rect_phase)]
    if finite.size == 0:
        return np.full((rect_phase.shape[0], 1), -1, np.int32), 0.0
    p0 = float(finite.min())
    nb = int((float(finite.max()) - p0) / binw) + 2
    T = np.empty((rect_phase.shape[0], nb), np.int32)
    _table_kernel(rect_phase, p0, float(binw), float(gmax), T)
    return T, p0


@njit(cache=True, nogil=True, parallel=True)
def _match_left_kernel(phase, lu, lv, Rm, T, p0, binw, dmin, dmax, cxo, gmax, max_walk, edge,
                       xr_out):  # pragma: no cover
    H = phase.shape[0]
    for c in prange(NCHUNKS):
        _match_left_rows(phase, lu, lv, Rm, T, p0, binw, dmin, dmax, cxo, gmax, max_walk, edge, xr_out,
                         c * H // NCHUNKS, (c + 1) * H // NCHUNKS)


@njit(cache=True, nogil=True)
def _match_left_rows(phase, lu, lv, Rm, T, p0, binw, dmin, dmax, cxo, gmax, max_walk, edge, xr_out,
                     y0, y1):  # pragma: no cover
    W = phase.shape[1]
    Hr = Rm.shape[0]
    for y in range(y0, y1):
        have = False
        dprev = 0.5 * (dmin + dmax)
        for x in range(W):
            xr_out[y, x] = np.nan
            p = phase[y, x]
            if math.isnan(p):
                continue
            ur = lu[y, x]
            vr = lv[y, x]
            j0 = math.floor(vr)
            t = vr - j0
            if j0 < 0 or j0 + 1 >= Hr:
                continue
            # right x = ur - cxo - d, cxo = cx1 - cx2
            base = ur - cxo
            xlo = math.floor(base - dmax)
            xhi = math.ceil(base - dmin) + 1
            xg = base - dprev
            xs = _find_crossing(Rm, T, p0, binw, j0, t, p, xg, xlo, xhi, gmax, max_walk if have else 0, edge)
            if xs < 0.0:
                have = False
                continue
            xr_out[y, x] = xs
            dprev = base - xs
            have = True


def match_left(phase_left: np.ndarray, rect: Rectification, right_rect_phase: np.ndarray,
               dmin: float, dmax: float, gmax: float, max_walk: int = 6,
               edge_px: float = EDGE_PX) -> np.ndarray:
    """Right rectified x (float32 (H, W), NaN where unmatched) for every left pixel.

    ``edge_px``: how far (px) the phase may be extrapolated past the last valid right sample."""
    _check_map("phase_left", phase_left)
    _check_map("right_rect_phase", right_rect_phase)
    out = np.empty(phase_left.shape, np.float32)
    binw = 0.5 * gmax
    T, p0 = phase_index(right_rect_phase, gmax, binw)
    _match_left_kernel(phase_left, rect.left_u, rect.left_v, right_rect_phase, T, p0, binw, float(dmin),
                       float(dmax), float(rect.cx1 - rect.cx2), float(gmax), int(max_walk),
                       float(edge_px), out)
    return out


@njit(cache=True, nogil=True, parallel=True)
def _match_rows_kernel(Rm, Lm, T, p0, binw, dmin, dmax, cxo, gmax, max_walk, edge, d_out):  # pragma: no cover
    Hr = Rm.shape[0]
    for c in prange(NCHUNKS):
        _match_rows_rows(Rm, Lm, T, p0, binw, dmin, dmax, cxo, gmax, max_walk, edge, d_out,
                         c * Hr // NCHUNKS, (c + 1) * Hr // NCHUNKS)


@njit(cache=True, nogil=True)
def _match_rows_rows(Rm, Lm, T, p0, binw, dmin, dmax, cxo, gmax, max_walk, edge, d_out, y0,
                     y1):  # pragma: no cover
    Wr = Rm.shape[1]
    for y in range(y0, y1):
        have = False
        dprev = 0.0
        for x in range(Wr):
            d_out[y, x] = np.nan
            p = Rm[y, x]
            if math.isnan(p):
                continue
            base = x + cxo  # left rectified x = x + cxo + d
            xlo = math.floor(base + dmin)
            xhi = math.ceil(base + dmax) + 1
            xg = base + dprev
            xs = _find_crossing(Lm, T, p0, binw, y, 0.0, p, xg, xlo, xhi, gmax, max_walk if have else 0, edge)
            if xs < 0.0:
                have = False
                continue
            d_out[y, x] = xs - base
            dprev = xs - base
            have = True


def match_rows(right_rect: np.ndarray, left_rect: np.ndarray, rect: Rectification, dmin: float,
               dmax: float, gmax: float, max_walk: int = 6, edge_px: float = EDGE_PX) -> np.ndarray:
    """Disparity (px, float32 on the right rectified grid, NaN unmatched) right -> left."""
    _check_map("right_rect", right_rect)
    _check_map("left_rect", left_rect)
    out = np.empty(right_rect.shape, np.float32)
    binw = 0.5 * gmax
    T, p0 = phase_index(left_rect, gmax, binw)
    _match_rows_kernel(right_rect, left_rect, T, p0, binw, float(dmin), float(dmax),
                       float(rect.cx1 - rect.cx2),
                       float(gmax), int(max_walk), float(edge_px), out)
    return out


@njit(cache=True, nogil=True)
def _project_x(px, py, pz, KP, DP, RP, TP):  # pragma: no cover - numba
    """Projector coordinate x = u + 0.5 (projector px) of a left-frame point (OpenCV model,
    radial k1 k2 k3 [k4 k5 k6 rational] and tangential p1 p2)."""
    qx = RP[0, 0] * px + RP[0, 1] * py + RP[0, 2] * pz + TP[0]
    qy = RP[1, 0] * px + RP[1, 1] * py + RP[1, 2] * pz + TP[1]
    qz = RP[2, 0] * px + RP[2, 1] * py + RP[2, 2] * pz + TP[2]
    if qz <= 0.0:
        return -1e9
    a = qx / qz
    b = qy / qz
    r2 = a * a + b * b
    num = 1.0 + r2 * (DP[0] + r2 * (DP[1] + r2 * DP[4]))
    den = 1.0 + r2 * (DP[5] + r2 * (DP[6] + r2 * DP[7]))
    rad = num / den
    xd = a * rad + 2.0 * DP[2] * a * b + DP[3] * (r2 + 2.0 * a * a)
    yd = b * rad + DP[2] * (r2 + 2.0 * b * b) + 2.0 * DP[3] * a * b
    return KP[0, 0] * xd + KP[0, 1] * yd + KP[0, 2] + 0.5


@njit(cache=True, nogil=True, parallel=True)
def _triangulate_kernel(xr, lu, lv, dR, lr_tol, f, cx1, cx2, cy, baseline, R1, zmin, zmax,
                        proj_tol, phase, pscale, porigin, KP, DP, RP, TP, pts, resid):  # pragma: no cover
    H = xr.shape[0]
    for c in prange(NCHUNKS):
        _triangulate_rows(xr, lu, lv, dR, lr_tol, f, cx1, cx2, cy, baseline, R1, zmin, zmax,
                          proj_tol, phase, pscale, porigin, KP, DP, RP, TP, pts, resid,
                          c * H // NCHUNKS, (c + 1) * H // NCHUNKS)


@njit(cache=True, nogil=True)
def _triangulate_rows(xr, lu, lv, dR, lr_tol, f, cx1, cx2, cy, baseline, R1, zmin, zmax,
                      proj_tol, phase, pscale, porigin, KP, DP, RP, TP, pts, resid,
                      y0, y1):  # pragma: no cover
    W = xr.shape[1]
    Hr, Wr = dR.shape
    for y in range(y0, y1):
        for x in range(W):
            pts[y, x, 0] = np.nan
            pts[y, x, 1] = np.nan
            pts[y, x, 2] = np.nan
            resid[y, x] = np.nan
            xs = xr[y, x]
            if math.isnan(xs):
                continue
            ur = lu[y, x]
            vr = lv[y, x]
            d = (ur - cx1) - (xs - cx2)
            if lr_tol > 0.0:
                # back-match at the right position: bilinear-ish, nearest row pair
                j0 = math.floor(vr)
                i0 = math.floor(xs)
                if j0 < 0 or j0 + 1 >= Hr or i0 < 0 or i0 + 1 >= Wr:
                    continue
                fy = vr - j0
                fx = xs - i0
                sw = 0.0
                sd = 0.0
                for jj in range(2):
                    wy = fy if jj == 1 else 1.0 - fy
                    for ii in range(2):
                        wx = fx if ii == 1 else 1.0 - fx
                        q = dR[j0 + jj, i0 + ii]
                        if not math.isnan(q) and wx * wy > 0.0:
                            sw += wx * wy
                            sd += wx * wy * q
                if sw < 0.5:
                    continue
                r = abs(sd / sw - d)
                if r > lr_tol:
                    continue
                resid[y, x] = r
            else:
                resid[y, x] = 0.0
            if d <= 0.0:
                continue
            Z = f * baseline / d
            if zmin > Z or zmax < Z:
                continue
            X = (ur - cx1) * Z / f
            Y = (vr - cy) * Z / f
            # left frame = R1^T * rectified
            px = R1[0, 0] * X + R1[1, 0] * Y + R1[2, 0] * Z
            py = R1[0, 1] * X + R1[1, 1] * Y + R1[2, 1] * Z
            pz = R1[0, 2] * X + R1[1, 2] * Y + R1[2, 2] * Z
            if proj_tol > 0.0:
                # trinocular check: the point must lie on the projector stripe its phase names
                xe = _project_x(px, py, pz, KP, DP, RP, TP)
                xd = phase[y, x] * pscale + porigin
                if not (abs(xe - xd) <= proj_tol):
                    continue
            pts[y, x, 0] = px
            pts[y, x, 1] = py
            pts[y, x, 2] = pz


@dataclass(frozen=True)
class ProjectorCheck:
    """Trinocular check against a calibrated projector: a point whose projector coordinate
    (through the projector model) differs from the decoded one by more than ``tolerance_px``
    projector px is a false match (typically a 'ghost' in an occlusion, where the left pixel
    and a right pixel that see different surfaces share a phase).  ``phase_scale`` /
    ``phase_origin`` turn the decoded phase into the projector coordinate x (px)."""

    tolerance_px: float
    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    T: np.ndarray
    phase_scale: float
    phase_origin: float

    @classmethod
    def from_calibration(cls, calib: StereoCalibration, period_px: float, origin_px: float,
                         tolerance_px: float) -> ProjectorCheck | None:
        p = calib.projector
        if p is None or tolerance_px <= 0 or p.D.size > 8:
            return None
        D = np.zeros(8)
        D[: p.D.size] = p.D
        return cls(float(tolerance_px), np.ascontiguousarray(p.K, np.float64), D,
                   np.ascontiguousarray(p.R, np.float64), np.ascontiguousarray(p.T, np.float64),
                   period_px / (2.0 * math.pi), float(origin_px))


def triangulate(xr: np.ndarray, rect: Rectification, dR: np.ndarray, lr_tolerance_px: float,
                z_min_mm: float, z_max_mm: float, *, phase: np.ndarray | None = None,
                projector: ProjectorCheck | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Points (H, W, 3) float32 mm in the left camera frame (NaN x = none) and LR residual (px).

    ``projector`` (with the left camera's decoded, unfiltered ``phase``) enables the
    trinocular check.
    """
    H, W = xr.shape
    pts = np.empty((H, W, 3), np.float32)
    resid = np.empty((H, W), np.float32)
    if projector is not None and phase is not None:
        pc = projector
        args = (pc.tolerance_px, phase, pc.phase_scale, pc.phase_origin, pc.K, pc.D, pc.R, pc.T)
    else:
        z3 = np.zeros((3, 3))
        args = (0.0, xr, 1.0, 0.0, z3, np.zeros(8), z3, np.zeros(3))
    _triangulate_kernel(xr, rect.left_u, rect.left_v, dR, float(lr_tolerance_px), rect.f, rect.cx1,
                        rect.cx2, rect.cy, rect.baseline_mm, np.ascontiguousarray(rect.R1),
                        float(z_min_mm), float(z_max_mm), *args, pts, resid)
    return pts, resid


@njit(cache=True, nogil=True)
def _outlier_rows(z, r, max_dz, min_support, keep, y0, y1):  # pragma: no cover - numba
    H, W = z.shape
    cnt = np.empty(W, np.int32)
    for y in range(y0, y1):
        zc = z[y]
        for x in range(W):
            cnt[x] = 0
        for dy in range(-r, r + 1):
            yy = y + dy
            if yy < 0 or yy >= H:
                continue
            zn = z[yy]
            for dx in range(-r, r + 1):
                if dx == 0 and dy == 0:
                    continue
                lim = max_dz * max(abs(dx), abs(dy))
                lo = max(0, -dx)
                hi = min(W, W - dx)
                for x in range(lo, hi):
                    cnt[x] += np.int32(abs(zn[x + dx] - zc[x]) <= lim)  # NaN -> no support
        for x in range(W):
            keep[y, x] = (cnt[x] >= min_support) and not np.isnan(zc[x])


@njit(cache=True, nogil=True)
def _outlier_rows_r1(z, max_dz, min_support, keep, y0, y1):  # pragma: no cover - numba
    """3 x 3 special case (constant loops vectorise)."""
    H, W = z.shape
    for y in range(y0, y1):
        for x in range(W):
            keep[y, x] = False
        if y < 1 or y >= H - 1:
            continue
        for x in range(1, W - 1):
            c = z[y, x]
            n = 0
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    n += np.int32(abs(z[y + dy, x + dx] - c) <= max_dz)
            keep[y, x] = (n - 1) >= min_support  # the centre itself always agrees (if not NaN)


@njit(cache=True, nogil=True, parallel=True)
def _outlier_kernel(z, r, max_dz, min_support, keep):  # pragma: no cover - numba
    H = z.shape[0]
    for c in prange(NCHUNKS):
        if r == 1:
            _outlier_rows_r1(z, max_dz, min_support, keep, c * H // NCHUNKS, (c + 1) * H // NCHUNKS)
        else:
            _outlier_rows(z, r, max_dz, min_support, keep, c * H // NCHUNKS, (c + 1) * H // NCHUNKS)


@njit(cache=True, nogil=True, inline="always")
def _diff(pts, y0, x0, y1, x1, y2, x2, out):  # pragma: no cover - numba
    """out = p(y1, x1) - p(y2, x2) with fallbacks to the centre (y0, x0); False if impossible."""
    H, W = pts.shape[0], pts.shape[1]
    a_ok = 0 <= y1 < H and 0 <= x1 < W and not math.isnan(pts[y1, x1, 2])
    b_ok = 0 <= y2 < H and 0 <= x2 < W and not math.isnan(pts[y2, x2, 2])
    if a_ok and b_ok:
        for k in range(3):
            out[k] = pts[y1, x1, k] - pts[y2, x2, k]
    elif a_ok:
        for k in range(3):
            out[k] = pts[y1, x1, k] - pts[y0, x0, k]
    elif b_ok:
        for k in range(3):
            out[k] = pts[y0, x0, k] - pts[y2, x2, k]
    else:
        return False
    return True


@njit(cache=True, nogil=True)
def _grazing_rows(pts, keep, cr, min_cos, cos_out, y0, y1):  # pragma: no cover - numba
    W = pts.shape[1]
    du = np.empty(3)
    dv = np.empty(3)
    for y in range(y0, y1):
        for x in range(W):
            cos_out[y, x] = 1.0
            if not keep[y, x]:
                continue
            if not (_diff(pts, y, x, y, x + 1, y, x - 1, du) and _diff(pts, y, x, y + 1, x, y - 1, x, dv)):
                continue
            nx = du[1] * dv[2] - du[2] * dv[1]
            ny = du[2] * dv[0] - du[0] * dv[2]
            nz = du[0] * dv[1] - du[1] * dv[0]
            nn = math.sqrt(nx * nx + ny * ny + nz * nz)
            if nn == 0.0:
                continue
            px = pts[y, x, 0]
            py = pts[y, x, 1]
            pz = pts[y, x, 2]
            lp = math.sqrt(px * px + py * py + pz * pz)
            c1 = abs(nx * px + ny * py + nz * pz) / (nn * lp)
            qx = px - cr[0]
            qy = py - cr[1]
            qz = pz - cr[2]
            lq = math.sqrt(qx * qx + qy * qy + qz * qz)
            c2 = abs(nx * qx + ny * qy + nz * qz) / (nn * lq)
            c = min(c1, c2)
            cos_out[y, x] = c
            if c < min_cos:
                keep[y, x] = False


@njit(cache=True, nogil=True, parallel=True)
def _grazing_kernel(pts, keep, cr, min_cos, cos_out):  # pragma: no cover - numba
    H = pts.shape[0]
    for c in prange(NCHUNKS):
        _grazing_rows(pts, keep, cr, min_cos, cos_out, c * H // NCHUNKS, (c + 1) * H // NCHUNKS)


def reject_grazing(pts: np.ndarray, keep: np.ndarray, right_centre_mm: np.ndarray,
                   min_cos: float) -> np.ndarray:
    """Drop (in ``keep``, in place) points seen at grazing angles by either camera.

    The surface normal comes from the point map's central differences (one-sided next to
    holes); a point whose normal makes a cosine below ``min_cos`` with the viewing ray of the
    left camera or of the right camera (centre ``right_centre_mm``, left frame) is dropped:
    there the pixel footprint is huge and blur mixes phases, so errors are large.
    Returns the smaller cosine per pixel (1 where not computed).
    """
    cos_out = np.empty(keep.shape, np.float32)
    _grazing_kernel(pts, keep, np.ascontiguousarray(right_centre_mm, np.float64), float(min_cos), cos_out)
    return cos_out


@njit(cache=True, nogil=True)
def _compact_kernel(pts, keep, mod, mod_scale, resid, lr_tol, inten, vcos, cos_scale, out_pts, out_conf,
                    out_int, out_pix):  # pragma: no cover - numba
    H, W = keep.shape
    m = 0
    for y in range(H):
        for x in range(W):
            if not keep[y, x]:
                pts[y, x, 0] = np.nan
                pts[y, x, 1] = np.nan
                pts[y, x, 2] = np.nan
                continue
            out_pts[m, 0] = pts[y, x, 0]
            out_pts[m, 1] = pts[y, x, 1]
            out_pts[m, 2] = pts[y, x, 2]
            q = min(mod[y, x] / mod_scale, 1.0)
            rr = resid[y, x] / lr_tol
            g = min(vcos[y, x] / cos_scale, 1.0)
            out_conf[m] = q * g * math.exp(-rr * rr)
            out_int[m] = min(max(inten[y, x], 0.0), 1.0)
            out_pix[m, 0] = x
            out_pix[m, 1] = y
            m += 1
    return m


def compact(pts: np.ndarray, keep: np.ndarray, modulation: np.ndarray, mod_scale: float,
            resid: np.ndarray, lr_tol: float, intensity: np.ndarray, view_cos: np.ndarray,
            cos_scale: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Kept points in row-major pixel order: (points (M, 3), confidence, intensity, pixel (M, 2)).

    Confidence = min(1, modulation / mod_scale) * min(1, view_cos / cos_scale)
    * exp(-(LR residual / lr_tol)^2).  ``pts`` is
    updated in place to NaN where not kept (so it is the cloud's per-pixel map).
    """
    n = int(np.count_nonzero(keep))
    P = np.empty((n, 3), np.float32)
    C = np.empty(n, np.float32)
    I = np.empty(n, np.float32)
    X = np.empty((n, 2), np.uint16)
    m = _compact_kernel(pts, keep, modulation, float(mod_scale), resid, float(max(lr_tol, 1e-6)),
                        intensity, view_cos, float(cos_scale), P, C, I, X)
    assert m == n
    return P, C, I, X


def remove_outliers(pts: np.ndarray, radius: int, max_dz_mm: float, min_support: int) -> np.ndarray:
    """Mask of points with at least ``min_support`` neighbours (within ``radius`` px) whose depth
    differs by at most ``max_dz_mm`` per pixel of distance."""
    keep = np.empty(pts.shape[:2], np.bool_)
    z = np.ascontiguousarray(pts[..., 2])
    _outlier_kernel(z, int(radius), float(max_dz_mm), int(min_support), keep)
    return keep


def _check_map(name: str, a: np.ndarray) -> None:
    if not isinstance(a, np.ndarray) or a.ndim != 2 or a.dtype != np.float32:
        raise ParameterError(f"{name} must be a float32 (H, W) array")
    if not a.flags.c_contiguous:
        raise ParameterError(f"{name} must be C-contiguous")
