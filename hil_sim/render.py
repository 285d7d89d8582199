"""The HIL renderer: scene + rig + projector images -> raw stereo frames + ground truth.

Geometry is cast once per :class:`Renderer` (both cameras, shadow and visibility rays); each
frame then costs a few blurs of the projector image and one gather per camera.  Units: mm,
projector and camera pixels (px); points in the LEFT camera frame (x right, y down, z forward).

Optical model (parameters in :class:`OpticsParams`, documented in docs/simulator.md)
-------------------------------------------------------------------------------------
1. Camera rays: each pixel's ray is its pixel centre (integer coordinates, OpenCV convention)
   undistorted through K, D (iterated to < 1e-6 px), so ground-truth points reproject onto their
   own pixel centres.
2. Projector: a hit point X maps to projector pixel coordinates through the projector's OpenCV
   model (K_P, D_P, R_P, T_P; the formulas of ``cv2.projectPoints``, checked against it in the
   tests), OpenCV convention (pixel centre of column c at u = c, i.e. pattern coordinate
   ``x = u + 0.5`` of :mod:`scanner.patterns`).  The point is lit when it faces the projector, lies
   inside the projected field and the segment to the projector centre is free (shadowing).
3. Projector blur: each projector pixel is a uniformly lit square; the projected pattern is the
   image convolved with a Gaussian of sigma_d(z) = scale * sqrt(s_f^2 + (s_inf * |z_f / z - 1|)^2)
   projector px (thin-lens defocus about the focus plane z_f, z = depth in the projector frame).
   The blurred pattern is integrated exactly per projector pixel (integrated-Gaussian kernels),
   tabulated on a geometric ladder of sigmas and sampled at the point's sub-pixel projector
   coordinate with Keys cubic interpolation (and linear blending between sigma levels): no
   point sampling of sharp edges, no aliasing, no half-pixel shift.
4. Skin: a fraction ``sss_fraction`` of the light re-emerges after subsurface transport of
   ``sss_sigma_mm`` (Gaussian, mapped to projector px at the point's depth); it sees the pattern
   blurred by sqrt(sigma_d^2 + sigma_sss^2), which lowers fringe contrast without moving phase.
   Matte surfaces have no subsurface term.
5. Shading: Lambertian, irradiance proportional to cos(incidence) / r^2 (r: distance to the
   projector centre), plus a uniform ambient IR irradiance on every surface, a dim background
   where no surface is hit, and the camera's relative illumination cos(off-axis)^p.  Exposure is
   set so the white frame on skin (albedo 0.5) at 350 mm, normal incidence, fills
   ``white_level`` of the full well.
6. Camera PSF: Gaussian ``camera_psf_sigma_px`` on the photon image (lens + pixel aperture).
7. Sensor: :class:`hil_sim.sensor.SensorModel` (EMVA 1288: shot noise, read noise, dark
   signal, saturation, 10-bit ADC), temporal noise scaled by ``noise``.

Determinism: the scene depends only on (scene, distance, seed, params); frame ``i``'s noise only
on (seed, i, camera), so any frame can be rendered alone, in any order, bit-identically.

API
---
``Renderer(scene, rig=None, sensor=None, seed=1, noise=1.0, optics=None)``
    ``.render_projector_image(img8, frame_index) -> (left_u16, right_u16)`` (H, W) each, for any
    8-bit projector image of the projector's size; ``.render_sequence(seq) -> (left, right)``
    (F, H, W) uint16; ``.ground_truth`` (:class:`GroundTruth`); ``.render_photons(img8)``
    (noise-free photons); ``.exposure_scale`` (settable between frames) and
    ``.auto_exposure(target_fraction)``.
``simulate_capture(scene="head", distance_mm=350, seed=1, rig=None, pattern_set=None,
noise=1.0, optics=None, sensor=None, progress=None, auto_exposure=False, **scene_params)
-> SimResult``
    ``.capture`` (:class:`scanner.capture.Capture` with the rig's true calibration) and
    ``.ground_truth``.
``write_sim_capture(out, result)`` / ``load_ground_truth(capture_dir)``
    capture folder plus ``ground_truth/`` (see docs/simulator.md), written atomically.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from collections.abc import Sequence as SeqABC
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hil_sim._kernels import ndtr, project_points, sample_pattern_1d, sample_pattern_2d
from hil_sim.rig import default_rig
from hil_sim.scenes import Scene, make_scene
from hil_sim.sensor import SensorModel
from scanner.calib import StereoCalibration
from scanner.capture import Capture, write_capture
from scanner.errors import CaptureFormatError, ParameterError
from scanner.patterns import PatternSet, Sequence, default_pattern_set, render_frame

__all__ = [
    "GROUND_TRUTH_FORMAT",
    "CameraTruth",
    "GroundTruth",
    "OpticsParams",
    "Renderer",
    "SimResult",
    "load_ground_truth",
    "make_scene",
    "pixel_rays",
    "simulate_capture",
    "write_sim_capture",
]

log = logging.getLogger("hil_sim.render")

GROUND_TRUTH_FORMAT = "sl-sim-ground-truth"
GROUND_TRUTH_VERSION = 1
_EPS_MM = 0.02  # start offset of shadow / visibility rays
MAX_SIGMA_PX = 24.0  # projector blur cap (points nearly touching the projector)


@dataclass(frozen=True)
class OpticsParams:
    """Optical parameters of the simulated unit (units in the names; see docs/simulator.md)."""

    projector_focus_mm: float = 400.0
    projector_sigma_focus_px: float = 2.0
    projector_sigma_inf_px: float = 4.5
    defocus_scale: float = 1.0
    projector_gamma: float = 1.0
    sss_sigma_mm: float = 1.0
    sss_fraction: float = 0.5
    camera_psf_sigma_px: float = 0.5
    white_level: float = 0.78
    white_reference_mm: float = 350.0
    white_reference_albedo: float = 0.5
    ambient_fraction: float = 0.02
    background_fraction: float = 0.004
    vignetting_power: float = 3.0
    sigma_ladder_ratio: float = 1.08
    exposure_scale: float = 1.0

    def __post_init__(self) -> None:
        checks = {
            "projector_focus_mm": (50, 5000), "projector_sigma_focus_px": (0.3, 50),
            "projector_sigma_inf_px": (0, 100), "defocus_scale": (0.2, 20),
            "projector_gamma": (0.2, 5), "sss_sigma_mm": (0, 20), "sss_fraction": (0, 1),
            "camera_psf_sigma_px": (0, 10), "white_level": (0.01, 2.0), "white_reference_mm": (50, 5000),
            "white_reference_albedo": (0.01, 1), "ambient_fraction": (0, 10),
            "background_fraction": (0, 1), "vignetting_power": (0, 8), "sigma_ladder_ratio": (1.01, 1.5),
            "exposure_scale": (0.01, 100),
        }
        for name, (lo, hi) in checks.items():
            v = float(getattr(self, name))
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ParameterError(f"optics {name}={v} is out of range [{lo}, {hi}]")

    def projector_sigma_px(self, z_mm: np.ndarray) -> np.ndarray:
        """Defocus blur sigma (projector px) at depth ``z_mm`` in the projector frame."""
        z = np.maximum(np.asarray(z_mm, np.float64), 1.0)
        dz = self.projector_sigma_inf_px * np.abs(self.projector_focus_mm / z - 1.0)
        return self.defocus_scale * np.sqrt(self.projector_sigma_focus_px**2 + dz**2)


def _optics(optics: OpticsParams | dict[str, Any] | None) -> OpticsParams:
    if optics is None:
        return OpticsParams()
    if isinstance(optics, OpticsParams):
        return optics
    known = {f.name for f in fields(OpticsParams)}
    bad = sorted(set(optics) - known)
    if bad:
        raise ParameterError(f"unknown optics parameter(s) {', '.join(bad)} "
                             f"(known: {', '.join(sorted(known))})")
    return OpticsParams(**optics)


# ----------------------------------------------------------------------------------------------
# camera rays

_RAY_CACHE: dict[bytes, np.ndarray] = {}


def _project(X: np.ndarray, R: np.ndarray, T: np.ndarray, K: np.ndarray, D: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and depths (N,) of left-frame points in a camera ``x = R X + T``
    (OpenCV model; a numba kernel, cv2.projectPoints for the tilted-sensor model)."""
    X = np.ascontiguousarray(X, np.float64).reshape(-1, 3)
    R = np.ascontiguousarray(R, np.float64)
    T = np.ascontiguousarray(T, np.float64).reshape(3)
    D = np.ravel(np.asarray(D, np.float64))
    if len(D) > 12 and np.any(D[12:] != 0):
        rvec, _ = cv2.Rodrigues(R)
        uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, T.reshape(3, 1), K, D)
        return uv.reshape(-1, 2), X @ R[2] + T[2]
    D14 = np.zeros(14)
    D14[:len(D)] = D
    uv = np.empty((len(X), 2))
    z = np.empty(len(X))
    project_points(X, R, T, np.ascontiguousarray(K, np.float64), D14, uv, z)
    return uv, z


