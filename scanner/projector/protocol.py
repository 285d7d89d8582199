"""The projector's serial protocol, version 1 (docs/protocol.md is the normative text).

On the wire every message is ``COBS(body) 0x00``; ``body`` is::

    offset size  field
    0      1     protocol version (1)
    1      1     type: 1 request, 2 response (ACK), 3 NAK, 4 event
    2      1     sequence number (requests 1..255; the response echoes it; events 0)
    3      1     command (responses, NAKs and events echo / name the command)
    4      2     payload length L (little-endian, <= MAX_PAYLOAD)
    6      L     payload (little-endian fields, per command below)
    6+L    4     CRC-32 (IEEE, zlib) of bytes 0 .. 6+L-1, little-endian

A NAK's payload is ``u8 error code, u32 detail, utf-8 message``.  Link-level NAKs (a frame
that failed to decode, so its sequence number is unknown) carry seq 0 and command 0.
:func:`decode_message` turns any byte string into a :class:`Message` or raises
:class:`~scanner.errors.ProtocolError`; nothing else.
"""

from __future__ import annotations

import contextlib
import enum
import struct
from dataclasses import dataclass, field
from typing import Any

from scanner.errors import ProtocolError
from scanner.framing import cobs_decode, cobs_encode, crc32

__all__ = [
    "HEADER",
    "MAX_ENCODED",
    "MAX_PAYLOAD",
    "PROTOCOL_VERSION",
    "SUPPORTED_VERSIONS",
    "Cmd",
    "ErrorCode",
    "Event",
    "Fault",
    "Identity",
    "Limits",
    "Message",
    "MsgType",
    "PatternFormat",
    "SeqFrame",
    "Status",
    "decode_message",
    "encode_message",
    "nak_payload",
    "pack_sequence",
    "parse_nak",
    "unpack_sequence",
]

PROTOCOL_VERSION = 1
SUPPORTED_VERSIONS = (1,)
MAX_PAYLOAD = 512
HEADER = struct.Struct("<BBBBH")
_CRC = struct.Struct("<I")
#: largest encoded frame (COBS adds one byte per 254, plus the delimiter)
MAX_ENCODED = HEADER.size + MAX_PAYLOAD + _CRC.size + (HEADER.size + MAX_PAYLOAD + 4) // 254 + 2


class MsgType(enum.IntEnum):
    REQUEST = 1
    RESPONSE = 2
    NAK = 3
    EVENT = 4


class Cmd(enum.IntEnum):
    HELLO = 0x01
    IDENTIFY = 0x02
    UPLOAD_BEGIN = 0x10
    UPLOAD_CHUNK = 0x11
    UPLOAD_END = 0x12
    PATTERN_INFO = 0x13
    CONFIGURE_SEQUENCE = 0x20
    ARM = 0x21
    START = 0x22
    STOP = 0x23
    DISARM = 0x24
    SET_LASER_CURRENT = 0x30
    STATUS = 0x40
    HEARTBEAT = 0x41
    CLEAR_FAULTS = 0x42
    SET_WATCHDOG = 0x43


class Event(enum.IntEnum):
    FAULT = 0x80
    SEQUENCE_DONE = 0x81


class ErrorCode(enum.IntEnum):
    OK = 0
    FRAMING = 1  # link level: frame failed COBS/CRC/length checks (seq unknown)
    VERSION = 2  # protocol version not supported (detail = highest supported)
    UNKNOWN_COMMAND = 3
    BAD_LENGTH = 4
    BAD_PARAMETER = 5
    SAFETY = 6  # request would break an eye-safety limit (detail = limit value)
    STATE = 7  # not allowed in the current state (e.g. START when not armed)
    FAULT_ACTIVE = 8  # a latched fault blocks the request (detail = fault flags)
    CRC_MISMATCH = 9  # uploaded pattern's CRC differs from the announced one
    COOLDOWN = 10  # duty-cycle off-time not yet elapsed (detail = us to wait)
    BUSY = 11


