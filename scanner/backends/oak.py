"""The ``oak://`` backend: a Luxonis OAK stereo module (two OV9282) plus our projector.

``oak://?mxid=ID&projector=/dev/ttyACM0[&exposure=us][&current=mA][&fps=N][&calibration=FILE]``

* :func:`build_pipeline` builds the device graph for depthai 3.x: two mono cameras on
  CAM_B (left) / CAM_C (right), 1280 x 800 GRAY8 outputs, manual exposure, external-trigger
  *snapshot* mode (``setExternalTrigger(1, 0)``: one frame per FSIN pulse, none without one;
  ``FrameSyncMode.INPUT`` is for continuous streaming at a trigger cadence matching the sensor
  FPS, where a frame made without a pulse would silently shift every pattern).  It needs a device:
  ``dai.Pipeline()`` without one blocks ~11 s, so unit tests never call it.
* :func:`calibration_from_handler` converts the module's on-device
  ``dai.CalibrationHandler`` into our :class:`~scanner.calib.StereoCalibration` (depthai
  stores translations in **centimetres**; ours are millimetres) and
  :func:`handler_from_calibration` goes the other way.
* :class:`FramePairer` pairs left/right frames on the host by device timestamp (both sensors
  are exposed by the same trigger pulse).  OAK frames carry no pattern index, so the k-th
  pair is taken as sequence frame k only after :func:`check_sequence` has confirmed it: every
  pair on the projector's pulse grid (a stray frame lies off it, a dropped pulse leaves a
  gap), consecutive sequence numbers, and the sequence's white frame brighter than its black
  one (the marker pair).  A sequence that fails is rescanned, never reconstructed.
  :class:`OakScanner` drives the projector over serial (DISARM after every run, also when it
  fails) and reads the two output queues; the queues are injectable, so the host side is
  tested with a fake source.

What only hardware can confirm: that the OV9282 pair really starts exposures on the
FSIN pulse in snapshot mode at 120 fps with 1280 x 800 GRAY8, the trigger-to-exposure latency,
that no frame is produced without a pulse, and the on-device calibration's values.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import logging
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from scanner.backends.common import ScanSettings, calibration_from_url, sequence_profiles, settings_from_url
from scanner.calib import StereoCalibration
from scanner.capture import Capture
from scanner.device import DeviceInfo, Scanner, ScanResult
from scanner.errors import (
    BackendUnavailableError,
    CalibrationError,
    DeviceTimeoutError,
    ParameterError,
    ScannerError,
)
from scanner.patterns import Sequence, default_pattern_set
from scanner.projector import protocol as P  # noqa: N812
from scanner.projector.client import SerialProjector
from scanner.roles import translate_error
from scanner.usb.bulk import USB_SPEEDS

__all__ = [
    "OAK_SIZE",
    "FramePairer",
    "OakFrame",
    "OakScanner",
    "build_pipeline",
    "calibration_from_handler",
    "check_oak_usb_speed",
    "check_sequence",
    "handler_from_calibration",
    "open_oak_scanner",
]

log = logging.getLogger("scanner.backends.oak")

OAK_SIZE = (1280, 800)
CM_TO_MM = 10.0


def _dai() -> Any:
    # depthai prints a USB warning on stdout at import when no USB access exists (containers);
    # keep it quiet unless the user asked for its logs
    os.environ.setdefault("DEPTHAI_LEVEL", "error")
    try:
        import depthai as dai
    except ImportError as exc:
        raise BackendUnavailableError(f"oak:// needs depthai 3.x, which cannot be imported ({exc})") from exc
    return dai


def build_pipeline(
    pipeline: Any,
    *,
    fps: float = 120.0,
    exposure_us: int = 4000,
    iso: int = 400,
    size: tuple[int, int] = OAK_SIZE,
) -> tuple[Any, Any]:
    """Add the two triggered mono cameras to ``pipeline`` (a device pipeline); returns the
    (left, right) output queues.  Never called by unit tests (it needs a device)."""
    dai = _dai()
    queues = []
    for socket in (dai.CameraBoardSocket.CAM_B, dai.CameraBoardSocket.CAM_C):
        cam = pipeline.create(dai.node.Camera).build(socket)
        ctrl = cam.initialControl
        ctrl.setManualExposure(int(exposure_us), int(iso))
        # snapshot mode: one frame per rising edge on FSIN, no frame without a pulse
        ctrl.setExternalTrigger(1, 0)
        out = cam.requestOutput(size, dai.ImgFrame.Type.GRAY8, fps=float(fps))
        queues.append(out.createOutputQueue(maxSize=64, blocking=False))
    return queues[0], queues[1]


def _orthonormal(R: np.ndarray) -> np.ndarray:
    u, _s, vt = np.linalg.svd(np.asarray(R, np.float64))
    out = u @ vt
    if np.linalg.det(out) < 0:
        raise CalibrationError("OAK extrinsic rotation is a reflection")
    return out


def calibration_from_handler(
    handler: Any, *, size: tuple[int, int] = OAK_SIZE, serial: str = ""
) -> StereoCalibration:
    """Our calibration (mm, left = CAM_B) from a ``dai.CalibrationHandler``."""
    dai = _dai()
    S = dai.CameraBoardSocket
    w, h = size
    try:
        K1 = np.array(handler.getCameraIntrinsics(S.CAM_B, w, h), np.float64)
        K2 = np.array(handler.getCameraIntrinsics(S.CAM_C, w, h), np.float64)
        D1 = np.array(handler.getDistortionCoefficients(S.CAM_B), np.float64)
        D2 = np.array(handler.getDistortionCoefficients(S.CAM_C), np.float64)
        E = np.array(handler.getCameraExtrinsics(S.CAM_B, S.CAM_C), np.float64)
        models = [handler.getDistortionModel(sock) for sock in (S.CAM_B, S.CAM_C)]
    except RuntimeError as exc:
        raise CalibrationError(f"OAK calibration lacks the stereo pair (CAM_B, CAM_C): {exc}") from exc
    if E.shape != (4, 4):
        raise CalibrationError(f"OAK extrinsics have shape {E.shape}, expected 4x4")
    for name, m in zip(("CAM_B (left)", "CAM_C (right)"), models):
        if m != dai.CameraModel.Perspective:
            raise CalibrationError(
                f"OAK calibration of {name} uses the {getattr(m, 'name', m)} distortion model; only "
                "Perspective (OpenCV rational/tangential) is read correctly - recalibrate the module "
                "with our board (scanner calibrate) or pass calibration=FILE"
            )
    K1[2] = K2[2] = (0.0, 0.0, 1.0)
    K1[1, 0] = K2[1, 0] = 0.0
    meta = {"source": "OAK CalibrationHandler"}
    if serial:
        meta["device_serial"] = serial
    return StereoCalibration(
        w, h, K1, D1, K2, D2, _orthonormal(E[:3, :3]), E[:3, 3] * CM_TO_MM, metadata=meta
    )


def handler_from_calibration(calib: StereoCalibration) -> Any:
    """A ``dai.CalibrationHandler`` holding ``calib`` (translation converted to cm)."""
    dai = _dai()
    S = dai.CameraBoardSocket
    h = dai.CalibrationHandler()
    for sock, K, D in ((S.CAM_B, calib.K1, calib.D1), (S.CAM_C, calib.K2, calib.D2)):
        h.setCameraIntrinsics(sock, K.tolist(), int(calib.image_width), int(calib.image_height))
        d14 = np.zeros(14)
        d14[: min(14, D.size)] = D[:14]
        h.setDistortionCoefficients(sock, d14.tolist())
    T_cm = (calib.T / CM_TO_MM).tolist()
    h.setCameraExtrinsics(S.CAM_B, S.CAM_C, calib.R.tolist(), T_cm, T_cm)
    h.setStereoLeft(S.CAM_B, np.eye(3).tolist())
    h.setStereoRight(S.CAM_C, np.eye(3).tolist())
    return h


@dataclass
class OakFrame:
    """One frame from an OAK output queue: camera 0/1, device timestamp (us), GRAY8 image."""

    camera: int
    sequence_num: int
    timestamp_us: int
    image: np.ndarray


class FrameQueue(Protocol):
    """What the scanner needs of a depthai output queue (or a fake)."""

    def tryGet(self) -> Any: ...


def to_oak_frame(camera: int, msg: Any) -> OakFrame:
    """An ``ImgFrame`` (or a fake with the same getters) as an :class:`OakFrame`."""
    ts = msg.getTimestampDevice()
    us = int(ts.total_seconds() * 1e6) if hasattr(ts, "total_seconds") else int(ts)
    return OakFrame(camera, int(msg.getSequenceNum()), us, np.asarray(msg.getFrame()))


class FramePairer:
    """Pair left/right frames whose device timestamps differ by less than ``tolerance_us``."""

    def __init__(self, tolerance_us: int) -> None:
        self.tolerance_us = int(tolerance_us)
        self._waiting: dict[int, collections.deque[OakFrame]] = {
            0: collections.deque(),
            1: collections.deque(),
        }
        self.unpaired = 0

    def feed(self, frame: OakFrame) -> tuple[OakFrame, OakFrame] | None:
        other = self._waiting[1 - frame.camera]
        while other:
            o = other[0]
            dt = frame.timestamp_us - o.timestamp_us
            if abs(dt) <= self.tolerance_us:
                other.popleft()
                return (frame, o) if frame.camera == 0 else (o, frame)
            if dt > 0:  # the other camera's oldest frame has no partner: drop it
                other.popleft()
                self.unpaired += 1
                continue
            break
        self._waiting[frame.camera].append(frame)
        return None

    def flush(self) -> int:
        n = sum(len(q) for q in self._waiting.values())
        self.unpaired += n
        for q in self._waiting.values():
            q.clear()
        return n


def _markers(seq: Sequence) -> tuple[int, int] | None:
    """(white, black) frame positions of the sequence: the pattern-identifying marker pair."""
    try:
        white, black = seq.indices("white"), seq.indices("black")
    except Exception:
        return None
    return (int(white[0]), int(black[0])) if white and black else None


def check_sequence(
    pairs: list[tuple[OakFrame, OakFrame]],
    period_us: int,
    expected: int,
    markers: tuple[int, int] | None = None,
    *,
    marker_contrast: float = 5.0,
) -> str | None:
    """Why the frame pairs of one run cannot be taken as sequence frames 0..expected-1 (None
    when they can): a count that differs from the pulses sent, a pair off the projector's
    pulse grid of ``period_us`` (a stray frame, or a dropped pulse shifting the rest), a jump in
    a camera's sequence numbers (a frame lost in the queue), or marker frames out of place
    (``markers``: positions of the white and the black frame, whose mean must differ by
    ``marker_contrast`` grey levels in both cameras)."""
    if len(pairs) != expected:
        return f"{len(pairs)} frame pairs for {expected} trigger pulses"
    if not pairs:
        return None
    t0 = pairs[0][0].timestamp_us
    for k, (a, _b) in enumerate(pairs):
        off = a.timestamp_us - t0 - k * period_us
        if abs(off) > period_us / 4:
            return (
                f"frame pair {k} lies {off:+d} us off the {period_us} us pulse grid (a frame made "
                "without a pulse, or a dropped pulse)"
            )
    for cam in (0, 1):
        nums = [p[cam].sequence_num for p in pairs]
        jumps = [b - a for a, b in itertools.pairwise(nums) if b - a != 1]
        if jumps:
            return f"camera {cam} sequence numbers jump by {jumps[0]} (frames lost or extra)"
    if markers is not None:
        w, b = markers
        if max(w, b) < expected:
            for cam in (0, 1):
                mw = float(np.mean(pairs[w][cam].image))
                mb = float(np.mean(pairs[b][cam].image))
                if mw < mb + marker_contrast:
                    return (
                        f"camera {cam}: the white marker frame ({w}, mean {mw:.1f}) is not brighter "
                        f"than the black one ({b}, mean {mb:.1f}): frames do not match patterns"
                    )
    return None


class OakScanner(Scanner):
    """OAK cameras + our serial projector.  ``queues``: (left, right) output queues."""

    backend = "oak"

    def __init__(
        self,
        url: str,
        *,
        projector: SerialProjector,
        queues: tuple[FrameQueue, FrameQueue],
        calibration: StereoCalibration,
        settings: ScanSettings | None = None,
        serial: str = "",
        timeout_s: float = 5.0,
        fps: int = 120,
        on_close: Callable[[], None] | None = None,
        sequence: Sequence | None = None,
    ) -> None:
        super().__init__(url, timeout_s=timeout_s)
        self.projector = projector
        self.queues = queues
        self.calib = calibration
        self.settings = settings or ScanSettings()
        self.serial = serial
        self.fps = fps
        self._on_close = on_close
        self._seq = sequence
        self._uploaded: dict[int, bool] = {}
        self.total_counters: collections.Counter[str] = collections.Counter()

    def _info(self) -> DeviceInfo:
        pi = self.projector.identity
        return DeviceInfo(
            self.url,
            self.backend,
            self.serial or pi.serial,
            firmware=f"projector {pi.firmware}",
            hardware_revision=pi.hardware_revision,
            extra={"projector_serial": pi.serial, "max_fps": self.fps},
        )

    def _sequence(self) -> Sequence:
        if self._seq is None:
            pi = self.projector.identity
            self._seq = default_pattern_set(pi.width, pi.height).sequence()
        return self._seq

    def _calibration(self) -> StereoCalibration:
        return self.calib

    def _status(self) -> dict[str, Any]:
        return {
            "url": self.url,
            "backend": self.backend,
            "projector": self.projector.status().to_dict(),
            "counters": dict(self.total_counters),
        }

    def _drain(self) -> None:
        for q in self.queues:
            while q.tryGet() is not None:
                pass

    def _period_us(self) -> int:
        """Trigger period of the projector's sequence (us)."""
        return int(np.ceil(1e6 / (self.settings.fps or self.fps)))

    def _get(self, q: FrameQueue) -> Any:
        try:
            return q.tryGet()
        except Exception as exc:  # depthai: RuntimeError / MessageQueue.QueueException
            raise translate_error(exc, f"{self.url}: OAK frame queue") from exc

    def _project(
        self,
        profiles: list[np.ndarray],
        slots: list[int],
        timeout_s: float,
        counters: collections.Counter[str],
    ) -> list[tuple[OakFrame, OakFrame]]:
        s = self.settings
        period = self._period_us()
        for slot in set(slots):
            if not self._uploaded.get(slot):
                self.projector.upload_profile(slot, profiles[slot])
                self._uploaded[slot] = True
        frames = [P.SeqFrame(slot, s.exposure_us, i) for i, slot in enumerate(slots)]
        self.projector.configure_sequence(period, frames)
        self.projector.set_laser_current(s.current_ma)
        for q in self.queues:
            while self._get(q) is not None:
                pass
        pairer = FramePairer(period // 2)
        pairs: list[tuple[OakFrame, OakFrame]] = []
        try:
            self.projector.arm()
            self.projector.start()
            t_end = time.monotonic() + len(slots) * period / 1e6 + s.grace_s
            last = time.monotonic()
            any_data = False
            while len(pairs) < len(slots):
                got = False
                for cam, q in enumerate(self.queues):
                    msg = self._get(q)
                    if msg is not None:
                        got = True
                        pair = pairer.feed(to_oak_frame(cam, msg))
                        if pair is not None:
                            pairs.append(pair)
                now = time.monotonic()
                if got:
                    last = now
                    any_data = True
                # stragglers: 0.2 s of silence after the expected end, once anything came
                elif (any_data and now > t_end and now - last > 0.2) or now - last > timeout_s:
                    break
                else:
                    time.sleep(0.001)
        finally:
            # docs/protocol.md: after each run the driver sends DISARM (the laser driver stays
            # off between runs), on the exception path too - without masking that exception
            failing = sys.exc_info()[1] is not None
            try:
                self.projector.disarm()
            except ScannerError as exc:
                if not failing:
                    raise
                self.log.warning("DISARM after a failed run failed too: %s", exc)
        counters["oak_unpaired_frames"] += pairer.unpaired + pairer.flush()
        return pairs

    def _scan(self, *, timeout_s: float) -> ScanResult:
        with self._lock:
            self._check_open()
            seq = self._sequence()
            profiles = sequence_profiles(seq)
            counters: collections.Counter[str] = collections.Counter()
            before = collections.Counter(self.projector.counters)
            slots = list(range(len(seq)))
            markers = _markers(seq)
            why = ""
            for attempt in range(self.settings.max_attempts):
                if attempt:
                    counters["rescans"] += 1
                pairs = self._project(profiles, slots, timeout_s, counters)
                bad = check_sequence(pairs, self._period_us(), len(slots), markers)
                if bad is None:
                    break
                # without per-frame pattern indices a suspect sequence cannot be patched: rerun all
                why = bad
                counters["oak_short_sequences" if len(pairs) < len(slots) else "oak_shifted_sequences"] += 1
                self.log.warning("%s: sequence rejected (%s); rescanning", self.url, bad)
            else:
                if len(pairs) < len(slots):
                    raise DeviceTimeoutError(
                        f"{self.url}: {len(pairs)} of {len(slots)} frame pairs after "
                        f"{self.settings.max_attempts} attempts ({why})"
                    )
                raise ScannerError(
                    f"{self.url}: no sequence whose frames match the projector's pulses after "
                    f"{self.settings.max_attempts} attempts ({why}); check that the cameras run in "
                    "external-trigger snapshot mode and the FSIN wiring",
                    code="trigger_sync",
                )
            for k, v in (collections.Counter(self.projector.counters) - before).items():
                counters[k] += v
            left = np.stack([a.image for a, _ in pairs]).astype(np.uint16)
            right = np.stack([b.image for _, b in pairs]).astype(np.uint16)
            ts = [a.timestamp_us for a, _ in pairs]
            meta = {
                "device": {"url": self.url, "backend": "oak", "serial": self.serial},
                "device_timestamps_us": ts,
                "device_timestamps_right_us": [b.timestamp_us for _, b in pairs],
                "recovered": {k: int(v) for k, v in counters.items() if v},
            }
            cap = Capture(seq, left, right, self.calib, 8, meta)
            self.total_counters.update(counters)
            res = ScanResult(
                next(self._scan_ids),
                cap,
                device_timestamps_us=ts,
                counters={k: int(v) for k, v in counters.items() if v},
            )
            res.timings_ms["device_sequence"] = (max(ts) - min(ts) + self.settings.exposure_us) / 1e3
            res.counters["attempts"] = attempt + 1
            return res

    def _capture(self, *, timeout_s: float) -> Capture:
        return self._scan(timeout_s=timeout_s).capture

    def _capture_flood(self, *, timeout_s: float) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            w = self.projector.identity.width
            profiles = [*sequence_profiles(self._sequence()), np.full(w, 255, np.uint8)]
            slot = len(profiles) - 1
            counters: collections.Counter[str] = collections.Counter()
            for _ in range(self.settings.max_attempts):
                pairs = self._project(profiles, [slot], timeout_s, counters)
                if pairs:
                    a, b = pairs[0]
                    return a.image.astype(np.uint16), b.image.astype(np.uint16)
            raise DeviceTimeoutError(f"{self.url}: no flood-lit pair from the OAK module")

    def _close(self) -> None:
        try:
            self.projector.close()
        finally:
            if self._on_close is not None:
                self._on_close()


OAK_KEYS = {"mxid", "projector", "exposure", "current", "fps", "attempts", "retry", "calibration", "timeout"}


def open_oak_scanner(url: str, parsed: Any, **kwargs: Any) -> OakScanner:
    """Open ``oak://?mxid=...&projector=...``; ``queues=``/``calibration=`` keyword arguments
    replace the device (tests feed a fake source through the same host code)."""
    parsed.check_keys(OAK_KEYS)
    settings = settings_from_url(parsed)
    timeout_s = parsed.get_float("timeout", 5.0, 0.1, 600.0, " s")
    fps = parsed.get_int("fps", 120, 1, 240)
    port = parsed.params.get("projector")
    if not port:
        raise ParameterError("oak:// needs projector=PORT (the projector's serial port, e.g. /dev/ttyACM0)")
    calib = kwargs.pop("calibration", None) or calibration_from_url(parsed)
    queues = kwargs.pop("queues", None)
    projector_kw = kwargs.pop("projector_kw", {})
    on_close = None
    serial = parsed.params.get("mxid", "")
    if queues is None:  # pragma: no cover - needs an OAK module
        dai = _dai()
        infos = dai.Device.getAllAvailableDevices()
        if serial:
            infos = [i for i in infos if i.getDeviceId() == serial]
        if not infos:
            from scanner.errors import DeviceNotFoundError

            raise DeviceNotFoundError(f"no OAK module{' ' + serial if serial else ''} found")
        device = None
        try:
            device = dai.Device(infos[0])
            check_oak_usb_speed(str(getattr(device.getUsbSpeed(), "name", "UNKNOWN")), fps)
            pipeline = dai.Pipeline(device)
            queues = build_pipeline(pipeline, fps=fps, exposure_us=settings.exposure_us)
            if calib is None:
                calib = calibration_from_handler(device.readCalibration(), serial=serial)
            pipeline.start()
        except BaseException as exc:
            if device is not None:  # a failed build/start must not leave the module open
                with contextlib.suppress(Exception):
                    device.close()
            if isinstance(exc, Exception):
                raise translate_error(exc, f"{url}: opening the OAK module") from exc
            raise

        def on_close() -> None:
            pipeline.stop()
            device.close()

    if calib is None:
        raise CalibrationError("oak:// without a device calibration needs calibration=FILE")
    projector = SerialProjector(port, **projector_kw)
    try:
        return OakScanner(
            url,
            projector=projector,
            queues=queues,
            calibration=calib,
            settings=settings,
            serial=serial,
            timeout_s=timeout_s,
            fps=fps,
            on_close=on_close,
            **kwargs,
        )
    except BaseException:
        projector.close()
        raise


#: depthai UsbSpeed name -> the libusb speed code scanner.usb.bulk.USB_SPEEDS uses
_OAK_SPEEDS = {"LOW": 1, "FULL": 2, "HIGH": 3, "SUPER": 4, "SUPER_PLUS": 5}


def check_oak_usb_speed(speed: str, fps: float, size: tuple[int, int] = OAK_SIZE) -> None:
    """Refuse an OAK module whose USB link cannot carry two GRAY8 streams at ``fps``
    (``speed``: the name of ``dai.UsbSpeed``, from ``Device.getUsbSpeed()``)."""
    code = _OAK_SPEEDS.get(speed)
    if code is None:
        log.warning("OAK module reports USB speed %s; the link rate is not checked", speed)
        return
    name, carries = USB_SPEEDS[code]
    need = 2 * size[0] * size[1] * fps  # GRAY8: one byte per pixel
    if need > carries:
        raise ScannerError(
            f"the OAK module is on a {name} link carrying ~{carries / 1e6:.0f} MB/s; two GRAY8 "
            f"{size[0]}x{size[1]} streams at {fps:g} fps need {need / 1e6:.0f} MB/s: plug it into a "
            f"USB 3 port with a USB 3 cable, or pass fps={int(carries / (2 * size[0] * size[1]))}",
            code="link_speed",
        )


def list_units() -> list[dict[str, Any]]:
    """Attached OAK modules (for ``scanner devices``)."""
    try:
        dai = _dai()
        infos = dai.Device.getAllAvailableDevices()
    except ScannerError as exc:
        return [{"backend": "oak", "error": exc.message}]
    except Exception as exc:
        return [{"backend": "oak", "error": f"depthai enumeration failed: {exc}"}]
    return [
        {
            "backend": "oak",
            "mxid": i.getDeviceId(),
            "name": getattr(i, "name", ""),
            "state": str(getattr(i, "state", "")),
            "url": f"oak://?mxid={i.getDeviceId()}&projector=PORT",
        }
        for i in infos
    ]
