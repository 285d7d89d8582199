"""Guided capture of calibration views: quality gates, coverage feedback, saved view folders.

A view is a flood-lit (projector all-on) frame pair.  Each candidate goes through, in order:

* image size (must match the expected camera size: a wrong size is an error, not a rejection),
* board found in both images, enough corners seen by both cameras,
* sharpness (normalised edge gradient at the corners; motion blur lowers it),
* detection consistency (corners, undistorted with the nominal calibration when one is known,
  must fit the board's homography; single bad corners are dropped, many reject the view),
* duplicates (the board where an accepted view already had it, within ``duplicate_px``).

Coverage feedback: a grid of image cells per camera (which cells hold corners yet) and tilt
directions (left / right / up / down, from a PnP pose), printed as "still missing" hints.

Saved view folder (``scanner calibrate --save-dir`` writes it, ``--from-dir`` reads it)::

    views.json      {"format": "sl-calib-views", "version": 1, "board": {...},
                     "image_width": W, "image_height": H, "bit_depth": B, "views": ["000", ...]}
    left/000.png    16-bit (or 8-bit) grayscale, raw values
    right/000.png
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from calibration.charuco import DEFAULT_BOARD, BoardSpec, Detection, detect
from calibration.solve import StereoView
from scanner.calib import StereoCalibration
from scanner.errors import CalibrationError

__all__ = [
    "CAMERAS",
    "CORNERS",
    "VIEWS_FORMAT",
    "Attempt",
    "AttemptFn",
    "CaptureOptions",
    "Coverage",
    "Guidance",
    "ViewGate",
    "guided_capture",
    "load_view_dir",
    "save_view_dir",
]

log = logging.getLogger("scanner.calibration.capture")

VIEWS_FORMAT = "sl-calib-views"


@dataclass(frozen=True)
class CaptureOptions:
    """Gate thresholds: corners (count), sharpness (edge gradient / contrast, 1/px), px."""

    min_corners: int = 12
    min_sharpness: float = 0.18
    homography_tol_px: float = 2.0
    max_bad_fraction: float = 0.2
    duplicate_px: float = 12.0
    grid: tuple[int, int] = (4, 6)  # rows, cols of the coverage grid
    max_attempts_factor: int = 4
    #: image-corner zones: (width, height) as fractions of the image size, measured from each
    #: of the four image corners; the 5-coefficient lens model is extrapolated beyond the
    #: outermost corners, so each zone of each camera must hold ``corner_need`` corners (of
    #: accepted views; the solve's all-corner refinement uses every corner a camera saw)
    #: before coverage is complete
    corner_zone: tuple[float, float] = (0.1, 0.1)
    corner_need: int = 4
    #: keep capturing past the requested views until the corner zones are covered
    #: (``guided_capture`` gives up after ``max_extra_views`` more accepted views)
    require_corners: bool = True
    max_extra_views: int = 10


def _sharpness(img: np.ndarray, pts: np.ndarray, half: int = 5) -> float:
    """Median over corners of max |gradient| / local contrast (1/px): ~0.5 for a sharp edge,
    ~0.1 for 4 px of motion blur."""
    f = img.astype(np.float32)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    g = np.hypot(gx, gy)
    h, w = f.shape
    vals = []
    for x, y in pts:
        xi, yi = round(x), round(y)
        if half <= xi < w - half and half <= yi < h - half:
            patch = f[yi - half : yi + half + 1, xi - half : xi + half + 1]
            lo, hi = np.percentile(patch, (5, 95))
            if hi - lo > 1e-3:
                vals.append(float(g[yi - half : yi + half + 1, xi - half : xi + half + 1].max() / (hi - lo)))
    return float(np.median(vals)) if vals else 0.0


CAMERAS = ("left", "right")
#: image corners in the order of :attr:`Coverage.corners` columns
CORNERS = ("top-left", "top-right", "bottom-left", "bottom-right")


@dataclass(frozen=True)
class Guidance:
    """What the capture still needs, in a form an operator can act on (the printed "still
    missing" line is made from it; the simulator's person reads it too).

    ``corners``: (camera 0 left / 1 right, corner name of :data:`CORNERS`) whose zone holds
    fewer than ``need`` corners; ``zone_px``: the zones' (width, height) in px from each
    image corner; ``cells``: coverage-grid regions without corners; ``tilts``: tilt directions
    seen fewer than twice."""

    corners: list[tuple[int, str]]
    zone_px: tuple[float, float]
    need: int
    cells: list[str]
    tilts: list[str]


class Coverage:
    """Which image cells and image-corner zones (per camera) and tilt directions the accepted
    views cover."""

    TILTS = ("left", "right", "up", "down")

    def __init__(
        self,
        image_size: tuple[int, int],
        grid: tuple[int, int] = (4, 6),
        corner_zone: tuple[float, float] = (0.1, 0.1),
        corner_need: int = 4,
    ) -> None:
        self.size = image_size
        self.grid = grid
        self.cells = [np.zeros(grid, int), np.zeros(grid, int)]
        self.tilts = dict.fromkeys(self.TILTS, 0)
        self.points: list[list[np.ndarray]] = [[], []]
        w, h = image_size
        self.zone_px = (float(corner_zone[0] * w), float(corner_zone[1] * h))
        self.corner_need = int(corner_need)
        #: (camera, corner) counts of corners inside each image-corner zone
        self.corners = np.zeros((2, len(CORNERS)), int)

    def _zone_counts(self, pts: np.ndarray) -> np.ndarray:
        """Corners of ``pts`` (n, 2 px) inside each image-corner zone, in :data:`CORNERS` order."""
        w, h = self.size
        zw, zh = self.zone_px
        if pts.size == 0:
            return np.zeros(len(CORNERS), int)
        near_l, near_r = pts[:, 0] < zw, pts[:, 0] > w - 1 - zw
        near_t, near_b = pts[:, 1] < zh, pts[:, 1] > h - 1 - zh
        zones = (near_t & near_l, near_t & near_r, near_b & near_l, near_b & near_r)
        return np.array([int(z.sum()) for z in zones])

    @property
    def corners_complete(self) -> bool:
        """Every image-corner zone of both cameras holds ``corner_need`` corners."""
        return bool((self.corners >= self.corner_need).all())

    def guidance(self) -> Guidance:
        """What is still missing (see :class:`Guidance`)."""
        corners = [
            (cam, CORNERS[j])
            for cam in (0, 1)
            for j in range(len(CORNERS))
            if self.corners[cam, j] < self.corner_need
        ]
        r, c = self.grid
        names = []
        empty = (self.cells[0] == 0) | (self.cells[1] == 0)
        for i in range(r):
            for j in range(c):
                if empty[i, j]:
                    vert = "top" if i == 0 else "bottom" if i == r - 1 else "middle"
                    hor = "left" if j == 0 else "right" if j == c - 1 else "centre"
                    names.append(f"{vert}-{hor}")
        tilts = [t for t in self.TILTS if self.tilts[t] < 2]
        return Guidance(corners, self.zone_px, self.corner_need, list(dict.fromkeys(names)), tilts)

    def _cell_counts(self, pts: np.ndarray) -> np.ndarray:
        w, h = self.size
        r, c = self.grid
        H, _, _ = np.histogram2d(pts[:, 1], pts[:, 0], bins=[r, c], range=[[0, h], [0, w]])
        return H.astype(int)

    def add(self, view: StereoView, tilt: tuple[float, float] | None) -> None:
        for cam, det in enumerate((view.left, view.right)):
            if det.count:
                self.cells[cam] += self._cell_counts(det.corners)
                self.points[cam].append(det.corners)
                self.corners[cam] += self._zone_counts(det.corners)
        if tilt is not None:
            tx, ty = tilt  # degrees of rotation about the image y (left/right) and x (up/down) axes
            if tx >= 10:
                self.tilts["right"] += 1
            elif tx <= -10:
                self.tilts["left"] += 1
            if ty >= 10:
                self.tilts["down"] += 1
            elif ty <= -10:
                self.tilts["up"] += 1

    @property
    def fraction(self) -> float:
        """Fraction of grid cells holding corners in both cameras."""
        both = (self.cells[0] > 0) & (self.cells[1] > 0)
        return float(both.mean())

    def missing(self) -> list[str]:
        """Human hints: image corners short of corners (per camera), image regions without
        corners and tilt directions not yet seen."""
        g = self.guidance()
        hints = []
        if g.corners:
            per_cam = []
            for cam in (0, 1):
                names = [n for c, n in g.corners if c == cam]
                if names:
                    per_cam.append(f"{CAMERAS[cam]} {', '.join(names)}")
            hints.append("image corners (hold a board corner right into them): " + "; ".join(per_cam))
        if g.cells:
            hints.append("image regions: " + ", ".join(g.cells[:6]) + (" ..." if len(g.cells) > 6 else ""))
        if g.tilts:
            hints.append("tilts: " + ", ".join(g.tilts))
        return hints


@dataclass
class ViewGate:
    """The quality gates applied to each candidate view (see the module docstring)."""

    board: BoardSpec = DEFAULT_BOARD
    image_size: tuple[int, int] = (1280, 800)
    nominal: StereoCalibration | None = None
    options: CaptureOptions = field(default_factory=CaptureOptions)
    accepted: list[StereoView] = field(default_factory=list)
    #: the raw frames of the first accepted view (for the report's rectified pair)
    first_pair: tuple[np.ndarray, np.ndarray] | None = None
    #: the (left, right) board detections of the last assessed candidate, before the gates
    #: dropped inconsistent corners (None until a candidate of the right size was assessed)
    last_detections: tuple[Detection, Detection] | None = None
    #: the raw (left, right) frames of the last candidate grabbed
    last_frames: tuple[np.ndarray, np.ndarray] = (np.zeros((0, 0), np.uint16), np.zeros((0, 0), np.uint16))

    def check_size(self, img: np.ndarray, what: str) -> None:
        w, h = self.image_size
        if img.ndim != 2 or img.shape != (h, w):
            raise CalibrationError(
                f"{what} is {img.shape[1] if img.ndim >= 2 else '?'}x{img.shape[0]}"
                f"{'' if img.ndim == 2 else ' (not single-channel)'}, expected {w}x{h} "
                f"(the calibrated cameras' size)",
                code="wrong_image_size",
            )

    def _consistent(self, det: Detection, cam: int) -> tuple[Detection, str]:
        obj = self.board.object_points()[det.ids][:, :2]
        pts = det.corners
        tol = self.options.homography_tol_px
        if self.nominal is not None:
            K, D = (self.nominal.K1, self.nominal.D1) if cam == 0 else (self.nominal.K2, self.nominal.D2)
            pts = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, D, P=K).reshape(-1, 2)
        else:
            tol = 4 * tol
        if len(obj) < 4:
            return det, "too few corners"
        _H, mask = cv2.findHomography(obj, pts, cv2.RANSAC, tol)
        if mask is None:
            return det, "corners do not fit the board's geometry"
        good = mask.ravel().astype(bool)
        if (~good).mean() > self.options.max_bad_fraction:
            return (
                det,
                f"{int((~good).sum())} of {good.size} corners inconsistent with the board (bad detection)",
            )
        return det.select(good), ""

    def tilt(self, view: StereoView) -> tuple[float, float] | None:
        """(about-y, about-x) tilt in degrees of the board in the left camera (PnP, nominal K)."""
        ids = view.common()
        if ids.size < 6:
            return None
        obj = self.board.object_points()[ids]
        K = (
            self.nominal.K1
            if self.nominal is not None
            else np.array(
                [
                    [0.9 * self.image_size[0], 0, self.image_size[0] / 2],
                    [0, 0.9 * self.image_size[0], self.image_size[1] / 2],
                    [0, 0, 1],
                ]
            )
        )
        D = self.nominal.D1 if self.nominal is not None else None
        ok, rvec, _ = cv2.solvePnP(obj, view.left.subset(ids), K, D, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return None
        n = cv2.Rodrigues(rvec)[0][:, 2]  # board normal (into the board) in the camera frame
        return math.degrees(math.atan2(n[0], n[2])), math.degrees(math.atan2(n[1], n[2]))

    def assess(self, left: np.ndarray, right: np.ndarray, name: str) -> tuple[StereoView | None, str]:
        """The view if it passes every gate, else (None, reason).  Wrong sizes raise."""
        self.check_size(np.asarray(left), f"view {name}: left image")
        self.check_size(np.asarray(right), f"view {name}: right image")
        dl, dr = detect(left, self.board), detect(right, self.board)
        self.last_detections = (dl, dr)
        if dl.count == 0 or dr.count == 0:
            where = (
                "both images"
                if dl.count == 0 and dr.count == 0
                else "the left image"
                if dl.count == 0
                else "the right image"
            )
            return None, f"board not found in {where}"
        for cam, (img, det) in enumerate(((left, dl), (right, dr))):
            s = _sharpness(img, det.corners)
            if s < self.options.min_sharpness:
                return None, (
                    f"blurred ({'left' if cam == 0 else 'right'} sharpness {s:.2f} < "
                    f"{self.options.min_sharpness:.2f}): hold the board still"
                )
        dl, why = self._consistent(dl, 0)
        if why:
            return None, f"left: {why}"
        dr, why = self._consistent(dr, 1)
        if why:
            return None, f"right: {why}"
        view = StereoView(name, dl, dr)
        n = view.common().size
        if n < self.options.min_corners:
            return None, f"only {n} corners seen by both cameras (need {self.options.min_corners})"
        for prev in self.accepted:
            ids = np.intersect1d(prev.left.ids, dl.ids)
            if ids.size >= 0.8 * min(prev.left.count, dl.count):
                d = np.linalg.norm(prev.left.subset(ids) - dl.subset(ids), axis=1).mean()
                if d < self.options.duplicate_px:
                    return None, f"duplicate of view {prev.name} (board moved {d:.1f} px): move or tilt it"
        return view, ""


ProgressFn = Callable[[int, int, str], None]


def _bar(done: int, total: int, width: int = 30) -> str:
    k = round(width * done / max(total, 1))
    return "[" + "#" * k + "." * (width - k) + "]"


OperatorFn = Callable[[Guidance], None]


@dataclass(frozen=True)
class Attempt:
    """One assessed candidate view, for a live display (the bring-up viewer).

    ``left`` / ``right``: the raw flood-lit frames (uint16 (H, W)); ``detections``: the board
    corners found in each (:class:`~calibration.charuco.Detection`, image px, before the
    consistency gate), or None; ``accepted`` / ``reason``: the gates' verdict; ``number``: the
    attempt's number (1-based); ``views`` / ``n_views``: accepted so far / asked for;
    ``coverage``: the coverage after this attempt; ``hints``: :meth:`Coverage.missing`."""

    left: np.ndarray
    right: np.ndarray
    detections: tuple[Detection, Detection] | None
    accepted: bool
    reason: str
    number: int
    views: int
    n_views: int
    coverage: Coverage
    hints: list[str]


AttemptFn = Callable[[Attempt], None]


def _reason_counts(attempts: list[dict[str, Any]]) -> str:
    reasons: dict[str, int] = {}
    for a in attempts:
        if not a["accepted"]:
            key = a["reason"].split(":")[0].split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
    return ", ".join(f"{r} x{n}" for r, n in reasons.items()) or "none"


def guided_capture(
    grab: Callable[[], tuple[np.ndarray, np.ndarray]],
    n_views: int,
    gate: ViewGate,
    *,
    save_dir: str | os.PathLike[str] | None = None,
    bit_depth: int = 10,
    stream: TextIO | None = sys.stderr,
    max_attempts: int | None = None,
    operator: OperatorFn | None = None,
    on_attempt: AttemptFn | None = None,
) -> tuple[list[StereoView], Coverage, list[dict[str, Any]]]:
    """Grab candidate views with ``grab()`` until ``n_views`` pass the gates and (with
    ``gate.options.require_corners``) every image-corner zone of both cameras holds enough
    corners seen by both cameras.

    Before each grab, ``operator`` (if given) receives the :class:`Guidance` of what is still
    missing: the person holding the board reads it on screen (``stream``), the simulator's
    person through this call.  Shows a progress bar with coverage and the hints on ``stream``
    (None: silent), keeps each accepted frame pair in ``save_dir`` (a view folder, see module
    docstring) and returns (accepted views, coverage, log of every attempt).  ``on_attempt``
    (if given) receives an :class:`Attempt` after each candidate (what a live display draws); an
    exception it raises ends the capture (a cancel).

    Gives up with ``CalibrationError``: ``too_few_views`` when fewer than ``n_views`` passed
    after ``max_attempts`` candidates (default ``max_attempts_factor`` x ``n_views``, plus as
    many again while only the corners are missing); ``incomplete_coverage`` when ``n_views``
    passed but the corner zones are still short after ``max_extra_views`` further accepted views
    or the attempts ran out (the message names the zones).
    """
    if n_views < 1:
        raise CalibrationError(f"number of views {n_views} must be >= 1", code="too_few_views")
    opts = gate.options
    max_attempts = max_attempts or opts.max_attempts_factor * n_views
    cov = Coverage(gate.image_size, opts.grid, opts.corner_zone, opts.corner_need)
    attempts: list[dict[str, Any]] = []
    frames: list[tuple[str, np.ndarray, np.ndarray]] = []
    k = 0

    def done() -> bool:
        return len(gate.accepted) >= n_views and (not opts.require_corners or cov.corners_complete)

    while not done():
        _check_give_up(gate, cov, n_views, k, max_attempts, attempts)
        if operator is not None:
            operator(cov.guidance())
        k += 1
        gate.last_detections = None
        view, why = _attempt(grab, gate, cov, k, attempts, frames, save_dir)
        if stream is not None:
            _show_progress(stream, gate, cov, n_views, view, why)
        if on_attempt is not None:
            left, right = gate.last_frames
            on_attempt(Attempt(left, right, gate.last_detections, view is not None, why, k,
                               len(gate.accepted), n_views, cov, cov.missing()))
    if operator is not None:
        operator(cov.guidance())  # the final state: nothing (or only hints) left to act on
    if save_dir is not None:
        _write_index(Path(save_dir), gate.board, gate.image_size, bit_depth, [f[0] for f in frames])
    return gate.accepted, cov, attempts


def _check_give_up(
    gate: ViewGate, cov: Coverage, n_views: int, k: int, max_attempts: int, attempts: list[dict[str, Any]]
) -> None:
    """Raise :func:`guided_capture`'s ``CalibrationError`` when it should stop trying after ``k``
    attempts: ``too_few_views`` or ``incomplete_coverage`` (naming the short corner zones)."""
    opts = gate.options
    short = len(gate.accepted) < n_views
    if short and k >= max_attempts:
        raise CalibrationError(
            f"too few views: {len(gate.accepted)} of {n_views} accepted after {k} attempts "
            f"(rejections: {_reason_counts(attempts)})",
            code="too_few_views",
        )
    if not short and (k >= 2 * max_attempts or len(gate.accepted) >= n_views + opts.max_extra_views):
        g = cov.guidance()
        zones = "; ".join(
            f"{CAMERAS[c]} {n} ({cov.corners[c, CORNERS.index(n)]} of {g.need})" for c, n in g.corners
        )
        raise CalibrationError(
            f"incomplete coverage: after {len(gate.accepted)} views ({k} attempts) these image "
            f"corners still lack board corners: {zones}; hold a board corner right into each "
            f"named image corner (within {g.zone_px[0]:.0f} x {g.zone_px[1]:.0f} px), tilted "
            f"(the lens model is extrapolated there otherwise)",
            code="incomplete_coverage",
        )


def _attempt(
    grab: Callable[[], tuple[np.ndarray, np.ndarray]],
    gate: ViewGate,
    cov: Coverage,
    k: int,
    attempts: list[dict[str, Any]],
    frames: list[tuple[str, np.ndarray, np.ndarray]],
    save_dir: str | os.PathLike[str] | None,
) -> tuple[StereoView | None, str]:
    """Grab and assess candidate number ``k``; log it in ``attempts`` and, when the gates pass,
    keep it (``gate.accepted``, coverage, ``frames``, ``save_dir``).  Returns (view or None, reason)."""
    name = f"{len(gate.accepted):03d}"
    left, right = grab()
    gate.last_frames = (np.asarray(left), np.asarray(right))
    view, why = gate.assess(np.asarray(left), np.asarray(right), name)
    rec = {"attempt": k, "accepted": view is not None, "reason": why, "name": name if view else None}
    attempts.append(rec)
    if view is not None:
        gate.accepted.append(view)
        if gate.first_pair is None:
            gate.first_pair = (np.asarray(left), np.asarray(right))
        cov.add(view, gate.tilt(view))
        frames.append((name, np.asarray(left), np.asarray(right)))
        if save_dir is not None:
            _save_pair(Path(save_dir), name, left, right)
    return view, why


def _show_progress(
    stream: TextIO, gate: ViewGate, cov: Coverage, n_views: int, view: StereoView | None, why: str
) -> None:
    """One progress line on ``stream``: bar, accepted views, coverage, this attempt, hints."""
    status = "ok" if view is not None else f"rejected: {why}"
    hints = "; ".join(cov.missing()) or "coverage complete"
    stream.write(
        f"\r{_bar(len(gate.accepted), n_views)} {len(gate.accepted)}/{n_views} views, "
        f"coverage {cov.fraction:.0%} | {status} | still missing: {hints}\n"
    )
    stream.flush()


def _save_pair(d: Path, name: str, left: np.ndarray, right: np.ndarray) -> None:
    for cam, img in (("left", left), ("right", right)):
        (d / cam).mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(d / cam / f"{name}.png"), np.asarray(img)):
            raise CalibrationError(f"cannot write {d / cam / f'{name}.png'}")


def _write_index(d: Path, board: BoardSpec, size: tuple[int, int], bit_depth: int, names: list[str]) -> None:
    doc = {
        "format": VIEWS_FORMAT,
        "version": 1,
        "board": board.to_dict(),
        "image_width": size[0],
        "image_height": size[1],
        "bit_depth": bit_depth,
        "views": names,
    }
    tmp = d / ".views.json.tmp"
    tmp.write_text(json.dumps(doc, indent=2))
    os.replace(tmp, d / "views.json")


def save_view_dir(
    d: str | os.PathLike[str],
    pairs: list[tuple[np.ndarray, np.ndarray]],
    board: BoardSpec = DEFAULT_BOARD,
    bit_depth: int = 10,
) -> Path:
    """Write frame pairs as a view folder (names 000, 001, ...)."""
    d = Path(d)
    names = []
    for i, (left, right) in enumerate(pairs):
        names.append(f"{i:03d}")
        _save_pair(d, names[-1], left, right)
    h, w = np.asarray(pairs[0][0]).shape[:2]
    _write_index(d, board, (w, h), bit_depth, names)
    return d


def load_view_dir(
    d: str | os.PathLike[str], board: BoardSpec | None = None
) -> tuple[list[tuple[str, np.ndarray, np.ndarray]], BoardSpec, tuple[int, int] | None]:
    """Read a view folder: ([(name, left, right)], board, image size from views.json or None).

    Without ``views.json`` the pairs are the PNG names present in both ``left/`` and ``right/``
    and the board is ``board`` (or the default).  Raises CalibrationError naming the file for
    a missing folder, an unpaired or unreadable image.
    """
    d = Path(d)
    if not d.is_dir():
        raise CalibrationError(f"{d}: view folder not found")
    index = d / "views.json"
    size = None
    if index.is_file():
        try:
            doc = json.loads(index.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"{index}: not valid JSON ({exc})") from exc
        if doc.get("format") != VIEWS_FORMAT:
            raise CalibrationError(f"{index}: format is {doc.get('format')!r}, expected {VIEWS_FORMAT!r}")
        names = [str(n) for n in doc.get("views", [])]
        if board is None and doc.get("board"):
            board = BoardSpec.from_dict(doc["board"])
        if "image_width" in doc and "image_height" in doc:
            size = (int(doc["image_width"]), int(doc["image_height"]))
    else:
        if not (d / "left").is_dir() or not (d / "right").is_dir():
            raise CalibrationError(f"{d}: expected left/ and right/ image folders (or views.json)")
        ln = {p.stem for p in (d / "left").glob("*.png")}
        rn = {p.stem for p in (d / "right").glob("*.png")}
        unpaired = sorted(ln ^ rn)
        if unpaired:
            raise CalibrationError(
                f"{d}: image(s) without a partner in the other camera: {', '.join(unpaired[:5])}"
            )
        names = sorted(ln)
    if not names:
        raise CalibrationError(f"{d}: no calibration views found", code="too_few_views")
    out = []
    for n in names:
        pair = []
        for cam in ("left", "right"):
            p = d / cam / f"{n}.png"
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p.is_file() else None
            if img is None:
                raise CalibrationError(f"{p}: missing or unreadable image")
            pair.append(img)
        out.append((n, pair[0], pair[1]))
    return out, board or DEFAULT_BOARD, size
