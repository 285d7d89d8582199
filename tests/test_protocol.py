"""Projector and sensor-board protocol: framing, messages, RAW10, frame assembly, firmware."""

from __future__ import annotations

import numpy as np
import pytest

from hil_sim.firmware import ProjectorFirmware
from scanner.backends.usb import FrameAssembler, RawFrame, pair_frames
from scanner.errors import ProtocolError
from scanner.framing import FrameSplitter, cobs_decode, cobs_encode, crc32
from scanner.projector import protocol as P  # noqa: N812
from scanner.usb import protocol as U  # noqa: N812


@pytest.mark.parametrize(
    "data",
    [b"", b"\x00", b"\x00\x00", b"abc", bytes(range(256)) * 3, b"\x01" * 254, b"\x01" * 255, b"\x00" * 300],
)
def test_cobs_round_trip(data: bytes) -> None:
    enc = cobs_encode(data)
    assert 0 not in enc
    assert cobs_decode(enc) == data


def test_cobs_known_vectors() -> None:
    # vectors from the COBS paper / common test suites
    assert cobs_encode(b"\x00") == b"\x01\x01"
    assert cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert cobs_encode(b"\x11\x00\x00\x00") == b"\x02\x11\x01\x01\x01"


def test_message_round_trip_and_crc() -> None:
    msg = P.Message(P.MsgType.REQUEST, 7, P.Cmd.STATUS, b"\x00\x01\x02")
    wire = P.encode_message(msg)
    assert wire.endswith(b"\x00") and wire.count(0) == 1
    assert P.decode_message(wire[:-1]) == msg
    body = bytearray(cobs_decode(wire[:-1]))
    body[6] ^= 0x01
    with pytest.raises(ProtocolError, match="CRC"):
        P.decode_message(cobs_encode(bytes(body)))


def test_message_limits() -> None:
    with pytest.raises(ProtocolError, match="MAX_PAYLOAD"):
        P.encode_message(P.Message(P.MsgType.REQUEST, 1, 1, b"x" * (P.MAX_PAYLOAD + 1)))
    with pytest.raises(ProtocolError, match="version"):
        P.decode_message(P.encode_message(P.Message(P.MsgType.REQUEST, 1, 1, b"", version=9))[:-1])


def test_splitter_resynchronises_after_garbage() -> None:
    s = FrameSplitter(P.MAX_ENCODED)
    good = P.encode_message(P.Message(P.MsgType.EVENT, 0, P.Event.FAULT, b"x"))
    frames = s.feed(b"\x05" * 5000 + b"\x00" + good[:3])
    assert frames == [] and s.overflows == 1
    frames = s.feed(good[3:])
    assert [P.decode_message(f).cmd for f in frames] == [P.Event.FAULT]


def _firmware() -> ProjectorFirmware:
    return ProjectorFirmware(serial="T1")


def _req(fw: ProjectorFirmware, seq: int, cmd: int, payload: bytes = b"", version: int = 1) -> P.Message:
    out = fw.receive(P.encode_message(P.Message(P.MsgType.REQUEST, seq, cmd, payload, version)))
    frames = FrameSplitter(P.MAX_ENCODED).feed(out)
    assert len(frames) == 1
    return P.decode_message(frames[0])


def test_firmware_version_negotiation() -> None:
    fw = _firmware()
    r = _req(fw, 1, P.Cmd.HELLO, P.HELLO.pack(1, 3))
    assert r.type == P.MsgType.RESPONSE and P.HELLO_REPLY.unpack(r.payload)[0] == 1
    r = _req(fw, 2, P.Cmd.HELLO, P.HELLO.pack(2, 3))
    assert r.type == P.MsgType.NAK and P.parse_nak(r.payload)[0] == P.ErrorCode.VERSION
    r = _req(fw, 3, P.Cmd.STATUS, version=2)  # frames of an unknown version are refused, seq kept
    assert r.type == P.MsgType.NAK and r.seq == 3 and P.parse_nak(r.payload)[0] == P.ErrorCode.VERSION


def test_firmware_replays_a_resent_request_without_executing_twice() -> None:
    fw = _firmware()
    payload = P.UPLOAD_BEGIN.pack(0, P.PatternFormat.PROFILE_8BIT, 1280, 1280, 0)
    a = _req(fw, 5, P.Cmd.UPLOAD_BEGIN, payload)
    b = _req(fw, 5, P.Cmd.UPLOAD_BEGIN, payload)
    assert a == b and fw.stats["replays"] == 1


