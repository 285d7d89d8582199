"""The calibration blob stored in the sensor board's EEPROM (docs/protocol.md, "EEPROM").

Layout (little-endian)::

    offset size field
    0      8    magic b"SLCALIB\\0"
    8      2    blob format version (1)
    10     2    header size (32)
    12     4    payload length N (bytes)
    16     4    CRC-32 of the payload
    20     8    reserved (zero)
    28     4    CRC-32 of bytes 0..27
    32     N    payload: UTF-8 JSON of the calibration (keys of the YAML format; floats are
                written with repr, so the round trip is exact)

An erased EEPROM reads 0xFF; any defect (erased, bad magic, version, sizes, either CRC, JSON,
a calibration that fails validation) raises :class:`CalibrationError` naming it.
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np

from scanner.calib import CALIBRATION_FORMAT, CALIBRATION_VERSION, StereoCalibration
from scanner.errors import CalibrationError
from scanner.framing import crc32

__all__ = [
    "BLOB_MAGIC",
    "BLOB_VERSION",
    "HEADER_SIZE",
    "blob_length",
    "pack_calibration",
    "unpack_calibration",
]

BLOB_MAGIC = b"SLCALIB\x00"
BLOB_VERSION = 1
_HEAD = struct.Struct("<8sHHII8s")
_HCRC = struct.Struct("<I")
HEADER_SIZE = _HEAD.size + _HCRC.size  # 32
MAX_PAYLOAD = 1 << 20


def _calib_dict(c: StereoCalibration) -> dict[str, Any]:
    d: dict[str, Any] = {
        "format": CALIBRATION_FORMAT,
        "version": CALIBRATION_VERSION,
        "image_width": int(c.image_width),
        "image_height": int(c.image_height),
        "K1": c.K1.tolist(),
        "D1": c.D1.tolist(),
        "K2": c.K2.tolist(),
        "D2": c.D2.tolist(),
        "R": c.R.tolist(),
        "T": c.T.tolist(),
        "metadata": dict(c.metadata),
    }
    if c.projector is not None:
        p = c.projector
        d["projector"] = {
            "width": int(p.width),
            "height": int(p.height),
            "K": p.K.tolist(),
            "D": p.D.tolist(),
            "R": p.R.tolist(),
            "T": p.T.tolist(),
        }
    return d


def pack_calibration(calib: StereoCalibration) -> bytes:
    """The EEPROM blob of ``calib`` (header + JSON payload)."""
    payload = json.dumps(_calib_dict(calib), separators=(",", ":"), sort_keys=True).encode()
    head = _HEAD.pack(BLOB_MAGIC, BLOB_VERSION, HEADER_SIZE, len(payload), crc32(payload), b"\x00" * 8)
    return head + _HCRC.pack(crc32(head)) + payload


def blob_length(header: bytes) -> int:
    """Total blob length announced by a 32-byte header (validated)."""
    if len(header) < HEADER_SIZE:
        raise CalibrationError(f"EEPROM header is {len(header)} bytes, expected {HEADER_SIZE}")
    head = bytes(header[: _HEAD.size])
    if head[:8] == b"\xff" * 8:
        raise CalibrationError("EEPROM is erased: no calibration stored on the device")
    magic, ver, hsize, n, _pcrc, _res = _HEAD.unpack(head)
    if magic != BLOB_MAGIC:
        raise CalibrationError(f"EEPROM holds no calibration (magic {magic!r})")
    (hcrc,) = _HCRC.unpack_from(header, _HEAD.size)
    if crc32(head) != hcrc:
        raise CalibrationError("EEPROM calibration header CRC mismatch (corrupt)")
    if ver != BLOB_VERSION:
        raise CalibrationError(
            f"EEPROM calibration blob version {ver} is not supported (have {BLOB_VERSION})"
        )
    if hsize != HEADER_SIZE:
        raise CalibrationError(f"EEPROM calibration header size {hsize} != {HEADER_SIZE}")
    if not (0 < n <= MAX_PAYLOAD):
        raise CalibrationError(f"EEPROM calibration payload length {n} is implausible")
    return HEADER_SIZE + n


def unpack_calibration(blob: bytes | bytearray | memoryview) -> StereoCalibration:
    """Validate and decode an EEPROM blob (trailing bytes, e.g. erased 0xFF, are ignored)."""
    blob = bytes(blob)
    total = blob_length(blob)
    if len(blob) < total:
        raise CalibrationError(f"EEPROM calibration is truncated: {len(blob)} of {total} bytes")
    _m, _v, _h, _n, pcrc, _r = _HEAD.unpack_from(blob, 0)
    payload = blob[HEADER_SIZE:total]
    if crc32(payload) != pcrc:
        raise CalibrationError("EEPROM calibration payload CRC mismatch (corrupt)")
    try:
        d = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"EEPROM calibration payload is not valid JSON ({exc})") from exc
    if not isinstance(d, dict):
        raise CalibrationError("EEPROM calibration payload is not a JSON object")
    try:
        for k in ("K1", "D1", "K2", "D2", "R", "T"):
            if k in d:
                d[k] = np.asarray(d[k], np.float64)
        return StereoCalibration.from_dict(d, source="EEPROM calibration")
    except CalibrationError:
        raise
    except (TypeError, ValueError, KeyError) as exc:
        raise CalibrationError(f"EEPROM calibration is malformed ({exc})") from exc
