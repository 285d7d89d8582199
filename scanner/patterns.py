"""Projected pattern sets and their ``sequence.json`` description.

The default set is phase shifting with binary (defocused) fringes plus a complementary Gray
code for the fringe order; all stripes are vertical, so the code varies along projector
columns, i.e. along the stereo baseline.

Projector coordinate: ``x = column + 0.5`` (projector pixels, measured from the left edge of
column 0).  Meaning of the frame kinds (all are described in ``sequence.json``):

``white`` / ``black``
    all on / all off (optional: without them threshold and modulation come from the phase
    frames).
``gray`` (``bit`` b, ``inverted``)
    bit b (0 = most significant) of a ``gray_bits + complementary``-bit reflected Gray code of
    ``floor(x / stripe)`` where ``stripe = period_px / 2**(b - gray_bits + 1)`` for the
    complementary bit ``b == gray_bits`` and ``period_px`` scaled by powers of two for the others.
    Concretely the first ``gray_bits`` bits encode the fringe order ``k1 = floor(x / P)`` and the
    complementary bit is the least significant bit of the Gray code of ``floor(2 x / P)``; from
    all ``gray_bits + 1`` bits the decoder gets ``k2 = floor((V2 + 1) / 2) = floor(x / P + 1/2)``.
    ``inverted`` frames are the complement (255 - image), used for per-pixel thresholds.
``phase`` (``step`` n, ``steps`` N, ``shift_rad`` d_n)
    on where ``cos(2 pi (x - origin) / P - d_n) > 0`` (binary) or
    ``0.5 + 0.5 cos(...)`` (sine); the decoder recovers
    ``phi = atan2(sum I_n sin d_n, sum I_n cos d_n) = 2 pi (x - origin) / P mod 2 pi``.

Together: absolute phase ``Phi = 2 pi (x - origin) / P`` in [0, 2 pi * 2**gray_bits).

That is the ``phase-shift+gray`` coding, the default; :class:`PatternSet` builds its
sequences.  Everything coding-specific - the ``coding`` block's and the frames' checks in
:meth:`Sequence.from_dict`, :func:`render_frame`, the decode plan - is done by the codec that
``coding.type`` names (:mod:`scanner.codecs`; this one is :mod:`scanner.codecs.phase_gray`).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scanner.codecs import DEFAULT_CODING_TYPE, Codec, codec_for
from scanner.errors import CaptureFormatError, ParameterError

__all__ = [
    "FRAME_KINDS",
    "SEQUENCE_FORMAT",
    "SEQUENCE_VERSION",
    "PatternSet",
    "Sequence",
    "default_pattern_set",
    "render_frame",
    "write_pattern_set",
]

SEQUENCE_FORMAT = "sl-sequence"
SEQUENCE_VERSION = 1
FRAME_KINDS = ("white", "black", "gray", "phase")
CODING_TYPE = DEFAULT_CODING_TYPE

#: defaults chosen by measurement, see docs/patterns.md
DEFAULT_PROJECTOR = (1280, 800)
DEFAULT_PERIOD_PX = 16.0
DEFAULT_STEPS = 8


@dataclass(frozen=True)
class PatternSet:
    """Parameters of a phase-shift + Gray-code pattern set.

    ``period_px``: fringe period in projector pixels (> 2); ``steps``: phase steps N (>= 3);
    ``gray_bits``: Gray-code bits for the fringe order (None: just enough to cover the width);
    ``complementary``: add the complementary Gray bit (recommended: removes edge jumps);
    ``inverse``: add an inverted frame after every Gray frame; ``white_black``: add all-on and
    all-off frames; ``fringe``: ``"binary"`` (VCSEL stripe projector) or ``"sine"`` (8-bit).
    """

    width: int = DEFAULT_PROJECTOR[0]
    height: int = DEFAULT_PROJECTOR[1]
    period_px: float = DEFAULT_PERIOD_PX
    steps: int = DEFAULT_STEPS
    gray_bits: int | None = None
    complementary: bool = True
    inverse: bool = False
    white_black: bool = True
    fringe: str = "binary"
    phase_origin_px: float = 0.0

    def __post_init__(self) -> None:
        if not (8 <= int(self.width) <= 16384 and 1 <= int(self.height) <= 16384):
            raise ParameterError(f"projector size {self.width}x{self.height} px is out of range")
        if not (2.0 < float(self.period_px) <= self.width):
            raise ParameterError(f"fringe period {self.period_px} px must be in (2, {self.width}]")
        if not (3 <= int(self.steps) <= 64):
            raise ParameterError(f"phase steps N={self.steps} must be in [3, 64]")
        if self.fringe not in ("binary", "sine"):
            raise ParameterError(f"fringe {self.fringe!r} must be 'binary' or 'sine'")
        need = max(0, math.ceil(math.log2(max(1.0, (self.width - self.phase_origin_px) / self.period_px))))
        if self.gray_bits is None:
            object.__setattr__(self, "gray_bits", need)
        elif not (0 <= int(self.gray_bits) <= 16):
            raise ParameterError(f"gray_bits={self.gray_bits} must be in [0, 16]")

    @property
    def frame_count(self) -> int:
        g = int(self.gray_bits) + (1 if self.complementary and self.gray_bits else 0)
        return (2 if self.white_black else 0) + g * (2 if self.inverse else 1) + int(self.steps)

    def sequence(self) -> Sequence:
        frames: list[dict[str, Any]] = []
        if self.white_black:
            frames.append({"kind": "white"})
            frames.append({"kind": "black"})
        nbits = int(self.gray_bits) + (1 if self.complementary and self.gray_bits else 0)
        for b in range(nbits):
            frames.append({"kind": "gray", "bit": b, "inverted": False})
            if self.inverse:
                frames.append({"kind": "gray", "bit": b, "inverted": True})
        for n in range(int(self.steps)):
            frames.append({"kind": "phase", "step": n, "steps": int(self.steps),
                           "shift_rad": 2.0 * math.pi * n / int(self.steps)})
        for i, f in enumerate(frames):
            f["image"] = f"{i:03d}.png"
            # keep "image" first for readability
            frames[i] = {"image": f.pop("image"), **f}
        doc = {
            "format": SEQUENCE_FORMAT,
            "version": SEQUENCE_VERSION,
            "projector": {"width": int(self.width), "height": int(self.height)},
            "coding": {
                "type": CODING_TYPE,
                "axis": "x",
                "period_px": float(self.period_px),
                "steps": int(self.steps),
                "gray_bits": int(self.gray_bits),
                "complementary": bool(self.complementary and self.gray_bits),
                "phase_origin_px": float(self.phase_origin_px),
                "fringe": self.fringe,
            },
            "frames": frames,
        }
        return Sequence.from_dict(doc)


def default_pattern_set(width: int = DEFAULT_PROJECTOR[0], height: int = DEFAULT_PROJECTOR[1]) -> PatternSet:
    return PatternSet(width=width, height=height)


@dataclass(frozen=True)
class Sequence:
    """A validated ``sequence.json`` document (see docs/formats.md)."""

    doc: dict[str, Any]

    @property
    def frames(self) -> list[dict[str, Any]]:
        return self.doc["frames"]

    @property
    def coding(self) -> dict[str, Any]:
        return self.doc["coding"]

    @property
    def codec(self) -> Codec:
        """The codec of this sequence's ``coding.type`` (:func:`scanner.codecs.codec_for`)."""
        return codec_for(self.coding.get("type", CODING_TYPE))

    @property
    def projector_size(self) -> tuple[int, int]:
        p = self.doc["projector"]
        return int(p["width"]), int(p["height"])

    def __len__(self) -> int:
        return len(self.frames)

    def indices(self, kind: str, **match: Any) -> list[int]:
        """Indices of the frames of ``kind`` whose keys equal ``match``."""
        return [i for i, f in enumerate(self.frames)
                if f["kind"] == kind and all(f.get(k) == v for k, v in match.items())]

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(self.doc))

    @classmethod
    def from_dict(cls, doc: Any, *, source: str = "sequence") -> Sequence:
        """Validate a sequence document; defects raise :class:`CaptureFormatError` naming the key."""

        def fail(msg: str) -> CaptureFormatError:
            return CaptureFormatError(f"{source}: {msg}")

        if not isinstance(doc, dict):
            raise fail("not a JSON object")
        if doc.get("format") != SEQUENCE_FORMAT:
            raise fail(f"format is {doc.get('format')!r}, expected {SEQUENCE_FORMAT!r}")
        if doc.get("version") != SEQUENCE_VERSION:
            raise fail(f"unsupported version {doc.get('version')!r}")
        proj = doc.get("projector")
        if not isinstance(proj, dict) or not all(isinstance(proj.get(k), int) and proj[k] > 0
                                                 for k in ("width", "height")):
            raise fail("'projector' must hold positive integer 'width' and 'height'")
        coding = doc.get("coding")
        if not isinstance(coding, dict):
            raise fail("missing 'coding' block")
        try:
            codec = codec_for(coding.get("type", CODING_TYPE))
        except CaptureFormatError as exc:
            raise fail(exc.message) from None
        codec.validate(doc, fail)
        return cls(json.loads(json.dumps(doc)))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Sequence:
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError as exc:
            raise CaptureFormatError(f"{path}: not found") from exc
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CaptureFormatError(f"{path}: not valid JSON ({exc})") from exc
        return cls.from_dict(doc, source=str(path))


def render_frame(seq: Sequence, index: int) -> np.ndarray:
    """The 8-bit projector image (height x width) of frame ``index`` (0 = off, 255 = on),
    rendered by the sequence's codec (:attr:`Sequence.codec`)."""
    return seq.codec.render_frame(seq, index)


def write_pattern_set(out: str | os.PathLike[str],
                      pattern_set: PatternSet | Sequence | None = None) -> Sequence:
    """Write one PNG per projected frame and ``sequence.json`` into ``out``.

    ``pattern_set``: a :class:`PatternSet` (default: :func:`default_pattern_set`) or a ready
    :class:`Sequence` of any registered coding (:mod:`scanner.codecs`)."""
    import cv2

    pattern_set = pattern_set or default_pattern_set()
    seq = pattern_set if isinstance(pattern_set, Sequence) else pattern_set.sequence()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(seq.frames):
        img = render_frame(seq, i)
        if not cv2.imwrite(str(out / f["image"]), img):
            raise OSError(f"cannot write {out / f['image']}")
    tmp = out / ".sequence.json.tmp"
    tmp.write_text(json.dumps(seq.doc, indent=2) + "\n")
    os.replace(tmp, out / "sequence.json")
    return seq
