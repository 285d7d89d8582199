"""Live subjects: the simulator's motion model and the reconstruction's motion analysis."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil_sim.evaluate import evaluate
from hil_sim.motion import (
    MotionModel,
    PosedPrimitive,
    blink_scene,
    frame_times,
    parse_motion,
    posed_scene,
    simulate_motion_capture,
)
from hil_sim.render import simulate_capture
from hil_sim.rig import default_rig, scaled_rig
from hil_sim.scenes import Sphere, make_scene
from scanner.errors import ParameterError
from scanner.motion import PhaseGroup, compensate, phase_rate
from scanner.reconstruct import ReconstructParams, reconstruct_capture


@pytest.fixture(scope="module")
def small_rig():
    return scaled_rig(default_rig(), 0.5)


def test_parse_motion_grammar() -> None:
    m = parse_motion("drift:2,tremor:0.05@8hz", "6:14")
    assert m.drift_mm_s == (2.0, 0.0, 0.0) and m.tremor_mm == 0.05 and m.tremor_hz == 8.0
    assert m.blink == (6, 14) and m.moving
    m = parse_motion("drift:1@y, axial:-3, breath:0.4@0.3hz, turn:20")
    assert m.drift_mm_s == (0.0, 1.0, -3.0) and m.breath_hz == 0.3 and m.turn_deg_s == 20.0
    assert parse_motion("", "").static
    for bad, msg in [("wobble:1", "unknown"), ("drift", "NAME:VALUE"), ("drift:x", "not a number"),
                     ("drift:1@w", "axis"), ("tremor:0.1@8", "frequency"), ("axial:1@x", "axial"),
                     ("tremor:50", "tremor_mm")]:
        with pytest.raises(ParameterError, match=msg):
            parse_motion(bad)
    with pytest.raises(ParameterError, match="K0:K1"):
        parse_motion("", "6-14")
    with pytest.raises(ParameterError, match="k0 < k1"):
        parse_motion("", "9:3")


def test_pose_is_identity_at_the_reference_instant() -> None:
    m = parse_motion("drift:2,axial:1,tremor:0.05@8hz,breath:0.3,turn:10")
    assert np.allclose(m.offset(0.0), 0) and np.allclose(m.rotation(0.0), np.eye(3))
    t = frame_times(18, 120.0)
    assert t[0] == pytest.approx(-8.5 / 120) and t.mean() == pytest.approx(0.0)
    # drift 2 mm/s + tremor velocity 2 pi 8 0.05 on x at t = 0
    assert m.velocity(0.0)[0] == pytest.approx(2 + 2 * math.pi * 8 * 0.05, rel=1e-5)
    assert m.offset(0.1)[2] == pytest.approx(0.1 + 0.3 * math.sin(2 * math.pi * 0.25 * 0.1)
                                             + 0.05 * (math.sin(2 * math.pi * 0.8 + 4 * math.pi / 3)
                                                       - math.sin(4 * math.pi / 3)), abs=1e-9)


def test_posed_primitive_moves_the_surface() -> None:
    s = Sphere(np.array([0.0, 0.0, 400.0]), 20.0)
    R = MotionModel(turn_deg_s=90).rotation(1.0)  # 90 deg about y
    p = PosedPrimitive(s, R, np.array([5.0, 0.0, -3.0]))
    o = np.zeros((1, 3))
    d = np.array([[0.0, 0.0, 1.0]])
    # the sphere's centre is now R c + t = (400 + 5, 0, -3): the axis ray misses it
    assert not np.isfinite(p.intersect_t(o, d)[0])
    d2 = np.array([[405.0, 0.0, -3.0 - 20.0]]) - 0.0
    d2 = d2 / np.linalg.norm(d2)
    t, n, _ = p.intersect(o, d2)
    X = t[0] * d2[0]
    assert np.linalg.norm(X - [405.0, 0.0, -3.0]) == pytest.approx(20.0, abs=1e-6)
    assert np.allclose(n[0], (X - [405.0, 0.0, -3.0]) / 20.0, atol=1e-6)


def test_posed_scene_and_blink_need_the_head() -> None:
    sc = make_scene("plane", 400, 1)
    assert posed_scene(sc, np.eye(3), np.zeros(3)) is sc
    with pytest.raises(ParameterError, match="head"):
        blink_scene(sc)


def test_static_model_renders_the_static_capture(small_rig) -> None:
    a = simulate_capture("plane", 400, seed=3, rig=small_rig)
    b = simulate_motion_capture("plane", 400, seed=3, motion="", rig=small_rig)
    assert np.array_equal(a.capture.left, b.capture.left) and np.array_equal(a.capture.right, b.capture.right)
    # the truth is at the instant the cloud will state: the mean of the phase frames 10..17
    assert b.ground_truth.info["motion"]["reference_frame"] == 13.5 == b.reference_frame
    assert len(b.poses) == 18
    with pytest.raises(ParameterError, match="exceed"):
        simulate_motion_capture("head", 350, motion="", blink="10:30", rig=small_rig, resolution=256)


def _sine_frames(phi: np.ndarray, omega: float, n: int = 8, start: int = 2, total: int = 12) -> np.ndarray:
    """Frames of a sine fringe whose phase drifts by ``omega`` rad per frame, steps at frames
    start..start+n-1."""
    out = np.zeros((total, *phi.shape), np.uint16)
    for k in range(n):
        tau = k - (n - 1) / 2
        arg = phi + omega * tau - 2 * math.pi * k / n
        out[start + k] = np.round(400 + 300 * np.cos(arg)).astype(np.uint16)
    return out


def test_phase_rate_recovers_a_drift_and_flags_a_jump() -> None:
    phi = np.linspace(0, 2 * math.pi, 64, endpoint=False)[None].repeat(4, 0)
    g = PhaseGroup(tuple(range(2, 10)), tuple(2 * math.pi * k / 8 for k in range(8)), 16.0)
    for om in (0.0, 0.02, -0.05):
        w, rho, _ = phase_rate(_sine_frames(phi, om), g)
        # per pixel within 10 % (+ 1e-3 rad), over a whole fringe period within 2 %
        assert np.allclose(w, om, rtol=0.1, atol=1e-3), (om, np.abs(w - om).max())
        assert float(np.mean(w)) == pytest.approx(om, rel=0.02, abs=2e-4)
        assert np.nanmax(rho) < 0.05
    # a jump of the phase in the middle frames (a lid closing): large residual
    f = _sine_frames(phi, 0.0)
    f2 = _sine_frames(phi + 0.8, 0.0)
    f[5:7] = f2[5:7]
    _, rho, _ = phase_rate(f, g)
    assert np.nanmin(rho) > 0.1


def test_compensate_moves_points_along_their_rays() -> None:
    pts = np.zeros((5, 5, 3), np.float32)
    yy, xx = np.mgrid[0:5, 0:5]
    pts[..., 0] = (xx - 2) * 0.5
    pts[..., 1] = (yy - 2) * 0.5
    pts[..., 2] = 400.0
    keep = np.ones((5, 5), bool)
    before = pts.copy()
    n = compensate(pts, keep, np.array([0.0, 0.0, 10.0]), 0.05)  # 0.5 mm away during dt
    assert n == 9  # the border has no central-difference normal
    mid = (slice(1, 4), slice(1, 4))
    assert np.allclose(pts[mid][..., 2], 399.5, atol=1e-3)
    ray = before[mid] / np.linalg.norm(before[mid], axis=-1, keepdims=True)
    moved = pts[mid] - before[mid]
    assert np.allclose(np.cross(moved, ray), 0, atol=1e-5)


@pytest.mark.slow
def test_axial_drift_is_estimated_flagged_and_compensated(small_rig) -> None:
    """Sphere (r = 40 mm) at 400 mm moving away at 4 mm/s: estimate within 20 %; the cloud
    states the phase frames' mean instant (frame 13.5) and is unbiased against the truth there,
    with or without the analysis (``motion=False`` reports no estimate); asked for the middle of
    the sequence, the compensation takes the 0.17 mm the surface moved in 5 frames off."""
    res = simulate_motion_capture("sphere", 400, 2, "axial:4", rig=small_rig, radius_mm=40.0)
    assert res.capture.metadata["fps"] == 120.0
    rec = reconstruct_capture(res.capture)  # frame rate from the capture's metadata
    assert rec.stats["motion_mm_s"] == pytest.approx(4.0, rel=0.2), rec.stats
    assert rec.stats["motion_velocity_mm_s"][2] == pytest.approx(4.0, rel=0.2)
    assert rec.stats["motion_flag"] is False
    raw = reconstruct_capture(res.capture, ReconstructParams(motion=False))
    assert "motion_mm_s" not in raw.stats
    assert rec.stats["reference_frame"] == raw.stats["reference_frame"] == res.reference_frame == 13.5
    assert rec.stats["reference_s"] == pytest.approx(13.5 / 120.0)
    a, b = evaluate(rec, res.ground_truth), evaluate(raw, res.ground_truth)
    assert abs(a.bias_mm) < 0.04 and abs(b.bias_mm) < 0.04, (a.to_dict(), b.to_dict())
    assert res.truth_at is not None
    mid_truth = res.truth_at(8.5)
    mid = reconstruct_capture(res.capture, ReconstructParams(motion_reference="middle"))
    assert mid.stats["reference_frame"] == 8.5
    c, d = evaluate(mid, mid_truth), evaluate(rec, mid_truth)
    assert d.bias_mm > 0.12 and abs(c.bias_mm) < 0.04, (c.to_dict(), d.to_dict())
    assert c.median_mm < 0.5 * d.median_mm
    flagged = reconstruct_capture(res.capture, ReconstructParams(motion_limit_mm_s=2.0))
    assert flagged.stats["motion_flag"] is True
    # the daemon's processor lifts the estimate into the stream header's top level
    from daemon.processing import default_processor
    from scanner.reconstruct import Reconstructor

    class _Unit:
        calibration = res.capture.calibration

        def reconstructor(self, calib, seq, bit_depth):
            return Reconstructor(calib, seq, bit_depth, ReconstructParams(motion_limit_mm_s=2.0))

    _, info = default_processor(_Unit(), res.capture)
    assert info["motion_flag"] is True and info["motion_mm_s"] == info["stats"]["motion_mm_s"]
    assert info["reference_frame"] == 13.5


def test_inconsistent_pixels_finds_a_local_blob_not_a_smooth_motion() -> None:
    """A phase-rate field that is smooth over the image (a drift seen through a varying slope)
    is left alone; a blob that moved unlike its surroundings (a lid) is found and grown."""
    from scanner.motion import inconsistent_pixels

    yy, xx = np.mgrid[0:120, 0:160].astype(np.float32)
    om = 0.05 + 0.0004 * xx + 0.0003 * yy  # smooth: 0.05 .. 0.15 rad/frame
    om = om + np.random.default_rng(0).normal(0, 0.02, om.shape).astype(np.float32)  # per-pixel noise
    assert not inconsistent_pixels(om, None, rate_rad=0.02, phase_rad=0.0, grow_px=2).any()
    blob = (xx - 80) ** 2 + (yy - 60) ** 2 < 8**2
    om2 = np.where(blob, om + 0.06, om).astype(np.float32)
    bad = inconsistent_pixels(om2, None, rate_rad=0.02, phase_rad=0.0, grow_px=2)
    assert bad[blob].mean() > 0.95 and bad[~blob].mean() < 0.02
    # the inner/outer phase measure alone finds it too; both thresholds 0: off
    io = np.where(blob, 0.2, 0.0).astype(np.float32)
    assert inconsistent_pixels(om, io, rate_rad=0.0, phase_rad=0.06, grow_px=0)[blob].mean() > 0.9
    assert not inconsistent_pixels(om2, io, rate_rad=0.0, phase_rad=0.0, grow_px=2).any()


@pytest.mark.slow
def test_blink_points_are_dropped_and_a_still_head_keeps_its_points(small_rig) -> None:
    """A blink over frames 6:14 (lids 2 mm): no point of the eye region more than 0.5 mm off
    (1.3 mm without the measure); a still head loses under 0.5 points of completeness."""
    off = ReconstructParams(motion_blink_rate_rad=0.0, motion_blink_phase_rad=0.0)
    res = simulate_motion_capture("head", 350, 1, "", rig=small_rig, blink="6:14", resolution=384)
    eye = res.eye_region
    assert eye is not None and eye.sum() > 100

    def eye_max(rec) -> float:
        e = evaluate(rec, res.ground_truth).error_map
        return float(np.nanmax(np.where(eye, e, np.nan)))

    assert eye_max(reconstruct_capture(res.capture, off)) > 0.8
    rec = reconstruct_capture(res.capture)
    assert eye_max(rec) <= 0.5 and rec.stats["rejected_inconsistent"] > 0
    still = simulate_motion_capture("head", 350, 1, "", rig=small_rig, resolution=384)
    a = evaluate(reconstruct_capture(still.capture, off), still.ground_truth).completeness_pct
    b = evaluate(reconstruct_capture(still.capture), still.ground_truth).completeness_pct
    assert b > a - 0.5, (a, b)


def _rate_map(calib, pts: np.ndarray, normals: np.ndarray, v: np.ndarray, period_px: float, fps: float):
    """The phase rate (rad/frame) that a surface ``pts`` (H, W, 3) with ``normals`` translating at
    ``v`` (mm/s) shows the left camera: ds/dt = (n . v) / (n . r) along each ray, through the
    projector's px per mm along the ray."""
    import cv2

    P = calib.projector
    X = pts.reshape(-1, 3).astype(np.float64)
    r = X / np.linalg.norm(X, axis=1, keepdims=True)
    rvec, _ = cv2.Rodrigues(np.asarray(P.R, np.float64))
    tv = np.asarray(P.T, np.float64).reshape(3, 1)
    K, D = np.asarray(P.K, np.float64), np.asarray(P.D, np.float64)
    a, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, tv, K, D)
    b, _ = cv2.projectPoints((X + 0.5 * r).reshape(-1, 1, 3), rvec, tv, K, D)
    dxp = (b[:, 0, 0] - a[:, 0, 0]) / 0.5
    n = normals.reshape(-1, 3)
    dsdt = (n @ v) / np.einsum("ij,ij->i", n, r)
    return (dsdt * dxp * 2 * math.pi / (fps * period_px)).reshape(pts.shape[:2]).astype(np.float32)