class Fault(enum.IntFlag):
    """Latched fault flags (status.fault_flags, FAULT events)."""

    NONE = 0
    INTERLOCK_OPEN = 1 << 0
    OVER_TEMPERATURE = 1 << 1
    WATCHDOG = 1 << 2  # host heartbeat missed
    OVER_CURRENT = 1 << 3
    ON_TIME = 1 << 4  # a sequence tried to exceed the on-time budget
    INTERNAL = 1 << 7


class PatternFormat(enum.IntEnum):
    """How an uploaded pattern is stored: the stripe projector shows column profiles."""

    PROFILE_1BIT = 1  # width bits, LSB first within each byte: column c on when bit set
    PROFILE_8BIT = 2  # width bytes, 0 = off .. 255 = full on


@dataclass(frozen=True)
class Message:
    """One decoded protocol message."""

    type: MsgType
    seq: int
    cmd: int
    payload: bytes = b""
    version: int = PROTOCOL_VERSION


def encode_message(msg: Message) -> bytes:
    """The wire bytes of ``msg``: ``COBS(header payload crc) 0x00``."""
    if len(msg.payload) > MAX_PAYLOAD:
        raise ProtocolError(
            f"payload of {len(msg.payload)} bytes exceeds MAX_PAYLOAD={MAX_PAYLOAD}", code="too_large"
        )
    body = HEADER.pack(
        msg.version & 0xFF, int(msg.type), msg.seq & 0xFF, int(msg.cmd) & 0xFF, len(msg.payload)
    ) + bytes(msg.payload)
    return cobs_encode(body + _CRC.pack(crc32(body))) + b"\x00"


def decode_message(frame: bytes | bytearray) -> Message:
    """Decode one frame (COBS bytes without the delimiter) or raise ProtocolError."""
    if len(frame) > MAX_ENCODED:
        raise ProtocolError(f"frame of {len(frame)} bytes exceeds {MAX_ENCODED}", code="too_large")
    body = cobs_decode(frame)
    if len(body) < HEADER.size + _CRC.size:
        raise ProtocolError(f"frame of {len(body)} bytes is shorter than header + CRC", code="framing")
    (crc,) = _CRC.unpack_from(body, len(body) - 4)
    if crc32(body[:-4]) != crc:
        raise ProtocolError("frame CRC mismatch", code="crc")
    version, mtype, seq, cmd, length = HEADER.unpack_from(body, 0)
    if length != len(body) - HEADER.size - _CRC.size:
        raise ProtocolError(
            f"length field {length} disagrees with the frame ({len(body) - 10} bytes)", code="framing"
        )
    if length > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {length} bytes exceeds MAX_PAYLOAD", code="too_large")
    try:
        t = MsgType(mtype)
    except ValueError:
        raise ProtocolError(f"unknown message type {mtype}", code="framing") from None
    if version not in SUPPORTED_VERSIONS:
        raise ProtocolError(
            f"protocol version {version} is not supported (have {SUPPORTED_VERSIONS})", code="version"
        )
    return Message(t, seq, cmd, bytes(body[HEADER.size : -4]), version)


# -- payloads ------------------------------------------------------------------------------
_NAK = struct.Struct("<BI")


def nak_payload(code: ErrorCode, detail: int = 0, message: str = "") -> bytes:
    text = message.encode("utf-8", "replace")[: MAX_PAYLOAD - _NAK.size]
    return _NAK.pack(int(code), detail & 0xFFFFFFFF) + text


def parse_nak(payload: bytes) -> tuple[ErrorCode | int, int, str]:
    """(error code, detail, message) of a NAK payload; ProtocolError if malformed."""
    if len(payload) < _NAK.size:
        raise ProtocolError(f"NAK payload of {len(payload)} bytes is too short", code="framing")
    code, detail = _NAK.unpack_from(payload, 0)
    with contextlib.suppress(ValueError):
        code = ErrorCode(code)
    return code, detail, payload[_NAK.size :].decode("utf-8", "replace")


