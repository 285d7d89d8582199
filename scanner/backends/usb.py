"""Our scanner over USB: the sensor board (pyusb) plus the projector (pyserial).

:class:`SensorBoard` is the camera role over pyusb (vendor control requests, bulk IN frames);
:class:`FrameAssembler` reassembles chunked transfers into frames, verifies header and payload
CRCs and detects drops and duplicates; :func:`pair_frames` pairs left and right frames by
trigger counter and pattern index.  :class:`UsbScanner` runs a scan: upload the pattern
profiles (skipping slots whose CRC already matches), configure and start the sequence, collect
the frames, and - when frames were lost - re-project just the missing patterns (bounded
attempts), so a lossy link still yields a complete capture.  Counters of everything it
recovered from travel in :class:`~scanner.device.ScanResult`.

``usb://?serial=SN[&projector=/dev/ttyACM0][&exposure=us][&current=mA][&calibration=FILE]``
finds the board by USB serial number and the projector's CDC-ACM port by VID/PID and serial.
The simulator (``sim://``) uses the very same classes with a pty path and a pyusb backend.
"""

from __future__ import annotations

import array
import collections
import contextlib
import errno
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.backends.common import ScanSettings, calibration_from_url, sequence_profiles, settings_from_url
from scanner.calib import StereoCalibration
from scanner.capabilities import ExposureControl, LaserControl, SensorIdentity, SensorInfo
from scanner.capture import Capture
from scanner.device import DeviceInfo, Scanner, ScanResult
from scanner.eeprom import HEADER_SIZE as EEPROM_HEADER
from scanner.eeprom import blob_length, pack_calibration, unpack_calibration
from scanner.errors import (
    CalibrationError,
    DeviceDisconnectedError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    ParameterError,
    ProtocolError,
    ScannerError,
)
from scanner.framing import crc32
from scanner.patterns import Sequence
from scanner.projector import protocol as P  # noqa: N812
from scanner.projector.client import SerialProjector, pack_profile
from scanner.roles import StereoCamera, translate_error
from scanner.usb import protocol as U  # noqa: N812
from scanner.usb.bulk import (
    MAX_TRANSFER,
    USB_SPEEDS,
    BulkStream,
    link_max_fps,
    read_buffer_size,
    stream_bytes_per_s,
)
from scanner.usb.pairing import PairRecord, pairing_offset
from scanner.usb.reader import BulkReader, ReadResult
from scanner.usb.transfers import AsyncBulkBackend, AsyncBulkEndpoint, AsyncBulkReader

__all__ = [
    "FrameAssembler",
    "RawFrame",
    "SensorBoard",
    "UsbScanner",
    "check_pairing",
    "find_boards",
    "find_projector_port",
    "list_units",
    "open_usb_scanner",
    "pair_frames",
]

log = logging.getLogger("scanner.usb")

CAMERAS = ("left", "right")

#: read buffers in the reader thread's ring (each holds the longest transfer: ~263 KB); 16
#: buffers are ~4.2 MB, 3 camera frames of 1280x800 RAW10 - slack for a consumer that lags
READER_BUFFERS = 16
#: timeout of each read on the reader thread (s): how soon a stop takes effect
READER_POLL_S = 0.02
#: bulk transfers kept submitted at once on the asynchronous path (docs/protocol.md, "Reads in
#: flight"); 0 = the pyusb reader thread (one synchronous read in flight)
TRANSFERS_IN_FLIGHT = 8


@dataclass
class RawFrame:
    """One verified camera frame: raw uint16 (H, W) values, device timestamp in us."""

    camera: int
    counter: int
    pattern_index: int
    timestamp_us: int
    image: np.ndarray


class FrameAssembler:
    """Reassemble bulk transfers into frames; count what was wrong (never raises on data)."""

    def __init__(self) -> None:
        self.counters: collections.Counter[str] = collections.Counter()
        self._partial: dict[int, tuple[U.FrameHeader, bytearray, set[int], int]] = {}
        self._done: dict[int, collections.OrderedDict[int, None]] = {
            0: collections.OrderedDict(),
            1: collections.OrderedDict(),
        }
        self._last_counter: dict[int, int] = {}

    def feed(self, transfer: bytes | bytearray | memoryview) -> RawFrame | None:
        try:
            hdr = U.parse_frame_header(transfer)
        except ProtocolError as exc:
            self.counters["usb_bad_transfers"] += 1
            log.debug("bad bulk transfer: %s", exc)
            return None
        cam = hdr.camera
        if hdr.frame_counter in self._done[cam]:
            self.counters["usb_duplicates"] += 1
            return None
        part = self._partial.get(cam)
        if part is not None and part[0].frame_counter != hdr.frame_counter:
            self.counters["usb_incomplete_frames"] += 1  # the rest of the older frame was lost
            part = None
            del self._partial[cam]
        if part is None:
            part = (hdr, bytearray(hdr.payload_size), set(), 0)
            self._partial[cam] = part
        phdr, buf, offsets, got = part
        if (hdr.payload_size, hdr.payload_crc, hdr.width, hdr.height) != (
            phdr.payload_size,
            phdr.payload_crc,
            phdr.width,
            phdr.height,
        ):
            self.counters["usb_bad_transfers"] += 1
            del self._partial[cam]
            return None
        if hdr.chunk_offset in offsets:
            self.counters["usb_duplicates"] += 1
            return None
        mv = memoryview(transfer)
        buf[hdr.chunk_offset : hdr.chunk_offset + hdr.chunk_size] = mv[
            U.HEADER_SIZE : U.HEADER_SIZE + hdr.chunk_size
        ]
        offsets.add(hdr.chunk_offset)
        got += hdr.chunk_size
        self._partial[cam] = (phdr, buf, offsets, got)
        if got < phdr.payload_size:
            return None
        del self._partial[cam]
        if crc32(buf) != phdr.payload_crc:
            self.counters["usb_crc_errors"] += 1
            return None
        last = self._last_counter.get(cam)
        if last is not None and phdr.frame_counter > last + 1:
            self.counters["usb_counter_gaps"] += phdr.frame_counter - last - 1
        self._last_counter[cam] = max(phdr.frame_counter, last if last is not None else -1)
        done = self._done[cam]
        done[phdr.frame_counter] = None
        while len(done) > 4096:
            done.popitem(last=False)
        img = U.unpack_raw10(buf, phdr.width, phdr.height)
        return RawFrame(cam, phdr.frame_counter, phdr.pattern_index, phdr.timestamp_us, img)

    def reset(self) -> None:
        """Forget partial frames and counters seen (a new stream restarts counters at 0)."""
        self._partial.clear()
        for d in self._done.values():
            d.clear()
        self._last_counter.clear()


