"""Image-based health figures of one capture: modulation, dead zones, sync, coverage, epipolar.

Inputs are raw frames (``uint16`` (frames, H, W), DN) with their :class:`~scanner.patterns.Sequence`
and a :class:`~scanner.calib.StereoCalibration`; outputs are plain numbers and maps for the
report.  Everything here works on hardware captures as well as on simulated ones: nothing reads
simulator ground truth.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from scanner.calib import StereoCalibration
from scanner.errors import ParameterError
from scanner.patterns import Sequence, render_frame

__all__ = [
    "DeadZones",
    "FrameSync",
    "ModulationMaps",
    "decode_coverage",
    "find_dead_zones",
    "frame_levels",
    "modulation_maps",
    "predictable_frames",
    "rectified_row_shift",
    "sequence_frame_levels",
    "sync_from_headers",
    "sync_from_images",
]

log = logging.getLogger("scanner.selftest.analysis")


def _frames(stack: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(stack)
    if a.ndim != 3:
        raise ParameterError(f"{name}: frames must be (frames, height, width), got {a.shape}")
    return a


@dataclass
class ModulationMaps:
    """Per-pixel maps of one camera (DN unless said otherwise).

    ``signal``: white - black (or the phase frames' mean, when the sequence has no white/black);
    ``amplitude``: amplitude of the fringe fundamental, ``(2/N) |sum I_n exp(i d_n)|``;
    ``contrast``: ``amplitude / signal`` (dimensionless; ~0.64 for an ideal square fringe, lower
    with defocus); ``lit``: pixels with enough signal and no saturation.
    """

    signal: np.ndarray
    amplitude: np.ndarray
    contrast: np.ndarray
    lit: np.ndarray
    has_white_black: bool

    def median_contrast(self) -> float:
        v = self.contrast[self.lit]
        return float(np.median(v)) if v.size else 0.0

    def tile_contrast(self, tiles: tuple[int, int] = (8, 5), min_lit: float = 0.2) -> np.ndarray:
        """Median contrast per tile (rows x cols grid over the image); NaN where mostly unlit."""
        h, w = self.contrast.shape
        nx, ny = tiles
        out = np.full((ny, nx), np.nan)
        for j in range(ny):
            for i in range(nx):
                sl = (slice(j * h // ny, (j + 1) * h // ny), slice(i * w // nx, (i + 1) * w // nx))
                m = self.lit[sl]
                if m.mean() >= min_lit:
                    out[j, i] = float(np.median(self.contrast[sl][m]))
        return out


def modulation_maps(frames: np.ndarray, seq: Sequence, bit_depth: int = 10, *,
                    min_signal_dn: float | None = None) -> ModulationMaps:
    """Signal, fringe amplitude and contrast maps of one camera's frames."""
    f = _frames(frames, "modulation").astype(np.float32)
    if f.shape[0] != len(seq):
        raise ParameterError(f"modulation: {f.shape[0]} frames for a {len(seq)}-frame sequence")
    vmax = float((1 << int(bit_depth)) - 1)
    phase = seq.indices("phase")
    if len(phase) < 3:
        raise ParameterError("modulation: the sequence has fewer than 3 phase frames")
    steps = int(seq.coding["steps"])
    shifts = [float(seq.frames[i].get("shift_rad", 2 * math.pi * seq.frames[i]["step"] / steps))
              for i in phase]
    s = np.zeros(f.shape[1:], np.float32)
    c = np.zeros(f.shape[1:], np.float32)
    for i, d in zip(phase, shifts):
        s += f[i] * math.sin(d)
        c += f[i] * math.cos(d)
    amplitude = (2.0 / len(phase)) * np.sqrt(s * s + c * c)
    white, black = seq.indices("white"), seq.indices("black")
    sat = np.zeros(f.shape[1:], bool)
    if white and black:
        signal = f[white[0]] - f[black[0]]
        sat |= f[white[0]] >= vmax
        has_wb = True
    else:
        mean = f[phase].mean(axis=0)
        signal = 2.0 * mean  # black level unknown: contrast then underestimates slightly
        has_wb = False
    for i in phase:
        sat |= f[i] >= vmax
    thr = max(12.0, 0.03 * vmax) if min_signal_dn is None else float(min_signal_dn)
    lit = (signal > thr) & ~sat
    contrast = np.where(lit, amplitude / np.maximum(signal, 1e-3), 0.0).astype(np.float32)
    return ModulationMaps(signal.astype(np.float32), amplitude.astype(np.float32), contrast, lit, has_wb)


@dataclass
class DeadZones:
    """Dim regions of the projected field (``ratio``: signal over its local neighbourhood)."""

    mask: np.ndarray
    ratio: np.ndarray
    regions: list[dict[str, Any]] = field(default_factory=list)
    considered_px: int = 0

    @property
    def area_px(self) -> int:
        return int(sum(r["area_px"] for r in self.regions))

    @property
    def fraction(self) -> float:
        return self.area_px / max(1, self.considered_px)


def find_dead_zones(signal: np.ndarray, lit: np.ndarray, *, ratio_threshold: float = 0.8,
                    window_px: int = 31, min_area_px: int = 12, edge_margin_px: int = 6) -> DeadZones:
    """Regions where the projected light falls well below its surroundings.

    ``ratio = signal / median(signal over a window_px square)`` inside the lit field, which is
    eroded by ``edge_margin_px`` so artefact edges and shadows do not count.  Connected regions
    of ``ratio < ratio_threshold`` with at least ``min_area_px`` pixels are reported (bounding
    box, area, lowest ratio) - a dead or dim stripe segment shows as a thin vertical one.
    """
    sig = np.asarray(signal, np.float32)
    lit = np.asarray(lit, bool)
    # a median over a wide window estimates the undisturbed level; stay in 8/16-bit for cv2
    scale = 65535.0 / max(1.0, float(sig.max()))
    sig16 = np.clip(sig * scale, 0, 65535).astype(np.uint16)
    # cv2.medianBlur takes 16-bit only up to 5 px; use a morphological closing (max of mins),
    # which fills dips narrower than the window and keeps broad shading
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (window_px, 3))
    closed = cv2.morphologyEx(sig16, cv2.MORPH_CLOSE, k).astype(np.float32) / scale
    closed = cv2.GaussianBlur(closed, (0, 0), 2.0)
    core = cv2.erode(lit.astype(np.uint8), np.ones((2 * edge_margin_px + 1,) * 2, np.uint8)) > 0
    ratio = np.where(core, sig / np.maximum(closed, 1e-3), 1.0).astype(np.float32)
    dim = core & (ratio < ratio_threshold)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(dim.astype(np.uint8), connectivity=8)
    regions: list[dict[str, Any]] = []
    keep = np.zeros_like(dim)
    for lab in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[lab])
        if area < min_area_px:
            continue
        sel = labels == lab
        keep |= sel
        regions.append({"u0": x, "v0": y, "width_px": w, "height_px": h, "area_px": area,
                        "min_ratio": float(ratio[sel].min())})
    regions.sort(key=lambda r: -r["area_px"])
    return DeadZones(keep, ratio, regions, int(core.sum()))


