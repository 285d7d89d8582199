"""Pattern sets: the sequence describes every frame and the frames encode what it says."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scanner.errors import CaptureFormatError, ParameterError
from scanner.patterns import PatternSet, Sequence, render_frame, write_pattern_set


def _gray_to_binary(g: np.ndarray) -> np.ndarray:
    b = g.copy()
    s = g >> 1
    while s.any():
        b ^= s
        s >>= 1
    return b


@pytest.mark.parametrize("period,steps,width", [(16.0, 8, 1280), (20.0, 12, 1280), (37.5, 3, 912)])
def test_codes_decode_to_projector_columns(period: float, steps: int, width: int) -> None:
    seq = PatternSet(width=width, height=4, period_px=period, steps=steps).sequence()
    K = seq.coding["gray_bits"]
    imgs = np.stack([render_frame(seq, i)[0] for i in range(len(seq))]).astype(np.int64) // 255
    bits = [imgs[i] for i in seq.indices("gray", inverted=False)]
    assert len(bits) == K + 1
    g = np.zeros(width, np.int64)
    for b in bits[:K]:
        g = g * 2 + b
    x = np.arange(width) + 0.5
    np.testing.assert_array_equal(_gray_to_binary(g), np.floor(x / period))
    v2 = _gray_to_binary(g * 2 + bits[K])
    np.testing.assert_array_equal((v2 + 1) // 2, np.floor(x / period + 0.5))


def test_sine_fringes_give_exact_phase() -> None:
    seq = PatternSet(width=640, height=2, period_px=32, steps=5, fringe="sine").sequence()
    idx = seq.indices("phase")
    shifts = np.array([seq.frames[i]["shift_rad"] for i in idx])
    I = np.stack([render_frame(seq, i)[0] for i in idx]).astype(float)
    phi = np.arctan2((I * np.sin(shifts)[:, None]).sum(0), (I * np.cos(shifts)[:, None]).sum(0))
    x = np.arange(640) + 0.5
    err = np.angle(np.exp(1j * (phi - 2 * np.pi * x / 32)))
    assert np.abs(err).max() < 0.02


def test_frame_count_and_files(tmp_path) -> None:
    ps = PatternSet(inverse=True)
    assert ps.frame_count == 2 + 2 * 8 + 8
    seq = write_pattern_set(tmp_path, ps)
    doc = json.loads((tmp_path / "sequence.json").read_text())
    assert doc["format"] == "sl-sequence" and len(doc["frames"]) == len(seq)
    assert all((tmp_path / f["image"]).is_file() for f in doc["frames"])
    assert PatternSet().frame_count <= 20


@pytest.mark.parametrize("kw", [{"steps": 2}, {"period_px": 1.0}, {"width": 0}, {"fringe": "saw"}])
def test_absurd_parameters_are_refused(kw) -> None:
    with pytest.raises(ParameterError):
        PatternSet(**kw)


def test_bad_sequences_name_the_key() -> None:
    doc = PatternSet().sequence().to_dict()
    doc["frames"][3]["kind"] = "checkerboard"
    with pytest.raises(CaptureFormatError, match=r"frames\[3\]\.kind"):
        Sequence.from_dict(doc)
    doc = PatternSet().sequence().to_dict()
    del doc["frames"][-1]
    with pytest.raises(CaptureFormatError, match="phase frames"):
        Sequence.from_dict(doc)
