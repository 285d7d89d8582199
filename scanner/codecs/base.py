"""The :class:`Codec` interface: one pattern coding = schema checks + rendering + decode plan.

A codec is selected by the sequence's ``coding.type`` (see :mod:`scanner.codecs`).  It owns

* :meth:`Codec.validate`: the checks of its ``coding`` block and of its frames (the generic
  document checks - format, version, projector - are done by
  :meth:`scanner.patterns.Sequence.from_dict` before it is called);
* :meth:`Codec.render_frame`: the 8-bit projector image of one frame;
* :meth:`Codec.plan` / :meth:`Codec.decode`: the per-sequence decode plan and the per-camera
  decode into what the stereo matcher consumes, a :class:`scanner.decode.DecodeResult`:
  unwrapped phase ``Phi = 2 pi (x - phase_origin_px) / period_px`` (rad, float32, NaN where
  invalid) of the projector coordinate ``x`` (projector px, ``column + 0.5``), modulation (DN),
  intensity ([0, 1] of full scale) and validity flags (0 = valid).

Codecs hold no state; the registry keeps one instance per class.
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from scanner.errors import CaptureFormatError

if TYPE_CHECKING:  # pragma: no cover - typing only (scanner.patterns imports this package)
    from scanner.decode import DecodeResult
    from scanner.motion import PhaseGroup
    from scanner.patterns import Sequence

__all__ = ["FLAG_ORDER", "Codec", "DecodePlanLike", "Fail", "check_frame_list", "reference_timestamp"]

log = logging.getLogger("scanner.codecs")

#: decode flag (beside scanner.decode.FLAG_*) of a pixel whose fringe order is not trusted:
#: the heterodyne orders disagree, or the stereo geometry leaves no or several candidates
FLAG_ORDER = 8

#: builds the error for a defect, prefixed with the document's source (file name or "sequence")
Fail = Callable[[str], CaptureFormatError]


class DecodePlanLike(Protocol):
    """What :class:`scanner.reconstruct.Reconstructor` reads from a codec's decode plan."""

    #: frames per camera the plan expects
    n_frames: int
    #: projector px per 2 pi of decoded phase
    period_px: float
    #: projector coordinate (px) where the decoded phase is 0
    phase_origin_px: float


def check_frame_list(doc: dict[str, Any], kinds: tuple[str, ...], fail: Fail) -> list[dict[str, Any]]:
    """The generic frame checks every codec shares: ``frames`` is a non-empty list of objects,
    each with a ``kind`` out of ``kinds`` and an ``image`` file name; returns the list."""
    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise fail("'frames' must be a non-empty list")
    for i, f in enumerate(frames):
        check_frame(i, f, kinds, fail)
    return frames


def check_frame(i: int, f: Any, kinds: tuple[str, ...], fail: Fail) -> None:
    """Frame ``i`` is an object with a known ``kind`` and an ``image`` file name."""
    if not isinstance(f, dict):
        raise fail(f"frames[{i}] is not an object")
    kind = f.get("kind")
    if kind not in kinds:
        raise fail(f"frames[{i}].kind {kind!r} is unknown (known: {', '.join(kinds)})")
    if not isinstance(f.get("image"), str) or not f["image"]:
        raise fail(f"frames[{i}].image must be a file name")


def reference_timestamp(frames: tuple[int, ...], timestamps: Any) -> int | None:
    """The reference instant of a capture on its own clock: the mean (rounded to an integer) of
    the per-frame ``timestamps`` (e.g. ``device_timestamps_us``) of the reference ``frames``
    (:meth:`Codec.reference_frames`); None when the timestamps are missing, not one number per
    frame of the sequence, or not finite."""
    if not isinstance(timestamps, (list, tuple)) or not frames or max(frames) >= len(timestamps):
        return None
    try:
        ts = [float(timestamps[i]) for i in frames]
    except (TypeError, ValueError):
        return None
    m = float(np.mean(ts))
    return round(m) if np.isfinite(m) else None


