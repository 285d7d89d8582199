"""The ``sim://`` backend: a whole simulated unit behind the real driver code paths.

``sim://?scene=head&distance=350&seed=1&fps=120&noise=1&faults=serial_corrupt:0.01,usb_drop:0.05``

:class:`SimUnit` wires the simulated projector firmware (on a pty), the simulated sensor board
(a pyusb backend) and a frame source (the renderer) together; :func:`open_sim_scanner` returns
the very :class:`~scanner.backends.usb.UsbScanner` that drives hardware, given the pty path and the
pyusb backend, so serial and USB traffic go through pyserial and pyusb for real.  The returned
scanner has a ``sim`` attribute (the :class:`SimUnit`: ``faults``, ``unplug()``, ``plug()``,
``firmware``, ``board``, ``rig``) for tests.

Frame sources are pluggable per scene name (:func:`register_frame_source`): the default for
every scene is :class:`hil_sim.render.Renderer`, cached per (scene, distance, seed, noise) so
repeated opens and scans reuse its geometry.

URL parameters (all validated): ``scene``, ``distance`` (mm, 150..1500), ``baseline`` (mm),
``toe_in`` (deg), ``seed``, ``fps`` (1..1000, the cameras' rate), ``noise`` (0..10, sensor
noise scale), ``faults`` (see
:mod:`hil_sim.faults`), ``serial``, the optical defects ``defocus`` (projector defocus scale,
0.2..20, 1 = a good unit; rendered scenes only) and ``dead_stripe`` (``C0:C1[,R0:R1]``:
projector columns C0..C1-1, optionally only rows R0..R1-1, never light), plus the driver's
``exposure`` (us), ``current`` (mA), ``attempts``, ``retry``, ``calibration`` (file),
``timeout`` (s), and ``laser_log`` (a file: laser light per unplugged span, appended as JSON
lines by :mod:`hil_sim.laserwatch`, for soaks).

A live subject: ``motion`` and ``blink`` (the grammar of :func:`hil_sim.motion.parse_motion`;
each frame rendered at its own instant by :class:`hil_sim.live.LiveFrameSource`;
docs/simulator.md "Live subjects on the device").

Head pose (``scene=head`` only; :mod:`hil_sim.session`): ``yaw`` and ``pitch`` (deg, about the
head's own vertical / left-right axis through the neck), ``shift=X,Y,Z`` (mm), ``backdrop``
(mm, the static wall behind the head; default 650 when a pose is given, 0 = none), and
``yaws=Y0,Y1,...`` (deg): the head turns to the next yaw of the list after every completed
capture, cycling
(``pitch``/``shift`` apply to every pose; ``sway=MM`` adds the seeded per-pose sway and
``pitch_jitter=DEG`` the seeded per-pose pitch of ``scanner sim session --sway/--pitch``, the
same draws for the same ``seed``).  The backdrop stays put.  A live subject and a head pose
are not combined (ParameterError).

Exposure: a rendered scene's brightness follows the exposure the camera integrates (its
shutter time, capped by the projector's on-time) relative to :data:`REFERENCE_EXPOSURE_US`,
at which the renderer's radiometry is calibrated (``OpticsParams.white_level``: skin at
350 mm) - long exposures saturate, short ones are dark, as on hardware.

A running unit's scene can be changed with :meth:`SimScanner.set_scene` (the factory stage
moving artefacts in front of it); faults, defects, counters and the stored calibration stay.
"""

from __future__ import annotations

import collections
import inspect
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hil_sim.faults import FaultConfig, FaultInjector
from hil_sim.firmware import ProjectorFirmware, PtyFirmware, SimClock
from hil_sim.laserwatch import LaserWatch
from hil_sim.sensorboard import EEPROM_SIZE, FrameSource, SimSensorBoard, SimUsbBackend, TimedFrameSource
from scanner.backends.common import calibration_from_url, settings_from_url
from scanner.backends.usb import UsbScanner, find_boards
from scanner.calib import StereoCalibration
from scanner.capabilities import GroundTruth, GuidedOperator, InterlockTest, SceneControl, SceneRestore
from scanner.eeprom import pack_calibration
from scanner.errors import BackendUnavailableError, DeviceNotFoundError, ParameterError
from scanner.usb.pairing import PairRecord, pairing_offset

