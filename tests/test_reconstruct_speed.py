"""Per-rig set-up caching, the batch CLI and flying pixels at depth discontinuities."""

from __future__ import annotations

import numpy as np
import pytest

from scanner.capture import Capture
from scanner.codecs import clear_plan_cache
from scanner.codecs.phase_gray import PhaseGrayCodec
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
    plan_orig = PhaseGrayCodec.plan

    def rect(cls, calib, **kw):
        calls["rect"] += 1
        return rect_orig(cls, calib, **kw)

    def plan(self, seq):
        calls["plan"] += 1
        return plan_orig(self, seq)

    monkeypatch.setattr(Rectification, "from_calibration", classmethod(rect))
    monkeypatch.setattr(PhaseGrayCodec, "plan", plan)
    clear_plan_cache()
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
    assert calls["plan"] == 1, calls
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


def test_cli_batch_reconstructs_many_captures_in_one_process(rig, scene, tmp_path) -> None:
    import json
    import subprocess
    import sys
    from pathlib import Path

    from scanner.capture import write_capture
    from scanner.pointcloud import read_ply

    root = Path(__file__).resolve().parents[1]
    seq, sr = scene
    caps = []
    for name in ("a", "b", "c"):
        write_capture(tmp_path / name, Capture(seq, sr.left, sr.right, rig, 10))
        caps.append(str(tmp_path / name))

    def scanner(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "scanner.cli", *args], cwd=root, capture_output=True,
                              text=True, env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"}, timeout=600)

    out = tmp_path / "clouds"
    p = scanner("reconstruct", *caps, "--out-dir", str(out), "--json")
    assert p.returncode == 0, p.stderr
    docs = [json.loads(line) for line in p.stdout.splitlines()]
    assert [Path(d["capture"]).name for d in docs] == ["a", "b", "c"]
    assert sorted(x.name for x in out.iterdir()) == ["a.ply", "b.ply", "c.ply"]
    assert len(read_ply(out / "b.ply")) == docs[1]["points"] > 10000
    # progress on stderr, one line per capture (not a terminal)
    assert [ln.split("] ")[1].split(" ")[0] for ln in p.stderr.splitlines() if ln.startswith("[")] == \
        ["1/3", "2/3", "3/3"]
    # two captures named alike would overwrite each other: refused before anything is read
    (tmp_path / "x").mkdir()
    write_capture(tmp_path / "x" / "a", Capture(seq, sr.left, sr.right, rig, 10))
    p = scanner("reconstruct", caps[0], str(tmp_path / "x" / "a"), "--out-dir", str(tmp_path / "o2"))
    assert p.returncode != 0 and "a.ply" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "o2").exists()
    p = scanner("reconstruct", *caps[:2], "--out", str(tmp_path / "one.ply"))
    assert p.returncode != 0 and "--out-dir" in p.stderr
