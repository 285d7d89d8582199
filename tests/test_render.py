"""Renderer and sensor model: determinism, ground-truth consistency, radiometry, EMVA noise."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from hil_sim.render import (
    OpticsParams,
    Renderer,
    _ndtr,
    load_ground_truth,
    simulate_capture,
    write_sim_capture,
)
from hil_sim.rig import default_rig, rig_from_params, scaled_rig
from hil_sim.scenes import make_scene
from hil_sim.sensor import SensorModel
from scanner.calib import StereoCalibration, load_calibration
from scanner.capture import read_capture
from scanner.errors import CaptureFormatError, ParameterError
from scanner.patterns import PatternSet, default_pattern_set, render_frame


def small_rig(scale: float = 0.25) -> StereoCalibration:
    """The default rig with cameras of scale x the resolution (same field of view): fast tests."""
    return scaled_rig(default_rig(), scale)


RIG = small_rig()
SEQ = default_pattern_set().sequence()


@pytest.fixture(scope="module")
def head_renderer() -> Renderer:
    return Renderer(make_scene("head", 350, 1, resolution=512), rig=RIG, seed=1)


@pytest.fixture(scope="module")
def plane_renderer() -> Renderer:
    return Renderer(make_scene("plane", 400, tilt_y_deg=20, tilt_x_deg=-10), rig=RIG, seed=3)


def _pixel_grid(w: int, h: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.column_stack([u.ravel(), v.ravel()])


def test_ground_truth_reprojects_to_pixel_centres(head_renderer: Renderer):
    gt = head_renderer.ground_truth
    w, h = RIG.image_size
    grid = _pixel_grid(w, h)
    for cam, R, T, K, D in (("left", np.eye(3), np.zeros(3), RIG.K1, RIG.D1),
                            ("right", RIG.R, RIG.T, RIG.K2, RIG.D2)):
        t = getattr(gt, cam)
        pts = t.points.reshape(-1, 3).astype(np.float64)
        ok = t.hit.ravel()
        assert ok.sum() > 0.1 * len(ok)
        assert np.isnan(pts[~ok]).all() and np.isfinite(pts[ok]).all()
        rvec, _ = cv2.Rodrigues(R)
        uv, _ = cv2.projectPoints(pts[ok].reshape(-1, 1, 3), rvec, T, K, D)  # OpenCV itself
        assert np.abs(uv.reshape(-1, 2) - grid[ok]).max() < 0.01
        z = (pts[ok] @ R.T + T)[:, 2]
        assert np.allclose(t.depth.ravel()[ok], z, atol=1e-3)
        assert (t.valid <= t.lit).all() and (t.lit <= t.hit).all()


def test_valid_points_are_seen_by_the_right_camera(plane_renderer: Renderer):
    gt = plane_renderer.ground_truth
    w, h = RIG.image_size
    pts = gt.left.points[gt.left.valid].astype(np.float64)
    assert len(pts) > 0.3 * w * h
    rvec, _ = cv2.Rodrigues(RIG.R)
    uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, RIG.T, RIG.K2, RIG.D2)
    uv = uv.reshape(-1, 2)
    assert (uv[:, 0] >= -0.5).all() and (uv[:, 0] <= w - 0.5).all()
    iu, iv = np.rint(uv[:, 0]).astype(int).clip(0, w - 1), np.rint(uv[:, 1]).astype(int).clip(0, h - 1)
    # the right camera's own ground truth at that pixel is the same surface (within a pixel footprint)
    other = gt.right.points[iv, iu].astype(np.float64)
    assert np.nanmax(np.linalg.norm(other - pts, axis=1)) < 2.5
    # and a plane's points lie on the plane
    n = np.array(plane_renderer.scene.geometry["normal"])
    assert np.abs(pts @ n - plane_renderer.scene.geometry["offset_mm"]).max() < 1e-3


def test_shadow_and_occlusion_at_a_step():
    """The near plane of a step shadows a band of the far plane from the projector and hides a
    band from the right camera; both bands match the analytic geometry."""
    d, h = 400.0, 20.0
    sc = make_scene("step", d, height_mm=h)
    r = Renderer(sc, rig=RIG, seed=1)
    gt = r.ground_truth
    pts = gt.left.points.astype(np.float64)
    far = (gt.left.hit & (np.abs(pts[..., 2] - (d + h)) < 1e-6) & (np.abs(pts[..., 1]) < 60)
           & (pts[..., 0] > -20))  # near the edge, well inside the projector's field
    x = pts[..., 0]
    shadow = far & ~gt.left.lit
    hidden = far & gt.left.lit & ~gt.left.valid
    assert shadow.sum() > 50 and hidden.sum() > 50
    cP = -RIG.projector.R.T @ RIG.projector.T
    cR = -RIG.R.T @ RIG.T
    for band, c in ((shadow, cP), (hidden, cR)):
        # a far-plane point at x is blocked iff its segment to c crosses z = d at x' > 0
        xs = x[band]
        xp = c[0] + (xs - c[0]) * (d - c[2]) / (d + h - c[2])
        assert (xp > -0.05).all()
    ok = far & gt.left.valid
    xs = x[ok]
    for c in (cP, cR):
        xp = c[0] + (xs - c[0]) * (d - c[2]) / (d + h - c[2])
        assert (xp < 0.05).all()


def test_determinism_and_order_independence(plane_renderer: Renderer):
    r2 = Renderer(make_scene("plane", 400, tilt_y_deg=20, tilt_x_deg=-10), rig=RIG, seed=3)
    img = render_frame(SEQ, len(SEQ) - 1)
    a = plane_renderer.render_projector_image(img, 5)
    b = r2.render_projector_image(img, 5)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    imgs = [render_frame(SEQ, i) for i in range(4)]
    left, right = plane_renderer.render_sequence(imgs)
    lone = plane_renderer.render_projector_image(imgs[2], 2)
    assert np.array_equal(left[2], lone[0]) and np.array_equal(right[2], lone[1])
    other = Renderer(make_scene("plane", 400, tilt_y_deg=20, tilt_x_deg=-10), rig=RIG, seed=4)
    c = other.render_projector_image(img, 5)
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[0], plane_renderer.render_projector_image(img, 6)[0])


def test_pattern_sampling_integrates_the_blurred_pattern(plane_renderer: Renderer):
    """The renderer's projected value equals the exact integral of the box-pixel pattern
    convolved with the point's Gaussian defocus (no aliasing, no half-pixel shift)."""
    from hil_sim._kernels import sample_pattern_1d, sample_pattern_2d

    r = plane_renderer
    c = r._cams[0]
    w, h = RIG.image_size
    img = render_frame(SEQ, len(SEQ) - 1)  # the finest phase frame (16 px period)
    img2 = img.copy()
    img2[0, 0] = 0  # not row-constant: forces the 2-D path
    ones = np.ones(len(c.pix))
    zeros = np.zeros(len(c.pix))
    base = np.zeros(w * h, np.float32)
    sel = np.arange(0, len(c.pix), 37)
    u = c.px[sel] - r._pad
    v = c.py[sel] - r._pad
    s = c.sig_d[sel]
    row = img[0].astype(np.float64) / 255
    k = np.arange(len(row))
    exact = np.array([(row * (_ndtr((k + 0.5 - u[j]) / s[j]) - _ndtr((k - 0.5 - u[j]) / s[j]))).sum()
                      for j in range(len(sel))])
    exact *= _ndtr((v + 0.5) / s) - _ndtr((v - (img.shape[0] - 0.5)) / s)
    for im, one_d in ((img, True), (img2, False)):
        lev, is1d = r._levels(im)
        assert is1d == one_d
        out = np.zeros(w * h, np.float32)
        if one_d:
            sample_pattern_1d(lev, c.px, c.yfd, c.yfs, c.kd, c.fd, c.ks, c.fs, ones, zeros, c.pix, base, out)
        else:
            sample_pattern_2d(lev, c.px, c.py, c.kd, c.fd, c.ks, c.fs, ones, zeros, c.pix, base, out)
        got = out[c.pix][sel]
        assert np.abs(got - exact).max() < 3e-3
        assert math.sqrt(np.mean((got - exact) ** 2)) < 1e-3


