"""Surface fitting of the point map: curvature-adaptive moving least squares (MLS) in 3D.

The pixel-domain phase filter (:func:`scanner.stereo.smooth_phase_sg`) is fast but works on
the phase as a function of the pixel, which is far from polynomial on a small convex object
(a sphere's phase has a square-root singularity at its silhouette): on the self-test's 40 mm
sphere it reads the diameter 0.06-0.09 mm too large.  The surface itself is smooth in 3D,
so metrology fits it there instead (:func:`fit_surface`), on the *unfiltered* triangulated
points:

1. for each point, the neighbours in a ``(2 h0 + 1)^2`` pixel window (within a distance gate,
   so other surfaces do not mix in) give the tangent frame (centroid + principal axes) and a
   local quadric ``w = a + b u + c v + d u^2 + e u v + f v^2`` whose Hessian gives the largest
   principal curvature ``kappa`` (1/mm);
2. the window is then chosen per point so that the quadric's model error over it,
   ``kappa^3 rho^4 / 8`` (the next term of a sphere of radius 1/kappa), stays below
   ``tolerance_mm``: ``rho = (8 tolerance / kappa^3)^(1/4)`` mm, i.e. ``rho * f / z`` pixels,
   clamped to ``[h_min, h_max]``; flat surfaces get the largest window (least noise), curved
   ones a small one (least bias);
3. the quadric is fitted again over that window and the point is moved *along its own
   viewing ray* onto it (Newton), so it stays on its pixel's ray.

Units: mm (points, left camera frame, camera centre at the origin), pixels (windows).
Numba kernels, parallel over rows, release the GIL.
"""

from __future__ import annotations

import logging

import numpy as np
from numba import njit, prange

__all__ = ["fit_surface"]

log = logging.getLogger("scanner.surface")

NCHUNKS = 64
_MIN_NEIGHBOURS = 12


@njit(cache=True, nogil=True, inline="always")
def _jacobi3(a, v):  # pragma: no cover - numba
    """Eigen-decomposition of the symmetric 3x3 ``a`` (in place: eigenvalues on the diagonal,
    eigenvectors in the columns of ``v``), cyclic Jacobi."""
    for i in range(3):
        for j in range(3):
            v[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(12):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        if off < 1e-24:
            break
        for p in range(2):
            for q in range(p + 1, 3):
                if abs(a[p, q]) < 1e-30:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * a[p, q])
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                for k in range(3):
                    akp = a[k, p]
                    akq = a[k, q]
                    a[k, p] = c * akp - s * akq
                    a[k, q] = s * akp + c * akq
                for k in range(3):
                    apk = a[p, k]
                    aqk = a[q, k]
                    a[p, k] = c * apk - s * aqk
                    a[q, k] = s * apk + c * aqk
                for k in range(3):
                    vkp = v[k, p]
                    vkq = v[k, q]
                    v[k, p] = c * vkp - s * vkq
                    v[k, q] = s * vkp + c * vkq


@njit(cache=True, nogil=True, inline="always")
def _solve6(A, b, x):  # pragma: no cover - numba
    """Solve the symmetric positive (semi)definite 6x6 ``A x = b`` by Cholesky with a small
    ridge; returns False when the system is singular."""
    L = np.zeros((6, 6))
    ridge = 1e-9 * (A[0, 0] + 1.0)
    for i in range(6):
        for j in range(i + 1):
            s = A[i, j] + (ridge if i == j else 0.0)
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    return False
                L[i, i] = np.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    y = np.zeros(6)
    for i in range(6):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return True


