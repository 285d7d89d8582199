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

**Fine set** (``coding.fine_period_px``, the shipped default): the order period ``P`` (64 px)
is only a carrier of the order; the precision comes from ``fine_steps`` frames of a fine period
``P_f`` (16 px, ``P / P_f`` an integer).  One least-squares fit of all phase frames with one
mean level gives the coarse position ``x_c`` (2 frames of ``P`` at shifts 0 and pi / 2 suffice
with the shared mean) and the fine one ``x_f``; the fine period holding ``x_c`` is taken,
``x = x_f + P_f m``, ``m = round((x_c - x_f) / P_f) mod (P / P_f)``, and the pixel is dropped
(FLAG_ORDER) where ``x_c`` lies more than ``fine_tolerance`` fine periods from ``x``.  The
stereo check above then runs on ``2 pi x / P``, and the output phase is ``2 pi x / P_f`` (plus
the order).  Shipped: 2 coarse **sine** frames (a binary stripe of 64 px keeps strong odd
harmonics through the projector's defocus, which 2 frames cannot separate) around 4 fine
**binary** frames (``fine_fringe``: at 16 px the defocus leaves the stripe near a sinusoid, and
its fundamental is 4 / pi of a sine's), 6 frames in all, the fine ones in the middle.

Without a fine set: ``steps`` (>= 3) frames of ``P``, sine by default (at 64 px a binary
stripe's 5th and 7th harmonics, which 6 steps alias onto the fundamental, reach about 12 % of
it); ``fringe: "binary"`` is accepted.  Its precision is that of a 64 px period (4 x the
default's position noise).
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
from scanner.codecs._phase import (
    FRINGES,
    PhaseFit,
    frame_image,
    fringe_row,
    phase_fit,
    phase_lsq,
    step_shifts,
)
from scanner.codecs.base import FLAG_ORDER, Codec, Fail, check_frame_list
from scanner.decode import FLAG_LOW_MODULATION, FLAG_SATURATED, FLAG_SHADOW, DecodeResult
from scanner.errors import CalibrationError, CaptureFormatError
from scanner.motion import PhaseGroup
from scanner.patterns import Sequence
from scanner.stereo.rectify import Rectification, rig_key

__all__ = [
    "CODING_TYPE",
    "DEFAULT_FINE_PERIOD_PX",
    "DEFAULT_FINE_STEPS",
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
DEFAULT_STEPS = 2
DEFAULT_FINE_PERIOD_PX = 16.0
DEFAULT_FINE_STEPS = 4
DEFAULT_Z_RANGE_MM = (280.0, 480.0)
DEFAULT_TOLERANCE_RAD = 0.6
FRAME_KINDS = ("phase", "white", "black")
#: depth samples per ray of the projector-coordinate table (piecewise linear in disparity)
N_SAMPLES = 9
#: least validity of the other camera's bilinear sample for a candidate to count (1: all four
#: neighbouring pixels valid).  The check compares wrapped phases (scale-free), so a partial
#: sample next to the other camera's silhouette checks as well as a whole one; 0.99 dropped a
#: ring of 1.4 % of the head's pixels along every edge (completeness 96.3 %), 0.6 keeps them
MIN_OTHER_VALID = 0.6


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
    #: the period whose order the stereo geometry resolves (px): ``coding.period_px``; the
    #: output phase is at ``period_px``, which is the fine period when a fine set exists
    order_period_px: float = 0.0
    #: fine set (``coding.fine_period_px``): its frame indices; the joint fit's rows (5, N
    #: over ``idx_all``: A, Bc cos, Bc sin, Bf cos, Bf sin); a fine order further than
    #: ``fine_tolerance`` fine periods from the coarse position is FLAG_ORDER
    fine_idx: np.ndarray | None = None
    idx_all: np.ndarray | None = None
    lsq_all: np.ndarray | None = None
    fine_tolerance: float = 0.25


def _joint_lsq(coarse: np.ndarray, fine: np.ndarray) -> np.ndarray:
    """(5, Nc + Nf) least-squares rows of ``(A, Bc cos phic, Bc sin phic, Bf cos phif, Bf sin
    phif)`` from the coarse frames (shifts ``coarse``) then the fine ones (``fine``), one mean
    level ``A`` shared (the same fringe amplitude, any period); CaptureFormatError when the
    shifts cannot resolve both phases."""
    rows = [[1.0, math.cos(d), math.sin(d), 0.0, 0.0] for d in coarse]
    rows += [[1.0, 0.0, 0.0, math.cos(d), math.sin(d)] for d in fine]
    design = np.asarray(rows, np.float64)
    if np.linalg.matrix_rank(design) < 5:
        raise CaptureFormatError(
            f"sequence: phase shifts {np.round(coarse, 4).tolist()} (coarse) and "
            f"{np.round(fine, 4).tolist()} (fine) rad cannot resolve both phases "
            "(need 2 independent shifts in each set)"
        )
    return np.ascontiguousarray(np.linalg.pinv(design))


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
    fine_period_px: float | None = DEFAULT_FINE_PERIOD_PX,
    fine_steps: int = DEFAULT_FINE_STEPS,
    fine_fringe: str = "binary",
) -> Sequence:
    """A validated ``stereo-phase`` sequence: (white, black,) then the phase frames; images
    ``NNN.png`` in projection order.  Without a fine set (``fine_period_px`` None): ``steps``
    frames of ``period_px`` with shifts ``2 pi n / steps``.  With one (the default: 2 coarse
    sine frames of 64 px, 4 fine binary frames of 16 px, ``fine_fringe``): the first coarse
    frame, the ``fine_steps`` fine frames (shifts ``2 pi n / fine_steps``), then the other
    coarse frames (shifts ``pi n / 2`` for 2 steps, else ``2 pi n / steps``), so the fine
    frames, whose mean instant the cloud states, sit in the middle of the sequence."""
    frames: list[dict[str, Any]] = [{"kind": "white"}, {"kind": "black"}] if white_black else []
    if fine_period_px is None:
        frames += [{"kind": "phase", "step": n, "shift_rad": TWO_PI * n / steps} for n in range(steps)]
    else:
        cs = [(math.pi / 2 if steps == 2 else TWO_PI / steps) * n for n in range(steps)]
        coarse = [{"kind": "phase", "step": n, "shift_rad": cs[n]} for n in range(steps)]
        fine = [{"kind": "phase", "set": "fine", "step": n, "steps": fine_steps,
                 "shift_rad": TWO_PI * n / fine_steps} for n in range(fine_steps)]
        frames += [coarse[0], *fine, *coarse[1:]]
    for i, f in enumerate(frames):
        f["image"] = f"{i:03d}.png"
    coding: dict[str, Any] = {
        "type": CODING_TYPE,
        "axis": "x",
        "period_px": float(period_px),
        "steps": steps,
        "phase_origin_px": float(phase_origin_px),
        "fringe": fringe,
        "z_range_mm": [float(z) for z in z_range_mm],
        "tolerance_rad": float(tolerance_rad),
    }
    if fine_period_px is not None:
        coding["fine_period_px"] = float(fine_period_px)
        coding["fine_steps"] = int(fine_steps)
        coding["fine_fringe"] = fine_fringe
    return Sequence.from_dict(
        {
            "format": "sl-sequence",
            "version": 1,
            "projector": {"width": width, "height": height},
            "coding": coding,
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
    P, origin = plan.order_period_px, plan.phase_origin_px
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
        hit = good & (val > MIN_OTHER_VALID) & (resid < plan.tolerance_rad)
        n_ok += hit
        k_ok = np.where(hit, k, k_ok)
    unique = ok & (n_ok == 1)
    flags = src.flags.copy()
    flags[ok & ~unique] |= FLAG_ORDER
    # the output phase is at the output period (the fine one, when the sequence has a fine set)
    phase = np.where(unique, (phi + TWO_PI * k_ok) * (P / plan.period_px), np.nan).astype(np.float32)
    return DecodeResult(phase, src.modulation, src.intensity, flags)


def _fine_fit(frames: np.ndarray, plan: StereoPhasePlan) -> tuple[PhaseFit, np.ndarray]:
    """The joint fit of the coarse and fine frames (one mean level): the fine position ``xf``
    in [0, Pf) placed in the coarse period by the coarse position ``xc``, ``x = xf + Pf m`` with
    ``m = round((xc - xf) / Pf) mod (P / Pf)``, as a wrapped phase ``2 pi x / P``; modulation
    the smaller of the two sets' (the fine one's sets the precision, the coarse one's the order).
    Returns the fit and the pixels whose coarse position is further than ``fine_tolerance`` fine
    periods from ``x`` (the order is not trusted: FLAG_ORDER)."""
    assert plan.idx_all is not None and plan.lsq_all is not None
    H, W = frames.shape[1:]
    acc = np.zeros((5, H, W), np.float32)
    vmax = np.zeros((H, W), frames.dtype)
    for j, fi in enumerate(plan.idx_all):
        img = frames[int(fi)]
        f32 = img.astype(np.float32)
        for r in range(5):
            acc[r] += np.float32(plan.lsq_all[r, j]) * f32
        np.maximum(vmax, img, out=vmax)
    P, Pf = plan.order_period_px, plan.period_px
    xc = np.mod(np.arctan2(acc[2], acc[1]), TWO_PI) * np.float32(P / TWO_PI)
    xf = np.mod(np.arctan2(acc[4], acc[3]), TWO_PI) * np.float32(Pf / TWO_PI)
    ratio = round(P / Pf)
    m = np.mod(np.round((xc - xf) / np.float32(Pf)), ratio)
    x = xf + np.float32(Pf) * m
    d = np.abs(np.mod(xc - x + P / 2, P) - P / 2)
    phi = np.mod(x * np.float32(TWO_PI / P), np.float32(TWO_PI)).astype(np.float32)
    phi[phi >= np.float32(TWO_PI)] = 0.0
    B = np.minimum(np.hypot(acc[1], acc[2]), np.hypot(acc[3], acc[4]))
    return PhaseFit(phi, B, acc[0], vmax), d > plan.fine_tolerance * Pf


@register_codec
class StereoPhaseCodec(Codec):
    """N-step phase shifting whose order the stereo geometry resolves (see the module docstring)."""

    #: the 4-step fine phase is ~1.6 x noisier per pixel than the default 8-step set's: at the
    #: default gate (0.04 px) the phase filter fell back to its 3-mean over much of the face
    #: (head at 350 mm: RMS 0.065 mm, median 0.026; at 2 x: 0.058, 0.021)
    smooth_gate_scale = 2.0

    type = CODING_TYPE
    frame_kinds = FRAME_KINDS

    def validate(self, doc: dict[str, Any], fail: Fail) -> dict[str, Any]:
        c = doc["coding"]
        if c.get("axis", "x") != "x":
            raise fail("coding.axis must be 'x' (vertical stripes along the baseline)")
        if not (_num(c.get("period_px")) and c["period_px"] > 2):
            raise fail(f"coding.period_px={c.get('period_px')!r} must be a number > 2")
        fine = c.get("fine_period_px")
        steps = c.get("steps")
        lo = 2 if fine is not None else 3
        if not isinstance(steps, int) or isinstance(steps, bool) or not (lo <= steps <= 64):
            raise fail(f"coding.steps={steps!r} must be an integer in [{lo}, 64]")
        if fine is not None:
            if not (_num(fine) and fine > 2):
                raise fail(f"coding.fine_period_px={fine!r} must be a number > 2")
            ratio = float(c["period_px"]) / float(fine)
            if not (ratio >= 2 and abs(ratio - round(ratio)) < 1e-9):
                raise fail(f"coding.period_px / fine_period_px = {ratio:g} must be an integer >= 2")
            fs = c.get("fine_steps")
            if not isinstance(fs, int) or isinstance(fs, bool) or not (2 <= fs <= 64):
                raise fail(f"coding.fine_steps={fs!r} must be an integer in [2, 64]")
            if c.get("fine_fringe", c.get("fringe", "sine")) not in FRINGES:
                raise fail(f"coding.fine_fringe {c.get('fine_fringe')!r} is unknown "
                           f"(known: {', '.join(FRINGES)})")
            ft = c.get("fine_tolerance", 0.25)
            if not (_num(ft) and 0 < ft < 0.5):
                raise fail(f"coding.fine_tolerance={ft!r} must be in (0, 0.5) fine periods")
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
            if f["kind"] != "phase":
                continue
            s = f.get("set")
            if s not in (None, "fine") or (s == "fine" and fine is None):
                raise fail(f"frames[{i}].set {s!r} must be absent (coarse) or 'fine' "
                           "(with coding.fine_period_px)")
            want = c.get("fine_steps") if s == "fine" else steps
            if int(f.get("steps", want)) != want:
                raise fail(f"frames[{i}].steps disagrees with coding.{'fine_steps' if s else 'steps'}")
        if fine is None:
            step_shifts(frames, steps, fail)
        else:
            cs = step_shifts(frames, steps, fail, set=None)
            fs_ = step_shifts(frames, int(c["fine_steps"]), fail, set="fine")
            try:
                _joint_lsq(np.array([cs[n][1] for n in range(steps)]),
                           np.array([fs_[n][1] for n in range(int(c["fine_steps"]))]))
            except CaptureFormatError as exc:
                raise fail(str(exc).removeprefix("sequence: ")) from None
        return c

    def render_frame(self, seq: Sequence, index: int) -> np.ndarray:
        f = seq.frames[index]
        c = seq.coding
        if f.get("kind") == "phase" and f.get("set") == "fine":
            w, h = seq.projector_size
            shift = float(f.get("shift_rad", TWO_PI * int(f["step"]) / int(c["fine_steps"])))
            row = fringe_row(w, float(c["fine_period_px"]), shift, float(c.get("phase_origin_px", 0.0)),
                             str(c.get("fine_fringe", c.get("fringe", "sine"))))
            return np.ascontiguousarray(np.broadcast_to(row, (h, w)))
        return frame_image(seq, index, float(seq.coding["period_px"]), "sine")

    def plan(self, seq: Sequence) -> StereoPhasePlan:
        c = seq.coding
        steps = int(c["steps"])
        fine = c.get("fine_period_px")
        white = next((i for i, f in enumerate(seq.frames) if f["kind"] == "white"), -1)
        black = next((i for i, f in enumerate(seq.frames) if f["kind"] == "black"), -1)
        zr = c.get("z_range_mm", list(DEFAULT_Z_RANGE_MM))
        common = dict(white_idx=white, black_idx=black, z_range_mm=(float(zr[0]), float(zr[1])),
                      tolerance_rad=float(c.get("tolerance_rad", DEFAULT_TOLERANCE_RAD)),
                      order_period_px=float(c["period_px"]), n_frames=len(seq),
                      phase_origin_px=float(c.get("phase_origin_px", 0.0)))
        if fine is None:
            st = step_shifts(seq.frames, steps, _plan_fail)
            idx = np.array([st[n][0] for n in range(steps)], np.int64)
            lsq = phase_lsq(np.array([st[n][1] for n in range(steps)]))
            return StereoPhasePlan(period_px=float(c["period_px"]), idx=idx, lsq=lsq, **common)
        nf = int(c["fine_steps"])
        st = step_shifts(seq.frames, steps, _plan_fail, set=None)
        sf = step_shifts(seq.frames, nf, _plan_fail, set="fine")
        idx = np.array([st[n][0] for n in range(steps)], np.int64)
        fidx = np.array([sf[n][0] for n in range(nf)], np.int64)
        shifts_c = np.array([st[n][1] for n in range(steps)])
        shifts_f = np.array([sf[n][1] for n in range(nf)])
        lsq_all = _joint_lsq(shifts_c, shifts_f)
        return StereoPhasePlan(period_px=float(fine), idx=idx, lsq=lsq_all[:3, :steps], fine_idx=fidx,
                               idx_all=np.concatenate([idx, fidx]), lsq_all=lsq_all,
                               fine_tolerance=float(c.get("fine_tolerance", 0.25)), **common)

    def phase_groups(self, seq: Sequence) -> list[PhaseGroup]:
        plan = self.plan(seq)
        shifts = tuple(
            float(seq.frames[int(i)].get("shift_rad", TWO_PI * n / len(plan.idx)))
            for n, i in enumerate(plan.idx)
        )
        coarse = PhaseGroup(tuple(int(i) for i in plan.idx), shifts, plan.order_period_px,
                            plan.fine_idx is None)
        if plan.fine_idx is None:
            return [coarse]
        nf = len(plan.fine_idx)
        fshifts = tuple(float(seq.frames[int(i)].get("shift_rad", TWO_PI * n / nf))
                        for n, i in enumerate(plan.fine_idx))
        # the output is the fine set's position (the coarse frames only pick its order)
        return [coarse, PhaseGroup(tuple(int(i) for i in plan.fine_idx), fshifts, plan.period_px, True)]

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
        """One camera's **wrapped** phase ``phi`` in [0, 2 pi) of the order period
        (``coding.period_px``; NaN where invalid); the order comes from :meth:`stereo_unwrap`.
        With a fine set, ``phi`` carries the fine set's position (:func:`_fine_fit`)."""
        full = float((1 << bit_depth) - 1)
        if plan.fine_idx is not None:
            fit, order_bad = _fine_fit(frames, plan)
        else:
            fit, order_bad = phase_fit(frames, plan.idx, plan.lsq), None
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
        if order_bad is not None:
            flags[order_bad] |= FLAG_ORDER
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
