"""The projector-board pairing record in the sensor board's EEPROM (docs/protocol.md, part 3).

A unit is one sensor board and one projector; at the factory (or after replacing either) the
board's EEPROM is given the serial number of its projector.  The driver finds the projector by
that serial and, after IDENTIFY, refuses a projector whose serial differs - so with two units
attached, unit A never drives unit B's laser.

Layout (little-endian), at ``eeprom_size - 64`` (the calibration blob must end before it)::

    offset size field
    0      8    magic b"SLPAIR\\0\\0"
    8      2    record version (1)
    10     2    reserved (0)
    12     16   board serial (UTF-8, NUL padded)
    28     16   projector serial (UTF-8, NUL padded)
    44     4    CRC-32 of bytes 0..43

An erased record (0xFF) means "not paired"; any other defect raises :class:`ProtocolError`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from scanner.errors import ProtocolError
from scanner.framing import crc32

__all__ = ["PAIR_MAGIC", "PAIR_RESERVED", "PairRecord", "pairing_offset"]

PAIR_MAGIC = b"SLPAIR\x00\x00"
#: bytes at the end of the EEPROM reserved for the pairing record
PAIR_RESERVED = 64
_S = struct.Struct("<8sHH16s16s")


def pairing_offset(eeprom_size: int) -> int:
    """EEPROM byte offset of the pairing record."""
    return int(eeprom_size) - PAIR_RESERVED


@dataclass(frozen=True)
class PairRecord:
    """Which projector (by serial number) belongs to which sensor board."""

    board_serial: str
    projector_serial: str

    SIZE = _S.size + 4  # 48

    def pack(self) -> bytes:
        for name, v in (("board", self.board_serial), ("projector", self.projector_serial)):
            if not v or len(v.encode()) > 16:
                raise ProtocolError(f"{name} serial {v!r} must be 1..16 bytes of UTF-8", code="pairing")
        head = _S.pack(PAIR_MAGIC, 1, 0, self.board_serial.encode(), self.projector_serial.encode())
        return head + crc32(head).to_bytes(4, "little")

    @classmethod
    def unpack(cls, data: bytes) -> PairRecord | None:
        """The record, or None for an erased (never paired) one."""
        data = bytes(data[: cls.SIZE])
        if len(data) < cls.SIZE:
            raise ProtocolError(f"pairing record of {len(data)} bytes, expected {cls.SIZE}", code="pairing")
        if data == b"\xff" * cls.SIZE:
            return None
        magic, ver, _res, board, proj = _S.unpack(data[: _S.size])
        if magic != PAIR_MAGIC:
            raise ProtocolError(f"EEPROM pairing record has bad magic {magic!r}", code="pairing")
        if crc32(data[: _S.size]) != int.from_bytes(data[_S.size :], "little"):
            raise ProtocolError("EEPROM pairing record CRC mismatch (corrupt)", code="pairing")
        if ver != 1:
            raise ProtocolError(f"EEPROM pairing record version {ver} is not supported", code="pairing")

        def txt(b: bytes) -> str:
            return b.rstrip(b"\x00").decode("utf-8", "replace")

        return cls(txt(board), txt(proj))