__all__ = [
    "FRAME_SOURCES",
    "REFERENCE_EXPOSURE_US",
    "OpticalDefects",
    "SimScanner",
    "SimUnit",
    "frame_source",
    "list_units",
    "open_sim_scanner",
    "register_frame_source",
]

log = logging.getLogger("hil_sim.device")

FrameSourceFactory = Callable[..., FrameSource]
#: scene name -> factory(scene=, distance_mm=, seed=, noise=, rig=) -> FrameSource
FRAME_SOURCES: dict[str, FrameSourceFactory] = {}
_CACHE: collections.OrderedDict[tuple[Any, ...], FrameSource] = collections.OrderedDict()
_CACHE_LOCK = threading.Lock()


def register_frame_source(scene: str, factory: FrameSourceFactory) -> None:
    """Plug in a frame source for ``scene`` (e.g. the calibration board under flood light)."""
    FRAME_SOURCES[scene] = factory
    with _CACHE_LOCK:
        for k in [k for k in _CACHE if k[0] == scene]:
            del _CACHE[k]


#: exposure (us) at which the renderer's radiometry is calibrated: the driver's default exposure
REFERENCE_EXPOSURE_US = 4000
_EXPOSURE_SCALE_RANGE = (0.01, 100.0)  # what hil_sim.render.Renderer.exposure_scale accepts


