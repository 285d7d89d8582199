"""Sub-pixel phase matching along rectified rows (left -> right and right -> left).

Frames and units.  Left pixels are indexed on the ORIGINAL (distorted) left grid; each has an
exact rectified position ``(ur, vr)`` (px, :attr:`Rectification.left_u` / ``left_v``).  The
right (and, for the consistency check, the left) unwrapped phase (rad, float32, NaN = invalid)
is given on its rectified grid (:func:`scanner.stereo.rectify.remap_phase`).  Disparity
``d = (u1 - cx1) - (u2 - cx2)`` (px, rectified frame); ``dmin`` / ``dmax`` bound it, ``gmax``
(rad per px) is the largest phase step accepted between neighbouring samples.

:func:`match_left` - for each left pixel, on the right rectified image at height ``vr``
(bilinear between rows) the sub-pixel ``xr`` where the phase crosses the left phase, found by
walking from the neighbour's disparity (phase is monotonic along a row on smooth surfaces) or,
failing that, through the row's phase index (:func:`phase_index`).  :func:`match_rows` - the
right rectified pixels matched back into the left rectified phase (disparity per right pixel),
for the left-right consistency check in :func:`scanner.stereo.triangulate.triangulate`.

:func:`repair_orders` - before matching, on the unwrapped phase of either camera (original
grid): a pixel whose phase is a whole number of fringe periods (2 pi k, k != 0) off the
consensus of its 3 x 3 neighbours, and within ``tol`` rad of it once shifted by those periods,
has a wrong fringe order that the codec did not flag (heterodyne: its three sets agree again
208 px away, an alias no per-pixel check sees); it is given its neighbours' order.  Such a
pixel is a hole in the rectified phase (the remap's 2 x 2 step gate) that costs the matcher
several left pixels around it.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numba import njit, prange

from scanner.stereo._common import NCHUNKS, _check_map
from scanner.stereo.rectify import Rectification

__all__ = ["EDGE_PX", "ORDER_TOL_RAD", "match_left", "match_rows", "phase_index", "repair_orders"]

log = logging.getLogger(__name__)

#: how far (px) the matcher may extrapolate the phase past the last valid sample of a row
EDGE_PX = 1.0
#: :func:`repair_orders`: how close (rad) the neighbours' predictions must agree with one another
#: and a shifted pixel with their consensus (a twelfth of a period; sensor noise on a valid pixel
#: is a few hundredths of a radian, an order error 2 pi)
ORDER_TOL_RAD = 0.5

_TWO_PI = 2.0 * math.pi


@njit(cache=True, nogil=True)
def _order_shift(ph, y, x, max_pair, tol):  # pragma: no cover - numba
    """The number of periods k by which pixel (y, x) is off its 3 x 3 neighbours' consensus (0:
    none, or not decidable).  The consensus is the median of the means of the four pairs of
    opposite neighbours (exact on a linear ramp, so steep slopes are not mistaken for jumps),
    each pair valid and at most ``max_pair`` apart; it needs three such pairs within ``tol`` of
    the median (a pair with a wrong neighbour of its own is outvoted), and the pixel shifted by
    k periods within ``tol`` of it."""
    H, W = ph.shape
    p = np.float64(ph[y, x])
    m = np.empty(4, np.float64)
    n = 0
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ya = y - dy
        xa = x - dx
        yb = y + dy
        xb = x + dx
        if ya < 0 or yb >= H or xa < 0 or xa >= W or xb < 0 or xb >= W:
            continue
        a = np.float64(ph[ya, xa])
        b = np.float64(ph[yb, xb])
        if abs(a - b) <= max_pair:  # NaN -> false
            v = 0.5 * (a + b)
            i = n
            while i > 0 and m[i - 1] > v:  # insertion sort
                m[i] = m[i - 1]
                i -= 1
            m[i] = v
            n += 1
    if n < 3:
        return 0
    c = m[1] if n == 3 else 0.5 * (m[1] + m[2])
    agree = 0
    for i in range(n):
        agree += abs(m[i] - c) <= tol
    if agree < 3:
        return 0
    d = p - c
    k = math.floor(d / _TWO_PI + 0.5)
    if k == 0 or abs(d - k * _TWO_PI) > tol:
        return 0
    return k


@njit(cache=True, nogil=True, inline="always")
def _order_at(ph, y, x, max_pair, tol):  # pragma: no cover - numba
    """:func:`_order_shift` of pixel (y, x); 0 at once for NaN and for a pixel within pi of the
    mean of its row neighbours (no order error: the common case)."""
    p = ph[y, x]
    if p != p:
        return 0
    if 0 < x < ph.shape[1] - 1:
        m = np.float32(0.5) * (ph[y, x - 1] + ph[y, x + 1])
        if abs(p - m) <= np.float32(math.pi):  # NaN -> false: the full test
            return 0
    return _order_shift(ph, y, x, max_pair, tol)


@njit(cache=True, nogil=True)
def _order_rows(ph, max_pair, tol, rows, y0, y1):  # pragma: no cover - numba
    """Rows y0..y1: ``rows[y]`` = the number of pixels of row y with an order shift."""
    W = ph.shape[1]
    pi2 = np.float32(math.pi * math.pi)
    half = np.float32(0.5)
    for y in range(y0, y1):
        rows[y] = 0
        if W < 3:
            continue
        # branch-free first (it vectorises): does the row hold a valid pixel that is not
        # within pi of the mean of its row neighbours (NaN neighbours included)?
        r = ph[y]
        c = r[1:W - 1]
        a = r[0:W - 2]
        b = r[2:W]
        sus = 0
        for i in range(W - 2):
            p = c[i]
            d = p - half * (a[i] + b[i])
            sus += np.int32(p == p) - np.int32(d * d <= pi2)  # 1: valid and not within pi
        n = _order_at(ph, y, 0, max_pair, tol) != 0
        n += _order_at(ph, y, W - 1, max_pair, tol) != 0
        if sus > 0:
            for i in range(W - 2):
                p = c[i]
                d = p - half * (a[i] + b[i])
                if p == p and not (d * d <= pi2):
                    n += _order_shift(ph, y, i + 1, max_pair, tol) != 0
        rows[y] = n


@njit(cache=True, nogil=True, parallel=True)
def _order_kernel(ph, max_pair, tol, rows):  # pragma: no cover - numba
    H = ph.shape[0]
    for c in prange(NCHUNKS):
        _order_rows(ph, max_pair, tol, rows, c * H // NCHUNKS, (c + 1) * H // NCHUNKS)


@njit(cache=True, nogil=True)
def _order_apply(ph, out, max_pair, tol, rows):  # pragma: no cover - numba
    """``out`` (a copy of ``ph``) shifted where :func:`_order_shift` says so, on the rows that
    :func:`_order_kernel` counted any (the detection reads ``ph`` only)."""
    H, W = ph.shape
    for y in range(H):
        if rows[y] == 0:
            continue
        for x in range(W):
            k = _order_at(ph, y, x, max_pair, tol)
            if k != 0:
                out[y, x] = np.float32(ph[y, x] - k * _TWO_PI)


def repair_orders(phase: np.ndarray, max_step_rad: float,
                  tol_rad: float = ORDER_TOL_RAD) -> tuple[np.ndarray, int]:
    """``phase`` with isolated fringe-order errors corrected (module docstring), and their count.

    ``phase``: unwrapped phase (rad, float32 (H, W), NaN invalid); ``max_step_rad``: the largest
    phase step between neighbouring pixels of one surface (the matcher's ``gmax``): a pair of
    opposite neighbours more than twice that apart is no ramp and gives no prediction.  Returns
    ``phase`` itself (not a copy) when nothing is corrected; otherwise a new array.  Detection
    reads only ``phase``, so the result does not depend on the order of the rows.
    """
    _check_map("phase", phase)
    rows = np.empty(phase.shape[0], np.int32)
    max_pair = 2.0 * float(max_step_rad)
    _order_kernel(phase, max_pair, float(tol_rad), rows)
    n = int(rows.sum())
    if n == 0:
        return phase, 0
    out = phase.copy()
    _order_apply(phase, out, max_pair, float(tol_rad), rows)
    return out, n


@njit(cache=True, nogil=True)
def _table_rows(Rm, p0, binw, gmax, T, y0, y1):  # pragma: no cover - numba
    Wr = Rm.shape[1]
    nb = T.shape[1]
    q = np.empty(Wr, np.float64)
    for y in range(y0, y1):
        for k in range(nb):
            T[y, k] = -1
        row = Rm[y]
        # the bin coordinates of the row in a loop of their own, which vectorises (the scan
        # below branches on the data, and scalar divisions bounded it)
        for x in range(Wr):
            q[x] = (row[x] - p0) / binw
        for x in range(Wr - 1):
            a = row[x]
            b = row[x + 1]
            if not (b > a and b - a <= gmax):  # NaN -> false
                continue
            qa = q[x]
            qb = q[x + 1]
            k0 = max(math.ceil(qa), 0)
            k1 = min(math.floor(qb), nb - 1)
            for k in range(k0, k1 + 1):
                if T[y, k] < 0:
                    T[y, k] = x


@njit(cache=True, nogil=True, parallel=True)
def _table_kernel(Rm, p0, binw, gmax, T):  # pragma: no cover - numba
    H = Rm.shape[0]
    for c in prange(NCHUNKS):
        _table_rows(Rm, p0, binw, gmax, T, c * H // NCHUNKS, (c + 1) * H // NCHUNKS)


@njit(cache=True, nogil=True, parallel=True)
def _finite_range(a):  # pragma: no cover - numba
    """(min, max) of the non-NaN values of a float32 (H, W) map, one pass; (inf, -inf) if none."""
    H = a.shape[0]
    los = np.full(NCHUNKS, np.inf)
    his = np.full(NCHUNKS, -np.inf)
    for c in prange(NCHUNKS):
        lo = np.float32(np.inf)
        hi = np.float32(-np.inf)
        for y in range(c * H // NCHUNKS, (c + 1) * H // NCHUNKS):
            row = a[y]
            for x in range(row.shape[0]):
                v = row[x]
                if v < lo:  # NaN compares false
                    lo = v
                if v > hi:
                    hi = v
        los[c] = lo
        his[c] = hi
    return los.min(), his.max()


def _out(buf: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    if buf is None or buf.shape != shape or buf.dtype != np.float32 or not buf.flags.c_contiguous:
        return np.empty(shape, np.float32)
    return buf


def phase_index(rect_phase: np.ndarray, gmax: float, binw: float) -> tuple[np.ndarray, float]:
    """Per rectified row, the first column of a monotonic bracket covering each phase bin.

    Returns (table int32 (rows, bins), phase of bin 0).  Lets the matcher jump straight to a
    phase instead of scanning the row (O(1) per pixel, also for pixels with no match).
    """
    lo, hi = _finite_range(rect_phase)
    if not lo <= hi:
        return np.full((rect_phase.shape[0], 1), -1, np.int32), 0.0
    p0 = float(lo)
    nb = int((float(hi) - p0) / binw) + 2
    T = np.empty((rect_phase.shape[0], nb), np.int32)
    _table_kernel(rect_phase, p0, float(binw), float(gmax), T)
    return T, p0



@njit(cache=True, nogil=True, inline="always")
def _lerp(a, b, t, interp):  # pragma: no cover - numba
    """The phase between rows, ``a`` + (``b`` - ``a``) ``t`` (the difference in float32, as the
    samples); ``a`` itself when ``interp`` is False (``t`` 0: a NaN ``b`` must not leak in)."""
    if not interp:
        return np.float64(a)
    return a + (b - a) * t


@njit(cache=True, nogil=True)
def _match_rows_any(left, src, lu, lv, Rm, T, p0, binw, dmin, dmax, cxo, gmax, max_walk, edge, out,
                    spans, y0, y1):  # pragma: no cover - numba
    """Rows ``y0..y1`` of both matchers, one loop so that the walk is written once.

    ``left`` True (:func:`match_left`): the phase ``src`` of the original left grid at the
    rectified position (``lu``, ``lv``) is found on the right rectified phase ``Rm`` (bilinear
    between its rows), ``out`` = the right rectified x; False (:func:`match_rows`): the right
    rectified phase ``src`` is found on the same row of the left rectified phase ``Rm``, ``out``
    = the disparity.  Each pixel first walks at most ``max_walk`` px from its neighbour's
    disparity (phase is monotonic along a row on smooth surfaces), then from the row's phase
    index ``T`` (the first column of a monotonic bracket covering each phase bin of width
    ``binw`` above ``p0``), at most 12 px; a bracket ``a <= p <= b`` with ``0 < b - a <= gmax``
    gives the sub-pixel crossing; at the edge of valid data (one of ``a``, ``b`` NaN) the phase
    is extrapolated linearly by at most ``edge`` px from the last two valid samples
    (silhouettes: the outermost right pixels are lost to the 2 x 2 remap, and a grazing strip of
    the left image maps there).

    The walk is written out here rather than in inlined helpers: numba's inlining of a helper
    that loops over an array argument leaves a reference-count increment and decrement of the
    array per call, which cost more than the whole walk."""
    W = src.shape[1]
    Hr = Rm.shape[0]
    Wr = Rm.shape[1]
    nb = T.shape[1]
    nan = np.float32(np.nan)
    for y in range(y0, y1):
        have = False
        dprev = 0.5 * (dmin + dmax) if left else 0.0
        iprev = 0  # the bracket's column of the last match (while ``have``)
        bprev = 0.0  # and that pixel's ``base``
        s0 = spans[y, 0]
        s1 = spans[y, 1]
        for x in range(0, s0):
            out[y, x] = nan
        for x in range(s1, W):
            out[y, x] = nan
        for x in range(s0, s1):
            out[y, x] = nan
            p = src[y, x]
            if math.isnan(p):
                continue
            if left:
                vr = lv[y, x]
                j0 = math.floor(vr)
                t = vr - j0
                if j0 < 0 or j0 + 1 >= Hr:
                    continue
                base = lu[y, x] - cxo  # right x = ur - cxo - d, cxo = cx1 - cx2
                xlo = math.floor(base - dmax)
                xhi = math.ceil(base - dmin) + 1
                xg = base - dprev
            else:
                j0 = y
                t = 0.0
                base = x + cxo  # left rectified x = x + cxo + d
                xlo = math.floor(base + dmin)
                xhi = math.ceil(base + dmax) + 1
                xg = base + dprev
            lo = max(xlo, 0)
            hi = min(xhi, Wr - 1)
            interp = t != 0.0
            j1 = j0 + 1 if interp else j0
            xs = -1.0
            inext = 0
            # The common case, the neighbour's bracket moved by the step in ``base``: guessed
            # from the last bracket's column, not from ``dprev``, so that this pixel's loads and
            # division need not wait for the last one's (``dprev`` -> ``xg`` -> column was a
            # chain of some 60 cycles through every pixel of the row).  Taken only where the
            # walk below would start at the guessed column and stop there at once: the result
            # is the walk's.
            ig = iprev + math.floor(base - bprev + 0.5)
            if have and max_walk > 0 and ig >= lo and ig < hi:
                a = _lerp(Rm[j0, ig], Rm[j1, ig], t, interp)
                b = _lerp(Rm[j0, ig + 1], Rm[j1, ig + 1], t, interp)
                if a <= p and p <= b and b - a <= gmax and b > a and math.floor(xg) == ig:
                    xs = ig + (p - a) / (b - a)
                    inext = ig
            if xs < 0.0:  # the walk
                for attempt in range(2 if hi > lo else 0):
                    if attempt == 0:  # from the neighbour's disparity
                        if not have or max_walk <= 0:
                            continue
                        i = math.floor(xg)
                        nsteps = max_walk
                    else:  # from the row's phase index
                        kb = int((p - p0) / binw)
                        if kb < 0 or kb >= nb:
                            break
                        i = T[j0, kb]
                        if i < 0 and kb + 1 < nb:
                            i = T[j0, kb + 1]
                        if i < 0 or i < lo or i >= hi:
                            break
                        nsteps = 12
                    if i < lo:
                        i = lo
                    if i >= hi:
                        i = hi - 1
                    a = _lerp(Rm[j0, i], Rm[j1, i], t, interp)
                    b = _lerp(Rm[j0, i + 1], Rm[j1, i + 1], t, interp)
                    found = -1.0
                    for _ in range(nsteps):
                        if math.isnan(a) or math.isnan(b):  # the edge of valid data
                            if not math.isnan(a) and math.isnan(b) and p > a and i - 1 >= lo:
                                a0 = _lerp(Rm[j0, i - 1], Rm[j1, i - 1], t, interp)
                                g = a - a0
                                if g > 0.0 and g <= gmax:
                                    f = (p - a) / g
                                    if f <= edge:
                                        found = i + f
                            elif math.isnan(a) and not math.isnan(b) and p < b and i + 2 <= hi:
                                b1 = _lerp(Rm[j0, i + 2], Rm[j1, i + 2], t, interp)
                                g = b1 - b
                                if g > 0.0 and g <= gmax:
                                    f = (b - p) / g
                                    if f <= edge:
                                        found = i + 1 - f
                            break
                        if a <= p and p <= b:
                            if b - a <= gmax and b > a:
                                found = i + (p - a) / (b - a)
                            break
                        if p < a:
                            if i <= lo:
                                break
                            i -= 1
                            b = a
                            a = _lerp(Rm[j0, i], Rm[j1, i], t, interp)
                        else:
                            if i + 1 >= hi:
                                break
                            i += 1
                            a = b
                            b = _lerp(Rm[j0, i + 1], Rm[j1, i + 1], t, interp)
                    if found >= 0.0:
                        xs = found
                        break
                if xs < 0.0:
                    have = False
                    continue
                inext = math.floor(xs)
            if left:
                out[y, x] = xs
                dprev = base - xs
            else:
                out[y, x] = xs - base
                dprev = xs - base
            iprev = inext  # on the fast path not ``floor(xs)``, which would wait for the division
            bprev = base
            have = True


@njit(cache=True, nogil=True, parallel=True)
def _match_kernel(left, src, lu, lv, Rm, T, p0, binw, dmin, dmax, cxo, gmax, max_walk, edge, out,
                  spans):  # pragma: no cover - numba
    H = src.shape[0]
    for c in prange(NCHUNKS):
        _match_rows_any(left, src, lu, lv, Rm, T, p0, binw, dmin, dmax, cxo, gmax, max_walk, edge, out,
                        spans, c * H // NCHUNKS, (c + 1) * H // NCHUNKS)


def match_left(phase_left: np.ndarray, rect: Rectification, right_rect_phase: np.ndarray,
               dmin: float, dmax: float, gmax: float, max_walk: int = 6,
               edge_px: float = EDGE_PX, *, out: np.ndarray | None = None,
               spans: np.ndarray | None = None) -> np.ndarray:
    """Right rectified x (float32 (H, W), NaN where unmatched) for every left pixel.

    ``edge_px``: how far (px) the phase may be extrapolated past the last valid right sample;
    ``out``: optional float32 (H, W) array to write into (reused across calls); ``spans``:
    optional int32 (H, 2) column span per row outside which ``phase_left`` is all NaN
    (:func:`scanner.stereo.fused.row_spans`): only the spans are searched."""
    _check_map("phase_left", phase_left)
    _check_map("right_rect_phase", right_rect_phase)
    out = _out(out, phase_left.shape)
    binw = 0.5 * gmax
    T, p0 = phase_index(right_rect_phase, gmax, binw)
    H, W = phase_left.shape
    if spans is None or spans.shape != (H, 2) or spans.dtype != np.int32:
        spans = np.empty((H, 2), np.int32)
        spans[:, 0] = 0
        spans[:, 1] = W
    _match_kernel(True, phase_left, rect.left_u, rect.left_v, right_rect_phase, T, p0, binw, float(dmin),
                  float(dmax), float(rect.cx1 - rect.cx2), float(gmax), int(max_walk),
                  float(edge_px), out, spans)
    return out


def match_rows(right_rect: np.ndarray, left_rect: np.ndarray, rect: Rectification, dmin: float,
               dmax: float, gmax: float, max_walk: int = 6, edge_px: float = EDGE_PX, *,
               out: np.ndarray | None = None) -> np.ndarray:
    """Disparity (px, float32 on the right rectified grid, NaN unmatched) right -> left
    (``out``: optional float32 array of that shape to write into)."""
    _check_map("right_rect", right_rect)
    _check_map("left_rect", left_rect)
    out = _out(out, right_rect.shape)
    binw = 0.5 * gmax
    T, p0 = phase_index(left_rect, gmax, binw)
    H, W = right_rect.shape
    spans = np.empty((H, 2), np.int32)
    spans[:, 0] = 0
    spans[:, 1] = W
    no_map = np.empty((1, 1), np.float64)
    _match_kernel(False, right_rect, no_map, no_map, left_rect, T, p0, binw, float(dmin), float(dmax),
                  float(rect.cx1 - rect.cx2), float(gmax), int(max_walk), float(edge_px), out, spans)
    return out
