"""Cleanup of a triangulated point map: outliers, grazing views, compaction to a cloud.

Frames and units.  Point maps are float32 (H, W, 3) in mm in the LEFT camera's optical frame,
indexed by the ORIGINAL left pixel (NaN = no point); ``keep`` masks are bool (H, W).
Neighbourhood radii are in px, depth tolerances in mm per pixel of distance, view angles as
cosines.  :func:`compact` emits kept points in row-major pixel order with their pixel
(u, v) as uint16 px.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numba import njit, prange

from scanner.stereo._common import NCHUNKS

__all__ = ["compact", "reject_grazing", "remove_outliers"]

log = logging.getLogger(__name__)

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


#: exp(x) for x in [_EXP_XMIN, 0] by :func:`_exp_small`: -1.5 ln 2, so that the range
#: reduction needs one step of ln 2 (n in {-1, 0}); kept points have x = -(resid / lr_tol)^2 >= -1
_LN2 = math.log(2.0)
_EXP_XMIN = -1.5 * _LN2
#: 1 / k!, k = 0..13 (Taylor series of exp: the truncation error on |r| <= ln 2 / 2 is 4e-18)
_EXP_C = tuple(1.0 / math.factorial(k) for k in range(14))


@njit(cache=True, nogil=True, inline="always")
def _exp_small(x):  # pragma: no cover - numba
    """exp(x) for x in [_EXP_XMIN, 0] (float64, within about 1 ulp of libm's: branch-free, so
    the confidence loop vectorises where the libm call kept it scalar).  x + ln 2 is exact
    there (Sterbenz: x in [-2 ln 2, -ln 2 / 2]), and the scale by 1/2 too."""
    lo = x < -0.5 * _LN2
    r = x + _LN2 if lo else x
    p = _EXP_C[13]
    p = p * r + _EXP_C[12]
    p = p * r + _EXP_C[11]
    p = p * r + _EXP_C[10]
    p = p * r + _EXP_C[9]
    p = p * r + _EXP_C[8]
    p = p * r + _EXP_C[7]
    p = p * r + _EXP_C[6]
    p = p * r + _EXP_C[5]
    p = p * r + _EXP_C[4]
    p = p * r + _EXP_C[3]
    p = p * r + _EXP_C[2]
    p = p * r + _EXP_C[1]
    p = p * r + _EXP_C[0]
    return p * 0.5 if lo else p


@njit(cache=True, nogil=True, error_model="numpy")
def _confidence_row(mv, rv, cv, mod_scale, lr_tol, cos_scale, conf, fast):  # pragma: no cover - numba
    """Confidence (see :func:`compact`) of every pixel of a row span (views from index 0),
    branch-free so that it vectorises; ``fast[i]`` False where the exponent is outside
    :func:`_exp_small`'s range (or NaN): the caller then uses ``math.exp``.  ``min(v, 1.0)``
    as the select ``1.0 if v > 1.0 else v`` (numba's builtin min: the same, NaN kept)."""
    for i in range(mv.shape[0]):
        q = mv[i] / mod_scale
        q = 1.0 if q > 1.0 else q
        rr = rv[i] / lr_tol
        g = cv[i] / cos_scale
        g = 1.0 if g > 1.0 else g
        xx = -rr * rr
        ok = xx >= _EXP_XMIN
        conf[i] = np.float32(q * g * _exp_small(xx if ok else 0.0))
        fast[i] = ok


@njit(cache=True, nogil=True)
def _compact_rows(pts, keep, mod, mod_scale, resid, lr_tol, inten, vcos, cos_scale, out_pts, out_conf,
                  out_int, out_pix, m, spans, y0, y1):  # pragma: no cover - numba
    """Emit the kept points of rows y0..y1 from output index ``m`` on; returns the next index.
    The confidences of a row's span come first from :func:`_confidence_row`."""
    W = keep.shape[1]
    conf = np.empty(W, np.float32)
    fast = np.empty(W, np.bool_)
    for y in range(y0, y1):
        s0 = spans[y, 0]
        s1 = spans[y, 1]
        if s1 > s0:
            _confidence_row(mod[y, s0:s1], resid[y, s0:s1], vcos[y, s0:s1], mod_scale, lr_tol, cos_scale,
                            conf, fast)
        for x in range(s0, s1):
            if not keep[y, x]:
                pts[y, x, 0] = np.nan
                pts[y, x, 1] = np.nan
                pts[y, x, 2] = np.nan
                continue
            out_pts[m, 0] = pts[y, x, 0]
            out_pts[m, 1] = pts[y, x, 1]
            out_pts[m, 2] = pts[y, x, 2]
            if fast[x - s0]:
                out_conf[m] = conf[x - s0]
            else:  # outside _exp_small's range: the libm exp
                q = min(mod[y, x] / mod_scale, 1.0)
                rr = resid[y, x] / lr_tol
                g = min(vcos[y, x] / cos_scale, 1.0)
                out_conf[m] = q * g * math.exp(-rr * rr)
            out_int[m] = min(max(inten[y, x], 0.0), 1.0)
            out_pix[m, 0] = x
            out_pix[m, 1] = y
            m += 1
    return m


@njit(cache=True, nogil=True, parallel=True)
def _count_chunks(keep, counts):  # pragma: no cover - numba
    H, W = keep.shape
    for c in prange(NCHUNKS):
        n = 0
        for y in range(c * H // NCHUNKS, (c + 1) * H // NCHUNKS):
            for x in range(W):
                n += np.int64(keep[y, x])
        counts[c] = n


@njit(cache=True, nogil=True, parallel=True)
def _compact_kernel(pts, keep, mod, mod_scale, resid, lr_tol, inten, vcos, cos_scale, starts, out_pts,
                    out_conf, out_int, out_pix, ends, spans):  # pragma: no cover - numba
    H = keep.shape[0]
    for c in prange(NCHUNKS):
        ends[c] = _compact_rows(pts, keep, mod, mod_scale, resid, lr_tol, inten, vcos, cos_scale, out_pts,
                                out_conf, out_int, out_pix, starts[c], spans, c * H // NCHUNKS,
                                (c + 1) * H // NCHUNKS)


def compact(pts: np.ndarray, keep: np.ndarray, modulation: np.ndarray, mod_scale: float,
            resid: np.ndarray, lr_tol: float, intensity: np.ndarray, view_cos: np.ndarray,
            cos_scale: float = 0.5, *, spans: np.ndarray | None = None,
            band_counts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Kept points in row-major pixel order: (points (M, 3), confidence, intensity, pixel (M, 2)).

    Confidence = min(1, modulation / mod_scale) * min(1, view_cos / cos_scale)
    * exp(-(LR residual / lr_tol)^2).  ``pts`` is
    updated in place to NaN where not kept (so it is the cloud's per-pixel map).
    ``spans`` (int32 (H, 2)): only these columns of each row are visited, so ``keep`` must be
    False and ``pts`` already NaN outside them; ``band_counts``: the number of kept pixels per
    row band of :data:`NCHUNKS` (as :func:`scanner.stereo.fused.fused_cleanup` counts them),
    which saves the counting pass.
    """
    H, W = keep.shape
    if spans is None:
        spans = np.empty((H, 2), np.int32)
        spans[:, 0] = 0
        spans[:, 1] = W
    if band_counts is not None and band_counts.shape == (NCHUNKS,):
        counts = np.ascontiguousarray(band_counts, np.int64)
    else:
        counts = np.empty(NCHUNKS, np.int64)
        _count_chunks(keep, counts)  # one pass per row band; each band then writes its own slice
    starts = np.zeros(NCHUNKS, np.int64)
    starts[1:] = np.cumsum(counts)[:-1]
    n = int(counts.sum())
    P = np.empty((n, 3), np.float32)
    C = np.empty(n, np.float32)
    I = np.empty(n, np.float32)
    X = np.empty((n, 2), np.uint16)
    ends = np.empty(NCHUNKS, np.int64)
    _compact_kernel(pts, keep, modulation, float(mod_scale), resid, float(max(lr_tol, 1e-6)),
                    intensity, view_cos, float(cos_scale), starts, P, C, I, X, ends, spans)
    if not np.array_equal(ends, starts + counts):  # pragma: no cover - kernel invariant
        raise RuntimeError("compact: row bands wrote an unexpected number of points")
    return P, C, I, X


def remove_outliers(pts: np.ndarray, radius: int, max_dz_mm: float, min_support: int) -> np.ndarray:
    """Mask of points with at least ``min_support`` neighbours (within ``radius`` px) whose depth
    differs by at most ``max_dz_mm`` per pixel of distance."""
    keep = np.empty(pts.shape[:2], np.bool_)
    z = np.ascontiguousarray(pts[..., 2])
    _outlier_kernel(z, int(radius), float(max_dz_mm), int(min_support), keep)
    return keep
