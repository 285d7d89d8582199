"""A live subject in front of the simulated unit (``sim://?scene=head&motion=...&blink=...``).

:class:`LiveFrameSource` is a time-aware frame source for the sensor board
(:class:`hil_sim.sensorboard.TimedFrameSource`): each triggered frame renders the subject at the
pose of that frame's instant (:mod:`hil_sim.motion`).  Time of a frame, as in
:func:`hil_sim.motion.frame_times`: the frame's **sequence position** ``k`` (its pattern tag: the
driver tags frame ``k`` of the sequence with ``k``) at the projector's configured period
``T``, relative to the middle of the sequence: ``t_k = (k - (N - 1) / 2) T``, ``N`` = the number
of patterns uploaded to the projector (the sequence).  So a frame that the driver re-shoots in a
partial retry sees the pose of its place in the sequence, and **every scan sees the same motion**
(the subject returns to its reference pose between scans): scans are repeatable, and the
per-frame geometry (one :class:`hil_sim.render.Renderer` per distinct pose, ~1 s at 640 x 400,
4-5 s at 1280 x 800 on a loaded machine) is cached across scans (LRU of ``max_poses``,
default 24: one 18-frame sequence plus flood frames), built when streaming starts
(:meth:`LiveFrameSource.prepare`, before the projector is armed: a set-up of seconds inside a
run would starve the host's projector heartbeat and trip the watchdog).  A frame whose tag is not a sequence
position (a flood-lit pair, ``NO_PATTERN``) is rendered at the reference pose.

Ground truth (:meth:`LiveFrameSource.ground_truth`): the surface at the instant a cloud states
(its ``reference_frame``: by default the mean of the codec's phase frames, docs/reconstruction.md
"Which instant a cloud represents"), as in :func:`hil_sim.motion.simulate_motion_capture`; without
one, the middle of the sequence.
"""

from __future__ import annotations

import collections
import logging
import threading
from typing import Any

import numpy as np

from hil_sim.motion import MotionModel, blink_scene, posed_scene
from hil_sim.render import Renderer
from hil_sim.scenes import Scene
from hil_sim.sensorboard import TimedFrameSource
from scanner.calib import StereoCalibration
from scanner.errors import ParameterError

__all__ = ["LiveFrameSource", "live_frame_source"]

log = logging.getLogger("hil_sim.live")

#: exposure (us) at which the renderer's radiometry is calibrated (hil_sim.device re-exports it)
_REFERENCE_EXPOSURE_US = 4000
_EXPOSURE_SCALE_RANGE = (0.01, 100.0)


