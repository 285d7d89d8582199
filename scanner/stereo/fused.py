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
def _nan_fill(v):  # pragma: no cover - numba
    nan = np.float32(np.nan)
    for i in range(v.shape[0]):
        v[i] = nan


@njit(cache=True, nogil=True)
def _row_span(spans, r, H):  # pragma: no cover - numba
    """Row ``r``'s span, (0, 0) outside the image."""
    if r < 0 or r >= H or spans[r, 1] <= spans[r, 0]:
        return 0, 0
    return spans[r, 0], spans[r, 1]


@njit(cache=True, nogil=True)
def _fill_depth(pts, spans, r, H, W, dst):  # pragma: no cover - numba
    """``dst[1 + x]`` = the depth of row ``r``, NaN outside its span and the image (1 NaN
    column of padding per side; outside its span a row holds no point)."""
    x0, x1 = _row_span(spans, r, H)
    _nan_fill(dst[0:1 + x0])
    _nan_fill(dst[1 + x1:W + 2])
    v = dst[1 + x0:1 + x1]
    for i in range(x1 - x0):
        v[i] = pts[r, x0 + i, 2]


@njit(cache=True, nogil=True, error_model="numpy")
def _support_rows(pts, spans, max_dz, min_support, have, sup, y0, y1):  # pragma: no cover - numba
    """3 x 3 support test (as ``cleanup._outlier_rows_r1``) on rows y0..y1; returns (have, kept).
    Branch-free over each row's span (it vectorises), on a ring of the depth rows y - 1 .. y + 1
    (contiguous, NaN beyond the image; a NaN neighbour fails the test as before)."""
    H, W = have.shape
    zr = np.empty((3, W + 2), np.float32)
    nh = 0
    ns = 0
    for r in range(y0 - 1, y0 + 1):
        _fill_depth(pts, spans, r, H, W, zr[(r + 3) % 3])
    off = min_support <= 0  # the test is off: every point is supported
    for y in range(y0, y1):
        hr = have[y]
        sr = sup[y]
        for x in range(W):
            hr[x] = False
            sr[x] = False
        _fill_depth(pts, spans, y + 1, H, W, zr[(y + 1) % 3])
        x0 = spans[y, 0]
        x1 = spans[y, 1]
        b = zr[y % 3]
        # the span narrowed to the row's first and last point (the branch-free loop does every
        # pixel of it)
        while x0 < x1 and b[x0 + 1] != b[x0 + 1]:
            x0 += 1
        while x1 > x0 and b[x1] != b[x1]:
            x1 -= 1
        m = x1 - x0 if x1 > x0 else 0
        if m == 0:
            continue
        row_in = (y >= 1) & (y < H - 1)
        a = zr[(y + 2) % 3]
        d = zr[(y + 1) % 3]
        a0 = a[x0:x0 + m]
        a1 = a[x0 + 1:x0 + 1 + m]
        a2 = a[x0 + 2:x0 + 2 + m]
        b0 = b[x0:x0 + m]
        b1 = b[x0 + 1:x0 + 1 + m]
        b2 = b[x0 + 2:x0 + 2 + m]
        d0 = d[x0:x0 + m]
        d1 = d[x0 + 1:x0 + 1 + m]
        d2 = d[x0 + 2:x0 + 2 + m]
        hv = hr[x0:x0 + m]
        sv = sr[x0:x0 + m]
        nh_row = 0
        ns_row = 0
        for i in range(m):
            x = x0 + i
            c = b1[i]
            h = c == c
            n = (np.int32(abs(a0[i] - c) <= max_dz) + np.int32(abs(a1[i] - c) <= max_dz)
                 + np.int32(abs(a2[i] - c) <= max_dz) + np.int32(abs(b0[i] - c) <= max_dz)
                 + np.int32(abs(c - c) <= max_dz) + np.int32(abs(b2[i] - c) <= max_dz)
                 + np.int32(abs(d0[i] - c) <= max_dz) + np.int32(abs(d1[i] - c) <= max_dz)
                 + np.int32(abs(d2[i] - c) <= max_dz))
            inner = row_in & (x >= 1) & (x < W - 1)
            ok = h & (off | (inner & ((n - 1) >= min_support)))
            hv[i] = h
            sv[i] = ok
            nh_row += np.int64(h)
            ns_row += np.int64(ok)
        nh += nh_row
        ns += ns_row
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
def _bad_side_sel(c, zn, ok2, z1, z2, jump, tol, k):  # pragma: no cover - numba
    """One side of ``edges._bad_along`` from the support-masked depths (NaN where not kept or
    outside the image), as one boolean expression for the branch-free row loop: ``c`` the
    pixel's, ``zn`` its neighbour's on the other side, ``z1``, ``z2`` the next two on this side,
    ``ok2`` whether the second is inside the image.  Bad when ``zn`` is more than ``jump`` off
    and this side does not continue the surface (or has no second sample)."""
    far = not (abs(zn - c) <= jump)
    return far & ((not ok2) | (not (abs(c - (2.0 * z1 - z2)) <= tol + k * abs(z1 - z2))))


