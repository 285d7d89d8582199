"""Scenes: factory errors, exact analytic geometry, head variation and placement."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hil_sim.scenes import (
    Rect,
    Scene,
    TexturedRect,
    head_params,
    head_radius,
    make_scene,
    register_scene,
    rotation_xyz,
)
from scanner.errors import ParameterError


def _sphere_dirs(n: int = 20000, seed: int = 0) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_unknown_scene_and_absurd_params_raise():
    with pytest.raises(ParameterError, match="unknown scene 'teapot'"):
        make_scene("teapot", 350)
    with pytest.raises(ParameterError, match="distance_mm"):
        make_scene("plane", 50)
    with pytest.raises(ParameterError, match="distance_mm"):
        make_scene("sphere", 5000)
    with pytest.raises(ParameterError, match="radius_mm"):
        make_scene("sphere", 350, radius_mm=-3)
    with pytest.raises(ParameterError, match="bad parameter"):
        make_scene("plane", 350, wobble=3)
    with pytest.raises(ParameterError, match="unknown head parameter"):
        head_params(1, nose_lenght=3)
    with pytest.raises(ParameterError, match="adult head"):
        head_params(1, half_width=400)
    with pytest.raises(ParameterError, match="seed"):
        make_scene("plane", 350, seed=-1)
    with pytest.raises(ParameterError, match="material"):
        make_scene("plane", 350, material="chrome")


def test_head_seeds_vary_and_repeat():
    d = _sphere_dirs()
    r1, a1 = head_radius(head_params(1), d)
    r1b, _ = head_radius(head_params(1), d)
    r2, a2 = head_radius(head_params(2), d)
    assert np.array_equal(r1, r1b)
    diff = np.abs(r1 - r2)
    assert diff.max() > 5.0 and np.median(diff) > 1.0  # visibly different heads
    for r, a in ((r1, a1), (r2, a2)):
        assert r.min() > 60 and r.max() < 160
        skin = a[d[:, 2] < -0.8]  # the face
        assert 0.42 < np.median(skin) < 0.58
        assert a.min() < np.median(skin) - 0.08  # darker brows / lips exist


@pytest.fixture(scope="module")
def head() -> Scene:
    return make_scene("head", 350, 1, resolution=256)


def test_head_placement_size_and_features(head: Scene):
    g = head.geometry
    assert 140 < g["width_mm"] < 230 and 200 < g["height_mm"] < 290 and 170 < g["depth_mm"] < 260
    tip = np.array(g["front_point_mm"])
    assert abs(tip[2] - 350) < 1e-9
    assert abs(tip[0]) < 25 and -20 < tip[1] < 60  # the nose tip, near the axis
    c = np.array(g["center_mm"])
    assert abs(c[0]) < 1e-9 and abs(c[1]) < 1e-9
    # rays along the axis hit the face; the material is skin with skin-like albedo
    o = np.zeros(3)
    d = np.array([[0.0, 0.0, 1.0], [0.05, -0.1, 1.0], [0.9, 0.0, 0.1]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hits = head.cast(o, d)
    assert np.isfinite(hits.t[:2]).all() and not np.isfinite(hits.t[2])
    assert hits.skin[:2].all() and (hits.albedo[:2] > 0.3).all() and (hits.albedo[:2] < 0.6).all()
    assert (np.einsum("ij,ij->i", hits.normal[:2], d[:2]) < 0).all()  # normals face the camera
    json.dumps(head.to_dict())


def test_sphere_and_ball_bar_are_exact():
    s = make_scene("sphere", 400, radius_mm=25.0)
    c = np.array(s.geometry["center_mm"])
    assert np.allclose(c, [0, 0, 425])
    rng = np.random.default_rng(3)
    targets = c + 25.0 * _sphere_dirs(500, 4) * np.array([1, 1, -1]) * np.sign(rng.normal(size=(500, 1)))
    o = np.array([10.0, -5.0, 0.0])
    d = targets - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hits = s.cast(o, d)
    p = o + hits.t[:, None] * d
    ok = hits.hit
    assert ok.sum() > 200
    assert np.abs(np.linalg.norm(p[ok] - c, axis=1) - 25.0).max() < 1e-9
    bb = make_scene("ball_bar", 450, spacing_mm=150.0, tilt_z_deg=30, tilt_y_deg=10)
    c1, c2 = (np.array(v) for v in bb.geometry["centers_mm"])
    assert abs(np.linalg.norm(c2 - c1) - 150.0) < 1e-9 and abs(bb.geometry["spacing_mm"] - 150) < 1e-9
    assert abs(min(c1[2], c2[2]) - bb.geometry["radius_mm"] - 450) < 1e-9
    json.dumps(bb.to_dict())


def test_plane_and_step_geometry():
    p = make_scene("plane", 500, tilt_x_deg=20, tilt_y_deg=-30)
    n = np.array(p.geometry["normal"])
    assert np.allclose(n, rotation_xyz(20, -30, 0)[:, 2])
    d = _sphere_dirs(3000, 5)
    d = d[d[:, 2] > 0.8]
    hits = p.cast(np.zeros(3), d)
    ok = hits.hit
    pts = hits.t[ok, None] * d[ok]
    assert ok.mean() > 0.5
    assert np.abs(pts @ n - p.geometry["offset_mm"]).max() < 1e-9
    st = make_scene("step", 400, height_mm=15)
    d = np.array([[-0.1, 0, 1.0], [0.1, 0, 1.0]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    h = st.cast(np.zeros(3), d)
    z = h.t * d[:, 2]
    assert np.allclose(z, [415, 400]) and st.geometry["height_mm"] == 15
    occ = st.occluded(np.zeros((2, 3)), d, np.array([414.0 / d[0, 2], 1e9]))
    assert occ.tolist() == [False, True]


def test_textured_rect_extension_point():
    tex = np.zeros((40, 60), np.float32)
    tex[:, 30:] = 1.0  # right half white
    rect = TexturedRect(np.array([0, 0, 300.0]), np.eye(3), (60.0, 40.0), tex, texel_mm=1.0, albedo=0.3)
    register_scene("test_board", lambda distance_mm, seed, **kw: Scene("test_board", [rect], kw,
                                                                        rect.geometry()))
    sc = make_scene("test_board", 300)
    d = np.array([[-10.0, 0, 300], [10.0, 0, 300], [50.0, 0, 300]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    h = sc.cast(np.zeros(3), d, pixel_angle=1 / 1100)
    assert h.albedo[0] < 0.05 and h.albedo[1] > 0.95 and not h.hit[2]
    assert isinstance(rect, Rect)


def test_charuco_board_renders_with_subpixel_corner_truth():
    """The extension point end to end: a ChArUco texture on a tilted TexturedRect, rendered
    under flood light at full resolution, is detected by OpenCV at its true corners."""
    import cv2

    from hil_sim.render import Renderer

    aruco = cv2.aruco
    board = aruco.CharucoBoard((11, 8), 0.020, 0.015, aruco.getPredefinedDictionary(aruco.DICT_5X5_100))
    texel = 0.25
    img = board.generateImage((int(220 / texel), int(160 / texel)), marginSize=0)
    tex = 0.05 + 0.8 * img.astype(np.float32) / 255
    R = rotation_xyz(15, -20, 5)
    size = (tex.shape[1] * texel, tex.shape[0] * texel)
    rect = TexturedRect(np.array([0, 0, 400.0]), R, size, tex, texel)
    r = Renderer(Scene("charuco", [rect], {}, rect.geometry()), seed=1)
    left, _ = r.render_projector_image(np.full((800, 1280), 255, np.uint8), 0)
    corners, ids, _, _ = aruco.CharucoDetector(board).detectBoard((left >> 2).astype(np.uint8))
    assert corners is not None and len(corners) >= 60
    obj = board.getChessboardCorners()[ids.ravel()] * 1000.0  # mm from the board's top-left
    uv = obj[:, :2] - np.array(size) / 2
    X = rect.center + uv[:, :1] * R[:, 0] + uv[:, 1:2] * R[:, 1]
    truth, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), r.rig.K1, r.rig.D1)
    err = corners.reshape(-1, 2) - truth.reshape(-1, 2)
    assert np.sqrt((err**2).sum(1).mean()) < 0.15 and np.abs(err.mean(0)).max() < 0.05