def _modulation(r: Renderer, steps: int = 4) -> np.ndarray:
    ps = PatternSet(steps=steps)
    seq = ps.sequence()
    idx = seq.indices("phase")
    ims = np.stack([r.render_photons(render_frame(seq, i))[0] for i in idx]).astype(np.float64)
    d = np.array([seq.frames[i]["shift_rad"] for i in idx])
    s = np.tensordot(np.sin(d), ims, 1)
    c = np.tensordot(np.cos(d), ims, 1)
    return 2 * np.hypot(s, c) / steps / np.maximum(ims.mean(0), 1e-9)


def test_skin_lowers_fringe_contrast_and_defocus_knob_works():
    matte = Renderer(make_scene("plane", 350, albedo=0.5), rig=RIG, seed=1)
    skin = Renderer(make_scene("plane", 350, albedo=0.5, material="skin"), rig=RIG, seed=1)
    blurry = Renderer(make_scene("plane", 350, albedo=0.5), rig=RIG, seed=1, optics={"defocus_scale": 2.0})
    m = matte.ground_truth.left.lit
    cm = np.median(_modulation(matte)[m])
    cs = np.median(_modulation(skin)[m])
    cb = np.median(_modulation(blurry)[m])
    assert 0.3 < cm < 0.9  # quasi-sinusoidal binary fringes: contrast of the fundamental
    assert cs < 0.8 * cm  # subsurface scattering washes out the high-frequency fringes
    assert cb < 0.6 * cm
    with pytest.raises(ParameterError, match="defocus_scale"):
        OpticsParams(defocus_scale=0)
    with pytest.raises(ParameterError, match="unknown optics"):
        Renderer(make_scene("plane", 350), rig=RIG, optics={"focus": 3})


