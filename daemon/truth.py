"""Error against ground truth for clouds of units that know the true scene (the simulator).

When the open unit declares :class:`scanner.capabilities.GroundTruth`, the capture thread
takes its true surface points right after each capture, and the processing step adds a
per-point field ``error_mm`` (float32, mm) to the published cloud: the distance from each
point to the true surface point behind its left pixel (the cloud's ``pixel`` field, (u, v)),
NaN where the truth has no surface there.  Clouds without a ``pixel`` field, or whose
image size differs from the truth's, get no ``error_mm`` (docs/stream.md).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from scanner.capabilities import GroundTruth
from scanner.pointcloud import PointCloud

__all__ = ["add_error_field", "true_points_of"]

log = logging.getLogger("scanner.daemon")


def true_points_of(scanner: Any, reference_frame: float | None = None) -> np.ndarray | None:
    """The unit's true points per left pixel ((H, W, 3) mm) or None (no capability, no truth),
    at fractional frame index ``reference_frame`` of the capture (a moving subject: the instant
    its cloud states; None: the unit's default)."""
    if not isinstance(scanner, GroundTruth):
        return None
    try:
        pts = scanner.true_points(reference_frame)
    except Exception as exc:  # the truth is a diagnostic: never cost a scan
        log.warning("cannot read the unit's ground truth: %s", exc)
        return None
    return None if pts is None else np.asarray(pts)


def add_error_field(cloud: PointCloud, truth: np.ndarray) -> bool:
    """Add ``error_mm`` to ``cloud`` (see module docstring); False when it cannot be made."""
    px = cloud.fields.get("pixel")
    if px is None or truth.ndim != 3 or truth.shape[2] != 3 or len(cloud) == 0:
        return False
    px = np.asarray(px).reshape(-1, 2).astype(np.intp)
    h, w = truth.shape[:2]
    if px[:, 0].max() >= w or px[:, 1].max() >= h or px.min() < 0:
        log.warning("cloud pixels exceed the ground truth's %dx%d image: no error_mm", w, h)
        return False
    ref = truth[px[:, 1], px[:, 0]]
    err = np.linalg.norm(np.asarray(cloud.points, np.float32) - ref, axis=1).astype(np.float32)
    cloud.fields["error_mm"] = err
    return True