@njit(cache=True, nogil=True)
def _fit_point(pts, valid, y, x, h, gate, nbr, frame, coef):  # pragma: no cover - numba
    """Tangent frame (``frame`` rows: origin, e1, e2, normal) and quadric ``coef`` of the
    neighbourhood of pixel (y, x); returns the number of neighbours used (0: too few).
    ``nbr``: (>= (2h+1)^2, 3) scratch for the neighbours' offsets from the point (mm).
    Kept as one long function on purpose: it is the per-point numba kernel (gather, PCA frame,
    quadric fit in one pass over the caller's ``nbr`` scratch, only fixed 3x3/6x6 temporaries
    allocated), and splitting it would add calls and array passing per pixel."""
    H, W = valid.shape
    p0x = pts[y, x, 0]
    p0y = pts[y, x, 1]
    p0z = pts[y, x, 2]
    g2 = gate * gate
    n = 0
    for yy in range(max(0, y - h), min(H, y + h + 1)):
        for xx in range(max(0, x - h), min(W, x + h + 1)):
            if not valid[yy, xx]:
                continue
            dx = pts[yy, xx, 0] - p0x
            dy = pts[yy, xx, 1] - p0y
            dz = pts[yy, xx, 2] - p0z
            if dx * dx + dy * dy + dz * dz > g2:
                continue
            nbr[n, 0] = dx
            nbr[n, 1] = dy
            nbr[n, 2] = dz
            n += 1
    if n < _MIN_NEIGHBOURS:
        return 0
    m = np.zeros(3)
    for i in range(n):
        for k in range(3):
            m[k] += nbr[i, k]
    for k in range(3):
        m[k] /= n
    C = np.zeros((3, 3))
    for i in range(n):
        for r in range(3):
            for c in range(r, 3):
                C[r, c] += (nbr[i, r] - m[r]) * (nbr[i, c] - m[c])
    for r in range(3):
        for c in range(r, 3):
            C[r, c] /= n
            C[c, r] = C[r, c]
    V = np.empty((3, 3))
    _jacobi3(C, V)
    # smallest eigenvalue -> normal, largest -> e1
    i0 = 0
    i2 = 0
    for i in range(1, 3):
        if C[i, i] < C[i0, i0]:
            i0 = i
        if C[i, i] > C[i2, i2]:
            i2 = i
    if i0 == i2:
        return 0
    i1 = 3 - i0 - i2
    frame[0, 0] = p0x + m[0]
    frame[0, 1] = p0y + m[1]
    frame[0, 2] = p0z + m[2]
    for k in range(3):
        frame[1, k] = V[k, i2]
        frame[2, k] = V[k, i1]
        frame[3, k] = V[k, i0]
    A = np.zeros((6, 6))
    b = np.zeros(6)
    a = np.empty(6)
    for i in range(n):
        qx = nbr[i, 0] - m[0]
        qy = nbr[i, 1] - m[1]
        qz = nbr[i, 2] - m[2]
        u = qx * frame[1, 0] + qy * frame[1, 1] + qz * frame[1, 2]
        v = qx * frame[2, 0] + qy * frame[2, 1] + qz * frame[2, 2]
        w = qx * frame[3, 0] + qy * frame[3, 1] + qz * frame[3, 2]
        a[0] = 1.0
        a[1] = u
        a[2] = v
        a[3] = u * u
        a[4] = u * v
        a[5] = v * v
        for r in range(6):
            b[r] += a[r] * w
            for c in range(r + 1):
                A[r, c] += a[r] * a[c]
    for r in range(6):
        for c in range(r + 1, 6):
            A[r, c] = A[c, r]
    if not _solve6(A, b, coef):
        return 0
    return n


@njit(cache=True, nogil=True, inline="always")
def _curvature(coef):  # pragma: no cover - numba
    """Largest |principal curvature| (1/mm) of the quadric at its origin (small-slope form)."""
    hxx = 2.0 * coef[3]
    hxy = coef[4]
    hyy = 2.0 * coef[5]
    tr = 0.5 * (hxx + hyy)
    det = np.sqrt(max(0.25 * (hxx - hyy) * (hxx - hyy) + hxy * hxy, 0.0))
    return max(abs(tr + det), abs(tr - det))


@njit(cache=True, nogil=True, inline="always")
def _project_on_ray(pts, y, x, frame, coef, out):  # pragma: no cover - numba
    """Move the point of pixel (y, x) along its viewing ray onto the quadric (Newton);
    returns False if it does not converge to a nearby intersection."""
    p0x = pts[y, x, 0]
    p0y = pts[y, x, 1]
    p0z = pts[y, x, 2]
    r = np.sqrt(p0x * p0x + p0y * p0y + p0z * p0z)
    rx = p0x / r
    ry = p0y / r
    rz = p0z / r
    du = rx * frame[1, 0] + ry * frame[1, 1] + rz * frame[1, 2]
    dv = rx * frame[2, 0] + ry * frame[2, 1] + rz * frame[2, 2]
    dw = rx * frame[3, 0] + ry * frame[3, 1] + rz * frame[3, 2]
    t = 0.0
    for _it in range(6):
        qx = p0x + t * rx - frame[0, 0]
        qy = p0y + t * ry - frame[0, 1]
        qz = p0z + t * rz - frame[0, 2]
        u = qx * frame[1, 0] + qy * frame[1, 1] + qz * frame[1, 2]
        v = qx * frame[2, 0] + qy * frame[2, 1] + qz * frame[2, 2]
        w = qx * frame[3, 0] + qy * frame[3, 1] + qz * frame[3, 2]
        f = w - (coef[0] + coef[1] * u + coef[2] * v + coef[3] * u * u + coef[4] * u * v + coef[5] * v * v)
        fp = dw - (coef[1] * du + coef[2] * dv + 2.0 * coef[3] * u * du + coef[4] * (u * dv + v * du)
                   + 2.0 * coef[5] * v * dv)
        if abs(fp) < 1e-3:
            fp = 1e-3 if fp >= 0 else -1e-3
        step = f / fp
        t -= step
        if abs(step) < 1e-6:
            break
    if not (abs(t) < 5.0):
        return False
    out[0] = p0x + t * rx
    out[1] = p0y + t * ry
    out[2] = p0z + t * rz
    return True