def _left_rays(calib) -> np.ndarray:
    """(H, W, 3) unit rays of ``calib``'s left camera pixels (pinhole K1, no distortion)."""
    H, W = calib.image_height, calib.image_width
    K = np.asarray(calib.K1, np.float64)
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def test_velocity_fit_resolves_only_what_the_normals_see(small_rig) -> None:
    """A plane shows only the normal component of a translation: the fit reports that (rank 1,
    in-plane components 0) instead of noise amplified without bound; a sphere cap resolves all
    three components; per-pixel noise on the rate is averaged by the box before sampling."""
    from scanner.motion import estimate_velocity

    calib = small_rig
    rays = _left_rays(calib)
    H, W = rays.shape[:2]
    v_true = np.array([1.5, -1.0, 2.0])
    rng = np.random.default_rng(0)
    # a tilted plane n . X = d
    n = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])
    t = -380.0 / (rays @ n)
    pts = (rays * t[..., None]).astype(np.float32)
    nrm = np.broadcast_to(n, pts.shape)
    om = _rate_map(calib, pts, nrm, v_true, 16.0, 120.0)
    om += rng.normal(0, 0.01, om.shape).astype(np.float32)  # ~10 mm/s of per-pixel noise
    keep = np.ones((H, W), bool)
    est, _ = estimate_velocity(pts, keep, om, calib, 16.0, 120.0)
    assert est is not None and est.rank == 1
    assert np.allclose(est.velocity_mm_s, (n @ v_true) * n, atol=0.1), est.to_dict()
    # a sphere cap (r = 80 mm, centre 450 mm away): every component
    c = np.array([0.0, 0.0, 450.0])
    bq = rays @ c
    disc = bq**2 - (c @ c - 80.0**2)
    hit = disc > 0
    t = np.where(hit, bq - np.sqrt(np.where(hit, disc, 0)), np.nan)
    pts = (rays * t[..., None]).astype(np.float32)
    nrm = (pts - c) / 80.0
    om = _rate_map(calib, pts, nrm, v_true, 16.0, 120.0)
    om += rng.normal(0, 0.01, om.shape).astype(np.float32)
    keep = hit & np.isfinite(om)
    est, _ = estimate_velocity(pts, keep, om, calib, 16.0, 120.0)
    assert est is not None and est.rank == 3
    assert np.allclose(est.velocity_mm_s, v_true, atol=0.15), est.to_dict()
    assert np.all(est.stderr_mm_s < 0.15) and est.to_dict()["rank"] == 3


