"""The simulated sensor board: USB protocol v1 behind a pyusb backend (``usb.backend.IBackend``).

:class:`SimSensorBoard` is the board's firmware: two cameras exposed by the projector's
trigger lines (it is the projector firmware's :class:`~hil_sim.firmware.TriggerSink`), a frame
FIFO, RAW10 packing, chunked bulk transfers with headers and CRCs, the calibration EEPROM and
the vendor control requests.  Frames are rendered lazily, when the host reads them, by a
frame source (``render(img8, frame_index) -> (left_u16, right_u16)``) from whatever the
projector is showing - so the cameras see exactly the uploaded patterns.  A frame becomes
readable only once the device clock has passed its exposure (device speed is kept; host
rendering may be slower, which shows in wall time but not in device timestamps).

:class:`SimUsbBackend` presents the board to pyusb: ``usb.core.find(backend=...)`` finds it,
``Device.ctrl_transfer`` / ``Device.read`` reach it.  As pyusb requires, ``bulk_read`` fills
the caller's array and returns a count, and device descriptors carry bus/address/port fields.
Faults raise what libusb would: ``USBTimeoutError``, ``USBError(errno=EPIPE)`` for a stall,
``USBError(errno=ENODEV)`` once unplugged.  Each attached board has a
:class:`~hil_sim.usblink.UsbLink` (packets of ``wMaxPacketSize``, ZLP or not, partial reads on
timeout, link speed and bandwidth, EACCES/EBUSY at open, the active configuration).
"""

from __future__ import annotations

import collections
import errno
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import usb.backend
import usb.core

from hil_sim.faults import FaultInjector
from hil_sim.usbasync import SimAsyncBulkEndpoint
from hil_sim.usblink import UsbLink
from scanner.framing import crc32
from scanner.usb import protocol as U  # noqa: N812
from scanner.usb.transfers import AsyncBulkBackend, AsyncBulkEndpoint

__all__ = ["FrameSource", "SimSensorBoard", "SimUsbBackend", "TimedFrameSource"]

log = logging.getLogger("hil_sim.sensorboard")

EEPROM_SIZE = 16 * 1024


class FrameSource(Protocol):
    """Renders both cameras for one projector image (uint8 H x W) -> two uint16 (h, w).

    A source that models exposure also has ``render_exposed(img8, frame_index, exposure_us)``
    (``exposure_us``: the light the camera integrated, us); the board calls that one when it
    exists, else ``render`` (which then ignores the exposure setting).
    """

    def render(self, img8: np.ndarray, frame_index: int) -> tuple[np.ndarray, np.ndarray]: ...