def _unpack(st: struct.Struct, payload: bytes, what: str) -> tuple[Any, ...]:
    if len(payload) != st.size:
        raise ProtocolError(f"{what} payload is {len(payload)} bytes, expected {st.size}", code="framing")
    return st.unpack(payload)


@dataclass(frozen=True)
class Limits:
    """Eye-safety limits the firmware enforces (and reports in IDENTIFY).

    ``max_current_ma``: laser drive current; ``max_on_time_us``: summed exposure of the lit
    frames of one sequence; ``min_off_us``: off-time after each pulse (also >= the pulse, i.e.
    duty <= 50 %); ``cooldown_ratio_pct``: off-time before the next sequence, in percent of the
    previous sequence's on-time; ``watchdog_min_ms``/``watchdog_max_ms``: heartbeat window.
    """

    max_current_ma: int = 1000
    max_on_time_us: int = 150_000
    min_off_us: int = 1000
    cooldown_ratio_pct: int = 100
    watchdog_min_ms: int = 50
    watchdog_max_ms: int = 2000

    STRUCT = struct.Struct("<HIIHHH")

    def pack(self) -> bytes:
        return self.STRUCT.pack(
            self.max_current_ma,
            self.max_on_time_us,
            self.min_off_us,
            self.cooldown_ratio_pct,
            self.watchdog_min_ms,
            self.watchdog_max_ms,
        )

    @classmethod
    def unpack(cls, data: bytes) -> Limits:
        return cls(*_unpack(cls.STRUCT, data, "limits"))


@dataclass(frozen=True)
class Identity:
    """IDENTIFY response: serial, firmware, hardware revision, pattern geometry and limits."""

    serial: str
    firmware: str
    hardware_revision: str
    width: int
    height: int
    slots: int
    max_frames: int
    limits: Limits = field(default_factory=Limits)

    STRUCT = struct.Struct("<16s16s8sHHBB")

    def pack(self) -> bytes:
        return (
            self.STRUCT.pack(
                self.serial.encode()[:16],
                self.firmware.encode()[:16],
                self.hardware_revision.encode()[:8],
                self.width,
                self.height,
                self.slots,
                self.max_frames,
            )
            + self.limits.pack()
        )

    @classmethod
    def unpack(cls, data: bytes) -> Identity:
        n = cls.STRUCT.size
        if len(data) != n + Limits.STRUCT.size:
            raise ProtocolError(
                f"IDENTIFY payload is {len(data)} bytes, expected {n + Limits.STRUCT.size}", code="framing"
            )
        s, fw, hw, w, h, slots, mf = cls.STRUCT.unpack_from(data, 0)

        def txt(b: bytes) -> str:
            return b.rstrip(b"\x00").decode("utf-8", "replace")

        return cls(txt(s), txt(fw), txt(hw), w, h, slots, mf, Limits.unpack(data[n:]))


class State(enum.IntEnum):
    IDLE = 0
    ARMED = 1
    RUNNING = 2
    FAULT = 3


@dataclass(frozen=True)
class Status:
    """STATUS response. Temperature in units of 0.01 degC, current in mA, times in us."""

    state: int
    laser_enabled: bool
    laser_on: bool
    current_ma: int
    temperature_cdeg: int
    interlock_closed: bool
    fault_flags: int
    frames_done: int
    device_time_us: int
    cooldown_left_us: int

    STRUCT = struct.Struct("<BBBHhBIHQI")

    def pack(self) -> bytes:
        return self.STRUCT.pack(
            self.state,
            int(self.laser_enabled),
            int(self.laser_on),
            self.current_ma,
            self.temperature_cdeg,
            int(self.interlock_closed),
            self.fault_flags,
            self.frames_done,
            self.device_time_us,
            self.cooldown_left_us,
        )

    @classmethod
    def unpack(cls, data: bytes) -> Status:
        st, le, lo, cur, temp, il, ff, fd, t, cd = _unpack(cls.STRUCT, data, "STATUS")
        return cls(st, bool(le), bool(lo), cur, temp, bool(il), ff, fd, t, cd)

    @property
    def temperature_c(self) -> float:
        return self.temperature_cdeg / 100.0

    def to_dict(self) -> dict[str, Any]:
        try:
            state = State(self.state).name.lower()
        except ValueError:
            state = str(self.state)
        return {
            "state": state,
            "laser_enabled": self.laser_enabled,
            "laser_on": self.laser_on,
            "laser_current_ma": self.current_ma,
            "temperature_c": self.temperature_c,
            "interlock_closed": self.interlock_closed,
            "faults": [f.name.lower() for f in Fault if f and self.fault_flags & f],
            "frames_done": self.frames_done,
            "device_time_us": self.device_time_us,
            "cooldown_left_us": self.cooldown_left_us,
        }


