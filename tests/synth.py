"""A tiny analytic structured-light renderer for tests (independent of hil_sim.render).

Scene: a sphere in front of a plane (both Lambertian), seen by the calibration's two cameras and
lit by its projector block; ray casting is exact (closed form), the projector coordinate of each
surface point comes from ``cv2.projectPoints`` through the projector model, shadows and
occlusions are tested against the sphere.  Frame intensities follow the sequence's own frame
descriptions (sine or blurred-binary fringes, Gray bits, inverse, white/black), with Gaussian
noise of photon-like variance.  Ground truth: per left pixel the 3D point (mm, left frame) and a
mask of pixels that are lit and seen by both cameras.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from scanner.calib import StereoCalibration
from scanner.patterns import Sequence


@dataclass
class SynthResult:
    left: np.ndarray
    right: np.ndarray
    points: np.ndarray  # (H, W, 3) left-frame ground truth per left pixel, NaN where nothing
    mask: np.ndarray  # lit and seen by both cameras


def _rays(K: np.ndarray, D: np.ndarray, W: int, H: int) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([uu, vv], -1).reshape(-1, 1, 2)
    n = cv2.undistortPoints(pts, K, D, None, None, None, (3, 200, 1e-12)).reshape(H, W, 2)
    d = np.concatenate([n, np.ones((H, W, 1))], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _hit_sphere(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    """Ray parameter t of the first hit (inf if none); o (3,) or (...,3), d (...,3) unit."""
    oc = o - c
    b = np.sum(d * oc, -1)
    cc = np.sum(oc * oc, -1) - r * r
    disc = b * b - cc
    t = -b - np.sqrt(np.maximum(disc, 0))
    return np.where((disc > 0) & (t > 1e-6), t, np.inf)


def _scene_hit(o: np.ndarray, d: np.ndarray, sc: np.ndarray, sr: float, plane_z: float) -> tuple:
    ts = _hit_sphere(o, d, sc, sr)
    dz = np.where(d[..., 2] > 1e-9, d[..., 2], np.nan)
    tp = (plane_z - o[..., 2] if np.ndim(o) > 1 else plane_z - o[2]) / dz
    tp = np.where(np.isfinite(tp) & (tp > 0), tp, np.inf)
    t = np.minimum(ts, tp)
    on_sphere = ts <= tp
    X = o + d * np.where(np.isfinite(t), t, 0)[..., None]
    nrm = np.where(on_sphere[..., None], (X - sc) / sr, np.array([0, 0, -1.0]))
    return t, X, nrm


def _blocked(P: np.ndarray, C: np.ndarray, sc: np.ndarray, sr: float) -> np.ndarray:
    """True where the segment from surface point P to centre C passes through the sphere."""
    v = C - P
    L = np.linalg.norm(v, axis=-1)
    d = v / L[..., None]
    t = _hit_sphere(P + d * 1e-3, d, sc, sr)
    return t < L - 1e-2


def _pattern(seq: Sequence, i: int, x: np.ndarray, blur_px: float) -> np.ndarray:
    c = seq.coding
    f = seq.frames[i]
    P = float(c["period_px"])
    x = x - float(c.get("phase_origin_px", 0.0))
    k = f["kind"]
    if k == "white":
        return np.ones_like(x)
    if k == "black":
        return np.zeros_like(x)
    if k == "phase":
        shift = float(f.get("shift_rad", 2 * math.pi * f["step"] / c["steps"]))
        arg = 2 * math.pi * x / P - shift
        if c.get("fringe", "binary") == "sine":
            return 0.5 + 0.5 * np.cos(arg)
        # blurred square wave: Fourier series with Gaussian attenuation
        out = np.full_like(x, 0.5)
        for h in range(1, 30, 2):
            att = math.exp(-0.5 * (2 * math.pi * h * blur_px / P) ** 2)
            out += (2 / (math.pi * h)) * ((-1) ** ((h - 1) // 2)) * att * np.cos(h * arg)
        return np.clip(out, 0, 1)
    gbits = int(c["gray_bits"])
    b = int(f["bit"])
    # soft edges: sample the bit at x +- blur and average (cheap blur)
    acc = np.zeros_like(x)
    offs = np.linspace(-2 * blur_px, 2 * blur_px, 7)
    wts = np.exp(-0.5 * (offs / max(blur_px, 1e-6)) ** 2)
    wts /= wts.sum()
    for o, w in zip(offs, wts):
        xx = np.maximum(x + o, 0)
        if b < gbits:
            v = np.floor(xx / P).astype(np.int64)
            bit = ((v ^ (v >> 1)) >> (gbits - 1 - b)) & 1
        else:
            v = np.floor(2 * xx / P).astype(np.int64)
            bit = (v ^ (v >> 1)) & 1
        acc += w * bit
    if f.get("inverted", False):
        acc = 1 - acc
    return acc


def render_sphere_scene(calib: StereoCalibration, seq: Sequence, *, distance_mm: float = 350.0,
                        radius_mm: float = 70.0, plane_offset_mm: float = 120.0, noise: float = 1.0,
                        seed: int = 0, blur_px: float = 1.5, bit_depth: int = 10,
                        signal_dn: float = 520.0, ambient_dn: float = 30.0, gain_e_per_dn: float = 9.8,
                        size: tuple[int, int] | None = None,
                        pattern: Callable[[int, np.ndarray], np.ndarray] | None = None) -> SynthResult:
    """Render the sequence on a sphere (centre on the left optical axis) before a plane.

    ``pattern(i, x)``: the relative intensity [0, 1] of frame ``i`` at projector coordinates
    ``x`` (px, ``column + 0.5``), for codings this module does not know (default: the
    ``phase-shift+gray`` frame descriptions)."""
    assert calib.projector is not None
    W, H = size or calib.image_size
    rng = np.random.default_rng(seed)
    sc = np.array([calib.baseline_mm / 2, 0.0, distance_mm])
    plane_z = distance_mm + plane_offset_mm
    prj = calib.projector
    Cp = -prj.R.T @ prj.T
    Cr = -calib.R.T @ calib.T
    full = (1 << bit_depth) - 1
    out = {}
    gt = None
    for cam in ("left", "right"):
        if cam == "left":
            o = np.zeros(3)
            d = _rays(calib.K1, calib.D1, W, H)
        else:
            o = Cr
            d = _rays(calib.K2, calib.D2, W, H) @ calib.R  # R^T d (row vectors)
        t, X, nrm = _scene_hit(o, d, sc, radius_mm, plane_z)
        hit = np.isfinite(t)
        xp = prj.R @ X.reshape(-1, 3).T + prj.T[:, None]
        uvp, _ = cv2.projectPoints(xp.T.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), prj.K, prj.D)
        xproj = uvp.reshape(H, W, 2)[..., 0] + 0.5
        yproj = uvp.reshape(H, W, 2)[..., 1] + 0.5
        to_p = Cp - X
        dist_p = np.linalg.norm(to_p, axis=-1)
        cosi = np.clip(np.sum(nrm * to_p, -1) / dist_p, 0, 1)
        lit = hit & (cosi > 0.05) & ~_blocked(X, Cp, sc, radius_mm) & (xproj > 0) & (xproj < prj.width) \
            & (yproj > 0) & (yproj < prj.height)
        shade = np.where(lit, cosi * (350.0 / dist_p) ** 2, 0.0)
        frames = np.empty((len(seq), H, W), np.uint16)
        for i in range(len(seq)):
            pat = _pattern(seq, i, xproj, blur_px) if pattern is None else pattern(i, xproj)
            mu = ambient_dn + signal_dn * shade * pat
            if noise > 0:
                sig = np.sqrt(mu / gain_e_per_dn + (0.4) ** 2) * noise
                mu = mu + rng.normal(0, 1, mu.shape) * sig
            frames[i] = np.clip(np.rint(mu), 0, full).astype(np.uint16)
        out[cam] = frames
        if cam == "left":
            seen_r = hit & ~_blocked(X, Cr, sc, radius_mm)
            # right camera sees the point only inside its image
            rvec = cv2.Rodrigues(calib.R)[0]
            uvr, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, calib.T, calib.K2, calib.D2)
            uvr = uvr.reshape(H, W, 2)
            inside = (uvr[..., 0] > 1) & (uvr[..., 0] < W - 2) & (uvr[..., 1] > 1) & (uvr[..., 1] < H - 2)
            pts = np.where(hit[..., None], X, np.nan).astype(np.float64)
            gt = (pts, lit & seen_r & inside)
    assert gt is not None
    return SynthResult(out["left"], out["right"], gt[0], gt[1])


def small_rig(scale: float = 0.5) -> StereoCalibration:
    """hil_sim's default rig with both cameras scaled to ``scale`` x the resolution (same optics)."""
    from hil_sim.rig import default_rig, scaled_rig

    return scaled_rig(default_rig(), scale)
