"""A live subject: the scene moves (and blinks) while the sequence is projected.

Motion model (:class:`MotionModel`), all in the LEFT camera frame, mm, seconds:

* ``drift_mm_s``: constant velocity (vx, vy, vz) mm/s (lateral x/y, axial z = away from the unit);
* ``tremor_mm`` at ``tremor_hz``: a 3-D sinusoid of amplitude ``tremor_mm`` on each axis (phases
  0, 2 pi / 3, 4 pi / 3 on x, y, z);
* ``breath_mm`` at ``breath_hz``: an axial (z) sinusoid;
* ``turn_deg_s``: a head turn (yaw about the vertical y axis through the scene centre);
* ``blink``: frames ``k0 <= i < k1`` of the sequence see the eyelids closed (head scene only:
  a lid of ``lid_mm`` closes over each eye opening, :func:`blink_scene`).

Time (the model's clock): frame ``i`` of an ``F``-frame sequence at ``fps`` is taken at
``t_i = (i - (F - 1) / 2) / fps``: ``t = 0`` is the middle of the sequence, where the pose is the
identity.  The pose of frame ``i`` maps the scene's points ``X`` to ``R_i (X - c) + c + d_i``
(``c``: the scene centre).  The **ground truth** is the surface at the instant a reconstruction
of the capture states it represents (docs/reconstruction.md "Which instant a cloud represents"):
by default the sequence codec's reference frame ``k_ref`` (the mean index of its output phase
frames, :meth:`scanner.codecs.base.Codec.reference_frames`: 13.5 for the default 18-frame
phase + Gray set, whose phase frames are 10..17), i.e. the scene posed at
``t_ref = (k_ref - (F - 1) / 2) / fps`` with the lids as they are at frame ``k_ref``;
:attr:`MotionResult.truth_at` gives it at any other instant (e.g. the middle, for a cloud
reconstructed with ``ReconstructParams(motion_reference="middle")``).

URL / CLI grammar (:func:`parse_motion`): ``motion=drift:2,tremor:0.05@8hz`` - comma-separated
terms ``drift:V[@x|y|z]`` (mm/s, default axis x; repeat for several axes), ``axial:V`` (= drift
along z), ``tremor:A[@Fhz]`` (mm, default 8 Hz), ``breath:A[@Fhz]`` (mm, default 0.25 Hz),
``turn:W`` (deg/s); ``blink=K0:K1`` (frame indices, end exclusive).

Rendering (:func:`simulate_motion_capture`) re-casts the whole geometry (both cameras, shadows,
visibility) for every distinct pose - the honest way: a moving face changes depth, shading and
occlusion per frame.  The scene is posed by wrapping its primitives (:class:`PosedPrimitive`:
rays are moved into the body frame), so meshes are never rebuilt except for the closed-lid head.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from hil_sim.render import GroundTruth, Renderer, SimResult
from hil_sim.rig import default_rig
from hil_sim.scenes import MeshPrimitive, Primitive, Scene, make_scene
from hil_sim.sensor import SensorModel
from scanner.calib import StereoCalibration
from scanner.capture import Capture
from scanner.errors import ParameterError
from scanner.patterns import PatternSet, Sequence, default_pattern_set, render_frame

__all__ = [
    "MotionModel",
    "MotionResult",
    "PosedPrimitive",
    "blink_scene",
    "frame_times",
    "parse_motion",
    "posed_scene",
    "simulate_motion_capture",
]

log = logging.getLogger("hil_sim.motion")

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class MotionModel:
    """Rigid motion of the subject plus an optional blink (see module docstring)."""

    drift_mm_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tremor_mm: float = 0.0
    tremor_hz: float = 8.0
    breath_mm: float = 0.0
    breath_hz: float = 0.25
    turn_deg_s: float = 0.0
    blink: tuple[int, int] | None = None
    lid_mm: float = 2.0

    def __post_init__(self) -> None:
        def need(ok: bool, what: str) -> None:
            if not ok:
                raise ParameterError(f"motion: {what}")

        need(len(self.drift_mm_s) == 3 and all(math.isfinite(v) and abs(v) <= 500 for v in self.drift_mm_s),
             f"drift {self.drift_mm_s} mm/s must be 3 finite values within +-500")
        for name, lo, hi in (("tremor_mm", 0, 10), ("breath_mm", 0, 20), ("tremor_hz", 0.01, 100),
                             ("breath_hz", 0.01, 10), ("lid_mm", 0, 10)):
            v = getattr(self, name)
            need(math.isfinite(v) and lo <= v <= hi, f"{name}={v} must be in [{lo}, {hi}]")
        need(math.isfinite(self.turn_deg_s) and abs(self.turn_deg_s) <= 720,
             f"turn {self.turn_deg_s} deg/s must be within +-720")
        if self.blink is not None:
            k0, k1 = self.blink
            need(0 <= k0 < k1, f"blink frames {k0}:{k1} must satisfy 0 <= k0 < k1")

    @property
    def moving(self) -> bool:
        """True when the pose changes with time."""
        return bool(any(self.drift_mm_s) or self.tremor_mm or self.breath_mm or self.turn_deg_s)

    @property
    def static(self) -> bool:
        return not self.moving and self.blink is None

    def offset(self, t: float) -> np.ndarray:
        """Translation d(t) (mm, left frame) at time ``t`` (s from the reference instant); d(0) = 0."""
        d = np.asarray(self.drift_mm_s, np.float64) * t
        if self.tremor_mm:
            ph = np.array([0.0, 2 * math.pi / 3, 4 * math.pi / 3])
            d = d + self.tremor_mm * (np.sin(2 * math.pi * self.tremor_hz * t + ph) - np.sin(ph))
        if self.breath_mm:
            d[2] += self.breath_mm * math.sin(2 * math.pi * self.breath_hz * t)
        return d

    def rotation(self, t: float) -> np.ndarray:
        """Rotation R(t) about the scene centre (yaw about y); R(0) = I."""
        a = math.radians(self.turn_deg_s * t)
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])

    def velocity(self, t: float = 0.0) -> np.ndarray:
        """Translational velocity (mm/s) at ``t`` (numerical derivative of :meth:`offset`)."""
        h = 1e-4
        return (self.offset(t + h) - self.offset(t - h)) / (2 * h)

    def lids_closed(self, frame: float) -> bool:
        """Whether the lids are closed at (fractional) frame index ``frame``."""
        return self.blink is not None and self.blink[0] <= frame < self.blink[1]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["drift_mm_s"] = list(self.drift_mm_s)
        d["blink"] = list(self.blink) if self.blink is not None else None
        return d


_KNOWN = "drift, axial, tremor, breath, turn"
_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"


def parse_motion(motion: str | None = "", blink: str | None = "") -> MotionModel:
    """The :class:`MotionModel` of a URL's ``motion`` and ``blink`` values (module docstring);
    :class:`~scanner.errors.ParameterError` naming the term that is wrong."""
    drift = [0.0, 0.0, 0.0]
    kw: dict[str, Any] = {}
    for term in [t.strip() for t in (motion or "").split(",") if t.strip()]:
        name, sep, val = term.partition(":")
        name = name.strip().lower()
        if not sep:
            raise ParameterError(f"motion term {term!r} needs NAME:VALUE ({_KNOWN})")
        m = re.fullmatch(rf"\s*({_NUM})\s*(?:@\s*([^\s]+))?\s*", val)
        if m is None:
            raise ParameterError(f"motion term {term!r}: {val!r} is not a number[@qualifier]")
        v, q = float(m.group(1)), m.group(2)
        if name in ("drift", "axial"):
            axis = "z" if name == "axial" else (q or "x").lower()
            if name == "axial" and q is not None:
                raise ParameterError(f"motion term {term!r}: axial takes no @axis (it is z)")
            if axis not in _AXES:
                raise ParameterError(f"motion term {term!r}: axis {axis!r} must be x, y or z")
            drift[_AXES[axis]] += v
        elif name in ("tremor", "breath"):
            kw[f"{name}_mm"] = v
            if q is not None:
                fm = re.fullmatch(rf"({_NUM})\s*hz", q.lower())
                if fm is None:
                    raise ParameterError(f"motion term {term!r}: frequency {q!r} must read like 8hz")
                kw[f"{name}_hz"] = float(fm.group(1))
        elif name == "turn":
            if q is not None:
                raise ParameterError(f"motion term {term!r}: turn takes deg/s only")
            kw["turn_deg_s"] = v
        else:
            raise ParameterError(f"motion term {name!r} is unknown (known: {_KNOWN})")
    bl = None
    if blink:
        m = re.fullmatch(r"\s*(\d+)\s*:\s*(\d+)\s*", blink)
        if m is None:
            raise ParameterError(f"blink={blink!r} must be K0:K1 (frame indices, end exclusive)")
        bl = (int(m.group(1)), int(m.group(2)))
    return MotionModel(drift_mm_s=(drift[0], drift[1], drift[2]), blink=bl, **kw)


def frame_times(n_frames: int, fps: float) -> np.ndarray:
    """Time (s) of each frame on the pose clock (0 = the middle of the sequence, module docstring)."""
    if not (math.isfinite(fps) and 1 <= fps <= 100000):
        raise ParameterError(f"fps={fps} must be in [1, 100000]")
    return (np.arange(n_frames, dtype=np.float64) - (n_frames - 1) / 2.0) / float(fps)


class PosedPrimitive(Primitive):
    """``inner`` moved rigidly: body point ``X`` appears at ``R X + t`` (mm, left frame)."""

    def __init__(self, inner: Primitive, R: np.ndarray, t: np.ndarray) -> None:
        self.inner = inner
        self.R = np.asarray(R, np.float64)
        self.t = np.asarray(t, np.float64)
        self.skin = inner.skin
        self.name = inner.name

    def _body(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        o = np.broadcast_to(np.asarray(o, np.float64), np.shape(d))
        return np.ascontiguousarray((o - self.t) @ self.R), np.ascontiguousarray(np.asarray(d) @ self.R)

    def intersect(self, o, d, pixel_angle=0.0):
        ob, db = self._body(o, d)
        t, n, al = self.inner.intersect(ob, db, pixel_angle)
        return t, n @ self.R.T, al

    def intersect_t(self, o, d):
        ob, db = self._body(o, d)
        return self.inner.intersect_t(ob, db)

    def geometry(self) -> dict[str, Any]:
        return self.inner.geometry()


def _centre(scene: Scene) -> np.ndarray:
    g = scene.geometry
    for key in ("center_mm",):
        if key in g and np.shape(g[key]) == (3,):
            return np.asarray(g[key], np.float64)
    return np.array([0.0, 0.0, float(scene.params.get("distance_mm", 350.0))])


def posed_scene(scene: Scene, R: np.ndarray, d: np.ndarray) -> Scene:
    """``scene`` rotated by ``R`` about its centre and moved by ``d`` (mm); geometry unchanged
    (it describes the reference pose)."""
    c = _centre(scene)
    R = np.asarray(R, np.float64)
    t = c + np.asarray(d, np.float64) - R @ c
    if np.allclose(R, np.eye(3)) and not np.any(d):
        return scene
    prims: list[Primitive] = [PosedPrimitive(p, R, t) for p in scene.primitives]
    return Scene(scene.name, prims, scene.params, scene.geometry)


def _lid_bump(scene: Scene, lid_mm: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-vertex radial displacement (mm) of the closed lids and the head mesh, or None."""
    if scene.name != "head" or not scene.primitives or not isinstance(scene.primitives[0], MeshPrimitive):
        return None
    mesh = scene.primitives[0]
    g, p = scene.geometry, scene.params
    c = np.asarray(g["center_mm"], np.float64)
    R = np.asarray(g["rotation"], np.float64)
    local = (mesh.vertices - c) @ R
    r = np.linalg.norm(local, axis=1)
    dirs = local / r[:, None]
    u = np.arctan2(dirs[:, 0], -dirs[:, 2])
    v = np.arcsin(np.clip(dirs[:, 1], -1, 1))
    sep = float(p.get("eye_sep", 0.33))
    bump = np.zeros(len(r))
    for sgn in (-1, 1):  # the eye opening: narrower than the socket, centred on the eyeball
        bump += np.exp(-0.5 * ((u - sgn * sep) / 0.075) ** 4) * np.exp(-0.5 * ((v + 0.06) / 0.035) ** 4)
    bump *= lid_mm
    return bump, dirs @ R.T


