"""Bulk IN as a byte stream: transfers reassembled whatever the USB reads cut them into.

docs/protocol.md ("Bulk transfers on the wire") is the normative text.  A synchronous libusb
read ends on a short packet, a zero-length packet or a full buffer, and pyusb returns a partial
count when the timeout expires mid-transfer; so one read is *not* one device transfer.  The
host therefore reads into a buffer that is a whole number of ``wMaxPacketSize`` packets (no
EOVERFLOW) and :class:`BulkStream` cuts the concatenated bytes into transfers by their headers:
48 header bytes, then exactly ``chunk_size`` payload bytes.  A header that fails its checks
makes the stream resynchronise on the next ``SLFR`` magic whose header CRC holds.
"""

from __future__ import annotations

import collections
import struct

from scanner.framing import crc32
from scanner.usb.protocol import FRAME_MAGIC, HEADER_SIZE, MAX_CHUNK

__all__ = ["MAX_TRANSFER", "BulkStream", "read_buffer_size"]

#: the longest device transfer (header + largest chunk), bytes
MAX_TRANSFER = HEADER_SIZE + MAX_CHUNK
_CSIZE = struct.Struct("<I")
_CSIZE_AT = 40  # chunk size field offset in the header
_HCRC_AT = 44


def read_buffer_size(max_packet: int, transfers: int = 1) -> int:
    """A read buffer for ``transfers`` longest transfers, rounded up to whole packets (bytes)."""
    mp = max(1, int(max_packet))
    need = MAX_TRANSFER * max(1, transfers)
    return -(-need // mp) * mp


class BulkStream:
    """Reassemble device transfers from arbitrary cuts of the bulk IN byte stream."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.counters: collections.Counter[str] = collections.Counter()

    def _header_ok(self, at: int) -> int:
        """Transfer length of a plausible header at ``at`` (0 if none there)."""
        b = self._buf
        if b[at : at + 4] != FRAME_MAGIC:
            return 0
        if crc32(bytes(b[at:at + _HCRC_AT])) != _CSIZE.unpack_from(b, at + _HCRC_AT)[0]:
            return 0
        (csize,) = _CSIZE.unpack_from(b, at + _CSIZE_AT)
        return HEADER_SIZE + csize if csize <= MAX_CHUNK else 0

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        """Add the bytes of one read; return every transfer now complete (header + chunk)."""
        if not len(data):
            return []  # a ZLP
        b = self._buf
        if not b and len(data) >= HEADER_SIZE:
            # fast path: the read is exactly one transfer (the usual case with ZLPs)
            mv = memoryview(data)
            if mv[:4] == FRAME_MAGIC:
                (csize,) = _CSIZE.unpack_from(mv, _CSIZE_AT)
                if len(mv) == HEADER_SIZE + csize and csize <= MAX_CHUNK:
                    return [bytes(mv)]
        b += data
        out: list[bytes] = []
        while len(b) >= HEADER_SIZE:
            n = self._header_ok(0)
            if not n:
                nxt = b.find(FRAME_MAGIC, 1)
                dropped = len(b) if nxt < 0 else nxt
                if nxt < 0:
                    # keep a tail that may hold the start of the next magic
                    dropped = max(0, len(b) - 3)
                self.counters["usb_resync_bytes"] += dropped
                del b[:dropped]
                if nxt < 0:
                    break
                continue
            if len(b) < n:
                break
            out.append(bytes(b[:n]))
            del b[:n]
        return out

    @property
    def buffered(self) -> int:
        """Bytes of an incomplete transfer held back."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget buffered bytes (after a stall, a stream restart)."""
        if self._buf:
            self.counters["usb_discarded_bytes"] += len(self._buf)
        self._buf.clear()


#: libusb speed code -> (name, bulk payload the link sustains in practice, bytes/s).  USB 2 high
#: speed signals 480 Mbit/s but carries ~40 MB/s of bulk data; USB 3 Gen 1 ~400 MB/s.
USB_SPEEDS: dict[int, tuple[str, float]] = {
    1: ("USB 1.x low speed (1.5 Mbit/s)", 0.15e6),
    2: ("USB 1.x full speed (12 Mbit/s)", 1.0e6),
    3: ("USB 2.0 high speed (480 Mbit/s)", 40e6),
    4: ("USB 3 SuperSpeed (5 Gbit/s)", 400e6),
    5: ("USB 3 SuperSpeed+ (10 Gbit/s)", 900e6),
}


def stream_bytes_per_s(width: int, height: int, fps: float, cameras: int = 2) -> float:
    """Bulk data rate of ``cameras`` RAW10 streams of width x height at ``fps`` (bytes/s,
    headers included)."""
    frame = width * height * 5 // 4
    transfers = -(-frame // MAX_CHUNK)
    return cameras * fps * (frame + transfers * HEADER_SIZE)


def link_max_fps(speed: int | None, width: int, height: int, cameras: int = 2) -> float | None:
    """Highest trigger rate (fps) the link carries for two RAW10 cameras; None if unknown."""
    if speed not in USB_SPEEDS:
        return None
    return USB_SPEEDS[speed][1] / stream_bytes_per_s(width, height, 1.0, cameras)


__all__ += ["USB_SPEEDS", "link_max_fps", "stream_bytes_per_s"]
