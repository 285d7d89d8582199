"""Edge-aware smoothing of unwrapped phase in the pixel domain, before matching.

Units and frames.  Input and output are unwrapped phase maps in rad, float32 (H, W) on a
camera's ORIGINAL (distorted) pixel grid, NaN = invalid; the filters never average across an
invalid pixel or a phase jump.  Radii and window sizes are in px (taps); ``tau_rad`` is the
largest accepted phase step in rad per pixel of distance, ``kappa_rad`` the curvature / kink
gate in rad.

* :func:`smooth_phase_sg` (default, ``smooth_filter="sg"``) - separable quadratic
  Savitzky-Golay fit over the largest clean symmetric window; exact on locally cubic phase, so
  curved surfaces are not biased.  :func:`sg_coefficients` gives its tap weights.
* :func:`smooth_phase` (``smooth_filter="box"``) - the former separable box filter that only
  averages full, jump-free windows (symmetric windows keep it unbiased on linear ramps).
"""

from __future__ import annotations

import logging

import numpy as np
from numba import njit, prange

from scanner.errors import ParameterError
from scanner.stereo._common import NCHUNKS, _check_map

__all__ = ["sg_coefficients", "smooth_phase", "smooth_phase_sg"]

log = logging.getLogger(__name__)

#: :func:`smooth_phase_sg`'s step gates of the horizontal and the vertical pass, in units of its
#: kink gate ``kappa_rad`` (a pass keeps a pixel's centre value where the kink gate trips and the
#: 3-mean's offset exceeds this too)
STEP_GATE_H = 12.0
STEP_GATE_V = 3.0
#: ... and the least they may be, rad (the default code's gates: its kink gate is 0.0157 rad).
#: The phase noise is in rad whatever the period, while the kink gate shrinks with a longer
#: period (64 px: 0.0039 rad): without a floor the noise would trip them there.
STEP_FLOOR_H_RAD = 0.188
STEP_FLOOR_V_RAD = 0.047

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


def _buffer(buf: np.ndarray | None, like: np.ndarray) -> np.ndarray:
    """``buf`` when it is a C-contiguous float32 array of ``like``'s shape (not ``like`` itself),
    else a new one."""
    if (buf is None or buf.shape != like.shape or buf.dtype != np.float32 or not buf.flags.c_contiguous
            or np.shares_memory(buf, like)):
        return np.empty_like(like)
    return buf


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
def _sg_value(acc1, acc, m, kappa, kappa_step):  # pragma: no cover - numba
    """The SG offset ``acc`` unless the window is >= 5 taps and it differs from the 3-mean
    offset ``acc1 / 3`` by more than ``kappa`` (a kink, not a smooth curve), then the 3-mean;
    or, when the 3-mean's own offset exceeds ``kappa_step`` too (the pixel sits on a step, and
    its two neighbours lie on different surfaces), no offset: the centre value."""
    m3 = acc1 * np.float32(1.0 / 3.0)
    if m >= 2 and abs(acc - m3) > kappa:
        if abs(m3) > kappa_step:
            return np.float32(0.0)
        return m3
    return acc


@njit(cache=True, nogil=True)
def _sg_tap(c, a, b, a1, b1, k, tau, alive, s0, s2, acc1, m):  # pragma: no cover - numba
    """Tap ``k`` of the SG windows of the pixels of ``c`` (their values): ``a``/``b`` hold the
    new samples on either side, ``a1``/``b1`` their inner neighbours, all indexed by the pixel
    (the caller passes offset views of one length).  A window grows while both new steps are <=
    tau (NaN fails) and stays stopped once one fails (``alive``).  Branch-free and indexed from
    0 (numba's negative-index wraparound on an index of unknown sign made the addresses
    non-affine and kept LLVM from vectorising it), so the loop vectorises."""
    kk = np.float32(k * k)
    t = np.float32(tau)
    zero = np.float32(0.0)
    n = c.shape[0]
    one = np.int32(1)
    for x in range(n):
        # the tests as booleans (int32 & int32 is int64 in numba's typing: the vector code
        # widened every lane to 64 bits and packed it back)
        okb = (alive[x] != 0) & (abs(a[x] - a1[x]) <= t) & (abs(b[x] - b1[x]) <= t)
        ok = one if okb else np.int32(0)
        alive[x] = ok
        d = (a[x] - c[x]) + (b[x] - c[x])
        d = d if okb else zero
        s0[x] += d
        s2[x] += kk * d
        m[x] = np.int32(m[x] + ok)
    if k == 1:
        for x in range(n):
            acc1[x] = s0[x]


