"""Sensor-board USB protocol, version 1 (docs/protocol.md, part 2, is the normative text).

Vendor control requests on endpoint 0 (``bmRequestType`` 0x40 host-to-device / 0xC0
device-to-host, recipient device) carry settings, identity, status and the calibration
EEPROM; bulk IN endpoint 0x81 carries frames.  A frame of ``payload_size`` bytes travels as one
or more bulk transfers, each starting with the 48-byte :class:`FrameHeader` (with that
transfer's ``chunk_offset``/``chunk_size``) followed by ``chunk_size`` payload bytes.
Payloads are RAW10 packed (MIPI CSI-2 style: 4 pixels in 5 bytes, four high bytes then one
byte of the four 2-bit remainders, pixel 0 in the lowest bits).  All fields little-endian.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

import numpy as np
from numba import njit

from scanner.errors import ParameterError, ProtocolError
from scanner.framing import crc32

__all__ = [
    "BULK_IN",
    "EEPROM_PAGE",
    "FRAME_MAGIC",
    "NO_PATTERN",
    "PID_PROJECTOR",
    "PID_SENSOR_BOARD",
    "USB_PROTOCOL_VERSION",
    "VID",
    "BoardIdentity",
    "BoardStatus",
    "FrameHeader",
    "Req",
    "TriggerMode",
    "pack_raw10",
    "parse_frame_header",
    "unpack_raw10",
]

#: pid.codes test VID/PIDs (placeholders until the product gets its own)
VID = 0x1209
PID_SENSOR_BOARD = 0x5CA1
PID_PROJECTOR = 0x5CA0
USB_PROTOCOL_VERSION = 1
BULK_IN = 0x81
EEPROM_PAGE = 1024
REQ_OUT = 0x40
REQ_IN = 0xC0
FRAME_MAGIC = b"SLFR"
NO_PATTERN = 0xFFFF
MAX_CHUNK = 256 * 1024


class Req(enum.IntEnum):
    IDENTIFY = 0x01  # IN, BoardIdentity
    SET_EXPOSURE = 0x02  # OUT, wValue camera mask, data u32 exposure (us)
    SET_GAIN = 0x03  # OUT, wValue camera mask, data u16 gain (1/100 dB... x100)
    SET_TRIGGER = 0x04  # OUT, wValue TriggerMode
    STREAM_START = 0x05  # OUT, no data; flushes the frame FIFO
    STREAM_STOP = 0x06  # OUT, no data
    GET_STATUS = 0x07  # IN, BoardStatus
    EEPROM_READ = 0x08  # IN, wValue offset, wLength <= EEPROM_PAGE
    EEPROM_WRITE = 0x09  # OUT, wValue offset, data <= EEPROM_PAGE
    SET_FPS = 0x0A  # OUT, wValue frames per second (free-run rate, max trigger rate)


class TriggerMode(enum.IntEnum):
    FREE_RUN = 0
    EXTERNAL = 1


@dataclass(frozen=True)
class BoardIdentity:
    protocol_version: int
    serial: str
    firmware: str
    hardware_revision: str
    width: int
    height: int
    bit_depth: int
    cameras: int
    eeprom_size: int
    max_fps: int

    STRUCT = struct.Struct("<H16s16s8sHHBBIH")

    def pack(self) -> bytes:
        return self.STRUCT.pack(
            self.protocol_version,
            self.serial.encode()[:16],
            self.firmware.encode()[:16],
            self.hardware_revision.encode()[:8],
            self.width,
            self.height,
            self.bit_depth,
            self.cameras,
            self.eeprom_size,
            self.max_fps,
        )

    @classmethod
    def unpack(cls, data: bytes) -> BoardIdentity:
        if len(data) != cls.STRUCT.size:
            raise ProtocolError(f"IDENTIFY reply is {len(data)} bytes, expected {cls.STRUCT.size}")
        v, s, fw, hw, w, h, bd, cams, ee, fps = cls.STRUCT.unpack(bytes(data))

        def txt(b: bytes) -> str:
            return b.rstrip(b"\x00").decode("utf-8", "replace")

        return cls(v, txt(s), txt(fw), txt(hw), w, h, bd, cams, ee, fps)


@dataclass(frozen=True)
class BoardStatus:
    streaming: bool
    trigger_mode: int
    frames_sent: int
    frames_dropped: int
    fifo_depth: int
    temperature_cdeg: int
    device_time_us: int

    STRUCT = struct.Struct("<BBIIHhQ")

    def pack(self) -> bytes:
        return self.STRUCT.pack(
            int(self.streaming),
            self.trigger_mode,
            self.frames_sent,
            self.frames_dropped,
            self.fifo_depth,
            self.temperature_cdeg,
            self.device_time_us,
        )

    @classmethod
    def unpack(cls, data: bytes) -> BoardStatus:
        if len(data) != cls.STRUCT.size:
            raise ProtocolError(f"GET_STATUS reply is {len(data)} bytes, expected {cls.STRUCT.size}")
        st, tm, fs, fd, q, t, dt = cls.STRUCT.unpack(bytes(data))
        return cls(bool(st), tm, fs, fd, q, t, dt)


_HDR = struct.Struct("<4sBBBBIHHQHHIIII")
_HDR_CRC = struct.Struct("<I")
HEADER_SIZE = _HDR.size + _HDR_CRC.size  # 48


@dataclass(frozen=True)
class FrameHeader:
    """The header at the start of every bulk transfer.

    ``camera``: 0 left, 1 right; ``frame_counter``: trigger count since stream start (same for
    both cameras of one trigger); ``pattern_index``: the tag the projector drove while this
    exposure ran (``NO_PATTERN`` when none); ``timestamp_us``: device clock at exposure start;
    ``payload_size``/``payload_crc``: of the whole frame; ``chunk_offset``/``chunk_size``: the
    part of the payload in this transfer.
    """

    camera: int
    frame_counter: int
    pattern_index: int
    timestamp_us: int
    width: int
    height: int
    bit_depth: int
    payload_size: int
    payload_crc: int
    chunk_offset: int
    chunk_size: int
    flags: int = 0
    version: int = USB_PROTOCOL_VERSION

    def pack(self) -> bytes:
        head = _HDR.pack(
            FRAME_MAGIC,
            self.version,
            self.camera,
            self.bit_depth,
            self.flags,
            self.frame_counter,
            self.pattern_index,
            0,
            self.timestamp_us,
            self.width,
            self.height,
            self.payload_size,
            self.payload_crc,
            self.chunk_offset,
            self.chunk_size,
        )
        return head + _HDR_CRC.pack(crc32(head))


def raw10_size(width: int, height: int) -> int:
    return width * height * 5 // 4


def parse_frame_header(data: bytes | bytearray | memoryview) -> FrameHeader:
    """Parse and check a transfer's header (any defect raises ProtocolError)."""
    if len(data) < HEADER_SIZE:
        raise ProtocolError(
            f"bulk transfer of {len(data)} bytes is shorter than the {HEADER_SIZE}-byte header",
            code="framing",
        )
    head = bytes(data[: _HDR.size])
    (crc,) = _HDR_CRC.unpack_from(data, _HDR.size)
    if crc32(head) != crc:
        raise ProtocolError("frame header CRC mismatch", code="crc")
    (magic, ver, cam, bd, flags, counter, pidx, _res, ts, w, h, size, pcrc, off, csize) = _HDR.unpack(head)
    if magic != FRAME_MAGIC:
        raise ProtocolError(f"bad frame magic {magic!r}", code="framing")
    if ver != USB_PROTOCOL_VERSION:
        raise ProtocolError(f"frame header version {ver} is not supported", code="version")
    if cam > 1:
        raise ProtocolError(f"frame header names camera {cam}", code="framing")
    if bd != 10:
        raise ProtocolError(f"frame bit depth {bd} is not supported (RAW10 only)", code="framing")
    if not (1 <= w <= 8192 and 1 <= h <= 8192) or w % 4:
        raise ProtocolError(f"frame size {w}x{h} is invalid (width must be a multiple of 4)", code="framing")
    if size != raw10_size(w, h):
        raise ProtocolError(f"payload size {size} does not match RAW10 {w}x{h}", code="framing")
    if off + csize > size or csize > MAX_CHUNK:
        raise ProtocolError(f"chunk {off}+{csize} lies outside the {size}-byte payload", code="framing")
    if len(data) != HEADER_SIZE + csize:
        raise ProtocolError(
            f"transfer holds {len(data) - HEADER_SIZE} payload bytes, header says {csize}", code="framing"
        )
    return FrameHeader(cam, counter, pidx, ts, w, h, bd, size, pcrc, off, csize, flags, ver)


