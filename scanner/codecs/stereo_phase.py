"""The ``stereo-phase`` codec: N phase frames, no Gray code; the fringe order from the stereo geometry.

Each camera decodes only the wrapped phase ``phi = 2 pi x / P (mod 2 pi)`` of its N phase
frames (``x = column + 0.5 - phase_origin_px``, projector px; ``P = coding.period_px``).  The
order is resolved in :meth:`StereoPhaseCodec.stereo_unwrap`, which
:class:`scanner.reconstruct.Reconstructor` calls with both cameras' decodes and the calibration
(SLMaster's "MultiViewStereoGeometry" idea): for a pixel of one camera,

1. every order ``k`` gives a projector coordinate ``x_k = P (phi / 2 pi + k) + origin``; the
   pixel's ray meets the projector column ``x_k`` (calibrated projector model,
   ``calibration.projector``) at one depth; only the candidates whose depth lies in the
   working range ``coding.z_range_mm`` (rectified depth, mm) are kept;
2. each kept candidate is projected into the **other** camera, whose wrapped phase there must
   equal ``phi`` (same projector column) within ``coding.tolerance_rad``;
3. exactly one consistent candidate: ``Phi = phi + 2 pi k``; none (occlusion, a surface outside
   the range seen by one camera only) or several (ambiguous): the pixel is dropped
   (:data:`~scanner.codecs.base.FLAG_ORDER`).

Both cameras are unwrapped this way (each checked against the other), then the normal stereo
matcher, triangulation and clean-up run unchanged.

**Uniqueness constraint.**  When the projector sits midway between the cameras (the simulated
rig: exactly), a change of order by one moves the predicted point in the other camera by two of
its fringe periods, so the other camera's phase agrees for *every* candidate and only the depth
range separates them: the range must span less than one fringe period of projector disparity,
``f_p (b / 2) (1 / z_min - 1 / z_max) < P`` (``f_p`` projector focal length px, ``b / 2`` the
camera-projector baseline).  The default, ``P`` = 64 px and 280-480 mm, spans 60 px on the
default rig (``f_p`` 1350 px, 30 mm) - the whole head at 350 mm fits.  A surface outside the
range is aliased into it by whole periods unless the other camera's check rejects it (it does
only where the rig is not symmetric, or where the views differ), so keep the background out of
the working volume.  On an asymmetric rig the check also resolves candidates inside the range.

Default: 6 steps of 8-bit **sine** fringes: at a 64 px period the projector defocus leaves a
binary stripe far from a sinusoid (its 5th and 7th harmonics, which 6 steps alias onto the
fundamental, reach about 12 % of it); ``fringe: "binary"`` is accepted.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from scanner.calib import StereoCalibration
from scanner.codecs import register_codec
from scanner.codecs._phase import FRINGES, frame_image, phase_fit, phase_lsq, step_shifts
from scanner.codecs.base import FLAG_ORDER, Codec, Fail, check_frame_list
from scanner.decode import FLAG_LOW_MODULATION, FLAG_SATURATED, FLAG_SHADOW, DecodeResult
from scanner.errors import CalibrationError, CaptureFormatError
from scanner.motion import PhaseGroup
from scanner.patterns import Sequence
from scanner.stereo.rectify import Rectification, rig_key

__all__ = [
    "CODING_TYPE",
    "DEFAULT_PERIOD_PX",
    "DEFAULT_STEPS",
    "DEFAULT_Z_RANGE_MM",
    "StereoPhaseCodec",
    "StereoPhasePlan",
    "stereo_phase_sequence",
]

log = logging.getLogger("scanner.codecs.stereo_phase")

TWO_PI = 2.0 * math.pi
CODING_TYPE = "stereo-phase"
DEFAULT_PERIOD_PX = 64.0
DEFAULT_STEPS = 6
DEFAULT_Z_RANGE_MM = (280.0, 480.0)
DEFAULT_TOLERANCE_RAD = 0.6
FRAME_KINDS = ("phase", "white", "black")
#: depth samples per ray of the projector-coordinate table (piecewise linear in disparity)
N_SAMPLES = 9


def _num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class StereoPhasePlan:
    """Decode plan: phase frame indices and least-squares rows, white / black (-1: none), the
    working range (mm) and the order tolerance (rad)."""

    n_frames: int
    period_px: float
    phase_origin_px: float
    idx: np.ndarray
    lsq: np.ndarray
    white_idx: int
    black_idx: int
    z_range_mm: tuple[float, float]
    tolerance_rad: float


def stereo_phase_sequence(
    width: int = 1280,
    height: int = 800,
    *,
    period_px: float = DEFAULT_PERIOD_PX,
    steps: int = DEFAULT_STEPS,
    fringe: str = "sine",
    z_range_mm: tuple[float, float] = DEFAULT_Z_RANGE_MM,
    white_black: bool = False,
    phase_origin_px: float = 0.0,
    tolerance_rad: float = DEFAULT_TOLERANCE_RAD,
) -> Sequence:
    """A validated ``stereo-phase`` sequence: (white, black,) then ``steps`` phase frames with
    shifts ``2 pi n / steps``; images ``NNN.png`` in projection order."""
    frames: list[dict[str, Any]] = [{"kind": "white"}, {"kind": "black"}] if white_black else []
    frames += [{"kind": "phase", "step": n, "shift_rad": TWO_PI * n / steps} for n in range(steps)]
    for i, f in enumerate(frames):
        f["image"] = f"{i:03d}.png"
    return Sequence.from_dict(
        {
            "format": "sl-sequence",
            "version": 1,
            "projector": {"width": width, "height": height},
            "coding": {
                "type": CODING_TYPE,
                "axis": "x",
                "period_px": float(period_px),
                "steps": steps,
                "phase_origin_px": float(phase_origin_px),
                "fringe": fringe,
                "z_range_mm": [float(z) for z in z_range_mm],
                "tolerance_rad": float(tolerance_rad),
            },
            "frames": frames,
        }
    )


def _plan_fail(msg: str) -> CaptureFormatError:
    return CaptureFormatError(f"sequence: {msg}")


# -- geometry tables (per rig, range and camera), cached ----------------------------------------

_tables: OrderedDict[tuple[Any, ...], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
_tables_lock = threading.Lock()
_TABLES_KEPT = 4


def _right_rect_coords(calib: StereoCalibration, rect: Rectification) -> tuple[np.ndarray, np.ndarray]:
    W, H = calib.image_size
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    P = np.array([[rect.f, 0, rect.cx2], [0, rect.f, rect.cy], [0, 0, 1]], np.float64)
    out = cv2.undistortPoints(
        np.stack([uu, vv], -1).reshape(-1, 1, 2),
        calib.K2,
        calib.D2,
        None,
        rect.R2,
        P,
        (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9),
    )
    out = out.reshape(H, W, 2)
    return np.ascontiguousarray(out[..., 0]), np.ascontiguousarray(out[..., 1])


def _tables_for(
    calib: StereoCalibration, rect: Rectification, z_range: tuple[float, float], cam: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(u_rect, v_rect, d_samples, x_proj)`` of camera ``cam``: each pixel's rectified
    position, the disparities sampled over the range (descending depth: ``N_SAMPLES``) and the
    projector coordinate ``x`` (px, ``u + 0.5``) its ray meets at each, ``(N_SAMPLES, H, W)``."""
    key = (rig_key(calib), z_range, cam)
    with _tables_lock:
        hit = _tables.get(key)
        if hit is not None:
            _tables.move_to_end(key)
            return hit
    prj = calib.projector
    assert prj is not None
    if cam == "left":
        us, vs = rect.left_u, rect.left_v
    else:
        us, vs = _right_rect_coords(calib, rect)
    d_lo, d_hi = rect.disparity_range(z_range[0], z_range[1])
    ds = np.linspace(d_lo, d_hi, N_SAMPLES)
    H, W = us.shape
    xp = np.empty((N_SAMPLES, H, W), np.float32)
    rvec = cv2.Rodrigues(np.asarray(prj.R, np.float64))[0]
    B = rect.baseline_mm
    xl = (us - rect.cx1) if cam == "left" else (us - rect.cx2)
    for j, d in enumerate(ds):
        xr = xl if cam == "left" else xl + d  # rectified-left x of the point
        Xr = np.stack([xr * B / d, (vs - rect.cy) * B / d, np.full_like(us, rect.f * B / d)], -1)
        Xl = Xr.reshape(-1, 3) @ rect.R1  # R1^T X (row vectors): rectified -> left camera frame
        uv, _ = cv2.projectPoints(
            Xl.reshape(-1, 1, 3), rvec, np.asarray(prj.T, np.float64).reshape(3, 1), prj.K, prj.D
        )
        xp[j] = (uv.reshape(H, W, 2)[..., 0] + 0.5).astype(np.float32)
    out = (us, vs, ds, xp)
    with _tables_lock:
        _tables[key] = out
        while len(_tables) > _TABLES_KEPT:
            _tables.popitem(last=False)
    return out