@njit(cache=True, nogil=True)
def _mls_rows(pts, valid, f_px, h0, h_min, h_max, tol, gate_k, out, win, y0, y1):  # pragma: no cover
    W = valid.shape[1]
    frame = np.empty((4, 3))
    coef = np.zeros(6)
    res = np.empty(3)
    nbr = np.empty(((2 * max(h0, h_max) + 1) ** 2, 3))
    for y in range(y0, y1):
        for x in range(W):
            out[y, x, 0] = np.nan
            out[y, x, 1] = np.nan
            out[y, x, 2] = np.nan
            win[y, x] = 0
            if not valid[y, x]:
                continue
            z = pts[y, x, 2]
            px_mm = z / f_px
            h = h_max
            if tol > 0:
                if _fit_point(pts, valid, y, x, h0, gate_k * (h0 + 1) * px_mm, nbr, frame, coef) == 0:
                    continue
                k = _curvature(coef)
                if k > 1e-9:
                    rho = (8.0 * tol / (k * k * k)) ** 0.25
                    hf = rho / px_mm
                    h = h_max if hf >= h_max else max(h_min, int(hf))
                else:
                    h = h_max
            if _fit_point(pts, valid, y, x, h, gate_k * (h + 1) * px_mm, nbr, frame, coef) == 0:
                continue
            if _project_on_ray(pts, y, x, frame, coef, res):
                out[y, x, 0] = res[0]
                out[y, x, 1] = res[1]
                out[y, x, 2] = res[2]
                win[y, x] = h


@njit(cache=True, nogil=True, parallel=True)
def _mls_par(pts, valid, f_px, h0, h_min, h_max, tol, gate_k, out, win, nchunks):  # pragma: no cover
    H = valid.shape[0]
    for c in prange(nchunks):
        _mls_rows(pts, valid, f_px, h0, h_min, h_max, tol, gate_k, out, win,
                  c * H // nchunks, (c + 1) * H // nchunks)


def fit_surface(points: np.ndarray, valid: np.ndarray, focal_px: float, *, tolerance_mm: float = 0.005,
                h_max: int = 16, h_min: int = 3, h0: int = 6,
                gate: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """Curvature-adaptive MLS surface fit of a point map (see the module docstring).

    ``points``: (H, W, 3) mm, left camera frame (camera centre at the origin), NaN where none;
    ``valid``: (H, W) bool, the points to use and fit; ``focal_px``: the camera's focal length
    (px), to turn millimetres into window pixels; ``tolerance_mm``: the quadric model error
    allowed over a window (0: a fixed ``h_max`` window); ``h_min``/``h_max``/``h0``: window
    half-widths (px); ``gate``: neighbours farther than ``gate * (h + 1)`` pixel footprints
    from the point belong to another surface and are ignored.
    Returns (fitted points (H, W, 3) float32, NaN where the fit failed or the pixel was not
    valid; window half-width used (H, W) int16, 0 = none).
    """
    pts = np.ascontiguousarray(points, np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"points must be (H, W, 3), not {pts.shape}")
    ok = np.ascontiguousarray(valid, np.bool_)
    if ok.shape != pts.shape[:2]:
        raise ValueError(f"valid {ok.shape} does not match points {pts.shape[:2]}")
    ok = ok & ~np.isnan(pts[..., 2])
    if not (focal_px > 0 and np.isfinite(focal_px)):
        raise ValueError(f"focal length {focal_px} px must be > 0")
    if not (0 <= tolerance_mm < 10):
        raise ValueError(f"tolerance {tolerance_mm} mm must be in [0, 10)")
    if not (1 <= h_min <= h_max <= 32 and 1 <= h0 <= 32):
        raise ValueError(f"windows h_min={h_min}, h0={h0}, h_max={h_max} px must satisfy "
                         "1 <= h_min <= h_max <= 32")
    out = np.empty(pts.shape, np.float64)
    win = np.empty(ok.shape, np.int16)
    _mls_par(pts, ok, float(focal_px), int(h0), int(h_min), int(h_max), float(tolerance_mm), float(gate),
             out, win, NCHUNKS)
    return out.astype(np.float32), win