def test_firmware_link_nak_on_corrupt_frame() -> None:
    fw = _firmware()
    out = fw.receive(b"\x03\x11\x22\x00")
    msg = P.decode_message(FrameSplitter(P.MAX_ENCODED).feed(out)[0])
    assert msg.type == P.MsgType.NAK and msg.seq == 0
    assert P.parse_nak(msg.payload)[0] == P.ErrorCode.FRAMING


def test_firmware_refuses_unsafe_raw_requests() -> None:
    fw = _firmware()
    r = _req(fw, 1, P.Cmd.SET_LASER_CURRENT, P.U16.pack(5000))
    assert r.type == P.MsgType.NAK and P.parse_nak(r.payload)[0] == P.ErrorCode.SAFETY
    assert fw.current_ma != 5000
    prof = np.full(1280, 255, np.uint8).tobytes()
    _req(
        fw,
        2,
        P.Cmd.UPLOAD_BEGIN,
        P.UPLOAD_BEGIN.pack(0, P.PatternFormat.PROFILE_8BIT, 1280, 1280, crc32(prof)),
    )
    for i, off in enumerate(range(0, 1280, 256)):
        _req(fw, 3 + i, P.Cmd.UPLOAD_CHUNK, P.UPLOAD_CHUNK_HEAD.pack(0, off) + prof[off : off + 256])
    assert _req(fw, 10, P.Cmd.UPLOAD_END, P.SLOT.pack(0)).type == P.MsgType.RESPONSE
    # duty cycle: 8 ms on in a 10 ms period
    r = _req(fw, 11, P.Cmd.CONFIGURE_SEQUENCE, P.pack_sequence(10_000, [P.SeqFrame(0, 8000, 0)]))
    assert r.type == P.MsgType.NAK and P.parse_nak(r.payload)[0] == P.ErrorCode.SAFETY
    # on-time: 40 x 4 ms = 160 ms > 150 ms
    r = _req(
        fw, 12, P.Cmd.CONFIGURE_SEQUENCE, P.pack_sequence(10_000, [P.SeqFrame(0, 4000, i) for i in range(40)])
    )
    assert r.type == P.MsgType.NAK and P.parse_nak(r.payload)[0] == P.ErrorCode.SAFETY
    assert len(fw.safety_refusals) == 3 and not fw.frames


def test_raw10_round_trip_and_layout() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 1024, (6, 16), dtype=np.uint16)
    packed = U.pack_raw10(img)
    assert packed.size == 6 * 16 * 5 // 4
    assert np.array_equal(U.unpack_raw10(packed.tobytes(), 16, 6), img)
    # reference, pixel by pixel: 4 high bytes then the 2-bit remainders, pixel 0 lowest
    p = [0x3FF, 0x001, 0x2AA, 0x155]
    b = U.pack_raw10(np.array([p], np.uint16))
    assert list(b) == [0xFF, 0x00, 0xAA, 0x55, (3 | (1 << 2) | (2 << 4) | (1 << 6))]
    with pytest.raises(Exception, match="below 1024"):
        U.pack_raw10(np.array([[1024, 0, 0, 0]], np.uint16))


def _transfers(cam: int, counter: int, img: np.ndarray, tag: int, chunk: int) -> list[bytes]:
    payload = U.pack_raw10(img).tobytes()
    h, w = img.shape
    out = []
    for off in range(0, len(payload), chunk):
        c = payload[off : off + chunk]
        out.append(
            U.FrameHeader(
                cam, counter, tag, 1000 * counter, w, h, 10, len(payload), crc32(payload), off, len(c)
            ).pack()
            + c
        )
    return out


def test_frame_assembler_reassembles_and_detects_faults() -> None:
    img = np.arange(64 * 8, dtype=np.uint16).reshape(8, 64) % 1024
    asm = FrameAssembler()
    got = [f for t in _transfers(0, 0, img, 3, 100) for f in [asm.feed(t)] if f]
    assert len(got) == 1 and np.array_equal(got[0].image, img) and got[0].pattern_index == 3
    # duplicate frame, lost chunk, corrupt payload, counter gap
    for t in _transfers(0, 0, img, 3, 100):
        assert asm.feed(t) is None
    t1 = _transfers(0, 1, img, 4, 100)
    for t in t1[:-2] + t1[-1:]:
        asm.feed(t)
    t2 = _transfers(0, 2, img, 5, 100)
    bad = bytearray(t2[0])
    bad[U.HEADER_SIZE + 5] ^= 1
    for t in [bytes(bad), *t2[1:]]:
        asm.feed(t)
    got = [f for t in _transfers(0, 5, img, 6, 100) for f in [asm.feed(t)] if f]
    assert len(got) == 1
    c = asm.counters
    assert c["usb_duplicates"] >= 1 and c["usb_incomplete_frames"] == 1 and c["usb_crc_errors"] == 1
    assert c["usb_counter_gaps"] == 4
    assert asm.feed(b"garbage") is None and c["usb_bad_transfers"] == 1


