"""Motion of the subject during one sequence: per-pixel detection, a per-scan estimate, compensation.

A phase-shifting codec assumes the scene is still while its N phase frames are taken.  When it
moves, the phase of a pixel drifts by ``omega`` rad per frame: ``I_n = A + B cos(phi + omega
tau_n - delta_n)`` (``tau_n``: frame index of step n minus the group's mean index, ``delta_n``: the
step's shift).  Linearised about the still solution ``(A, B cos phi, B sin phi)`` (the codec's
least-squares fit), ``omega`` is one more least-squares unknown; its regressor ``g_n = -tau_n (B
sin phi cos delta_n - B cos phi sin delta_n)`` projected off the still basis gives it in two extra
dot products per pixel (:func:`phase_rate`).  That estimate is biased on binary fringes (their
odd harmonics leak into the drift regressor: 0.0015 rad/frame, 1.4 mm/s on the still head), so
where the group splits into two solvable halves by shift ([0, pi) and [pi, 2 pi), at least one
frame apart in time) the rate is the wrapped phase difference of the two halves over their time
apart instead: both halves see the same odd-harmonic error.  From it:

* **per-pixel consistency**: the fit residual left after the still + drift model, relative to
  the modulation (``rho = ||r|| / (B sqrt(N - 4))``); a pixel whose frames do not follow a moving
  sinusoid (a blinking lid, a fringe-order boundary crossed mid-sequence) has a large ``rho``
  and is dropped (``ReconstructParams.motion_max_residual``);
* **phase correction** (ripple): the still fit of a drifting phase is biased by ``-omega L g``
  (``L`` the still least-squares rows); the spatially smoothed ``omega`` corrects it, so the
  phase refers to the group's mean frame time;
* **per-scan velocity** (:func:`estimate_velocity`): the phase rate of a left pixel is a rate of
  the projector coordinate ``dx_p/dt = omega fps P / (2 pi)``; through the calibrated projector
  it is the rate ``ds/dt`` of the distance along the pixel's ray.  A rigidly translating surface
  with normal ``n`` gives ``(n . r) ds/dt = n . v``: a robust least-squares fit of ``v`` (mm/s,
  left camera frame) over the scan's points; ``motion_mm_s = |v|``.  Lateral motion is seen
  through the surface's slope, axial motion directly; a head turn reads as a large ``v``.
* **compensation**: each point moves along its own ray by ``-(ds/dt) dt`` (``ds/dt`` from the
  fitted ``v``, ``dt`` from the phase frames' mean time to the reference instant, the middle of
  the sequence), so the cloud is the surface at the reference instant.

* **local inconsistency** (:func:`inconsistent_pixels`; a blink, a lid or a mouth moving on a
  still face): a part of the surface that moves unlike its surroundings during the phase frames.
  Two measures, each smoothed over a small box (radius 4 px) minus its mean over a large one
  (radius 18 px), so that any motion that is smooth over the face (drift, tremor, a turn)
  cancels (radii and growth are for a 640 px wide image and scale with the width): (a) the
  phase rate ``omega`` above (a lid closing or opening between the early and
  late halves of the group), (b) the wrapped phase difference of the group's inner and outer
  frames in time order (equal mean times, so a drift cancels; a lid closed over the middle
  frames only, which (a) cannot see, shows here).  Pixels where (a) exceeds
  ``blink_rate_rad`` (rad/frame) or (b) ``blink_phase_rad`` (rad), grown by ``blink_grow_px``,
  are dropped.  (a) runs only where the group splits into two halves by shift, (b) only where
  its inner and outer frames (a quarter of the group each side) are 3+ frames each and
  solvable: a 4-step group gets neither.  The per-pixel residual ``rho`` and the Gray-order vs
  phase agreement were measured and do not separate the blink's bad points (they stay inside the still head's
  spread): docs/reconstruction.md.

Needs: the codec's phase groups (:meth:`scanner.codecs.base.Codec.phase_groups`) and, for the
velocity and the compensation, a calibration with a projector block; without one only the
per-pixel measures run and ``motion_mm_s`` is absent.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from scanner.calib import StereoCalibration
from scanner.errors import ParameterError

__all__ = ["MotionAnalyser", "MotionEstimate", "PhaseGroup", "compensate", "estimate_velocity",
           "inconsistent_pixels", "phase_rate"]

log = logging.getLogger("scanner.motion")


@dataclass(frozen=True)
class PhaseGroup:
    """The phase frames of one fringe period: frame indices (projection order), shifts (rad) and
    the period (projector px); ``finest`` marks the group whose phase the codec outputs."""

    frame_idx: tuple[int, ...]
    shifts_rad: tuple[float, ...]
    period_px: float
    finest: bool = True


@dataclass(frozen=True)
class _GroupBasis:
    idx: np.ndarray  # (N,)
    lsq: np.ndarray  # (3, N) still least-squares rows
    u_perp: np.ndarray  # (N,) tau cos delta, projected off the still basis
    w_perp: np.ndarray
    uu: float
    uw: float
    ww: float
    Lu: np.ndarray  # (3,) L @ (tau cos delta)
    Lw: np.ndarray
    proj: np.ndarray  # (N, N) projector off the still basis
    mean_frame: float
    period_px: float
    #: (3, N) still least-squares rows of the early and the late half of the group (zero
    #: outside), and the time between their mean frames; None when a half cannot be solved
    halves: tuple[np.ndarray, np.ndarray, float] | None = None
    #: (3, N) still least-squares rows of the inner and the outer frames in time order (zero
    #: elsewhere); None when either set cannot be solved
    inner_outer: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def of(cls, g: PhaseGroup) -> _GroupBasis:
        idx = np.asarray(g.frame_idx, np.int64)
        d = np.asarray(g.shifts_rad, np.float64)
        if len(idx) < 4:
            raise ParameterError("motion: a phase group needs >= 4 frames to see a drift")
        D = np.stack([np.ones_like(d), np.cos(d), np.sin(d)], 1)
        L = np.linalg.pinv(D)
        Q = np.eye(len(d)) - D @ L
        tau = idx - idx.mean()
        u, w = tau * np.cos(d), tau * np.sin(d)
        up, wp = Q @ u, Q @ w
        # halves by shift: [0, pi) and [pi, 2 pi) (in projection order these are the early and
        # the late frames); used only when both are solvable and at least one frame apart
        dm = np.mod(d, 2 * math.pi)
        halves = None
        parts = []
        for sel in (np.flatnonzero(dm < math.pi - 1e-9), np.flatnonzero(dm >= math.pi - 1e-9)):
            if len(sel) < 3 or np.linalg.matrix_rank(D[sel]) < 3:
                break
            rows = np.zeros((3, len(idx)))
            rows[:, sel] = np.linalg.pinv(D[sel])
            parts.append((rows, float(idx[sel].mean())))
        if len(parts) == 2 and abs(parts[1][1] - parts[0][1]) >= 1.0:
            halves = (parts[0][0], parts[1][0], parts[1][1] - parts[0][1])
        io = None
        order = np.argsort(idx)
        q = len(idx) // 4
        sets = (order[q:len(idx) - q], np.concatenate([order[:q], order[len(idx) - q:]]))
        if q >= 1 and all(len(t) >= 3 and np.linalg.matrix_rank(D[t]) == 3 for t in sets):
            rows_io = []
            for t in sets:
                rows = np.zeros((3, len(idx)))
                rows[:, t] = np.linalg.pinv(D[t])
                rows_io.append(rows)
            io = (rows_io[0], rows_io[1])
        return cls(idx, L, up, wp, float(up @ up), float(up @ wp), float(wp @ wp), L @ u, L @ w, Q,
                   float(idx.mean()), float(g.period_px), halves, io)


def phase_rate(frames: np.ndarray, group: PhaseGroup, mask: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel phase drift ``omega`` (rad per frame), normalised residual ``rho`` and the
    still-fit bias ``dphi`` (rad) that ``omega`` causes, for one camera's ``frames`` (F, H, W)
    over ``mask`` (H, W; default all); (H, W) float32 each, NaN outside the mask."""
    b = _GroupBasis.of(group)
    return _phase_rate(frames, b, mask)