def pair_frames(
    frames: list[RawFrame], wanted: set[int]
) -> tuple[dict[int, tuple[RawFrame, RawFrame]], list[tuple[int, int]]]:
    """Pair left/right frames of the same trigger counter and pattern index.

    Returns ``({pattern_index: (left, right)}, mismatches)`` where ``mismatches`` lists
    ``(left_pattern_index, right_pattern_index)`` of same-counter pairs that disagree.
    """
    by_counter: dict[int, dict[int, RawFrame]] = collections.defaultdict(dict)
    for f in frames:
        by_counter[f.counter].setdefault(f.camera, f)
    pairs: dict[int, tuple[RawFrame, RawFrame]] = {}
    mismatches: list[tuple[int, int]] = []
    for counter in sorted(by_counter):
        d = by_counter[counter]
        if 0 not in d or 1 not in d:
            continue
        left, right = d[0], d[1]
        if left.pattern_index != right.pattern_index:
            mismatches.append((left.pattern_index, right.pattern_index))
            continue
        if left.pattern_index in wanted and left.pattern_index not in pairs:
            pairs[left.pattern_index] = (left, right)
    return pairs, mismatches


def _header_indices(frames: list[RawFrame]) -> dict[str, list[int]]:
    """Per camera, the header pattern index of each frame, in trigger-counter order."""
    out: dict[str, list[int]] = {}
    for cam, name in enumerate(CAMERAS):
        fs = sorted((f for f in frames if f.camera == cam), key=lambda f: f.counter)
        out[name] = [int(f.pattern_index) for f in fs]
    return out