def test_several_output_groups_give_the_rate_from_their_positions_and_refer_to_their_mean_time() -> None:
    """Three 4-step sets of different periods (the heterodyne layout): the rate comes from the
    earliest and the latest set's positions (a 4-step set alone has no halves), and the output
    (their combination) refers to the sets' mean time, not to the first set's."""
    from scanner.motion import MotionAnalyser

    periods = (16.0, 17.4545, 18.93)
    shifts = tuple(math.pi / 2 * k for k in range(4))
    groups = [PhaseGroup(tuple(range(4 * s, 4 * s + 4)), shifts, p, True) for s, p in enumerate(periods)]
    ma = MotionAnalyser(groups, 12, 120.0, 0.0, False)
    assert ma.dt_s == pytest.approx(0.0) and ma.pair is not None
    x0 = np.linspace(40, 500, 460)[None].repeat(3, 0)  # projector px
    rate = 0.02  # projector px per frame
    frames = np.zeros((12, *x0.shape), np.uint16)
    for s, p in enumerate(periods):
        for k in range(4):
            t = 4 * s + k - 5.5
            frames[4 * s + k] = np.round(500 + 300 * np.cos(2 * math.pi * (x0 + rate * t) / p - shifts[k]))
    phase = (2 * math.pi * x0 / periods[0]).astype(np.float32)
    phase[1, 10:20] = np.nan
    _, om, _ = ma.per_pixel(frames, phase)
    want = 2 * math.pi * rate / periods[0]  # rad/frame of the output period
    assert np.all(np.isnan(om[1, 10:20]))
    assert np.nanmedian(np.abs(om - want)) < 0.05 * want and np.nanmax(np.abs(om - want)) < 0.2 * want
    # one set only: no pair, the set's own time
    single = MotionAnalyser(groups[:1], 12, 120.0, 0.0, False)
    assert single.pair is None and single.dt_s == pytest.approx((1.5 - 5.5) / 120.0)