class _RendererSource:
    """Adapter: :class:`hil_sim.render.Renderer` as a frame source that models exposure."""

    def __init__(self, renderer: Any) -> None:
        self.renderer = renderer
        self._lock = threading.Lock()  # the exposure scale is renderer state, shared via the cache

    def render(self, img8: np.ndarray, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        return self.render_exposed(img8, frame_index, REFERENCE_EXPOSURE_US)

    def render_exposed(
        self, img8: np.ndarray, frame_index: int, exposure_us: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Both cameras' raw frames for ``exposure_us`` of integrated light (us)."""
        r = self.renderer
        lo, hi = _EXPOSURE_SCALE_RANGE
        scale = float(np.clip(r.optics.exposure_scale * exposure_us / REFERENCE_EXPOSURE_US, lo, hi))
        with self._lock:
            old = r.exposure_scale
            r.exposure_scale = scale
            try:
                return r.render_projector_image(img8, frame_index)
            finally:
                r.exposure_scale = old

    def ground_truth(self) -> Any:
        return self.renderer.ground_truth


def _takes_instant(fn: Callable[..., Any]) -> bool:
    """Whether a frame source's ``ground_truth`` takes the instant (a moving subject's does)."""
    try:
        return "reference_frame" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def _renderer_factory(
    *,
    scene: str,
    distance_mm: float,
    seed: int,
    noise: float,
    rig: StereoCalibration,
    optics: dict[str, Any] | None = None,
    **scene_params: Any,
) -> FrameSource:
    try:
        from hil_sim import render
    except ImportError as exc:
        raise BackendUnavailableError(
            f"sim:// scene {scene!r} needs hil_sim.render, which cannot be imported ({exc})"
        ) from exc
    try:
        sc = render.make_scene(scene, distance_mm, seed, **scene_params)
    except (KeyError, ValueError, TypeError) as exc:
        raise ParameterError(
            f"sim:// scene {scene!r} with parameters {scene_params or '{}'} is unknown or invalid ({exc})"
        ) from exc
    return _RendererSource(render.Renderer(sc, rig=rig, seed=seed, noise=noise, optics=optics))


def _board_factory(**kw: Any) -> FrameSource:
    from hil_sim.board import sim_frame_source

    return sim_frame_source(**kw)


#: scenes served by something other than the renderer's make_scene, imported lazily
_BUILTIN_SOURCES: dict[str, FrameSourceFactory] = {"charuco": _board_factory, "charuco_flat": _board_factory}


def frame_source(
    scene: str,
    distance_mm: float,
    seed: int,
    noise: float,
    rig: StereoCalibration,
    *,
    optics: dict[str, Any] | None = None,
    **scene_params: Any,
) -> FrameSource:
    """The (cached) frame source of a scene.

    ``optics``: :class:`hil_sim.render.OpticsParams` fields (rendered scenes only);
    ``scene_params``: the scene's own parameters (e.g. the plane artefact's ``width_mm``).
    """
    optics = {k: v for k, v in (optics or {}).items()}
    key = (
        scene,
        float(distance_mm),
        int(seed),
        float(noise),
        rig.calibration_id,
        tuple(sorted(optics.items())),
        tuple(sorted(scene_params.items())),
    )
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
    factory = FRAME_SOURCES.get(scene) or _BUILTIN_SOURCES.get(scene, _renderer_factory)
    extra: dict[str, Any] = dict(scene_params)
    if optics:
        extra["optics"] = optics
    try:
        src = factory(scene=scene, distance_mm=distance_mm, seed=seed, noise=noise, rig=rig, **extra)
    except TypeError as exc:
        if not extra:
            raise
        raise ParameterError(
            f"sim:// scene {scene!r} does not take {', '.join(sorted(extra))} ({exc}); "
            "optical defects like defocus need a rendered scene"
        ) from exc
    with _CACHE_LOCK:
        _CACHE[key] = src
        while len(_CACHE) > 4:
            _CACHE.popitem(last=False)
    return src


class OpticalDefects:
    """Defects of the simulated unit's optics (URL ``defocus``, ``dead_stripe``).

    ``defocus_scale``: projector defocus multiplier (:class:`hil_sim.render.OpticsParams`,
    1 = a good unit); ``dead``: projector regions that never light, each ``(col0, col1, row0,
    row1)`` in projector px, end exclusive.
    """

    def __init__(
        self, defocus_scale: float = 1.0, dead: tuple[tuple[int, int, int, int], ...] = ()
    ) -> None:
        if not (math.isfinite(defocus_scale) and 0.2 <= defocus_scale <= 20.0):
            raise ParameterError(f"defocus scale {defocus_scale} must be in 0.2..20 (1 = in focus)")
        self.defocus_scale = float(defocus_scale)
        self.dead = tuple(tuple(int(v) for v in d) for d in dead)

    @property
    def optics(self) -> dict[str, Any]:
        """The renderer optics overrides these defects need ({} for none)."""
        return {} if self.defocus_scale == 1.0 else {"defocus_scale": self.defocus_scale}

    def __bool__(self) -> bool:
        return bool(self.optics or self.dead)

    def apply(self, img8: np.ndarray) -> np.ndarray:
        """The projector image as the defective projector emits it."""
        if not self.dead:
            return img8
        out = np.array(img8, copy=True)
        for c0, c1, r0, r1 in self.dead:
            out[r0:r1, c0:c1] = 0
        return out

    @staticmethod
    def parse_dead_stripe(text: str, projector_size: tuple[int, int]) -> tuple[int, int, int, int]:
        """``C0:C1[,R0:R1]`` -> (col0, col1, row0, row1); projector px, end exclusive."""
        pw, ph = projector_size
        parts = text.split(",")
        if len(parts) not in (1, 2):
            raise ParameterError(
                f"URL parameter dead_stripe={text!r} must be C0:C1 or C0:C1,R0:R1 "
                "(projector columns, optionally rows; end exclusive)"
            )
        out: list[int] = []
        for part, what, size in zip(parts + [f"0:{ph}"] * (2 - len(parts)), ("columns", "rows"), (pw, ph)):
            a, sep, b = part.partition(":")
            try:
                lo, hi = int(a), int(b)
            except ValueError:
                raise ParameterError(
                    f"URL parameter dead_stripe={text!r}: {what} {part!r} must be START:END "
                    "(whole projector pixels, end exclusive)"
                ) from None
            if not sep or not (0 <= lo < hi <= size):
                raise ParameterError(
                    f"URL parameter dead_stripe={text!r}: {what} {part!r} must satisfy "
                    f"0 <= START < END <= {size} (the projector is {pw} x {ph} px)"
                )
            out += [lo, hi]
        return out[0], out[1], out[2], out[3]

    @classmethod
    def from_url(cls, parsed: Any, projector_size: tuple[int, int]) -> OpticalDefects:
        defocus = parsed.get_float("defocus", 1.0, 0.2, 20.0)
        text = parsed.params.get("dead_stripe", "")
        dead = (cls.parse_dead_stripe(text, projector_size),) if text else ()
        return cls(defocus, dead)

    def to_dict(self) -> dict[str, Any]:
        return {"defocus_scale": self.defocus_scale, "dead": [list(d) for d in self.dead]}


class _UnitSource(TimedFrameSource):
    """What the board renders from: the scene's frame source behind the unit's projector defects."""

    def __init__(self, inner: FrameSource, defects: OpticalDefects) -> None:
        self.inner = inner
        self.defects = defects

    def render(self, img8: np.ndarray, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        return self.inner.render(self.defects.apply(img8), frame_index)

    def render_exposed(
        self, img8: np.ndarray, frame_index: int, exposure_us: int
    ) -> tuple[np.ndarray, np.ndarray]:
        fn = getattr(self.inner, "render_exposed", None)
        if callable(fn):
            return fn(self.defects.apply(img8), frame_index, exposure_us)  # type: ignore[no-any-return]
        return self.render(img8, frame_index)

    def render_timed(self, img8: np.ndarray, frame_index: int, exposure_us: int, seq_frame: int,
                     n_frames: int, period_s: float) -> tuple[np.ndarray, np.ndarray]:
        """A live subject's frame at its instant; a still scene ignores the time."""
        if isinstance(self.inner, TimedFrameSource):
            return self.inner.render_timed(self.defects.apply(img8), frame_index, exposure_us, seq_frame,
                                           n_frames, period_s)
        return self.render_exposed(img8, frame_index, exposure_us)

    def prepare(self, n_frames: int, period_s: float) -> None:
        if isinstance(self.inner, TimedFrameSource):
            self.inner.prepare(n_frames, period_s)


#: serial -> host ``time.monotonic()`` (s) when a unit that was closed while unplugged (with
#: ``replug`` > 0) comes back: opening its URL before then finds no unit, as with hardware, so a
#: daemon's reconnect sees the whole unplugged span rather than a fresh unit at once
_AWAY: dict[str, float] = {}
_AWAY_LOCK = threading.Lock()


def _check_away(serial: str) -> None:
    """DeviceNotFoundError while unit ``serial`` is still unplugged (see :data:`_AWAY`)."""
    now = time.monotonic()
    with _AWAY_LOCK:
        back = _AWAY.get(serial)
        if back is not None and now >= back:
            del _AWAY[serial]
            back = None
    if back is not None:
        raise DeviceNotFoundError(f"simulated unit {serial} is unplugged (back in {back - now:.1f} s)")


class SimUnit:
    """One simulated scanner: device clock, projector firmware on a pty, sensor board on pyusb.

    ``seed`` and ``noise`` are those of its scenes (:meth:`SimScanner.set_scene` keeps them);
    ``defects``: :class:`OpticalDefects` of the projector (applied to every scene).
    """

    def __init__(
        self,
        *,
        source: FrameSource,
        rig: StereoCalibration,
        faults: FaultConfig | None = None,
        seed: int = 1,
        fps: int = 120,
        serial: str = "SIM00001",
        image_size: tuple[int, int] = (1280, 800),
        noise: float = 1.0,
        defects: OpticalDefects | None = None,
        laser_log: str | None = None,
    ) -> None:
        self.rig = rig
        self.serial = serial
        self.seed = int(seed)
        self.noise = float(noise)
        self.defects = defects or OpticalDefects()
        self.source = source
        #: (scene name, distance mm, scene params) of the scene in view, None if unknown
        self.scene: tuple[str, float, dict[str, Any]] | None = None
        self.clock = SimClock()
        self.faults = faults or FaultConfig()
        self.injector = FaultInjector(self.faults, seed)
        psize = (rig.projector.width, rig.projector.height) if rig.projector is not None else (1280, 800)
        self.projector_size = psize
        blob = pack_calibration(rig)
        self.board = SimSensorBoard(
            serial=serial,
            source=_UnitSource(source, self.defects),
            clock=self.clock,
            faults=self.injector,
            projector_size=psize,
            image_size=image_size,
            fps=fps,
            eeprom=blob,
            on_unplug=self.unplug,
        )
        # factory provisioning: the board's EEPROM names its projector (docs/protocol.md part 3)
        rec = PairRecord(serial, self.projector_serial).pack()
        off = pairing_offset(EEPROM_SIZE)
        self.board.eeprom[off : off + len(rec)] = rec
        # what a live subject's frame source needs to time each frame (hil_sim.live)
        self.board.sequence_info = lambda: (len(self.firmware.slots), int(self.firmware.period_us))
        self.backend = SimUsbBackend()
        self.backend.attach(self.board)
        #: the projector's trigger line, observed: laser light per unplugged span (hil_sim.laserwatch)
        self.laser = LaserWatch(self.board, serial=serial, log_path=laser_log)
        self.firmware = self._new_firmware()
        self.pty = PtyFirmware(self.firmware)
        self._replug_timer: threading.Timer | None = None
        self.unplugs = 0
        self.unplugged_at: float | None = None
        #: head poses of a ``yaws=`` URL (scene params each), the next one's index, and the
        #: frame source of the pose built last (pose index -> source)
        self.pose_cycle: list[dict[str, Any]] = []
        self.pose_index = 0
        self.pose_sources: dict[int, FrameSource] = {}

    def _new_firmware(self) -> ProjectorFirmware:
        return ProjectorFirmware(
            serial=self.projector_serial,
            width=self.projector_size[0],
            height=self.projector_size[1],
            clock=self.clock,
            faults=self.injector,
            sink=self.laser,
        )

    @property
    def projector_serial(self) -> str:
        """The serial number of this unit's projector (what the board's pairing names)."""
        return self.serial + "P"

    @property
    def plugged(self) -> bool:
        return self.board.plugged

    def set_source(self, source: FrameSource) -> None:
        """Render from another frame source (the unit's defects still apply); between scans."""
        self.source = source
        self.board.set_source(_UnitSource(source, self.defects))

    def ground_truth(self, reference_frame: float | None = None) -> Any:
        """The frame source's ground truth (renderer scenes), or ParameterError; a moving
        subject's at sequence position ``reference_frame`` (a cloud's stated instant; None: the
        middle of the sequence), a still scene's whatever it is."""
        gt = getattr(self.source, "ground_truth", None)
        if gt is None:
            raise ParameterError("this frame source has no ground truth")
        return gt(reference_frame) if reference_frame is not None and _takes_instant(gt) else gt()

    def unplug(self) -> None:
        """The whole unit vanishes (USB cable pulled): board and projector port disappear."""
        if not self.board.plugged:
            return
        self.unplugs += 1
        self.unplugged_at = time.monotonic()  # host clock, for latency figures (bench)
        # power is gone first: the projector's firmware thread is stopped (joined) before the
        # unplugged span opens, so a trigger its last tick was already emitting counts as light
        # while plugged, not as light in the span (under load that tick could land after the cut)
        self.pty.unplug()
        self.laser.cut(self.firmware)
        self.board.plugged = False
        self.backend.detach(self.board)
        delay = float(self.faults.replug)
        if delay > 0:
            self._replug_timer = threading.Timer(delay, self.plug)
            self._replug_timer.daemon = True
            self._replug_timer.start()

    def plug(self) -> None:
        """Plug the unit back in: the projector powers up fresh (patterns lost), EEPROM kept."""
        if self.board.plugged:
            return
        self.board.streaming = False
        self.board.plugged = True
        self.backend.attach(self.board)
        self.firmware = self._new_firmware()
        self.pty.firmware = self.firmware
        self.pty.plug()
        self.laser.restore("replug")

    def locate(self) -> tuple[str, Any]:
        if not self.board.plugged:
            raise DeviceNotFoundError(f"simulated unit {self.serial} is unplugged")
        devs = find_boards(self.backend, self.serial)
        if not devs:
            raise DeviceNotFoundError(f"simulated unit {self.serial} not found on its USB backend")
        return self.pty.path, devs[0]

    def close(self) -> None:
        if self._replug_timer is not None:
            self._replug_timer.cancel()
        self.pty.close()
        if not self.board.plugged and self.unplugged_at is not None and self.faults.replug > 0:
            with _AWAY_LOCK:
                _AWAY[self.serial] = self.unplugged_at + float(self.faults.replug)
        self.laser.close()


class SimScanner(UsbScanner, SceneControl, SceneRestore, InterlockTest, GuidedOperator, GroundTruth):
    """The USB driver, running against a :class:`SimUnit` (``self.sim``).

    Beyond the USB driver's capabilities it declares scene control (the factory stage), the
    interlock test (a simulated fixture) and a guided-calibration operator (the simulated person
    holding the board, on the board scenes)."""

    def __init__(self, url: str, unit: SimUnit, **kw: Any) -> None:
        self.sim = unit
        super().__init__(url, unit.locate, backend_name="sim", **kw)

    def _capture_full(self, timeout_s: float) -> Any:
        # ``yaws=``: the head turns to the next pose of the cycle before each capture (only
        # while the URL's head is in view: a factory-stage scene or a self-test is left alone)
        u = self.sim
        if len(u.pose_cycle) > 1 and u.source in u.pose_sources.values():
            k = u.pose_index % len(u.pose_cycle)
            name, d, _ = u.scene or ("head", 350.0, {})
            if k not in u.pose_sources:
                u.pose_sources.clear()  # one posed renderer held at a time (~350 MB each), not cached
                u.pose_sources[k] = _renderer_factory(scene=name, distance_mm=d, seed=u.seed, noise=u.noise,
                                                      rig=u.rig, optics=u.defects.optics or None,
                                                      **u.pose_cycle[k])
            u.set_source(u.pose_sources[k])
            u.scene = (name, d, dict(u.pose_cycle[k]))
            self.log.info("head pose %d of %d: %s", k, len(u.pose_cycle), u.pose_cycle[k])
            out = super()._capture_full(timeout_s)
            u.pose_index += 1  # only a completed capture moves on: a failed one is retried at this pose
            return out
        return super()._capture_full(timeout_s)

    def set_scene(self, scene: str, distance_mm: float | None = None, **params: Any) -> None:
        """Put another scene in front of the running unit (the factory stage moving artefacts).

        ``scene``: a scene name as in the URL; ``distance_mm``: 150..1500 mm (default: the
        current scene's); ``params``: the scene's own parameters (e.g. ``width_mm`` of the
        plane).  The unit's seed, noise and optical defects are kept, as are its faults,
        counters, uploaded patterns and stored calibration.  Call it between scans.
        """
        if not isinstance(scene, str) or not scene.replace("_", "").replace("-", "").isalnum():
            raise ParameterError(f"scene {scene!r} is not a scene name")
        if distance_mm is None:
            distance_mm = self.sim.scene[1] if self.sim.scene is not None else 350.0
        d = float(distance_mm)
        if not (math.isfinite(d) and 150.0 <= d <= 1500.0):
            raise ParameterError(f"scene distance {distance_mm} mm is outside 150..1500 mm")
        src = frame_source(
            scene, d, self.sim.seed, self.sim.noise, self.sim.rig, optics=self.sim.defects.optics, **params
        )
        with self._lock:
            self.sim.set_source(src)
            self.sim.scene = (scene, d, dict(params))
        self.log.info("scene set to %s at %g mm %s", scene, d, params or "")

    def scene_snapshot(self) -> object:
        """The frame source and scene description in view now (for :meth:`restore_scene`)."""
        with self._lock:
            return (self.sim.source, self.sim.scene)

    def restore_scene(self, snapshot: object) -> None:
        """Put back the scene saved by :meth:`scene_snapshot` (the same frame source object)."""
        source, scene = snapshot  # type: ignore[misc]
        with self._lock:
            self.sim.set_source(source)
            self.sim.scene = scene
        self.log.info("scene restored to %s", scene[0] if scene else "the URL's scene")

    def scene_geometry(self) -> dict[str, Any]:
        """Exact geometry of the scene in view (mm, left camera frame; ``hil_sim.scenes``)."""
        return dict(self.sim.ground_truth().geometry)

    def true_points(self, reference_frame: float | None = None) -> np.ndarray | None:
        """The renderer's true surface points per left pixel (float32 (H, W, 3) mm, left camera
        frame, NaN where nothing is hit) at sequence position ``reference_frame`` (a moving
        subject; None: the middle of the sequence), or None for frame sources without ground truth."""
        with self._lock:
            try:
                gt = self.sim.ground_truth(reference_frame)
            except ParameterError:
                return None
        return np.asarray(gt.left.points, np.float32)

    def interlock_test(self, timeout_s: float = 0.5) -> dict[str, Any]:
        """The factory interlock test: the simulated fixture opens the cover with the laser on
        and times the cut-off on the device clock (:class:`hil_sim.interlock.SimInterlockFixture`)."""
        from hil_sim.interlock import SimInterlockFixture

        return SimInterlockFixture(self).run(timeout_s=timeout_s)

    def calibration_operator(self) -> Callable[[object], None] | None:
        """The simulated person's ``follow(guidance)`` when the scene is the hand-held board."""
        follow = getattr(self.sim.source, "follow", None)  # the board scene's frame source only
        return follow if callable(follow) else None

    def _close(self) -> None:
        try:
            super()._close()
        finally:
            self.sim.close()


SIM_KEYS = {
    "scene",
    "distance",
    "seed",
    "fps",
    "noise",
    "faults",
    "serial",
    "exposure",
    "current",
    "attempts",
    "retry",
    "calibration",
    "timeout",
    "baseline",
    "toe_in",
    "defocus",
    "dead_stripe",
    "laser_log",
    "yaw",
    "pitch",
    "shift",
    "yaws",
    "sway",
    "pitch_jitter",
    "backdrop",
    "motion",
    "blink",
}
POSE_URL_KEYS = ("yaw", "pitch", "shift", "yaws", "sway", "pitch_jitter", "backdrop")


def pose_cycle_from_url(parsed: Any, scene: str, seed: int) -> list[dict[str, Any]]:
    """The head poses a ``sim://`` URL asks for (module docstring): ``[]`` when none, one dict of
    scene parameters (``yaw``, ``pitch``, ``shift`` tuple mm, ``backdrop`` mm) per pose
    otherwise; ParameterError naming the parameter."""
    from hil_sim.session import parse_shift, session_poses

    given = [k for k in POSE_URL_KEYS if k in parsed.params]
    if not given:
        return []
    if scene != "head":
        raise ParameterError(f"URL parameter {given[0]} needs scene=head (the head is what turns), "
                             f"not scene={scene}")
    yaw = parsed.get_float("yaw", 0.0, -90.0, 90.0, " deg")
    pitch = parsed.get_float("pitch", 0.0, -30.0, 30.0, " deg")
    sway = parsed.get_float("sway", 0.0, 0.0, 50.0, " mm")
    jitter = parsed.get_float("pitch_jitter", 0.0, 0.0, 30.0, " deg")
    backdrop = parsed.get_float("backdrop", 650.0, 0.0, 3000.0, " mm")
    try:
        shift = parse_shift(parsed.params.get("shift"))
    except ParameterError as exc:
        raise ParameterError(f"URL parameter {exc}") from exc
    if "yaws" in parsed.params:
        if "yaw" in parsed.params:
            raise ParameterError("URL parameters yaw and yaws exclude each other (yaws is the cycle)")
        text = parsed.params["yaws"]
        try:
            yaws = [float(x) for x in text.split(",") if x.strip()]
        except ValueError as exc:
            raise ParameterError(f"URL parameter yaws={text!r} must be comma-separated degrees") from exc
        if not yaws or len(yaws) > 360 or not all(math.isfinite(y) and abs(y) <= 90 for y in yaws):
            raise ParameterError(f"URL parameter yaws={text!r} must be 1..360 yaws within [-90, 90] deg")
    else:
        if sway or jitter:
            raise ParameterError("URL parameters sway and pitch_jitter need yaws= (per-pose draws)")
        yaws = [yaw]
    poses = session_poses(yaws, sway, jitter, seed)
    out = []
    for p in poses:
        pp = float(p["pitch"]) + pitch
        if abs(pp) > 30:
            raise ParameterError(f"URL parameters pitch + pitch_jitter reach {pp:g} deg, outside [-30, 30]")
        sh = np.asarray(p["shift"]) + shift
        out.append({"yaw": float(p["yaw"]), "pitch": pp, "shift": tuple(float(x) for x in sh),
                    "backdrop": backdrop})
    return out


def open_sim_scanner(url: str, parsed: Any, **kwargs: Any) -> SimScanner:
    """Open ``sim://?...`` (see module docstring). Keyword overrides: ``frame_source``, ``rig``,
    ``faults`` (FaultConfig), ``calibration``, ``projector_kw``."""
    from hil_sim.rig import rig_from_params

    parsed.check_keys(SIM_KEYS)
    if parsed.location not in ("", "/"):
        raise ParameterError(f"sim:// takes no location, got {parsed.location!r} (use sim://?scene=...)")
    scene = parsed.params.get("scene", "head")
    if not scene.replace("_", "").replace("-", "").isalnum():
        raise ParameterError(f"URL parameter scene={scene!r} is not a scene name")
    distance = parsed.get_float("distance", 350.0, 150.0, 1500.0, " mm")
    seed = parsed.get_int("seed", 1, 0, 2**31 - 1)
    fps = parsed.get_int("fps", 120, 1, 1000)
    noise = parsed.get_float("noise", 1.0, 0.0, 10.0)
    serial = parsed.params.get("serial", "SIM00001")
    if not (1 <= len(serial) <= 16 and serial.isalnum()):
        raise ParameterError(f"URL parameter serial={serial!r} must be 1-16 letters/digits")
    _check_away(serial)
    faults = kwargs.pop("faults", None) or FaultConfig.parse(parsed.params.get("faults", ""))
    settings = settings_from_url(parsed)
    timeout_s = parsed.get_float("timeout", 5.0, 0.1, 600.0, " s")
    # the same true rig `scanner sim truth --device URL` reports for this URL
    rig = kwargs.pop("rig", None) or rig_from_params({**parsed.params, "serial": serial})
    psize = (rig.projector.width, rig.projector.height) if rig.projector is not None else (1280, 800)
    defects = OpticalDefects.from_url(parsed, psize)
    given = kwargs.pop("frame_source", None)
    if given is not None and defects.optics:
        raise ParameterError("URL parameter defocus needs the simulator's renderer, not a given frame_source")
    from hil_sim.motion import parse_motion

    try:
        model = parse_motion(parsed.params.get("motion", ""), parsed.params.get("blink", ""))
    except ParameterError as exc:
        raise ParameterError(f"URL parameter motion/blink: {exc}") from exc
    poses = pose_cycle_from_url(parsed, scene, seed)
    if given is not None and (poses or not model.static):
        raise ParameterError("URL head-pose and motion/blink parameters need the simulator's renderer, "
                             "not a given frame_source")
    if poses and not model.static:
        raise ParameterError("URL parameters motion/blink and a head pose (yaw, pitch, shift, yaws ...) "
                             "cannot be combined")
    if given is None and not model.static:
        from hil_sim.live import live_frame_source

        src = live_frame_source(scene, distance, seed, noise, rig, model, optics=defects.optics)
    else:
        src = given or frame_source(scene, distance, seed, noise, rig, optics=defects.optics,
                                    **(poses[0] if poses else {}))
    calib = kwargs.pop("calibration", None) or calibration_from_url(parsed)
    unit = SimUnit(
        source=src,
        rig=rig,
        faults=faults,
        seed=seed,
        fps=fps,
        serial=serial,
        image_size=(rig.image_width, rig.image_height),
        noise=noise,
        defects=defects,
        laser_log=parsed.params.get("laser_log") or None,
    )
    unit.scene = (scene, distance, dict(poses[0]) if poses else {})
    if len(poses) > 1:
        unit.pose_cycle = poses
        unit.pose_sources = {0: src}
    try:
        return SimScanner(url, unit, settings=settings, calibration=calib, timeout_s=timeout_s, **kwargs)
    except BaseException:
        unit.close()
        raise


def list_units() -> list[dict[str, Any]]:
    """The simulated unit, always available (for ``scanner devices``)."""
    return [{"backend": "sim", "url": "sim://?scene=head", "serial": "SIM00001",
             "note": "simulated unit (always available)"}]