# ---------------------------------------------------------------------------------------------
class SensorBoard(StereoCamera):
    """The sensor board on USB (pyusb ``usb.core.Device``)."""

    def __init__(
        self, dev: Any, *, timeout_s: float = 1.0, transfers_in_flight: int = TRANSFERS_IN_FLIGHT
    ) -> None:
        super().__init__(
            f"sensor-board@{getattr(dev, 'bus', '?')}:{getattr(dev, 'address', '?')}", timeout_s=timeout_s
        )
        self.dev = dev
        self.counters: collections.Counter[str] = collections.Counter()
        self._open_device()
        self.max_packet = self._bulk_max_packet()
        #: bytes per read buffer: whole packets, room for the longest transfer (docs/protocol.md)
        self.read_size = read_buffer_size(self.max_packet)
        self.stream = BulkStream()
        self._ready: collections.deque[bytes] = collections.deque()
        #: the reader thread of the current stream (started by the first read_transfer)
        self._reader: BulkReader | AsyncBulkReader | None = None
        #: the reader of the last stream, stopped (its ``stats``: reads, bytes, ring_full)
        self.last_reader: BulkReader | AsyncBulkReader | None = None
        #: transfers submitted at once (0: synchronous reads on the pyusb reader thread)
        self.transfers_in_flight = max(0, min(int(transfers_in_flight), READER_BUFFERS))
        #: the asynchronous endpoint (opened by the first stream; None: not available, the
        #: pyusb reader thread is used); ``bulk_path`` names the path taken
        self._async_ep: AsyncBulkEndpoint | None = None
        self._async_tried = False
        self.bulk_path = "pyusb reader thread"
        #: libusb speed code of the link (3 USB 2 high speed, 4 USB 3 SuperSpeed; None unknown)
        self.link_speed: int | None = getattr(dev, "speed", None)
        self.identity = self._identify()
        if self.identity.protocol_version != U.USB_PROTOCOL_VERSION:
            raise ProtocolError(
                f"sensor board speaks USB protocol {self.identity.protocol_version}, "
                f"the driver {U.USB_PROTOCOL_VERSION}",
                code="version",
            )

    def _open_device(self) -> None:
        """Select the configuration only when the device has none (SET_CONFIGURATION on a
        configured device is a light reset, and fails with EBUSY while another process holds
        it), then claim interface 0 so a busy device is reported at open, not at first read."""
        import usb.core
        import usb.util

        try:
            try:
                self.dev.get_active_configuration()
            except usb.core.USBError as exc:
                if exc.errno is not None:
                    raise  # EACCES / ENODEV / ...: not "configuration not set"
                self.dev.set_configuration()
            usb.util.claim_interface(self.dev, 0)
        except Exception as exc:
            with contextlib.suppress(Exception):
                usb.util.dispose_resources(self.dev)
            raise self._translate(exc, "open") from exc

    def _bulk_max_packet(self) -> int:
        """wMaxPacketSize of the bulk IN endpoint (512 on USB 2, 1024 on USB 3)."""
        try:
            intf = self.dev.get_active_configuration()[(0, 0)]
            for ep in intf:
                if ep.bEndpointAddress == U.BULK_IN:
                    return int(ep.wMaxPacketSize) & 0x7FF
        except Exception as exc:
            log.debug("no endpoint descriptor (%s); assuming 1024-byte packets", exc)
        return 1024

    def _translate(self, exc: BaseException, what: str) -> ScannerError:
        return translate_error(exc, f"{self.name}: {what}", usb=True)

    def ctrl_in(self, req: U.Req, length: int, wvalue: int = 0, windex: int = 0) -> bytes:
        self._check_open()
        try:
            data = self.dev.ctrl_transfer(
                U.REQ_IN, int(req), wvalue, windex, length, timeout=int(self.timeout_s * 1e3)
            )
        except Exception as exc:
            raise self._translate(exc, req.name) from exc
        return bytes(data)

    def ctrl_out(self, req: U.Req, data: bytes = b"", wvalue: int = 0, windex: int = 0) -> None:
        self._check_open()
        try:
            self.dev.ctrl_transfer(
                U.REQ_OUT, int(req), wvalue, windex, data or None, timeout=int(self.timeout_s * 1e3)
            )
        except Exception as exc:
            raise self._translate(exc, req.name) from exc

    def _identify(self) -> U.BoardIdentity:
        return U.BoardIdentity.unpack(self.ctrl_in(U.Req.IDENTIFY, U.BoardIdentity.STRUCT.size))

    def status(self) -> U.BoardStatus:
        return U.BoardStatus.unpack(self.ctrl_in(U.Req.GET_STATUS, U.BoardStatus.STRUCT.size))

    def set_exposure(self, us: int, mask: int = 0b11) -> None:
        if not (10 <= us <= 100_000):
            raise ParameterError(f"exposure {us} us is outside 10..100000 us")
        self.ctrl_out(U.Req.SET_EXPOSURE, int(us).to_bytes(4, "little"), wvalue=mask)

    def set_gain(self, gain_x100: int, mask: int = 0b11) -> None:
        self.ctrl_out(U.Req.SET_GAIN, int(gain_x100).to_bytes(2, "little"), wvalue=mask)

    def set_trigger(self, mode: U.TriggerMode) -> None:
        self.ctrl_out(U.Req.SET_TRIGGER, wvalue=int(mode))

    def set_fps(self, fps: int) -> None:
        self.ctrl_out(U.Req.SET_FPS, wvalue=int(fps))

    def stream_start(self) -> None:
        self._reset_stream()
        self.ctrl_out(U.Req.STREAM_START)

    def stream_stop(self) -> None:
        self._stop_reader()  # no read in flight while the board flushes its FIFO
        self.ctrl_out(U.Req.STREAM_STOP)
        self._reset_stream()

    def _reset_stream(self) -> None:
        self._stop_reader()
        self.stream.reset()
        self._ready.clear()

    def _stop_reader(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.stop()
            self.last_reader = reader

    def _async_endpoint(self) -> AsyncBulkEndpoint | None:
        """The asynchronous bulk IN endpoint: the simulator's when the pyusb backend offers
        one, python-libusb1's on real hardware (pyusb's libusb1 backend, ``usb1`` installed);
        None (logged once) when neither: the pyusb reader thread then reads."""
        if self._async_ep is not None or self._async_tried:
            return self._async_ep
        self._async_tried = True
        backend = getattr(self.dev, "backend", None)
        try:
            if isinstance(backend, AsyncBulkBackend):
                self._async_ep = backend.open_async_bulk(self.dev, U.BULK_IN)
                self.bulk_path = f"{self.transfers_in_flight} async transfers (simulator)"
            else:
                from scanner.usb.libusb_async import open_libusb1_endpoint

                self._async_ep = open_libusb1_endpoint(self.dev, U.BULK_IN)
                if self._async_ep is not None:
                    self.bulk_path = f"{self.transfers_in_flight} async transfers (python-libusb1)"
        except Exception as exc:
            raise self._translate(exc, "open asynchronous bulk endpoint") from exc
        if self._async_ep is None:
            log.warning(
                "%s: no asynchronous libusb binding (pip install libusb1); reading with one "
                "synchronous transfer in flight, which may not sustain 2 x 120 fps", self.name
            )
        return self._async_ep

    def _ensure_reader(self) -> BulkReader | AsyncBulkReader:
        """The reader, started on first use and again after it stopped on an error (so each
        later call meets the device's state anew, as a synchronous read would): transfers
        submitted asynchronously when the backend can, else the pyusb reader thread."""
        r = self._reader
        if r is not None and (r.alive or r.pending()):
            return r
        if r is not None:
            self._stop_reader()
        import usb.core

        ep = self._async_endpoint() if self.transfers_in_flight > 0 else None
        if ep is not None:

            def clear(exc: BaseException) -> bool:
                if isinstance(exc, usb.core.USBError) and exc.errno == errno.EPIPE:
                    ep.clear_halt()  # a stall: clear it and read on
                    return True
                return False

            self._reader = AsyncBulkReader(
                ep,
                buffer_size=self.read_size,
                buffers=READER_BUFFERS,
                depth=self.transfers_in_flight,
                timeout_ms=int(READER_POLL_S * 1e3),
                poll_s=READER_POLL_S,
                recover=clear,
                recover_what="clear_halt",
                name=f"usb-events-{self.identity.serial}",
            ).start()
            return self._reader

        def read(buf: array.array, timeout_ms: int) -> int:
            return int(self.dev.read(U.BULK_IN, buf, timeout=timeout_ms))

        def recover(exc: BaseException) -> bool:
            if isinstance(exc, usb.core.USBError) and exc.errno == errno.EPIPE:
                self.dev.clear_halt(U.BULK_IN)  # a stall: clear it and read on
                return True
            return False

        self._reader = BulkReader(
            read,
            buffer_size=self.read_size,
            buffers=READER_BUFFERS,
            poll_s=READER_POLL_S,
            is_timeout=lambda e: isinstance(e, usb.core.USBTimeoutError),
            recover=recover,
            recover_what="clear_halt",
            name=f"usb-reader-{self.identity.serial}",
        ).start()
        return self._reader

    def read_transfer(self, timeout_s: float) -> bytes | None:
        """The next whole device transfer (header + chunk), or None when none completed within
        ``timeout_s``.

        ``transfers_in_flight`` asynchronous transfers (:class:`~scanner.usb.transfers.
        AsyncBulkReader`; or, without an async binding, a reader thread with one synchronous
        read, :class:`~scanner.usb.reader.BulkReader`) fill a ring of whole-packet buffers
        while the caller works; this thread cuts the bytes into
        transfers with :class:`BulkStream`, so a read that holds part of a transfer (a timeout
        mid-transfer) or several (no ZLP) loses nothing.  A stall is cleared (by the reader) and
        counted here; a vanished board raises DeviceDisconnectedError; errors arrive in stream
        order, after the bytes read before them.
        """
        self._check_open()
        if self._ready:
            return self._ready.popleft()
        reader = self._ensure_reader()
        deadline = time.monotonic() + timeout_s
        while True:
            res = reader.get(deadline - time.monotonic())
            while res is None and reader.overrunning():
                res = reader.get(READER_POLL_S)  # a read blocked past its timeout: wait, as before
            if res is None:
                self.counters["usb_timeouts"] += 1
                return None
            if res.error is not None:
                self._read_failed(res)
                return None
            try:
                assert res.view is not None
                self._ready.extend(self.stream.feed(res.view))
            finally:
                reader.release(res)
            if self._ready:
                return self._ready.popleft()
            if time.monotonic() >= deadline:
                if self.stream.buffered:
                    self.counters["usb_partial_reads"] += 1
                return None

    def _read_failed(self, res: ReadResult) -> None:
        """Count and raise what a failed read means (returns only for a cleared stall)."""
        import usb.core

        exc = res.error if res.cause is None else res.cause
        if isinstance(exc, usb.core.USBError) and exc.errno == errno.EPIPE:
            self.counters["usb_stalls"] += 1
            self.stream.reset()  # a transfer cut by the stall is gone
            if res.cause is not None:  # clearing the halt failed
                assert res.error is not None
                raise self._translate(res.error, res.what) from res.error
            return
        assert exc is not None
        if isinstance(exc, usb.core.USBError) and exc.errno == errno.EOVERFLOW:
            self.counters["usb_overflows"] += 1
            self.stream.reset()
            raise ProtocolError(
                f"{self.name}: bulk read overflowed its {self.read_size}-byte buffer "
                f"({self.max_packet}-byte packets): the board sent a transfer longer than "
                f"docs/protocol.md allows ({MAX_TRANSFER} bytes); update its firmware",
                code="framing",
            ) from exc
        raise self._translate(exc, "bulk read") from exc

    def eeprom_read(self, offset: int, length: int) -> bytes:
        size = self.identity.eeprom_size
        if offset < 0 or length < 0 or offset + length > size:
            raise ParameterError(f"EEPROM range {offset}+{length} is outside its {size} bytes")
        out = bytearray()
        while len(out) < length:
            n = min(U.EEPROM_PAGE, length - len(out))
            out += self.ctrl_in(U.Req.EEPROM_READ, n, wvalue=offset + len(out))
        return bytes(out)

    def eeprom_write(self, offset: int, data: bytes) -> None:
        size = self.identity.eeprom_size
        if offset < 0 or offset + len(data) > size:
            raise ParameterError(f"{len(data)} bytes at {offset} do not fit the {size}-byte EEPROM")
        for off in range(0, len(data), U.EEPROM_PAGE):
            self.ctrl_out(U.Req.EEPROM_WRITE, data[off : off + U.EEPROM_PAGE], wvalue=offset + off)

    def read_pairing(self) -> PairRecord | None:
        """The pairing record (which projector belongs to this board); None if never paired."""
        return PairRecord.unpack(
            self.eeprom_read(pairing_offset(self.identity.eeprom_size), PairRecord.SIZE)
        )

    def write_pairing(self, projector_serial: str) -> PairRecord:
        """Record ``projector_serial`` as this board's projector (read back and checked)."""
        rec = PairRecord(self.identity.serial, projector_serial)
        off = pairing_offset(self.identity.eeprom_size)
        self.eeprom_write(off, rec.pack())
        if self.read_pairing() != rec:
            raise ProtocolError("EEPROM pairing record read-back differs from what was written",
                                code="pairing")
        return rec

    def read_calibration(self) -> StereoCalibration:
        head = self.eeprom_read(0, EEPROM_HEADER)
        total = blob_length(head)
        if total > self.identity.eeprom_size:
            raise CalibrationError(
                f"EEPROM calibration claims {total} bytes, the EEPROM holds {self.identity.eeprom_size}"
            )
        return unpack_calibration(head + self.eeprom_read(EEPROM_HEADER, total - EEPROM_HEADER))

    def write_calibration(self, calib: StereoCalibration) -> None:
        blob = pack_calibration(calib)
        room = pairing_offset(self.identity.eeprom_size)
        if len(blob) > room:
            raise CalibrationError(
                f"calibration blob of {len(blob)} bytes exceeds the EEPROM's {room} bytes before "
                "the pairing record"
            )
        self.eeprom_write(0, blob)
        back = self.eeprom_read(0, len(blob))
        if back != blob:
            raise CalibrationError("EEPROM read-back differs from what was written")

    def _close(self) -> None:
        self._stop_reader()  # joined before the interface goes
        ep, self._async_ep = self._async_ep, None
        if ep is not None:
            with contextlib.suppress(Exception):
                ep.close()  # cancels and frees the transfers, releases its interface claim
        try:
            import usb.util

            with contextlib.suppress(Exception):
                usb.util.release_interface(self.dev, 0)
            usb.util.dispose_resources(self.dev)
        except Exception:
            pass


def find_boards(backend: Any = None, serial: str | None = None) -> list[Any]:
    """pyusb devices of our sensor board (optionally with this serial number)."""
    import usb.core

    try:
        devs = list(
            usb.core.find(find_all=True, idVendor=U.VID, idProduct=U.PID_SENSOR_BOARD, backend=backend)
        )
    except usb.core.NoBackendError as exc:
        from scanner.errors import BackendUnavailableError

        raise BackendUnavailableError(f"no libusb backend for pyusb: {exc}") from exc
    if serial is None:
        return devs
    out = []
    denied: list[tuple[Any, BaseException]] = []
    for d in devs:
        try:
            if d.serial_number == serial:
                out.append(d)
        except Exception as exc:  # no permission to read strings: udev rules missing
            log.debug("cannot read serial of %s: %s", d, exc)
            denied.append((d, exc))
    if not out and denied:
        # a board is there but cannot be opened: say why rather than "not found"
        d, exc = denied[0]
        try:  # pyusb hides the open error behind "no langid" (a ValueError): surface it
            d.get_active_configuration()
        except usb.core.USBError as open_exc:
            exc = open_exc
        except Exception:
            pass
        raise translate_error(
            exc, f"sensor board at USB {d.bus}:{d.address}: reading its serial number", usb=True
        ) from exc
    return out


def find_projector_port(partner: str | None, ports: list[Any] | None = None) -> str:
    """The CDC-ACM port of this unit's projector.

    ``partner``: the projector serial the sensor board's pairing record names (None: the board
    was never paired).  With a partner only the port with that USB serial number is accepted;
    without one, only a single attached projector is - with two units attached, a guess could
    drive the other unit's laser.  ``ports``: ``serial.tools.list_ports.comports()`` (tests)."""
    if ports is None:
        from serial.tools import list_ports

        ports = list(list_ports.comports())
    ours = [p for p in ports if p.vid == U.VID and p.pid == U.PID_PROJECTOR]
    seen = ", ".join(f"{p.device} (serial {p.serial_number})" for p in ours) or "none"
    if partner:
        for p in ours:
            if p.serial_number == partner:
                return str(p.device)
        raise DeviceNotFoundError(
            f"the sensor board is paired with projector {partner}, which is not attached "
            f"(projectors seen: {seen}); plug it in, or pass projector=/dev/ttyACMx"
        )
    if len(ours) == 1:
        log.warning("sensor board has no pairing record; using the only projector, %s", ours[0].device)
        return str(ours[0].device)
    if not ours:
        raise DeviceNotFoundError(
            f"no projector port found (USB {U.VID:04x}:{U.PID_PROJECTOR:04x}); is it plugged in and "
            "are the udev rules installed (scanner doctor)? Or pass projector=/dev/ttyACMx"
        )
    raise ParameterError(
        f"{len(ours)} projectors attached ({seen}) and the sensor board has no pairing record: "
        "pass projector=PORT, and pair the unit with: scanner doctor --device URL --pair"
    )


def check_pairing(board: SensorBoard, projector_serial: str, pairing: PairRecord | None, port: str) -> None:
    """Refuse a projector that is not the one the board's pairing record names."""
    if pairing is None:
        log.warning(
            "sensor board %s has no pairing record: cannot verify that projector %s on %s belongs "
            "to it (pair it: scanner doctor --device URL --pair)",
            board.identity.serial, projector_serial, port,
        )
        return
    if pairing.board_serial != board.identity.serial:
        raise ScannerError(
            f"the pairing record in sensor board {board.identity.serial}'s EEPROM was written for "
            f"board {pairing.board_serial} (EEPROM copied?); re-pair: scanner doctor --device URL --pair",
            code="pairing",
        )
    if projector_serial != pairing.projector_serial:
        raise ScannerError(
            f"projector on {port} is {projector_serial}, but sensor board {board.identity.serial} is "
            f"paired with projector {pairing.projector_serial}: refusing to drive another unit's "
            "laser. Pass the paired projector's port (or none: it is found by serial), or, if the "
            "projector was replaced, re-pair: scanner doctor --device URL --pair",
            code="pairing",
        )


# ---------------------------------------------------------------------------------------------
Locator = Callable[[], tuple[str | None, Any]]


@dataclass
class _Conn:
    projector: SerialProjector
    board: SensorBoard
    port: str
    fps: int = 0  # trigger rate of the scans (link-limited), frames per second
    pairing: PairRecord | None = None
    uploaded: dict[int, int] = field(default_factory=dict)


class UsbScanner(Scanner, ExposureControl, LaserControl, SensorIdentity):
    """Projector (serial) + sensor board (USB) as one :class:`~scanner.device.Scanner`.

    ``locate()`` returns ``(projector_port, pyusb_device)`` of the unit - called at open and
    again to reconnect after the unit vanished; a port of None means "the projector the
    board's pairing record names".  At every connect the projector's serial is checked
    against the pairing record (a mismatch is refused) and the trigger rate against what the
    USB link carries.
    """

    backend = "usb"

    def __init__(
        self,
        url: str,
        locate: Locator,
        *,
        settings: ScanSettings | None = None,
        calibration: StereoCalibration | None = None,
        timeout_s: float = 5.0,
        sequence: Sequence | None = None,
        backend_name: str = "usb",
        projector_kw: dict[str, Any] | None = None,
    ) -> None:
        self.backend = backend_name
        super().__init__(url, timeout_s=timeout_s)
        self._locate = locate
        self.settings = settings or ScanSettings()
        self._calib_override = calibration
        self._calib_cache: StereoCalibration | None = None
        self._seq = sequence
        self._projector_kw = dict(projector_kw or {})
        self._conn: _Conn | None = None
        self.total_counters: collections.Counter[str] = collections.Counter()
        self._connect()

    # -- connection --------------------------------------------------------------------------
    def _connect(self) -> _Conn:
        port, dev = self._locate()
        board = SensorBoard(dev, timeout_s=min(self.timeout_s, 1.0))
        try:
            fps = self._link_fps(board)
            pairing = board.read_pairing()
            if port is None:
                port = find_projector_port(pairing.projector_serial if pairing else None)
            proj = SerialProjector(port, **self._projector_kw)
        except BaseException:
            board.close()
            raise
        try:
            check_pairing(board, proj.identity.serial, pairing, port)
        except BaseException:
            proj.close()
            board.close()
            raise
        self._conn = _Conn(proj, board, port, fps, pairing)
        self.log.info(
            "connected: projector %s on %s, board %s (%s fps)", proj.identity.serial, port,
            board.identity.serial, fps,
        )
        return self._conn

    def _link_fps(self, board: SensorBoard) -> int:
        """The trigger rate the scans use: the asked (or the board's maximum) rate, reduced to
        what the board's USB link carries; an explicit ``fps=`` above it is refused."""
        bi = board.identity
        want = int(self.settings.fps or bi.max_fps)
        cap = link_max_fps(board.link_speed, bi.width, bi.height)
        if cap is None or want <= cap:
            return want
        name, carries = USB_SPEEDS[int(board.link_speed or 0)]
        need = stream_bytes_per_s(bi.width, bi.height, want) / 1e6
        fix = (
            f"plug the board into a USB 3 port (SS, usually blue) with a USB 3 cable, or pass "
            f"fps={int(cap)} or less"
        )
        msg = (
            f"sensor board {bi.serial} is on a {name} link carrying ~{carries / 1e6:.0f} MB/s; "
            f"{want} fps x 2 cameras of RAW10 {bi.width}x{bi.height} need {need:.0f} MB/s"
        )
        if self.settings.fps or int(cap) < 1:
            raise ScannerError(f"{msg}: {fix}", code="link_speed")
        self.log.warning("%s: scanning at %d fps instead (%s)", msg, int(cap), fix)
        return int(cap)

    def _drop_connection(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            for part in (conn.projector, conn.board):
                with contextlib.suppress(Exception):
                    part.close()

    def _ensure(self) -> _Conn:
        if self._conn is not None:
            return self._conn
        try:
            return self._connect()
        except (DeviceNotFoundError, DeviceDisconnectedError) as exc:
            raise DeviceDisconnectedError(
                f"{self.url}: the unit is still disconnected ({exc.message}); plug it back in and "
                f"call scan() again, or reopen it with scanner.open({self.url!r})"
            ) from exc

    @property
    def connected(self) -> bool:
        return self._conn is not None

    @property
    def projector(self) -> SerialProjector:
        return self._ensure().projector

    @property
    def board(self) -> SensorBoard:
        return self._ensure().board

    @property
    def patterns_uploaded(self) -> bool:
        """True once this connection has put the scan's pattern profiles into the projector's
        slots (a reconnect or power cycle clears it: the projector's RAM is empty then)."""
        c = self._conn
        return c is not None and bool(c.uploaded)

    @property
    def uploaded_slots(self) -> list[int]:
        """Projector pattern slots known to hold what this driver uploaded (this connection)."""
        c = self._conn
        return sorted(c.uploaded) if c is not None else []

    @property
    def projector_limits(self) -> P.Limits:
        """The projector's eye-safety limits (on-time per frame, duty, current; us, mA)."""
        return self._ensure().projector.limits

    @property
    def exposure_us(self) -> int:
        """Camera exposure and projector on-time per frame of the next scans (us, 10..100000)."""
        return self.settings.exposure_us

    @exposure_us.setter
    def exposure_us(self, us: int) -> None:
        v = int(us)
        if v != us or not (10 <= v <= 100_000):
            raise ParameterError(f"exposure {us!r} us must be a whole number in 10..100000 us")
        self.settings.exposure_us = v

    @property
    def laser_current_ma(self) -> int:
        """Laser current set for the next scans (mA, 0..5000; the projector enforces its limit)."""
        return self.settings.current_ma

    @laser_current_ma.setter
    def laser_current_ma(self, ma: int) -> None:
        v = int(ma)
        if v != ma or not (0 <= v <= 5000):
            raise ParameterError(f"laser current {ma!r} mA must be a whole number in 0..5000 mA")
        self.settings.current_ma = v

    def sensor_identity(self) -> SensorInfo:
        """The sensor board's own identity block (bit depth of the raw values, image size)."""
        bi = self._ensure().board.identity
        return SensorInfo(bit_depth=int(bi.bit_depth), width=int(bi.width), height=int(bi.height),
                          model="sl-sensor-board", serial=bi.serial, firmware=bi.firmware)

    # -- Scanner internals ------------------------------------------------------------------
    def _info(self) -> DeviceInfo:
        c = self._ensure()
        pi, bi = c.projector.identity, c.board.identity
        return DeviceInfo(
            self.url,
            self.backend,
            bi.serial,
            firmware=f"projector {pi.firmware}, board {bi.firmware}",
            hardware_revision=bi.hardware_revision,
            extra={
                "projector_serial": pi.serial,
                "projector_port": c.port,
                "protocol_version": c.projector.version,
                "image_width": bi.width,
                "image_height": bi.height,
                "max_fps": bi.max_fps,
                "limits": pi.limits.__dict__,
            },
        )

    def _sequence(self) -> Sequence:
        if self._seq is None:
            from scanner.patterns import default_pattern_set

            c = self._ensure()
            self._seq = default_pattern_set(
                c.projector.identity.width, c.projector.identity.height
            ).sequence()
        return self._seq

    def _calibration(self) -> StereoCalibration:
        if self._calib_override is not None:
            return self._calib_override
        if self._calib_cache is None:
            self._calib_cache = self._read_calibration()
        return self._calib_cache

    def _read_calibration(self) -> StereoCalibration:
        c = self._ensure()
        try:
            return self._guard(c.board.read_calibration)
        except CalibrationError as exc:
            raise CalibrationError(
                f"{self.url}: the device's stored calibration is unusable "
                f"({exc.message}); scans refuse it - recalibrate or pass a "
                "calibration file"
            ) from exc

    def _write_calibration(self, calib: StereoCalibration) -> None:
        self._guard(self._ensure().board.write_calibration, calib)
        self._calib_cache = None

    def _status(self) -> dict[str, Any]:
        c = self._ensure()
        st = self._guard(c.projector.status).to_dict()
        bs = self._guard(c.board.status)
        return {
            "url": self.url,
            "backend": self.backend,
            "serial": c.board.identity.serial,
            "projector": st,
            "board": {
                "streaming": bs.streaming,
                "frames_sent": bs.frames_sent,
                "frames_dropped": bs.frames_dropped,
                "fifo_depth": bs.fifo_depth,
                "device_time_us": bs.device_time_us,
            },
            "counters": dict(self.total_counters),
        }

    def _close(self) -> None:
        self._drop_connection()

    def _guard(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run ``fn``; a vanished unit drops the connection (reconnect happens on next use)."""
        try:
            return fn(*args)
        except DeviceDisconnectedError as exc:
            self._drop_connection()
            raise DeviceDisconnectedError(
                f"{self.url}: unit disconnected ({exc.message}); no capture was saved. Plug it back "
                "in and call scan() again (this Scanner reconnects), or scanner.open(url) anew"
            ) from exc

    # -- capture -----------------------------------------------------------------------------
    def _prepare(self, c: _Conn, profiles: list[np.ndarray]) -> None:
        proj = c.projector
        for slot, prof in enumerate(profiles):
            _fmt, data = pack_profile(prof)
            want = crc32(data)
            if c.uploaded.get(slot) != want:
                have = proj.pattern_crc(slot)
                if have != want:
                    proj.upload_profile(slot, prof)
                c.uploaded[slot] = want
            proj.note_slot(slot, prof)

    def _check_safety_state(self, c: _Conn) -> None:
        st = c.projector.status()
        if st.fault_flags:
            st = c.projector.clear_faults()
        if st.fault_flags:
            from scanner.errors import SafetyError

            names = ", ".join(P.Fault(f).name.lower() for f in P.Fault if f and st.fault_flags & f)
            hint = {
                "interlock_open": "close the cover interlock",
                "over_temperature": "let the unit cool down",
            }
            tips = "; ".join(hint[n] for n in hint if n in names)
            raise SafetyError(
                f"{self.url}: projector laser is held off by fault(s): {names}"
                f"{' (' + tips + ')' if tips else ''}"
            )

    def _run_frames(
        self,
        c: _Conn,
        profiles: list[np.ndarray],
        tags: list[int],
        slots: list[int],
        counters: collections.Counter[str],
        timeout_s: float,
    ) -> list[RawFrame]:
        """Project ``slots`` once (tagged ``tags``) and return every verified frame received."""
        s = self.settings
        period = int(np.ceil(1e6 / c.fps))
        frames = [P.SeqFrame(slot, s.exposure_us, tag) for slot, tag in zip(slots, tags)]
        proj, board = c.projector, c.board
        proj.configure_sequence(period, frames)
        proj.set_laser_current(s.current_ma)
        board.set_trigger(U.TriggerMode.EXTERNAL)
        board.set_exposure(s.exposure_us)
        board.stream_start()
        asm = FrameAssembler()
        got: list[RawFrame] = []
        stalls0 = board.counters["usb_stalls"]
        try:
            proj.arm()
            proj.start()
            t_end = time.monotonic() + len(frames) * period / 1e6 + s.grace_s
            last_data = time.monotonic()
            any_data = False
            want = 2 * len(frames)
            while len(got) < want:
                view = board.read_transfer(min(0.05, timeout_s))
                now = time.monotonic()
                if view is None:
                    # after the sequence's expected end, 0.2 s of silence ends the run (what
                    # is missing is retried) - but only once the board has sent something: a
                    # board slow to start (a loaded host, a busy simulator) gets ``timeout_s``
                    if any_data and now > t_end and now - last_data > min(0.2, timeout_s):
                        break
                    if now - last_data > timeout_s:
                        break
                    continue
                last_data = now
                any_data = True
                f = asm.feed(view)
                if f is not None:
                    got.append(f)
            if len(got) < want:
                counters["usb_frames_lost"] += want - len(got)
            for ev in proj.events():
                if ev.kind == "fault":
                    counters["projector_fault_events"] += 1
        finally:
            for k, v in asm.counters.items():
                counters[k] += v
            counters["usb_stalls"] += board.counters["usb_stalls"] - stalls0
            failing = sys.exc_info()[1] is not None
            try:
                proj.disarm()  # the laser driver stays off between runs
                board.stream_stop()
            except ScannerError as exc:
                if not failing:  # never mask the error that is already on its way out
                    if isinstance(exc, DeviceDisconnectedError):
                        raise
                    self.log.warning("stream stop failed: %s", exc)
        if not got:
            raise DeviceTimeoutError(
                f"{self.url}: the sensor board delivered no frame within {timeout_s:.1f} s of the "
                "projector's sequence (trigger cable? projector fault?)"
            )
        return got

    def _collect(
        self, profiles: list[np.ndarray], tags_all: list[int], timeout_s: float
    ) -> tuple[dict[int, tuple[RawFrame, RawFrame]], collections.Counter[str], dict[str, Any]]:
        c = self._ensure()
        counters: collections.Counter[str] = collections.Counter()
        before = collections.Counter(c.projector.counters)
        stats: dict[str, Any] = {"attempts": 0}
        self._check_safety_state(c)
        self._prepare(c, profiles)
        pairs: dict[int, tuple[RawFrame, RawFrame]] = {}
        mismatches: list[tuple[int, int]] = []
        last_headers: dict[str, list[int]] = {"left": [], "right": []}
        slot_of = {t: i for i, t in enumerate(tags_all)}
        for attempt in range(self.settings.max_attempts):
            missing = [t for t in tags_all if t not in pairs]
            if not missing:
                break
            if attempt:
                counters["rescans"] += 1
                counters["frames_recaptured"] += len(missing)
                if self.settings.retry == "full":
                    missing = list(tags_all)
                    pairs.clear()
            stats["attempts"] = attempt + 1
            frames = self._run_frames(
                c, profiles, missing, [slot_of[t] for t in missing], counters, timeout_s
            )
            new, mm = pair_frames(frames, set(missing))
            last_headers = _header_indices(frames)
            ts = [f.timestamp_us for f in frames]
            span = max(ts) - min(ts) + self.settings.exposure_us
            stats.setdefault("attempt_spans_us", []).append(int(span))
            mismatches += mm
            counters["trigger_mismatches"] += len(mm)
            pairs.update(new)
        missing = [t for t in tags_all if t not in pairs]
        for k, v in (collections.Counter(c.projector.counters) - before).items():
            counters[k] += v
        if missing:
            if mismatches:
                pos = {t: i for i, t in enumerate(tags_all)}
                deltas = [pos.get(r, len(tags_all)) - pos.get(lf, 0) for lf, r in mismatches]
                d = max(set(deltas), key=deltas.count)
                late = "right" if d > 0 else "left"
                err = ScannerError(
                    f"{self.url}: left and right frames of the same trigger carry different pattern "
                    f"indices ({len(mismatches)} times): the {late} camera's trigger is late by "
                    f"{abs(d)} frame(s); check the trigger wiring / camera trigger delay",
                    code="trigger_sync",
                )
                # what the frame headers of the last run said, in trigger order (self-test)
                err.pattern_indices = last_headers  # type: ignore[attr-defined]
                err.projected_indices = list(missing)  # type: ignore[attr-defined]
                raise err
            raise DeviceTimeoutError(
                f"{self.url}: {len(missing)} of {len(tags_all)} patterns still missing after "
                f"{self.settings.max_attempts} attempts (frames lost on USB: "
                f"{dict((k, v) for k, v in counters.items() if k.startswith('usb_'))})"
            )
        return pairs, counters, stats

    def _capture_full(
        self, timeout_s: float
    ) -> tuple[Capture, collections.Counter[str], list[int], dict[str, Any]]:
        seq = self._sequence()
        calib = self._calibration()
        profiles = sequence_profiles(seq)
        tags = list(range(len(seq)))
        pairs, counters, stats = self._guard(self._collect, profiles, tags, timeout_s)
        left = np.stack([pairs[t][0].image for t in tags])
        right = np.stack([pairs[t][1].image for t in tags])
        ts = [int(pairs[t][0].timestamp_us) for t in tags]
        c = self._ensure()
        meta = {
            "device": {
                "url": self.url,
                "serial": c.board.identity.serial,
                "backend": self.backend,
                "projector_serial": c.projector.identity.serial,
            },
            "device_timestamps_us": ts,
            "device_timestamps_right_us": [int(pairs[t][1].timestamp_us) for t in tags],
            # the pattern index each stored frame's sensor-board header carried, per camera
            "pattern_indices": {
                "left": [int(pairs[t][0].pattern_index) for t in tags],
                "right": [int(pairs[t][1].pattern_index) for t in tags],
            },
            "exposure_us": self.settings.exposure_us,
            "laser_current_ma": self.settings.current_ma,
            # the sequence's frame rate (1 / the projector period): the motion analysis needs it
            "fps": 1e6 / int(np.ceil(1e6 / c.fps)),
            "recovered": {k: int(v) for k, v in counters.items() if v},
        }
        cap = Capture(seq, left, right, calib, int(c.board.identity.bit_depth), meta)
        self.total_counters.update(counters)
        return cap, counters, ts, stats

    def _capture(self, *, timeout_s: float) -> Capture:
        return self._capture_full(timeout_s)[0]

    def _scan(self, *, timeout_s: float) -> ScanResult:
        with self._lock:
            self._check_open()
            t0 = time.perf_counter()
            cap, counters, ts, stats = self._capture_full(timeout_s)
            res = ScanResult(
                next(self._scan_ids),
                cap,
                device_timestamps_us=ts,
                counters={k: int(v) for k, v in counters.items() if v},
            )
            res.timings_ms["capture"] = (time.perf_counter() - t0) * 1e3
            spans = stats.get("attempt_spans_us", [])
            # device time of one full run of the sequence, and of all runs incl. re-projections
            res.timings_ms["device_sequence"] = spans[0] / 1e3 if spans else 0.0
            res.timings_ms["device_total"] = sum(spans) / 1e3
            res.counters["attempts"] = int(stats["attempts"])
            return res

    def _capture_flood(self, *, timeout_s: float) -> tuple[np.ndarray, np.ndarray]:
        c = self._ensure()
        w = c.projector.identity.width
        seq_profiles = sequence_profiles(self._sequence())
        white = np.full(w, 255, np.uint8)
        profiles = list(seq_profiles)
        slot = next((i for i, p in enumerate(profiles) if np.all(p == 255)), None)
        if slot is None:
            slot = len(profiles)
            profiles.append(white)
        tag = 0xFF00
        tags = [tag]

        def run() -> tuple[np.ndarray, np.ndarray]:
            counters: collections.Counter[str] = collections.Counter()
            self._check_safety_state(c)
            self._prepare(c, profiles)
            for _ in range(self.settings.max_attempts):
                frames = self._run_frames(c, profiles, tags, [slot], counters, timeout_s)
                pairs, _ = pair_frames(frames, {tag})
                if tag in pairs:
                    self.total_counters.update(counters)
                    return pairs[tag][0].image, pairs[tag][1].image
                counters["rescans"] += 1
            raise DeviceTimeoutError(
                f"{self.url}: no complete flood-lit pair after {self.settings.max_attempts} attempts"
            )

        return self._guard(run)


# ---------------------------------------------------------------------------------------------
USB_KEYS = {
    "serial",
    "projector",
    "exposure",
    "current",
    "fps",
    "attempts",
    "retry",
    "calibration",
    "timeout",
}


def open_usb_scanner(url: str, parsed: Any, **kwargs: Any) -> UsbScanner:
    """Open ``usb://?serial=SN[&projector=PORT]...`` (see module docstring)."""
    parsed.check_keys(USB_KEYS)
    serial = parsed.params.get("serial") or None
    settings = settings_from_url(parsed)
    timeout_s = parsed.get_float("timeout", 5.0, 0.1, 600.0, " s")
    calib = kwargs.pop("calibration", None) or calibration_from_url(parsed)
    backend = kwargs.pop("usb_backend", None)
    port_param = parsed.params.get("projector")

    def locate() -> tuple[str, Any]:
        devs = find_boards(backend, serial)
        if not devs:
            raise DeviceNotFoundError(
                f"no sensor board found (USB {U.VID:04x}:{U.PID_SENSOR_BOARD:04x}"
                f"{', serial ' + serial if serial else ''}); is it plugged in and "
                "are the udev rules installed (scanner devices)?"
            )
        if len(devs) > 1 and serial is None:
            raise ParameterError(f"{len(devs)} sensor boards attached: choose one with ?serial=")
        return port_param or None, devs[0]  # None: the projector the board's pairing names

    return UsbScanner(url, locate, settings=settings, calibration=calib, timeout_s=timeout_s, **kwargs)


def _projector_ports() -> list[dict[str, Any]]:
    from serial.tools import list_ports

    return [
        {
            "backend": "usb-projector",
            "port": p.device,
            "serial": p.serial_number,
            "vid_pid": f"{p.vid:04x}:{p.pid:04x}",
        }
        for p in list_ports.comports()
        if p.vid == U.VID and p.pid == U.PID_PROJECTOR
    ]


def list_units(backend: Any = None) -> list[dict[str, Any]]:
    """Attached sensor boards and projector ports (for ``scanner devices``); never raises for an
    absent backend."""
    out: list[dict[str, Any]] = []
    try:
        devs = find_boards(backend)
    except ScannerError as exc:
        return [{"backend": "usb", "error": exc.message}, *_projector_ports()]
    for d in devs:
        entry: dict[str, Any] = {
            "backend": "usb",
            "bus": d.bus,
            "address": d.address,
            "vid_pid": f"{d.idVendor:04x}:{d.idProduct:04x}",
        }
        try:
            entry["serial"] = d.serial_number
            entry["url"] = f"usb://?serial={d.serial_number}"
        except Exception as exc:
            entry["error"] = f"cannot read the serial number ({exc}): udev rules missing?"
        out.append(entry)
    return out + _projector_ports()
