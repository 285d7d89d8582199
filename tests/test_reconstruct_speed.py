"""Per-rig set-up caching, the batch CLI and flying pixels at depth discontinuities."""

from __future__ import annotations

import numpy as np
import pytest

from scanner import decode as _decode
from scanner.capture import Capture
from scanner.patterns import PatternSet
from scanner.reconstruct import Reconstructor, reconstruct_capture
from scanner.stereo import Rectification
from scanner.stereo.rectify import rig_key
from tests.synth import render_sphere_scene, small_rig


@pytest.fixture(scope="module")
def rig():
    return small_rig()


@pytest.fixture(scope="module")
def scene(rig):
    seq = PatternSet().sequence()
    return seq, render_sphere_scene(rig, seq, seed=5)


def _counting(monkeypatch):
    calls = {"rect": 0, "plan": 0}
    rect_orig = Rectification.from_calibration.__func__
    plan_orig = _decode.DecodePlan.from_sequence.__func__

    def rect(cls, calib, **kw):
        calls["rect"] += 1
        return rect_orig(cls, calib, **kw)

    def plan(cls, seq):
        calls["plan"] += 1
        return plan_orig(cls, seq)

    monkeypatch.setattr(Rectification, "from_calibration", classmethod(rect))
    monkeypatch.setattr(_decode.DecodePlan, "from_sequence", classmethod(plan))
    return calls


def test_second_reconstruct_capture_does_no_setup_work(rig, scene, monkeypatch) -> None:
    seq, sr = scene
    Rectification.clear_cache()
    calls = _counting(monkeypatch)
    cap = Capture(seq, sr.left, sr.right, rig, 10)
    a = reconstruct_capture(cap)
    assert calls["rect"] == 1
    b = reconstruct_capture(cap)
    # same calibration and sequence (a fresh Capture of the same rig, too): no set-up
    cap2 = Capture(seq, sr.left.copy(), sr.right.copy(), rig, 10)
    c = reconstruct_capture(cap2)
    Reconstructor(rig, seq)
    assert calls["rect"] == 1, calls
    assert calls["plan"] <= 1, calls
    np.testing.assert_array_equal(a.cloud.points, b.cloud.points)
    np.testing.assert_array_equal(a.cloud.points, c.cloud.points)


def test_a_changed_calibration_is_set_up_again(rig, scene, monkeypatch) -> None:
    seq, _sr = scene
    Rectification.clear_cache()
    calls = _counting(monkeypatch)
    Reconstructor(rig, seq)
    K1 = rig.K1.copy()
    K1[0, 2] += 0.25  # a recalibrated unit: the principal point moved a quarter pixel
    moved = type(rig)(rig.image_width, rig.image_height, K1, rig.D1, rig.K2, rig.D2, rig.R, rig.T,
                      rig.projector, dict(rig.metadata))
    assert rig_key(moved) != rig_key(rig)
    r2 = Reconstructor(moved, seq)
    assert calls["rect"] == 2
    assert r2.rect is not Reconstructor(rig, seq).rect
    assert calls["rect"] == 2