class TimedFrameSource:
    """A frame source whose scene changes with time (a live subject, :mod:`hil_sim.live`).

    The board calls :meth:`render_timed` with the frame's sequence position ``seq_frame`` (the
    trigger's pattern tag; -1 when it is not one), the ``n_frames`` of the sequence (patterns
    uploaded to the projector) and the projector's period ``period_s`` (s)."""

    def render(self, img8: np.ndarray, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def render_timed(self, img8: np.ndarray, frame_index: int, exposure_us: int, seq_frame: int,
                     n_frames: int, period_s: float) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def prepare(self, n_frames: int, period_s: float) -> None:
        """Called when streaming starts (before the projector is armed) with the sequence about
        to run: build whatever the frames will need (default: nothing)."""


@dataclass
class _Light:
    """What the projector showed during one trigger (None profile = dark)."""

    key: int
    tag: int
    profile: np.ndarray | None
    t_us: int
    exposure_us: int


@dataclass
class _Job:
    camera: int
    counter: int
    light: _Light
    t_us: int


class SimSensorBoard:
    """Sensor-board firmware (two cameras) for the simulator."""

    def __init__(
        self,
        *,
        serial: str,
        source: FrameSource,
        clock: Any,
        faults: FaultInjector,
        projector_size: tuple[int, int],
        image_size: tuple[int, int] = (1280, 800),
        fps: int = 120,
        eeprom: bytes = b"",
        on_unplug: Callable[[], None] | None = None,
    ) -> None:
        self.identity = U.BoardIdentity(
            U.USB_PROTOCOL_VERSION,
            serial,
            "sim-board-1.0",
            "sim-b",
            image_size[0],
            image_size[1],
            10,
            2,
            EEPROM_SIZE,
            fps,
        )
        self.source = source
        self.clock = clock
        self.faults = faults
        self.projector_size = projector_size
        self.fps = fps
        self.exposure_us = [4000, 4000]
        self.gain = [100, 100]
        self.trigger_mode = U.TriggerMode.EXTERNAL
        self.streaming = False
        self.eeprom = bytearray(b"\xff" * EEPROM_SIZE)
        self.eeprom[: len(eeprom)] = eeprom
        self._cond = threading.Condition()
        self._jobs: collections.deque[_Job] = collections.deque()
        self._transfers: collections.deque[bytes] = collections.deque()
        self._counter = 0
        self._light_key = 0
        self._late: list[_Job] = []
        self._render_cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._dark_key = -1
        self.frames_sent = 0
        self.frames_dropped = 0
        self.fifo_limit = 256
        self.plugged = True
        self.on_unplug = on_unplug
        self._render_index = 0
        #: payload bytes per bulk transfer (<= U.MAX_CHUNK; a multiple of 1024 minus the header
        #: makes every full transfer a whole number of packets, so the ZLP matters)
        self.chunk_size = U.MAX_CHUNK
        #: () -> (patterns in the sequence, projector period us), set by the unit; what a
        #: :class:`TimedFrameSource` is told about each frame's instant
        self.sequence_info: Callable[[], tuple[int, int]] | None = None

    def set_source(self, source: FrameSource) -> None:
        """Point the cameras at another frame source (a new scene); takes effect at once."""
        with self._cond:
            self.source = source
            self._render_cache.clear()

    # -- trigger lines (called by the projector firmware thread) ---------------------------
    def trigger(
        self, tag: int, profile: np.ndarray | None, exposure_us: int, current_ma: int, t_us: int, mask: int
    ) -> None:
        with self._cond:
            if not self.streaming or self.trigger_mode != U.TriggerMode.EXTERNAL:
                return
            self._light_key += 1
            lit = profile if (profile is not None and current_ma > 0) else None
            light = _Light(self._light_key, tag, lit, t_us, exposure_us)
            self._resolve_late(light)
            counter = self._counter
            self._counter += 1
            late = self.faults.config.late_trigger
            for cam in (0, 1):
                if not mask & (1 << cam):
                    continue
                job = _Job(cam, counter, light, t_us)
                if cam == late:
                    self._late.append(job)
                else:
                    self._push(job)
            self._cond.notify_all()

    def sequence_end(self, t_us: int) -> None:
        with self._cond:
            self._light_key += 1
            self._resolve_late(_Light(self._light_key, U.NO_PATTERN, None, t_us, 0))
            self._cond.notify_all()

    def _resolve_late(self, light: _Light) -> None:
        """A late camera exposes under the light of the *next* trigger."""
        for job in self._late:
            job.light = light
            job.t_us = light.t_us
            self._push(job)
        self._late.clear()

    def _push(self, job: _Job) -> None:
        if len(self._jobs) >= self.fifo_limit:
            self.frames_dropped += 1
            return
        self._jobs.append(job)

    # -- host side ---------------------------------------------------------------------------
    def _check_plugged(self) -> None:
        if not self.plugged:
            raise usb.core.USBError("No such device (it may have been disconnected)", errno=errno.ENODEV)

    def control(self, bm: int, req: int, wvalue: int, windex: int, data: bytes | None, length: int) -> bytes:
        """Vendor control request; returns IN data (or b'' for OUT)."""
        self._check_plugged()
        cfg = self.faults.config
        if req == U.Req.IDENTIFY:
            return self.identity.pack()
        if req == U.Req.GET_STATUS:
            with self._cond:
                st = U.BoardStatus(
                    self.streaming,
                    int(self.trigger_mode),
                    self.frames_sent,
                    self.frames_dropped,
                    len(self._jobs),
                    3500,
                    self.clock.now_us(),
                )
            return st.pack()
        if req == U.Req.EEPROM_READ:
            if wvalue + length > EEPROM_SIZE or length > U.EEPROM_PAGE:
                raise _stall()
            out = bytes(self.eeprom[wvalue : wvalue + length])
            if cfg.eeprom_corrupt and wvalue <= 40 < wvalue + length:
                b = bytearray(out)
                b[40 - wvalue] ^= 0x5A
                out = bytes(b)
            return out
        d = bytes(data or b"")
        if req == U.Req.EEPROM_WRITE:
            if wvalue + len(d) > EEPROM_SIZE or len(d) > U.EEPROM_PAGE:
                raise _stall()
            self.eeprom[wvalue : wvalue + len(d)] = d
            return b""
        if req == U.Req.SET_EXPOSURE:
            if len(d) != 4:
                raise _stall()
            us = int.from_bytes(d, "little")
            if not (10 <= us <= 100_000):
                raise _stall()
            for cam in (0, 1):
                if wvalue & (1 << cam):
                    self.exposure_us[cam] = us
            return b""
        if req == U.Req.SET_GAIN:
            if len(d) != 2:
                raise _stall()
            g = int.from_bytes(d, "little")
            for cam in (0, 1):
                if wvalue & (1 << cam):
                    self.gain[cam] = g
            return b""
        if req == U.Req.SET_TRIGGER:
            if wvalue != U.TriggerMode.EXTERNAL:
                raise _stall()  # the simulated board only runs externally triggered
            self.trigger_mode = U.TriggerMode(wvalue)
            return b""
        if req == U.Req.SET_FPS:
            if not (1 <= wvalue <= self.identity.max_fps):
                raise _stall()
            self.fps = wvalue
            return b""
        if req == U.Req.STREAM_START:
            src = self.source
            if isinstance(src, TimedFrameSource) and self.sequence_info is not None:
                # a live subject builds its poses now, before the projector is armed: a long
                # build while the laser is enabled would starve the host's heartbeat
                n, period_us = self.sequence_info()
                src.prepare(n, period_us / 1e6)
            with self._cond:
                self._jobs.clear()
                self._transfers.clear()
                self._late.clear()
                self._render_cache.clear()
                self.streaming = True
            return b""
        if req == U.Req.STREAM_STOP:
            with self._cond:
                self.streaming = False
                self._jobs.clear()
                self._transfers.clear()
                self._late.clear()
            return b""
        raise _stall()

    def read_transfer(self, timeout_ms: int) -> bytes:
        """The next bulk transfer (header + chunk); USBTimeoutError when none in time."""
        deadline = time.monotonic() + max(timeout_ms, 1) / 1e3
        cfg = self.faults.config
        while True:
            self._check_plugged()
            if self.faults.chance("usb_stall"):
                raise usb.core.USBError("Pipe error", errno=errno.EPIPE)
            with self._cond:
                if self._transfers:
                    t = self._transfers.popleft()
                    break
                job = self._jobs[0] if self._jobs else None
                ready = job is not None and self.clock.now_us() >= job.t_us + job.light.exposure_us
                if job is not None and ready:
                    self._jobs.popleft()
                else:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)
                    wait = left if job is None else min(left, 0.002)
                    self._cond.wait(wait)
                    continue
            self._emit(job)
        if cfg.usb_slow > 0:
            time.sleep(cfg.usb_slow / 1e3)
        return t

    def _emit(self, job: _Job) -> None:
        """Render, pack and queue one camera frame as bulk transfers (with faults)."""
        img = self._render(job)
        w, h = self.identity.width, self.identity.height
        payload = U.pack_raw10(img).tobytes()
        pcrc = crc32(payload)
        self.frames_sent += 1
        unplug_at = self.faults.config.unplug
        if unplug_at >= 0 and self.frames_sent > unplug_at:
            log.warning("simulated unplug after %d frames", unplug_at)
            self.faults.config.unplug = -1
            if self.on_unplug is not None:
                self.on_unplug()
            else:
                self.plugged = False
            self._check_plugged()
        if self.faults.chance("usb_drop"):
            return
        if self.faults.chance("usb_crc"):
            b = bytearray(payload)
            b[self.faults.integers(0, len(b))] ^= 0x10
            payload = bytes(b)
        out = []
        step = max(1, min(int(self.chunk_size), U.MAX_CHUNK))
        for off in range(0, len(payload), step):
            chunk = payload[off : off + step]
            hdr = U.FrameHeader(
                job.camera,
                job.counter,
                job.light.tag,
                job.t_us,
                w,
                h,
                10,
                len(payload),
                pcrc,
                off,
                len(chunk),
            )
            if self.faults.chance("usb_chunk_drop"):
                continue
            out.append(hdr.pack() + chunk)
        reps = 2 if self.faults.chance("usb_dup") else 1
        with self._cond:
            for _ in range(reps):
                self._transfers.extend(out)

    def integrated_us(self, camera: int, light_on_us: int) -> int:
        """Exposure a camera integrates (us): its shutter time, the projector's on-time inside
        it when the projector showed something (a dark frame: the shutter time)."""
        shutter = int(self.exposure_us[camera])
        return min(shutter, int(light_on_us)) if light_on_us > 0 else shutter

    def _render(self, job: _Job) -> np.ndarray:
        light = job.light
        exp = self.integrated_us(job.camera, light.exposure_us if light.profile is not None else 0)
        key = (light.key if light.profile is not None else self._dark_key, exp)
        pair = self._render_cache.get(key)
        if pair is None:
            pw, ph = self.projector_size
            prof = light.profile if light.profile is not None else np.zeros(pw, np.uint8)
            img8 = np.ascontiguousarray(np.broadcast_to(prof, (ph, pw)))
            self._render_index += 1
            src = self.source
            exposed = getattr(src, "render_exposed", None)
            if isinstance(src, TimedFrameSource):
                n, period_us = self.sequence_info() if self.sequence_info is not None else (0, 0)
                tag = int(light.tag) if light.profile is not None and light.tag < n else -1
                left, right = src.render_timed(img8, self._render_index, exp, tag, n, period_us / 1e6)
            elif callable(exposed):
                left, right = exposed(img8, self._render_index, exp)
            else:
                left, right = src.render(img8, self._render_index)
            pair = (np.asarray(left, np.uint16), np.asarray(right, np.uint16))
            if len(self._render_cache) > 8:
                self._render_cache.pop(next(iter(self._render_cache)))
            self._render_cache[key] = pair
        return pair[job.camera]