@dataclass
class FrameSync:
    """Result of a pattern/trigger synchronisation analysis of one camera."""

    camera: str
    mismatched: list[int]
    lag_frames: int
    detail: str
    levels: list[float] = field(default_factory=list)
    expected: list[float] = field(default_factory=list)


def sequence_frame_levels(seq: Sequence) -> np.ndarray:
    """Expected relative brightness of each frame: the mean of its projector image in [0, 1]."""
    return np.array([float(render_frame(seq, i)[0].mean()) / 255.0 for i in range(len(seq))])


def predictable_frames(seq: Sequence) -> np.ndarray:
    """Frames whose mean brightness does not depend on which part of the projector is in view:
    white, black, phase frames and Gray bits with stripes narrower than 1/16 of the projector
    (coarse Gray bits can be all on or all off over a small artefact)."""
    w, _ = seq.projector_size
    c = seq.coding
    period, gbits = float(c["period_px"]), int(c["gray_bits"])
    out = []
    for f in seq.frames:
        if f["kind"] in ("white", "black", "phase"):
            out.append(True)
        else:
            b = int(f["bit"])
            stripe = period * 2.0 ** (gbits - 1 - b) if b < gbits else period / 2.0
            out.append(stripe <= w / 16.0)
    return np.array(out, bool)


