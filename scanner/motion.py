"""Motion of the subject during one sequence: per-pixel detection, a per-scan estimate, compensation.

A phase-shifting codec assumes the scene is still while its N phase frames are taken.  When it
moves, the phase of a pixel drifts by ``omega`` rad per frame: ``I_n = A + B cos(phi + omega
tau_n - delta_n)`` (``tau_n``: frame index of step n minus the group's mean index, ``delta_n``: the
step's shift).  Linearised about the still solution ``(A, B cos phi, B sin phi)`` (the codec's
least-squares fit), ``omega`` is one more least-squares unknown; its regressor ``g_n = -tau_n (B
sin phi cos delta_n - B cos phi sin delta_n)`` projected off the still basis gives it in two extra
dot products per pixel (:func:`phase_rate`).  That estimate is biased on binary fringes (their
odd harmonics leak into the drift regressor: 0.0015 rad/frame, 1.4 mm/s on the still head), so
where the group splits into two solvable halves by shift ([0, pi) and [pi, 2 pi), at least one
frame apart in time) the rate is the wrapped phase difference of the two halves over their time
apart instead: both halves see the same odd-harmonic error.  From it:

* **per-pixel consistency**: the fit residual left after the still + drift model, relative to
  the modulation (``rho = ||r|| / (B sqrt(N - 4))``); a pixel whose frames do not follow a moving
  sinusoid (a blinking lid, a fringe-order boundary crossed mid-sequence) has a large ``rho``
  and is dropped (``ReconstructParams.motion_max_residual``);
* **phase correction** (ripple): the still fit of a drifting phase is biased by ``-omega L g``
  (``L`` the still least-squares rows); the spatially smoothed ``omega`` corrects it, so the
  phase refers to the group's mean frame time;
* **per-scan velocity** (:func:`estimate_velocity`): the phase rate of a left pixel is a rate of
  the projector coordinate ``dx_p/dt = omega fps P / (2 pi)``; through the calibrated projector
  it is the rate ``ds/dt`` of the distance along the pixel's ray.  A rigidly translating surface
  with normal ``n`` gives ``(n . r) ds/dt = n . v``: a robust least-squares fit of ``v`` (mm/s,
  left camera frame) over the scan's points; ``motion_mm_s = |v|``.  Lateral motion is seen
  through the surface's slope, axial motion directly; a head turn reads as a large ``v``.
  Where the output group has no halves, the rate comes from two groups' positions
  (:func:`_group_pair`, the heterodyne code) or, with neither (a 4-step set alone: the
  stereo-phase code's fine set), from the group's own linearised drift solved by least squares
  over a box of pixels instead of per pixel (:meth:`MotionAnalyser.regression_rate`).
* **compensation**: each point moves along its own ray by ``-(ds/dt) dt`` (``ds/dt`` from the
  fitted ``v``, ``|n . r|`` floored at 0.15 on grazing points, ``dt`` from the phase frames'
  mean time to a requested reference instant), so the cloud is the surface at that instant.
  By default a cloud represents the phase frames' own mean time (docs/reconstruction.md "Which
  instant a cloud represents"): ``dt`` is 0 and nothing moves; the compensation runs only when
  a caller asks for the sequence's middle (``ReconstructParams.motion_reference``).

* **local inconsistency** (:func:`inconsistent_pixels`; a blink, a lid or a mouth moving on a
  still face): a part of the surface that moves unlike its surroundings during the phase frames.
  Two measures, each smoothed over a small box (radius 4 px) minus its mean over a large one
  (radius 18 px), so that any motion that is smooth over the face (drift, tremor, a turn)
  cancels (radii and growth are for a 640 px wide image and scale with the width): (a) the
  phase rate ``omega`` above (a lid closing or opening between the early and
  late halves of the group), (b) the wrapped phase difference of the group's inner and outer
  frames in time order (equal mean times, so a drift cancels; a lid closed over the middle
  frames only, which (a) cannot see, shows here).  Pixels where (a) exceeds
  ``blink_rate_rad`` (rad/frame) or (b) ``blink_phase_rad`` (rad), grown by ``blink_grow_px``,
  are dropped.  (a) runs only where the group splits into two halves by shift, (b) only where
  its inner and outer frames (a quarter of the group each side) are 3+ frames each and
  solvable: a 4-step group gets neither.  The per-pixel residual ``rho`` and the Gray-order vs
  phase agreement were measured and do not separate the blink's bad points (they stay inside the still head's
  spread): docs/reconstruction.md.

Implementation: numba kernels over row bands (scanner.stereo's ``NCHUNKS``), one pass over the
group's frames per row into row scratch (float32 sums, float64 per-pixel algebra) for the rate,
the residual and the inner/outer difference; the box means as sliding column sums and padded
row prefix sums, on each row's span of finite values; the velocity fit's sample (a regular
grid of at most 16k kept pixels: box-mean rate, normal, projector px per mm along the ray) in
one kernel that visits only the grid rows' boxes, so its cost is that of the sample, not of the
frame; the compensation in two passes (ray shifts from the unmoved map, then the moves).  The
former numpy formulation is the reference of tests/test_motion_kernels.py.

Needs: the codec's phase groups (:meth:`scanner.codecs.base.Codec.phase_groups`) and, for the
velocity and the compensation, a calibration with a projector block; without one only the
per-pixel measures run and ``motion_mm_s`` is absent.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numba import njit, prange

from scanner.calib import ProjectorModel, StereoCalibration
from scanner.decode import atan2_pos
from scanner.errors import ParameterError
from scanner.stereo._common import NCHUNKS
from scanner.stereo.fused import compensate_along_rays  # the one kernel (also the fused path's)
from scanner.stereo.triangulate import _project_x  # the projector model of the trinocular check

__all__ = ["MotionAnalyser", "MotionEstimate", "PhaseGroup", "compensate", "estimate_velocity",
           "inconsistent_pixels", "phase_rate"]

log = logging.getLogger("scanner.motion")


@dataclass(frozen=True)
class PhaseGroup:
    """The phase frames of one fringe period: frame indices (projection order), shifts (rad) and
    the period (projector px); ``finest`` marks a group whose phase is part of the codec's output
    phase (one group for most codecs; all three for the heterodyne codec, whose output is the
    weighted mean of its sets' positions): the output refers to their mean frame time, and the
    per-pixel measures run on the first of them."""

    frame_idx: tuple[int, ...]
    shifts_rad: tuple[float, ...]
    period_px: float
    finest: bool = True


@dataclass(frozen=True)
class _GroupBasis:
    idx: np.ndarray  # (N,)
    lsq: np.ndarray  # (3, N) still least-squares rows
    u_perp: np.ndarray  # (N,) tau cos delta, projected off the still basis
    w_perp: np.ndarray
    uu: float
    uw: float
    ww: float
    Lu: np.ndarray  # (3,) L @ (tau cos delta)
    Lw: np.ndarray
    proj: np.ndarray  # (N, N) projector off the still basis
    mean_frame: float
    period_px: float
    #: (3, N) still least-squares rows of the early and the late half of the group (zero
    #: outside), and the time between their mean frames; None when a half cannot be solved
    halves: tuple[np.ndarray, np.ndarray, float] | None = None
    #: (3, N) still least-squares rows of the inner and the outer frames in time order (zero
    #: elsewhere); None when either set cannot be solved
    inner_outer: tuple[np.ndarray, np.ndarray] | None = None
    #: (N,) float32 cos / sin of the shifts
    cos_d: np.ndarray | None = None
    sin_d: np.ndarray | None = None

    @classmethod
    def of(cls, g: PhaseGroup) -> _GroupBasis:
        idx = np.asarray(g.frame_idx, np.int64)
        d = np.asarray(g.shifts_rad, np.float64)
        if len(idx) < 4:
            raise ParameterError("motion: a phase group needs >= 4 frames to see a drift")
        D = np.stack([np.ones_like(d), np.cos(d), np.sin(d)], 1)
        L = np.linalg.pinv(D)
        Q = np.eye(len(d)) - D @ L
        tau = idx - idx.mean()
        u, w = tau * np.cos(d), tau * np.sin(d)
        up, wp = Q @ u, Q @ w
        # halves by shift: [0, pi) and [pi, 2 pi) (in projection order these are the early and
        # the late frames); used only when both are solvable and at least one frame apart
        dm = np.mod(d, 2 * math.pi)
        halves = None
        parts = []
        for sel in (np.flatnonzero(dm < math.pi - 1e-9), np.flatnonzero(dm >= math.pi - 1e-9)):
            if len(sel) < 3 or np.linalg.matrix_rank(D[sel]) < 3:
                break
            rows = np.zeros((3, len(idx)))
            rows[:, sel] = np.linalg.pinv(D[sel])
            parts.append((rows, float(idx[sel].mean())))
        if len(parts) == 2 and abs(parts[1][1] - parts[0][1]) >= 1.0:
            halves = (parts[0][0], parts[1][0], parts[1][1] - parts[0][1])
        io = None
        order = np.argsort(idx)
        q = len(idx) // 4
        sets = (order[q:len(idx) - q], np.concatenate([order[:q], order[len(idx) - q:]]))
        if q >= 1 and all(len(t) >= 3 and np.linalg.matrix_rank(D[t]) == 3 for t in sets):
            rows_io = []
            for t in sets:
                rows = np.zeros((3, len(idx)))
                rows[:, t] = np.linalg.pinv(D[t])
                rows_io.append(rows)
            io = (rows_io[0], rows_io[1])
        return cls(idx, L, up, wp, float(up @ up), float(up @ wp), float(wp @ wp), L @ u, L @ w, Q,
                   float(idx.mean()), float(g.period_px), halves, io, np.cos(d).astype(np.float32),
                   np.sin(d).astype(np.float32))

    @property
    def scalars(self) -> np.ndarray:
        """float64 [uu, uw, ww, Lu_c, Lu_s, Lw_c, Lw_s, halves' time apart (frames), dof] for
        the rate kernel."""
        dt = self.halves[2] if self.halves is not None else 1.0
        return np.array([self.uu, self.uw, self.ww, self.Lu[1], self.Lu[2], self.Lw[1], self.Lw[2], dt,
                         max(len(self.idx) - 4, 1)], np.float64)

    def coef(self, with_io: bool) -> tuple[np.ndarray, int, int]:
        """(K, N) float32 rows of the linear combinations of the group's frames that the rate
        kernel accumulates: the still fit (A, c, s), the drift regressors ``u_perp``,
        ``w_perp``, the halves' (c, s) early then late, the inner/outer frames' (c, s)
        (``with_io``); and the first row of the halves and of inner/outer (-1: absent)."""
        rows = [self.lsq, self.u_perp[None], self.w_perp[None]]
        k_half = k_io = -1
        if self.halves is not None:
            k_half = 5
            rows += [self.halves[0][1:], self.halves[1][1:]]
        if with_io and self.inner_outer is not None:
            k_io = sum(len(r) for r in rows)
            rows += [self.inner_outer[0][1:], self.inner_outer[1][1:]]
        return np.ascontiguousarray(np.concatenate(rows, 0), np.float32), k_half, k_io


def phase_rate(frames: np.ndarray, group: PhaseGroup, mask: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel phase drift ``omega`` (rad per frame), normalised residual ``rho`` and the
    still-fit bias ``dphi`` (rad) that ``omega`` causes, for one camera's ``frames`` (F, H, W)
    over ``mask`` (H, W; default all); (H, W) float32 each, NaN outside the mask."""
    b = _GroupBasis.of(group)
    H, W = frames.shape[1:]
    sel = np.ones((H, W), np.float32) if mask is None else np.where(mask, np.float32(0), np.float32(np.nan))
    om, rho, dphi, _ = _rates(frames, b, sel, want_dphi=True, want_io=False)
    return om, rho, dphi


# --- numba kernels -------------------------------------------------------------------------------
# Row bands are spread over numba's threads (scanner.stereo's NCHUNKS); each band allocates its
# row scratch once.  A pixel takes part where the phase map given is finite (the codec's valid
# pixels); every output is NaN elsewhere.  Linear combinations of the frames accumulate in
# float32 (the frames are <= 16-bit counts, as the decoder), per-pixel algebra is float64.

_INF = np.inf


@njit(cache=True, nogil=True, inline="always")
def _wrap_atan2(y, x):  # pragma: no cover - numba
    """atan2(y, x) in (-pi, pi] (scanner.decode's polynomial, error < 2e-7 rad)."""
    a = atan2_pos(y, x)
    return a - 2.0 * math.pi if a > math.pi else a


#: fast-math flags of the rate kernel (as scanner.decode's): re-association and contraction, NaN
#: and Inf semantics kept; numpy's error model (a division by zero gives Inf / NaN, no check)
_FASTMATH = {"contract", "arcp", "reassoc", "afn", "nsz"}


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _rate_rows(frames, idx, coef, cosd, sind, sc, k_half, k_io, want_dphi, want_rho, phase,
               om_out, rho_out, dphi_out, io_out, y0, y1):  # pragma: no cover - numba
    """Rows ``y0..y1`` of :func:`_rates` (see there); ``coef`` (K, N) float32 rows: still fit
    (A, c, s), drift regressors (U, V), then from ``k_half`` the early/late halves' (c, s) and
    from ``k_io`` the inner/outer frames' (c, s) (an index < 0: absent).  Each row works on the
    span from its first to its last finite phase, through views that start at index 0 (loops
    from 0 vectorise; a loop from a run-time start keeps numba's negative-index checks).
    Without ``want_rho`` the residual pass over the frames is skipped, and so are the drift
    regressors where the halves give the rate (they then serve only the residual)."""
    W = frames.shape[2]
    skip_uv = (not want_rho) and k_half >= 0
    N = idx.shape[0]
    nk = coef.shape[0]
    acc_all = np.empty((nk, W), np.float32)
    rf_all = np.empty(W, np.float32)
    rq_all = np.empty(W, np.float32)
    om_all = np.empty(W, np.float64)
    uu, uw, ww, lu1, lu2, lw1, lw2, dt, ndof = sc[0], sc[1], sc[2], sc[3], sc[4], sc[5], sc[6], sc[7], sc[8]
    nan = np.float32(np.nan)
    for y in range(y0, y1):
        ph_row = phase[y]
        x0 = 0
        while x0 < W and not abs(ph_row[x0]) < _INF:
            x0 += 1
        x1 = W
        while x1 > x0 and not abs(ph_row[x1 - 1]) < _INF:
            x1 -= 1
        om_out[y, :x0] = nan
        om_out[y, x1:] = nan
        if want_rho:
            rho_out[y, :x0] = nan
            rho_out[y, x1:] = nan
        if want_dphi:
            dphi_out[y, :x0] = nan
            dphi_out[y, x1:] = nan
        if k_io >= 0:
            io_out[y, :x0] = nan
            io_out[y, x1:] = nan
        m = x1 - x0
        if m <= 0:
            continue
        ph = ph_row[x0:x1]
        acc = acc_all[:, x0:x1]
        rf = rf_all[x0:x1]
        rq = rq_all[x0:x1]
        oml = om_all[x0:x1]
        for k in range(nk):
            a = acc[k]
            for x in range(m):
                a[x] = 0.0
        for n in range(N):
            row = frames[idx[n], y, x0:x1]
            for x in range(m):
                rf[x] = np.float32(row[x])
            for k in range(nk):
                ck = coef[k, n]
                if ck == 0.0 or (skip_uv and (k == 3 or k == 4)):
                    continue  # the halves' and inner/outer rows are zero outside their frames
                a = acc[k]
                for x in range(m):
                    a[x] += ck * rf[x]
        # squared residual of the still fit, from the frames (stable in float32)
        A = acc[0]
        C = acc[1]
        S = acc[2]
        U = acc[3]
        V = acc[4]
        if want_rho:
            for x in range(m):
                rq[x] = 0.0
            for n in range(N):
                row = frames[idx[n], y, x0:x1]
                cd = cosd[n]
                sd = sind[n]
                for x in range(m):
                    e = np.float32(row[x]) - A[x] - cd * C[x] - sd * S[x]
                    rq[x] += e * e
        # per-pixel algebra, branch-free (selects) so that the loops vectorise; NaN where the
        # phase is not finite
        if not want_rho:
            for x in range(m):
                c = np.float64(C[x])
                s = np.float64(S[x])
                B2 = c * c + s * s
                den = s * s * uu - 2.0 * s * c * uw + c * c * ww
                ok = (abs(ph[x]) < _INF) & (den > 1e-9 * B2 * (uu + ww))
                if skip_uv:
                    oml[x] = 0.0 if ok else np.nan  # the halves' rate replaces it below
                else:
                    om = (-s * np.float64(U[x]) + c * np.float64(V[x])) / den
                    oml[x] = om if ok else np.nan
        rho_o = rho_out[y, x0:x1] if want_rho else rho_out[0, 0:0]
        for x in range(m if want_rho else 0):
            c = np.float64(C[x])
            s = np.float64(S[x])
            B2 = c * c + s * s
            # den = |g|^2: the drift regressor's length; (near) zero where the group cannot see
            # a drift at this phase (a 4-step group at some phases), the rate undefined there
            den = s * s * uu - 2.0 * s * c * uw + c * c * ww
            gI = -s * np.float64(U[x]) + c * np.float64(V[x])
            ok = (abs(ph[x]) < _INF) & (den > 1e-9 * B2 * (uu + ww))
            om = gI / den
            # residual after the still fit and the drift term: ||Q I||^2 - (g . I)^2 / |g|^2
            r2 = max(np.float64(rq[x]) - gI * om, 0.0)
            rho_o[x] = np.float32(math.sqrt(r2 / (ndof * B2))) if ok else nan
            oml[x] = om if ok else np.nan
        if k_half >= 0:
            Ce = acc[k_half]
            Se = acc[k_half + 1]
            Cl = acc[k_half + 2]
            Sl = acc[k_half + 3]
            for x in range(m):
                ce = np.float64(Ce[x])
                se = np.float64(Se[x])
                cl = np.float64(Cl[x])
                sl = np.float64(Sl[x])
                om = -_wrap_atan2(cl * se - sl * ce, cl * ce + sl * se) / dt
                oml[x] = om if oml[x] == oml[x] else np.nan
        om_o = om_out[y, x0:x1]
        for x in range(m):
            om_o[x] = np.float32(oml[x])
        if want_dphi:
            dphi_o = dphi_out[y, x0:x1]
            for x in range(m):
                c = np.float64(C[x])
                s = np.float64(S[x])
                om = oml[x]
                dc = -om * (-s * lu1 + c * lw1)
                ds = -om * (-s * lu2 + c * lw2)
                dphi_o[x] = np.float32((c * ds - s * dc) / (c * c + s * s))
        if k_io >= 0:
            Ci = acc[k_io]
            Si = acc[k_io + 1]
            Co = acc[k_io + 2]
            So = acc[k_io + 3]
            io_o = io_out[y, x0:x1]
            for x in range(m):
                ci = np.float64(Ci[x])
                si = np.float64(Si[x])
                co = np.float64(Co[x])
                so = np.float64(So[x])
                v = _wrap_atan2(si * co - ci * so, ci * co + si * so)
                io_o[x] = np.float32(v) if abs(ph[x]) < _INF else nan


@njit(cache=True, nogil=True, parallel=True)
def _rate_kernel(frames, idx, coef, cosd, sind, sc, k_half, k_io, want_dphi, want_rho, phase,
                 om_out, rho_out, dphi_out, io_out, nchunks):  # pragma: no cover - numba
    H = frames.shape[1]
    for c in prange(nchunks):
        _rate_rows(frames, idx, coef, cosd, sind, sc, k_half, k_io, want_dphi, want_rho, phase,
                   om_out, rho_out, dphi_out, io_out, c * H // nchunks, (c + 1) * H // nchunks)


@njit(cache=True, nogil=True, inline="always")
def _col_add(row, cv, cc, sign):  # pragma: no cover - numba
    """Add (``sign`` 1) or remove (-1) one image row to the column sums of its finite values
    ``cv`` and their count ``cc``."""
    for i in range(row.shape[0]):
        v = row[i]
        ok = abs(v) < _INF
        cv[i] += sign * (np.float64(v) if ok else 0.0)
        cc[i] += sign * (1.0 if ok else 0.0)


@njit(cache=True, nogil=True, inline="always")
def _span(row):  # pragma: no cover - numba
    """(first, last + 1) column of the finite values of ``row``; (n, n) when there are none."""
    W = row.shape[0]
    x0 = 0
    while x0 < W and not abs(row[x0]) < _INF:
        x0 += 1
    x1 = W
    while x1 > x0 and not abs(row[x1 - 1]) < _INF:
        x1 -= 1
    return x0, x1


@njit(cache=True, nogil=True, inline="always")
def _row_prefix(cv, cc, r, qv, qc, lo, hi):  # pragma: no cover - numba
    """The padded prefix sums of :func:`_row_mean` (into ``qv``, ``qc``); returns ``a0``, the
    first column they sum from."""
    W = cv.shape[0]
    a0 = max(lo - r, 0)
    a1 = min(hi + r, W)
    L = a1 - a0
    # q[k] = P(clip(k - r, 0, L)), P(j): sum of the sums of columns a0 .. a0 + j - 1
    for k in range(r + 1):
        qv[k] = 0.0
        qc[k] = 0.0
    sv = 0.0
    sc = 0.0
    for j in range(L):
        sv += cv[a0 + j]
        sc += cc[a0 + j]
        qv[r + 1 + j] = sv
        qc[r + 1 + j] = sc
    for k in range(r + 1 + L, L + 2 * r + 1):
        qv[k] = sv
        qc[k] = sc
    return a0


@njit(cache=True, nogil=True, inline="always")
def _row_mean(cv, cc, r, min_count, qv, qc, out, lo, hi):  # pragma: no cover - numba
    """Box means of columns ``lo..hi`` of one row from its column sums ``cv`` / ``cc``: the
    mean over columns ``x - r .. x + r`` (clipped to the row) where more than ``min_count``
    values are finite, else NaN; into ``out[lo:hi]``.  ``qv``, ``qc``: scratch of >= W + 2 r + 2.
    The prefix sums are padded by ``r`` on either side with their first and last value, so a
    clipped window is a plain difference and the loop vectorises."""
    a0 = _row_prefix(cv, cc, r, qv, qc, lo, hi)
    # the window of column i: q[i - a0 + 2 r + 1] - q[i - a0]
    off = lo - a0
    hv = qv[off + 2 * r + 1:]
    lv = qv[off:]
    hc = qc[off + 2 * r + 1:]
    lc = qc[off:]
    o = out[lo:hi]
    for j in range(hi - lo):
        n = hc[j] - lc[j]
        o[j] = (hv[j] - lv[j]) / n if n > min_count else np.nan


@njit(cache=True, nogil=True, inline="always")
def _col_init(img, r, y0, cv, cc):  # pragma: no cover - numba
    """Column sums of the rows ``y0 - r .. y0 + r`` (clipped) of ``img``."""
    H = img.shape[0]
    for i in range(cv.shape[0]):
        cv[i] = 0.0
        cc[i] = 0.0
    for yy in range(max(0, y0 - r), min(H, y0 + r + 1)):
        _col_add(img[yy], cv, cc, 1.0)


@njit(cache=True, nogil=True, inline="always")
def _col_slide(img, r, y, cv, cc):  # pragma: no cover - numba
    """Move the column sums' window from rows ``y - r .. y + r`` to ``y + 1 - r .. y + 1 + r``."""
    H = img.shape[0]
    if y + r + 1 < H:
        _col_add(img[y + r + 1], cv, cc, 1.0)
    if y - r >= 0:
        _col_add(img[y - r], cv, cc, -1.0)


@njit(cache=True, nogil=True)
def _smooth_rows(img, r, out, y0, y1):  # pragma: no cover - numba
    """NaN-aware (2 r + 1)^2 box means (:func:`smooth`) of rows ``y0..y1``."""
    W = img.shape[1]
    cv = np.empty(W, np.float64)
    cc = np.empty(W, np.float64)
    qv = np.empty(W + 2 * r + 2, np.float64)
    qc = np.empty(W + 2 * r + 2, np.float64)
    m = np.empty(W, np.float64)
    _col_init(img, r, y0, cv, cc)
    min_count = 0.2 * (2 * r + 1) ** 2
    nan = np.float32(np.nan)
    for y in range(y0, y1):
        row = img[y]
        o = out[y]
        lo, hi = _span(row)
        o[:lo] = nan
        o[hi:] = nan
        if hi > lo:
            _row_mean(cv, cc, r, min_count, qv, qc, m, lo, hi)
            mv = m[lo:hi]
            rv = row[lo:hi]
            ov = o[lo:hi]
            for i in range(hi - lo):
                ov[i] = np.float32(mv[i]) if abs(rv[i]) < _INF else nan
        _col_slide(img, r, y, cv, cc)


@njit(cache=True, nogil=True, parallel=True)
def _smooth_kernel(img, r, out, nchunks):  # pragma: no cover - numba
    H = img.shape[0]
    for c in prange(nchunks):
        _smooth_rows(img, r, out, c * H // nchunks, (c + 1) * H // nchunks)


@njit(cache=True, nogil=True)
def _ratio_rows(num, den, r, out, y0, y1):  # pragma: no cover - numba
    """Rows ``y0..y1`` of :func:`_ratio_kernel`: the box means of ``num`` and ``den`` as
    :func:`_smooth_rows` (the same sliding column sums and padded prefix sums, both maps'
    chains in one loop), cast to float32, and their float32 ratio where the denominator's mean
    is > 0 (NaN elsewhere)."""
    W = num.shape[1]
    cvn = np.empty(W, np.float64)
    ccn = np.empty(W, np.float64)
    cvd = np.empty(W, np.float64)
    ccd = np.empty(W, np.float64)
    qvn = np.empty(W + 2 * r + 2, np.float64)
    qcn = np.empty(W + 2 * r + 2, np.float64)
    qvd = np.empty(W + 2 * r + 2, np.float64)
    qcd = np.empty(W + 2 * r + 2, np.float64)
    _col_init(num, r, y0, cvn, ccn)
    _col_init(den, r, y0, cvd, ccd)
    min_count = 0.2 * (2 * r + 1) ** 2
    nan = np.float32(np.nan)
    for y in range(y0, y1):
        rn = num[y]
        rd = den[y]
        o = out[y]
        lo, hi = _span(rn)
        o[:lo] = nan
        o[hi:] = nan
        if hi > lo:
            a0 = max(lo - r, 0)
            a1 = min(hi + r, W)
            L = a1 - a0
            for k in range(r + 1):
                qvn[k] = 0.0
                qcn[k] = 0.0
                qvd[k] = 0.0
                qcd[k] = 0.0
            svn = 0.0
            scn = 0.0
            svd = 0.0
            scd = 0.0
            for j in range(L):
                svn += cvn[a0 + j]
                scn += ccn[a0 + j]
                svd += cvd[a0 + j]
                scd += ccd[a0 + j]
                qvn[r + 1 + j] = svn
                qcn[r + 1 + j] = scn
                qvd[r + 1 + j] = svd
                qcd[r + 1 + j] = scd
            for k in range(r + 1 + L, L + 2 * r + 1):
                qvn[k] = svn
                qcn[k] = scn
                qvd[k] = svd
                qcd[k] = scd
            off = lo - a0
            hvn = qvn[off + 2 * r + 1:]
            lvn = qvn[off:]
            hcn = qcn[off + 2 * r + 1:]
            lcn = qcn[off:]
            hvd = qvd[off + 2 * r + 1:]
            lvd = qvd[off:]
            hcd = qcd[off + 2 * r + 1:]
            lcd = qcd[off:]
            ov = o[lo:hi]
            vn = rn[lo:hi]
            vd = rd[lo:hi]
            for j in range(hi - lo):
                nn = hcn[j] - lcn[j]
                nd = hcd[j] - lcd[j]
                mn = (hvn[j] - lvn[j]) / nn if nn > min_count else np.nan
                md = (hvd[j] - lvd[j]) / nd if nd > min_count else np.nan
                gm = np.float32(mn) if abs(vn[j]) < _INF else nan
                dm = np.float32(md) if abs(vd[j]) < _INF else nan
                ov[j] = gm / dm if dm > 0 else nan
        _col_slide(num, r, y, cvn, ccn)
        _col_slide(den, r, y, cvd, ccd)


@njit(cache=True, nogil=True, parallel=True)
def _ratio_kernel(num, den, r, out, nchunks):  # pragma: no cover - numba
    """``_smooth(num, r) / _smooth(den, r)`` (float32, NaN where the denominator's mean is not
    > 0) in one pass, for two maps with the same finite pixels (the band rows are those of
    ``num``'s finite box, which must be ``den``'s)."""
    H = num.shape[0]
    for c in prange(nchunks):
        _ratio_rows(num, den, r, out, c * H // nchunks, (c + 1) * H // nchunks)


#: relative margin of :func:`_local_rows`' division-free test: within it of the threshold the
#: decision is taken from the two means themselves (the former formulation's divisions)
_TIE = 1e-12


@njit(cache=True, nogil=True, error_model="numpy")
def _local_rows(img, rs, rl, thr, bad, y0, y1):  # pragma: no cover - numba
    """Rows ``y0..y1``: ``bad`` set to 1 where ``|box_rs(img) - box_rl(img)| > thr`` (both box
    means defined, :func:`inconsistent_pixels`).  The test on the means ``S / n`` and ``L / m``
    (box sums and counts, ``n``, ``m`` > 0) is made as ``|S m - L n| > thr n m``, without the
    divisions that bounded the loop; where the two sides lie within ``_TIE`` (relative) of
    each other, the means are divided out and compared as before, so every decision is the
    former one (the products' rounding is far inside that margin)."""
    W = img.shape[1]
    cvs = np.empty(W, np.float64)
    ccs = np.empty(W, np.float64)
    cvl = np.empty(W, np.float64)
    ccl = np.empty(W, np.float64)
    rq = max(rs, rl)
    qvs = np.empty(W + 2 * rq + 2, np.float64)
    qcs = np.empty(W + 2 * rq + 2, np.float64)
    qvl = np.empty(W + 2 * rq + 2, np.float64)
    qcl = np.empty(W + 2 * rq + 2, np.float64)
    tie = np.empty(W, np.bool_)
    _col_init(img, rs, y0, cvs, ccs)
    _col_init(img, rl, y0, cvl, ccl)
    mins = 0.2 * (2 * rs + 1) ** 2
    minl = 0.2 * (2 * rl + 1) ** 2
    for y in range(y0, y1):
        row = img[y]
        lo, hi = _span(row)
        if hi > lo:
            a0s = _row_prefix(cvs, ccs, rs, qvs, qcs, lo, hi)
            a0l = _row_prefix(cvl, ccl, rl, qvl, qcl, lo, hi)
            os_ = lo - a0s
            ol = lo - a0l
            hvs = qvs[os_ + 2 * rs + 1:]
            lvs = qvs[os_:]
            hcs = qcs[os_ + 2 * rs + 1:]
            lcs = qcs[os_:]
            hvl = qvl[ol + 2 * rl + 1:]
            lvl = qvl[ol:]
            hcl = qcl[ol + 2 * rl + 1:]
            lcl = qcl[ol:]
            b = bad[y, lo:hi]
            rv = row[lo:hi]
            tv = tie[lo:hi]
            nt = 0
            for i in range(hi - lo):
                n = hcs[i] - lcs[i]
                m = hcl[i] - lcl[i]
                p = (hvs[i] - lvs[i]) * m
                q = (hvl[i] - lvl[i]) * n
                t = thr * n * m
                d = abs(p - q)
                ok = (abs(rv[i]) < _INF) & (n > mins) & (m > minl)
                close = abs(d - t) <= _TIE * (abs(p) + abs(q) + t)
                b[i] |= ok & (d > t) & (not close)
                tv[i] = ok & close
                nt += 1 if ok & close else 0
            if nt:
                for i in range(hi - lo):
                    if tv[i]:
                        ms = (hvs[i] - lvs[i]) / (hcs[i] - lcs[i])
                        ml = (hvl[i] - lvl[i]) / (hcl[i] - lcl[i])
                        b[i] |= abs(ms - ml) > thr
        _col_slide(img, rs, y, cvs, ccs)
        _col_slide(img, rl, y, cvl, ccl)


@njit(cache=True, nogil=True, parallel=True)
def _local_kernel(img, rs, rl, thr, bad, nchunks):  # pragma: no cover - numba
    H = img.shape[0]
    for c in prange(nchunks):
        _local_rows(img, rs, rl, thr, bad, c * H // nchunks, (c + 1) * H // nchunks)


@njit(cache=True, nogil=True, parallel=True)
def _finish_kernel(phase, oms, om, dphi, rho, correct, max_residual, out,
                   nchunks):  # pragma: no cover - numba
    """The phase out of :meth:`MotionAnalyser.per_pixel`: plus the smoothed rate ``oms`` times
    the bias per rate ``dphi / om`` (``correct``; 0 where ``om`` is 0 or undefined), NaN where
    ``rho > max_residual`` (``max_residual > 0``)."""
    H, W = phase.shape
    for c in prange(nchunks):
        for y in range(c * H // nchunks, (c + 1) * H // nchunks):
            for x in range(W):
                p = phase[y, x]
                if correct:
                    w = om[y, x]
                    if abs(w) < _INF and abs(w) > 1e-6:
                        corr = oms[y, x] * (dphi[y, x] / w)
                        if abs(corr) < _INF:
                            p = p + corr
                if max_residual > 0 and rho[y, x] > max_residual:
                    p = np.nan
                out[y, x] = p


def _rates(frames: np.ndarray, b: _GroupBasis, phase: np.ndarray, *, want_dphi: bool, want_io: bool,
           want_rho: bool = True
           ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """(omega, rho, dphi, inner_outer) of one camera's ``frames`` (F, H, W) where ``phase`` (H, W)
    is finite, each (H, W) float32, NaN elsewhere (:func:`phase_rate`, :func:`_inner_outer`);
    rho / dphi / inner_outer None unless asked for (inner_outer also None without the split;
    without rho the kernel skips its pass over the frames)."""
    H, W = frames.shape[1:]
    if phase.shape != (H, W):
        raise ParameterError(f"motion: phase map {phase.shape} does not match the frames {(H, W)}")
    if frames.shape[0] <= int(b.idx.max()):
        raise ParameterError(f"motion: {frames.shape[0]} frames, the phase group needs "
                             f"{int(b.idx.max()) + 1}")
    want_io = want_io and b.inner_outer is not None
    coef, k_half, k_io = b.coef(want_io)
    om = np.empty((H, W), np.float32)
    rho = np.empty((H, W), np.float32) if want_rho else np.empty((1, 1), np.float32)
    dphi = np.empty((H, W), np.float32) if want_dphi else np.empty((1, 1), np.float32)
    io = np.empty((H, W), np.float32) if want_io else np.empty((1, 1), np.float32)
    _rate_kernel(frames, b.idx, coef, b.cos_d, b.sin_d, b.scalars, k_half, k_io, want_dphi, want_rho,
                 np.ascontiguousarray(phase, np.float32), om, rho, dphi, io, NCHUNKS)
    return om, (rho if want_rho else None), (dphi if want_dphi else None), (io if want_io else None)


def _finite_box(img: np.ndarray) -> tuple[slice, slice] | None:
    """Row and column slices of the bounding box of ``img``'s finite values (None: none).  The
    box means may run on it alone: outside it nothing is finite, so nothing is added to a box
    and no output is defined."""
    fin = np.isfinite(img)
    rows = np.flatnonzero(fin.any(1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(fin[rows[0]:rows[-1] + 1].any(0))
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)


def _smooth(img: np.ndarray, radius: int) -> np.ndarray:
    """NaN-aware box mean over (2 radius + 1)^2 px (zero padding outside the image): the mean of
    the finite values of each pixel's box, NaN where the pixel is not finite or a fifth or less
    of its box is; (H, W) float32."""
    img = np.ascontiguousarray(img, np.float32)
    out = np.full_like(img, np.nan)
    box = _finite_box(img)
    if box is not None:
        _smooth_kernel(img[box], int(radius), out[box], NCHUNKS)
    return out


def _inner_outer(frames: np.ndarray, b: _GroupBasis, mask: np.ndarray) -> np.ndarray | None:
    """Wrapped phase difference (rad) of the inner minus the outer frames (time order), (H, W)
    float32, NaN outside ``mask``; None when the group has no such split."""
    if b.inner_outer is None:
        return None
    sel = np.where(mask, np.float32(0), np.float32(np.nan))
    return _rates(frames, b, sel, want_dphi=False, want_io=True)[3]


def inconsistent_pixels(omega: np.ndarray, inner_outer: np.ndarray | None, *, rate_rad: float,
                        phase_rad: float, grow_px: int, small_px: int = 4, large_px: int = 18) -> np.ndarray:
    """(H, W) bool: pixels whose surface moved unlike its surroundings (module docstring):
    ``|box_small(x) - box_large(x)|`` of the phase rate ``omega`` (rad/frame) above
    ``rate_rad`` or of the inner/outer phase difference (rad) above ``phase_rad``, grown by
    ``grow_px`` (a square of 2 grow_px + 1); thresholds <= 0 switch a measure off.  Box means
    as :func:`_smooth` (NaN-aware; a pixel whose box mean is undefined is not flagged)."""
    bad = np.zeros(omega.shape, np.uint8)
    for x, thr in ((omega, rate_rad), (inner_outer, phase_rad)):
        if x is None or thr <= 0:
            continue
        x = np.ascontiguousarray(x, np.float32)
        box = _finite_box(x)
        if box is not None:
            _local_kernel(x[box], int(small_px), int(large_px), float(thr), bad[box], NCHUNKS)
    if grow_px > 0 and bad.any():
        k = np.ones((2 * grow_px + 1, 2 * grow_px + 1), np.uint8)
        bad = cv2.dilate(bad, k)
    return bad.view(bool)


@dataclass
class MotionEstimate:
    """Per-scan motion: translational ``velocity_mm_s`` (3,) in the left camera frame, its norm
    ``speed_mm_s``, ``pixels`` used, RMS fit residual of the depth rates ``residual_mm_s``,
    ``dt_s`` (phase frames' mean time minus the reference instant), the standard error of each
    component ``stderr_mm_s`` (3,; from the fit residual, as if the residuals were independent)
    and ``rank``: how many directions of the velocity the surface's normals resolve (a plane
    sees only its normal component: rank 1; the other components are reported as 0)."""

    velocity_mm_s: np.ndarray
    speed_mm_s: float
    pixels: int
    residual_mm_s: float
    dt_s: float
    stderr_mm_s: np.ndarray | None = None
    rank: int = 3

    def to_dict(self) -> dict[str, Any]:
        d = {"velocity_mm_s": [round(float(v), 4) for v in self.velocity_mm_s],
             "speed_mm_s": round(self.speed_mm_s, 4), "pixels": self.pixels,
             "residual_mm_s": round(self.residual_mm_s, 4), "dt_s": round(self.dt_s, 6), "rank": self.rank}
        if self.stderr_mm_s is not None:
            d["stderr_mm_s"] = [round(float(v), 4) for v in self.stderr_mm_s]
        return d


@njit(cache=True, nogil=True)
def _sample_rows(pts, keep, omega, r, step, off, min_count, KP, DP, RP, TP, eps, om_out, x_out, n_out,
                 dxp_out, g0, g1):  # pragma: no cover - numba
    """Grid rows ``g0..g1`` of :func:`_velocity_sample` (see there)."""
    H, W = keep.shape
    nx = om_out.shape[1]
    cv = np.empty(W, np.float64)
    cc = np.empty(W, np.float64)
    qv = np.empty(W + 1, np.float64)
    qc = np.empty(W + 1, np.float64)
    nan = np.nan
    for g in range(g0, g1):
        y = off + g * step
        for j in range(nx):
            om_out[g, j] = nan
        # column sums of the kept finite rates of rows y - r .. y + r (clipped), then their
        # prefix sums along the row: each grid pixel's box is a difference of two
        for i in range(W):
            cv[i] = 0.0
            cc[i] = 0.0
        for yy in range(max(0, y - r), min(H, y + r + 1)):
            orow = omega[yy]
            krow = keep[yy]
            for i in range(W):
                v = orow[i]
                ok = krow[i] & (abs(v) < _INF)
                cv[i] += np.float64(v) if ok else 0.0
                cc[i] += 1.0 if ok else 0.0
        qv[0] = 0.0
        qc[0] = 0.0
        for i in range(W):
            qv[i + 1] = qv[i] + cv[i]
            qc[i + 1] = qc[i] + cc[i]
        if y < 1 or y > H - 2:
            continue  # no central-difference normal on the first and the last row
        for j in range(nx):
            x = off + j * step
            if x < 1 or x > W - 2 or not (keep[y, x] and abs(omega[y, x]) < _INF):
                continue
            a = max(0, x - r)
            b = min(W, x + r + 1)
            n = qc[b] - qc[a]
            if not n > min_count:
                continue
            # normal by central differences (as scanner.motion.compensate's); NaN neighbours or
            # a zero cross product leave the sample out
            dx0 = np.float64(pts[y, x + 1, 0]) - pts[y, x - 1, 0]
            dx1 = np.float64(pts[y, x + 1, 1]) - pts[y, x - 1, 1]
            dx2 = np.float64(pts[y, x + 1, 2]) - pts[y, x - 1, 2]
            dy0 = np.float64(pts[y + 1, x, 0]) - pts[y - 1, x, 0]
            dy1 = np.float64(pts[y + 1, x, 1]) - pts[y - 1, x, 1]
            dy2 = np.float64(pts[y + 1, x, 2]) - pts[y - 1, x, 2]
            c0 = dx1 * dy2 - dx2 * dy1
            c1 = dx2 * dy0 - dx0 * dy2
            c2 = dx0 * dy1 - dx1 * dy0
            nn = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
            if not (nn > 0.0 and nn < _INF):
                continue
            X0 = np.float64(pts[y, x, 0])
            X1 = np.float64(pts[y, x, 1])
            X2 = np.float64(pts[y, x, 2])
            if not (abs(X0) < _INF and abs(X1) < _INF and abs(X2) < _INF):
                continue
            # projector px per mm along the ray (the projector model of the trinocular check)
            s = math.sqrt(X0 * X0 + X1 * X1 + X2 * X2)
            e = eps / s
            xa = _project_x(X0, X1, X2, KP, DP, RP, TP)
            xb = _project_x(X0 + e * X0, X1 + e * X1, X2 + e * X2, KP, DP, RP, TP)
            if xa == -1e9 or xb == -1e9:
                continue  # behind the projector
            dxp_out[g, j] = (xb - xa) / eps
            om_out[g, j] = (qv[b] - qv[a]) / n
            x_out[g, j, 0] = X0
            x_out[g, j, 1] = X1
            x_out[g, j, 2] = X2
            n_out[g, j, 0] = c0 / nn
            n_out[g, j, 1] = c1 / nn
            n_out[g, j, 2] = c2 / nn


@njit(cache=True, nogil=True, parallel=True)
def _sample_kernel(pts, keep, omega, r, step, off, min_count, KP, DP, RP, TP, eps, om_out, x_out, n_out,
                   dxp_out, nchunks):  # pragma: no cover - numba
    ny = om_out.shape[0]
    for c in prange(nchunks):
        _sample_rows(pts, keep, omega, r, step, off, min_count, KP, DP, RP, TP, eps, om_out, x_out, n_out,
                     dxp_out, c * ny // nchunks, (c + 1) * ny // nchunks)


def _velocity_sample(pts: np.ndarray, keep: np.ndarray, omega: np.ndarray, radius: int, step: int,
                     projector: ProjectorModel, eps_mm: float = 0.5
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The velocity fit's sample: the pixels of a regular grid (every ``step`` px in both
    directions, from ``step // 2``) that are kept, have a finite rate and a central-difference
    normal (not on the image border, finite neighbours), and whose (2 radius + 1)^2 box (clipped
    to the image) holds more than a fifth of its pixels kept with a finite rate.  Returns, per
    sample, the rate averaged over those pixels of its box (rad/frame, float64 (n,); the box
    mean of :func:`_smooth` of the kept rates, at the sample only), its point (n, 3) mm, unit
    normal (n, 3) and the rate of the ``projector``'s x coordinate along the pixel's ray
    (projector px per mm, a difference over ``eps_mm``; OpenCV's model with up to 8 distortion
    terms, as :class:`scanner.stereo.ProjectorCheck`).  One pass over ``2 radius + 1`` rows per
    grid row: the cost is that of the sample's rows, not of the frame."""
    H, W = keep.shape
    off = step // 2
    ny = max(0, (H - 1 - off) // step + 1)
    nx = max(0, (W - 1 - off) // step + 1)
    om = np.empty((ny, nx), np.float64)
    X = np.empty((ny, nx, 3), np.float64)
    nn = np.empty((ny, nx, 3), np.float64)
    dxp = np.empty((ny, nx), np.float64)
    if ny and nx:
        D = np.zeros(8)
        D[:projector.D.size] = np.ravel(projector.D)
        _sample_kernel(np.ascontiguousarray(pts, np.float32), np.ascontiguousarray(keep, np.bool_),
                       np.ascontiguousarray(omega, np.float32), int(radius), int(step), int(off),
                       0.2 * (2 * radius + 1) ** 2, np.ascontiguousarray(projector.K, np.float64), D,
                       np.ascontiguousarray(projector.R, np.float64),
                       np.ascontiguousarray(np.ravel(projector.T), np.float64), float(eps_mm),
                       om, X, nn, dxp, min(NCHUNKS, ny))
    ok = np.isfinite(om).ravel()
    return om.ravel()[ok], X.reshape(-1, 3)[ok], nn.reshape(-1, 3)[ok], dxp.ravel()[ok]


def _resolved_solve(M: np.ndarray, b: np.ndarray, min_rel: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Least-squares solution of the normal equations ``M v = b`` (3 x 3, symmetric) restricted
    to the eigen-directions of ``M`` whose eigenvalue is at least ``min_rel`` times the largest
    (the others are not resolved by the data: their component is set to 0 instead of amplified
    noise); returns (v, the pseudo-inverse used, the number of directions kept)."""
    lam, V = np.linalg.eigh(M)
    ok = lam >= min_rel * max(float(lam[-1]), 1e-300)
    Vk = V[:, ok]
    Minv = Vk @ np.diag(1.0 / lam[ok]) @ Vk.T
    return Minv @ b, Minv, int(np.count_nonzero(ok))


def estimate_velocity(pts: np.ndarray, keep: np.ndarray, omega: np.ndarray, calib: StereoCalibration,
                      period_px: float, fps: float, dt_s: float = 0.0, max_points: int = 16000,
                      smooth_px: int | None = None, min_rel_eig: float = 0.01,
                      omega_right: np.ndarray | None = None
                      ) -> tuple[MotionEstimate | None, np.ndarray | None]:
    """Fit the translational velocity (see module docstring) to the left camera's point map
    ``pts`` (H, W, 3 mm), ``keep`` mask and phase rate ``omega`` (rad/frame); returns the
    estimate and ``dsdx`` (H, W) mm of ray distance per projector px (or (None, None) without a
    projector block or with fewer than 200 usable pixels).

    The fit runs on a regular grid of at most ``max_points`` of the kept pixels (every pixel when
    there are no more; :func:`_velocity_sample`), each carrying the rate averaged over its box of
    radius ``smooth_px`` (default 4 px at 640 px image width, scaled with the width; 0: the
    pixel's own rate): the sample's per-pixel noise is that of ~(2 r + 1)^2 pixels, so the
    estimate's noise is that of all the surface's pixels rather than of the sample (a rigid
    motion's rate varies smoothly with the normal; a symmetric box keeps its local mean), and
    the cost is that of the sample, not of the frame.  Directions of the velocity that the
    normals resolve with less than ``min_rel_eig`` of the best direction's weight (a plane's
    in-plane components) are set to 0 (:func:`_resolved_solve`) rather than read from noise.

    ``omega_right``: the right camera's phase rate (rad/frame, its own image), when given, adds
    one equation per sample point (:func:`_right_rows`): the point seen by the right camera,
    through the right pixel's ray; its sensor noise is independent of the left one's."""
    P = calib.projector
    if P is None:
        return None, None
    W = keep.shape[1]
    if smooth_px is None:
        smooth_px = max(1, round(4 * W / 640.0))
    smooth_px = max(int(smooth_px), 0)
    n_keep = int(np.count_nonzero(keep))
    step = max(1, math.ceil(math.sqrt(n_keep / max(max_points, 1))))
    if np.size(P.D) > 8:
        raise ParameterError("motion: the projector model has more than 8 distortion terms")
    om, X, nn, dxp = _velocity_sample(pts, keep, omega, smooth_px, step, P)
    if len(om) < 200:
        return None, None
    r = X / np.linalg.norm(X, axis=1)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        dsdt = om * fps * period_px / (2 * math.pi) / dxp  # mm/s along the ray
    cos_nr = np.einsum("ij,ij->i", nn, r)
    good = np.isfinite(dsdt) & (np.abs(cos_nr) > 0.3) & (np.abs(dxp) > 1e-3)
    y = (cos_nr * dsdt)[good]
    A = nn[good]
    n_views = 1
    if omega_right is not None:
        yr, Ar = _right_rows(X[good], A, omega_right, calib, period_px, fps, smooth_px)
        if len(yr) >= 200:
            y, A, n_views = np.concatenate([y, yr]), np.concatenate([A, Ar]), 2
    if len(y) < 200:
        return None, None
    # robust fit: IRLS with trimming at 3 MAD, on the resolved directions only
    wts = np.ones(len(y))
    v = np.zeros(3)
    Minv = np.zeros((3, 3))
    rank = 0
    for _ in range(6):
        Aw = A * wts[:, None]
        v, Minv, rank = _resolved_solve(Aw.T @ A, Aw.T @ y, min_rel_eig)
        res = y - A @ v
        mad = 1.4826 * np.median(np.abs(res - np.median(res))) + 1e-9
        new = (np.abs(res) < 3 * mad).astype(np.float64)
        if np.array_equal(new, wts):
            break  # converged: the same weights give the same solution (the later rounds repeat it)
        wts = new
    res = (y - A @ v)[wts > 0]
    n_used = int(np.count_nonzero(wts))
    rms = float(np.sqrt(np.mean(res**2))) if len(res) else float("nan")
    # the sample's residuals are correlated over the smoothing box: count one independent
    # sample per box and view (or per pixel drawn, if fewer)
    n_eff = max(min(n_used, n_views * n_keep / max((2 * smooth_px + 1) ** 2, 1)), 1.0)
    stderr = np.sqrt(np.maximum(np.diag(Minv), 0.0) * n_used / n_eff) * rms
    est = MotionEstimate(v, float(np.linalg.norm(v)), n_used, rms, float(dt_s), stderr, rank)
    return est, None


@njit(cache=True, nogil=True, inline="always")
def _project_uv(px, py, pz, K, D, R, T):  # pragma: no cover - numba
    """Pixel (u, v) of a point through a camera at ``R``, ``T`` (OpenCV model as
    :func:`scanner.stereo.triangulate._project_x`: radial k1 k2 k3 [k4 k5 k6 rational],
    tangential p1 p2, ``D`` padded to 8); NaN behind the camera."""
    qx = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + T[0]
    qy = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + T[1]
    qz = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + T[2]
    if qz <= 0.0:
        return np.nan, np.nan
    a = qx / qz
    b = qy / qz
    r2 = a * a + b * b
    rad = (1.0 + r2 * (D[0] + r2 * (D[1] + r2 * D[4]))) / (1.0 + r2 * (D[5] + r2 * (D[6] + r2 * D[7])))
    xd = a * rad + 2.0 * D[2] * a * b + D[3] * (r2 + 2.0 * a * a)
    yd = b * rad + D[2] * (r2 + 2.0 * b * b) + 2.0 * D[3] * a * b
    return K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]


@njit(cache=True, nogil=True)
def _right_project_kernel(X, ray, R, T, K2, D2, KP, DP, RP, TP, eps, uv_out,
                          dxp_out):  # pragma: no cover - numba
    """Per point ``X[i]`` (left frame, mm): its right camera pixel ``uv_out[i]`` and the rate of
    the projector's x along the right ray ``ray[i]`` (projector px per mm, a difference over
    ``eps`` mm; NaN behind the projector) - cv2.projectPoints' model, without its Python and
    Jacobian overhead (three calls cost ~9 ms at 16k points)."""
    for i in range(X.shape[0]):
        x0 = X[i, 0]
        x1 = X[i, 1]
        x2 = X[i, 2]
        u, v = _project_uv(x0, x1, x2, K2, D2, R, T)
        uv_out[i, 0] = u
        uv_out[i, 1] = v
        xa = _project_x(x0, x1, x2, KP, DP, RP, TP)
        xb = _project_x(x0 + eps * ray[i, 0], x1 + eps * ray[i, 1], x2 + eps * ray[i, 2], KP, DP, RP, TP)
        dxp_out[i] = np.nan if (xa == -1e9 or xb == -1e9) else (xb - xa) / eps


def _right_rows(X: np.ndarray, nn: np.ndarray, omega_right: np.ndarray, calib: StereoCalibration,
                period_px: float, fps: float, smooth_px: int, eps_mm: float = 0.5
                ) -> tuple[np.ndarray, np.ndarray]:
    """The right camera's equations of the velocity fit at the sample points ``X`` (n, 3 mm,
    left camera frame) with unit normals ``nn``: each point's right pixel (the calibrated right
    camera), the right rate there (the box mean of radius ``smooth_px`` of ``omega_right``,
    bilinear; NaN near the right camera's invalid pixels), the projector px per mm along the
    right pixel's ray (its centre to the point), and ``(n . r_R) ds_R/dt = n . v`` as for the
    left ray; returns (y (m,), rows (m, 3)) of the points whose right rate is defined and
    whose normal is within 72.5 deg of the right ray (as the left rows).  A point the right
    camera does not see (occluded) reads another surface's rate there: the fit's trimming
    drops such rows."""
    P = calib.projector
    assert P is not None
    H, W = omega_right.shape
    R = np.asarray(calib.R, np.float64)
    T = np.asarray(calib.T, np.float64).reshape(3)
    c_r = -R.T @ T  # right camera centre in the left frame
    ray = X - c_r
    ray /= np.linalg.norm(ray, axis=1)[:, None]
    if np.size(calib.D2) <= 8:  # OpenCV's model without the thin-prism / tilt terms: one kernel
        D2 = np.zeros(8)
        D2[:np.size(calib.D2)] = np.ravel(calib.D2)
        DP = np.zeros(8)
        DP[:np.size(P.D)] = np.ravel(P.D)
        X = np.ascontiguousarray(X, np.float64)
        uv = np.empty((len(X), 2), np.float64)
        dxp = np.empty(len(X), np.float64)
        f64 = np.float64
        _right_project_kernel(X, np.ascontiguousarray(ray), R, T, np.ascontiguousarray(calib.K2, f64), D2,
                              np.ascontiguousarray(P.K, f64), DP, np.ascontiguousarray(P.R, f64),
                              np.ascontiguousarray(np.ravel(P.T), f64), float(eps_mm), uv, dxp)
    else:
        uv = cv2.projectPoints(X.reshape(-1, 1, 3), cv2.Rodrigues(R)[0], T, calib.K2,
                               calib.D2)[0].reshape(-1, 2)
        prv = cv2.Rodrigues(np.asarray(P.R, np.float64))[0]
        pt = np.asarray(P.T, np.float64).reshape(3)
        xa = cv2.projectPoints(X.reshape(-1, 1, 3), prv, pt, P.K, P.D)[0].reshape(-1, 2)[:, 0]
        Xb = (X + eps_mm * ray).reshape(-1, 1, 3)
        xb = cv2.projectPoints(Xb, prv, pt, P.K, P.D)[0].reshape(-1, 2)[:, 0]
        dxp = (xb - xa) / eps_mm
    om_s = _smooth(omega_right, smooth_px) if smooth_px > 0 else np.asarray(omega_right, np.float32)
    x0 = np.floor(uv[:, 0])
    y0 = np.floor(uv[:, 1])
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < W - 1) & (y0 < H - 1)
    xi = np.where(inside, x0, 0).astype(np.int64)
    yi = np.where(inside, y0, 0).astype(np.int64)
    fx = uv[:, 0] - x0
    fy = uv[:, 1] - y0
    om = ((1 - fy) * ((1 - fx) * om_s[yi, xi] + fx * om_s[yi, xi + 1])
          + fy * ((1 - fx) * om_s[yi + 1, xi] + fx * om_s[yi + 1, xi + 1]))
    om = np.where(inside, om, np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        dsdt = om * fps * period_px / (2 * math.pi) / dxp
    cos_nr = np.einsum("ij,ij->i", nn, ray)
    good = np.isfinite(dsdt) & (np.abs(cos_nr) > 0.3) & (np.abs(dxp) > 1e-3)
    return (cos_nr * dsdt)[good], nn[good]


def _group_pair(groups: list[PhaseGroup], basis: _GroupBasis
                ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray, float, float] | None:
    """(frame idx, (2, N) still-fit (c, s) rows, period px) of the earliest and the latest
    solvable group (>= 3 frames, 3 independent shifts) and their mean frames' distance, when
    that exceeds the output group's halves' (``basis``); else None."""
    cand = []
    for g in groups:
        d = np.asarray(g.shifts_rad, np.float64)
        D = np.stack([np.ones_like(d), np.cos(d), np.sin(d)], 1)
        if len(d) < 3 or np.linalg.matrix_rank(D) < 3:
            continue
        cand.append((float(np.mean(g.frame_idx)), np.asarray(g.frame_idx, np.int64),
                     np.ascontiguousarray(np.linalg.pinv(D)[1:], np.float32), float(g.period_px)))
    if len(cand) < 2:
        return None
    cand.sort(key=lambda c: c[0])
    (te, ie, re_, pe), (tl, il, rl, pl) = cand[0], cand[-1]
    own = basis.halves[2] if basis.halves is not None else 0.0
    if tl - te <= max(own, 1.0):
        return None
    return ie, re_, pe, il, rl, pl, tl - te


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy", inline="always")
def _group_px(frames, idx, r, period, X, y, x):  # pragma: no cover - numba
    """Projector px (minus the origin) that one phase group's frames ``idx`` (rows ``r`` of its
    pseudo-inverse: cos, sin) say pixel (y, x) sees, unwrapped to the period nearest ``X``."""
    two_pi = 2.0 * math.pi
    c = 0.0
    s = 0.0
    for n in range(idx.shape[0]):
        v = np.float64(frames[idx[n], y, x])
        c += r[0, n] * v
        s += r[1, n] * v
    psi = atan2_pos(s, c)
    return (psi + two_pi * np.round((X * two_pi / period - psi) / two_pi)) * period / two_pi


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _pair_rate_rows(frames, ie, re_, pe, il, rl, pl, p0, dt, phase, om_out, y0,
                    y1):  # pragma: no cover - numba
    """Rows ``y0..y1`` of :func:`_pair_rate_kernel`."""
    W = frames.shape[2]
    two_pi = 2.0 * math.pi
    nan = np.float32(np.nan)
    for y in range(y0, y1):
        ph = phase[y]
        o = om_out[y]
        for x in range(W):
            P = np.float64(ph[x])
            if not abs(P) < _INF:
                o[x] = nan
                continue
            X = P * p0 / two_pi  # projector px (minus the origin) of the output phase
            Xe = _group_px(frames, ie, re_, pe, X, y, x)
            Xl = _group_px(frames, il, rl, pl, X, y, x)
            o[x] = np.float32(two_pi * (Xl - Xe) / (dt * p0))


@njit(cache=True, nogil=True, parallel=True)
def _pair_rate_kernel(frames, ie, re_, pe, il, rl, pl, p0, dt, phase, om_out,
                      nchunks):  # pragma: no cover - numba
    """Phase rate (rad/frame of the output period ``p0``) from two groups' wrapped phases:
    each unwrapped against the output phase ``phase`` (rad, ``2 pi x / p0``) to a projector
    position, the positions' difference over their mean frames' distance ``dt``; NaN where the
    phase is not finite."""
    H = frames.shape[1]
    for c in prange(nchunks):
        _pair_rate_rows(frames, ie, re_, pe, il, rl, pl, p0, dt, phase, om_out, c * H // nchunks,
                        (c + 1) * H // nchunks)


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _drift_normal_rows(frames, idx, coef, uu, uw, ww, phase, gi_out, den_out, y0,
                       y1):  # pragma: no cover - numba
    """Rows ``y0..y1`` of :func:`_drift_normal_kernel`."""
    W = frames.shape[2]
    N = idx.shape[0]
    nan = np.float32(np.nan)
    acc = np.empty((4, W), np.float32)
    for y in range(y0, y1):
        for k in range(4):
            for x in range(W):
                acc[k, x] = 0.0
        for n in range(N):
            row = frames[idx[n], y]
            c0 = coef[0, n]
            c1 = coef[1, n]
            c2 = coef[2, n]
            c3 = coef[3, n]
            for x in range(W):
                v = np.float32(row[x])
                acc[0, x] += c0 * v
                acc[1, x] += c1 * v
                acc[2, x] += c2 * v
                acc[3, x] += c3 * v
        ph = phase[y]
        g = gi_out[y]
        d = den_out[y]
        for x in range(W):
            c = np.float64(acc[0, x])
            s = np.float64(acc[1, x])
            ok = abs(ph[x]) < _INF
            g[x] = np.float32(-s * np.float64(acc[2, x]) + c * np.float64(acc[3, x])) if ok else nan
            d[x] = np.float32(s * s * uu - 2.0 * s * c * uw + c * c * ww) if ok else nan


@njit(cache=True, nogil=True, parallel=True)
def _drift_normal_kernel(frames, idx, coef, uu, uw, ww, phase, gi_out, den_out,
                         nchunks):  # pragma: no cover - numba
    """Per pixel where ``phase`` is finite (NaN elsewhere), the two terms of the linearised
    drift's least-squares normal equation of one phase group (module docstring): ``g . I``
    (``gi_out``) and ``|g|^2`` (``den_out``), with ``g = -(B sin phi) u_perp + (B cos phi)
    w_perp`` the drift regressor projected off the still basis; ``coef`` (4, N) float32 rows:
    the still fit's cos and sin, ``u_perp``, ``w_perp``; ``uu``, ``uw``, ``ww`` their inner
    products.  The pixel's own rate is their ratio; summed over a box first, the ratio is the
    box's least-squares rate (:meth:`MotionAnalyser.regression_rate`)."""
    H = frames.shape[1]
    for c in prange(nchunks):
        _drift_normal_rows(frames, idx, coef, uu, uw, ww, phase, gi_out, den_out, c * H // nchunks,
                           (c + 1) * H // nchunks)


class MotionAnalyser:
    """Per-reconstructor motion analysis of one sequence (see module docstring).

    ``groups``: the codec's phase groups; ``n_frames``: frames in the sequence; ``fps``: frame
    rate (Hz); ``max_residual``: pixels whose normalised fit residual exceeds it are dropped (0:
    keep all); ``correct_phase``: remove the drift bias of the still fit; ``smooth_px``: radius of
    the box mean applied to the phase rate used for the correction (px); ``blink_rate_rad`` /
    ``blink_phase_rad`` / ``blink_grow_px``: :func:`inconsistent_pixels` (thresholds <= 0: off);
    ``reference_frame``: the instant (fractional frame index) the compensation moves the points
    to (None: the middle of the sequence), see :attr:`dt_s`."""

    def __init__(self, groups: list[PhaseGroup], n_frames: int, fps: float, max_residual: float,
                 correct_phase: bool, smooth_px: int = 4, blink_rate_rad: float = 0.0,
                 blink_phase_rad: float = 0.0, blink_grow_px: int = 2,
                 reference_frame: float | None = None) -> None:
        fine = [g for g in groups if g.finest] or groups[:1]
        self.group = fine[0] if fine else None
        self.basis = _GroupBasis.of(self.group) if self.group is not None and len(self.group.frame_idx) >= 4 \
            else None
        self.fps = float(fps)
        self.max_residual = float(max_residual)
        self.correct_phase = bool(correct_phase)
        self.smooth_px = int(smooth_px)
        self.blink_rate_rad = float(blink_rate_rad)
        self.blink_phase_rad = float(blink_phase_rad)
        self.blink_grow_px = int(blink_grow_px)
        #: (H, W) bool of the last :meth:`per_pixel` call with ``inconsistency``: pixels that
        #: moved unlike their surroundings (the caller drops their points), else None
        self.last_inconsistent: np.ndarray | None = None
        #: phase frames' mean time relative to the reference instant ``reference_frame``
        #: (fractional frame index; default the middle of the sequence), s: the mean index of
        #: the output groups' frames (a codec whose output combines several sets, as the
        #: heterodyne one, refers to their mean time).  The reconstructor's default reference
        #: is that very mean (docs/reconstruction.md "Which instant a cloud represents"): 0
        ref = (n_frames - 1) / 2.0 if reference_frame is None else float(reference_frame)
        mean = (float(np.mean(sorted({int(i) for g in fine for i in g.frame_idx})))
                if self.basis is not None else ref)
        self.dt_s = (mean - ref) / self.fps
        #: the phase rate from the wrapped phases of the earliest and the latest phase group
        #: (:func:`_pair_rate`) where they are further apart in time than the halves of the
        #: output group (or it has none: a 4-step group's linearised rate reads any second
        #: harmonic of the fringe as drift), else None
        self.pair: tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray, float, float] | None = None
        #: the output group's rate is its linearised drift solved by least squares over a box
        #: of pixels (:meth:`regression_rate`) where it has neither halves nor a pair (a 4-step
        #: set alone: the stereo-phase code's fine set); else False
        self.regress = False
        if self.basis is not None:
            self.pair = _group_pair(groups, self.basis)
            self.regress = self.pair is None and self.basis.halves is None

    @property
    def available(self) -> bool:
        return self.basis is not None

    def regression_rate(self, frames: np.ndarray, phase: np.ndarray) -> np.ndarray:
        """Phase rate (rad/frame of the output period; (H, W) float32, NaN where ``phase`` is
        not finite) of the output group's linearised drift (module docstring), solved by least
        squares over a box of radius 4 px at 640 px width (scaled with the width) rather than
        per pixel: ``sum g . I / sum |g|^2`` over the box's pixels (:func:`_drift_normal_kernel`).
        A 4-step set has one degree of freedom left after its still fit, so a pixel's own rate
        ``g . I / |g|^2`` divides by a drift sensitivity that vanishes at some fringe phases
        (``|g|^2 ~ sin^2(phi + pi / 4)``): heavy-tailed noise that a box mean of the per-pixel
        rates keeps.  The box's regression weighs each pixel by its sensitivity, and a fringe
        harmonic that leaks into the drift regressor (a pattern of the phase) averages out over
        the fringe periods the box spans."""
        assert self.basis is not None
        b = self.basis
        phase = np.ascontiguousarray(phase, np.float32)
        coef = np.ascontiguousarray(np.stack([b.lsq[1], b.lsq[2], b.u_perp, b.w_perp]), np.float32)
        gi = np.empty_like(phase)
        den = np.empty_like(phase)
        _drift_normal_kernel(frames, b.idx, coef, b.uu, b.uw, b.ww, phase, gi, den, NCHUNKS)
        r = max(1, round(4 * frames.shape[2] / 640.0))
        # _smooth(gi, r) / _smooth(den, r) where the latter is > 0, in one pass over the two
        # maps (the kernel writes both under the same test: the same finite pixels and box)
        out = np.full_like(phase, np.nan)
        box = _finite_box(gi)
        if box is not None:
            _ratio_kernel(gi[box], den[box], r, out[box], NCHUNKS)
        return out

    def _pair_rate(self, frames: np.ndarray, phase: np.ndarray) -> np.ndarray:
        """The phase rate from the earliest and the latest group (:func:`_pair_rate_kernel`)."""
        assert self.pair is not None and self.basis is not None
        om = np.empty(phase.shape, np.float32)
        ie, re_, pe, il, rl, pl, dt = self.pair
        _pair_rate_kernel(frames, ie, re_, pe, il, rl, pl, float(self.basis.period_px), dt, phase, om,
                          NCHUNKS)
        return om

    def per_pixel(self, frames: np.ndarray, phase: np.ndarray, inconsistency: bool = False,
                  residual: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(phase', omega, rho) for one camera: ``phase`` (unwrapped, NaN invalid) with the
        drift bias removed and untrustworthy pixels set to NaN; the smoothed phase rate
        (rad/frame) and the residual measure.  ``inconsistency``: also find the locally
        inconsistent pixels (:attr:`last_inconsistent`; their phase is left as it is: dropping
        them from the phase would open holes that the phase filter and the matching widen).
        ``residual`` False: rho is not returned (None) unless the residual cut needs it, which
        spares a pass over the frames (the reconstruction does not use it otherwise)."""
        assert self.basis is not None
        phase = np.ascontiguousarray(phase, np.float32)
        incons = inconsistency and (self.blink_rate_rad > 0 or self.blink_phase_rad > 0)
        b = self.basis
        want_rho = residual or self.max_residual > 0
        measures = incons and ((b.halves is not None and self.blink_rate_rad > 0)
                               or (b.inner_outer is not None and self.blink_phase_rad > 0))
        if (self.pair is not None or self.regress) and not (self.correct_phase or want_rho or measures):
            # the output group's own rate would serve nothing: the rate is the pair's or the
            # box regression's, and no per-pixel measure can run on this group (a 4-step set)
            om_pair = (self.regression_rate(frames, phase) if self.pair is None
                       else self._pair_rate(frames, phase))
            self.last_inconsistent = np.zeros(phase.shape, np.bool_) if incons else None
            return phase, om_pair, None
        om, rho, dphi, io = _rates(frames, self.basis, phase, want_dphi=self.correct_phase,
                                   want_io=incons and self.blink_phase_rad > 0,
                                   want_rho=want_rho)
        out = phase
        self.last_inconsistent = None
        om_pair = None
        if self.pair is not None:
            om_pair = self._pair_rate(frames, phase)
        elif self.regress:
            om_pair = self.regression_rate(frames, phase)
        if incons:
            k = frames.shape[2] / 640.0  # the radii are for a 640 px wide image; scale with the width
            # (a) needs the two-halves rate: the linearised one carries the binary fringes'
            # harmonics, a pattern that varies with the phase and reads as local motion
            rate = self.blink_rate_rad if self.basis.halves is not None else 0.0
            bad = inconsistent_pixels(
                om, io, rate_rad=rate, phase_rad=self.blink_phase_rad,
                grow_px=max(0, round(self.blink_grow_px * k)), small_px=max(1, round(4 * k)),
                large_px=max(2, round(18 * k)))
            bad &= np.isfinite(phase)
            self.last_inconsistent = bad
        if self.correct_phase or self.max_residual > 0:
            oms = _smooth(om, self.smooth_px) if self.correct_phase else om
            out = np.empty_like(phase)
            _finish_kernel(phase, oms, om, dphi if dphi is not None else om, rho if rho is not None else om,
                           self.correct_phase,
                           self.max_residual, out, NCHUNKS)
            om = oms
        if om_pair is not None:  # the per-pixel measures above keep the output group's own rate
            om = _smooth(om_pair, self.smooth_px) if self.correct_phase else om_pair
        return out, om, rho


def compensate(pts: np.ndarray, keep: np.ndarray, velocity_mm_s: np.ndarray, dt_s: float,
               min_cos: float = 0.15) -> int:
    """Move each kept point of ``pts`` (H, W, 3 mm, in place) along its own ray to where a
    surface translating at ``velocity_mm_s`` was ``dt_s`` earlier (``ds = -(n . v) / (n . r) dt``;
    the pixel keeps its point).  Normals by central differences of the map before any point
    moved; points whose normal is undefined (a border pixel, a missing neighbour) are left.  A
    grazing point's shift is the largest (a lateral motion moves the surface far along a grazing
    ray) and its normal the least sure, so ``|n . r|`` is floored at ``min_cos`` (sign kept):
    leaving such points unmoved, as a cut at 0.3 did, left the head's rim 0.3-1 mm off under a
    2 mm/s drift (two thirds of the squared error on the full rig); returns the number moved."""
    if dt_s == 0 or not np.any(velocity_mm_s):
        return 0
    if pts.dtype != np.float32 or not pts.flags.c_contiguous or pts.shape[:2] != keep.shape:
        raise ParameterError("compensate: pts must be a C-contiguous float32 (H, W, 3) map matching keep")
    H, W = keep.shape
    spans = np.empty((H, 2), np.int32)  # every row whole: ``keep`` alone says which points move
    spans[:, 0], spans[:, 1] = 0, W
    return compensate_along_rays(pts, np.ascontiguousarray(keep, np.bool_), spans, velocity_mm_s, dt_s,
                                 min_cos=min_cos)