@dataclass(frozen=True)
class SeqFrame:
    """One frame of a configured sequence: pattern ``slot``, exposure (us), ``tag`` (the
    pattern index the projector drives onto the cameras' pattern-index lines), trigger mask
    (bit 0 left camera, bit 1 right camera)."""

    slot: int
    exposure_us: int
    tag: int
    trigger_mask: int = 0b11


_SEQ_HEAD = struct.Struct("<BBI")  # total frames n, index of this message's first frame, period (us)
_SEQ_FRAME = struct.Struct("<BIHB")


def pack_sequence(
    period_us: int, frames: list[SeqFrame], *, first: int = 0, total: int | None = None
) -> bytes:
    """One CONFIGURE_SEQUENCE payload: ``frames`` are frames ``first ..`` of a ``total``-frame
    sequence (default: the whole sequence in one message)."""
    total = len(frames) if total is None else total
    out = bytearray(_SEQ_HEAD.pack(total, first, period_us))
    for f in frames:
        out += _SEQ_FRAME.pack(f.slot, f.exposure_us, f.tag, f.trigger_mask)
    if len(out) > MAX_PAYLOAD:
        raise ProtocolError(
            f"{len(frames)} frames do not fit one CONFIGURE_SEQUENCE message", code="too_large"
        )
    return bytes(out)


def unpack_sequence(data: bytes) -> tuple[int, int, int, list[SeqFrame]]:
    """(total frames, first index, period us, frames) of a CONFIGURE_SEQUENCE payload."""
    if len(data) < _SEQ_HEAD.size:
        raise ProtocolError("CONFIGURE_SEQUENCE payload too short", code="framing")
    total, first, period = _SEQ_HEAD.unpack_from(data, 0)
    body = len(data) - _SEQ_HEAD.size
    if body % _SEQ_FRAME.size or body == 0:
        raise ProtocolError(
            f"CONFIGURE_SEQUENCE holds {body} frame bytes, not a positive multiple of {_SEQ_FRAME.size}",
            code="framing",
        )
    k = body // _SEQ_FRAME.size
    if first + k > total:
        raise ProtocolError(
            f"CONFIGURE_SEQUENCE frames {first}..{first + k - 1} exceed its {total} frames", code="framing"
        )
    frames = [SeqFrame(*_SEQ_FRAME.unpack_from(data, _SEQ_HEAD.size + i * _SEQ_FRAME.size)) for i in range(k)]
    return total, first, period, frames


# fixed-layout payloads used by client and firmware
HELLO = struct.Struct("<BB")  # request: min, max version; response: chosen, 0
HELLO_REPLY = struct.Struct("<BHH")  # chosen version, max payload, capability bits
UPLOAD_BEGIN = struct.Struct("<BBHII")  # slot, format, width, length, crc32
UPLOAD_CHUNK_HEAD = struct.Struct("<BI")  # slot, offset (+ data)
SLOT = struct.Struct("<B")
UPLOAD_END_REPLY = struct.Struct("<I")  # crc32 read back from pattern memory
PATTERN_INFO_REPLY = struct.Struct("<BBHII")  # slot, format (0 empty), width, length, crc32
U16 = struct.Struct("<H")
U32 = struct.Struct("<I")
FAULT_EVENT = struct.Struct("<IIQ")  # new fault flags, all latched flags, device time us
SEQ_DONE_EVENT = struct.Struct("<HQQ")  # frames done, first trigger us, last trigger us