def _phase_rate(frames: np.ndarray, b: _GroupBasis, mask: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    H, W = frames.shape[1:]
    sel = np.flatnonzero(mask.ravel()) if mask is not None else np.arange(H * W)
    I = frames[b.idx].reshape(len(b.idx), -1)[:, sel].astype(np.float32)  # (N, M)
    A, c, s = (b.lsq.astype(np.float32) @ I)
    U = b.u_perp.astype(np.float32) @ I
    V = b.w_perp.astype(np.float32) @ I
    den = s * s * b.uu - 2 * s * c * b.uw + c * c * b.ww
    with np.errstate(divide="ignore", invalid="ignore"):
        om = (-s * U + c * V) / den
        # residual after the still fit and the drift term
        g = -s[None] * b.u_perp[:, None] + c[None] * b.w_perp[:, None]
        r = b.proj.astype(np.float32) @ I - om[None] * g
        n = len(b.idx)
        B = np.hypot(c, s)
        rho = np.sqrt(np.sum(r * r, 0) / max(n - 4, 1)) / B
        if b.halves is not None:
            # the half with shifts in [pi, 2 pi) minus the one in [0, pi), over their time
            # apart: for 50 %-duty binary fringes both halves see the same odd-harmonic phase
            # error (one sees the pattern shifted by pi), so this rate is unbiased where the
            # linearised one is not (0.0015 rad/frame on the head: 1.4 mm/s)
            e, l_, dt = b.halves
            ce, se = (e[1:].astype(np.float32) @ I)
            cl, sl = (l_[1:].astype(np.float32) @ I)
            dph = np.arctan2(cl * se - sl * ce, cl * ce + sl * se)  # wrap(phi_late - phi_early)
            om = (-dph / dt).astype(np.float32)
        # still-fit bias: (A, c, s) absorbed -omega L g, g = -s u + c w
        dc = -om * (-s * b.Lu[1] + c * b.Lw[1])
        ds = -om * (-s * b.Lu[2] + c * b.Lw[2])
        dphi = (c * ds - s * dc) / (B * B)
    out = [np.full(H * W, np.nan, np.float32) for _ in range(3)]
    for o, v in zip(out, (om, rho, dphi), strict=True):
        o[sel] = v
    _ = A
    return out[0].reshape(H, W), out[1].reshape(H, W), out[2].reshape(H, W)


def _smooth(img: np.ndarray, radius: int) -> np.ndarray:
    """NaN-aware box mean over (2 radius + 1)^2 px."""
    ok = np.isfinite(img)
    v = np.where(ok, img, 0).astype(np.float32)
    k = (2 * radius + 1, 2 * radius + 1)
    num = cv2.blur(v, k, borderType=cv2.BORDER_CONSTANT)
    den = cv2.blur(ok.astype(np.float32), k, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ok & (den > 0.2), num / den, np.nan).astype(np.float32)


def _inner_outer(frames: np.ndarray, b: _GroupBasis, mask: np.ndarray) -> np.ndarray | None:
    """Wrapped phase difference (rad) of the inner minus the outer frames (time order), (H, W)
    float32, NaN outside ``mask``; None when the group has no such split."""
    if b.inner_outer is None:
        return None
    H, W = frames.shape[1:]
    sel = np.flatnonzero(mask.ravel())
    I = frames[b.idx].reshape(len(b.idx), -1)[:, sel].astype(np.float32)
    ci, si = b.inner_outer[0][1:].astype(np.float32) @ I
    co, so = b.inner_outer[1][1:].astype(np.float32) @ I
    out = np.full(H * W, np.nan, np.float32)
    out[sel] = np.arctan2(si * co - ci * so, ci * co + si * so)
    return out.reshape(H, W)


def inconsistent_pixels(omega: np.ndarray, inner_outer: np.ndarray | None, *, rate_rad: float,
                        phase_rad: float, grow_px: int, small_px: int = 4, large_px: int = 18) -> np.ndarray:
    """(H, W) bool: pixels whose surface moved unlike its surroundings (module docstring):
    ``|box_small(x) - box_large(x)|`` of the phase rate ``omega`` (rad/frame) above
    ``rate_rad`` or of the inner/outer phase difference (rad) above ``phase_rad``, grown by
    ``grow_px`` (a square of 2 grow_px + 1); thresholds <= 0 switch a measure off."""
    bad = np.zeros(omega.shape, bool)
    for x, thr in ((omega, rate_rad), (inner_outer, phase_rad)):
        if x is None or thr <= 0:
            continue
        a = np.abs(_smooth(x, small_px) - _smooth(x, large_px))
        bad |= np.nan_to_num(a, nan=0.0) > thr
    if grow_px > 0 and bad.any():
        k = np.ones((2 * grow_px + 1, 2 * grow_px + 1), np.uint8)
        bad = cv2.dilate(bad.astype(np.uint8), k).astype(bool)
    return bad


@dataclass
class MotionEstimate:
    """Per-scan motion: translational ``velocity_mm_s`` (3,) in the left camera frame, its norm
    ``speed_mm_s``, ``pixels`` used, RMS fit residual of the depth rates ``residual_mm_s`` and
    ``dt_s`` (phase frames' mean time minus the reference instant)."""

    velocity_mm_s: np.ndarray
    speed_mm_s: float
    pixels: int
    residual_mm_s: float
    dt_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"velocity_mm_s": [round(float(v), 4) for v in self.velocity_mm_s],
                "speed_mm_s": round(self.speed_mm_s, 4), "pixels": self.pixels,
                "residual_mm_s": round(self.residual_mm_s, 4), "dt_s": round(self.dt_s, 6)}