def frame_levels(frames: np.ndarray, region: np.ndarray | None = None) -> np.ndarray:
    """Measured brightness of each frame (mean DN over ``region``), scaled to [0, 1]."""
    f = _frames(frames, "sync")
    if region is None:
        region = np.ones(f.shape[1:], bool)
    m = np.array([float(f[i][region].mean()) for i in range(f.shape[0])])
    lo, hi = float(m.min()), float(m.max())
    return (m - lo) / max(hi - lo, 1e-9)


def sync_from_images(frames: np.ndarray, seq: Sequence, camera: str, *,
                     region: np.ndarray | None = None, tolerance: float = 0.25) -> FrameSync:
    """Was each frame exposed under the pattern it should have been?  (image content only)

    The frame brightness profile (white bright, black dark, stripe frames in between) is
    compared with the sequence's at lags -1, 0, +1 frames; the lag that fits best is reported
    and the frames off by more than ``tolerance`` at lag 0 are listed.  This catches a trigger
    that is early or late by a frame even when the frame headers claim otherwise.
    """
    expected = sequence_frame_levels(seq)
    levels = frame_levels(frames, region)
    pred = predictable_frames(seq)
    n = len(expected)
    errs = {}
    for lag in (-1, 0, 1):
        idx = np.arange(n)
        src = idx - lag
        ok = (src >= 0) & (src < n)
        ok[ok] &= pred[idx[ok]] & pred[src[ok]]
        errs[lag] = float(np.mean(np.abs(levels[idx[ok]] - expected[src[ok]]))) if ok.any() else 1.0
    best = min(errs, key=lambda k: errs[k])
    if errs[0] <= errs[best] + 0.02:
        best = 0
    mismatched = [int(i) for i in np.flatnonzero(pred & (np.abs(levels - expected) > tolerance))]
    if best != 0:
        word = "late" if best > 0 else "early"
        detail = (f"{camera} camera: its frames match the pattern sequence shifted by {best:+d} frame "
                  f"(trigger {word} by {abs(best)} frame)")
    elif mismatched:
        detail = (f"{camera} camera: frame(s) {', '.join(map(str, mismatched[:8]))} are not as bright "
                  "as their pattern should make them")
    else:
        detail = f"{camera} camera: frame brightness follows the pattern sequence"
    return FrameSync(camera, mismatched if best == 0 else list(range(n)), best, detail,
                     levels.tolist(), expected.tolist())


def sync_from_headers(pattern_indices: list[int] | None, camera: str, n_frames: int) -> FrameSync | None:
    """Compare the pattern index each frame header carries with its position in the sequence."""
    if pattern_indices is None:
        return None
    pi = [int(v) for v in pattern_indices]
    mismatched = [i for i in range(n_frames) if i >= len(pi) or pi[i] != i]
    lag = 0
    if mismatched:
        diffs = [i - pi[i] for i in mismatched if i < len(pi)]
        if diffs and all(d == diffs[0] for d in diffs):
            lag = int(diffs[0])
        shown = ", ".join(f"frame {i} carries {pi[i] if i < len(pi) else 'nothing'}"
                          for i in mismatched[:4])
        detail = f"{camera} camera: {shown} (expected its own index)"
    else:
        detail = f"{camera} camera: all {n_frames} frame headers carry the expected pattern index"
    return FrameSync(camera, mismatched, lag, detail)


def _undistorted_rays(calib: StereoCalibration, uv: np.ndarray) -> np.ndarray:
    pts = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), calib.K1, calib.D1).reshape(-1, 2)
    return np.column_stack([pts, np.ones(len(pts))])


