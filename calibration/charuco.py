"""The calibration target (a ChArUco board) and its detection in raw camera frames.

Board frame: origin at the board's top-left outer corner, x along the squares' columns, y down
the rows, z into the board (right-handed, OpenCV's convention), millimetres.  ChArUco corner
``i`` is inner chessboard corner ``i`` of ``cv2.aruco.CharucoBoard.getChessboardCorners()``.

Image coordinates follow OpenCV: pixel centres on integer coordinates.

Boards printed with OpenCV older than 4.6 and an even number of rows use the legacy layout
(the first row starts with a black square instead of a marker); :attr:`BoardSpec.legacy`
selects it (``setLegacyPattern(True)``).  A legacy board detected with the new layout (or the
reverse) finds markers but no consistent corners, so the flag is part of the board definition
stored with every calibration.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from scanner.board import DEFAULT_BOARD, BoardSpec
from scanner.errors import CalibrationError

__all__ = [
    "DEFAULT_BOARD",
    "BoardSpec",
    "Detection",
    "detect",
    "to_8bit",
]

log = logging.getLogger("scanner.calibration.charuco")




@dataclass
class Detection:
    """ChArUco corners found in one image.

    ``ids``: (n,) int32 corner ids; ``corners``: (n, 2) float64 pixel coordinates (OpenCV
    centres); ``markers``: number of ArUco markers decoded.
    """

    ids: np.ndarray
    corners: np.ndarray
    markers: int

    @property
    def count(self) -> int:
        return int(self.ids.size)

    def subset(self, ids: np.ndarray) -> np.ndarray:
        """Corner pixels for ``ids`` (all must be present), in that order."""
        pos = {int(i): k for k, i in enumerate(self.ids)}
        return self.corners[[pos[int(i)] for i in ids]]


def to_8bit(image: np.ndarray, bit_depth: int | None = None) -> np.ndarray:
    """A raw frame (uint8, or uint16 holding ``bit_depth`` bits) as uint8, contrast-stretched to
    its 0.5 - 99.5 percentile range so dim far boards still decode."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise CalibrationError(f"expected a single-channel image, got shape {img.shape}")
    f = img.astype(np.float32)
    lo, hi = np.percentile(f[::4, ::4], (0.5, 99.5))
    if hi - lo < 1e-6:
        return np.zeros(img.shape, np.uint8)
    return np.clip((f - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)


def _flatten(img: np.ndarray, k: int = 21) -> np.ndarray:
    """Local contrast normalisation: (img - local min) / (local max - local min), with min/max
    over ``k`` x ``k`` px, smoothed.  Illumination gradients (projector vignetting, 1/r^2
    falloff, tilt) across a corner's window bias the saddle point; this takes them out."""
    f = cv2.GaussianBlur(img, (0, 0), 0.7)
    ker = np.ones((k, k), np.uint8)
    lo = cv2.GaussianBlur(cv2.erode(f, ker), (0, 0), k / 3)
    hi = cv2.GaussianBlur(cv2.dilate(f, ker), (0, 0), k / 3)
    return (f - lo) / np.maximum(hi - lo, 1e-3 * max(float(f.max()), 1.0))


class _DetectorCache:
    def __init__(self) -> None:
        self.key: BoardSpec | None = None
        self.detector: Any = None

    def get(self, spec: BoardSpec) -> Any:
        if self.key != spec:
            params = cv2.aruco.DetectorParameters()
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
            cparams = cv2.aruco.CharucoParameters()
            cparams.minMarkers = 2
            self.detector = cv2.aruco.CharucoDetector(spec.board(), cparams, params)
            self.key = spec
        return self.detector


_cache = _DetectorCache()


def detect(
    image: np.ndarray, spec: BoardSpec = DEFAULT_BOARD, *, refine_window: int | None = None
) -> Detection:
    """Find the board's ChArUco corners in ``image`` (raw uint8/uint16 frame).

    Markers are decoded on a contrast-stretched 8-bit copy; every corner is then refined with
    ``cv2.cornerSubPix`` on the float image.  The half window (px) is ``refine_window`` or, by
    default, sized per corner from the distance to its nearest detected neighbour so that it
    stays inside the white gap between the corner and the markers (a window reaching a marker
    edge biases the corner).  Corners whose refinement moves them more than 1.5 px are dropped
    as unreliable.  Returns an empty
    :class:`Detection` (count 0) when the board is not seen.
    """
    img8 = to_8bit(image)
    det = _cache.get(spec)
    ch_corners, ch_ids, _marker_corners, marker_ids = det.detectBoard(img8)
    n_markers = 0 if marker_ids is None else len(marker_ids)
    if ch_ids is None or len(ch_ids) == 0:
        return Detection(np.zeros(0, np.int32), np.zeros((0, 2)), n_markers)
    ids = np.asarray(ch_ids, np.int32).ravel()
    pts = np.asarray(ch_corners, np.float32).reshape(-1, 1, 2)
    start = pts.copy()
    fimg = _flatten(np.asarray(image, np.float32))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 60, 1e-4)
    h, w = fimg.shape
    xy = pts.reshape(-1, 2).astype(np.float64)
    if refine_window is not None:
        wins = np.full(len(xy), int(refine_window))
    elif len(xy) > 1:
        d2 = np.sum((xy[:, None, :] - xy[None, :, :]) ** 2, axis=2)
        np.fill_diagonal(d2, np.inf)
        gap = 0.5 * (spec.square_mm - spec.marker_mm) / spec.square_mm
        wins = np.clip((0.6 * gap * np.sqrt(d2.min(axis=1))).astype(int), 2, 8)
    else:
        wins = np.full(len(xy), 3)
    inside = (
        (xy[:, 0] > wins + 1) & (xy[:, 0] < w - wins - 2) & (xy[:, 1] > wins + 1) & (xy[:, 1] < h - wins - 2)
    )
    pts, start, ids, wins = pts[inside], start[inside], ids[inside], wins[inside]
    for win in np.unique(wins):
        sel = wins == win
        pts[sel] = cv2.cornerSubPix(
            fimg, np.ascontiguousarray(pts[sel]), (int(win), int(win)), (-1, -1), crit
        )
    if ids.size:
        moved = np.linalg.norm((pts - start).reshape(-1, 2), axis=1)
        keep = moved < 1.5
        pts, ids = pts[keep], ids[keep]
    order = np.argsort(ids)
    return Detection(ids[order], pts.reshape(-1, 2).astype(np.float64)[order], n_markers)