@njit(cache=True, nogil=True, inline="always")
def _sg_step(ok, a, b, a1, b1, c, t, kk, s0, s2, m):  # pragma: no cover - numba
    """One tap of :func:`_sg_tap` on one pixel's window state held in registers."""
    okb = ok & (abs(a - a1) <= t) & (abs(b - b1) <= t)
    d = (a - c) + (b - c)
    d = d if okb else np.float32(0.0)
    return okb, s0 + d, s2 + kk * d, np.int32(m + (np.int32(1) if okb else np.int32(0)))


@njit(cache=True, nogil=True)
def _sg_tap4(c, am, a0, a1, a2, a3, bm, b0, b1, b2, b3, k, tau, alive, s0, s2, acc1,
             m):  # pragma: no cover - numba
    """Taps ``k .. k + 3`` of :func:`_sg_tap` in one loop: ``a0..a3`` / ``b0..b3`` the samples
    at distance ``k .. k + 3`` on either side, ``am`` / ``bm`` those at ``k - 1``.  Each pixel's
    window state stays in registers over the four taps instead of four loads and stores of
    alive, s0, s2 and m (the tap loop is bound by its memory operations); the same operations in
    the same order per pixel, so bit for bit the four single taps."""
    t = np.float32(tau)
    k0 = np.float32(k * k)
    k1 = np.float32((k + 1) * (k + 1))
    k2 = np.float32((k + 2) * (k + 2))
    k3 = np.float32((k + 3) * (k + 3))
    first = k == 1
    for x in range(c.shape[0]):
        cx = c[x]
        ok = alive[x] != 0
        S0 = s0[x]
        S2 = s2[x]
        M = m[x]
        ok, S0, S2, M = _sg_step(ok, a0[x], b0[x], am[x], bm[x], cx, t, k0, S0, S2, M)
        if first:
            acc1[x] = S0
        ok, S0, S2, M = _sg_step(ok, a1[x], b1[x], a0[x], b0[x], cx, t, k1, S0, S2, M)
        ok, S0, S2, M = _sg_step(ok, a2[x], b2[x], a1[x], b1[x], cx, t, k2, S0, S2, M)
        ok, S0, S2, M = _sg_step(ok, a3[x], b3[x], a2[x], b2[x], cx, t, k3, S0, S2, M)
        alive[x] = np.int32(1) if ok else np.int32(0)
        s0[x] = S0
        s2[x] = S2
        m[x] = M


@njit(cache=True, nogil=True)
def _sg_finish(c, s0, s2, acc1, m, A, B, kappa, kappa_step, o):  # pragma: no cover - numba
    """``o = c + SG offset`` with the kink and step gates (see :func:`_sg_value`) for the
    pixels of ``c`` (views of one length, from index 0)."""
    ks = np.float32(kappa_step)
    for x in range(c.shape[0]):
        mm = m[x]
        o[x] = c[x] + _sg_value(acc1[x], A[mm] * s0[x] - B[mm] * s2[x], mm, kappa, ks)


@njit(cache=True, nogil=True)
def _valid_span(row):  # pragma: no cover - numba
    """First and one-past-last non-NaN column of a row (x0 == x1 when none)."""
    W = row.shape[0]
    x0 = 0
    while x0 < W and row[x0] != row[x0]:
        x0 += 1
    x1 = W
    while x1 > x0 and row[x1 - 1] != row[x1 - 1]:
        x1 -= 1
    return x0, x1


@njit(cache=True, nogil=True, inline="always")
def _open_row(src, o):  # pragma: no cover - numba
    """The valid span (x0, x1) of ``src``; ``o`` NaN outside it."""
    x0, x1 = _valid_span(src)
    nan = np.float32(np.nan)
    for x in range(0, x0):
        o[x] = nan
    for x in range(x1, o.shape[0]):
        o[x] = nan
    return x0, x1


@njit(cache=True, nogil=True)
def _sg_reset(c, alive, s0, s2, acc1, m):  # pragma: no cover - numba
    for x in range(c.shape[0]):
        alive[x] = np.int32(c[x] == c[x])
        s0[x] = 0.0
        s2[x] = 0.0
        acc1[x] = 0.0
        m[x] = 0


