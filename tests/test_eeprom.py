"""Calibration EEPROM blob: exact round trip; every defect is a CalibrationError."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from hil_sim.rig import default_rig
from scanner.eeprom import HEADER_SIZE, pack_calibration, unpack_calibration
from scanner.errors import CalibrationError
from scanner.framing import crc32


def test_round_trip_is_exact() -> None:
    c = default_rig()
    back = unpack_calibration(pack_calibration(c) + b"\xff" * 64)
    for k in ("K1", "D1", "K2", "D2", "R", "T"):
        assert np.array_equal(getattr(back, k), getattr(c, k)), k
    assert back.projector is not None and np.array_equal(back.projector.K, c.projector.K)
    assert back.metadata == c.metadata and back.calibration_id == c.calibration_id


def _reheader(blob: bytes, payload: bytes, version: int = 1) -> bytes:
    head = struct.pack(
        "<8sHHII8s", b"SLCALIB\x00", version, HEADER_SIZE, len(payload), crc32(payload), b"\0" * 8
    )
    return head + struct.pack("<I", crc32(head)) + payload


@pytest.mark.parametrize(
    "defect,match",
    [
        ("erased", "erased"),
        ("magic", "magic"),
        ("header_crc", "header CRC"),
        ("payload_crc", "payload CRC"),
        ("truncated", "truncated"),
        ("version", "version"),
        ("json", "JSON"),
        ("nonfinite", "non-finite"),
        ("missing_key", "K2"),
    ],
)
def test_defects(defect: str, match: str) -> None:
    blob = pack_calibration(default_rig())
    payload = blob[HEADER_SIZE:]
    d = json.loads(payload)
    if defect == "erased":
        bad = b"\xff" * 2048
    elif defect == "magic":
        bad = b"XLCALIB\x00" + blob[8:]
    elif defect == "header_crc":
        bad = blob[:12] + bytes([blob[12] ^ 1]) + blob[13:]
    elif defect == "payload_crc":
        bad = blob[:-3] + bytes([blob[-3] ^ 4]) + blob[-2:]
    elif defect == "truncated":
        bad = blob[:-10]
    elif defect == "version":
        bad = _reheader(blob, payload, version=2)
    elif defect == "json":
        bad = _reheader(blob, b"{not json")
    elif defect == "nonfinite":
        d["K1"][0][0] = float("nan")
        bad = _reheader(blob, json.dumps(d).encode())
    else:
        del d["K2"]
        bad = _reheader(blob, json.dumps(d).encode())
    with pytest.raises(CalibrationError, match=match):
        unpack_calibration(bad)