def _stall() -> usb.core.USBError:
    return usb.core.USBError("Pipe error (request not supported)", errno=errno.EPIPE)


class _Desc:
    def __init__(self, **kw: Any) -> None:
        self.__dict__.update(kw)


@dataclass
class _SimDev:
    board: SimSensorBoard
    bus: int
    address: int
    port: int
    link: UsbLink


class SimUsbBackend(usb.backend.IBackend, AsyncBulkBackend):
    """pyusb backend exposing simulated sensor boards (one per :meth:`attach`); also offers
    asynchronous bulk transfers (:meth:`open_async_bulk`, :mod:`hil_sim.usbasync`)."""

    def __init__(self) -> None:
        super().__init__()
        self._devs: list[_SimDev] = []
        self._next_address = 5

    def attach(
        self, board: SimSensorBoard, *, bus: int = 1, port: int = 3, link: UsbLink | None = None
    ) -> None:
        """Plug ``board`` in (again); ``link``: its USB link (default: SuperSpeed, ZLPs sent;
        a re-plug keeps the previous link, unconfigured as after any plug-in)."""
        old = next((d for d in self._devs if d.board is board), None)
        if link is None:
            link = old.link if old is not None else UsbLink()
        link.configured = 0
        link.flush()
        self._devs = [d for d in self._devs if d.board is not board]
        self._devs.append(_SimDev(board, bus, self._next_address, port, link))
        self._next_address += 1

    def link(self, board: SimSensorBoard) -> UsbLink:
        """The USB link of an attached board."""
        return next(d.link for d in self._devs if d.board is board)

    def detach(self, board: SimSensorBoard) -> None:
        self._devs = [d for d in self._devs if d.board is not board]

    # -- enumeration -------------------------------------------------------------------------
    def enumerate_devices(self) -> Any:
        return iter([d for d in self._devs if d.board.plugged])

    def get_device_descriptor(self, dev: _SimDev) -> _Desc:
        return _Desc(
            bLength=18,
            bDescriptorType=1,
            bcdUSB=0x0320 if dev.link.speed >= 4 else 0x0200,
            bDeviceClass=0xFF,
            bDeviceSubClass=0,
            bDeviceProtocol=0,
            bMaxPacketSize0=64,
            idVendor=U.VID,
            idProduct=U.PID_SENSOR_BOARD,
            bcdDevice=0x0100,
            iManufacturer=1,
            iProduct=2,
            iSerialNumber=3,
            bNumConfigurations=1,
            address=dev.address,
            bus=dev.bus,
            port_number=dev.port,
            port_numbers=(dev.port,),
            speed=dev.link.speed,
        )

    def get_configuration_descriptor(self, dev: _SimDev, config: int) -> _Desc:
        if config != 0:
            raise IndexError("configuration index out of range")
        return _Desc(
            bLength=9,
            bDescriptorType=2,
            wTotalLength=25,
            bNumInterfaces=1,
            bConfigurationValue=1,
            iConfiguration=0,
            bmAttributes=0x80,
            bMaxPower=250,
            extra_descriptors=[],
        )

    def get_interface_descriptor(self, dev: _SimDev, intf: int, alt: int, config: int) -> _Desc:
        if intf != 0 or alt != 0 or config != 0:
            raise IndexError("interface index out of range")
        return _Desc(
            bLength=9,
            bDescriptorType=4,
            bInterfaceNumber=0,
            bAlternateSetting=0,
            bNumEndpoints=1,
            bInterfaceClass=0xFF,
            bInterfaceSubClass=0,
            bInterfaceProtocol=0,
            iInterface=0,
            extra_descriptors=[],
        )

    def get_endpoint_descriptor(self, dev: _SimDev, ep: int, intf: int, alt: int, config: int) -> _Desc:
        if ep != 0 or intf != 0 or alt != 0 or config != 0:
            raise IndexError("endpoint index out of range")
        return _Desc(
            bLength=7,
            bDescriptorType=5,
            bEndpointAddress=U.BULK_IN,
            bmAttributes=2,
            wMaxPacketSize=dev.link.max_packet,
            bInterval=0,
            bRefresh=0,
            bSynchAddress=0,
            extra_descriptors=[],
        )

    # -- handles -----------------------------------------------------------------------------
    def open_device(self, dev: _SimDev) -> _SimDev:
        dev.board._check_plugged()
        dev.link.check_open("open")
        return dev

    def close_device(self, dev_handle: _SimDev) -> None:
        pass

    def set_configuration(self, dev_handle: _SimDev, config_value: int) -> None:
        dev_handle.board._check_plugged()
        dev_handle.link.check_open("set_configuration")
        dev_handle.link.set_configuration_calls += 1
        dev_handle.link.configured = int(config_value)
        dev_handle.link.flush()  # SET_CONFIGURATION resets the endpoints

    def get_configuration(self, dev_handle: _SimDev) -> int:
        dev_handle.board._check_plugged()
        return dev_handle.link.configured

    def set_interface_altsetting(self, dev_handle: _SimDev, intf: int, altsetting: int) -> None:
        dev_handle.board._check_plugged()

    def claim_interface(self, dev_handle: _SimDev, intf: int) -> None:
        dev_handle.board._check_plugged()
        dev_handle.link.check_open("claim")

    def release_interface(self, dev_handle: _SimDev, intf: int) -> None:
        pass

    def clear_halt(self, dev_handle: _SimDev, ep: int) -> None:
        dev_handle.board._check_plugged()

    def is_kernel_driver_active(self, dev_handle: _SimDev, intf: int) -> bool:
        return False

    def detach_kernel_driver(self, dev_handle: _SimDev, intf: int) -> None:
        pass

    def attach_kernel_driver(self, dev_handle: _SimDev, intf: int) -> None:
        pass

    def reset_device(self, dev_handle: _SimDev) -> None:
        dev_handle.board._check_plugged()

    # -- transfers ---------------------------------------------------------------------------
    def ctrl_transfer(
        self,
        dev_handle: _SimDev,
        bmRequestType: int,
        bRequest: int,
        wValue: int,
        wIndex: int,
        data: Any,
        timeout: int,
    ) -> int:
        board = dev_handle.board
        board._check_plugged()
        is_in = bool(bmRequestType & 0x80)
        if (bmRequestType & 0x60) == 0 and bRequest == 6 and is_in:  # standard GET_DESCRIPTOR
            dtype, idx = wValue >> 8, wValue & 0xFF
            if dtype != 3:
                raise _stall()
            if idx == 0:
                out = bytes([4, 3, 0x09, 0x04])
            else:
                text = {1: "hil_sim", 2: "SL sensor board (simulated)", 3: board.identity.serial}.get(idx)
                if text is None:
                    raise _stall()
                enc = text.encode("utf-16-le")
                out = bytes([2 + len(enc), 3]) + enc
            return _fill(data, out)
        if (bmRequestType & 0x60) != 0x40:
            raise _stall()
        if is_in:
            out = board.control(bmRequestType, bRequest, wValue, wIndex, None, len(data))
            return _fill(data, out)
        payload = bytes(data) if data is not None else b""
        if bRequest in (U.Req.STREAM_START, U.Req.STREAM_STOP):
            dev_handle.link.flush()  # the firmware flushes its FIFO and the endpoint
        board.control(bmRequestType, bRequest, wValue, wIndex, payload, len(payload))
        return len(payload)

    def open_async_bulk(self, device: Any, endpoint: int) -> AsyncBulkEndpoint:
        """The async bulk endpoint of the pyusb ``device`` (found by bus and address)."""
        if endpoint != U.BULK_IN:
            raise _stall()
        d = next((d for d in self._devs if d.bus == device.bus and d.address == device.address), None)
        if d is None or not d.board.plugged:
            raise usb.core.USBError("No such device (it may have been disconnected)", errno=errno.ENODEV)
        return SimAsyncBulkEndpoint(d.board, d.link)

    def bulk_read(self, dev_handle: _SimDev, ep: int, intf: int, buff: Any, timeout: int) -> int:
        if ep != U.BULK_IN:
            raise _stall()
        dev_handle.board._check_plugged()
        return dev_handle.link.read_into(memoryview(buff).cast("B"), dev_handle.board.read_transfer, timeout)


def _fill(buff: Any, data: bytes) -> int:
    mv = memoryview(buff).cast("B")
    n = min(len(mv), len(data))
    mv[:n] = data[:n]
    return n
