"""Pattern codecs: the registry, the default codec unchanged, and a second codec in one file.

:class:`TwoFrequencyCodec` below is a complete toy codec (schema, rendering, decode) defined
only here: two sine phase-shift sets, a fine one (``period_px``) and one whose single period
spans the projector, the coarse phase picking the fine fringe order (temporal unwrapping).  It
is registered, written as PNGs + ``sequence.json``, rendered on the simulator, read back as a
capture folder and reconstructed by :func:`scanner.reconstruct.reconstruct_capture` - no other
file of the scanner knows about it.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from importlib.metadata import EntryPoint
from typing import Any

import numpy as np
import pytest

import scanner.codecs as codecs
from hil_sim.evaluate import evaluate
from hil_sim.render import simulate_capture
from hil_sim.rig import default_rig, scaled_rig
from scanner.capture import read_capture, write_capture
from scanner.codecs import CODECS, Codec, check_frame_list, codec_for, codec_types, register_codec
from scanner.codecs.phase_gray import PhaseGrayCodec
from scanner.decode import FLAG_LOW_MODULATION, FLAG_SATURATED, FLAG_SHADOW, DecodePlan, DecodeResult
from scanner.errors import CaptureFormatError, ParameterError
from scanner.patterns import PatternSet, Sequence, render_frame, write_pattern_set
from scanner.reconstruct import Reconstructor, reconstruct_capture

TOY_TYPE = "test-two-frequency"


@dataclass(frozen=True)
class TwoFrequencyPlan:
    n_frames: int
    period_px: float
    phase_origin_px: float
    coarse_period_px: float
    fine_idx: np.ndarray
    coarse_idx: np.ndarray
    steps: int


class TwoFrequencyCodec(Codec):
    """Fine + coarse (one period over the projector width) N-step sine phase shifting."""

    type = TOY_TYPE
    frame_kinds = ("fine", "coarse")

    def validate(self, doc: dict[str, Any], fail: Any) -> dict[str, Any]:
        c = doc["coding"]
        if not (isinstance(c.get("period_px"), (int, float)) and c["period_px"] > 2):
            raise fail("coding.period_px must be a number > 2")
        if not (isinstance(c.get("steps"), int) and 3 <= c["steps"] <= 32):
            raise fail("coding.steps must be an integer in [3, 32]")
        frames = check_frame_list(doc, self.frame_kinds, fail)
        for kind in self.frame_kinds:
            got = sorted(f.get("step", -1) for f in frames if f["kind"] == kind)
            if got != list(range(c["steps"])):
                raise fail(f"the {kind} frames must hold steps 0..{c['steps'] - 1} once each")
        return c

    def _period(self, seq: Sequence, kind: str) -> float:
        return float(seq.coding["period_px"]) if kind == "fine" else float(seq.projector_size[0])

    def render_frame(self, seq: Sequence, index: int) -> np.ndarray:
        w, h = seq.projector_size
        f = seq.frames[index]
        x = np.arange(w) + 0.5
        arg = 2 * math.pi * x / self._period(seq, f["kind"]) - 2 * math.pi * f["step"] / seq.coding["steps"]
        row = np.clip(np.round(127.5 + 127.5 * np.cos(arg)), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(np.broadcast_to(row, (h, w)))

    def plan(self, seq: Sequence) -> TwoFrequencyPlan:
        n = int(seq.coding["steps"])
        idx = {k: np.zeros(n, np.int64) for k in self.frame_kinds}
        for i, f in enumerate(seq.frames):
            idx[f["kind"]][f["step"]] = i
        return TwoFrequencyPlan(len(seq), float(seq.coding["period_px"]), 0.0, float(seq.projector_size[0]),
                                idx["fine"], idx["coarse"], n)

    @staticmethod
    def _phase(frames: np.ndarray, idx: np.ndarray, n: int) -> tuple[np.ndarray, ...]:
        d = 2 * math.pi * np.arange(n) / n
        stack = frames[idx].astype(np.float64)
        c = np.tensordot(np.cos(d), stack, 1) * (2 / n)
        s = np.tensordot(np.sin(d), stack, 1) * (2 / n)
        return np.mod(np.arctan2(s, c), 2 * math.pi), np.hypot(c, s), stack.mean(0), stack.max(0)

    def decode(self, frames: np.ndarray, plan: Any, *, bit_depth: int = 10, min_contrast_dn: float = 8.0,
               min_modulation_dn: float = 4.0, min_modulation_ratio: float = 0.05,
               reject_saturated: bool = True) -> DecodeResult:
        full = float((1 << bit_depth) - 1)
        phi, B, A, vmax = self._phase(frames, plan.fine_idx, plan.steps)
        phic, _, _, vmaxc = self._phase(frames, plan.coarse_idx, plan.steps)
        # the coarse phase in fine radians picks the order of the fine phase
        k = np.round((phic * plan.coarse_period_px / plan.period_px - phi) / (2 * math.pi))
        Phi = phi + 2 * math.pi * k
        flags = np.zeros(frames.shape[1:], np.uint8)
        flags[min_contrast_dn > 2 * B] |= FLAG_SHADOW
        flags[(min_modulation_dn > B) | (min_modulation_ratio * A > B)] |= FLAG_LOW_MODULATION
        if reject_saturated:
            flags[np.maximum(vmax, vmaxc) >= full] |= FLAG_SATURATED
        phase = np.where(flags == 0, Phi, np.nan).astype(np.float32)
        return DecodeResult(phase, B.astype(np.float32), ((A + B) / full).astype(np.float32), flags)


def toy_sequence(width: int, height: int, period_px: float = 16.0, steps: int = 8) -> Sequence:
    frames = [{"image": "", "kind": kind, "step": n} for kind in ("fine", "coarse") for n in range(steps)]
    for i, f in enumerate(frames):
        f["image"] = f"{i:03d}.png"
    return Sequence.from_dict({
        "format": "sl-sequence", "version": 1, "projector": {"width": width, "height": height},
        "coding": {"type": TOY_TYPE, "period_px": period_px, "steps": steps}, "frames": frames})


@pytest.fixture
def toy_codec():
    register_codec(TwoFrequencyCodec)
    yield TwoFrequencyCodec
    CODECS.pop(TOY_TYPE, None)
    codecs._INSTANCES.pop(TwoFrequencyCodec, None)


# -- registry ---------------------------------------------------------------------------------

def test_default_codec_is_phase_gray() -> None:
    assert isinstance(codec_for("phase-shift+gray"), PhaseGrayCodec)
    assert codec_for("phase-shift+gray") is codec_for("phase-shift+gray")
    assert isinstance(PatternSet().sequence().codec, PhaseGrayCodec)
    assert "phase-shift+gray" in codec_types()


def test_unknown_coding_type_names_the_known_ones() -> None:
    with pytest.raises(CaptureFormatError, match=r"'no-such'.*known: .*phase-shift\+gray"):
        codec_for("no-such")
    doc = PatternSet().sequence().to_dict()
    doc["coding"]["type"] = "no-such"
    with pytest.raises(CaptureFormatError, match=r"^sequence: coding.type 'no-such' is not supported"):
        Sequence.from_dict(doc)
    doc["coding"]["type"] = ["unhashable"]
    with pytest.raises(CaptureFormatError, match=r"coding\.type"):
        Sequence.from_dict(doc)


def test_register_codec_refuses_non_codecs() -> None:
    with pytest.raises(ParameterError):
        register_codec(dict)  # type: ignore[type-var]

    class Nameless(TwoFrequencyCodec):
        type = ""

    with pytest.raises(ParameterError, match="coding type"):
        register_codec(Nameless)


def test_entry_point_codecs_load_lazily(monkeypatch) -> None:
    group = codecs.ENTRY_POINT_GROUP
    ep = EntryPoint(name="ep-two-frequency", value=f"{__name__}:TwoFrequencyCodec", group=group)
    bad = EntryPoint(name="ep-broken", value="no_such_module_xyz:Codec", group=group)
    monkeypatch.setattr(codecs, "entry_points",
                        lambda group: [ep, bad] if group == codecs.ENTRY_POINT_GROUP else [])
    assert {"ep-two-frequency", "ep-broken"} <= set(codec_types())
    assert isinstance(codec_for("ep-two-frequency"), TwoFrequencyCodec)
    with pytest.raises(CaptureFormatError, match="cannot be imported"):
        codec_for("ep-broken")
    codecs._INSTANCES.pop(TwoFrequencyCodec, None)


# -- the default codec is unchanged -------------------------------------------------------------

@pytest.mark.parametrize("kw,doc_sha,img_sha", [
    ({}, "fbc60fc8b7ea0f273d0c0c7364899a271b356c625a38efbc0d54920072460a98",
     "cf5378206b9ed470096c22df4d03660499186db3bd67b22a8339a4ac554214c7"),
    ({"inverse": True, "fringe": "sine", "steps": 5, "period_px": 32.0, "phase_origin_px": 3.25},
     "29f9313135f49aee5e7ce79b3b89066fb1d2608f6d0668a796a9646161d53216",
     "dd18f8acb06bdb73b9d7c31ca7deac1c766e4cd38ddb55205d82858ac380f3ff"),
])
def test_default_sequence_and_images_are_byte_identical(kw, doc_sha, img_sha) -> None:
    """Hashes taken before the codec split (sequence.json text, every rendered frame)."""
    seq = PatternSet(**kw).sequence()
    assert hashlib.sha256((json.dumps(seq.doc, indent=2) + "\n").encode()).hexdigest() == doc_sha
    h = hashlib.sha256()
    for i in range(len(seq)):
        h.update(render_frame(seq, i).tobytes())
    assert h.hexdigest() == img_sha


def test_decode_plan_from_sequence_is_the_codec_plan() -> None:
    seq = PatternSet(phase_origin_px=2.5).sequence()
    a, b = DecodePlan.from_sequence(seq), seq.codec.plan(seq)
    assert a.n_frames == b.n_frames == len(seq) and a.phase_origin_px == 2.5
    assert np.array_equal(a.phase_idx, b.phase_idx) and np.array_equal(a.gray_idx, b.gray_idx)


# -- a second codec is one class ----------------------------------------------------------------

def test_toy_codec_validates_its_own_schema(toy_codec) -> None:
    doc = toy_sequence(640, 8).to_dict()
    assert isinstance(Sequence.from_dict(doc).codec, TwoFrequencyCodec)
    doc["frames"][3]["kind"] = "phase"
    msg = r"frames\[3\]\.kind 'phase' is unknown \(known: fine, coarse"
    with pytest.raises(CaptureFormatError, match=msg):
        Sequence.from_dict(doc)
    doc = toy_sequence(640, 8).to_dict()
    del doc["frames"][-1]
    with pytest.raises(CaptureFormatError, match="coarse frames"):
        Sequence.from_dict(doc)


def test_toy_codec_end_to_end_on_the_simulator(toy_codec, tmp_path) -> None:
    rig = scaled_rig(default_rig(), 0.5)
    w, h = rig.projector.width, rig.projector.height
    written = write_pattern_set(tmp_path / "patterns", toy_sequence(w, h))
    seq = Sequence.load(tmp_path / "patterns" / "sequence.json")
    assert seq.doc == written.doc and seq.coding["type"] == TOY_TYPE
    import cv2

    png = cv2.imread(str(tmp_path / "patterns" / seq.frames[5]["image"]), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(png, render_frame(seq, 5))
    res = simulate_capture("sphere", 400, seed=2, rig=rig, pattern_set=seq, radius_mm=30.0)
    folder = write_capture(tmp_path / "cap", res.capture)
    cap = read_capture(folder)  # sequence.json validated by the toy codec
    assert cap.sequence.coding["type"] == TOY_TYPE
    rec = reconstruct_capture(cap)
    assert isinstance(Reconstructor(cap.calibration, cap.sequence).codec, TwoFrequencyCodec)
    acc = evaluate(rec, res.ground_truth)
    # the default codec on this scene: 96 % complete, median 0.016 mm, 3.2 % outliers
    assert acc.completeness_pct > 88.0, acc.to_dict()
    assert acc.median_mm < 0.05 and acc.outliers_pct < 2.0, acc.to_dict()
