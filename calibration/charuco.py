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
    centres); ``markers``: number of ArUco markers decoded; ``contrast``: (n,) local contrast
    at each corner (raw DN, 95th minus 5th percentile over 9 x 9 px; corner noise grows as it
    falls, e.g. outside the projector's flood), None when unknown.
    """

    ids: np.ndarray
    corners: np.ndarray
    markers: int
    contrast: np.ndarray | None = None

    def select(self, mask: np.ndarray) -> Detection:
        """The corners where ``mask`` (bool, (n,)) is true."""
        return Detection(
            self.ids[mask],
            self.corners[mask],
            self.markers,
            None if self.contrast is None else self.contrast[mask],
        )

    def contrast_of(self, ids: np.ndarray) -> np.ndarray | None:
        """Contrast for ``ids`` (all present), in that order; None when unknown."""
        if self.contrast is None:
            return None
        pos = {int(i): k for k, i in enumerate(self.ids)}
        return self.contrast[[pos[int(i)] for i in ids]]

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

#: board spec -> (marker squares (squares_y, squares_x) bool, inner-corner grid (cols, rows))
_LAYOUT: dict[BoardSpec, tuple[np.ndarray, tuple[int, int]]] = {}


def _layout(spec: BoardSpec) -> tuple[np.ndarray, tuple[int, int]]:
    """Which squares hold a marker (white squares; the others are black), from the board's
    own marker positions (so the legacy layout is right too), and the inner-corner grid size."""
    if spec not in _LAYOUT:
        mk = np.asarray(spec.board().getObjPoints(), np.float64).mean(axis=1)
        white = np.zeros((spec.squares_y, spec.squares_x), bool)
        ij = np.floor(mk[:, :2] / spec.square_mm).astype(int)
        white[ij[:, 1], ij[:, 0]] = True
        _LAYOUT[spec] = (white, (spec.squares_x - 1, spec.squares_y - 1))
    return _LAYOUT[spec]


def _apply_h(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Board points ``b`` (n, 2) mm mapped through the homography ``H`` to image px (n, 2)."""
    q = np.c_[b, np.ones(len(b))] @ H.T
    return q[:, :2] / q[:, 2:3]


def _local_homography(cid: int, have: dict[int, np.ndarray], obj: np.ndarray, gc: int) -> np.ndarray | None:
    """Board (mm) -> image (px) homography from the found corners within two squares of corner
    ``cid``; None unless one is adjacent and at least 5 span two rows and two columns."""
    c, r = cid % gc, cid // gc
    near = [k for k in have if abs(k % gc - c) <= 2 and abs(k // gc - r) <= 2]
    if not any(abs(k % gc - c) <= 1 and abs(k // gc - r) <= 1 for k in near):
        return None
    if len(near) < 5 or len({k % gc for k in near}) < 2 or len({k // gc for k in near}) < 2:
        return None
    src = obj[near].astype(np.float64)
    dst = np.array([have[k] for k in near])
    H, _ = cv2.findHomography(src, dst, 0)
    return H


def _checker_ok(
    fimg: np.ndarray,
    white: np.ndarray,
    cid: int,
    gc: int,
    here: np.ndarray,
    H: np.ndarray,
    pred: np.ndarray,
    ref: np.ndarray,
    g: float,
) -> bool:
    """Whether the image around the refined corner ``ref`` (px) shows the board's checker
    pattern: samples ``g`` mm diagonally into the squares (c..c+1, r..r+1) must give two dark
    and two bright values at least 0.3 apart (contrast-normalised image)."""
    h, w = fimg.shape
    c, r = cid % gc, cid // gc
    dark, bright = [], []
    for di, dj in ((0, 0), (1, 0), (0, 1), (1, 1)):
        i, j = c + di, r + dj  # square column, row
        off = np.array([(g if di else -g), (g if dj else -g)])
        u, v = _apply_h(H, (here + off)[None])[0] - pred + ref
        if not (0 <= u < w - 1 and 0 <= v < h - 1):
            break
        val = float(cv2.getRectSubPix(fimg, (1, 1), (float(u), float(v)))[0, 0])
        (bright if white[j, i] else dark).append(val)
    return not (len(dark) != 2 or len(bright) != 2 or min(bright) - max(dark) < 0.3)


def _grow_corner(
    fimg: np.ndarray,
    cid: int,
    have: dict[int, np.ndarray],
    obj: np.ndarray,
    white: np.ndarray,
    gc: int,
    spec: BoardSpec,
    crit: tuple[int, int, float],
) -> np.ndarray | None:
    """The refined image position (px, float64) of missing corner ``cid`` predicted from its
    found neighbours ``have``, or None when it cannot be predicted or fails the checks."""
    sq = spec.square_mm
    gap = 0.5 * (spec.square_mm - spec.marker_mm)
    h, w = fimg.shape
    H = _local_homography(cid, have, obj, gc)
    if H is None:
        return None
    here = obj[cid]
    pred, px, py = _apply_h(H, here + np.array([[0.0, 0.0], [sq, 0.0], [0.0, sq]]))
    local = float(min(np.linalg.norm(px - pred), np.linalg.norm(py - pred)))
    win = int(np.clip(0.6 * gap / sq * local, 2, 8))
    if not (win + 2 < pred[0] < w - win - 3 and win + 2 < pred[1] < h - win - 3):
        return None
    ref = cv2.cornerSubPix(
        fimg, pred.reshape(1, 1, 2).astype(np.float32), (win, win), (-1, -1), crit
    ).reshape(2)
    if np.linalg.norm(ref - pred) > 0.2 * local:
        return None
    # the checker pattern around the corner: squares (c..c+1, r..r+1) of the board
    if not _checker_ok(fimg, white, cid, gc, here, H, pred, ref, 0.5 * gap):
        return None
    return ref.astype(np.float64)


def _extend(
    fimg: np.ndarray,
    ids: np.ndarray,
    pts: np.ndarray,
    spec: BoardSpec,
    crit: tuple[int, int, float],
    passes: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Add the corners ChArUco interpolation cannot report because their markers are cut by
    the image border (the outermost ring of corners the board shows, exactly where the lens
    model is least constrained).

    Each missing corner next to detected ones is predicted with a homography fitted to the
    detected corners within two squares of it (local, so lens distortion does not matter),
    refined with ``cv2.cornerSubPix`` and kept only when the refinement stays within a fifth of
    the local square size of the prediction and the image around it shows the board's
    checker pattern there (the two black squares dark, the two marker squares' white gaps
    bright, in the contrast-normalised image).  ``passes`` rings are grown.  Returns the
    (ids, corners (n, 2)) of the added corners."""
    white, (gc, gr) = _layout(spec)
    obj = spec.object_points()[:, :2]
    have = {int(i): np.asarray(p, np.float64) for i, p in zip(ids, pts.reshape(-1, 2))}
    added_ids: list[int] = []
    added_pts: list[np.ndarray] = []
    for _ in range(passes):
        grow: list[tuple[int, np.ndarray]] = []
        for cid in range(gc * gr):
            if cid in have:
                continue
            ref = _grow_corner(fimg, cid, have, obj, white, gc, spec, crit)
            if ref is not None:
                grow.append((cid, ref))
        if not grow:
            break
        for cid, p in grow:
            have[cid] = p
            added_ids.append(cid)
            added_pts.append(p)
    if not added_ids:
        return np.zeros(0, np.int32), np.zeros((0, 2))
    return np.asarray(added_ids, np.int32), np.asarray(added_pts)


def detect(
    image: np.ndarray,
    spec: BoardSpec = DEFAULT_BOARD,
    *,
    refine_window: int | None = None,
    extend: bool = True,
) -> Detection:
    """Find the board's ChArUco corners in ``image`` (raw uint8/uint16 frame).

    Markers are decoded on a contrast-stretched 8-bit copy; every corner is then refined with
    ``cv2.cornerSubPix`` on the float image.  The half window (px) is ``refine_window`` or, by
    default, sized per corner from the distance to its nearest detected neighbour so that it
    stays inside the white gap between the corner and the markers (a window reaching a marker
    edge biases the corner).  Corners whose refinement moves them more than 1.5 px are dropped
    as unreliable.  With ``extend`` (default), corners whose markers the image border cuts
    off are added when the checker pattern around them is seen (:func:`_extend`).  Returns an empty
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
    if extend and ids.size >= 5:
        eids, epts = _extend(fimg, ids, pts, spec, crit)
        if eids.size:
            ids = np.concatenate([ids, eids])
            pts = np.concatenate([pts.reshape(-1, 2), epts.astype(np.float32)]).reshape(-1, 1, 2)
    order = np.argsort(ids)
    xy = pts.reshape(-1, 2).astype(np.float64)[order]
    raw = np.asarray(image, np.float32)
    contrast = np.empty(len(xy))
    for k, (x, y) in enumerate(np.round(xy).astype(int)):
        patch = raw[max(y - 4, 0) : y + 5, max(x - 4, 0) : x + 5]
        lo, hi = np.percentile(patch, (5, 95))
        contrast[k] = hi - lo
    return Detection(ids[order], xy, n_markers, contrast)