@njit(cache=True, nogil=True)
def _pack_raw10_kernel(flat: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - numba
    for g in range(flat.size // 4):
        p0, p1, p2, p3 = flat[4 * g], flat[4 * g + 1], flat[4 * g + 2], flat[4 * g + 3]
        o = 5 * g
        out[o] = p0 >> 2
        out[o + 1] = p1 >> 2
        out[o + 2] = p2 >> 2
        out[o + 3] = p3 >> 2
        out[o + 4] = (p0 & 3) | ((p1 & 3) << 2) | ((p2 & 3) << 4) | ((p3 & 3) << 6)


@njit(cache=True, nogil=True)
def _unpack_raw10_kernel(b: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - numba
    for g in range(out.size // 4):
        o = 5 * g
        lo = np.uint16(b[o + 4])
        out[4 * g] = (np.uint16(b[o]) << 2) | (lo & 3)
        out[4 * g + 1] = (np.uint16(b[o + 1]) << 2) | ((lo >> 2) & 3)
        out[4 * g + 2] = (np.uint16(b[o + 2]) << 2) | ((lo >> 4) & 3)
        out[4 * g + 3] = (np.uint16(b[o + 3]) << 2) | ((lo >> 6) & 3)


def pack_raw10(img: np.ndarray) -> np.ndarray:
    """Pack uint16 values (< 1024), shape (H, W) with W % 4 == 0, into RAW10 bytes (uint8)."""
    a = np.asarray(img)
    if a.ndim != 2 or a.shape[1] % 4:
        raise ParameterError(f"RAW10 needs a 2-D image whose width is a multiple of 4, got {a.shape}")
    if a.dtype != np.uint16:
        raise ParameterError(f"RAW10 packs uint16 values, got {a.dtype}")
    if a.size and int(a.max()) > 1023:
        raise ParameterError("RAW10 values must be below 1024")
    out = np.empty(a.size * 5 // 4, np.uint8)
    _pack_raw10_kernel(np.ascontiguousarray(a).reshape(-1), out)
    return out


def unpack_raw10(data: bytes | bytearray | memoryview | np.ndarray, width: int, height: int) -> np.ndarray:
    """Unpack RAW10 bytes into a uint16 (height, width) image."""
    b = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1)
    if width % 4 or width <= 0 or height <= 0 or b.size != raw10_size(width, height):
        raise ProtocolError(f"{b.size} RAW10 bytes do not hold a {width}x{height} image", code="framing")
    out = np.empty(width * height, np.uint16)
    _unpack_raw10_kernel(np.ascontiguousarray(b, dtype=np.uint8), out)
    return out.reshape(height, width)