def test_white_exposure_and_falloff(head_renderer: Renderer):
    white = render_frame(SEQ, SEQ.indices("white")[0])
    left, _ = head_renderer.render_projector_image(white, 0)
    gt = head_renderer.ground_truth
    fs = head_renderer.sensor.max_dn
    p99 = np.percentile(left[gt.left.lit], 99) / fs
    assert 0.6 <= p99 <= 0.85, p99
    assert left.max() < fs  # no saturation on a face at 350 mm
    # 1/r^2: a plane at twice the distance is about 4x darker (same incidence)
    near = Renderer(make_scene("plane", 300, albedo=0.5), rig=RIG, seed=1)
    far = Renderer(make_scene("plane", 600, albedo=0.5), rig=RIG, seed=1)
    w, h = RIG.image_size
    cy, cx = h // 2, w // 2
    a = near.render_photons(white)[0][cy - 3:cy + 4, cx - 3:cx + 4].mean()
    b = far.render_photons(white)[0][cy - 3:cy + 4, cx - 3:cx + 4].mean()
    amb = OpticsParams().ambient_fraction
    ratio = (a - amb * a / (1 + amb)) / (b - amb * a / (1 + amb))
    assert 3.3 < ratio < 4.7, ratio


def test_arbitrary_projector_images(plane_renderer: Renderer):
    white = np.full((800, 1280), 255, np.uint8)
    dead = white.copy()
    dead[:, 600:700] = 0  # a dead stripe segment
    a, _ = plane_renderer.render_projector_image(white, 0)
    b, _ = plane_renderer.render_projector_image(dead, 0)
    assert (b.astype(int) - a.astype(int)).min() < -100 and np.percentile(b.astype(int) - a, 50) > -30
    with pytest.raises(ParameterError, match="800x1280"):
        plane_renderer.render_projector_image(np.zeros((10, 10), np.uint8), 0)
    with pytest.raises(ParameterError, match="uint8"):
        plane_renderer.render_projector_image(white.astype(np.float32), 0)
    with pytest.raises(ParameterError, match="frame_index"):
        plane_renderer.render_projector_image(white, -1)