def test_a_4_step_set_alone_gives_its_rate_by_least_squares_over_a_box() -> None:
    """The stereo-phase layout (coarse 64 px frame, 4 fine 16 px frames, coarse frame): the fine
    set has no halves and no pair, so its linearised drift is solved by least squares over a
    box of pixels (MotionAnalyser.regression_rate), also with a third harmonic in the fine
    fringe (6 % of the fundamental: the rate reads (1 - 3 r^2) / (1 + r^2) of the truth, 1.5 %
    low here; the simulated 16 px binary fringe has r ~ 1.5 %) and sensor noise; a still
    scene reads no rate.  A pixel's own rate (the drift term over its sensitivity, which
    vanishes at some fringe phases) is far noisier."""
    from scanner.codecs.stereo_phase import StereoPhaseCodec, stereo_phase_sequence
    from scanner.motion import MotionAnalyser, _rates

    seq = stereo_phase_sequence(640, 400)
    groups = StereoPhaseCodec().phase_groups(seq)
    ma = MotionAnalyser(groups, len(seq), 120.0, 0.0, False)
    assert ma.pair is None and ma.regress and ma.dt_s == pytest.approx(0.0)
    x0 = np.linspace(40, 600, 560)[None].repeat(40, 0)  # projector px at the fine set's mean time
    x0 = x0 + 0.3 * np.arange(40)[:, None]  # the rows see the fringe at other phases
    shift = {int(i): d for g in groups for i, d in zip(g.frame_idx, g.shifts_rad)}
    period = {int(i): g.period_px for g in groups for i in g.frame_idx}
    rng = np.random.default_rng(3)
    for rate in (0.0, 0.03):  # projector px per frame
        frames = np.zeros((6, *x0.shape), np.float32)
        for i in range(6):
            arg = 2 * math.pi * (x0 + rate * (i - 2.5)) / period[i] - shift[i]
            fine = period[i] == 16.0
            frames[i] = 500 + 250 * np.cos(arg) + (15 * np.cos(3 * arg) if fine else 0)
            frames[i] += rng.normal(0, 6.0, x0.shape)
        phase = (2 * math.pi * x0 / 16.0).astype(np.float32)
        phase[5, 100:120] = np.nan
        _, om, _ = ma.per_pixel(frames, phase, residual=False)
        want = 2 * math.pi * rate / 16.0  # rad/frame of the output (fine) period
        assert np.all(np.isnan(om[5, 100:120]))
        assert np.count_nonzero(np.isfinite(om)) > 0.9 * np.count_nonzero(np.isfinite(phase))
        tol = 0.05 * 2 * math.pi * 0.03 / 16.0
        assert abs(float(np.nanmean(om)) - want) < tol
        own = _rates(frames, ma.basis, phase, want_dphi=False, want_io=False, want_rho=False)[0]
        spread = np.nanpercentile(om, 90) - np.nanpercentile(om, 10)
        assert spread < 0.5 * (np.nanpercentile(own, 90) - np.nanpercentile(own, 10))


