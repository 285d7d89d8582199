"""Stereo from unwrapped phase: rectification, sub-pixel phase matching, triangulation.

Frames and units.  The calibration maps the left camera to the right one with
``x_right = R x_left + T`` (mm).  Rectification (``cv2.stereoRectify``) rotates both cameras by
``R1`` / ``R2`` into a common frame whose rows are epipolar lines; it is used for *searching*
only.  Points are reported in the LEFT camera's optical frame (mm) and for the ORIGINAL
(distorted) left pixel grid: every valid left pixel (u, v) gets the point on its own viewing
ray, so a cloud is a per-pixel depth map of the left image, which is what ground truth and
consumers index by.  Phase is in rad (float32, NaN = invalid), pixel quantities in px.

Pipeline (all numba kernels, parallel over row bands, GIL released), one module per stage:

1. :mod:`.phase_filter` - :func:`smooth_phase_sg` (default) or :func:`smooth_phase` (box):
   optional separable filter of the unwrapped phase over clean, jump-free windows.
2. :mod:`.rectify` - :class:`Rectification` (once per calibration) and :func:`remap_phase`:
   the right camera's unwrapped phase resampled onto its rectified grid by bilinear
   interpolation that never blends across invalid pixels or phase jumps.
3. :mod:`.matching` - :func:`match_left`: for each left pixel, its rectified position
   ``(ur, vr)`` (exact, through the lens model) and phase ``p``; on the right rectified image
   at height ``vr`` (bilinear between rows) the sub-pixel ``xr`` where the phase crosses ``p``
   is found by walking from the neighbour's disparity (phase is monotonic along a row on
   smooth surfaces) or, failing that, through the row's phase index (:func:`phase_index`).
4. Left-right consistency: the right rectified pixels are matched back into the left
   rectified phase (:func:`match_rows`); a left match whose back-match disagrees by more than
   ``lr_tolerance_px`` is an occlusion or a false match and is dropped (in :func:`triangulate`).
5. :mod:`.triangulate` - :func:`triangulate`: depth from disparity in the rectified frame,
   point along the left pixel's ray in the left camera frame; optional trinocular
   :class:`ProjectorCheck`.
6. :mod:`.cleanup` - :func:`remove_outliers` (points without enough neighbours at a consistent
   depth go), :func:`reject_grazing`, :func:`compact` (map -> cloud arrays);
   :mod:`.edges` - :func:`reject_edge_pixels` (flying pixels at depth and shadow edges).

The names are re-exported here, so ``from scanner.stereo import X`` / ``stereo.X`` keep working.
"""

from __future__ import annotations

from scanner.stereo.cleanup import compact, reject_grazing, remove_outliers
from scanner.stereo.edges import reject_edge_pixels
from scanner.stereo.matching import EDGE_PX, match_left, match_rows, phase_index, repair_orders
from scanner.stereo.phase_filter import sg_coefficients, smooth_phase, smooth_phase_sg
from scanner.stereo.rectify import Rectification, remap_phase
from scanner.stereo.triangulate import ProjectorCheck, triangulate

__all__ = [
    "EDGE_PX",
    "ProjectorCheck",
    "Rectification",
    "compact",
    "match_left",
    "match_rows",
    "phase_index",
    "reject_edge_pixels",
    "reject_grazing",
    "remap_phase",
    "remove_outliers",
    "repair_orders",
    "sg_coefficients",
    "smooth_phase",
    "smooth_phase_sg",
    "triangulate",
]