@njit(cache=True, nogil=True)
def _sg_h_rows(phase, R, tau, kappa, kappa_step, A, B, out, y0, y1):  # pragma: no cover - numba
    """Horizontal SG pass (see :func:`smooth_phase_sg`): the window grows one tap per side
    while both new steps are <= tau (NaN fails); weights ``A_m - B_m k^2`` (k >= 1).

    Tap-major over row buffers (the x loops vectorise); only the span between a row's first
    and last valid pixel is worked on, NaN outside it."""
    W = phase.shape[1]
    alive = np.empty(W, np.int32)
    s0 = np.empty(W, np.float32)
    s2 = np.empty(W, np.float32)
    acc1 = np.empty(W, np.float32)
    m = np.empty(W, np.int32)
    for y in range(y0, y1):
        row = phase[y]
        o = out[y]
        x0, x1 = _open_row(row, o)
        if x1 <= x0:
            continue
        _sg_reset(row[x0:x1], alive[x0:x1], s0[x0:x1], s2[x0:x1], acc1[x0:x1], m[x0:x1])
        k = 1
        while k <= R:
            # four taps at once on the pixels at least k + 3 px from the border (_sg_tap4), the
            # pixels nearer it (and a remainder of fewer than four taps) one tap at a time
            four = k + 3 <= R
            lo4 = max(x0, k + 3) if four else x1
            hi4 = min(x1, W - k - 3) if four else x1
            if hi4 <= lo4:
                lo4 = hi4 = x1
            for kk in range(k, k + 4 if four else k + 1):
                for x in range(x0, min(kk, x1)):  # within kk px of the border: no kk-tap window
                    alive[x] = 0
                for x in range(max(W - kk, x0), x1):
                    alive[x] = 0
                for lo, hi in ((max(x0, kk), min(lo4, W - kk)), (max(hi4, kk), min(x1, W - kk))):
                    if hi > lo:
                        # views offset so that index x is the pixel: a[x] = row[x - kk], b[x] = row[x + kk]
                        _sg_tap(row[lo:hi], row[lo - kk:hi - kk], row[lo + kk:hi + kk],
                                row[lo - kk + 1:hi - kk + 1], row[lo + kk - 1:hi + kk - 1], kk, tau,
                                alive[lo:hi], s0[lo:hi], s2[lo:hi], acc1[lo:hi], m[lo:hi])
            if hi4 > lo4:
                lo, hi = lo4, hi4
                _sg_tap4(row[lo:hi], row[lo - k + 1:hi - k + 1], row[lo - k:hi - k],
                         row[lo - k - 1:hi - k - 1], row[lo - k - 2:hi - k - 2], row[lo - k - 3:hi - k - 3],
                         row[lo + k - 1:hi + k - 1], row[lo + k:hi + k], row[lo + k + 1:hi + k + 1],
                         row[lo + k + 2:hi + k + 2], row[lo + k + 3:hi + k + 3], k, tau, alive[lo:hi],
                         s0[lo:hi], s2[lo:hi], acc1[lo:hi], m[lo:hi])
            k += 4 if four else 1
        _sg_finish(row[x0:x1], s0[x0:x1], s2[x0:x1], acc1[x0:x1], m[x0:x1], A, B, kappa, kappa_step,
                   o[x0:x1])


