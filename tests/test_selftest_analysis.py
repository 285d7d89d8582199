"""Image analyses of the health checks on synthetic frames with known answers."""

from __future__ import annotations

import cv2
import numpy as np

from scanner.patterns import default_pattern_set, render_frame
from scanner.selftest import analysis as an
from tests.selftest_fakes import scaled_rig


def _frames(seq, w, h, sigma=1.2, view=None, lag=0):
    out = []
    for i in range(len(seq)):
        img = render_frame(seq, i).astype(np.float32) / 255.0
        out.append(cv2.GaussianBlur(img, (0, 0), sigma))
    st = np.stack(out)
    if view is not None:  # the camera sees only part of the projector
        st = st[:, :, view[0]:view[1]]
        st = np.stack([cv2.resize(f, (w, h)) for f in st])
    dn = np.rint(20 + 600 * st).astype(np.uint16)
    if lag:
        dn = np.concatenate([np.full_like(dn[:lag], 20), dn[:-lag]])
    return dn


def test_modulation_contrast_of_a_focused_and_a_blurred_fringe():
    seq = default_pattern_set(320, 200).sequence()
    sharp = an.modulation_maps(_frames(seq, 320, 200, sigma=0.5), seq, 10)
    blur = an.modulation_maps(_frames(seq, 320, 200, sigma=5.0), seq, 10)
    assert 0.55 < sharp.median_contrast() < 0.66  # 4/pi x 1/2 for a square wave, slightly blurred
    assert blur.median_contrast() < 0.1
    assert sharp.lit.all()


def test_sync_lag_and_coarse_gray_frames_in_a_partial_view():
    seq = default_pattern_set(1280, 800).sequence()
    assert an.predictable_frames(seq).sum() < len(seq)  # the coarse Gray bits are left out
    ok = an.sync_from_images(_frames(seq, 320, 200, view=(500, 760)), seq, "left")
    assert ok.lag_frames == 0 and ok.mismatched == [], ok.detail
    late = an.sync_from_images(_frames(seq, 320, 200, view=(500, 760), lag=1), seq, "right")
    assert late.lag_frames == 1 and "late by 1 frame" in late.detail
    hdr = an.sync_from_headers([0, 1, 2, 2, 4], "right", 5)
    assert hdr.mismatched == [3] and "frame 3 carries 2" in hdr.detail


def test_dead_zone_found_and_healthy_field_clean():
    rng = np.random.default_rng(0)
    sig = 600 + rng.normal(0, 3, (200, 320)).astype(np.float32)
    lit = np.ones_like(sig, bool)
    assert an.find_dead_zones(sig, lit).regions == []
    dead = sig.copy()
    dead[60:120, 150:152] *= 0.55  # a thin stripe segment at 55 % of the light
    z = an.find_dead_zones(dead, lit)
    assert len(z.regions) == 1
    r = z.regions[0]
    assert (r["u0"], r["width_px"], r["v0"], r["height_px"]) == (150, 2, 60, 60)
    assert 0.5 < r["min_ratio"] < 0.6


def test_rectified_row_shift_of_a_disc():
    from dataclasses import replace

    r0 = scaled_rig(0.25)
    # parallel cameras with equal intrinsics and no distortion: rectification is the identity
    rig = replace(r0, K2=r0.K1, D1=np.zeros(5), D2=np.zeros(5), R=np.eye(3), T=np.array([-60.0, 0, 0]))
    w, h = rig.image_size
    yy, xx = np.mgrid[0:h, 0:w]
    disc = ((xx - 160) ** 2 + (yy - 100) ** 2 < 30 ** 2).astype(np.float32) * 500
    # a disc on the same rows in both images fits the calibration; shifted down by 2 px in the
    # right image it is a vertical disparity the calibration cannot explain
    same = an.rectified_row_shift(disc, disc, rig)
    shifted = an.rectified_row_shift(disc, np.roll(disc, 2, axis=0), rig)
    assert same["valid"] and shifted["valid"]
    assert abs(same["row_shift_px"]) < 0.05
    assert abs(shifted["row_shift_px"] - 2.0) < 0.1
    flat = an.rectified_row_shift(np.full((h, w), 500.0, np.float32), np.full((h, w), 500.0, np.float32), rig)
    assert not flat["valid"]
