"""Triangulation of matched pixels, with the left-right and trinocular (projector) checks.

Frames and units.  Depth comes from disparity (px) in the rectified frame,
``Z = f * baseline_mm / d`` (mm); the point is put on the left pixel's own viewing ray and
rotated back into the LEFT camera's optical frame (``R1^T``), in mm, float32.  The output is a
per-pixel map on the ORIGINAL (distorted) left grid (NaN = no point).  LR residuals are in
rectified px.  :class:`ProjectorCheck` projects left-frame points (mm) into the projector
(``x_proj = R x_left + T``, OpenCV lens model) and compares the projector column (projector px,
``u + 0.5``) with the one the decoded phase (rad) names.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from scanner.calib import StereoCalibration
from scanner.stereo._common import NCHUNKS
from scanner.stereo.rectify import Rectification

__all__ = ["ProjectorCheck", "triangulate"]

log = logging.getLogger(__name__)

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


@njit(cache=True, nogil=True, inline="always")
def _project_x_sel(px, py, pz, k00, k01, k02, d0, d1, d2, d3, d4, d5, d6, d7, r00, r01, r02, r10, r11,
                   r12, r20, r21, r22, t0, t1, t2):  # pragma: no cover - numba
    """:func:`_project_x` from scalars, the same operations in the same order, with the point
    behind the projector as a select (-1e9) instead of a branch, so that a loop over a row of
    points vectorises."""
    qx = r00 * px + r01 * py + r02 * pz + t0
    qy = r10 * px + r11 * py + r12 * pz + t1
    qz = r20 * px + r21 * py + r22 * pz + t2
    a = qx / qz
    b = qy / qz
    r2 = a * a + b * b
    num = 1.0 + r2 * (d0 + r2 * (d1 + r2 * d4))
    den = 1.0 + r2 * (d5 + r2 * (d6 + r2 * d7))
    rad = num / den
    xd = a * rad + 2.0 * d2 * a * b + d3 * (r2 + 2.0 * a * a)
    yd = b * rad + d2 * (r2 + 2.0 * b * b) + 2.0 * d3 * a * b
    x = k00 * xd + k01 * yd + k02 + 0.5
    return x if qz > 0.0 else -1e9


@njit(cache=True, nogil=True, parallel=True)
def _triangulate_kernel(xr, lu, lv, dR, lr_tol, f, cx1, cx2, cy, baseline, R1, zmin, zmax,
                        proj_tol, phase, pscale, porigin, KP, DP, RP, TP, pts, resid,
                        spans):  # pragma: no cover
    H = xr.shape[0]
    for c in prange(NCHUNKS):
        _triangulate_rows(xr, lu, lv, dR, lr_tol, f, cx1, cx2, cy, baseline, R1, zmin, zmax,
                          proj_tol, phase, pscale, porigin, KP, DP, RP, TP, pts, resid, spans,
                          c * H // NCHUNKS, (c + 1) * H // NCHUNKS)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _back_match_dense(xv, vv, dRf, Hr, Wr, lr_on, cix, cfx, cfy, cok, g0, g1, g2, g3,
                      bmv):  # pragma: no cover - numba
    """The back-match of one row's span (:func:`_triangulate_rows` (a)) in three loops: the
    cell and weights (branch-free: it vectorises; a pixel without a cell reads cell 0 and is
    rejected in the blend), the gather of the cell's four samples (scalar), the NaN-aware
    bilinear blend as selects (vectorises).  The same sums in the same order as
    :func:`_back_match_sparse` (a sample that does not count adds exactly 0.0)."""
    wr1 = np.float64(Wr)
    hr1 = np.float64(Hr)
    for i in range(xv.shape[0]):
        xs = np.float64(xv[i])
        vr = vv[i]
        fi = np.floor(xs)
        fj = np.floor(vr)
        ok = lr_on & (fi >= 0.0) & (fi + 1.0 < wr1) & (fj >= 0.0) & (fj + 1.0 < hr1)  # NaN: False
        fi = fi if ok else 0.0
        fj = fj if ok else 0.0
        cix[i] = np.int64(fj) * Wr + np.int64(fi)
        cfx[i] = xs - fi if ok else 0.0
        cfy[i] = vr - fj if ok else 0.0
        cok[i] = ok
    for i in range(xv.shape[0]):
        k = cix[i]
        g0[i] = dRf[k]
        g1[i] = dRf[k + 1]
        g2[i] = dRf[k + Wr]
        g3[i] = dRf[k + Wr + 1]
    for i in range(xv.shape[0]):
        fx = cfx[i]
        fy = cfy[i]
        wy0 = 1.0 - fy
        wx0 = 1.0 - fx
        a00 = g0[i]
        a01 = g1[i]
        a10 = g2[i]
        a11 = g3[i]
        w = wx0 * wy0
        ok0 = (a00 == a00) & (w > 0.0)
        sw = 0.0 + (w if ok0 else 0.0)
        sd = 0.0 + (w * a00 if ok0 else 0.0)
        w = fx * wy0
        ok1 = (a01 == a01) & (w > 0.0)
        sw += w if ok1 else 0.0
        sd += w * a01 if ok1 else 0.0
        w = wx0 * fy
        ok2 = (a10 == a10) & (w > 0.0)
        sw += w if ok2 else 0.0
        sd += w * a10 if ok2 else 0.0
        w = fx * fy
        ok3 = (a11 == a11) & (w > 0.0)
        sw += w if ok3 else 0.0
        sd += w * a11 if ok3 else 0.0
        bmv[i] = sd / sw if cok[i] & (sw >= 0.5) else np.nan


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _back_match_sparse(xv, vv, dR, bmv):  # pragma: no cover - numba
    """The back-match of one row's span pixel by pixel, passing over the unmatched pixels."""
    Hr, Wr = dR.shape
    for x in range(xv.shape[0]):
        bmv[x] = np.nan
        xs = xv[x]
        if math.isnan(xs):
            continue
        vr = vv[x]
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
        if sw >= 0.5:
            bmv[x] = sd / sw


