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


def test_edge_rejection_drops_a_flying_pixel_between_two_surfaces() -> None:
    from scanner.stereo import reject_edge_pixels

    H, W = 20, 40
    z = np.full((H, W), 500.0, np.float32)
    z[:, :20] = 400.0 + 0.1 * np.arange(20, dtype=np.float32)  # a foreground plane, slightly tilted
    z[:, 20] = 450.0  # the mixed pixels of the silhouette: halfway between the two surfaces
    z[:, 30] = 500.0  # far plane continues
    pts = np.zeros((H, W, 3), np.float32)
    pts[..., 2] = z
    keep = np.ones((H, W), bool)
    keep[:, 33:] = False  # a shadow: the far plane ends at a hole
    out = reject_edge_pixels(pts, keep, 0.4)
    assert not out[2:-2, 20].any()  # the flying column goes
    assert out[2:-2, 2:20].all()  # the foreground up to its silhouette stays (it continues itself)
    assert out[2:-2, 21:33].all()  # the far plane up to the shadow edge stays
    assert not out[:, 33:].any()
    np.testing.assert_array_equal(reject_edge_pixels(pts, keep, 0.0), keep)


def _sphere_before_plane():
    from hil_sim.scenes import MATTE_ALBEDO, Rect, Scene, Sphere

    s = Sphere(np.array([0.0, 0.0, 390.0]), 40.0, MATTE_ALBEDO)
    r = Rect(np.array([0.0, 0.0, 500.0]), np.eye(3), (2000.0, 2000.0), MATTE_ALBEDO)
    return Scene("sphere_before_plane", [s, r], {"distance_mm": 350.0}, {"type": "sphere_before_plane"})


@pytest.mark.slow
def test_no_flying_pixels_on_a_sphere_before_a_plane() -> None:
    """Mixed pixels along the sphere's silhouette and its shadow's edge on the plane 110 mm
    behind: at most 0.05 % of the points more than 1 mm off (0.09 % without the edge rule)."""
    from hil_sim.evaluate import evaluate
    from hil_sim.render import simulate_capture
    from scanner.reconstruct import ReconstructParams

    res = simulate_capture(_sphere_before_plane(), distance_mm=350.0, seed=1)
    on = evaluate(reconstruct_capture(res.capture), res.ground_truth)
    no_rule = ReconstructParams(edge_tolerance_mm=0.0)
    off = evaluate(reconstruct_capture(res.capture, no_rule), res.ground_truth)
    assert on.outliers_pct <= 0.05, on.to_dict()
    assert off.outliers_pct > 0.07, off.to_dict()  # the scene does make flying pixels
    assert on.completeness_pct >= off.completeness_pct - 0.1, (on.to_dict(), off.to_dict())
    assert on.rms_mm <= off.rms_mm, (on.to_dict(), off.to_dict())
