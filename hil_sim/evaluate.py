"""Accuracy of a reconstruction against the simulator's ground truth (per left pixel).

Error of a point = Euclidean distance (mm) to the ground-truth point of the same left pixel
(both in the left camera frame).  Figures:

``rms_mm``            RMS error over all reconstructed points (outliers included);
``median_mm`` / ``p99_mm``  percentiles of the error;
``bias_mm``           mean signed depth error (z_reconstructed - z_true) over the points;
``completeness_pct``  share of left pixels that are lit and seen by both cameras (ground truth
                      ``valid``) that got a point;
``outliers_pct``      share of reconstructed points more than ``outlier_mm`` (1 mm) off;
``extra_points``      points at pixels the ground truth does not call valid (counted in the
                      error figures, since a consumer cannot tell them apart; where the pixel's
                      centre ray misses the surface, the error is the distance to the nearest
                      ground-truth point of its 5 x 5 neighbourhood, infinite if there is none);
``error_map``         (H, W) float32 error per left pixel, NaN where there is no point.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.errors import ParameterError

__all__ = ["Accuracy", "error_map_image", "evaluate"]


@dataclass
class Accuracy:
    """Accuracy figures (mm and %) of one reconstruction; see the module docstring."""

    points: int
    rms_mm: float
    median_mm: float
    p99_mm: float
    bias_mm: float
    completeness_pct: float
    outliers_pct: float
    outlier_mm: float
    extra_points: int
    valid_pixels: int
    error_map: np.ndarray = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in self.__dict__.items()
                if k != "error_map"}


def _truth_arrays(truth: Any) -> tuple[np.ndarray, np.ndarray]:
    """(points (H, W, 3), valid (H, W)) of the left camera from a GroundTruth or a tuple."""
    if isinstance(truth, tuple) and len(truth) == 2:
        pts, valid = truth
    else:
        left = getattr(truth, "left", truth)
        pts, valid = left.points, left.valid
    pts = np.asarray(pts, np.float64)
    valid = np.asarray(valid, bool)
    if pts.ndim != 3 or pts.shape[2] != 3 or valid.shape != pts.shape[:2]:
        raise ParameterError("ground truth must hold points (H, W, 3) and a valid mask (H, W)")
    return pts, valid


def evaluate(result: Any, truth: Any, *, outlier_mm: float = 1.0) -> Accuracy:
    """Compare ``result`` (a Reconstruction, or a PointCloud with a ``pixel`` field) with
    ``truth`` (hil_sim GroundTruth, or a (points, valid) pair of the left camera)."""
    cloud = getattr(result, "cloud", result)
    gpts, valid = _truth_arrays(truth)
    H, W = valid.shape
    if "pixel" not in cloud.fields:
        raise ParameterError("the cloud has no 'pixel' field; cannot pair points with ground truth")
    pix = cloud.fields["pixel"].astype(np.int64)
    u, v = pix[:, 0], pix[:, 1]
    if len(pix) and (u.max() >= W or v.max() >= H):
        raise ParameterError(f"cloud pixels exceed the ground truth's {W}x{H} image")
    pts = cloud.points.astype(np.float64)
    ref = gpts[v, u]
    err = np.linalg.norm(pts - ref, axis=1)
    nohit = np.nonzero(~np.isfinite(err))[0]
    # a pixel whose centre ray misses the surface (a silhouette pixel the surface covers only
    # partly): the error is the distance to the nearest ground-truth point of the 5 x 5
    # neighbourhood; with none there, the point is infinitely wrong
    for i in nohit:
        y0, y1, x0, x1 = max(v[i] - 2, 0), min(v[i] + 3, H), max(u[i] - 2, 0), min(u[i] + 3, W)
        nb = gpts[y0:y1, x0:x1].reshape(-1, 3)
        nb = nb[np.isfinite(nb[:, 0])]
        if len(nb):
            j = int(np.argmin(np.linalg.norm(nb - pts[i], axis=1)))
            err[i] = float(np.linalg.norm(nb[j] - pts[i]))
            ref[i] = nb[j]
        else:
            err[i] = np.inf
    emap = np.full((H, W), np.nan, np.float32)
    emap[v, u] = np.where(np.isfinite(err), err, 1e6).astype(np.float32)
    n = len(err)
    fin = err[np.isfinite(err)]
    covered = np.zeros((H, W), bool)
    covered[v, u] = True
    nvalid = int(valid.sum())
    return Accuracy(
        points=n,
        rms_mm=float(np.sqrt(np.mean(err ** 2))) if n else float("nan"),
        median_mm=float(np.median(err)) if n else float("nan"),
        p99_mm=float(np.percentile(err, 99)) if n else float("nan"),
        bias_mm=(float(np.mean(pts[np.isfinite(err), 2] - ref[np.isfinite(err), 2])) if fin.size
                 else float("nan")),
        completeness_pct=100.0 * float(np.count_nonzero(covered & valid)) / max(nvalid, 1),
        outliers_pct=100.0 * float(np.count_nonzero(err > outlier_mm)) / max(n, 1),
        outlier_mm=float(outlier_mm),
        extra_points=int(np.count_nonzero(~valid[v, u])),
        valid_pixels=nvalid,
        error_map=emap,
    )


def error_map_image(acc: Accuracy, *, vmax_mm: float = 0.3) -> np.ndarray:
    """A BGR uint8 heat map of ``acc.error_map`` (0 .. ``vmax_mm``, black where no point)."""
    import cv2

    e = acc.error_map
    img = np.clip(np.nan_to_num(e, nan=0.0) / vmax_mm, 0, 1)
    col = cv2.applyColorMap((img * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    col[np.isnan(e)] = 0
    return col
