"""Helpers shared by the phase-only codecs (:mod:`scanner.codecs.heterodyne`,
:mod:`scanner.codecs.stereo_phase`): the fringe images, the phase-set frame checks and the
least-squares N-step phase fit.

Fringe of a phase frame (projector coordinate ``x = column + 0.5 - phase_origin_px``, projector
px; period ``p`` px; shift ``d`` rad): ``arg = 2 pi x / p - d``;
``sine``: ``round(127.5 + 127.5 cos(arg))`` clipped to [0, 255];
``binary``: ``255`` where ``cos(arg) > 0``, else ``0``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from scanner.codecs.base import Fail
from scanner.errors import CaptureFormatError

__all__ = ["FRINGES", "PhaseFit", "fringe_row", "phase_fit", "phase_lsq", "step_shifts"]

TWO_PI = 2.0 * math.pi

#: the fringe shapes a phase frame may have
FRINGES = ("sine", "binary")


def fringe_row(width: int, period_px: float, shift_rad: float, origin_px: float, fringe: str) -> np.ndarray:
    """One row (``width`` uint8) of a phase frame (see the module docstring for the formula)."""
    x = np.arange(width, dtype=np.float64) + 0.5 - origin_px
    arg = TWO_PI * x / period_px - shift_rad
    if fringe == "sine":
        return np.clip(np.round(127.5 + 127.5 * np.cos(arg)), 0, 255).astype(np.uint8)
    return np.where(np.cos(arg) > 0, 255, 0).astype(np.uint8)


def frame_image(seq: Any, index: int, period_px: float, default_fringe: str) -> np.ndarray:
    """The projector image (H x W uint8) of frame ``index`` of a phase-shift codec: ``white`` /
    ``black`` references, else an N-step fringe of ``period_px`` (its ``shift_rad``, or
    ``2 pi step / coding.steps``), the coding's ``phase_origin_px`` and ``fringe`` (default
    ``default_fringe``); every row alike (vertical stripes)."""
    w, h = seq.projector_size
    c = seq.coding
    f = seq.frames[index]
    if f["kind"] == "white":
        row = np.full(w, 255, np.uint8)
    elif f["kind"] == "black":
        row = np.zeros(w, np.uint8)
    else:
        shift = float(f.get("shift_rad", 2.0 * math.pi * int(f["step"]) / int(c["steps"])))
        row = fringe_row(w, float(period_px), shift, float(c.get("phase_origin_px", 0.0)),
                         str(c.get("fringe", default_fringe)))
    return np.ascontiguousarray(np.broadcast_to(row, (h, w)))


def step_shifts(
    frames: list[dict[str, Any]], steps: int, fail: Fail, **match: Any
) -> dict[int, tuple[int, float]]:
    """The phase frames of ``frames`` whose keys equal ``match``: ``step -> (frame index,
    shift rad)``; each step in ``0 .. steps-1`` exactly once (``fail`` names the defect)."""
    out: dict[int, tuple[int, float]] = {}
    for i, f in enumerate(frames):
        if f.get("kind") != "phase" or any(f.get(k) != v for k, v in match.items()):
            continue
        n = f.get("step")
        if not isinstance(n, int) or isinstance(n, bool) or not (0 <= n < steps):
            raise fail(f"frames[{i}].step {n!r} is outside 0..{steps - 1}")
        if n in out:
            raise fail(
                f"frames[{i}] repeats phase step {n}" + "".join(f" of {k} {v}" for k, v in match.items())
            )
        shift = f.get("shift_rad", TWO_PI * n / steps)
        if isinstance(shift, bool) or not isinstance(shift, (int, float)) or not math.isfinite(shift):
            raise fail(f"frames[{i}].shift_rad must be a finite number")
        out[n] = (i, float(shift))
    missing = [n for n in range(steps) if n not in out]
    if missing:
        what = "".join(f" of {k} {v}" for k, v in match.items())
        raise fail(f"phase step(s) {missing}{what} have no frame (coding.steps={steps})")
    return out


def phase_lsq(shifts: np.ndarray) -> np.ndarray:
    """(3, N) rows giving ``(A, B cos phi, B sin phi)`` from N intensities ``A + B cos(phi - d_n)``;
    :class:`CaptureFormatError` when the shifts cannot resolve the phase."""
    design = np.stack([np.ones(len(shifts)), np.cos(shifts), np.sin(shifts)], axis=1)
    if np.linalg.matrix_rank(design) < 3:
        raise CaptureFormatError(
            f"sequence: phase shifts {np.round(shifts, 4).tolist()} rad cannot resolve "
            "the phase (need 3 independent shifts)"
        )
    return np.ascontiguousarray(np.linalg.pinv(design))


class PhaseFit:
    """Result of :func:`phase_fit`: wrapped phase ``phi`` in [0, 2 pi) (float32), modulation ``B``
    and mean level ``A`` (DN, float32) and the largest raw value of the set (``vmax``)."""

    __slots__ = ("A", "B", "phi", "vmax")

    def __init__(self, phi: np.ndarray, B: np.ndarray, A: np.ndarray, vmax: np.ndarray) -> None:
        self.phi, self.B, self.A, self.vmax = phi, B, A, vmax


def phase_fit(frames: np.ndarray, idx: np.ndarray, lsq: np.ndarray) -> PhaseFit:
    """Least-squares N-step fit of the frames ``frames[idx]`` (uint16 (F, H, W)) with rows ``lsq``."""
    H, W = frames.shape[1:]
    a = np.zeros((H, W), np.float32)
    c = np.zeros((H, W), np.float32)
    s = np.zeros((H, W), np.float32)
    vmax = np.zeros((H, W), frames.dtype)
    for j, fi in enumerate(idx):
        img = frames[int(fi)]
        f32 = img.astype(np.float32)
        a += np.float32(lsq[0, j]) * f32
        c += np.float32(lsq[1, j]) * f32
        s += np.float32(lsq[2, j]) * f32
        np.maximum(vmax, img, out=vmax)
    phi = np.mod(np.arctan2(s, c), np.float32(TWO_PI)).astype(np.float32)
    phi[phi >= np.float32(TWO_PI)] = 0.0
    return PhaseFit(phi, np.hypot(c, s), a, vmax)