@njit(cache=True, nogil=True)
def _fill_masked(pts, spans, sup, r, H, W, dst):  # pragma: no cover - numba
    """``dst[2 + x]`` = the support-masked depth of row ``r`` (NaN where not supported: outside
    its span and the image too); ``dst`` has 2 NaN columns of padding per side."""
    nan = np.float32(np.nan)
    x0, x1 = _row_span(spans, r, H)
    _nan_fill(dst[0:2 + x0])
    _nan_fill(dst[2 + x1:W + 4])
    v = dst[2 + x0:2 + x1]
    for i in range(x1 - x0):
        v[i] = pts[r, x0 + i, 2] if sup[r, x0 + i] else nan


@njit(cache=True, nogil=True)
def _fill_raw(pts, spans, r, H, W, dx, dy, dz):  # pragma: no cover - numba
    """``d?[1 + x]`` = the point of row ``r``, NaN outside its span and the image (1 NaN
    column of padding per side; outside its span a row holds no point)."""
    x0, x1 = _row_span(spans, r, H)
    for d in (dx, dy, dz):
        _nan_fill(d[0:1 + x0])
        _nan_fill(d[1 + x1:W + 2])
    vx = dx[1 + x0:1 + x1]
    vy = dy[1 + x0:1 + x1]
    vz = dz[1 + x0:1 + x1]
    for i in range(x1 - x0):
        vx[i] = pts[r, x0 + i, 0]
        vy[i] = pts[r, x0 + i, 1]
        vz[i] = pts[r, x0 + i, 2]