class Codec(abc.ABC):
    """One pattern coding (see module docstring); subclasses set :attr:`type` and
    :attr:`frame_kinds` and implement the four abstract methods."""

    #: the ``coding.type`` this codec handles
    type: ClassVar[str] = ""
    #: the frame kinds its sequences may hold
    frame_kinds: ClassVar[tuple[str, ...]] = ()
    #: the phase filter's kink gate (``ReconstructParams.smooth_max_bias``) is multiplied by this
    #: for the codec's output phase: a codec whose phase is noisier per pixel than the default
    #: 8-step set's widens it, else the noise of the 3-mean the gate compares with reads as a
    #: kink and the filter falls back to the 3-mean over much of the surface
    smooth_gate_scale: ClassVar[float] = 1.0

    @abc.abstractmethod
    def validate(self, doc: dict[str, Any], fail: Fail) -> Any:
        """Check ``doc['coding']`` and ``doc['frames']``; raise ``fail(msg)`` naming the key of
        the first defect.  Returns the parsed coding (codec-specific)."""

    @abc.abstractmethod
    def render_frame(self, seq: Sequence, index: int) -> np.ndarray:
        """The 8-bit projector image (height x width, uint8; 0 = off, 255 = on) of frame ``index``."""

    @abc.abstractmethod
    def plan(self, seq: Sequence) -> DecodePlanLike:
        """The decode plan of ``seq`` (computed once per sequence; see :class:`DecodePlanLike`)."""

    @abc.abstractmethod
    def decode(self, frames: np.ndarray, plan: Any, *, bit_depth: int = 10, min_contrast_dn: float = 8.0,
               min_modulation_dn: float = 4.0, min_modulation_ratio: float = 0.05,
               reject_saturated: bool = True) -> DecodeResult:
        """Decode one camera's frames (uint16 (F, H, W) raw DN) under ``plan``; thresholds in DN
        of the ``bit_depth``-bit raw values (ratio: modulation / mean level)."""

    def stereo_unwrap(self, left: DecodeResult, right: DecodeResult, rect: Any, calibration: Any,
                      plan: Any) -> tuple[DecodeResult, DecodeResult] | None:
        """Optional two-camera step, run by :class:`scanner.reconstruct.Reconstructor` right after
        both cameras' :meth:`decode`: a codec whose fringe order needs both views (e.g.
        ``stereo-phase``) returns the two decodes with unwrapped phase, given the rectification
        (:class:`scanner.stereo.Rectification`), the :class:`scanner.calib.StereoCalibration`
        and its plan.  The default, ``None``, means :meth:`decode` already unwrapped each camera."""
        return None

    def phase_groups(self, seq: Sequence) -> list[PhaseGroup]:
        """The sequence's phase-shifted frame groups (frame indices, shifts, period), for the
        motion analysis of :mod:`scanner.motion`; the default (none) disables it."""
        return []

    def reference_frames(self, seq: Sequence) -> tuple[int, ...]:
        """The frames whose exposures a cloud of ``seq`` represents (docs/reconstruction.md
        "Which instant a cloud represents"): the frames of the output phase groups (those marked
        ``finest``; the first group if none is), sorted; every frame of the sequence when the
        codec declares no phase groups.  The geometry comes from these frames alone (other
        frames, such as Gray codes, only pick integer fringe orders)."""
        groups = self.phase_groups(seq)
        fine = [g for g in groups if g.finest] or groups[:1]
        idx = sorted({int(i) for g in fine for i in g.frame_idx})
        return tuple(idx) if idx else tuple(range(len(seq)))

    def reference_frame(self, seq: Sequence) -> float:
        """The instant a cloud of ``seq`` represents, as a fractional frame index from the first
        frame: the mean index of :meth:`reference_frames` (frame ``i`` is exposed ``i / fps``
        after frame 0 at a steady rate; with per-frame timestamps the instant is the mean of
        those frames' timestamps)."""
        return float(np.mean(self.reference_frames(seq)))

    def frames(self, seq: Sequence) -> Iterator[np.ndarray]:
        """Every projector image of ``seq`` in order (see :meth:`render_frame`)."""
        for i in range(len(seq)):
            yield self.render_frame(seq, i)
