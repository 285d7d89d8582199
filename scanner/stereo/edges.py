"""Flying-pixel rejection at depth discontinuities and shadow edges.

Frames and units.  Input: the triangulated point map's depth ``z`` (float32 (H, W), mm, left
camera frame, NaN = no point) on the ORIGINAL left pixel grid and the ``keep`` mask (bool
(H, W)) left by the outlier filter; tolerances in mm.

Why.  A camera pixel at a silhouette or at a shadow edge integrates two surfaces (or a lit and
a shadowed part of one): its phase is a blend, so it triangulates between the surfaces or
off the lit one by up to a few mm, and the outlier filter keeps it because its neighbours in
the mixed strip agree with it.  On a sphere 40 mm in front of a plane at 350 mm, 0.09 % of the
points were more than 1 mm off, all within 3 px of such an edge.

Rule (:func:`reject_edge_pixels`).  A point is an *edge point* along a row (or a column) when
its neighbour on one side is missing or differs in depth by more than ``jump_mm``.  An edge
point must then continue the surface on its other side: its depth must agree with the linear
extrapolation ``2 z1 - z2`` of its two neighbours on that side within
``tolerance_mm + slope_factor * |z1 - z2|`` (the slope term admits curved, steep surfaces);
with fewer than two such neighbours (a strip 1-2 px wide) it goes.  Interior points are never
touched, so completeness away from edges is unchanged.
"""

from __future__ import annotations

import logging

import numpy as np
from numba import njit, prange

from scanner.errors import ParameterError
from scanner.stereo._common import NCHUNKS

__all__ = ["reject_edge_pixels"]

log = logging.getLogger(__name__)


@njit(cache=True, nogil=True, inline="always")
def _bad_along(z, y, x, dy, dx, jump, tol, k):  # pragma: no cover - numba
    """True when (y, x) is an edge point along (dy, dx) that does not continue its other side."""
    H, W = z.shape
    c = z[y, x]
    for s in (1, -1):
        # side -s: missing or a jump?  then side s must extrapolate to c
        ym = y - s * dy
        xm = x - s * dx
        if 0 <= ym < H and 0 <= xm < W and abs(z[ym, xm] - c) <= jump:
            continue
        y1 = y + s * dy
        x1 = x + s * dx
        y2 = y + 2 * s * dy
        x2 = x + 2 * s * dx
        if not (0 <= y2 < H and 0 <= x2 < W):
            return True
        z1 = z[y1, x1]
        z2 = z[y2, x2]
        # NaN fails every comparison: a missing neighbour on the continuing side -> bad
        if not (abs(c - (2.0 * z1 - z2)) <= tol + k * abs(z1 - z2)):
            return True
    return False


@njit(cache=True, nogil=True)
def _edge_rows(z, keep, jump, tol, k, out, y0, y1):  # pragma: no cover - numba
    W = z.shape[1]
    for y in range(y0, y1):
        for x in range(W):
            if not keep[y, x]:
                out[y, x] = False
                continue
            bad = _bad_along(z, y, x, 0, 1, jump, tol, k) or _bad_along(z, y, x, 1, 0, jump, tol, k)
            out[y, x] = not bad


@njit(cache=True, nogil=True, parallel=True)
def _edge_kernel(z, keep, jump, tol, k, out):  # pragma: no cover - numba
    H = z.shape[0]
    for c in prange(NCHUNKS):
        _edge_rows(z, keep, jump, tol, k, out, c * H // NCHUNKS, (c + 1) * H // NCHUNKS)


def reject_edge_pixels(pts: np.ndarray, keep: np.ndarray, tolerance_mm: float, *, jump_mm: float = 3.0,
                       slope_factor: float = 0.25) -> np.ndarray:
    """``keep`` without the flying pixels at depth edges (module docstring); a new mask.

    ``pts``: float32 (H, W, 3) point map (mm, left frame), ``keep``: bool (H, W).
    ``tolerance_mm`` <= 0 returns ``keep`` unchanged.
    """
    if pts.ndim != 3 or pts.shape[2] != 3 or keep.shape != pts.shape[:2] or keep.dtype != np.bool_:
        raise ParameterError("reject_edge_pixels needs a (H, W, 3) point map and a bool (H, W) mask")
    if tolerance_mm <= 0:
        return keep
    z = np.where(keep, pts[..., 2], np.float32(np.nan)).astype(np.float32)
    out = np.empty_like(keep)
    _edge_kernel(z, np.ascontiguousarray(keep), float(jump_mm), float(tolerance_mm), float(slope_factor), out)
    return out
