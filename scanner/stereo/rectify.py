"""Stereo rectification geometry and the edge-aware resampling of phase onto rectified grids.

Frames and units.  The calibration maps the left camera to the right one with
``x_right = R x_left + T`` (mm).  :class:`Rectification` rotates the left camera by ``R1``
(left optical frame -> rectified frame) and the right one by ``R2`` into a common frame whose
rows are epipolar lines; it is used for *searching* only.  Rectified pixel coordinates (px)
are those of ideal pinhole cameras with shared focal length ``f`` (px) and row centre ``cy``
(px); ``cx1`` / ``cx2`` (px) are the two column centres.  Original pixel coordinates are the
distorted camera pixels (OpenCV convention: pixel centres at integers).
:func:`remap_phase` resamples unwrapped phase (rad, float32, NaN = invalid) from original
pixels onto a rectified grid.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from scanner.calib import StereoCalibration
from scanner.errors import CalibrationError, ParameterError
from scanner.stereo._common import NCHUNKS, _check_map

__all__ = ["RECTIFICATION_CACHE_SIZE", "Rectification", "remap_phase", "rig_key", "source_rows"]

log = logging.getLogger(__name__)

_CRIT = (3, 200, 1e-12)  # cv2.TERM_CRITERIA_COUNT | EPS

#: how many rigs' rectifications :meth:`Rectification.cached` keeps (about 45 MB each at
#: 1280x1024: the float64 left ray table and four float32 maps)
RECTIFICATION_CACHE_SIZE = 4
_cache: OrderedDict[str, Rectification] = OrderedDict()
_cache_lock = threading.Lock()


def rig_key(calib: StereoCalibration) -> str:
    """Fingerprint of what the rectification depends on: image size, K1 D1 K2 D2 R T (exact
    float64 bytes, so a recalibrated rig never reuses a stale entry; metadata and the
    projector block do not enter)."""
    h = hashlib.sha1(f"{calib.image_width}x{calib.image_height}".encode())
    for a in (calib.K1, calib.D1, calib.K2, calib.D2, calib.R, calib.T):
        h.update(np.ascontiguousarray(a, np.float64).tobytes())
        h.update(b"|")
    return h.hexdigest()


def _undistort(pts: np.ndarray, K: np.ndarray, D: np.ndarray, R: np.ndarray | None = None,
               P: np.ndarray | None = None) -> np.ndarray:
    """``cv2.undistortPoints`` of (..., 2) pixel coordinates (px), same shape out (float64)."""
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
    #: :meth:`source_rows` per side, computed on first use
    _rows: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    def source_rows(self, side: str) -> np.ndarray:
        """:func:`source_rows` of the ``"left"`` or ``"right"`` map (for :func:`remap_phase`),
        computed once per rectification."""
        rows = self._rows.get(side)
        if rows is None:
            my = self.right_map_y if side == "right" else self.left_map_y
            rows = self._rows[side] = source_rows(my, self.image_size[1])
        return rows

    @classmethod
    def cached(cls, calib: StereoCalibration) -> Rectification:
        """:meth:`from_calibration` once per rig (:func:`rig_key`), then the same object.

        Shared by every reconstructor of the process (``reconstruct_capture``, the daemon, the
        CLI's batch mode): the set-up (about 0.6 s at 1280x800: one ``undistortPoints`` per
        left pixel and two rectification maps) is paid once.  The arrays are shared: treat
        them as read-only.  Least recently used entries beyond
        :data:`RECTIFICATION_CACHE_SIZE` are dropped.  Thread-safe.
        """
        key = rig_key(calib)
        with _cache_lock:
            hit = _cache.get(key)
            if hit is not None:
                _cache.move_to_end(key)
                return hit
        rect = cls.from_calibration(calib)  # outside the lock: other rigs are not held up
        with _cache_lock:
            _cache[key] = rect
            _cache.move_to_end(key)
            while len(_cache) > RECTIFICATION_CACHE_SIZE:
                _cache.popitem(last=False)
        log.debug("rectification of rig %s computed and cached", key[:12])
        return rect

    @staticmethod
    def clear_cache() -> None:
        """Forget every cached rectification (tests; memory)."""
        with _cache_lock:
            _cache.clear()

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


@njit(cache=True, nogil=True, parallel=True)
def _remap_kernel(src, mx, my, max_step, out, rows):  # pragma: no cover - numba
    H, W = src.shape
    Hr = mx.shape[0]
    # which source rows hold any valid sample: a rectified row whose source rows (``rows``, from
    # Rectification.source_rows; (0, H - 1) for all) hold none is NaN without a look at its pixels
    row_any = np.empty(H, np.bool_)
    for c in prange(NCHUNKS):
        for y in range(c * H // NCHUNKS, (c + 1) * H // NCHUNKS):
            row = src[y]
            x = 0
            while x < W and row[x] != row[x]:
                x += 1
            row_any[y] = x < W
    for c in prange(NCHUNKS):
        _remap_rows(src, mx, my, max_step, out, row_any, rows, c * Hr // NCHUNKS, (c + 1) * Hr // NCHUNKS)


@njit(cache=True, nogil=True, error_model="numpy")
def _remap_rows(src, mx, my, max_step, out, row_any, rows, y0, y1):  # pragma: no cover - numba
    """Rows ``y0..y1`` of :func:`remap_phase` in three loops per row, so that two of them
    vectorise: (1) each pixel's source index and weights, branch-free (a position outside the
    image or not finite reads the clamped pixel 0 and is rejected in (3)); (2) the gather of
    the four samples into row buffers (scalar: LLVM does not vectorise a gather next to stores
    it cannot tell apart); (3) the blend and the tests as selects.  The same value as the
    former per-pixel tests: a NaN sample makes the blend NaN, and NaN out is ``np.nan``."""
    H, W = src.shape
    Wr = mx.shape[1]
    flat = src.reshape(H * W)
    wm1 = np.float32(W - 1)
    hm1 = np.float32(H - 1)
    zero = np.float32(0.0)
    nan = np.float32(np.nan)
    wm2 = np.int32(W - 2)
    hm2 = np.int32(H - 2)
    idx = np.empty(Wr, np.int64)
    fxs = np.empty(Wr, np.float64)
    fys = np.empty(Wr, np.float64)
    inb = np.empty(Wr, np.bool_)
    ga = np.empty(Wr, np.float32)
    gb = np.empty(Wr, np.float32)
    gc = np.empty(Wr, np.float32)
    gd = np.empty(Wr, np.float32)
    for y in range(y0, y1):
        mxr = mx[y]
        myr = my[y]
        o = out[y]
        anyv = False
        for r in range(rows[y, 0], rows[y, 1] + 1):
            anyv = anyv or row_any[r]
        if not anyv:
            for x in range(Wr):
                o[x] = nan
            continue
        for x in range(Wr):
            sx = mxr[x]
            sy = myr[x]
            ok = (sx >= zero) & (sy >= zero) & (sx <= wm1) & (sy <= hm1)  # NaN -> False
            sx = sx if ok else zero
            sy = sy if ok else zero
            # float32 -> int32 (AVX2 has it in vectors; -> int64 it has not), then clamped
            x0 = np.int32(sx)
            x0 = x0 if x0 < wm2 else wm2
            y0_ = np.int32(sy)
            y0_ = y0_ if y0_ < hm2 else hm2
            fxs[x] = np.float64(sx) - np.float64(x0)
            fys[x] = np.float64(sy) - np.float64(y0_)
            idx[x] = np.int64(y0_) * W + np.int64(x0)
            inb[x] = ok
        for x in range(Wr):
            i = idx[x]
            ga[x] = flat[i]
            gb[x] = flat[i + 1]
            gc[x] = flat[i + W]
            gd[x] = flat[i + W + 1]
        for x in range(Wr):
            a = ga[x]
            b = gb[x]
            c = gc[x]
            d = gd[x]
            fx = fxs[x]
            fy = fys[x]
            lab = a if a < b else b
            lcd = c if c < d else d
            hab = a if a > b else b
            hcd = c if c > d else d
            lo = lab if lab < lcd else lcd
            hi = hab if hab > hcd else hcd
            v = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy
            ok = inb[x] & (hi - lo <= max_step) & (v == v)
            o[x] = np.float32(v) if ok else nan


def source_rows(map_y: np.ndarray, height: int) -> np.ndarray:
    """int32 (rows, 2): for each row of a rectification map, the first and last row of the
    ``height``-row source image that :func:`remap_phase` can read there (a superset: the
    bilinear pair of rows of its smallest and largest position, clamped to the image)."""
    if height < 2:
        return np.tile(np.array([[0, max(height - 1, 0)]], np.int32), (map_y.shape[0], 1))
    v = np.clip(np.where(np.isfinite(map_y), map_y, np.nan), 0.0, height - 1.0)
    with np.errstate(all="ignore"):
        lo = np.nanmin(np.where(np.isnan(v), height - 1.0, v), axis=1)
        hi = np.nanmax(np.where(np.isnan(v), 0.0, v), axis=1)
    r0 = np.minimum(lo.astype(np.int64), height - 2)
    r1 = np.minimum(hi.astype(np.int64), height - 2) + 1
    return np.ascontiguousarray(np.stack([r0, np.maximum(r1, r0)], 1).astype(np.int32))


def remap_phase(phase: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, max_step_rad: float, *,
                out: np.ndarray | None = None, rows: np.ndarray | None = None) -> np.ndarray:
    """Resample ``phase`` (float32 (H, W), NaN invalid) at ``(map_x, map_y)`` (float32 px).

    Bilinear, but only where all four neighbours are valid and span at most ``max_step_rad``;
    elsewhere NaN (never a blend across an edge or phase jump).  ``out``: optional float32
    array of the maps' shape to write into (a caller's buffer reused across calls); ``rows``:
    optional :func:`source_rows` of ``map_y`` (:meth:`Rectification.source_rows` caches it), so
    that a rectified row whose source rows hold no valid phase is NaN at once.
    """
    _check_map("phase", phase)
    if map_x.shape != map_y.shape or map_x.dtype != np.float32 or map_y.dtype != np.float32:
        raise ParameterError("maps must be float32 arrays of one shape")
    if out is None or out.shape != map_x.shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        out = np.empty(map_x.shape, np.float32)
    H = phase.shape[0]
    if rows is None or rows.shape != (map_x.shape[0], 2) or rows.dtype != np.int32:
        rows = np.empty((map_x.shape[0], 2), np.int32)
        rows[:, 0] = 0
        rows[:, 1] = H - 1
    elif rows.size and (int(rows.min()) < 0 or int(rows.max()) >= H):
        raise ParameterError("rows: source rows outside the phase map")
    _remap_kernel(phase, map_x, map_y, float(max_step_rad), out, rows)
    return out