# numpy's error model: no zero-division checks (every division that matters is guarded; the
# checks would keep the projector check's loop from vectorising)
@njit(cache=True, nogil=True, error_model="numpy")
def _triangulate_rows(xr, lu, lv, dR, lr_tol, f, cx1, cx2, cy, baseline, R1, zmin, zmax,
                      proj_tol, phase, pscale, porigin, KP, DP, RP, TP, pts, resid, spans,
                      y0, y1):  # pragma: no cover
    W = xr.shape[1]
    Hr, Wr = dR.shape
    nan = np.float32(np.nan)
    # the points of a row (float64, NaN: none) before the projector check, which then runs over
    # the row in a branch-free loop (it vectorises; per point it is a chain of three divisions)
    bx = np.empty(W, np.float64)
    by = np.empty(W, np.float64)
    bz = np.empty(W, np.float64)
    bm = np.empty(W, np.float64)
    # the back-match's row buffers: cell index, weights, in-image flag, the cell's four samples
    cidx = np.empty(W, np.int64)
    cwx = np.empty(W, np.float64)
    cwy = np.empty(W, np.float64)
    cin = np.empty(W, np.bool_)
    q00b = np.empty(W, np.float32)
    q01b = np.empty(W, np.float32)
    q10b = np.empty(W, np.float32)
    q11b = np.empty(W, np.float32)
    dRf = dR.reshape(Hr * Wr)
    lr_on = lr_tol > 0.0
    q00, q01, q02 = R1[0, 0], R1[0, 1], R1[0, 2]
    q10, q11, q12 = R1[1, 0], R1[1, 1], R1[1, 2]
    q20, q21, q22 = R1[2, 0], R1[2, 1], R1[2, 2]
    k00, k01, k02 = KP[0, 0], KP[0, 1], KP[0, 2]
    d0, d1, d2, d3, d4, d5, d6, d7 = DP[0], DP[1], DP[2], DP[3], DP[4], DP[5], DP[6], DP[7]
    r00, r01, r02 = RP[0, 0], RP[0, 1], RP[0, 2]
    r10, r11, r12 = RP[1, 0], RP[1, 1], RP[1, 2]
    r20, r21, r22 = RP[2, 0], RP[2, 1], RP[2, 2]
    t0, t1, t2 = TP[0], TP[1], TP[2]
    for y in range(y0, y1):
        s0 = spans[y, 0]
        s1 = spans[y, 1]
        for x in range(0, s0):  # outside the span no match exists: no point
            pts[y, x, 0] = nan
            pts[y, x, 1] = nan
            pts[y, x, 2] = nan
            resid[y, x] = nan
        for x in range(s1, W):
            pts[y, x, 0] = nan
            pts[y, x, 1] = nan
            pts[y, x, 2] = nan
            resid[y, x] = nan
        # (a) the back-match at each pixel's right position, NaN where there is none: no match,
        # outside the right image, too little valid weight.  Where most of the span is
        # matched, in three loops as scanner.stereo.rectify's remap (_back_match_dense: two of
        # them vectorise); on a sparse row pixel by pixel, skipping the unmatched ones; both
        # give the same values
        n = s1 - s0
        xv = xr[y, s0:s1]
        vv = lv[y, s0:s1]
        nm = 0
        for i in range(n):
            nm += 1 if xv[i] == xv[i] else 0
        if lr_on and 2 * nm < n:
            # a sparse row (under half its span matched: a head's silhouette rows): the
            # per-pixel loop, which passes over the unmatched pixels, costs less
            _back_match_sparse(xv, vv, dR, bm[s0:s1])
        else:
            _back_match_dense(xv, vv, dRf, Hr, Wr, lr_on, cidx[s0:s1], cwx[s0:s1], cwy[s0:s1], cin[s0:s1],
                              q00b[s0:s1], q01b[s0:s1], q10b[s0:s1], q11b[s0:s1], bm[s0:s1])
        # (b) the residual and the point, branch-free over views from index 0 (it vectorises:
        # per point three divisions); the same tests as selects
        n = s1 - s0
        xv = xr[y, s0:s1]
        uv = lu[y, s0:s1]
        vv = lv[y, s0:s1]
        rv = resid[y, s0:s1]
        bmv = bm[s0:s1]
        vx = bx[s0:s1]
        vy = by[s0:s1]
        vz = bz[s0:s1]
        lr_on = lr_tol > 0.0
        for i in range(n):
            xs = xv[i]
            ur = uv[i]
            vr = vv[i]
            d = (ur - cx1) - (xs - cx2)
            bk = bmv[i]
            r = abs(bk - d)
            okb = ((bk == bk) & (r <= lr_tol)) if lr_on else (xs == xs)
            rv[i] = (np.float32(r) if lr_on else np.float32(0.0)) if okb else nan
            Z = f * baseline / d
            X = (ur - cx1) * Z / f
            Y = (vr - cy) * Z / f
            # left frame = R1^T * rectified
            px = q00 * X + q10 * Y + q20 * Z
            py = q01 * X + q11 * Y + q21 * Z
            pz = q02 * X + q12 * Y + q22 * Z
            okp = okb & (d > 0.0) & (zmin <= Z) & (zmax >= Z)
            vx[i] = px if okp else np.nan
            vy[i] = py if okp else 0.0  # defined values for the projector check of a pixel
            vz[i] = pz if okp else 0.0  # without a point
        if proj_tol > 0.0:
            # trinocular check: the point must lie on the projector stripe its phase names
            # views from index 0: a loop from a run-time start keeps numba's negative-index
            # checks, which stop the vectorisation
            ph = phase[y, s0:s1]
            vx = bx[s0:s1]
            vy = by[s0:s1]
            vz = bz[s0:s1]
            for i in range(s1 - s0):
                px = vx[i]
                xe = _project_x_sel(px, vy[i], vz[i], k00, k01, k02, d0, d1, d2, d3, d4, d5, d6, d7, r00,
                                    r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2)
                xd = ph[i] * pscale + porigin
                vx[i] = px if abs(xe - xd) <= proj_tol else np.nan  # a NaN point fails too
        for x in range(s0, s1):
            px = bx[x]
            ok = px == px
            pts[y, x, 0] = np.float32(px) if ok else nan
            pts[y, x, 1] = np.float32(by[x]) if ok else nan
            pts[y, x, 2] = np.float32(bz[x]) if ok else nan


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
                projector: ProjectorCheck | None = None,
                resid_out: np.ndarray | None = None,
                spans: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Points (H, W, 3) float32 mm in the left camera frame (NaN x = none) and LR residual (px).

    ``projector`` (with the left camera's decoded, unfiltered ``phase``) enables the
    trinocular check; ``resid_out``: optional float32 (H, W) array for the residual (reused);
    ``spans``: optional int32 (H, 2) column span per row outside which ``xr`` is all NaN
    (:func:`scanner.stereo.fused.row_spans` of the left phase): only the spans are worked on.
    """
    H, W = xr.shape
    pts = np.empty((H, W, 3), np.float32)
    resid = resid_out
    if resid is None or resid.shape != (H, W) or resid.dtype != np.float32 or not resid.flags.c_contiguous:
        resid = np.empty((H, W), np.float32)
    if spans is None:
        spans = np.empty((H, 2), np.int32)
        spans[:, 0] = 0
        spans[:, 1] = W
    if projector is not None and phase is not None:
        pc = projector
        args = (pc.tolerance_px, phase, pc.phase_scale, pc.phase_origin, pc.K, pc.D, pc.R, pc.T)
    else:
        z3 = np.zeros((3, 3))
        args = (0.0, xr, 1.0, 0.0, z3, np.zeros(8), z3, np.zeros(3))
    _triangulate_kernel(xr, rect.left_u, rect.left_v, np.ascontiguousarray(dR), float(lr_tolerance_px),
                        rect.f, rect.cx1, rect.cx2, rect.cy, rect.baseline_mm, np.ascontiguousarray(rect.R1),
                        float(z_min_mm), float(z_max_mm), *args, pts, resid, spans)
    return pts, resid