def test_pairing_by_counter_and_pattern_index() -> None:
    z = np.zeros((2, 4), np.uint16)
    frames = [
        RawFrame(0, 0, 0, 0, z),
        RawFrame(1, 0, 0, 1, z),
        RawFrame(0, 1, 1, 2, z),
        RawFrame(1, 2, 2, 3, z),
        RawFrame(0, 3, 3, 4, z),
        RawFrame(1, 3, 4, 5, z),
    ]
    pairs, mism = pair_frames(frames, {0, 1, 2, 3, 4})
    assert sorted(pairs) == [0] and mism == [(3, 4)]


def test_docs_protocol_md_figures() -> None:
    """The byte-level figures quoted in docs/protocol.md."""
    wire = P.encode_message(P.Message(P.MsgType.REQUEST, 1, P.Cmd.STATUS))
    assert wire == bytes.fromhex("05 01 01 01 40 01 05 13 b1 d8 8f 00")
    assert crc32(b"123456789") == 0xCBF43926
    assert P.Identity.STRUCT.size + P.Limits.STRUCT.size == 62 and P.Status.STRUCT.size == 26
    assert U.BoardIdentity.STRUCT.size == 54 and U.BoardStatus.STRUCT.size == 22 and U.HEADER_SIZE == 48
    assert P.MAX_ENCODED == 526


def _pack_raw10_reference(img: np.ndarray) -> np.ndarray:
    """Slow pure-numpy reference of the RAW10 layout."""
    q = img.reshape(-1, 4).astype(np.uint16)
    out = np.empty((q.shape[0], 5), np.uint8)
    out[:, :4] = q >> 2
    lo = q & 3
    out[:, 4] = lo[:, 0] | (lo[:, 1] << 2) | (lo[:, 2] << 4) | (lo[:, 3] << 6)
    return out.reshape(-1)


def test_raw10_kernels_match_reference() -> None:
    img = np.random.default_rng(1).integers(0, 1024, (40, 64), dtype=np.uint16)
    ref = _pack_raw10_reference(img)
    assert np.array_equal(U.pack_raw10(img), ref)
    assert np.array_equal(U.unpack_raw10(ref, 64, 40), img)


def test_sequence_in_parts_is_checked_whole_and_must_be_contiguous() -> None:
    fw = _firmware()
    prof = np.full(1280, 255, np.uint8).tobytes()
    _req(
        fw,
        1,
        P.Cmd.UPLOAD_BEGIN,
        P.UPLOAD_BEGIN.pack(0, P.PatternFormat.PROFILE_8BIT, 1280, 1280, crc32(prof)),
    )
    for i, off in enumerate(range(0, 1280, 256)):
        _req(fw, 2 + i, P.Cmd.UPLOAD_CHUNK, P.UPLOAD_CHUNK_HEAD.pack(0, off) + prof[off : off + 256])
    _req(fw, 9, P.Cmd.UPLOAD_END, P.SLOT.pack(0))
    frames = [P.SeqFrame(0, 4000, i) for i in range(10)]
    for k, first in enumerate(range(0, 10, 4)):
        r = _req(
            fw,
            10 + k,
            P.Cmd.CONFIGURE_SEQUENCE,
            P.pack_sequence(10_000, frames[first : first + 4], first=first, total=10),
        )
        assert r.type == P.MsgType.RESPONSE
        assert (fw.frames == frames) == (first == 8)
    r = _req(fw, 20, P.Cmd.CONFIGURE_SEQUENCE, P.pack_sequence(10_000, frames[4:8], first=4, total=10))
    assert r.type == P.MsgType.NAK and P.parse_nak(r.payload)[0] == P.ErrorCode.BAD_PARAMETER
    # 40 frames in parts: refused as a whole when the last part arrives (on-time limit)
    many = [P.SeqFrame(0, 4000, i) for i in range(40)]
    codes = [
        _req(
            fw, 30 + k, P.Cmd.CONFIGURE_SEQUENCE, P.pack_sequence(10_000, many[f : f + 8], first=f, total=40)
        ).type
        for k, f in enumerate(range(0, 40, 8))
    ]
    assert codes[:-1] == [P.MsgType.RESPONSE] * 4 and codes[-1] == P.MsgType.NAK and fw.frames == frames