def _undistort(uv: np.ndarray, K: np.ndarray, D: np.ndarray, tol_px: float = 1e-7) -> np.ndarray:
    """Normalised coordinates (x, y) whose projection through K, D is ``uv`` (px), refined by
    fixed-point iteration until the reprojection error is below ``tol_px``."""
    uv = np.ascontiguousarray(uv, np.float64).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(uv, K, D).reshape(-1, 2)
    f = np.array([K[0, 0], K[1, 1]])
    for _ in range(30):
        X = np.column_stack([xy, np.ones(len(xy))])
        proj, _ = _project(X, np.eye(3), np.zeros(3), K, D)
        err = uv.reshape(-1, 2) - proj
        if float(np.abs(err).max()) < tol_px:
            break
        xy = xy + err / f
    return xy


def pixel_rays(K: np.ndarray, D: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit ray directions (H*W, 3) in the camera frame through every pixel centre (u, v integer),
    row-major; cached per (K, D, size)."""
    key = np.concatenate([np.ravel(K), np.ravel(D), [width, height]]).astype(np.float64).tobytes()
    if key in _RAY_CACHE:
        return _RAY_CACHE[key]
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    xy = _undistort(np.column_stack([u.ravel(), v.ravel()]), K, D)
    d = np.column_stack([xy, np.ones(len(xy))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    if len(_RAY_CACHE) >= 4:
        _RAY_CACHE.pop(next(iter(_RAY_CACHE)))
    _RAY_CACHE[key] = d
    return d


def _field_limits(K: np.ndarray, D: np.ndarray, width: int, height: int) -> tuple[float, float, float, float]:
    """Bounds of the normalised coordinates seen through the image border (a guard against
    distortion polynomials folding far-off points back into the image)."""
    t = np.linspace(0, 1, 65)
    border = np.concatenate([
        np.column_stack([t * (width - 1), np.zeros_like(t)]),
        np.column_stack([t * (width - 1), np.full_like(t, height - 1)]),
        np.column_stack([np.zeros_like(t), t * (height - 1)]),
        np.column_stack([np.full_like(t, width - 1), t * (height - 1)]),
    ])
    xy = _undistort(border, K, D)
    m = 0.1
    return (float(xy[:, 0].min() - m), float(xy[:, 0].max() + m), float(xy[:, 1].min() - m),
            float(xy[:, 1].max() + m))


def _in_view(X: np.ndarray, R: np.ndarray, T: np.ndarray, K: np.ndarray, D: np.ndarray, width: int,
             height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inside mask, pixel coordinates uv, depth z) of left-frame points X in a camera/projector."""
    uv, z = _project(X, R, T, K, D)
    Xc0 = X @ np.asarray(R)[0] + np.asarray(T).reshape(3)[0]
    Xc1 = X @ np.asarray(R)[1] + np.asarray(T).reshape(3)[1]
    x0, x1, y0, y1 = _field_limits(K, D, width, height)
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = Xc0 / z
        yn = Xc1 / z
    inside = ((z > 1.0) & (xn >= x0) & (xn <= x1) & (yn >= y0) & (yn <= y1)
              & (uv[:, 0] >= -0.5) & (uv[:, 0] <= width - 0.5) & (uv[:, 1] >= -0.5)
              & (uv[:, 1] <= height - 0.5))
    return inside, uv, z


# ----------------------------------------------------------------------------------------------
# ground truth


@dataclass
class CameraTruth:
    """Ground truth of one camera (H, W arrays).  ``points``: float32 (H, W, 3) mm in the LEFT
    camera frame, NaN where nothing is hit; ``depth``: float32 z (mm) in this camera's own frame,
    NaN where nothing is hit; ``hit``: a surface is hit; ``lit``: the projector reaches it (faces
    the projector, inside its field, not shadowed); ``valid``: hit & lit & seen by the other
    camera (faces it, inside its image, not occluded)."""

    points: np.ndarray
    depth: np.ndarray
    hit: np.ndarray
    lit: np.ndarray
    valid: np.ndarray

    def save(self, folder: Path, prefix: str) -> None:
        np.save(folder / f"{prefix}_points.npy", self.points.astype(np.float32))
        np.save(folder / f"{prefix}_depth.npy", self.depth.astype(np.float32))
        for name in ("hit", "lit", "valid"):
            mask = getattr(self, name).astype(np.uint8) * 255
            if not cv2.imwrite(str(folder / f"{prefix}_{name}.png"), mask):
                raise OSError(f"cannot write {folder / f'{prefix}_{name}.png'}")

    @classmethod
    def load(cls, folder: Path, prefix: str) -> CameraTruth:
        def png(name: str) -> np.ndarray:
            p = folder / f"{prefix}_{name}.png"
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise CaptureFormatError(f"{p}: missing or not a readable PNG")
            return img > 127

        try:
            pts = np.load(folder / f"{prefix}_points.npy")
            depth = np.load(folder / f"{prefix}_depth.npy")
        except (OSError, ValueError) as exc:
            raise CaptureFormatError(f"{folder}: cannot read {prefix} ground truth ({exc})") from exc
        return cls(pts, depth, png("hit"), png("lit"), png("valid"))


@dataclass
class GroundTruth:
    """Ground truth of a simulated capture: ``left`` and ``right`` :class:`CameraTruth` and
    ``info`` (scene name, params, exact geometry, optics, sensor, seed, noise: JSON-able)."""

    left: CameraTruth
    right: CameraTruth
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def geometry(self) -> dict[str, Any]:
        return self.info.get("scene", {}).get("geometry", {})


def load_ground_truth(capture_dir: str | os.PathLike[str]) -> GroundTruth:
    """Read ``capture_dir/ground_truth`` (or a ground-truth folder itself)."""
    p = Path(capture_dir)
    folder = p / "ground_truth" if (p / "ground_truth").is_dir() else p
    sj = folder / "scene.json"
    try:
        info = json.loads(sj.read_text())
    except FileNotFoundError as exc:
        raise CaptureFormatError(f"{sj}: missing (not a simulated capture?)") from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise CaptureFormatError(f"{sj}: not valid JSON ({exc})") from exc
    if info.get("format") != GROUND_TRUTH_FORMAT:
        raise CaptureFormatError(f"{sj}: format is {info.get('format')!r}, expected {GROUND_TRUTH_FORMAT!r}")
    return GroundTruth(CameraTruth.load(folder, "left"), CameraTruth.load(folder, "right"), info)


# ----------------------------------------------------------------------------------------------
# the renderer


@dataclass
class _CamGeom:
    """Per-camera precomputation (pix: flat pixel index of each surface point)."""

    name: str
    pix: np.ndarray
    px: np.ndarray
    py: np.ndarray
    sig_d: np.ndarray
    sig_s: np.ndarray
    g1: np.ndarray
    g2: np.ndarray
    base: np.ndarray
    truth: CameraTruth
    kd: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    fd: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    ks: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    fs: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    yfd: np.ndarray | None = None
    yfs: np.ndarray | None = None


def _gauss_kernel(sigma: float) -> np.ndarray:
    """Integrated Gaussian over unit pixels: exact samples (at pixel centres) of a box-pixel
    image convolved with N(0, sigma^2)."""
    r = math.ceil(4.0 * sigma + 1.0)
    m = np.arange(-r, r + 1, dtype=np.float64)
    a = (m + 0.5) / (sigma * math.sqrt(2.0))
    b = (m - 0.5) / (sigma * math.sqrt(2.0))
    k = 0.5 * (np.array([math.erf(x) for x in a]) - np.array([math.erf(x) for x in b]))
    return (k / k.sum()).astype(np.float32)


def _ndtr(x: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(x, np.float64).ravel()
    out = np.empty_like(x)
    ndtr(x, out)
    return out


_CamPose = tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""(name, R, T, K, D) of one camera: pose (left-camera frame -> this camera, mm), intrinsics."""


def _camera_truth(X: np.ndarray, pix: np.ndarray, hit: np.ndarray, lit: np.ndarray, vis: np.ndarray,
                  R: np.ndarray, T: np.ndarray, W: int, H: int) -> CameraTruth:
    """The truth images of one camera from its surface points ``X`` (mm, left frame) at flat
    pixel indices ``pix``, with pose ``R``, ``T`` and ``lit``/``vis`` flags per point."""
    pts = np.full((H * W, 3), np.nan, np.float32)
    pts[pix] = X
    Xc = X @ np.asarray(R).T + np.asarray(T)
    depth = np.full(H * W, np.nan, np.float32)
    depth[pix] = Xc[:, 2]
    m_hit = hit.reshape(H, W)
    m_lit = np.zeros(H * W, bool)
    m_lit[pix] = lit
    m_val = np.zeros(H * W, bool)
    m_val[pix] = lit & vis
    return CameraTruth(pts.reshape(H, W, 3), depth.reshape(H, W), m_hit, m_lit.reshape(H, W),
                       m_val.reshape(H, W))


class Renderer:
    """Renders stereo frames of ``scene`` seen by ``rig`` under arbitrary projector images.

    ``scene``: a :class:`hil_sim.scenes.Scene` or a scene name (built with ``distance_mm``,
    ``seed`` and ``scene_params``); ``rig``: true calibration with a projector block (default
    :func:`hil_sim.rig.default_rig`); ``sensor``: :class:`SensorModel` (default: 10,000 e-,
    4 e-, 10 bit); ``seed``: noise seed (and scene seed for named scenes); ``noise``: temporal
    noise multiplier (1 = the sensor's physics, 2 = twice the standard deviation); ``optics``:
    :class:`OpticsParams` or a dict of its fields.
    """

    def __init__(self, scene: Scene | str, rig: StereoCalibration | None = None,
                 sensor: SensorModel | None = None, seed: int = 1, noise: float = 1.0,
                 optics: OpticsParams | dict[str, Any] | None = None, distance_mm: float = 350.0,
                 **scene_params: Any) -> None:
        t0 = time.perf_counter()
        if not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0):
            raise ParameterError(f"seed {seed!r} must be a non-negative integer")
        if not (math.isfinite(float(noise)) and 0.0 <= float(noise) <= 100.0):
            raise ParameterError(f"noise multiplier {noise} must be in [0, 100]")
        if isinstance(scene, str):
            scene = make_scene(scene, distance_mm, int(seed), **scene_params)
        elif scene_params:
            raise ParameterError(f"scene parameters {sorted(scene_params)} given with a ready Scene object; "
                                 "pass a scene name or build the scene with them")
        self.scene = scene
        if not isinstance(self.scene, Scene):
            raise ParameterError(f"scene must be a Scene or a scene name, not {type(scene).__name__}")
        self.rig = rig if rig is not None else default_rig()
        if self.rig.projector is None:
            raise ParameterError("the rig calibration has no projector block; the renderer needs one")
        self.sensor = sensor or SensorModel()
        self.seed = int(seed)
        self.noise = float(noise)
        self.optics = _optics(optics)
        self.width, self.height = self.rig.image_size
        proj = self.rig.projector
        self.projector_size = (int(proj.width), int(proj.height))
        self._build()
        self._exposure = float(self.optics.exposure_scale)
        self.setup_s = time.perf_counter() - t0
        log.info("renderer set up in %.2f s (%s, %d + %d surface pixels)", self.setup_s,
                 self.scene.name, len(self._cams[0].pix), len(self._cams[1].pix))

    # -- geometry, once --------------------------------------------------------------------------
    def _build(self) -> None:
        """Per-camera geometry, lighting, truth and radiometry (:class:`_CamGeom`), then the
        sigma ladder shared by both cameras."""
        rig, opt, P = self.rig, self.optics, self.rig.projector
        assert P is not None
        cams: list[_CamPose] = [("left", np.eye(3), np.zeros(3), rig.K1, rig.D1),
                                ("right", rig.R, rig.T, rig.K2, rig.D2)]
        centres = [-R.T @ T for (_, R, T, _, _) in cams]
        sensor = self.sensor
        white_ph = sensor.photons_for_fraction(opt.white_level) / (1.0 + opt.ambient_fraction)
        e0 = white_ph * opt.white_reference_mm**2 / opt.white_reference_albedo
        amb = opt.ambient_fraction * white_ph / opt.white_reference_albedo
        bg = max(sensor.photons_for_fraction(opt.background_fraction), 0.0)
        self._cams: list[_CamGeom] = []
        for ci in range(len(cams)):
            self._cams.append(self._cam_geom(ci, cams, centres, e0, amb, bg))
        self._build_ladder()

    def _cam_geom(self, ci: int, cams: list[_CamPose], centres: list[np.ndarray],
                  e0: float, amb: float, bg: float) -> _CamGeom:
        """Geometry of camera ``ci`` of ``cams``: the surface point of each pixel, its projector
        pixel and lighting, its visibility in the other camera, the truth images and the
        per-point gains (``e0``: direct irradiance scale, ``amb``: ambient, ``bg``: background,
        photons) and projector blur sigmas (projector px)."""
        opt, P = self.optics, self.rig.projector
        assert P is not None
        W, H = self.width, self.height
        cP = -P.R.T @ P.T
        fP = float(P.K[0, 0])
        name, R, T, K, D = cams[ci]
        d_cam = pixel_rays(K, D, W, H)
        d = d_cam @ R  # rotate to the left frame (R^T d as row vectors)
        o = centres[ci]
        hits = self.scene.cast(o, d, pixel_angle=1.0 / float(K[0, 0]))
        hit = hits.hit
        pix = np.flatnonzero(hit)
        X = o + hits.t[pix, None] * d[pix]
        n = hits.normal[pix]
        # projector
        inside_p, uvp, zp = _in_view(X, P.R, P.T, P.K, P.D, P.width, P.height)
        toP = cP - X
        rP = np.linalg.norm(toP, axis=1)
        Lp = toP / rP[:, None]
        cos_i = np.einsum("ij,ij->i", n, Lp)
        facing = cos_i > 1e-4
        shadow = np.zeros(len(pix), bool)
        q = np.flatnonzero(facing)
        shadow[q] = self.scene.occluded(X[q] + _EPS_MM * Lp[q], Lp[q], rP[q] - 2 * _EPS_MM)
        lit_direct = facing & ~shadow
        lit = lit_direct & inside_p
        # visibility in the other camera
        oi = 1 - ci
        vis = self._seen_by(X, n, cams[oi], centres[oi])
        truth = _camera_truth(X, pix, hit, lit, vis, R, T, W, H)
        # radiometry
        vig = np.clip(d_cam[:, 2], 0, 1) ** opt.vignetting_power
        alb = hits.albedo[pix].astype(np.float64)
        g = e0 * alb * np.clip(cos_i, 0, None) / rP**2 * lit_direct * vig[pix]
        mix = np.where(hits.skin[pix], opt.sss_fraction, 0.0)
        base = (bg * vig).astype(np.float32)
        base[pix] = (amb * alb * vig[pix]).astype(np.float32)
        # projector blur per point (projector px)
        sig_d = opt.projector_sigma_px(zp)
        sss_px = opt.sss_sigma_mm * fP / np.maximum(zp, 1.0)
        sig_s = np.sqrt(sig_d**2 + sss_px**2)
        return _CamGeom(name, pix.astype(np.int64), uvp[:, 0].copy(), uvp[:, 1].copy(),
                        sig_d, sig_s, g * (1 - mix), g * mix, base, truth)

    def _seen_by(self, X: np.ndarray, n: np.ndarray, cam: _CamPose, centre: np.ndarray) -> np.ndarray:
        """Which surface points ``X`` (mm, normals ``n``) camera ``cam`` (optical centre
        ``centre``, mm) sees: inside its image, facing it and not occluded."""
        W, H = self.width, self.height
        _, Ro, To, Ko, Do = cam
        inside_o, _, _ = _in_view(X, Ro, To, Ko, Do, W, H)
        toO = centre - X
        rO = np.linalg.norm(toO, axis=1)
        Lo = toO / rO[:, None]
        vis = inside_o & (np.einsum("ij,ij->i", n, Lo) > 1e-4)
        q = np.flatnonzero(vis)
        vis[q] &= ~self.scene.occluded(X[q] + _EPS_MM * Lo[q], Lo[q], rO[q] - 2 * _EPS_MM)
        return vis

    def _build_ladder(self) -> None:
        """The sigma ladder shared by both cameras and each point's place on it, plus the
        padded projector coordinates and vertical edge fall-off used per frame."""
        opt = self.optics
        # the sigma ladder shared by both cameras
        # (only lit points matter; blur beyond MAX_SIGMA_PX leaves a uniform field anyway)
        for c in self._cams:
            c.sig_d = np.minimum(c.sig_d, MAX_SIGMA_PX)
            c.sig_s = np.minimum(c.sig_s, MAX_SIGMA_PX)
        sig = [c.sig_d[c.g1 + c.g2 > 0] for c in self._cams] + [c.sig_s[c.g2 > 0] for c in self._cams]
        sig_all = np.concatenate([s for s in sig if len(s)] or [np.array([1.0])])
        lo = max(0.3, float(sig_all.min()) * 0.999)
        hi = max(float(sig_all.max()) * 1.001, lo * opt.sigma_ladder_ratio)
        nlev = max(2, math.ceil(math.log(hi / lo) / math.log(opt.sigma_ladder_ratio)) + 1)
        self._sigmas = lo * opt.sigma_ladder_ratio ** np.arange(nlev)
        self._kernels = [_gauss_kernel(float(s)) for s in self._sigmas]
        self._pad = math.ceil(4.0 * self._sigmas[-1] + 1.0) + 3
        pw, ph = self.projector_size
        for c in self._cams:
            c.kd, c.fd = self._ladder(c.sig_d)
            c.ks, c.fs = self._ladder(c.sig_s)
            c.px = np.ascontiguousarray(c.px + self._pad)
            c.py = np.ascontiguousarray(c.py + self._pad)
            # vertical edge fall-off of the projected field for row-constant images
            v = c.py - self._pad
            c.yfd = (_ndtr((v + 0.5) / c.sig_d) - _ndtr((v - (ph - 0.5)) / c.sig_d))
            c.yfs = (_ndtr((v + 0.5) / c.sig_s) - _ndtr((v - (ph - 0.5)) / c.sig_s))
            c.g1 = np.ascontiguousarray(c.g1, np.float64)
            c.g2 = np.ascontiguousarray(c.g2, np.float64)
        _ = pw

    def _ladder(self, sig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.optics.sigma_ladder_ratio
        q = np.log(np.maximum(sig, self._sigmas[0]) / self._sigmas[0]) / math.log(r)
        k = np.clip(np.floor(q), 0, len(self._sigmas) - 2).astype(np.int32)
        f = np.clip(q - k, 0.0, 1.0).astype(np.float64)
        return k, f

    # -- per frame ---------------------------------------------------------------------------------
    @property
    def ground_truth(self) -> GroundTruth:
        """Ground truth of both cameras plus the scene and model description."""
        return GroundTruth(self._cams[0].truth, self._cams[1].truth, self.describe())

    def describe(self) -> dict[str, Any]:
        """JSON-able description: scene (params, exact geometry), optics, sensor, seed, noise."""
        return {
            "format": GROUND_TRUTH_FORMAT,
            "version": GROUND_TRUTH_VERSION,
            "frame": "left camera optical frame, mm",
            "scene": self.scene.to_dict(),
            "seed": self.seed,
            "noise": self.noise,
            "optics": asdict(self.optics),
            "exposure_scale": self.exposure_scale,
            "sensor": asdict(self.sensor),
            "image_width": self.width,
            "image_height": self.height,
            "projector": {"width": self.projector_size[0], "height": self.projector_size[1]},
        }

    def _check_image(self, img8: np.ndarray) -> np.ndarray:
        img = np.asarray(img8)
        pw, ph = self.projector_size
        if img.ndim != 2 or img.shape != (ph, pw):
            raise ParameterError(f"projector image must be {ph}x{pw} (rows x columns), got {img.shape}")
        if img.dtype != np.uint8:
            raise ParameterError(f"projector image must be uint8 (0 = off, 255 = on), got {img.dtype}")
        return img

    def _levels(self, img: np.ndarray) -> tuple[np.ndarray, bool]:
        """Blurred copies of the (linearised, padded) projector image, one per ladder sigma."""
        lin = (img.astype(np.float32) / 255.0)
        if self.optics.projector_gamma != 1.0:
            lin = lin ** np.float32(self.optics.projector_gamma)
        p = self._pad
        one_d = bool(np.all(img == img[:1]))
        if one_d:
            row = np.zeros(lin.shape[1] + 2 * p, np.float32)
            row[p:-p] = lin[0]
            lev = np.empty((len(self._sigmas), len(row)), np.float32)
            for i, k in enumerate(self._kernels):
                lev[i] = np.convolve(row, k, mode="same")
            return lev, True
        pad = cv2.copyMakeBorder(lin, p, p, p, p, cv2.BORDER_CONSTANT, value=0.0)
        lev = np.empty((len(self._sigmas), *pad.shape), np.float32)
        for i, k in enumerate(self._kernels):
            lev[i] = cv2.sepFilter2D(pad, cv2.CV_32F, k, k, borderType=cv2.BORDER_CONSTANT)
        return lev, False

    def _noise_key(self, frame_index: int, cam: int) -> int:
        ss = np.random.SeedSequence([self.seed, int(frame_index), cam, 0x5E45])
        return int(ss.generate_state(1, np.uint64)[0])

    @property
    def exposure_scale(self) -> float:
        """Relative exposure (1 = the calibrated exposure of :class:`OpticsParams`): multiplies
        every photon count (projector, ambient, background), like the sensor's exposure time."""
        return self._exposure

    @exposure_scale.setter
    def exposure_scale(self, value: float) -> None:
        v = float(value)
        if not (math.isfinite(v) and 0.01 <= v <= 100):
            raise ParameterError(f"exposure scale {value} must be in [0.01, 100]")
        self._exposure = v

    def auto_exposure(self, target_fraction: float = 0.75, percentile: float = 99.0) -> float:
        """Set (and return) the exposure scale so that the white frame's ``percentile`` over the
        lit left pixels reaches ``target_fraction`` of full scale, as an auto-exposure would
        (bright matte artefacts near the scanner saturate at the skin-calibrated exposure)."""
        if not (0.05 <= target_fraction <= 1.0):
            raise ParameterError(f"target fraction {target_fraction} must be in [0.05, 1]")
        lit = self._cams[0].truth.lit
        if not lit.any():
            return self._exposure
        old = self._exposure
        self._exposure = 1.0
        try:
            ph = self.render_photons(np.full(self.projector_size[::-1], 255, np.uint8))[0]
        finally:
            self._exposure = old
        mu = self.sensor.electrons(np.percentile(ph[lit], percentile))
        want = target_fraction * self.sensor.full_well_e
        signal = max(float(mu) - self.sensor.dark_current_e, 1e-9)
        scale = float(np.clip((want - self.sensor.dark_current_e) / signal, 0.01, 100))
        self.exposure_scale = scale
        return scale

    def render_photons(self, img8: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free mean photons per pixel (H, W) float32 of both cameras for a projector image."""
        img = self._check_image(img8)
        lev, one_d = self._levels(img)
        out = []
        for c in self._cams:
            o = np.empty(self.width * self.height, np.float32)
            if one_d:
                sample_pattern_1d(lev, c.px, c.yfd, c.yfs, c.kd, c.fd, c.ks, c.fs, c.g1, c.g2, c.pix,
                                  c.base, o)
            else:
                sample_pattern_2d(lev, c.px, c.py, c.kd, c.fd, c.ks, c.fs, c.g1, c.g2, c.pix, c.base, o)
            if self._exposure != 1.0:
                o *= np.float32(self._exposure)
            im = o.reshape(self.height, self.width)
            s = self.optics.camera_psf_sigma_px
            if s > 0:
                im = cv2.GaussianBlur(im, (0, 0), s, borderType=cv2.BORDER_REFLECT)
            out.append(im)
        return out[0], out[1]

    def render_projector_image(self, img8: np.ndarray, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        """Raw frames (H, W) uint16 of both cameras while the projector shows ``img8`` (8-bit,
        projector size, 0 = off, 255 = full on).  Noise depends on (seed, frame_index, camera)."""
        if not isinstance(frame_index, (int, np.integer)) or frame_index < 0:
            raise ParameterError(f"frame_index {frame_index!r} must be a non-negative integer")
        ph = self.render_photons(img8)
        return tuple(self.sensor.expose(p, self._noise_key(frame_index, ci), self.noise)  # type: ignore[return-value]
                     for ci, p in enumerate(ph))

    def render_sequence(self, sequence: Sequence | PatternSet | SeqABC[np.ndarray],
                        progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Frames (F, H, W) uint16 of both cameras for a :class:`Sequence`, a :class:`PatternSet`
        or a list of 8-bit projector images; frame i uses noise index i."""
        if isinstance(sequence, PatternSet):
            sequence = sequence.sequence()
        if isinstance(sequence, Sequence):
            if sequence.projector_size != self.projector_size:
                raise ParameterError(f"sequence is for a {sequence.projector_size} projector, the rig's is "
                                     f"{self.projector_size}")
            images: Any = (render_frame(sequence, i) for i in range(len(sequence)))
            nf = len(sequence)
        else:
            images = list(sequence)
            nf = len(images)
        left = np.empty((nf, self.height, self.width), np.uint16)
        right = np.empty_like(left)
        for i, img in enumerate(images):
            left[i], right[i] = self.render_projector_image(img, i)
            if progress is not None:
                progress(i + 1, nf)
        return left, right


# ----------------------------------------------------------------------------------------------
# captures


@dataclass
class SimResult:
    """A simulated capture: ``capture`` (rig's true calibration) and its ``ground_truth``."""

    capture: Capture
    ground_truth: GroundTruth
    timings_s: dict[str, float] = field(default_factory=dict)


def simulate_capture(scene: str | Scene = "head", distance_mm: float = 350.0, seed: int = 1,
                     rig: StereoCalibration | None = None, pattern_set: PatternSet | Sequence | None = None,
                     noise: float = 1.0, optics: OpticsParams | dict[str, Any] | None = None,
                     sensor: SensorModel | None = None,
                     progress: Callable[[str, int, int], None] | None = None,
                     auto_exposure: bool = False, **scene_params: Any) -> SimResult:
    """Render a full capture of ``scene`` at ``distance_mm`` (mm) under ``pattern_set`` (default:
    the default set for the rig's projector).  ``progress(step, done, total)`` is called for
    the set-up ("geometry") and per frame ("frames").  ``auto_exposure``: scale the exposure so
    the white frame's 99th percentile on lit pixels is 75% of full scale (see
    :meth:`Renderer.auto_exposure`); otherwise the calibrated exposure (skin at 350 mm)."""
    rig = rig if rig is not None else default_rig()
    t0 = time.perf_counter()
    if progress is not None:
        progress("geometry", 0, 1)
    r = Renderer(scene, rig, sensor, seed, noise, optics, distance_mm=distance_mm, **scene_params)
    if auto_exposure:
        r.auto_exposure()
    if progress is not None:
        progress("geometry", 1, 1)
    t1 = time.perf_counter()
    if pattern_set is None:
        assert rig.projector is not None
        pattern_set = default_pattern_set(rig.projector.width, rig.projector.height)
    seq = pattern_set.sequence() if isinstance(pattern_set, PatternSet) else pattern_set
    cb = (lambda i, n: progress("frames", i, n)) if progress is not None else None
    left, right = r.render_sequence(seq, cb)
    t2 = time.perf_counter()
    meta = {
        "device_serial": rig.metadata.get("device_serial", "SIM"),
        "simulated": True,
        "simulator": {"scene": r.scene.name, "distance_mm": float(distance_mm), "seed": int(seed),
                      "noise": float(noise), "exposure_scale": r.exposure_scale,
                      "optics": asdict(r.optics)},
    }
    cap = Capture(seq, left, right, rig, r.sensor.bit_depth, meta)
    return SimResult(cap, r.ground_truth, {"geometry": t1 - t0, "frames": t2 - t1})


def write_sim_capture(out: str | os.PathLike[str], result: SimResult, *, overwrite: bool = False) -> Path:
    """Write the capture folder plus ``ground_truth/`` atomically (nothing half-written)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.gt.", dir=out.parent))
    try:
        gt = result.ground_truth
        gt.left.save(tmp, "left")
        gt.right.save(tmp, "right")
        (tmp / "scene.json").write_text(json.dumps(gt.info, indent=2) + "\n")
        return write_capture(out, result.capture, overwrite=overwrite, extra_dirs={"ground_truth": tmp})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