_BLINK_CACHE: dict[tuple[int, float], Scene] = {}


def blink_scene(scene: Scene, lid_mm: float = 2.0) -> Scene:
    """The head with both lids closed: the eye openings raised by up to ``lid_mm`` (mm, radially,
    flat-topped over the opening).  Other scenes have no eyes: :class:`ParameterError`."""
    key = (id(scene), float(lid_mm))
    hit = _BLINK_CACHE.get(key)
    if hit is not None:
        return hit
    lb = _lid_bump(scene, lid_mm)
    if lb is None:
        raise ParameterError(f"blink needs the head scene (scene {scene.name!r} has no eyes)")
    bump, radial = lb
    mesh = scene.primitives[0]
    assert isinstance(mesh, MeshPrimitive)
    closed = MeshPrimitive(mesh.vertices + bump[:, None] * radial, mesh.triangles, mesh.vertex_albedo,
                           mesh.skin)
    out = Scene(scene.name, [closed, *scene.primitives[1:]], {**scene.params, "lids": "closed"},
                scene.geometry)
    _BLINK_CACHE.clear()
    _BLINK_CACHE[key] = out
    return out


@dataclass
class MotionResult(SimResult):
    """A :class:`SimResult` of a moving subject: ``poses`` per frame (``t_s``, ``R``, ``d_mm``,
    ``lids_closed``), ``motion`` (the model), ``fps``; ``eye_region`` (H, W) bool of the left
    camera: pixels whose surface the lids move (blink only, else None)."""

    poses: list[dict[str, Any]] = field(default_factory=list)
    motion: MotionModel = field(default_factory=MotionModel)
    fps: float = 120.0
    eye_region: np.ndarray | None = None
    #: the instant of :attr:`ground_truth`, fractional frame index from the first frame
    reference_frame: float = 0.0
    #: ``truth_at(k)``: the ground truth at fractional frame index ``k`` (a fresh render)
    truth_at: Callable[[float], GroundTruth] | None = None