def _right_sphere_rate(calib, c: np.ndarray, radius: float, v: np.ndarray, period_px: float, fps: float):
    """The phase rate (rad/frame) that the right camera sees on a sphere (centre ``c``, left
    frame, mm) translating at ``v``: each right pixel's ray (from the right camera's centre)
    meets the sphere; ds/dt along that ray, through the projector's px per mm along it."""
    import cv2

    H, W = calib.image_height, calib.image_width
    R, T = np.asarray(calib.R, np.float64), np.asarray(calib.T, np.float64).reshape(3)
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    und = cv2.undistortPoints(np.stack([uu, vv], -1).reshape(-1, 1, 2), calib.K2, calib.D2).reshape(-1, 2)
    rays = np.concatenate([und, np.ones((len(und), 1))], 1) @ R  # right frame -> left frame (R^T d)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    o = -R.T @ T
    oc = o - c
    bq = rays @ oc
    disc = bq**2 - (oc @ oc - radius**2)
    hit = disc > 0
    t = np.where(hit, -bq - np.sqrt(np.where(hit, disc, 0)), np.nan)
    X = o + rays * t[:, None]
    n = (X - c) / radius
    P = calib.projector
    rvec, _ = cv2.Rodrigues(np.asarray(P.R, np.float64))
    tv = np.asarray(P.T, np.float64).reshape(3, 1)
    Xs = np.where(hit[:, None], X, c)
    a, _ = cv2.projectPoints(Xs.reshape(-1, 1, 3), rvec, tv, P.K, P.D)
    b, _ = cv2.projectPoints((Xs + 0.5 * rays).reshape(-1, 1, 3), rvec, tv, P.K, P.D)
    dxp = (b[:, 0, 0] - a[:, 0, 0]) / 0.5
    dsdt = (n @ v) / np.einsum("ij,ij->i", n, rays)
    om = np.where(hit, dsdt * dxp * 2 * math.pi / (fps * period_px), np.nan)
    return om.reshape(H, W).astype(np.float32)