# ----------------------------------------------------------------------------------------------
# sensor model


def test_sensor_statistics_follow_emva():
    s = SensorModel()
    n = 400_000
    for photons in (0.0, 20.0, 300.0, 5000.0, 20000.0):
        for noise in (1.0, 2.0):
            dn = s.expose(np.full(n, photons, np.float32), key=1234 + int(photons), noise=noise).astype(float)
            mu_pred = float(s.mean_dn(photons))
            var_pred = float(s.variance_dn(photons, noise))
            if photons <= 20.0 and noise == 1.0:  # sub-DN noise: rounding biases the mean a little
                assert abs(dn.mean() - mu_pred) < 0.15
                continue
            assert abs(dn.mean() - mu_pred) < 0.05 + 4 * math.sqrt(var_pred / n), (photons, noise)
            assert abs(dn.var() / var_pred - 1) < 0.03, (photons, noise, dn.var(), var_pred)


def test_noise_floor_and_saturation():
    s = SensorModel()
    assert s.full_well_e <= 10_000 and s.read_noise_e >= 4.0 and s.bit_depth == 10
    dark = s.expose(np.zeros(200_000), key=7).astype(float)
    k = s.gain_dn_per_e
    assert dark.std() >= 0.9 * k * math.sqrt(s.read_noise_e**2 + s.dark_current_e)
    sat = s.expose(np.full(1000, 1e7), key=3)
    assert (sat >= s.max_dn - 2).all() and (sat == s.max_dn).mean() > 0.3
    assert s.expose(np.full(10, 1e4), key=5).dtype == np.uint16
    a = s.expose(np.full(1000, 3000.0), key=11)
    assert np.array_equal(a, s.expose(np.full(1000, 3000.0), key=11))
    assert not np.array_equal(a, s.expose(np.full(1000, 3000.0), key=12))
    with pytest.raises(ParameterError):
        s.expose(np.array([-1.0]), key=1)
    with pytest.raises(ParameterError):
        SensorModel(full_well_e=10)
    # the renderer defaults to the floor sensor and never a cleaner one
    r = Renderer(make_scene("plane", 350), rig=RIG)
    assert r.sensor == SensorModel() and r.noise == 1.0


# ----------------------------------------------------------------------------------------------
# captures on disk


def test_simulate_write_and_load(tmp_path):
    ps = PatternSet(steps=3, gray_bits=2)
    res = simulate_capture("sphere", 400, seed=2, rig=RIG, pattern_set=ps, radius_mm=30.0)
    cap = res.capture
    assert cap.left.shape == (ps.frame_count, RIG.image_height, RIG.image_width)
    assert cap.calibration is RIG and cap.left.dtype == np.uint16
    out = write_sim_capture(tmp_path / "cap", res)
    back = read_capture(out)
    assert np.array_equal(back.left, cap.left) and np.array_equal(back.right, cap.right)
    gt = load_ground_truth(out)
    assert np.array_equal(np.isnan(gt.left.points), np.isnan(res.ground_truth.left.points))
    assert np.array_equal(gt.left.valid, res.ground_truth.left.valid)
    assert gt.geometry["radius_mm"] == 30.0
    info = json.loads((out / "ground_truth" / "scene.json").read_text())
    assert info["scene"]["name"] == "sphere" and info["seed"] == 2
    # nothing half-written: a second write to the same folder fails and leaves no temp folders
    with pytest.raises(CaptureFormatError, match="not empty"):
        write_sim_capture(tmp_path / "cap", res)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap"]
    with pytest.raises(CaptureFormatError, match=r"scene\.json"):
        load_ground_truth(tmp_path)


