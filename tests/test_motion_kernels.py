"""scanner.motion's numba kernels against the numpy formulation they replaced (kept here as
the reference), on a rendered capture of a moving, blinking head and on synthetic maps."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from hil_sim.motion import simulate_motion_capture
from hil_sim.rig import default_rig, scaled_rig
from scanner import motion as M  # noqa: N812
from scanner.reconstruct import Reconstructor, ReconstructParams

# --- the numpy reference (the module's former implementation) ------------------------------------


def _ref_phase_rate(frames, b, mask):
    H, W = frames.shape[1:]
    sel = np.flatnonzero(mask.ravel())
    I = frames[b.idx].reshape(len(b.idx), -1)[:, sel].astype(np.float32)
    _A, c, s = (b.lsq.astype(np.float32) @ I)
    U = b.u_perp.astype(np.float32) @ I
    V = b.w_perp.astype(np.float32) @ I
    den = s * s * b.uu - 2 * s * c * b.uw + c * c * b.ww
    with np.errstate(divide="ignore", invalid="ignore"):
        om = (-s * U + c * V) / den
        g = -s[None] * b.u_perp[:, None] + c[None] * b.w_perp[:, None]
        r = b.proj.astype(np.float32) @ I - om[None] * g
        n = len(b.idx)
        B = np.hypot(c, s)
        rho = np.sqrt(np.sum(r * r, 0) / max(n - 4, 1)) / B
        if b.halves is not None:
            e, l_, dt = b.halves
            ce, se = (e[1:].astype(np.float32) @ I)
            cl, sl = (l_[1:].astype(np.float32) @ I)
            dph = np.arctan2(cl * se - sl * ce, cl * ce + sl * se)
            om = (-dph / dt).astype(np.float32)
        dc = -om * (-s * b.Lu[1] + c * b.Lw[1])
        ds = -om * (-s * b.Lu[2] + c * b.Lw[2])
        dphi = (c * ds - s * dc) / (B * B)
    out = [np.full(H * W, np.nan, np.float32) for _ in range(3)]
    for o, v in zip(out, (om, rho, dphi), strict=True):
        o[sel] = v
    return out[0].reshape(H, W), out[1].reshape(H, W), out[2].reshape(H, W)


def _ref_smooth(img, radius):
    ok = np.isfinite(img)
    v = np.where(ok, img, 0).astype(np.float32)
    k = (2 * radius + 1, 2 * radius + 1)
    num = cv2.blur(v, k, borderType=cv2.BORDER_CONSTANT)
    den = cv2.blur(ok.astype(np.float32), k, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ok & (den > 0.2), num / den, np.nan).astype(np.float32)


def _ref_inner_outer(frames, b, mask):
    H, W = frames.shape[1:]
    sel = np.flatnonzero(mask.ravel())
    I = frames[b.idx].reshape(len(b.idx), -1)[:, sel].astype(np.float32)
    ci, si = b.inner_outer[0][1:].astype(np.float32) @ I
    co, so = b.inner_outer[1][1:].astype(np.float32) @ I
    out = np.full(H * W, np.nan, np.float32)
    out[sel] = np.arctan2(si * co - ci * so, ci * co + si * so)
    return out.reshape(H, W)


def _ref_local(x, thr, small_px, large_px):
    """The continuous measure of the former inconsistent_pixels and its thresholded mask."""
    a = np.abs(_ref_smooth(x, small_px) - _ref_smooth(x, large_px))
    return a, np.nan_to_num(a, nan=0.0) > thr


# --- fixtures ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def moving_capture():
    """The head drifting 3 mm/s with tremor and a blink over frames 6:14, half-size rig."""
    rig = scaled_rig(default_rig(), 0.5)
    return simulate_motion_capture("head", 350, 1, "drift:3,tremor:0.05@8hz", rig=rig, blink="6:14",
                                   resolution=256).capture


@pytest.fixture(scope="module")
def decoded(moving_capture):
    cap = moving_capture
    rec = Reconstructor(cap.calibration, cap.sequence, bit_depth=cap.bit_depth,
                        params=ReconstructParams(frame_rate_hz=120.0))
    assert rec.motion is not None and rec.motion.available
    return cap, rec, rec.decode(cap.left), rec.decode(cap.right)


def _flat_half(frames, b, mask):
    """Pixels where either half of the group has under 0.5 counts of modulation: their halves'
    rate is the angle of a vector of float32 rounding (different in any summation order)."""
    I = frames[b.idx].astype(np.float64)
    e, l_, _ = b.halves
    m = [np.hypot(np.tensordot(r[1], I, 1), np.tensordot(r[2], I, 1)) for r in (e, l_)]
    return mask & (np.minimum(*m) < 0.5)


def _close(a: np.ndarray, b: np.ndarray, atol: float, rtol: float = 1e-4, frac: float = 0.0,
           skip: np.ndarray | None = None) -> None:
    """Same NaN pattern; finite values within ``atol + rtol |b|`` except at most ``frac`` of them
    (and the ``skip`` pixels)."""
    assert np.array_equal(np.isnan(a), np.isnan(b))
    f = np.isfinite(b) if skip is None else np.isfinite(b) & ~skip
    bad = np.abs(a[f] - b[f]) > atol + rtol * np.abs(b[f])
    assert np.count_nonzero(bad) <= frac * f.sum(), (np.count_nonzero(bad), np.abs(a[f] - b[f]).max())


# --- tests ---------------------------------------------------------------------------------------


def test_phase_rate_kernel_matches_numpy_on_a_rendered_capture(decoded) -> None:
    cap, rec, dl, dr = decoded
    b = rec.motion.basis
    assert b.halves is not None and b.inner_outer is not None  # the default 8-step group
    for frames, phase in ((cap.left, dl.phase), (cap.right, dr.phase)):
        mask = np.isfinite(phase)
        assert 0.05 < mask.mean() < 0.9
        om, rho, dphi, io = M._rates(frames, b, phase, want_dphi=True, want_io=True)
        rom, rrho, rdphi = _ref_phase_rate(frames, b, mask)
        flat = _flat_half(frames, b, mask)
        assert flat.sum() < 1e-3 * mask.sum()
        # the halves' rate is an arctan of float32 sums: 1e-5 rad/frame is 0.01 mm/s
        _close(om, rom, atol=2e-5, skip=flat)
        _close(rho, rrho, atol=2e-4, rtol=2e-3)
        _close(dphi, rdphi, atol=2e-5, skip=flat)
        _close(io, _ref_inner_outer(frames, b, mask), atol=1e-5)
        # the public wrapper (mask given as a bool map) agrees with the kernel
        p_om, p_rho, p_dphi = M.phase_rate(frames, rec.motion.group, mask)
        assert np.array_equal(p_om, om, equal_nan=True) and np.array_equal(p_rho, rho, equal_nan=True)
        assert np.array_equal(p_dphi, dphi, equal_nan=True)
        assert np.abs(np.nanmedian(om)) > 1e-3  # the capture moves: the comparison is not of zeros


def test_box_mean_and_local_measure_match_numpy(decoded) -> None:
    cap, rec, dl, _ = decoded
    om, _, _, io = M._rates(cap.left, rec.motion.basis, dl.phase, want_dphi=False, want_io=True)
    rng = np.random.default_rng(3)
    noisy = rng.normal(0, 1, (97, 131)).astype(np.float32)
    noisy[rng.random(noisy.shape) < 0.3] = np.nan
    for img in (om, io, noisy):
        for r in (1, 2, 4, 8, 36):
            _close(M._smooth(img, r), _ref_smooth(img, r), atol=1e-6, rtol=1e-4)
    for img, thr in ((om, 0.02), (io, 0.06), (noisy, 0.3)):
        a, ref = _ref_local(img, thr, 4, 18)
        got = M.inconsistent_pixels(img, None, rate_rad=thr, phase_rad=0.0, grow_px=0)
        # a pixel may flip only where the measure lies within float rounding of the threshold
        differ = got != ref
        assert np.all(np.abs(a[differ] - thr) < 1e-5), np.abs(a[differ] - thr).max()
        assert ref.any()


def test_per_pixel_matches_numpy_with_all_options(decoded) -> None:
    """per_pixel with the blink measure, the phase correction and the residual cut against the
    numpy composition of the reference functions (fed the kernel's rates, compared above: a
    pixel whose halves' rate is rounding noise would otherwise spread through the box means)."""
    cap, rec, dl, _ = decoded
    p = rec.params
    ma = M.MotionAnalyser([rec.motion.group], rec.plan.n_frames, 120.0, max_residual=0.3,
                          correct_phase=True, blink_rate_rad=p.motion_blink_rate_rad,
                          blink_phase_rad=p.motion_blink_phase_rad, blink_grow_px=p.motion_blink_grow_px)
    out, oms, rho = ma.per_pixel(cap.left, dl.phase, inconsistency=True)
    b = ma.basis
    mask = np.isfinite(dl.phase)
    om, rrho, dphi, io = M._rates(cap.left, b, dl.phase, want_dphi=True, want_io=True)
    k = cap.left.shape[2] / 640.0
    small, large, grow = max(1, round(4 * k)), max(2, round(18 * k)), max(0, round(ma.blink_grow_px * k))
    bad = (_ref_local(om, ma.blink_rate_rad, small, large)[1]
           | _ref_local(io, ma.blink_phase_rad, small, large)[1])
    kern = np.ones((2 * grow + 1, 2 * grow + 1), np.uint8)
    bad = cv2.dilate(bad.astype(np.uint8), kern).astype(bool) & mask
    assert ma.last_inconsistent is not None and bad.sum() > 20
    assert np.count_nonzero(ma.last_inconsistent != bad) <= 1e-4 * mask.sum() + 2
    r_oms = _ref_smooth(om, ma.smooth_px)
    ratio = np.where(np.isfinite(om) & (np.abs(om) > 1e-6), dphi / np.where(om == 0, 1, om), 0)
    ref = (dl.phase + np.nan_to_num(r_oms * ratio, nan=0.0)).astype(np.float32)
    ref = np.where(np.isfinite(rrho) & (rrho > 0.3), np.float32(np.nan), ref)
    assert np.isnan(ref).sum() > np.isnan(dl.phase).sum()  # the cut drops pixels
    # a pixel whose rho lies within float rounding of the cut may differ
    near = np.abs(rrho - 0.3) < 1e-3
    same = ~near
    _close(np.where(same, out, 0), np.where(same, ref, 0), atol=1e-5, rtol=1e-6)
    _close(oms, r_oms, atol=1e-6)
    assert np.array_equal(rho, rrho, equal_nan=True)


def test_a_4_step_group_has_neither_split() -> None:
    """A 4-step group: linearised rate only (no halves), no inner/outer measure."""
    g = M.PhaseGroup((0, 1, 2, 3), tuple(math.pi / 2 * k for k in range(4)), 16.0)
    b = M._GroupBasis.of(g)
    assert b.halves is None and b.inner_outer is None
    yy, xx = np.mgrid[0:6, 0:40]
    phi = 2 * math.pi * xx / 16.0 + 0.1 * yy
    frames = np.stack([np.round(500 + 300 * np.cos(phi + 0.03 * (k - 1.5) - math.pi / 2 * k))
                       for k in range(4)]).astype(np.uint16)
    mask = np.ones(phi.shape, bool)
    mask[2, 5:9] = False
    om, rho, dphi, io = M._rates(frames, b, np.where(mask, 0.0, np.nan).astype(np.float32),
                                 want_dphi=True, want_io=True)
    assert io is None
    rom, rrho, rdphi = _ref_phase_rate(frames, b, mask)
    # where the drift regressor vanishes (|g|^2 ~ 0 at some phases of a 4-step group) the rate
    # is undefined: NaN here, 0 / 0 or rounding noise over rounding noise in the reference
    c, s = np.tensordot(b.lsq[1:], frames.astype(np.float64), 1)
    den = s * s * b.uu - 2 * s * c * b.uw + c * c * b.ww
    degenerate = den < 1e-4 * (c * c + s * s) * (b.uu + b.ww)
    assert 0 < degenerate.sum() < 0.2 * degenerate.size
    nan = np.isnan(om) & mask
    assert nan.any() and np.all(degenerate[nan])  # NaN only where degenerate
    ok = mask & ~degenerate
    for a, ref, tol in ((om, rom, 1e-5), (rho, rrho, 1e-4), (dphi, rdphi, 1e-5)):
        assert np.allclose(a[ok], ref[ok], atol=tol, rtol=1e-3)
        assert np.all(np.isnan(a[~mask]))


def _ref_normals_at(pts, idx):
    H, W = pts.shape[:2]
    y, x = np.divmod(idx, W)
    inner = (x > 0) & (x < W - 1) & (y > 0) & (y < H - 1)
    idx, y, x = idx[inner], y[inner], x[inner]
    dx = pts[y, x + 1].astype(np.float64) - pts[y, x - 1]
    dy = pts[y + 1, x].astype(np.float64) - pts[y - 1, x]
    n = np.cross(dx, dy)
    with np.errstate(invalid="ignore", divide="ignore"):
        n /= np.linalg.norm(n, axis=1, keepdims=True)
    ok = np.isfinite(n[:, 0])
    return idx[ok], n[ok]


def _ref_compensate(pts, keep, velocity_mm_s, dt_s):
    idx, nn = _ref_normals_at(pts, np.flatnonzero(keep.ravel()))
    yy, xx = np.divmod(idx, pts.shape[1])
    X = pts[yy, xx].astype(np.float64)
    r = X / np.linalg.norm(X, axis=1)[:, None]
    cos_nr = np.einsum("ij,ij->i", nn, r)
    cos_nr = np.where(cos_nr >= 0, 1.0, -1.0) * np.maximum(np.abs(cos_nr), 0.15)
    ds = -(nn @ np.asarray(velocity_mm_s, np.float64)) / cos_nr * dt_s
    pts[yy, xx] = (X + ds[:, None] * r).astype(np.float32)
    return len(idx)


def test_compensate_kernel_matches_numpy_on_a_reconstruction(moving_capture) -> None:
    from scanner.reconstruct import reconstruct_capture

    rec = reconstruct_capture(moving_capture, ReconstructParams(frame_rate_hz=120.0, motion_compensate=False))
    pts, keep = rec.point_map, rec.masks["kept"]
    assert keep.sum() > 10000
    v = np.array([2.0, -1.0, 3.0])
    a, b = pts.copy(), pts.copy()
    n = M.compensate(a, keep, v, -0.03)
    assert n == _ref_compensate(b, keep, v, -0.03) and n > 0.9 * keep.sum()
    assert np.allclose(a, b, atol=1e-5, equal_nan=True)
    moved = np.linalg.norm(a - pts, axis=-1)[keep]
    assert np.nanmax(moved) > 0.05  # it did move them


@pytest.mark.parametrize("step", [1, 3, 8])
def test_velocity_sample_matches_numpy_on_a_reconstruction(moving_capture, step) -> None:
    """The velocity fit's sample kernel: on a regular grid, the box mean of the kept rates (the
    former full-frame smoothing, at the grid only), the central-difference normal and the
    projector's px per mm along the ray (the former cv2.projectPoints difference)."""
    from scanner.reconstruct import reconstruct_capture

    rec = reconstruct_capture(moving_capture, ReconstructParams(frame_rate_hz=120.0, motion_compensate=False))
    pts, keep = rec.point_map, rec.masks["kept"]
    calib = moving_capture.calibration
    rng = np.random.default_rng(3)
    omega = rng.normal(0, 0.01, keep.shape).astype(np.float32)
    omega[rng.random(keep.shape) < 0.05] = np.nan
    r = 4
    om, X, nn, dxp = M._velocity_sample(pts, keep, omega, r, step, calib.projector)
    H, W = keep.shape
    gy, gx = np.meshgrid(np.arange(step // 2, H, step), np.arange(step // 2, W, step), indexing="ij")
    sm = _ref_smooth(np.where(keep, omega, np.float32(np.nan)), r)
    grid = (gy * W + gx).ravel()
    cand = grid[np.isfinite(sm.ravel()[grid])]
    idx, rn = _ref_normals_at(pts, cand)
    fin = np.isfinite(pts.reshape(-1, 3)[idx]).all(1)
    idx, rn = idx[fin], rn[fin]
    assert len(idx) > 200 and len(om) == len(idx)
    rX = pts.reshape(-1, 3)[idx].astype(np.float64)
    assert np.array_equal(X, rX)
    assert np.allclose(nn, rn, atol=1e-9)
    assert np.allclose(om, sm.ravel()[idx], atol=1e-6, rtol=1e-4)
    P = calib.projector
    rv, _ = cv2.Rodrigues(np.asarray(P.R, np.float64))
    ray = rX / np.linalg.norm(rX, axis=1)[:, None]
    a, _ = cv2.projectPoints(rX.reshape(-1, 1, 3), rv, np.asarray(P.T, np.float64), P.K, P.D)
    b, _ = cv2.projectPoints((rX + 0.5 * ray).reshape(-1, 1, 3), rv, np.asarray(P.T, np.float64), P.K, P.D)
    assert np.allclose(dxp, (b[:, 0, 0] - a[:, 0, 0]) / 0.5, rtol=1e-6, atol=1e-7)


def test_rates_without_the_residual_are_the_same(decoded) -> None:
    """Skipping the residual (rho unused by the default reconstruction) skips a pass over the
    frames and, where the halves give the rate, the drift regressors: the rate, the phase bias
    and the inner/outer difference are bit-identical."""
    cap, rec, dl, _ = decoded
    b = rec.motion.basis
    assert b.halves is not None
    full = M._rates(cap.left, b, dl.phase, want_dphi=True, want_io=True)
    lean = M._rates(cap.left, b, dl.phase, want_dphi=True, want_io=True, want_rho=False)
    assert lean[1] is None and full[1] is not None
    for a, ref in ((lean[0], full[0]), (lean[2], full[2]), (lean[3], full[3])):
        assert np.array_equal(a, ref, equal_nan=True)
    # a 4-step group has no halves: its rate is the linearised one, still without the residual
    g = M.PhaseGroup((0, 1, 2, 3), tuple(math.pi / 2 * k for k in range(4)), 16.0)
    b4 = M._GroupBasis.of(g)
    ph = np.where(np.isfinite(dl.phase[:, :]), np.float32(0), np.float32(np.nan))
    f4 = M._rates(cap.left, b4, ph, want_dphi=False, want_io=False)
    l4 = M._rates(cap.left, b4, ph, want_dphi=False, want_io=False, want_rho=False)
    assert np.array_equal(f4[0], l4[0], equal_nan=True) and np.isfinite(f4[0]).any()


@pytest.mark.parametrize("distorted", [False, True])
def test_right_rows_kernel_matches_opencv(distorted) -> None:
    """The velocity fit's right-camera rows: the numba projection (right pixel, projector px per
    mm along the right ray) gives the rows that cv2.projectPoints gives (the path a 12- or
    14-coefficient right model still takes) - the same points, values to rounding."""
    import dataclasses

    from scanner.calib import ProjectorModel

    calib = default_rig()
    assert calib.projector is not None
    if distorted:  # radial, tangential and rational terms on both models
        P = calib.projector
        calib = dataclasses.replace(
            calib, D2=np.array([-0.12, 0.05, 1e-3, -8e-4, 0.01, 0.02, -0.01, 0.003]),
            projector=ProjectorModel(P.width, P.height, P.K, np.array([0.08, -0.03, -5e-4, 7e-4, 0.004]),
                                     P.R, P.T))
    d2 = np.zeros(12)
    d2[:np.size(calib.D2)] = np.ravel(calib.D2)
    prism = dataclasses.replace(calib, D2=d2)  # thin-prism terms 0: the same model, through OpenCV
    rng = np.random.default_rng(4)
    n = 4000
    X = np.stack([rng.uniform(-120, 120, n), rng.uniform(-90, 90, n), rng.uniform(280, 450, n)], 1)
    nn = rng.normal(size=(n, 3))
    nn[:, 2] = -np.abs(nn[:, 2]) - 1.0
    nn /= np.linalg.norm(nn, axis=1)[:, None]
    H, W = calib.image_size[1], calib.image_size[0]
    yy, xx = np.mgrid[:H, :W]
    om = (1e-3 * np.sin(xx / 37.0) + 5e-4 * np.cos(yy / 23.0)).astype(np.float32)
    om[rng.random((H, W)) < 0.02] = np.nan
    y_k, a_k = M._right_rows(X, nn, om, calib, 16.0, 120.0, 4)
    y_cv, a_cv = M._right_rows(X, nn, om, prism, 16.0, 120.0, 4)
    assert len(y_k) > n // 2 and len(y_k) == len(y_cv)
    assert np.array_equal(a_k, a_cv)
    assert np.allclose(y_k, y_cv, rtol=1e-7, atol=1e-9)


def test_box_regression_and_the_4_step_shortcut_are_the_former_formulation() -> None:
    """A 4-step set alone (the stereo-phase code's fine set): the box regression's one-pass
    ratio kernel is bit for bit the former ``_smooth(g . I) / _smooth(|g|^2)``, and per_pixel,
    which skips the group's own rate there (nothing uses it), returns what the full path did."""
    g = M.PhaseGroup((2, 3, 4, 5), tuple(math.pi / 2 * k for k in range(4)), 16.0)
    ma = M.MotionAnalyser([g], 8, 120.0, 0.0, False, blink_rate_rad=0.02, blink_phase_rad=0.06)
    assert ma.regress and ma.pair is None
    H, W = 90, 160
    yy, xx = np.mgrid[0:H, 0:W]
    phi = 2 * math.pi * xx / 16.0 + 0.05 * yy
    rng = np.random.default_rng(2)
    frames = np.zeros((8, H, W), np.uint16)
    for k in range(4):
        frames[2 + k] = np.round(500 + 300 * np.cos(phi + 0.02 * (k - 1.5) * (1 + yy / H) - math.pi / 2 * k)
                                 + rng.normal(0, 3, (H, W)))
    phase = phi.astype(np.float32)
    phase[20:35, 40:70] = np.nan
    phase[:, :7] = np.nan
    phase[rng.random((H, W)) < 0.03] = np.nan
    b = ma.basis
    coef = np.ascontiguousarray(np.stack([b.lsq[1], b.lsq[2], b.u_perp, b.w_perp]), np.float32)
    gi, den = np.empty_like(phase), np.empty_like(phase)
    M._drift_normal_kernel(frames, b.idx, coef, b.uu, b.uw, b.ww, phase, gi, den, 8)
    r = max(1, round(4 * W / 640.0))
    gm, dm = M._smooth(gi, r), M._smooth(den, r)
    with np.errstate(divide="ignore", invalid="ignore"):
        ref = np.where(dm > 0, gm / dm, np.float32(np.nan)).astype(np.float32)
    got = ma.regression_rate(frames, phase)
    assert np.isfinite(got).sum() > 0.8 * H * W
    assert got.tobytes() == ref.tobytes()
    out, om, rho = ma.per_pixel(frames, phase, inconsistency=True, residual=False)
    assert out is phase and rho is None and om.tobytes() == ref.tobytes()
    assert ma.last_inconsistent is not None and not ma.last_inconsistent.any()
    # the full path (the residual asked for) gives the same phase and rate
    out2, om2, rho2 = ma.per_pixel(frames, phase, inconsistency=True, residual=True)
    assert rho2 is not None and out2.tobytes() == out.tobytes() and om2.tobytes() == om.tobytes()


def test_local_measure_decides_ties_as_the_divided_means() -> None:
    """inconsistent_pixels' division-free test ``|S m - L n| > thr n m`` takes every decision
    that the former ``|S / n - L / m| > thr`` took, at thresholds set exactly on (and one
    float64 step either side of) the measure of some pixels: there the products cannot tell
    and the kernel divides.  The former measure comes from the module's own sliding sums."""
    from numba import njit

    @njit(cache=False)
    def measure(img, rs, rl, out, y0, y1):  # the former _local_rows, keeping |ms - ml|
        W = img.shape[1]
        cvs, ccs = np.empty(W), np.empty(W)
        cvl, ccl = np.empty(W), np.empty(W)
        q = max(rs, rl)
        qv, qc = np.empty(W + 2 * q + 2), np.empty(W + 2 * q + 2)
        ms, ml = np.empty(W), np.empty(W)
        M._col_init(img, rs, y0, cvs, ccs)
        M._col_init(img, rl, y0, cvl, ccl)
        for y in range(y0, y1):
            lo, hi = M._span(img[y])
            if hi > lo:
                M._row_mean(cvs, ccs, rs, 0.2 * (2 * rs + 1) ** 2, qv, qc, ms, lo, hi)
                M._row_mean(cvl, ccl, rl, 0.2 * (2 * rl + 1) ** 2, qv, qc, ml, lo, hi)
                for i in range(lo, hi):
                    out[y, i] = abs(ms[i] - ml[i]) if abs(img[y, i]) < np.inf else np.nan
            M._col_slide(img, rs, y, cvs, ccs)
            M._col_slide(img, rl, y, cvl, ccl)

    rng = np.random.default_rng(11)
    H, W = 64, 96
    img = np.round(rng.normal(0, 8, (H, W))).astype(np.float32) / np.float32(16)  # dyadic values
    img[rng.random((H, W)) < 0.1] = np.nan
    img[20:30, 40:60] = np.float32(0.25)
    a = np.full((H, W), np.nan)
    n = 8  # the kernel's row bands (NCHUNKS): each restarts its column sums
    for c in range(n):
        measure(img, 4, 18, a, c * H // n, (c + 1) * H // n)
    vals = np.unique(a[np.isfinite(a) & (a > 0)])
    picks = np.concatenate([vals[:: max(1, len(vals) // 12)], vals[-1:]])
    checked = 0
    for v in picks:
        for thr in (np.nextafter(v, 0), v, np.nextafter(v, np.inf)):
            ref = np.nan_to_num(a, nan=0.0) > thr
            bad = np.zeros((H, W), np.uint8)
            M._local_kernel(img, 4, 18, float(thr), bad, n)
            assert np.array_equal(bad.view(bool), ref), thr
            checked += int(np.count_nonzero(np.isclose(a, thr, rtol=1e-12, atol=0)))
    assert checked > 0  # pixels sat exactly on a threshold
