"""The ``sim://`` backend: a whole simulated unit behind the real driver code paths.

``sim://?scene=head&distance=350&seed=1&fps=120&noise=1&faults=serial_corrupt:0.01,usb_drop:0.05``

:class:`SimUnit` wires the simulated projector firmware (on a pty), the simulated sensor board
(a pyusb backend) and a frame source (the renderer) together; :func:`open_sim_scanner` returns
the very :class:`~scanner.usb.driver.UsbScanner` that drives hardware, given the pty path and the
pyusb backend, so serial and USB traffic go through pyserial and pyusb for real.  The returned
scanner has a ``sim`` attribute (the :class:`SimUnit`: ``faults``, ``unplug()``, ``plug()``,
``firmware``, ``board``, ``rig``) for tests.

Frame sources are pluggable per scene name (:func:`register_frame_source`): the default for
every scene is :class:`hil_sim.render.Renderer`, cached per (scene, distance, seed, noise) so
repeated opens and scans reuse its geometry.

URL parameters (all validated): ``scene``, ``distance`` (mm, 150..1500), ``baseline`` (mm),
``toe_in`` (deg), ``seed``, ``fps`` (1..1000, the cameras' rate), ``noise`` (0..10, sensor
noise scale), ``faults`` (see
:mod:`hil_sim.faults`), ``serial``, plus the driver's ``exposure`` (us), ``current`` (mA),
``attempts``, ``retry``, ``calibration`` (file), ``timeout`` (s).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hil_sim.faults import FaultConfig, FaultInjector
from hil_sim.firmware import ProjectorFirmware, PtyFirmware, SimClock
from hil_sim.sensorboard import FrameSource, SimSensorBoard, SimUsbBackend
from scanner.calib import StereoCalibration
from scanner.eeprom import pack_calibration
from scanner.errors import BackendUnavailableError, DeviceNotFoundError, ParameterError
from scanner.usb.driver import UsbScanner, calibration_from_url, find_boards, settings_from_url

__all__ = ["FRAME_SOURCES", "SimScanner", "SimUnit", "open_sim_scanner", "register_frame_source"]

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


class _RendererSource:
    """Adapter: :class:`hil_sim.render.Renderer` as a frame source."""

    def __init__(self, renderer: Any) -> None:
        self.renderer = renderer

    def render(self, img8: np.ndarray, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        return self.renderer.render_projector_image(img8, frame_index)

    def ground_truth(self) -> Any:
        return self.renderer.ground_truth


def _renderer_factory(
    *, scene: str, distance_mm: float, seed: int, noise: float, rig: StereoCalibration
) -> FrameSource:
    try:
        from hil_sim import render
    except ImportError as exc:
        raise BackendUnavailableError(
            f"sim:// scene {scene!r} needs hil_sim.render, which cannot be imported ({exc})"
        ) from exc
    try:
        sc = render.make_scene(scene, distance_mm, seed)
    except (KeyError, ValueError) as exc:
        raise ParameterError(f"sim:// scene {scene!r} is unknown ({exc})") from exc
    return _RendererSource(render.Renderer(sc, rig=rig, seed=seed, noise=noise))


def _board_factory(**kw: Any) -> FrameSource:
    from hil_sim.board import sim_frame_source

    return sim_frame_source(**kw)


#: scenes served by something other than the renderer's make_scene, imported lazily
_BUILTIN_SOURCES: dict[str, FrameSourceFactory] = {"charuco": _board_factory, "charuco_flat": _board_factory}


def frame_source(
    scene: str, distance_mm: float, seed: int, noise: float, rig: StereoCalibration
) -> FrameSource:
    """The (cached) frame source of a scene."""
    key = (scene, float(distance_mm), int(seed), float(noise), rig.calibration_id)
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
    factory = FRAME_SOURCES.get(scene) or _BUILTIN_SOURCES.get(scene, _renderer_factory)
    src = factory(scene=scene, distance_mm=distance_mm, seed=seed, noise=noise, rig=rig)
    with _CACHE_LOCK:
        _CACHE[key] = src
        while len(_CACHE) > 4:
            _CACHE.popitem(last=False)
    return src


class SimUnit:
    """One simulated scanner: device clock, projector firmware on a pty, sensor board on pyusb."""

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
    ) -> None:
        self.rig = rig
        self.serial = serial
        self.clock = SimClock()
        self.faults = faults or FaultConfig()
        self.injector = FaultInjector(self.faults, seed)
        psize = (rig.projector.width, rig.projector.height) if rig.projector is not None else (1280, 800)
        self.projector_size = psize
        blob = pack_calibration(rig)
        self.board = SimSensorBoard(
            serial=serial,
            source=source,
            clock=self.clock,
            faults=self.injector,
            projector_size=psize,
            image_size=image_size,
            fps=fps,
            eeprom=blob,
            on_unplug=self.unplug,
        )
        self.backend = SimUsbBackend()
        self.backend.attach(self.board)
        self.firmware = self._new_firmware()
        self.pty = PtyFirmware(self.firmware)
        self._replug_timer: threading.Timer | None = None
        self.unplugs = 0
        self.unplugged_at: float | None = None

    def _new_firmware(self) -> ProjectorFirmware:
        return ProjectorFirmware(
            serial=self.serial + "P",
            width=self.projector_size[0],
            height=self.projector_size[1],
            clock=self.clock,
            faults=self.injector,
            sink=self.board,
        )

    @property
    def plugged(self) -> bool:
        return self.board.plugged

    def ground_truth(self) -> Any:
        """The frame source's ground truth (renderer scenes), or ParameterError."""
        gt = getattr(self.board.source, "ground_truth", None)
        if gt is None:
            raise ParameterError("this frame source has no ground truth")
        return gt()

    def unplug(self) -> None:
        """The whole unit vanishes (USB cable pulled): board and projector port disappear."""
        if not self.board.plugged:
            return
        self.unplugs += 1
        self.unplugged_at = time.monotonic()  # host clock, for latency figures (bench)
        self.board.plugged = False
        self.backend.detach(self.board)
        self.pty.unplug()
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


class SimScanner(UsbScanner):
    """The USB driver, running against a :class:`SimUnit` (``self.sim``)."""

    def __init__(self, url: str, unit: SimUnit, **kw: Any) -> None:
        self.sim = unit
        super().__init__(url, unit.locate, backend_name="sim", **kw)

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
}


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
    faults = kwargs.pop("faults", None) or FaultConfig.parse(parsed.params.get("faults", ""))
    settings = settings_from_url(parsed)
    timeout_s = parsed.get_float("timeout", 5.0, 0.1, 600.0, " s")
    # the same true rig `scanner sim truth --device URL` reports for this URL
    rig = kwargs.pop("rig", None) or rig_from_params({**parsed.params, "serial": serial})
    src = kwargs.pop("frame_source", None) or frame_source(scene, distance, seed, noise, rig)
    calib = kwargs.pop("calibration", None) or calibration_from_url(parsed)
    unit = SimUnit(
        source=src,
        rig=rig,
        faults=faults,
        seed=seed,
        fps=fps,
        serial=serial,
        image_size=(rig.image_width, rig.image_height),
    )
    try:
        return SimScanner(url, unit, settings=settings, calibration=calib, timeout_s=timeout_s, **kwargs)
    except BaseException:
        unit.close()
        raise