def test_sim_truth_command(tmp_path):
    from scanner.cli import main

    out = tmp_path / "true.yaml"
    assert main(["sim", "truth", "--device", "sim://?baseline=55&serial=SIM00042", "--out", str(out)]) == 0
    cal = load_calibration(out)
    assert abs(cal.baseline_mm - rig_from_params({"baseline": "55"}).baseline_mm) < 1e-9
    assert cal.metadata["device_serial"] == "SIM00042" and cal.projector is not None
    assert main(["sim", "truth", "--device", "usb://?serial=X", "--out", str(out)]) == 2
    with pytest.raises(ParameterError, match="baseline"):
        rig_from_params({"baseline": "5000"})


@pytest.mark.slow
def test_sim_capture_command_head(tmp_path, capsys):
    """End to end: the command renders a full-size head capture with ground truth."""
    from scanner.cli import main

    out = tmp_path / "head"
    rc = main(["sim", "capture", "--scene", "head", "--distance", "350", "--seed", "1", "--out", str(out),
               "--json", "--quiet"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ok"] and summary["frames"] == len(SEQ)
    cap = read_capture(out)
    gt = load_ground_truth(out)
    assert cap.left.shape == (len(SEQ), 800, 1280)
    assert gt.left.valid.mean() > 0.1
    white = cap.left[SEQ.indices("white")[0]]
    black = cap.left[SEQ.indices("black")[0]]
    m = gt.left.valid
    assert np.median(white[m].astype(int) - black[m]) > 250  # a lit face


def test_rendered_fringe_phase_matches_projector_coordinates():
    """Noise-free 8-step binary fringes decode to the true projector coordinate (x = u + 0.5 of
    scanner.patterns) within 0.01 projector px away from the field's border: no half-pixel
    shift, no aliasing, harmonics cancelled (camera PSF off: it legitimately mixes neighbours)."""
    r = Renderer(make_scene("plane", 400, tilt_y_deg=20, tilt_x_deg=-10, material="skin"), rig=RIG,
                 optics={"camera_psf_sigma_px": 0.0})
    idx = SEQ.indices("phase")
    d = np.array([SEQ.frames[i]["shift_rad"] for i in idx])
    ims = np.stack([r.render_photons(render_frame(SEQ, i))[0] for i in idx]).astype(np.float64)
    phi = np.arctan2(np.tensordot(np.sin(d), ims, 1), np.tensordot(np.cos(d), ims, 1)).ravel()
    c = r._cams[0]
    u, v = c.px - r._pad, c.py - r._pad
    period = SEQ.coding["period_px"]
    keep = r.ground_truth.left.lit.ravel()[c.pix] & (u > 12) & (u < 1267) & (v > 12) & (v < 787)
    err = np.angle(np.exp(1j * (phi[c.pix] - 2 * np.pi * (u + 0.5) / period)))[keep] * period / (2 * np.pi)
    assert keep.sum() > 1000
    assert abs(err.mean()) < 0.002 and np.abs(err).max() < 0.01


def test_auto_exposure_tames_bright_artefacts():
    r = Renderer(make_scene("plane", 300), rig=RIG, seed=1)  # albedo 0.8 at 300 mm: saturates
    white = np.full((800, 1280), 255, np.uint8)
    lit = r.ground_truth.left.lit
    before, _ = r.render_projector_image(white, 0)
    assert (before[lit] == r.sensor.max_dn).mean() > 0.2
    scale = r.auto_exposure(0.75)
    assert 0.2 < scale < 0.9 and r.exposure_scale == scale
    after, _ = r.render_projector_image(white, 0)
    p99 = np.percentile(after[lit], 99) / r.sensor.max_dn
    assert abs(p99 - 0.75) < 0.03 and (after[lit] == r.sensor.max_dn).mean() < 0.001
    assert r.ground_truth.info["exposure_scale"] == scale
    with pytest.raises(ParameterError, match="exposure"):
        r.exposure_scale = 0