def _normals_at(pts: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals at the flat pixel indices ``idx`` of the point map (central differences, as
    :func:`_normals`, but only where asked: a velocity fit needs a sample, not every pixel);
    returns (the indices whose normal is defined, their normals (n, 3))."""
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


def estimate_velocity(pts: np.ndarray, keep: np.ndarray, omega: np.ndarray, calib: StereoCalibration,
                      period_px: float, fps: float, dt_s: float = 0.0, max_points: int = 16000,
                      seed: int = 0) -> tuple[MotionEstimate | None, np.ndarray | None]:
    """Fit the translational velocity (see module docstring) to the left camera's point map
    ``pts`` (H, W, 3 mm), ``keep`` mask and phase rate ``omega`` (rad/frame); returns the
    estimate and ``dsdx`` (H, W) mm of ray distance per projector px (or (None, None) without a
    projector block or with fewer than 200 usable pixels)."""
    P = calib.projector
    if P is None:
        return None, None
    idx = np.flatnonzero((keep & np.isfinite(omega)).ravel())
    if len(idx) > max_points:  # sample first, then normals at the sample only
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_points, replace=False))
    idx, nn = _normals_at(pts, idx)
    if len(idx) < 200:
        return None, None
    X = pts.reshape(-1, 3)[idx].astype(np.float64)
    s = np.linalg.norm(X, axis=1)
    r = X / s[:, None]
    eps = 0.5  # mm along the ray
    rvec, _ = cv2.Rodrigues(np.asarray(P.R, np.float64))
    tv = np.asarray(P.T, np.float64).reshape(3, 1)
    K, D = np.asarray(P.K, np.float64), np.asarray(P.D, np.float64)
    a, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, tv, K, D)
    b, _ = cv2.projectPoints((X + eps * r).reshape(-1, 1, 3), rvec, tv, K, D)
    dxp = (b[:, 0, 0] - a[:, 0, 0]) / eps  # projector px per mm along the ray
    om = omega.reshape(-1)[idx].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        dsdt = om * fps * period_px / (2 * math.pi) / dxp  # mm/s along the ray
    cos_nr = np.einsum("ij,ij->i", nn, r)
    good = np.isfinite(dsdt) & (np.abs(cos_nr) > 0.3) & (np.abs(dxp) > 1e-3)
    y = (cos_nr * dsdt)[good]
    A = nn[good]
    if len(y) < 200:
        return None, None
    # robust fit: IRLS with Tukey-like trimming at 3 MAD
    wts = np.ones(len(y))
    v = np.zeros(3)
    for _ in range(6):
        sw = np.sqrt(wts)
        v = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)[0]
        res = y - A @ v
        mad = 1.4826 * np.median(np.abs(res - np.median(res))) + 1e-9
        wts = (np.abs(res) < 3 * mad).astype(np.float64)
    res = (y - A @ v)[wts > 0]
    est = MotionEstimate(v, float(np.linalg.norm(v)), int(np.count_nonzero(wts)),
                         float(np.sqrt(np.mean(res**2))) if len(res) else float("nan"), float(dt_s))
    return est, None


class MotionAnalyser:
    """Per-reconstructor motion analysis of one sequence (see module docstring).

    ``groups``: the codec's phase groups; ``n_frames``: frames in the sequence; ``fps``: frame
    rate (Hz); ``max_residual``: pixels whose normalised fit residual exceeds it are dropped (0:
    keep all); ``correct_phase``: remove the drift bias of the still fit; ``smooth_px``: radius of
    the box mean applied to the phase rate used for the correction (px); ``blink_rate_rad`` /
    ``blink_phase_rad`` / ``blink_grow_px``: :func:`inconsistent_pixels` (thresholds <= 0: off)."""

    def __init__(self, groups: list[PhaseGroup], n_frames: int, fps: float, max_residual: float,
                 correct_phase: bool, smooth_px: int = 4, blink_rate_rad: float = 0.0,
                 blink_phase_rad: float = 0.0, blink_grow_px: int = 2) -> None:
        fine = [g for g in groups if g.finest] or groups[:1]
        self.group = fine[0] if fine else None
        self.basis = _GroupBasis.of(self.group) if self.group is not None and len(self.group.frame_idx) >= 4 \
            else None
        self.fps = float(fps)
        self.max_residual = float(max_residual)
        self.correct_phase = bool(correct_phase)
        self.smooth_px = int(smooth_px)
        self.blink_rate_rad = float(blink_rate_rad)
        self.blink_phase_rad = float(blink_phase_rad)
        self.blink_grow_px = int(blink_grow_px)
        #: (H, W) bool of the last :meth:`per_pixel` call with ``inconsistency``: pixels that
        #: moved unlike their surroundings (the caller drops their points), else None
        self.last_inconsistent: np.ndarray | None = None
        #: phase frames' mean time relative to the reference instant (middle of the sequence), s
        mean = self.basis.mean_frame if self.basis is not None else (n_frames - 1) / 2.0
        self.dt_s = (mean - (n_frames - 1) / 2.0) / self.fps

    @property
    def available(self) -> bool:
        return self.basis is not None

    def per_pixel(self, frames: np.ndarray, phase: np.ndarray, inconsistency: bool = False
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(phase', omega, rho) for one camera: ``phase`` (unwrapped, NaN invalid) with the
        drift bias removed and untrustworthy pixels set to NaN; the smoothed phase rate
        (rad/frame) and the residual measure.  ``inconsistency``: also find the locally
        inconsistent pixels (:attr:`last_inconsistent`; their phase is left as it is: dropping
        them from the phase would open holes that the phase filter and the matching widen)."""
        assert self.basis is not None
        mask = np.isfinite(phase)
        om, rho, dphi = _phase_rate(frames, self.basis, mask)
        out = phase
        self.last_inconsistent = None
        if inconsistency and (self.blink_rate_rad > 0 or self.blink_phase_rad > 0):
            io = _inner_outer(frames, self.basis, mask) if self.blink_phase_rad > 0 else None
            k = frames.shape[2] / 640.0  # the radii are for a 640 px wide image; scale with the width
            # (a) needs the two-halves rate: the linearised one carries the binary fringes'
            # harmonics, a pattern that varies with the phase and reads as local motion
            rate = self.blink_rate_rad if self.basis.halves is not None else 0.0
            self.last_inconsistent = inconsistent_pixels(
                om, io, rate_rad=rate, phase_rad=self.blink_phase_rad,
                grow_px=max(0, round(self.blink_grow_px * k)), small_px=max(1, round(4 * k)),
                large_px=max(2, round(18 * k))) & mask
        if self.correct_phase:
            oms = _smooth(om, self.smooth_px)
            ratio = np.where(np.isfinite(om) & (np.abs(om) > 1e-6), dphi / np.where(om == 0, 1, om), 0)
            corr = np.nan_to_num(oms * ratio, nan=0.0)
            out = (phase + corr).astype(np.float32)
            om = oms
        if self.max_residual > 0:
            bad = np.isfinite(rho) & (rho > self.max_residual)
            out = np.where(bad, np.float32(np.nan), out).astype(np.float32)
        return out, om, rho


def compensate(pts: np.ndarray, keep: np.ndarray, velocity_mm_s: np.ndarray, dt_s: float) -> int:
    """Move each kept point of ``pts`` (H, W, 3 mm, in place) along its own ray to where a
    surface translating at ``velocity_mm_s`` was ``dt_s`` earlier (``ds = -(n . v) / (n . r) dt``;
    the pixel keeps its point).  Points whose normal is undefined or grazing (|n . r| < 0.3) are
    left; returns the number moved."""
    if dt_s == 0 or not np.any(velocity_mm_s):
        return 0
    idx, nn = _normals_at(pts, np.flatnonzero(keep.ravel()))
    yy, xx = np.divmod(idx, pts.shape[1])
    X = pts[yy, xx].astype(np.float64)
    s = np.linalg.norm(X, axis=1)
    r = X / s[:, None]
    cos_nr = np.einsum("ij,ij->i", nn, r)
    ok = np.abs(cos_nr) > 0.3
    ds = np.zeros(len(X))
    ds[ok] = -(nn[ok] @ np.asarray(velocity_mm_s, np.float64)) / cos_nr[ok] * dt_s
    # normals from the map before any point moved (as the whole-map version did)
    pts[yy, xx] = (X + ds[:, None] * r).astype(np.float32)
    return int(np.count_nonzero(ok))
