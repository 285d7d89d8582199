"""Stereo calibration: solver accuracy and refusals, view gates, report, check, storage."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.capture import CaptureOptions, Coverage, ViewGate, guided_capture
from calibration.charuco import DEFAULT_BOARD, Detection
from calibration.check import CheckReport, board_check, fit_plane, fit_sphere, plane_check, sphere_check
from calibration.report import write_report
from calibration.solve import SolveOptions, StereoView, compare_to_truth, solve
from hil_sim.board import BoardScene, random_poses
from scanner.errors import CalibrationError


def synthetic_views(board_scene: BoardScene, n: int, seed: int, sigma: float = 0.05,
                    **pose_kw) -> list[StereoView]:
    """Views from the true corner projections plus Gaussian detection noise (no rendering)."""
    rng = np.random.default_rng(seed)
    views = []
    for i, pose in enumerate(random_poses(board_scene, n, seed=seed, **pose_kw)):
        dets = []
        for cam in (0, 1):
            ids, uv = board_scene.true_corners(pose, cam, margin_px=3)
            dets.append(Detection(ids, uv + rng.normal(0, sigma, uv.shape), 10))
        views.append(StereoView(f"{i:03d}", *dets))
    return views


def test_solver_recovers_the_true_rig(board_scene, rig):
    res = solve(synthetic_views(board_scene, 15, seed=3), rig.image_size)
    t = compare_to_truth(res.calibration, rig)
    assert res.rms_px < 0.1
    assert t["focal_rel_error_max"] < 1e-3
    assert t["baseline_rel_error"] < 5e-4
    assert t["rotation_error_deg"] < 0.05
    assert max(t["distortion_diff_max_left_px"], t["distortion_diff_max_right_px"]) < 0.3
    assert res.epipolar_rms_px < 0.15
    assert all(v["used"] for v in res.per_view)
    # the rectification makes matching corners share rows
    c = res.calibration
    assert c.metadata["views"] == "15" and c.image_size == rig.image_size


def test_solver_uses_only_corners_seen_by_both_cameras(board_scene, rig):
    views = synthetic_views(board_scene, 12, seed=4)
    # give the right camera extra ids the left never saw, and drop some from the left
    for v in views:
        v.left = Detection(v.left.ids[3:], v.left.corners[3:], 10)
    res = solve(views, rig.image_size)
    assert [v["corners"] for v in res.per_view] == [v.common().size for v in views]
    assert compare_to_truth(res.calibration, rig)["baseline_rel_error"] < 5e-4


def test_outlier_view_is_rejected(board_scene, rig):
    views = synthetic_views(board_scene, 14, seed=5)
    bad = views[6]
    rng = np.random.default_rng(0)
    bad.left = Detection(bad.left.ids, bad.left.corners + rng.normal(0, 1.5, bad.left.corners.shape), 10)
    res = solve(views, rig.image_size)
    rec = res.per_view[6]
    assert not rec["used"] and rec["reason"].startswith("outlier")
    assert rec["rms_left_px"] > 1.0
    assert sum(v["used"] for v in res.per_view) == 13
    assert compare_to_truth(res.calibration, rig)["focal_rel_error_max"] < 1e-3


def test_single_bad_corners_are_dropped(board_scene, rig):
    views = synthetic_views(board_scene, 12, seed=6)
    v = views[2]
    c = v.left.corners.copy()
    c[5] += (2.0, -1.5)
    v.left = Detection(v.left.ids, c, 10)
    res = solve(views, rig.image_size)
    assert res.per_view[2]["used"] and res.per_view[2]["corners_dropped"] >= 1
    assert res.rms_px < 0.1


def test_too_few_views_is_refused(board_scene, rig):
    with pytest.raises(CalibrationError, match="too few views") as ei:
        solve(synthetic_views(board_scene, 5, seed=7), rig.image_size)
    assert ei.value.code == "too_few_views"


def test_views_without_the_board_in_both_images_do_not_count(board_scene, rig):
    views = synthetic_views(board_scene, 10, seed=8)
    for v in views[:4]:
        v.right = Detection(np.zeros(0, np.int32), np.zeros((0, 2)), 0)
    with pytest.raises(CalibrationError, match="too few views: 6 usable"):
        solve(views, rig.image_size)


def test_fronto_parallel_poses_are_refused_as_degenerate(board_scene, rig):
    views = synthetic_views(board_scene, 12, seed=9, fronto_parallel=True, roll_deg=30.0)
    with pytest.raises(CalibrationError, match="degenerate poses") as ei:
        solve(views, rig.image_size)
    assert ei.value.code == "degenerate_poses"


def test_gate_rejects_wrong_size_blur_duplicates_and_missing_board(rig):
    import cv2

    sc = BoardScene(rig, supersample=2)
    poses = random_poses(sc, 2, seed=12, tilt_deg=(15.0, 25.0))
    left, right = sc.render(poses[0], 1)
    gate = ViewGate(DEFAULT_BOARD, rig.image_size, rig, CaptureOptions())
    with pytest.raises(CalibrationError, match="expected 1280x800") as ei:
        gate.assess(left[:400, :640], right[:400, :640], "small")
    assert ei.value.code == "wrong_image_size"
    view, why = gate.assess(np.full_like(left, 40), np.full_like(right, 40), "blank")
    assert view is None and why == "board not found in both images"
    blurred = [cv2.GaussianBlur(im.astype(np.float32), (0, 0), 3.0).astype(np.uint16) for im in (left, right)]
    view, why = gate.assess(*blurred, "blurred")
    assert view is None and ("blurred" in why or "not found" in why)
    view, why = gate.assess(left, right, "000")
    assert view is not None and why == ""
    gate.accepted.append(view)
    left2, right2 = sc.render(poses[0], 2)  # same pose, new noise: a duplicate
    view, why = gate.assess(left2, right2, "001")
    assert view is None and why.startswith("duplicate of view 000")
    left3, right3 = sc.render(poses[1], 3)
    view, why = gate.assess(left3, right3, "001")
    assert view is not None


def test_guided_capture_gives_up_with_too_few_views(rig):
    frames = [(np.full((800, 1280), 30, np.uint16), np.full((800, 1280), 30, np.uint16))] * 10
    it = iter(frames)
    gate = ViewGate(DEFAULT_BOARD, rig.image_size, rig)
    with pytest.raises(CalibrationError, match="too few views: 0 of 2 accepted after 8 attempts"):
        guided_capture(lambda: next(it), 2, gate, stream=None)


def test_coverage_names_missing_regions_and_tilts(board_scene, rig):
    cov = Coverage(rig.image_size, (4, 6))
    views = synthetic_views(board_scene, 2, seed=13)
    cov.add(views[0], (20.0, 0.0))
    hints = cov.missing()
    assert any(h.startswith("image regions:") for h in hints)
    assert any("left" in h for h in hints if h.startswith("tilts"))
    assert 0 < cov.fraction < 1


def test_report_png_is_written(tmp_path, board_scene, rig):
    res = solve(synthetic_views(board_scene, 10, seed=14), rig.image_size)
    res.per_view[0]["used"] = False
    res.per_view[0]["reason"] = "test"
    left, right = board_scene.render(random_poses(board_scene, 1, seed=1)[0], 0)
    p = write_report(
        tmp_path / "r.png", res, (left, right), truth_figures=compare_to_truth(res.calibration, rig)
    )
    import cv2

    img = cv2.imread(str(p))
    assert img is not None and img.shape[0] > 500 and img.shape[1] > 1000
    assert not list(tmp_path.glob(".report-*"))


def test_board_check_passes_true_and_fails_drifted_calibration(rig):
    from dataclasses import replace

    import cv2

    sc = BoardScene(rig, supersample=2)
    pose = random_poses(sc, 1, seed=21, tilt_deg=(15.0, 25.0))[0]
    left, right = sc.render(pose, 0)
    good = board_check(left, right, rig)
    assert good.ok, good.checks
    R_bad = cv2.Rodrigues(np.array([0.002, 0.0, 0.0]))[0] @ rig.R  # camera tilted by 0.11 deg
    bad = board_check(left, right, replace(rig, R=R_bad))
    assert not bad.ok and not next(c for c in bad.checks if c["name"] == "epipolar_rms")["pass"]
    scaled = board_check(left, right, replace(rig, T=rig.T * 1.01))
    sc_check = next(c for c in scaled.checks if c["name"] == "scale_error")
    assert not sc_check["pass"] and 0.5 < sc_check["value"] < 1.5
    with pytest.raises(CalibrationError, match="corners seen by both"):
        board_check(np.zeros_like(left), np.zeros_like(right), rig)


def test_sphere_and_plane_fits():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] < -0.2]  # the cap a scanner sees
    pts = np.array([5.0, -3.0, 420.0]) + 20.0 * d + rng.normal(0, 0.02, d.shape)
    c, r, _res = fit_sphere(pts)
    assert abs(r - 20.0) < 0.01 and np.linalg.norm(c - [5, -3, 420]) < 0.05
    assert sphere_check(pts, 40.0).ok
    assert not sphere_check(pts * 1.01, 40.0).ok
    xy = rng.uniform(-50, 50, (3000, 2))
    plane = np.c_[xy, 400 + 0.1 * xy[:, 0] + rng.normal(0, 0.02, len(xy))]
    _, n, _ = fit_plane(plane)
    assert abs(abs(n[2]) - 1 / np.sqrt(1.01)) < 1e-3
    assert plane_check(plane).ok
    bent = plane.copy()
    bent[:, 2] += 0.002 * (xy**2).sum(axis=1)
    assert not plane_check(bent).ok
    assert CheckReport().ok is False  # no evidence is no pass


def test_solve_options_joint_refinement_also_works(board_scene, rig):
    res = solve(synthetic_views(board_scene, 12, seed=15), rig.image_size,
                options=SolveOptions(intrinsics="joint"))
    assert compare_to_truth(res.calibration, rig)["focal_rel_error_max"] < 1e-3