# numpy's error model: no zero-division checks (a pixel without a normal divides by 0 and is
# not used; the checks would keep the loop from vectorising)
@njit(cache=True, nogil=True, error_model="numpy")
def _edge_grazing_rows(pts, spans, sup, edge_on, jump, tol, k, cr, min_cos, keep, cos_out,
                       y0, y1):  # pragma: no cover - numba
    """Edge rule then grazing test (as ``edges`` + ``cleanup._grazing_rows``) on rows y0..y1;
    returns (kept after the edge rule, kept after the grazing test).

    One branch-free loop per row over its span (it vectorises), on row buffers: rings of the
    support-masked depth of rows y - 2 .. y + 2 and of the points of rows y - 1 .. y + 1,
    de-interleaved and padded with NaN beyond the image, each row filled once per band.  The
    edge rule's early exits and the tangents' fallbacks become selects of the same values."""
    H, W = sup.shape
    zs = np.empty((5, W + 4), np.float32)
    rx = np.empty((3, W + 2), np.float32)
    ry = np.empty((3, W + 2), np.float32)
    rz = np.empty((3, W + 2), np.float32)
    cx = cr[0]
    cy = cr[1]
    cz = cr[2]
    ne = 0
    ng = 0
    for r in range(y0 - 2, y0 + 2):
        _fill_masked(pts, spans, sup, r, H, W, zs[(r + 5) % 5])
    for r in range(y0 - 1, y0 + 1):
        s = (r + 3) % 3
        _fill_raw(pts, spans, r, H, W, rx[s], ry[s], rz[s])
    for y in range(y0, y1):
        kr = keep[y]
        for x in range(W):
            kr[x] = False
        _fill_masked(pts, spans, sup, y + 2, H, W, zs[(y + 2) % 5])
        s = (y + 1) % 3
        _fill_raw(pts, spans, y + 1, H, W, rx[s], ry[s], rz[s])
        s0 = spans[y, 0]
        s1 = spans[y, 1]
        # the span narrowed to the row's first and last supported point (the branch-free loop
        # does every pixel of it; outside, nothing is kept and no cosine is written)
        while s0 < s1 and not sup[y, s0]:
            s0 += 1
        while s1 > s0 and not sup[y, s1 - 1]:
            s1 -= 1
        m = s1 - s0 if s1 > s0 else 0
        if m == 0:
            continue
        okm2c = y - 2 >= 0
        okp2c = y + 2 < H
        rok1 = y + 1 < H  # the column neighbours' image bounds
        rok0 = y >= 1
        # masked depth: this row at x - 2 .. x + 2 and the column at y - 2 .. y + 2 (index i = x - s0)
        zc = zs[y % 5]
        z_l2 = zc[s0:s0 + m]
        z_l1 = zc[s0 + 1:s0 + 1 + m]
        z_c = zc[s0 + 2:s0 + 2 + m]
        z_r1 = zc[s0 + 3:s0 + 3 + m]
        z_r2 = zc[s0 + 4:s0 + 4 + m]
        z_u2 = zs[(y + 3) % 5, s0 + 2:s0 + 2 + m]
        z_u1 = zs[(y + 4) % 5, s0 + 2:s0 + 2 + m]
        z_d1 = zs[(y + 1) % 5, s0 + 2:s0 + 2 + m]
        z_d2 = zs[(y + 2) % 5, s0 + 2:s0 + 2 + m]
        # points: this row at x - 1, x, x + 1 and the rows above and below at x
        sc = y % 3
        su = (y + 2) % 3
        sd = (y + 1) % 3
        xl = rx[sc, s0:s0 + m]
        xc = rx[sc, s0 + 1:s0 + 1 + m]
        xr = rx[sc, s0 + 2:s0 + 2 + m]
        yl = ry[sc, s0:s0 + m]
        yc = ry[sc, s0 + 1:s0 + 1 + m]
        yr = ry[sc, s0 + 2:s0 + 2 + m]
        zl = rz[sc, s0:s0 + m]
        zcc = rz[sc, s0 + 1:s0 + 1 + m]
        zr = rz[sc, s0 + 2:s0 + 2 + m]
        xu = rx[su, s0 + 1:s0 + 1 + m]
        yu = ry[su, s0 + 1:s0 + 1 + m]
        zu = rz[su, s0 + 1:s0 + 1 + m]
        xd = rx[sd, s0 + 1:s0 + 1 + m]
        yd = ry[sd, s0 + 1:s0 + 1 + m]
        zd = rz[sd, s0 + 1:s0 + 1 + m]
        ko = kr[s0:s0 + m]
        co = cos_out[y, s0:s0 + m]
        sp = sup[y, s0:s0 + m]
        ne_row = 0
        nd = 0
        for i in range(m):
            x = s0 + i
            c = z_c[i]
            # the edge rule (edges._bad_along on the support-masked depth), along the row, then
            # along the column; image bounds of the second neighbours as in the former loop
            okm2 = x - 2 >= 0
            okp2 = x + 2 < W
            bad_r = (_bad_side_sel(c, z_l1[i], okp2, z_r1[i], z_r2[i], jump, tol, k)
                     | _bad_side_sel(c, z_r1[i], okm2, z_l1[i], z_l2[i], jump, tol, k))
            bad_c = (_bad_side_sel(c, z_u1[i], okp2c, z_d1[i], z_d2[i], jump, tol, k)
                     | _bad_side_sel(c, z_d1[i], okm2c, z_u1[i], z_u2[i], jump, tol, k))
            ke = sp[i] & (not (edge_on & (bad_r | bad_c)))
            # tangents by central differences with fallbacks to the centre (cleanup._diff)
            a_ok = (x + 1 < W) & (zr[i] == zr[i])
            b_ok = (x >= 1) & (zl[i] == zl[i])
            use = a_ok | b_ok
            ax = xr[i] if a_ok else xc[i]
            ay = yr[i] if a_ok else yc[i]
            az = zr[i] if a_ok else zcc[i]
            bx = xl[i] if b_ok else xc[i]
            by = yl[i] if b_ok else yc[i]
            bz = zl[i] if b_ok else zcc[i]
            a_ok = rok1 & (zd[i] == zd[i])
            b_ok = rok0 & (zu[i] == zu[i])
            use = use & (a_ok | b_ok)
            cxa = xd[i] if a_ok else xc[i]
            cya = yd[i] if a_ok else yc[i]
            cza = zd[i] if a_ok else zcc[i]
            cxb = xu[i] if b_ok else xc[i]
            cyb = yu[i] if b_ok else yc[i]
            czb = zu[i] if b_ok else zcc[i]
            a0 = np.float64(ax - bx)
            a1 = np.float64(ay - by)
            a2 = np.float64(az - bz)
            b0 = np.float64(cxa - cxb)
            b1 = np.float64(cya - cyb)
            b2 = np.float64(cza - czb)
            # the grazing test (cleanup._grazing_rows): a chain of three square roots and two
            # divisions per pixel
            nx = a1 * b2 - a2 * b1
            ny = a2 * b0 - a0 * b2
            nz = a0 * b1 - a1 * b0
            nn = math.sqrt(nx * nx + ny * ny + nz * nz)
            px = xc[i]
            py = yc[i]
            pz = zcc[i]
            lp = math.sqrt(px * px + py * py + pz * pz)
            c1 = abs(nx * px + ny * py + nz * pz) / (nn * lp)
            qx = px - cx
            qy = py - cy
            qz = pz - cz
            lq = math.sqrt(qx * qx + qy * qy + qz * qz)
            c2 = abs(nx * qx + ny * qy + nz * qz) / (nn * lq)
            cc = c1 if c1 < c2 else c2
            ok = ke & use & (nn != 0.0)
            co[i] = np.float32(cc) if ok else (np.float32(1.0) if ke else co[i])
            drop = ok & (cc < min_cos)
            ko[i] = ke & (not drop)
            ne_row += np.int64(ke)
            nd += np.int64(drop)
        ne += ne_row
        ng += ne_row - nd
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
    left phase; outside its span a row of ``pts`` must be NaN, as the triangulation writes it);
    ``support`` / ``view_cos``: optional bool / float32 (H, W) work buffers (reused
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
