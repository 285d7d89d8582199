"""Fused cleanup of a triangulated point map: outliers + flying pixels + grazing views in two
passes over the row spans that hold points, with no frame-sized float temporaries.

Frames and units as in :mod:`scanner.stereo.cleanup` and :mod:`scanner.stereo.edges`: ``pts``
is the float32 (H, W, 3) point map (mm, LEFT camera optical frame, ORIGINAL left pixel grid,
NaN = no point), masks are bool (H, W), depth tolerances in mm, view angles as cosines.

The result is bit-identical to the chain :func:`~scanner.stereo.cleanup.remove_outliers`
(3 x 3, ``radius`` 1) -> :func:`~scanner.stereo.edges.reject_edge_pixels` ->
:func:`~scanner.stereo.cleanup.reject_grazing` (tests/test_fused_cleanup.py), which it replaces
in :class:`scanner.reconstruct.Reconstructor` for the default ``outlier_radius`` 1:

* pass A (parallel over row bands): the support test per pixel -> ``support`` mask (and the
  ``triangulated`` mask, ``have``), counting both per band;
* pass B (parallel over row bands): the edge rule on the depth masked by ``support`` (read on
  the fly, not copied) and the grazing test on the survivors -> ``keep`` and the view cosine
  (written only where kept: :func:`~scanner.stereo.cleanup.compact` reads it only there).

Both passes visit only columns ``spans[y, 0] .. spans[y, 1]`` of each row (the span of the
left phase that can hold points: :func:`row_spans`); outside it the masks are False.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numba import njit, prange

from scanner.errors import ParameterError
from scanner.stereo._common import NCHUNKS

__all__ = ["compensate_along_rays", "count_zero", "finite_mask", "fused_cleanup", "row_spans"]

log = logging.getLogger(__name__)


@njit(cache=True, nogil=True, parallel=True)
def _spans_kernel(a, spans, counts):  # pragma: no cover - numba
    """First and one-past-last non-NaN column of each row (0, 0 when none); non-NaN count per band."""
    H, W = a.shape
    for c in prange(NCHUNKS):
        n = 0
        for y in range(c * H // NCHUNKS, (c + 1) * H // NCHUNKS):
            row = a[y]
            x0 = 0
            while x0 < W and row[x0] != row[x0]:
                x0 += 1
            x1 = W
            while x1 > x0 and row[x1 - 1] != row[x1 - 1]:
                x1 -= 1
            if x1 <= x0:
                x0 = 0
                x1 = 0
            spans[y, 0] = x0
            spans[y, 1] = x1
            for x in range(x0, x1):
                n += np.int64(row[x] == row[x])
        counts[c] = n


def row_spans(a: np.ndarray) -> tuple[np.ndarray, int]:
    """(spans int32 (H, 2): first and one-past-last non-NaN column per row, number of non-NaN
    values) of a float32 (H, W) map; a row without any has the span (0, 0)."""
    if not isinstance(a, np.ndarray) or a.ndim != 2 or a.dtype != np.float32 or not a.flags.c_contiguous:
        raise ParameterError("row_spans needs a C-contiguous float32 (H, W) array")
    spans = np.empty((a.shape[0], 2), np.int32)
    counts = np.empty(NCHUNKS, np.int64)
    _spans_kernel(a, spans, counts)
    return spans, int(counts.sum())


@njit(cache=True, nogil=True)
def _support_rows(pts, spans, max_dz, min_support, have, sup, y0, y1):  # pragma: no cover - numba
    """3 x 3 support test (as ``cleanup._outlier_rows_r1``) on rows y0..y1; returns (have, kept)."""
    H, W = have.shape
    nh = 0
    ns = 0
    for y in range(y0, y1):
        hr = have[y]
        sr = sup[y]
        for x in range(W):
            hr[x] = False
            sr[x] = False
        x0 = spans[y, 0]
        x1 = spans[y, 1]
        for x in range(x0, x1):
            c = pts[y, x, 2]
            if c != c:
                continue
            hr[x] = True
            nh += 1
            if min_support <= 0:  # the test is off: every point is supported
                sr[x] = True
                ns += 1
                continue
            if y < 1 or y >= H - 1 or x < 1 or x >= W - 1:
                continue
            n = 0
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    n += np.int32(abs(pts[y + dy, x + dx, 2] - c) <= max_dz)
            if (n - 1) >= min_support:
                sr[x] = True
                ns += 1
    return nh, ns


@njit(cache=True, nogil=True, parallel=True)
def _support_kernel(pts, spans, max_dz, min_support, have, sup, counts):  # pragma: no cover - numba
    H = have.shape[0]
    for c in prange(NCHUNKS):
        nh, ns = _support_rows(pts, spans, max_dz, min_support, have, sup, c * H // NCHUNKS,
                               (c + 1) * H // NCHUNKS)
        counts[c, 0] = nh
        counts[c, 1] = ns


@njit(cache=True, nogil=True, inline="always")
def _bad_side(c, zn, ok2, z1, z2, jump, tol, k):  # pragma: no cover - numba
    """One side of ``edges._bad_along`` from the support-masked depths (NaN where not kept or
    outside the image): ``c`` the pixel's, ``zn`` its neighbour's on the other side, ``z1``,
    ``z2`` the next two on this side, ``ok2`` whether the second is inside the image."""
    if abs(zn - c) <= jump:
        return False
    if not ok2:
        return True
    return not (abs(c - (2.0 * z1 - z2)) <= tol + k * abs(z1 - z2))


# numpy's error model: no zero-division checks (a pixel without a normal divides by 0 and is
# not used; the checks would keep the grazing loop from vectorising)
@njit(cache=True, nogil=True, error_model="numpy")
def _edge_grazing_rows(pts, spans, sup, edge_on, jump, tol, k, cr, min_cos, keep, cos_out,
                       y0, y1):  # pragma: no cover - numba
    """Edge rule then grazing test (as ``edges`` + ``cleanup._grazing_rows``) on rows y0..y1;
    returns (kept after the edge rule, kept after the grazing test)."""
    H, W = sup.shape
    nan = np.float32(np.nan)
    # row buffers of the grazing test: the pixels that take it, their tangents and points
    use = np.zeros(W, np.bool_)
    u0 = np.zeros(W)
    u1 = np.zeros(W)
    u2 = np.zeros(W)
    v0 = np.zeros(W)
    v1 = np.zeros(W)
    v2 = np.zeros(W)
    q0 = np.zeros(W, np.float32)
    q1 = np.zeros(W, np.float32)
    q2 = np.zeros(W, np.float32)
    cx = cr[0]
    cy = cr[1]
    cz = cr[2]
    ne = 0
    ng = 0
    for y in range(y0, y1):
        kr = keep[y]
        for x in range(W):
            kr[x] = False
        for x in range(spans[y, 0], spans[y, 1]):
            if not sup[y, x]:
                continue
            # the edge rule (edges._bad_along on the support-masked depth, read on the fly),
            # along the row, then along the column; written out here rather than in helpers
            # that take the arrays: numba's inlining of such a helper can leave a
            # reference-count increment and decrement of the array per call, which cost more
            # than the test
            c = pts[y, x, 2]
            bad = False
            for d in range(2 if edge_on else 0):
                dy = d
                dx = 1 - d
                ya = y - dy
                xa = x - dx
                zm1 = pts[ya, xa, 2] if (ya >= 0 and xa >= 0 and sup[ya, xa]) else nan
                ya = y + dy
                xa = x + dx
                zp1 = pts[ya, xa, 2] if (ya < H and xa < W and sup[ya, xa]) else nan
                ya = y - 2 * dy
                xa = x - 2 * dx
                okm2 = ya >= 0 and xa >= 0
                zm2 = pts[ya, xa, 2] if (okm2 and sup[ya, xa]) else nan
                ya = y + 2 * dy
                xa = x + 2 * dx
                okp2 = ya < H and xa < W
                zp2 = pts[ya, xa, 2] if (okp2 and sup[ya, xa]) else nan
                if (_bad_side(c, zm1, okp2, zp1, zp2, jump, tol, k)
                        or _bad_side(c, zp1, okm2, zm1, zm2, jump, tol, k)):
                    bad = True
                    break
            if bad:
                continue
            ne += 1
            cos_out[y, x] = 1.0
            kr[x] = True
            ng += 1
            # tangents by central differences with fallbacks to the centre (cleanup._diff); the
            # view test itself runs over the row below
            a_ok = x + 1 < W and not math.isnan(pts[y, x + 1, 2])
            b_ok = x >= 1 and not math.isnan(pts[y, x - 1, 2])
            if not (a_ok or b_ok):
                continue
            xa = x + 1 if a_ok else x
            xb = x - 1 if b_ok else x
            a_ok = y + 1 < H and not math.isnan(pts[y + 1, x, 2])
            b_ok = y >= 1 and not math.isnan(pts[y - 1, x, 2])
            if not (a_ok or b_ok):
                continue
            ya = y + 1 if a_ok else y
            yb = y - 1 if b_ok else y
            use[x] = True
            u0[x] = np.float64(pts[y, xa, 0] - pts[y, xb, 0])
            u1[x] = np.float64(pts[y, xa, 1] - pts[y, xb, 1])
            u2[x] = np.float64(pts[y, xa, 2] - pts[y, xb, 2])
            v0[x] = np.float64(pts[ya, x, 0] - pts[yb, x, 0])
            v1[x] = np.float64(pts[ya, x, 1] - pts[yb, x, 1])
            v2[x] = np.float64(pts[ya, x, 2] - pts[yb, x, 2])
            q0[x] = pts[y, x, 0]
            q1[x] = pts[y, x, 1]
            q2[x] = pts[y, x, 2]
        # the grazing test (cleanup._grazing_rows) of the pixels with both tangents, branch-free
        # over the row so that it vectorises (per pixel a chain of three square roots and two
        # divisions); views from index 0: a loop from a run-time start keeps numba's
        # negative-index checks, which stop the vectorisation
        s0 = spans[y, 0]
        s1 = spans[y, 1]
        m = s1 - s0 if s1 > s0 else 0
        us = use[s0:s0 + m]
        a0 = u0[s0:s0 + m]
        a1 = u1[s0:s0 + m]
        a2 = u2[s0:s0 + m]
        b0 = v0[s0:s0 + m]
        b1 = v1[s0:s0 + m]
        b2 = v2[s0:s0 + m]
        p0 = q0[s0:s0 + m]
        p1 = q1[s0:s0 + m]
        p2 = q2[s0:s0 + m]
        ko = kr[s0:s0 + m]
        co = cos_out[y, s0:s0 + m]
        nd = 0
        for i in range(m):
            nx = a1[i] * b2[i] - a2[i] * b1[i]
            ny = a2[i] * b0[i] - a0[i] * b2[i]
            nz = a0[i] * b1[i] - a1[i] * b0[i]
            nn = math.sqrt(nx * nx + ny * ny + nz * nz)
            px = p0[i]
            py = p1[i]
            pz = p2[i]
            lp = math.sqrt(px * px + py * py + pz * pz)
            c1 = abs(nx * px + ny * py + nz * pz) / (nn * lp)
            qx = px - cx
            qy = py - cy
            qz = pz - cz
            lq = math.sqrt(qx * qx + qy * qy + qz * qz)
            c2 = abs(nx * qx + ny * qy + nz * qz) / (nn * lq)
            cc = min(c1, c2)
            ok = us[i] & (nn != 0.0)
            co[i] = np.float32(cc) if ok else co[i]
            drop = ok & (cc < min_cos)
            ko[i] = ko[i] & (not drop)
            nd += np.int64(drop)
            us[i] = False
        ng -= nd
    return ne, ng


@njit(cache=True, nogil=True, parallel=True)
def _edge_grazing_kernel(pts, spans, sup, edge_on, jump, tol, k, cr, min_cos, keep, cos_out,
                         counts):  # pragma: no cover - numba
    H = sup.shape[0]
    for c in prange(NCHUNKS):
        ne, ng = _edge_grazing_rows(pts, spans, sup, edge_on, jump, tol, k, cr, min_cos, keep, cos_out,
                                    c * H // NCHUNKS, (c + 1) * H // NCHUNKS)
        counts[c, 0] = ne
        counts[c, 1] = ng


def fused_cleanup(pts: np.ndarray, spans: np.ndarray, max_dz_mm: float, min_support: int,
                  edge_tolerance_mm: float, right_centre_mm: np.ndarray, min_cos: float, *,
                  support: np.ndarray | None = None, view_cos: np.ndarray | None = None,
                  jump_mm: float = 3.0, slope_factor: float = 0.25,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """Outliers (3 x 3 support) + flying pixels + grazing views of a point map (module docstring).

    ``spans``: int32 (H, 2) column span per row that may hold points (:func:`row_spans` of the
    left phase); ``support`` / ``view_cos``: optional bool / float32 (H, W) work buffers (reused
    by the caller across calls; ``view_cos`` is valid only where ``keep``).  Returns
    ``(have, keep, view_cos, counts)`` with ``counts`` = ``triangulated``, ``supported``,
    ``edge_kept``, ``kept`` (ints) and ``kept_per_band`` (int64 per row band of ``NCHUNKS``, for
    :func:`scanner.stereo.cleanup.compact`); ``edge_tolerance_mm`` <= 0 turns the edge rule off.
    """
    H, W = pts.shape[:2]
    if pts.ndim != 3 or pts.shape[2] != 3 or pts.dtype != np.float32 or not pts.flags.c_contiguous:
        raise ParameterError("fused_cleanup needs a C-contiguous float32 (H, W, 3) point map")
    if spans.shape != (H, 2) or spans.dtype != np.int32:
        raise ParameterError("fused_cleanup needs int32 (H, 2) row spans")
    if support is None or support.shape != (H, W):
        support = np.empty((H, W), np.bool_)
    if view_cos is None or view_cos.shape != (H, W):
        view_cos = np.empty((H, W), np.float32)
    have = np.empty((H, W), np.bool_)
    keep = np.empty((H, W), np.bool_)
    ca = np.empty((NCHUNKS, 2), np.int64)
    cb = np.empty((NCHUNKS, 2), np.int64)
    _support_kernel(pts, spans, float(max_dz_mm), int(min_support), have, support, ca)
    _edge_grazing_kernel(pts, spans, support, bool(edge_tolerance_mm > 0), float(jump_mm),
                         float(edge_tolerance_mm), float(slope_factor),
                         np.ascontiguousarray(right_centre_mm, np.float64), float(min_cos), keep, view_cos,
                         cb)
    sa = ca.sum(axis=0)
    sb = cb.sum(axis=0)
    counts = {"triangulated": int(sa[0]), "supported": int(sa[1]), "edge_kept": int(sb[0]),
              "kept": int(sb[1]), "kept_per_band": np.ascontiguousarray(cb[:, 1])}
    return have, keep, view_cos, counts


@njit(cache=True, nogil=True, parallel=True)
def _finite_mask_kernel(a, mask, counts):  # pragma: no cover - numba
    H, W = a.shape
    for c in prange(NCHUNKS):
        n = 0
        for y in range(c * H // NCHUNKS, (c + 1) * H // NCHUNKS):
            for x in range(W):
                v = a[y, x] == a[y, x]
                mask[y, x] = v
                n += np.int64(v)
        counts[c] = n


def finite_mask(a: np.ndarray) -> tuple[np.ndarray, int]:
    """(bool mask of the non-NaN values, their number) of a float32 (H, W) map, one pass."""
    if a.ndim != 2 or a.dtype != np.float32 or not a.flags.c_contiguous:
        raise ParameterError("finite_mask needs a C-contiguous float32 (H, W) array")
    mask = np.empty(a.shape, np.bool_)
    counts = np.empty(NCHUNKS, np.int64)
    _finite_mask_kernel(a, mask, counts)
    return mask, int(counts.sum())


@njit(cache=True, nogil=True, parallel=True)
def _zero_count_kernel(flags, counts):  # pragma: no cover - numba
    H, W = flags.shape
    for c in prange(NCHUNKS):
        n = 0
        for y in range(c * H // NCHUNKS, (c + 1) * H // NCHUNKS):
            for x in range(W):
                n += np.int64(flags[y, x] == 0)
        counts[c] = n


def count_zero(flags: np.ndarray) -> int:
    """Number of zero entries of a uint8 (H, W) flag map (the valid pixels), one pass, no copy."""
    if flags.ndim != 2 or flags.dtype != np.uint8 or not flags.flags.c_contiguous:
        return int(np.count_nonzero(flags == 0))
    counts = np.empty(NCHUNKS, np.int64)
    _zero_count_kernel(flags, counts)
    return int(counts.sum())


@njit(cache=True, nogil=True)
def _comp_ds_rows(pts, keep, spans, v, dt, min_cos, q, y0, y1):  # pragma: no cover - numba
    """Relative ray shift ``q = ds / |X|`` of rows y0..y1 from the unmoved map (NaN: no normal,
    left alone); returns the number with a usable normal.  With the unnormalised normal n:
    ``ds / |X| = -dt (n . v) / (n . X)``, ``|n . X|`` floored at ``min_cos |n| |X|`` on grazing
    normals (as :func:`scanner.motion.compensate`); a square root only there."""
    H, W = keep.shape
    n_ok = 0
    for y in range(y0, y1):
        qr = q[y]
        for x in range(W):
            qr[x] = np.nan
        if y < 1 or y >= H - 1:
            continue
        for x in range(max(spans[y, 0], 1), min(spans[y, 1], W - 1)):
            if not keep[y, x]:
                continue
            ax = np.float64(pts[y, x + 1, 0]) - pts[y, x - 1, 0]
            ay = np.float64(pts[y, x + 1, 1]) - pts[y, x - 1, 1]
            az = np.float64(pts[y, x + 1, 2]) - pts[y, x - 1, 2]
            bx = np.float64(pts[y + 1, x, 0]) - pts[y - 1, x, 0]
            by = np.float64(pts[y + 1, x, 1]) - pts[y - 1, x, 1]
            bz = np.float64(pts[y + 1, x, 2]) - pts[y - 1, x, 2]
            nx = ay * bz - az * by
            ny = az * bx - ax * bz
            nz = ax * by - ay * bx
            nn2 = nx * nx + ny * ny + nz * nz
            if not (nn2 > 0.0 and nn2 < np.inf):  # undefined (a NaN neighbour) or degenerate
                continue
            px = np.float64(pts[y, x, 0])
            py = np.float64(pts[y, x, 1])
            pz = np.float64(pts[y, x, 2])
            npx = nx * px + ny * py + nz * pz
            xx2 = px * px + py * py + pz * pz
            if not npx * npx > min_cos * min_cos * nn2 * xx2:  # |cos(n, ray)| below the floor
                fl = min_cos * math.sqrt(nn2 * xx2)
                npx = fl if npx >= 0.0 else -fl
            qr[x] = -dt * (nx * v[0] + ny * v[1] + nz * v[2]) / npx
            n_ok += 1
    return n_ok


@njit(cache=True, nogil=True, parallel=True)
def _comp_kernel(pts, keep, spans, v, dt, min_cos, q, counts):  # pragma: no cover - numba
    H = keep.shape[0]
    for c in prange(NCHUNKS):  # pass 1: every shift from the unmoved map
        counts[c] = _comp_ds_rows(pts, keep, spans, v, dt, min_cos, q, c * H // NCHUNKS,
                                  (c + 1) * H // NCHUNKS)
    for c in prange(NCHUNKS):  # pass 2: move along the ray, X (1 + ds / |X|)
        for y in range(c * H // NCHUNKS, (c + 1) * H // NCHUNKS):
            for x in range(spans[y, 0], spans[y, 1]):
                d = q[y, x]
                if d == d and d != 0.0:
                    f = 1.0 + np.float64(d)
                    for k in range(3):
                        pts[y, x, k] = np.float32(pts[y, x, k] * f)


def compensate_along_rays(pts: np.ndarray, keep: np.ndarray, spans: np.ndarray, velocity_mm_s: np.ndarray,
                          dt_s: float, *, work: np.ndarray | None = None, min_cos: float = 0.15) -> int:
    """:func:`scanner.motion.compensate` as one fused kernel over the row spans: each kept point
    of ``pts`` (float32 (H, W, 3) mm, left camera frame, in place) moves along its own ray to
    where a surface translating at ``velocity_mm_s`` (3,) mm/s was ``dt_s`` s earlier
    (``ds = -(n . v) / (n . r) dt``, normals by central differences of the unmoved map, ``|n . r|``
    floored at ``min_cos`` on grazing points; a point whose normal is undefined stays).
    ``spans``: int32 (H, 2) as :func:`row_spans` (``keep`` must be False outside them);
    ``work``: optional float32 (H, W) buffer for the relative shifts ``ds / |X|``.  Returns the
    number of points moved.  Same result as :func:`scanner.motion.compensate` to float32
    rounding (tests/test_fused_cleanup.py)."""
    H, W = keep.shape
    if pts.shape != (H, W, 3) or pts.dtype != np.float32 or not pts.flags.c_contiguous:
        raise ParameterError("compensate_along_rays needs a C-contiguous float32 (H, W, 3) point map")
    if spans.shape != (H, 2) or spans.dtype != np.int32:
        raise ParameterError("compensate_along_rays needs int32 (H, 2) row spans")
    v = np.ascontiguousarray(velocity_mm_s, np.float64).reshape(3)
    if dt_s == 0 or not np.any(v):
        return 0
    if work is None or work.shape != (H, W) or work.dtype != np.float32:
        work = np.empty((H, W), np.float32)
    counts = np.empty(NCHUNKS, np.int64)
    _comp_kernel(pts, keep, spans, v, float(dt_s), float(min_cos), work, counts)
    return int(counts.sum())
