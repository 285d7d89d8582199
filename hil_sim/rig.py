"""The simulated scanner's true geometry (what a perfect calibration would recover).

Two 1280 x 800 IR cameras on a ~60 mm baseline, toed in towards 400 mm, with realistic lens
distortion; the stripe projector sits between them, slightly above the baseline, with its own
distortion.  All in mm, left camera optical frame (x right, y down, z forward).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from scanner.calib import ProjectorModel, StereoCalibration

__all__ = ["DEFAULT_IMAGE_SIZE", "default_rig", "rig_from_params", "rotation_y"]

DEFAULT_IMAGE_SIZE = (1280, 800)


def rotation_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _world_to_cam(center: np.ndarray, R_cam_from_left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, T such that x_cam = R x_left + T for a camera at ``center`` (left frame)."""
    return R_cam_from_left, -R_cam_from_left @ center


def default_rig(baseline_mm: float = 60.0, toe_in_deg: float = 4.0, serial: str = "SIM00001",
                projector_size: tuple[int, int] = (1280, 800),
                image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                projector_focal_px: float | None = None) -> StereoCalibration:
    """The simulator's ground-truth rig calibration (with the projector block).

    ``image_size``: camera (width, height) px; the focal length stays 1100 px and the principal
    point moves with the size (a taller sensor sees more, e.g. 1280 x 1024).
    ``projector_focal_px``: projector focal length (px; default 1350 x width / 1280, a cone
    narrower than the cameras'); about 760 at 1280 x 800 makes the pattern cover the whole
    view of both cameras at 300 mm (the "fills the frame" bench scenes)."""
    w, h = image_size
    dx, dy = (w - 1280) / 2.0, (h - 800) / 2.0
    K1 = np.array([[1100.0, 0, 643.7 + dx], [0, 1100.4, 398.2 + dy], [0, 0, 1]])
    D1 = np.array([-0.085, 0.062, 0.0004, -0.0003, -0.011])
    K2 = np.array([[1098.2, 0, 636.9 + dx], [0, 1098.5, 403.6 + dy], [0, 0, 1]])
    D2 = np.array([-0.079, 0.055, -0.0002, 0.0005, -0.008])
    # the right camera is rotated towards the left one (toe-in: its optical axis R^T e_z leans
    # towards -x, crossing the left camera's axis near baseline / tan(2 toe_in)) and slightly rolled
    rvec = np.array([0.0015, math.radians(2 * toe_in_deg), 0.002])
    R, _ = cv2.Rodrigues(rvec)
    c_right = np.array([baseline_mm, 0.4, -0.6])
    R, T = _world_to_cam(c_right, R)
    pw, ph = projector_size
    fp = 1350.0 * pw / 1280 if projector_focal_px is None else float(projector_focal_px)
    KP = np.array([[fp, 0, pw / 2 - 0.5 + 3.0], [0, fp, ph / 2 - 0.5 - 2.0], [0, 0, 1]])
    DP = np.array([-0.03, 0.01, 0.0, 0.0, 0.0])
    RP, _ = cv2.Rodrigues(np.array([0.001, math.radians(toe_in_deg), 0.0]))  # toed in likewise
    RP, TP = _world_to_cam(np.array([baseline_mm / 2, -8.0, 0.0]), RP)
    proj = ProjectorModel(pw, ph, KP, DP, RP, TP)
    return StereoCalibration(w, h, K1, D1, K2, D2, R, T, proj,
                             {"device_serial": serial, "source": "hil_sim ground truth"})


def rig_from_params(params: dict[str, str] | None = None) -> StereoCalibration:
    """The true rig of a simulated unit described by ``sim://`` URL parameters: ``serial``,
    ``baseline`` (mm, 20..200), ``toe_in`` (deg, 0..15), ``size`` (camera ``WxH`` px, e.g.
    ``1280x1024``; 64..4096 each) and ``proj_focal`` (projector focal length, px, 200..5000;
    about 760 floods the cameras' whole view, see :func:`default_rig`); others are ignored
    (``seed`` is the scene's seed and does not change the unit)."""
    from scanner.errors import ParameterError

    params = dict(params or {})
    kw: dict[str, object] = {}
    if "serial" in params:
        kw["serial"] = str(params["serial"])
    for key, arg, lo, hi in (("baseline", "baseline_mm", 20.0, 200.0), ("toe_in", "toe_in_deg", 0.0, 15.0)):
        if key in params:
            try:
                v = float(params[key])
            except ValueError as exc:
                raise ParameterError(f"URL parameter {key}={params[key]!r} is not a number") from exc
            if not (lo <= v <= hi):
                raise ParameterError(f"URL parameter {key}={v:g} is outside [{lo:g}, {hi:g}]")
            kw[arg] = v
    if "proj_focal" in params:
        try:
            fp = float(params["proj_focal"])
        except ValueError as exc:
            raise ParameterError(f"URL parameter proj_focal={params['proj_focal']!r} is not a number") \
                from exc
        if not (200.0 <= fp <= 5000.0):
            raise ParameterError(f"URL parameter proj_focal={fp:g} px is outside [200, 5000]")
        kw["projector_focal_px"] = fp
    if "size" in params:
        txt = str(params["size"]).lower()
        try:
            w, h = (int(t) for t in txt.split("x"))
        except ValueError as exc:
            raise ParameterError(f"URL parameter size={params['size']!r} must be WIDTHxHEIGHT px") from exc
        if not (64 <= w <= 4096 and 64 <= h <= 4096):
            raise ParameterError(f"URL parameter size={w}x{h} px is outside 64..4096 per side")
        kw["image_size"] = (w, h)
    return default_rig(**kw)  # type: ignore[arg-type]


def scaled_rig(rig: StereoCalibration, scale: float) -> StereoCalibration:
    """``rig`` with both cameras at ``scale`` x the resolution and the same field of view (for
    fast tests).  Pixel centres stay on integers: ``c' = (c + 0.5) * scale - 0.5``; the projector
    and the extrinsics are unchanged."""
    from dataclasses import replace

    def k(K: np.ndarray) -> np.ndarray:
        K = K.copy()
        K[0, 0] *= scale
        K[1, 1] *= scale
        K[0, 2] = (K[0, 2] + 0.5) * scale - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * scale - 0.5
        return K

    return replace(rig, image_width=int(rig.image_width * scale),
                   image_height=int(rig.image_height * scale), K1=k(rig.K1), K2=k(rig.K2))