def test_velocity_fit_takes_the_right_cameras_rate(small_rig) -> None:
    """The right camera's rate (its own pixels, its own sensor noise) adds one equation per
    sample point through the right pixel's ray: consistent rates give the velocity with a
    smaller standard error than the left camera's alone; a right camera that reads no motion
    pulls the estimate (the rows are used, at their own scale)."""
    from scanner.motion import estimate_velocity

    calib = small_rig
    rays = _left_rays(calib)
    v_true = np.array([1.5, -1.0, 2.0])
    rng = np.random.default_rng(1)
    c = np.array([0.0, 0.0, 450.0])
    bq = rays @ c
    disc = bq**2 - (c @ c - 80.0**2)
    hit = disc > 0
    t = np.where(hit, bq - np.sqrt(np.where(hit, disc, 0)), np.nan)
    pts = (rays * t[..., None]).astype(np.float32)
    om = _rate_map(calib, pts, (pts - c) / 80.0, v_true, 16.0, 120.0)
    om += rng.normal(0, 0.01, om.shape).astype(np.float32)
    keep = hit & np.isfinite(om)
    om_r = _right_sphere_rate(calib, c, 80.0, v_true, 16.0, 120.0)
    noisy_r = om_r + rng.normal(0, 0.01, om_r.shape).astype(np.float32)
    left, _ = estimate_velocity(pts, keep, om, calib, 16.0, 120.0)
    both, _ = estimate_velocity(pts, keep, om, calib, 16.0, 120.0, omega_right=noisy_r)
    assert left is not None and both is not None
    assert np.allclose(both.velocity_mm_s, v_true, atol=0.12), both.to_dict()
    assert both.pixels > 1.8 * left.pixels
    assert np.all(both.stderr_mm_s < 0.85 * left.stderr_mm_s), (both.to_dict(), left.to_dict())
    exact, _ = estimate_velocity(pts, keep, _rate_map(calib, pts, (pts - c) / 80.0, v_true, 16.0, 120.0),
                                 calib, 16.0, 120.0, omega_right=om_r)
    assert exact is not None and np.allclose(exact.velocity_mm_s, v_true, atol=0.03), exact.to_dict()
    still_r = np.where(np.isfinite(om_r), 0.0, np.nan).astype(np.float32)
    pulled, _ = estimate_velocity(pts, keep, om, calib, 16.0, 120.0, omega_right=still_r)
    assert pulled is not None and pulled.speed_mm_s < 0.8 * float(np.linalg.norm(v_true))