def _rectified_cs(d: DecodeResult, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """(H_r, W_r, 3) float32: cos phi, sin phi and validity of ``d``'s wrapped phase resampled
    onto a rectified grid (bilinear; validity < 1 near invalid pixels)."""
    ok = np.isfinite(d.phase)
    ph = np.where(ok, d.phase, 0.0)
    img = np.stack([np.where(ok, np.cos(ph), 0), np.where(ok, np.sin(ph), 0), ok], -1).astype(np.float32)
    return cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _unwrap_one(
    src: DecodeResult,
    other_rect: np.ndarray,
    tables: tuple[np.ndarray, ...],
    rect: Rectification,
    plan: StereoPhasePlan,
    cam: str,
) -> DecodeResult:
    us, vs, ds, xp = tables
    phi = src.phase.astype(np.float64)
    ok = np.isfinite(phi)
    P, origin = plan.period_px, plan.phase_origin_px
    xmin = np.min(xp, axis=0).astype(np.float64)
    xmax = np.max(xp, axis=0).astype(np.float64)
    base = np.where(ok, phi, 0.0) / TWO_PI
    k0 = np.ceil((xmin - origin) / P - base)
    n_cand = np.where(ok, np.floor((xmax - origin) / P - base) - k0 + 1, 0).astype(np.int64)
    kmax = int(n_cand.max()) if n_cand.size else 0
    n_ok = np.zeros(phi.shape, np.int32)
    k_ok = np.zeros(phi.shape, np.float64)
    for off in range(kmax):
        k = k0 + off
        live = ok & (off < n_cand)
        xk = P * (base + k) + origin
        d = np.full(phi.shape, np.nan)
        for j in range(len(ds) - 1):  # piecewise-linear inverse of x_proj(d)
            a, b = xp[j].astype(np.float64), xp[j + 1].astype(np.float64)
            t = (xk - a) / np.where(b != a, b - a, np.nan)
            inside = live & np.isnan(d) & (t >= 0) & (t <= 1)
            d = np.where(inside, ds[j] + t * (ds[j + 1] - ds[j]), d)
        if cam == "left":  # other camera's rectified x: u2 = (u1 - cx1) - d + cx2
            uo = us - rect.cx1 - d + rect.cx2
        else:
            uo = us - rect.cx2 + d + rect.cx1
        good = live & np.isfinite(d)
        mx = np.where(good, uo, -10.0).astype(np.float32)
        my = np.where(good, vs, -10.0).astype(np.float32)
        smp = cv2.remap(other_rect, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        c, s, val = smp[..., 0], smp[..., 1], smp[..., 2]
        cp, sp = np.cos(phi), np.sin(phi)
        resid = np.abs(np.arctan2(s * cp - c * sp, c * cp + s * sp))
        hit = good & (val > 0.99) & (resid < plan.tolerance_rad)
        n_ok += hit
        k_ok = np.where(hit, k, k_ok)
    unique = ok & (n_ok == 1)
    flags = src.flags.copy()
    flags[ok & ~unique] |= FLAG_ORDER
    phase = np.where(unique, phi + TWO_PI * k_ok, np.nan).astype(np.float32)
    return DecodeResult(phase, src.modulation, src.intensity, flags)


@register_codec
class StereoPhaseCodec(Codec):
    """N-step phase shifting whose order the stereo geometry resolves (see the module docstring)."""

    type = CODING_TYPE
    frame_kinds = FRAME_KINDS

    def validate(self, doc: dict[str, Any], fail: Fail) -> dict[str, Any]:
        c = doc["coding"]
        if c.get("axis", "x") != "x":
            raise fail("coding.axis must be 'x' (vertical stripes along the baseline)")
        if not (_num(c.get("period_px")) and c["period_px"] > 2):
            raise fail(f"coding.period_px={c.get('period_px')!r} must be a number > 2")
        steps = c.get("steps")
        if not isinstance(steps, int) or isinstance(steps, bool) or not (3 <= steps <= 64):
            raise fail(f"coding.steps={steps!r} must be an integer in [3, 64]")
        if not _num(c.get("phase_origin_px", 0.0)):
            raise fail("coding.phase_origin_px must be a finite number")
        if c.get("fringe", "sine") not in FRINGES:
            raise fail(f"coding.fringe {c.get('fringe')!r} is unknown (known: {', '.join(FRINGES)})")
        zr = c.get("z_range_mm", list(DEFAULT_Z_RANGE_MM))
        if not (isinstance(zr, list) and len(zr) == 2 and all(_num(z) for z in zr) and 0 < zr[0] < zr[1]):
            raise fail(f"coding.z_range_mm={zr!r} must be [z_min, z_max] mm with 0 < z_min < z_max")
        tol = c.get("tolerance_rad", DEFAULT_TOLERANCE_RAD)
        if not (_num(tol) and 0 < tol < math.pi):
            raise fail(f"coding.tolerance_rad={tol!r} must be in (0, pi)")
        frames = check_frame_list(doc, self.frame_kinds, fail)
        for i, f in enumerate(frames):
            if f["kind"] == "phase" and int(f.get("steps", steps)) != steps:
                raise fail(f"frames[{i}].steps disagrees with coding.steps")
        step_shifts(frames, steps, fail)
        return c

    def render_frame(self, seq: Sequence, index: int) -> np.ndarray:
        return frame_image(seq, index, float(seq.coding["period_px"]), "sine")

    def plan(self, seq: Sequence) -> StereoPhasePlan:
        c = seq.coding
        steps = int(c["steps"])
        st = step_shifts(seq.frames, steps, _plan_fail)
        idx = np.array([st[n][0] for n in range(steps)], np.int64)
        lsq = phase_lsq(np.array([st[n][1] for n in range(steps)]))
        white = next((i for i, f in enumerate(seq.frames) if f["kind"] == "white"), -1)
        black = next((i for i, f in enumerate(seq.frames) if f["kind"] == "black"), -1)
        zr = c.get("z_range_mm", list(DEFAULT_Z_RANGE_MM))
        return StereoPhasePlan(
            len(seq),
            float(c["period_px"]),
            float(c.get("phase_origin_px", 0.0)),
            idx,
            lsq,
            white,
            black,
            (float(zr[0]), float(zr[1])),
            float(c.get("tolerance_rad", DEFAULT_TOLERANCE_RAD)),
        )

    def phase_groups(self, seq: Sequence) -> list[PhaseGroup]:
        plan = self.plan(seq)
        shifts = tuple(
            float(seq.frames[int(i)].get("shift_rad", TWO_PI * n / len(plan.idx)))
            for n, i in enumerate(plan.idx)
        )
        return [PhaseGroup(tuple(int(i) for i in plan.idx), shifts, plan.period_px, True)]

    def decode(
        self,
        frames: np.ndarray,
        plan: Any,
        *,
        bit_depth: int = 10,
        min_contrast_dn: float = 8.0,
        min_modulation_dn: float = 4.0,
        min_modulation_ratio: float = 0.05,
        reject_saturated: bool = True,
    ) -> DecodeResult:
        """One camera's **wrapped** phase ``phi`` in [0, 2 pi) (NaN where invalid); the order
        comes from :meth:`stereo_unwrap`."""
        full = float((1 << bit_depth) - 1)
        fit = phase_fit(frames, plan.idx, plan.lsq)
        flags = np.zeros(frames.shape[1:], np.uint8)
        if plan.white_idx >= 0 and plan.black_idx >= 0:
            contrast = frames[plan.white_idx].astype(np.float32) - frames[plan.black_idx].astype(np.float32)
            intensity = frames[plan.white_idx].astype(np.float32) / full
        else:
            contrast = 2.0 * fit.B
            intensity = (fit.A + fit.B) / full
        flags[contrast < min_contrast_dn] |= FLAG_SHADOW
        flags[(min_modulation_dn > fit.B) | (min_modulation_ratio * fit.A > fit.B)] |= FLAG_LOW_MODULATION
        if reject_saturated:
            flags[fit.vmax >= full] |= FLAG_SATURATED
        phase = np.where(flags == 0, fit.phi, np.nan).astype(np.float32)
        return DecodeResult(
            phase, fit.B.astype(np.float32), np.clip(intensity, 0, None).astype(np.float32), flags
        )

    def stereo_unwrap(
        self,
        left: DecodeResult,
        right: DecodeResult,
        rect: Rectification,
        calibration: StereoCalibration,
        plan: Any,
    ) -> tuple[DecodeResult, DecodeResult]:
        """Unwrap both cameras' wrapped phases by the stereo geometry (module docstring);
        :class:`CalibrationError` without a projector block."""
        if calibration.projector is None:
            raise CalibrationError(
                "the stereo-phase coding needs a calibration with a projector block "
                "(its fringe order is found through the projector model)"
            )
        left_rect = _rectified_cs(left, rect.left_map_x, rect.left_map_y)
        right_rect = _rectified_cs(right, rect.right_map_x, rect.right_map_y)
        tl = _tables_for(calibration, rect, plan.z_range_mm, "left")
        tr = _tables_for(calibration, rect, plan.z_range_mm, "right")
        ul = _unwrap_one(left, right_rect, tl, rect, plan, "left")
        ur = _unwrap_one(right, left_rect, tr, rect, plan, "right")
        return ul, ur
