"""Image-corner coverage: the guided capture's corner zones, the simulated person following the
hints, border corners whose markers are cut off, the all-corner refinement, the rig metric."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.capture import CORNERS, CaptureOptions, Coverage, ViewGate, guided_capture
from calibration.charuco import DEFAULT_BOARD, Detection, detect
from calibration.solve import (
    StereoView,
    _ba_residuals,
    _bundle_adjust,
    _intr,
    compare_to_truth,
    rig_model_difference_px,
)
from hil_sim.board import BoardFrameSource, corner_pose, random_poses
from scanner.errors import CalibrationError


def _det(pts: np.ndarray) -> Detection:
    return Detection(np.arange(len(pts), dtype=np.int32), np.asarray(pts, np.float64), 10)


def test_coverage_counts_corner_zones_per_camera_and_names_what_is_missing(rig):
    cov = Coverage(rig.image_size, corner_zone=(0.1, 0.1), corner_need=2)
    assert cov.zone_px == (128.0, 80.0)
    centre = np.array([[600.0, 380.0], [700.0, 420.0], [640.0, 300.0]])
    cov.add(StereoView("a", _det(centre), _det(centre)), None)
    g = cov.guidance()
    assert not cov.corners_complete and len(g.corners) == 8
    assert "image corners" in cov.missing()[0] and "left top-left" in cov.missing()[0]
    # two corners in each zone of the left camera, one in each zone of the right camera
    zones = np.array([[20.0, 20.0], [1260.0, 15.0], [30.0, 780.0], [1250.0, 770.0]])
    two = np.concatenate([zones, zones + 5.0])
    cov.add(StereoView("b", _det(two), _det(zones)), None)
    assert cov.corners[0].tolist() == [2, 2, 2, 2] and cov.corners[1].tolist() == [1, 1, 1, 1]
    assert cov.guidance().corners == [(1, n) for n in CORNERS] and not cov.corners_complete
    # a corner just outside a zone does not count
    cov.add(StereoView("c", _det(np.array([[130.0, 20.0]])), _det(zones)), None)
    assert cov.corners[0, 0] == 2 and cov.corners_complete


def _synthetic_capture(rig, seed: int, *, follow: bool, **opts):
    """guided_capture over the simulated person's poses without rendering: the gate reports the
    corners a detector would find (true projections + 0.05 px noise)."""
    src = BoardFrameSource(rig, seed=seed, supersample=1, batch=16)
    rng = np.random.default_rng(seed)
    gate = ViewGate(DEFAULT_BOARD, rig.image_size, rig, CaptureOptions(**opts))
    poses = []

    def assess(left, right, name):
        pose = poses[int(left[0, 0])]
        dets = []
        for cam in (0, 1):
            ids, uv = src.scene.detectable_corners(pose, cam)
            dets.append(Detection(ids, uv + rng.normal(0, 0.05, uv.shape), 10))
        return StereoView(name, *dets), ""

    gate.assess = assess  # type: ignore[method-assign]

    def grab():
        poses.append(src.next_pose())
        a = np.array([[len(poses) - 1]])
        return a, a

    views, cov, _attempts = guided_capture(
        grab, 12, gate, stream=None, operator=src.follow if follow else None
    )
    return views, cov, src


def test_guided_capture_goes_on_until_every_image_corner_is_covered(rig):
    views, cov, src = _synthetic_capture(rig, 4, follow=True)
    assert cov.corners_complete and (cov.corners >= 4).all()
    assert 12 <= len(views) <= 22
    aimed = [a for a in src.aimed if a is not None]
    assert aimed, "the simulated person never followed a hint"
    # every aimed pose went for a zone that was still missing at the time
    assert {n for _, n in aimed} <= set(CORNERS)
    assert src.wanted == []  # told at the end that nothing is missing any more


def test_capture_that_ignores_the_corner_hints_gives_up_with_incomplete_coverage(rig):
    with pytest.raises(CalibrationError, match="incomplete coverage") as ei:
        _synthetic_capture(rig, 4, follow=False, max_extra_views=6)
    assert ei.value.code == "incomplete_coverage"
    assert "image corner" in str(ei.value)
    # without the requirement the same capture stops at the requested number of views
    views, cov, _ = _synthetic_capture(rig, 4, follow=False, require_corners=False)
    assert len(views) == 12 and not cov.corners_complete


def test_corner_pose_puts_board_corners_into_the_named_image_corner(board_scene):
    rng = np.random.default_rng(2)
    w, h = board_scene.rig.image_size
    for cam in (0, 1):
        for name in CORNERS:
            pose = corner_pose(board_scene, cam, name, rng, zone_px=(128, 80), need=4)
            assert pose is not None, (cam, name)
            _, uv = board_scene.detectable_corners(pose, cam, min_markers=1)
            du = uv[:, 0] if "left" in name else w - 1 - uv[:, 0]
            dv = uv[:, 1] if "top" in name else h - 1 - uv[:, 1]
            assert np.sum((du < 128) & (dv < 80)) >= 4
    with pytest.raises(Exception, match="unknown image corner"):
        corner_pose(board_scene, 0, "middle", rng)


def test_corners_with_markers_cut_by_the_border_are_added_accurately(board_scene):
    rng = np.random.default_rng(5)
    pose = corner_pose(board_scene, 0, "top-left", rng, zone_px=(128, 80), need=2, distance_mm=(400, 450))
    assert pose is not None
    left, _ = board_scene.render(pose, 3)
    plain = detect(left, extend=False)
    ext = detect(left)
    new = np.setdiff1d(ext.ids, plain.ids)
    assert new.size >= 3 and np.isin(plain.ids, ext.ids).all()
    ids, uv = board_scene.true_corners(pose, 0)
    truth = dict(zip(ids.tolist(), uv))
    err = np.array([np.linalg.norm(ext.subset(np.array([i]))[0] - truth[int(i)]) for i in new])
    assert err.max() < 0.4 and np.sqrt(np.mean(err**2)) < 0.15
    # the old corners are unchanged by the extension; every corner carries its local contrast
    assert np.allclose(ext.subset(plain.ids), plain.corners)
    assert ext.contrast is not None and ext.contrast.shape == (ext.count,) and (ext.contrast > 0).all()
    # where the image shows no checker pattern, nothing is added: blank the new corners out
    blank = left.copy()
    for i in new:
        x, y = np.round(ext.subset(np.array([i]))[0]).astype(int)
        patch = blank[max(y - 12, 0) : y + 13, max(x - 12, 0) : x + 13]
        patch[:] = int(np.median(patch))
    again = detect(blank)
    assert not np.isin(new, again.ids).any()


def test_all_corner_bundle_adjustment_recovers_the_rig_from_a_perturbed_start(board_scene, rig):
    obj_all = board_scene.board.object_points()
    obs, poses_x = [], []
    for pose in random_poses(board_scene, 8, seed=9):
        per_cam = []
        for cam in (0, 1):
            ids, uv = board_scene.true_corners(pose, cam, margin_px=3)
            per_cam.append((obj_all[ids], uv))
        obs.append(tuple(per_cam))
        poses_x.append(np.r_[cv2.Rodrigues(pose.R)[0].ravel(), pose.t])
    x_true = np.concatenate(
        [_intr(rig.K1, rig.D1), _intr(rig.K2, rig.D2), cv2.Rodrigues(rig.R)[0].ravel(), rig.T, *poses_x]
    )
    r, _ = _ba_residuals(x_true, obs, False)
    assert np.abs(r).max() < 1e-6
    x0 = x_true.copy()
    x0[[0, 1, 2, 9, 12]] += [3.0, -2.0, 1.5, 2.0, -1.0]  # focal, principal point (px)
    x0[[4, 13]] += [0.004, -0.003]  # k1 of both cameras
    x0[21:24] += [0.2, -0.1, 0.3]  # T (mm)
    x, rms = _bundle_adjust(x0, obs)
    assert rms < 1e-5
    assert np.abs(x[:18] - x_true[:18]).max() < 1e-4 and np.abs(x[21:24] - x_true[21:24]).max() < 1e-5


def test_rig_difference_absorbs_a_rotation_of_the_whole_rig_only(rig):
    from dataclasses import replace

    assert max(np.max(d) for d in rig_model_difference_px(rig, rig)[:2]) < 1e-6
    # the left principal point moved by 0.5 px and the extrinsics carrying the same rotation:
    # the left camera's frame turned, the rig is the same up to that rotation
    K1 = rig.K1.copy()
    K1[0, 2] += 0.5
    a = -0.5 / rig.K1[0, 0]  # rad: the shifted rays are the true ones turned about y
    Q = cv2.Rodrigues(np.array([0.0, a, 0.0]))[0]
    turned = replace(rig, K1=K1, R=rig.R @ Q.T)
    left, right, ang = rig_model_difference_px(turned, rig)
    t = compare_to_truth(turned, rig)
    assert t["model_diff_max_left_px"] > 0.45  # the plain comparison sees the whole shift
    # what is left is the part of a principal-point shift that is not a rotation (grows with
    # the field angle) and nothing in the right camera
    assert right.max() < 0.05 and left.max() < 0.2 and 0.01 < ang < 0.04
    # the same shift with extrinsics that do not carry the rotation is not absorbed
    _, right2, _ = rig_model_difference_px(replace(rig, K1=K1), rig)
    assert right2.max() > 0.2
    # nor is a rotation of the right camera alone
    bent = replace(rig, R=cv2.Rodrigues(np.array([0.0, 0.0005, 0.0]))[0] @ rig.R)
    left, right, _ = rig_model_difference_px(bent, rig)
    assert max(left.max(), right.max()) > 0.2


def test_contrast_weighted_refinement_stays_accurate(board_scene, rig):
    from calibration.solve import SolveOptions, solve

    rng = np.random.default_rng(11)
    views = []
    for i, pose in enumerate(random_poses(board_scene, 12, seed=11)):
        dets = []
        for cam in (0, 1):
            ids, uv = board_scene.true_corners(pose, cam, margin_px=3)
            # dim corners (low contrast) get more noise, as outside the projector's flood
            c = np.where(np.hypot(uv[:, 0] - 640, uv[:, 1] - 400) > 350, 150.0, 600.0)
            sig = np.hypot(6.0 / c, 0.02)[:, None]
            dets.append(Detection(ids, uv + rng.normal(0, 1, uv.shape) * sig, 10, c))
        views.append(StereoView(f"{i:03d}", *dets))
    t = compare_to_truth(
        solve(views, rig.image_size, options=SolveOptions(weight_by_contrast=True)).calibration, rig
    )
    assert t["focal_rel_error_max"] < 1e-3 and t["baseline_rel_error"] < 5e-4
    assert max(t["rig_diff_max_left_px"], t["rig_diff_max_right_px"]) < 0.3