class LiveFrameSource(TimedFrameSource):
    """Renders ``scene`` moving by ``model`` (see module docstring); models exposure like the
    static renderer source (brightness relative to 4000 us)."""

    def __init__(self, scene: Scene, model: MotionModel, rig: StereoCalibration, *, seed: int = 1,
                 noise: float = 1.0, optics: dict[str, Any] | None = None, max_poses: int = 24) -> None:
        if model.blink is not None:
            self._closed: Scene | None = blink_scene(scene, model.lid_mm)  # ParameterError off the head
        else:
            self._closed = None
        if max_poses < 2:
            raise ParameterError(f"max_poses={max_poses} must be >= 2")
        self.scene, self.model, self.rig = scene, model, rig
        self.seed, self.noise, self.optics = int(seed), float(noise), optics
        self.max_poses = int(max_poses)
        self._renderers: collections.OrderedDict[tuple[Any, ...], Renderer] = collections.OrderedDict()
        self._lock = threading.Lock()
        #: (frames in the sequence, period s) of the last timed render, for the ground truth
        self.last_sequence: tuple[int, float] | None = None
        self.renders = 0

    # -- poses ---------------------------------------------------------------------------------
    def _renderer(self, t: float, lids: bool) -> Renderer:
        m = self.model
        R, d = m.rotation(t), m.offset(t)
        key = (bool(lids), tuple(np.round(R.ravel(), 12)), tuple(np.round(d, 9)))
        with self._lock:
            r = self._renderers.get(key)
            if r is not None:
                self._renderers.move_to_end(key)
                return r
        src = self._closed if lids and self._closed is not None else self.scene
        r = Renderer(posed_scene(src, R, d), self.rig, None, self.seed, self.noise, self.optics)
        with self._lock:
            self._renderers[key] = r
            while len(self._renderers) > self.max_poses:
                self._renderers.popitem(last=False)
        return r

    @staticmethod
    def frame_time(seq_frame: int, n_frames: int, period_s: float) -> tuple[float, float]:
        """(t s from the reference instant, fractional frame index for the lids) of sequence
        position ``seq_frame``; outside ``0..n_frames-1``: the reference instant."""
        mid = (n_frames - 1) / 2.0
        if not (0 <= seq_frame < n_frames):
            return 0.0, mid
        return (seq_frame - mid) * period_s, float(seq_frame)

    # -- FrameSource -----------------------------------------------------------------------------
    def render(self, img8: np.ndarray, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        """A frame at the reference pose (an untimed caller)."""
        return self.render_timed(img8, frame_index, _REFERENCE_EXPOSURE_US, -1, 0, 0.0)

    def render_exposed(self, img8: np.ndarray, frame_index: int, exposure_us: int
                       ) -> tuple[np.ndarray, np.ndarray]:
        return self.render_timed(img8, frame_index, exposure_us, -1, 0, 0.0)

    def render_timed(self, img8: np.ndarray, frame_index: int, exposure_us: int, seq_frame: int,
                     n_frames: int, period_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Both cameras' raw frames of sequence position ``seq_frame`` of ``n_frames`` taken every
        ``period_s`` s, ``exposure_us`` of integrated light."""
        t, fi = self.frame_time(seq_frame, n_frames, period_s)
        if n_frames > 0:
            self.last_sequence = (int(n_frames), float(period_s))
        r = self._renderer(t, self.model.lids_closed(fi))
        lo, hi = _EXPOSURE_SCALE_RANGE
        scale = float(np.clip(r.optics.exposure_scale * exposure_us / _REFERENCE_EXPOSURE_US, lo, hi))
        with self._lock:  # the exposure scale is renderer state
            old = r.exposure_scale
            r.exposure_scale = scale
            try:
                self.renders += 1
                return r.render_projector_image(img8, frame_index)
            finally:
                r.exposure_scale = old

    def prepare(self, n_frames: int, period_s: float) -> None:
        """Build the renderer of every pose of an ``n_frames`` sequence at ``period_s`` (called
        when streaming starts, before the projector is armed: a renderer set-up takes seconds,
        which must not fall inside the armed projector's heartbeat watchdog)."""
        if n_frames <= 0 or n_frames > self.max_poses:
            return
        for k in range(n_frames):
            t, fi = self.frame_time(k, n_frames, period_s)
            self._renderer(t, self.model.lids_closed(fi))

    def ground_truth(self, reference_frame: float | None = None) -> Any:
        """The surface at sequence position ``reference_frame`` (fractional frame index of the
        last sequence rendered: the instant a cloud states, its ``reference_frame``,
        docs/reconstruction.md "Which instant a cloud represents"); None: the middle of that
        sequence (lids open when none was rendered)."""
        n, period = self.last_sequence if self.last_sequence is not None else (0, 0.0)
        if reference_frame is None or n <= 0:
            lids = n > 0 and self.model.lids_closed((n - 1) / 2.0)
            return self._renderer(0.0, lids).ground_truth
        k = float(reference_frame)
        if not (np.isfinite(k) and 0 <= k <= n - 1):
            raise ParameterError(f"reference_frame={reference_frame} is outside the {n}-frame sequence")
        return self._renderer((k - (n - 1) / 2.0) * period, self.model.lids_closed(k)).ground_truth


def live_frame_source(scene: str, distance_mm: float, seed: int, noise: float, rig: StereoCalibration,
                      model: MotionModel, *, optics: dict[str, Any] | None = None) -> LiveFrameSource:
    """The :class:`LiveFrameSource` of a named scene (``hil_sim.scenes.make_scene``)."""
    from hil_sim.scenes import make_scene

    try:
        sc = make_scene(scene, distance_mm, seed)
    except (KeyError, ValueError, TypeError) as exc:
        raise ParameterError(f"sim:// scene {scene!r} is unknown or invalid ({exc})") from exc
    return LiveFrameSource(sc, model, rig, seed=seed, noise=noise, optics=optics)
