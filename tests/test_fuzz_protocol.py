"""Fuzzed parsers: any byte string gives a parsed frame or a ProtocolError (CalibrationError for
EEPROM blobs) - never another exception, never a hang."""

from __future__ import annotations

import contextlib
import struct

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil_sim.firmware import ProjectorFirmware
from scanner.backends.usb import FrameAssembler
from scanner.eeprom import pack_calibration, unpack_calibration
from scanner.errors import CalibrationError, ProtocolError
from scanner.framing import FrameSplitter, cobs_decode, cobs_encode, crc32
from scanner.projector import protocol as P  # noqa: N812
from scanner.usb import protocol as U  # noqa: N812

FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(st.binary(max_size=2000))
def test_decode_message_any_bytes(data: bytes) -> None:
    try:
        msg = P.decode_message(data)
    except ProtocolError:
        return
    assert isinstance(msg, P.Message) and len(msg.payload) <= P.MAX_PAYLOAD


@FUZZ
@given(st.binary(max_size=600))
def test_cobs_decode_any_bytes(data: bytes) -> None:
    try:
        out = cobs_decode(data)
    except ProtocolError:
        return
    assert cobs_decode(cobs_encode(out)) == out


def _valid_body(draw_payload: bytes, mtype: int, cmd: int) -> bytes:
    body = P.HEADER.pack(1, mtype, 1, cmd, len(draw_payload)) + draw_payload
    return body + struct.pack("<I", crc32(body))


@FUZZ
@given(st.binary(max_size=120), st.integers(1, 4), st.integers(0, 255))
def test_well_framed_messages_with_any_payload(payload: bytes, mtype: int, cmd: int) -> None:
    """CRC-valid frames with arbitrary payloads reach the typed payload parsers."""
    msg = P.decode_message(cobs_encode(_valid_body(payload, mtype, cmd)))
    for parse in (P.Status.unpack, P.Identity.unpack, P.unpack_sequence, P.parse_nak):
        with contextlib.suppress(ProtocolError):
            parse(msg.payload)


@FUZZ
@given(st.lists(st.binary(max_size=200), max_size=20))
def test_splitter_never_grows_past_its_limit(chunks: list[bytes]) -> None:
    s = FrameSplitter(64)
    for c in chunks:
        for f in s.feed(c):
            assert 0 < len(f) <= 64 and 0 not in f


@settings(max_examples=150, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=10))
def test_firmware_survives_any_input(chunks: list[bytes]) -> None:
    fw = ProjectorFirmware(serial="FUZZ")
    for c in chunks:
        out = fw.receive(c)
        for f in FrameSplitter(P.MAX_ENCODED).feed(out):
            P.decode_message(f)  # everything the firmware says is well-formed
        fw.tick()
    assert not fw.laser_enabled


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 255), st.integers(0, 0x50), st.binary(max_size=80)), max_size=12))
def test_firmware_survives_well_framed_garbage_requests(reqs: list[tuple[int, int, bytes]]) -> None:
    fw = ProjectorFirmware(serial="FUZZ")
    for seq, cmd, payload in reqs:
        out = fw.receive(P.encode_message(P.Message(P.MsgType.REQUEST, seq, cmd, payload)))
        msgs = [P.decode_message(f) for f in FrameSplitter(P.MAX_ENCODED).feed(out)]
        assert any(m.seq == seq and m.type in (P.MsgType.RESPONSE, P.MsgType.NAK) for m in msgs)
    assert fw.current_ma <= fw.limits.max_current_ma


@FUZZ
@given(st.binary(max_size=400))
def test_frame_header_any_bytes(data: bytes) -> None:
    with contextlib.suppress(ProtocolError):
        U.parse_frame_header(data)


@FUZZ
@given(st.binary(min_size=U.HEADER_SIZE - 8, max_size=U.HEADER_SIZE + 64))
def test_frame_header_with_valid_crc(data: bytes) -> None:
    head = data[:44].ljust(44, b"\x00")
    raw = head + struct.pack("<I", crc32(head)) + data[44:]
    try:
        h = U.parse_frame_header(raw)
    except ProtocolError:
        return
    assert h.chunk_offset + h.chunk_size <= h.payload_size


@FUZZ
@given(st.lists(st.binary(max_size=200), max_size=30))
def test_assembler_any_transfers(transfers: list[bytes]) -> None:
    asm = FrameAssembler()
    for t in transfers:
        assert asm.feed(t) is None  # random bytes never make a verified frame


@FUZZ
@given(st.binary(max_size=3000))
def test_eeprom_any_bytes(data: bytes) -> None:
    with contextlib.suppress(CalibrationError):
        unpack_calibration(data)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 1041), st.integers(1, 255))
def test_eeprom_any_single_byte_corruption(pos: int, flip: int) -> None:
    from hil_sim.rig import default_rig

    blob = bytearray(pack_calibration(default_rig()))
    pos %= len(blob)
    blob[pos] ^= flip
    try:
        unpack_calibration(bytes(blob))
    except CalibrationError:
        return
    raise AssertionError(f"corruption at byte {pos} went unnoticed")