def decode_coverage(cloud_pixels: np.ndarray, lit_left: np.ndarray, lit_right: np.ndarray,
                    calib: StereoCalibration, plane_normal: np.ndarray, plane_offset_mm: float,
                    *, margin_px: int = 4) -> tuple[float, np.ndarray]:
    """Share of the left pixels that should decode and did (plane artefact).

    Expected set: left pixels that are lit, whose ray meets the fitted plane ``n . p = d`` at a
    point that projects inside the right image (``margin_px`` from its border) onto a lit right
    pixel.  ``cloud_pixels``: (m, 2) left (u, v) of the decoded points.  Returns the coverage and
    the map of expected-but-missing pixels.
    """
    h, w = lit_left.shape
    vv, uu = np.nonzero(lit_left)
    if len(uu) == 0:
        return 0.0, np.zeros_like(lit_left)
    rays = _undistorted_rays(calib, np.column_stack([uu, vv]).astype(np.float64))
    n = np.asarray(plane_normal, np.float64)
    denom = rays @ n
    t = np.where(np.abs(denom) > 1e-9, float(plane_offset_mm) / np.where(denom == 0, 1, denom), -1)
    pts = rays * t[:, None]
    front = t > 0
    rvec, _ = cv2.Rodrigues(calib.R)
    proj, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, calib.T.reshape(3, 1), calib.K2, calib.D2)
    proj = proj.reshape(-1, 2)
    ur, vr = np.rint(proj[:, 0]).astype(np.int64), np.rint(proj[:, 1]).astype(np.int64)
    inside = front & (ur >= margin_px) & (ur < w - margin_px) & (vr >= margin_px) & (vr < h - margin_px)
    ok = inside.copy()
    ok[inside] = lit_right[vr[inside], ur[inside]]
    expected = np.zeros_like(lit_left)
    expected[vv[ok], uu[ok]] = True
    # keep away from the left image border too (no stereo window there)
    expected[:margin_px] = expected[-margin_px:] = False
    expected[:, :margin_px] = expected[:, -margin_px:] = False
    decoded = np.zeros_like(lit_left)
    px = np.asarray(cloud_pixels)
    if px.size:
        u = np.clip(np.rint(px[:, 0]).astype(np.int64), 0, w - 1)
        v = np.clip(np.rint(px[:, 1]).astype(np.int64), 0, h - 1)
        decoded[v, u] = True
    n_exp = int(expected.sum())
    if n_exp == 0:
        return 0.0, expected
    missing = expected & ~decoded
    return 1.0 - float(missing.sum()) / n_exp, missing


def _rectify(calib: StereoCalibration) -> tuple[Any, Any, Any, Any]:
    size = calib.image_size
    R1, R2, P1, P2, *_ = cv2.stereoRectify(calib.K1, calib.D1, calib.K2, calib.D2, size, calib.R,
                                           calib.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY,
                                           alpha=0)
    m1 = cv2.initUndistortRectifyMap(calib.K1, calib.D1, R1, P1, size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(calib.K2, calib.D2, R2, P2, size, cv2.CV_32FC1)
    return m1, m2, P1, P2


def rectified_row_shift(left_signal: np.ndarray, right_signal: np.ndarray,
                        calib: StereoCalibration, *, max_shift_px: int = 20) -> dict[str, Any]:
    """Vertical disparity (px) of the scene between the rectified left and right images.

    With a correct calibration a scene point lies on the same rectified row in both images,
    whatever its depth, so the images' row profiles (signal summed along each rectified row)
    coincide.  Their offset, found by cross-correlation with parabolic sub-pixel refinement, is
    the epipolar error.  The scene needs horizontal edges (a sphere or ball bar does; a plane
    filling the view does not - then ``valid`` is False).
    """
    m1, m2, _, _ = _rectify(calib)
    lr = cv2.remap(np.asarray(left_signal, np.float32), m1[0], m1[1], cv2.INTER_LINEAR)
    rr = cv2.remap(np.asarray(right_signal, np.float32), m2[0], m2[1], cv2.INTER_LINEAR)
    pl, pr = lr.sum(axis=1).astype(np.float64), rr.sum(axis=1).astype(np.float64)
    # gradient of the profiles: removes the overall level, keeps the edges
    gl, gr = np.gradient(pl), np.gradient(pr)
    energy = float(np.sqrt(np.sum(gl * gl) * np.sum(gr * gr)))
    h = len(pl)
    shifts = np.arange(-max_shift_px, max_shift_px + 1)
    score = np.array([float(np.sum(gl[max(0, -s):h - max(0, s)] * gr[max(0, s):h - max(0, -s)]))
                      for s in shifts]) / max(energy, 1e-12)
    k = int(np.argmax(score))
    frac = 0.0
    if 0 < k < len(score) - 1:
        a, b, c = score[k - 1], score[k], score[k + 1]
        den = a - 2 * b + c
        frac = 0.5 * (a - c) / den if abs(den) > 1e-12 else 0.0
    shift = float(shifts[k] + frac)
    edge = float(np.abs(gl).max() / max(np.abs(pl).max(), 1e-9))
    valid = bool(score[k] > 0.5 and edge > 0.01)
    return {"row_shift_px": shift, "peak_correlation": float(score[k]), "valid": valid,
            "left_rectified": lr, "right_rectified": rr}