def simulate_motion_capture(scene: str | Scene = "head", distance_mm: float = 350.0, seed: int = 1,
                            motion: MotionModel | str | None = None, fps: float = 120.0,
                            rig: StereoCalibration | None = None,
                            pattern_set: PatternSet | Sequence | None = None, noise: float = 1.0,
                            optics: dict[str, Any] | None = None, sensor: SensorModel | None = None,
                            blink: str | None = None, reference_frame: float | None = None,
                            **scene_params: Any) -> MotionResult:
    """Render a capture of a moving ``scene`` (frame ``i`` at its own pose, see module docstring).

    ``motion``: a :class:`MotionModel` or its URL text (``blink`` then the blink text); the
    ground truth is the scene at fractional frame index ``reference_frame`` (default: the
    sequence codec's reference frame, the instant its clouds state).  Frame noise is keyed as in
    :class:`hil_sim.render.Renderer` (seed, frame, camera), so a static model renders the very
    frames of :func:`hil_sim.render.simulate_capture`."""
    model = motion if isinstance(motion, MotionModel) else parse_motion(motion, blink)
    rig = rig if rig is not None else default_rig()
    if pattern_set is None:
        assert rig.projector is not None
        pattern_set = default_pattern_set(rig.projector.width, rig.projector.height)
    seq = pattern_set.sequence() if isinstance(pattern_set, PatternSet) else pattern_set
    base = make_scene(scene, distance_mm, seed, **scene_params) if isinstance(scene, str) else scene
    n = len(seq)
    if model.blink is not None and model.blink[1] > n:
        raise ParameterError(f"blink frames {model.blink[0]}:{model.blink[1]} exceed the {n}-frame sequence")
    closed = blink_scene(base, model.lid_mm) if model.blink is not None else None
    times = frame_times(n, fps)
    renderers: dict[tuple[Any, ...], Renderer] = {}

    def renderer(t: float, lids: bool) -> Renderer:
        R, d = model.rotation(t), model.offset(t)
        key = (bool(lids), tuple(np.round(R.ravel(), 12)), tuple(np.round(d, 9)))
        r = renderers.get(key)
        if r is None:
            src = closed if lids and closed is not None else base
            r = Renderer(posed_scene(src, R, d), rig, sensor, seed, noise, optics)
            if len(renderers) > 2:  # a moving subject never repeats a pose; keep memory flat
                renderers.pop(next(iter(renderers)))
            renderers[key] = r
        return r

    mid = (n - 1) / 2.0
    k_ref = float(seq.codec.reference_frame(seq)) if reference_frame is None else float(reference_frame)
    if not (math.isfinite(k_ref) and 0 <= k_ref <= n - 1):
        raise ParameterError(f"reference_frame={reference_frame} must be within the {n}-frame sequence")
    t_ref = (k_ref - mid) / float(fps)

    def truth_at(k: float) -> GroundTruth:
        t = (float(k) - mid) / float(fps)
        src = closed if model.lids_closed(k) and closed is not None else base
        return Renderer(posed_scene(src, model.rotation(t), model.offset(t)), rig, sensor, seed, noise,
                        optics).ground_truth

    ref = renderer(t_ref, model.lids_closed(k_ref))
    truth = ref.ground_truth
    eye = None
    if closed is not None:
        other_src = closed if not model.lids_closed(k_ref) else base
        other = Renderer(posed_scene(other_src, model.rotation(t_ref), model.offset(t_ref)), rig, sensor,
                         seed, noise, optics)
        a, b = truth.left.points, other.ground_truth.left.points
        diff = np.linalg.norm(a - b, axis=2)
        eye = (np.nan_to_num(diff, nan=0.0) > 0.02) | (np.isfinite(a[..., 0]) != np.isfinite(b[..., 0]))
    left = np.empty((n, ref.height, ref.width), np.uint16)
    right = np.empty_like(left)
    poses = []
    for i in range(n):
        lids = model.lids_closed(i)
        r = renderer(float(times[i]), lids)
        left[i], right[i] = r.render_projector_image(render_frame(seq, i), i)
        poses.append({"frame": i, "t_s": float(times[i]), "R": model.rotation(float(times[i])).tolist(),
                      "d_mm": model.offset(float(times[i])).tolist(), "lids_closed": lids})
    info = dict(truth.info)
    info["motion"] = {"model": model.to_dict(), "fps": float(fps), "reference_instant_s": t_ref,
                      "reference_frame": k_ref, "poses": poses,
                      "note": "ground truth = the surface at reference_frame (fractional frame index; "
                              "reference_instant_s on the pose clock, 0 = the middle of the sequence)"}
    gt = GroundTruth(truth.left, truth.right, info)
    meta = {"device_serial": rig.metadata.get("device_serial", "SIM"), "simulated": True, "fps": float(fps),
            "simulator": {"scene": base.name, "distance_mm": float(distance_mm), "seed": int(seed),
                          "noise": float(noise), "motion": model.to_dict()}}
    cap = Capture(seq, left, right, rig, ref.sensor.bit_depth, meta)
    return MotionResult(cap, gt, {}, poses, model, float(fps), eye, k_ref, truth_at)