@pytest.mark.slow
def test_stereo_phase_motion_estimate_on_a_second_head() -> None:
    """The 6-frame stereo-phase code's per-scan estimate on head seed 2 (full rig, 350 mm): a
    still head reads well under the flag limit, an axial 1 mm/s drift within 20 % (the coarse
    frames' anchor rate read 0.59 mm/s here; the fine set's box regression with both cameras
    reads 0.98, docs/reconstruction.md "Live subjects")."""
    from scanner.codecs.stereo_phase import stereo_phase_sequence

    rig = default_rig()
    assert rig.projector is not None
    seq = stereo_phase_sequence(rig.projector.width, rig.projector.height)
    params = ReconstructParams(frame_rate_hz=120.0)
    still = reconstruct_capture(simulate_capture("head", 350.0, seed=2, rig=rig, pattern_set=seq).capture,
                                params)
    assert still.stats["motion_mm_s"] < 0.35 and not still.stats["motion_flag"], still.stats
    res = simulate_motion_capture("head", 350.0, 2, "axial:1", fps=120.0, rig=rig, pattern_set=seq)
    rec = reconstruct_capture(res.capture, params)
    v = np.asarray(rec.stats["motion_velocity_mm_s"])
    assert abs(rec.stats["motion_mm_s"] - 1.0) <= 0.2, rec.stats
    assert abs(v[2] - 1.0) <= 0.2 and np.all(np.abs(v[:2]) < 0.25), rec.stats
