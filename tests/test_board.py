"""The ChArUco board scene: determinism, poses, corner accuracy of the rendered board."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.charuco import BoardSpec, detect
from hil_sim.board import BoardFrameSource, BoardScene, random_poses
from hil_sim.rig import default_rig


@pytest.fixture(scope="module")
def scene() -> BoardScene:
    return BoardScene(default_rig(), supersample=3)


def test_poses_are_seeded_and_inside_the_working_volume(scene):
    a = random_poses(scene, 12, seed=5)
    b = random_poses(scene, 12, seed=5)
    c = random_poses(scene, 12, seed=6)
    assert all(np.allclose(p.R, q.R) and np.allclose(p.t, q.t) for p, q in zip(a, b))
    assert not all(np.allclose(p.t, q.t) for p, q in zip(a, c))
    centre = np.array([*np.array(scene.board.size_mm) / 2, 0.0])
    for p in a:
        assert np.allclose(p.R @ p.R.T, np.eye(3), atol=1e-9)
        assert 15.0 - 1e-6 <= p.tilt_deg <= 50.0 + 31.0  # tilt plus hand roll never exceeds this
        z = (p.R @ centre + p.t)[2]
        assert 200 < z < 700
        for cam in (0, 1):
            ids, _ = scene.true_corners(p, cam, margin_px=8)
            assert ids.size >= 20
    tilts = [p.tilt_deg for p in a]
    assert max(tilts) > 30


def test_fronto_parallel_poses_have_no_tilt(scene):
    for p in random_poses(scene, 6, seed=1, fronto_parallel=True):
        assert p.tilt_deg < 1e-6


def test_render_is_deterministic_and_detected_corners_match_truth(scene):
    pose = random_poses(scene, 3, seed=11)[1]
    l1, r1 = scene.render(pose, 3)
    l2, r2 = scene.render(pose, 3)
    assert l1.dtype == np.uint16 and l1.shape == (800, 1280)
    assert np.array_equal(l1, l2) and np.array_equal(r1, r2)
    assert l1.max() <= 1023
    errs = []
    for cam, img in ((0, l1), (1, r1)):
        det = detect(img, scene.board)
        ids, uv = scene.true_corners(pose, cam)
        assert det.count >= 0.5 * ids.size
        truth = dict(zip(ids.tolist(), uv))
        errs.append(np.array([c - truth[int(i)] for i, c in zip(det.ids, det.corners)]))
    e = np.linalg.norm(np.concatenate(errs), axis=1)
    assert np.sqrt(np.mean(e**2)) < 0.12  # sub-pixel corners: supersampled, unaliased render
    assert abs(np.concatenate(errs).mean(axis=0)).max() < 0.03  # and unbiased


def test_frame_source_advances_pose_and_follows_projector_level():
    src = BoardFrameSource(default_rig(), seed=2, supersample=2)
    on = src.render(np.full((800, 1280), 255, np.uint8), 0)
    off = src.render(np.zeros((800, 1280), np.uint8), 1)
    assert len(src.poses) == 2 and not np.allclose(src.poses[0].t, src.poses[1].t)
    assert on[0].mean() > off[0].mean() + 20


def test_legacy_board_needs_the_legacy_flag():
    """A board printed with the pre-4.6 layout (even row count) is only found with legacy=True."""
    legacy = BoardSpec(12, 8, 24.0, 15.0, legacy=True)
    modern = BoardSpec(12, 8, 24.0, 15.0, legacy=False)
    sc = BoardScene(default_rig(), legacy, supersample=2)
    pose = random_poses(sc, 1, seed=3, tilt_deg=(15.0, 20.0))[0]
    left, _ = sc.render(pose, 0)
    ok = detect(left, legacy)
    wrong = detect(left, modern)
    ids, uv = sc.true_corners(pose, 0)
    truth = dict(zip(ids.tolist(), uv))
    assert ok.count >= 20
    assert max(np.linalg.norm(c - truth[int(i)]) for i, c in zip(ok.ids, ok.corners)) < 0.5
    assert wrong.count < 0.3 * ok.count