@njit(cache=True, nogil=True)
def _sg_v_rows(hs, R, tau, kappa, kappa_step, A, B, out, y0, y1):  # pragma: no cover - numba
    """Vertical SG pass over the horizontal result ``hs`` (same rules), tap-major over row
    buffers like :func:`_sg_h_rows`: tap ``k`` of output row y reads rows y -+ k and y -+ (k - 1)
    (all within the 2R + 1 rows that stay in cache), so the x loops vectorise instead of a
    per-pixel walk with an early exit.  ``tau`` must be exact in float32 (the caller rounds it
    down), so the float32 step test equals the former float64 one."""
    H, W = hs.shape
    alive = np.empty(W, np.int32)
    s0 = np.empty(W, np.float32)
    s2 = np.empty(W, np.float32)
    acc1 = np.empty(W, np.float32)
    m = np.empty(W, np.int32)
    for y in range(y0, y1):
        o = out[y]
        h = hs[y]
        x0, x1 = _open_row(h, o)
        if x1 <= x0:
            continue
        _sg_reset(h[x0:x1], alive[x0:x1], s0[x0:x1], s2[x0:x1], acc1[x0:x1], m[x0:x1])
        k = 1
        while k <= R:
            if y - k < 0 or y + k >= H:  # no k-tap window on this row (nor a wider one)
                break
            if k + 3 <= R and y - k - 3 >= 0 and y + k + 3 < H:  # four taps at once (_sg_tap4)
                _sg_tap4(h[x0:x1], hs[y - k + 1, x0:x1], hs[y - k, x0:x1], hs[y - k - 1, x0:x1],
                         hs[y - k - 2, x0:x1], hs[y - k - 3, x0:x1], hs[y + k - 1, x0:x1], hs[y + k, x0:x1],
                         hs[y + k + 1, x0:x1], hs[y + k + 2, x0:x1], hs[y + k + 3, x0:x1], k, tau,
                         alive[x0:x1], s0[x0:x1], s2[x0:x1], acc1[x0:x1], m[x0:x1])
                k += 4
                continue
            _sg_tap(h[x0:x1], hs[y - k, x0:x1], hs[y + k, x0:x1], hs[y - k + 1, x0:x1],
                    hs[y + k - 1, x0:x1], k, tau, alive[x0:x1], s0[x0:x1], s2[x0:x1], acc1[x0:x1],
                    m[x0:x1])
            k += 1
        _sg_finish(h[x0:x1], s0[x0:x1], s2[x0:x1], acc1[x0:x1], m[x0:x1], A, B, kappa, kappa_step,
                   o[x0:x1])


@njit(cache=True, nogil=True, parallel=True)
def _sg_par(phase, R, tau, tau_v, kappa, ks_h, ks_v, A, B, hs, out, nchunks):  # pragma: no cover - numba
    H = phase.shape[0]
    for c in prange(nchunks):
        _sg_h_rows(phase, R, tau, kappa, ks_h, A, B, hs, c * H // nchunks, (c + 1) * H // nchunks)
    for c in prange(nchunks):
        _sg_v_rows(hs, R, tau_v, kappa, ks_v, A, B, out, c * H // nchunks, (c + 1) * H // nchunks)


def smooth_phase_sg(phase: np.ndarray, radius: int, tau_rad: float = 1.5,
                    kappa_rad: float = 1e9, *, step_gate_h: float = STEP_GATE_H,
                    step_gate_v: float = STEP_GATE_V, out: np.ndarray | None = None,
                    work: np.ndarray | None = None) -> np.ndarray:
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
    would spread the error), the 3-mean is used.  Step gates: where the kink gate trips and the
    3-mean's own offset exceeds ``step_gate_h * kappa_rad`` (horizontal pass) or ``step_gate_v
    * kappa_rad`` (vertical pass), but at least ``STEP_FLOOR_H_RAD`` / ``STEP_FLOOR_V_RAD``,
    too, the pixel keeps its centre value.  Across a depth step
    that stays under ``tau_rad`` (a crease or a fold the camera sees steeply, under the lip or
    the chin) the 3-mean mixes the two surfaces as the fit would.  In the vertical pass the
    centre value has been smoothed along its own row already, so a low gate (3) pays; in the
    horizontal pass it is the raw, noisy phase on the fringes' steep slope, so only a clear
    step (12) takes it.  ``inf`` turns a gate off.  ``phase``: float32 (H, W), NaN = invalid.
    ``out`` / ``work``: optional float32 arrays of the phase's shape for the result and the
    horizontal pass (a caller's buffers reused across calls; neither may be ``phase``).
    """
    _check_map("phase", phase)
    if radius <= 0:
        return phase
    A, B = _sg_ab(int(radius))
    hs = _buffer(work, phase)
    out = _buffer(out, phase)
    # the vertical pass compares float32 steps against the largest float32 <= tau: the same
    # test as against tau itself (the horizontal pass rounds tau to the nearest float32)
    t32 = np.float32(tau_rad)
    if float(t32) > float(tau_rad):
        t32 = np.nextafter(t32, np.float32(-np.inf))
    if not (step_gate_h > 0 and step_gate_v > 0):
        raise ParameterError(f"step gates {step_gate_h!r}, {step_gate_v!r} must be > 0 (inf: off)")
    _sg_par(phase, int(radius), float(tau_rad), float(t32), float(kappa_rad),
            max(float(step_gate_h) * float(kappa_rad), STEP_FLOOR_H_RAD),
            max(float(step_gate_v) * float(kappa_rad), STEP_FLOOR_V_RAD), A, B, hs, out, NCHUNKS)
    return out
