"""Byte-level helpers shared by the device protocols: CRC32, COBS and a stream de-framer.

COBS (Consistent Overhead Byte Stuffing) removes every 0x00 from a frame so that a single
0x00 can delimit frames on a byte stream (the projector's serial link, docs/protocol.md).
Decoders never raise anything but :class:`~scanner.errors.ProtocolError`.
"""

from __future__ import annotations

import zlib

from scanner.errors import ProtocolError

__all__ = ["FrameSplitter", "cobs_decode", "cobs_encode", "crc32"]


def crc32(data: bytes | bytearray | memoryview, value: int = 0) -> int:
    """CRC-32 (IEEE 802.3, reflected, poly 0x04C11DB7, init/xorout 0xFFFFFFFF), as zlib."""
    return zlib.crc32(data, value) & 0xFFFFFFFF


def cobs_encode(data: bytes | bytearray) -> bytes:
    """COBS-encode ``data`` (the result holds no 0x00; the delimiter is not appended)."""
    out = bytearray()
    data = bytes(data)
    start = 0
    n = len(data)
    while True:
        z = data.find(b"\x00", start, min(n, start + 254))
        if z < 0:
            end = min(n, start + 254)
            block = data[start:end]
            out.append(len(block) + 1)
            out += block
            start = end
            if start >= n:  # a full 254-byte block at the very end needs no trailing code
                break
            continue
        block = data[start:z]
        out.append(len(block) + 1)
        out += block
        start = z + 1
        if start == n:
            out.append(1)
            break
    return bytes(out)


def cobs_decode(data: bytes | bytearray) -> bytes:
    """Decode one COBS frame (without its delimiter); malformed input raises ProtocolError."""
    out = bytearray()
    data = bytes(data)
    i = 0
    n = len(data)
    if n == 0:
        raise ProtocolError("empty COBS frame", code="framing")
    while i < n:
        code = data[i]
        if code == 0:
            raise ProtocolError(f"COBS frame holds a 0x00 at offset {i}", code="framing")
        end = i + code
        if end > n:
            raise ProtocolError(
                f"COBS block at offset {i} claims {code - 1} bytes, only {n - i - 1} left", code="framing"
            )
        block = data[i + 1 : end]
        if 0 in block:
            raise ProtocolError(f"COBS frame holds a 0x00 inside the block at offset {i}", code="framing")
        out += block
        i = end
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


class FrameSplitter:
    """Splits a byte stream at 0x00 delimiters into encoded frames.

    Bytes beyond ``max_encoded`` without a delimiter are discarded (the link resynchronises
    at the next delimiter) and counted in ``overflows``.
    """

    def __init__(self, max_encoded: int) -> None:
        self.max_encoded = int(max_encoded)
        self._buf = bytearray()
        self._discarding = False
        self.overflows = 0

    def feed(self, data: bytes | bytearray) -> list[bytes]:
        frames: list[bytes] = []
        view = bytes(data)
        start = 0
        while True:
            z = view.find(b"\x00", start)
            if z < 0:
                chunk = view[start:]
                if not self._discarding:
                    self._buf += chunk
                    if len(self._buf) > self.max_encoded:
                        self._buf.clear()
                        self._discarding = True
                        self.overflows += 1
                break
            chunk = view[start:z]
            if not self._discarding:
                self._buf += chunk
                if len(self._buf) > self.max_encoded:
                    self.overflows += 1
                elif self._buf:
                    frames.append(bytes(self._buf))
            self._buf.clear()
            self._discarding = False
            start = z + 1
        return frames

    def reset(self) -> None:
        self._buf.clear()
        self._discarding = False
