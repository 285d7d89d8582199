"""The default codec, ``phase-shift+gray``: N-step phase shifting + (complementary) Gray code.

What each frame kind encodes is described in :mod:`scanner.patterns` (the set's builder,
:class:`scanner.patterns.PatternSet`, lives there); the decode maths in :mod:`scanner.decode`,
whose numba kernels this codec drives.  This module owns the ``coding`` block's schema checks
(``axis`` ``"x"``, ``period_px`` > 2, ``steps`` in [3, 64], ``gray_bits`` in [0, 16],
``complementary``, ``phase_origin_px``, ``fringe``), the frame checks, the rendering and the
decode plan.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from scanner import decode as _decode
from scanner.codecs import DEFAULT_CODING_TYPE, register_codec
from scanner.codecs.base import Codec, Fail, check_frame
from scanner.errors import CaptureFormatError
from scanner.motion import PhaseGroup
from scanner.patterns import FRAME_KINDS, Sequence

__all__ = ["PhaseGrayCodec", "PhaseGrayCoding", "build_plan"]

log = logging.getLogger("scanner.codecs.phase_gray")

TWO_PI = 2.0 * math.pi


def _gray(v: np.ndarray) -> np.ndarray:
    return v ^ (v >> 1)


@dataclass(frozen=True)
class PhaseGrayCoding:
    """The parsed ``coding`` block: fringe period (projector px), phase steps, Gray bits,
    complementary bit, phase origin (projector px) and fringe shape."""

    period_px: float
    steps: int
    gray_bits: int
    complementary: bool
    phase_origin_px: float
    fringe: str


def _check_coding(coding: dict[str, Any], fail: Fail) -> PhaseGrayCoding:
    if coding.get("axis", "x") != "x":
        raise fail("coding.axis must be 'x' (vertical stripes along the baseline)")
    try:
        period = float(coding["period_px"])
        steps = int(coding["steps"])
        gbits = int(coding["gray_bits"])
    except (KeyError, TypeError, ValueError) as exc:
        raise fail(f"coding needs numeric period_px, steps and gray_bits ({exc})") from exc
    if not (math.isfinite(period) and period > 2):
        raise fail(f"coding.period_px={period} must be > 2")
    if not (3 <= steps <= 64):
        raise fail(f"coding.steps={steps} must be in [3, 64]")
    if not (0 <= gbits <= 16):
        raise fail(f"coding.gray_bits={gbits} must be in [0, 16]")
    comp = bool(coding.get("complementary", False))
    return PhaseGrayCoding(period, steps, gbits, comp, float(coding.get("phase_origin_px", 0.0)),
                           str(coding.get("fringe", "binary")))


def _check_frames(frames: Any, c: PhaseGrayCoding, fail: Fail) -> None:
    """Every frame valid, each phase step and each (non-inverted) Gray bit present exactly once."""
    steps, gbits, comp = c.steps, c.gray_bits, c.complementary
    if not isinstance(frames, list) or not frames:
        raise fail("'frames' must be a non-empty list")
    seen_steps: set[int] = set()
    seen_bits: set[tuple[int, bool]] = set()
    for i, f in enumerate(frames):
        check_frame(i, f, FRAME_KINDS, fail)
        kind = f["kind"]
        if kind == "gray":
            b = f.get("bit")
            if not isinstance(b, int) or not (0 <= b < gbits + (1 if comp else 0)):
                raise fail(f"frames[{i}].bit {b!r} is outside the {gbits}-bit code")
            key = (b, bool(f.get("inverted", False)))
            if key in seen_bits:
                raise fail(f"frames[{i}] repeats gray bit {b}")
            seen_bits.add(key)
        elif kind == "phase":
            n = f.get("step")
            if not isinstance(n, int) or not (0 <= n < steps):
                raise fail(f"frames[{i}].step {n!r} is outside 0..{steps - 1}")
            if int(f.get("steps", steps)) != steps:
                raise fail(f"frames[{i}].steps disagrees with coding.steps")
            if n in seen_steps:
                raise fail(f"frames[{i}] repeats phase step {n}")
            seen_steps.add(n)
            shift = f.get("shift_rad", 2 * math.pi * n / steps)
            if not isinstance(shift, (int, float)) or not math.isfinite(shift):
                raise fail(f"frames[{i}].shift_rad must be a finite number")
    if len(seen_steps) != steps:
        raise fail(f"{len(seen_steps)} phase frames for coding.steps={steps}")
    for b in range(gbits + (1 if comp else 0)):
        if (b, False) not in seen_bits:
            raise fail(f"gray bit {b} has no (non-inverted) frame")


def build_plan(seq: Sequence) -> _decode.DecodePlan:
    """The :class:`scanner.decode.DecodePlan` of a phase-shift + Gray sequence (flat arrays:
    frame index per phase step and Gray bit, least-squares rows of the phase shifts)."""
    c = seq.coding
    steps = int(c["steps"])
    period = float(c["period_px"])
    gbits = int(c["gray_bits"])
    comp = bool(c.get("complementary", False)) and gbits > 0
    phase_idx = np.full(steps, -1, np.int64)
    shifts = np.zeros(steps)
    white = black = -1
    nbits = gbits + (1 if comp else 0)
    gidx = np.full(max(nbits, 1), -1, np.int64)
    ginv = np.full(max(nbits, 1), -1, np.int64)
    for i, f in enumerate(seq.frames):
        k = f["kind"]
        if k == "phase":
            n = int(f["step"])
            phase_idx[n] = i
            shifts[n] = float(f.get("shift_rad", TWO_PI * n / steps))
        elif k == "white":
            white = i if white < 0 else white
        elif k == "black":
            black = i if black < 0 else black
        elif k == "gray":
            b = int(f["bit"])
            if b >= nbits:
                continue  # a complementary bit the coding block does not use
            if f.get("inverted", False):
                ginv[b] = i
            else:
                gidx[b] = i
    if np.any(phase_idx < 0):
        raise CaptureFormatError("sequence: missing phase step(s) "
                                 f"{[n for n in range(steps) if phase_idx[n] < 0]}")
    if nbits and np.any(gidx[:nbits] < 0):
        raise CaptureFormatError("sequence: missing Gray bit frame(s)")
    design = np.stack([np.ones(steps), np.cos(shifts), np.sin(shifts)], axis=1)
    if np.linalg.matrix_rank(design) < 3:
        raise CaptureFormatError(
            f"sequence: phase shifts {np.round(shifts, 4).tolist()} rad cannot resolve the phase "
            "(need 3 independent shifts)")
    lsq = np.linalg.pinv(design)  # (3, N)
    return _decode.DecodePlan(len(seq), period, gbits, comp, phase_idx, np.ascontiguousarray(lsq),
                              gidx, ginv, white, black, float(c.get("phase_origin_px", 0.0)))


@register_codec
class PhaseGrayCodec(Codec):
    """Phase shifting (binary or sine fringes) with a (complementary) Gray code for the order."""

    type = DEFAULT_CODING_TYPE
    frame_kinds = FRAME_KINDS

    def validate(self, doc: dict[str, Any], fail: Fail) -> PhaseGrayCoding:
        coding = _check_coding(doc["coding"], fail)
        _check_frames(doc.get("frames"), coding, fail)
        return coding

    def render_frame(self, seq: Sequence, index: int) -> np.ndarray:
        w, h = seq.projector_size
        c = seq.coding
        f = seq.frames[index]
        x = np.arange(w, dtype=np.float64) + 0.5 - float(c.get("phase_origin_px", 0.0))
        period = float(c["period_px"])
        kind = f["kind"]
        if kind == "white":
            row = np.full(w, 255, np.uint8)
        elif kind == "black":
            row = np.zeros(w, np.uint8)
        elif kind == "gray":
            gbits = int(c["gray_bits"])
            b = int(f["bit"])
            if b < gbits:
                v = np.floor(x / period).astype(np.int64)
                code = _gray(np.clip(v, 0, None))
                bit = (code >> (gbits - 1 - b)) & 1
            else:  # complementary bit: LSB of the (gray_bits+1)-bit Gray code of floor(2x/P)
                v = np.floor(2.0 * x / period).astype(np.int64)
                bit = _gray(np.clip(v, 0, None)) & 1
            row = (bit * 255).astype(np.uint8)
            if f.get("inverted", False):
                row = 255 - row
        elif kind == "phase":
            n = int(f["step"])
            shift = float(f.get("shift_rad", 2 * math.pi * n / int(c["steps"])))
            arg = 2.0 * math.pi * x / period - shift
            if c.get("fringe", "binary") == "sine":
                row = np.clip(np.round(127.5 + 127.5 * np.cos(arg)), 0, 255).astype(np.uint8)
            else:
                row = np.where(np.cos(arg) > 0, 255, 0).astype(np.uint8)
        else:  # pragma: no cover - validated in Sequence.from_dict
            raise CaptureFormatError(f"unknown frame kind {kind!r}")
        return np.ascontiguousarray(np.broadcast_to(row, (h, w)))

    def plan(self, seq: Sequence) -> _decode.DecodePlan:
        return build_plan(seq)

    def phase_groups(self, seq: Sequence) -> list[PhaseGroup]:
        steps = int(seq.coding["steps"])
        ph = sorted((int(f["step"]), i, float(f.get("shift_rad", TWO_PI * int(f["step"]) / steps)))
                    for i, f in enumerate(seq.frames) if f["kind"] == "phase")
        return [PhaseGroup(tuple(i for _, i, _ in ph), tuple(d for _, _, d in ph),
                           float(seq.coding["period_px"]))]

    def decode(self, frames: np.ndarray, plan: Any, *, bit_depth: int = 10, min_contrast_dn: float = 8.0,
               min_modulation_dn: float = 4.0, min_modulation_ratio: float = 0.05,
               reject_saturated: bool = True) -> _decode.DecodeResult:
        return _decode.decode_frames(frames, plan, bit_depth=bit_depth, min_contrast_dn=min_contrast_dn,
                                     min_modulation_dn=min_modulation_dn,
                                     min_modulation_ratio=min_modulation_ratio,
                                     reject_saturated=reject_saturated)
