"""Day-one hardware behaviour of the USB path, on the packetizing fake (hil_sim.usblink).

Findings of issue 17 reproduced here: bulk framing (no ZLP, max packet size, partial reads on
timeout), link speed, opening (configuration, EACCES, EBUSY) and projector-board pairing."""

from __future__ import annotations

import errno
import logging
import os
import random

import pytest

from hil_sim.usblink import UsbLink, usb2_link
from scanner.errors import DeviceNotFoundError, ParameterError, ScannerError
from scanner.projector import protocol as P  # noqa: N812
from scanner.usb import protocol as U  # noqa: N812
from scanner.usb.bulk import BulkStream, link_max_fps, read_buffer_size
from scanner.usb.pairing import PairRecord, pairing_offset
from tests.sim_sources import make_usb_unit, open_usb_on_sim

pytestmark = pytest.mark.timeout(120)

#: payload bytes per transfer so that header + chunk is exactly 8 KiB: whole 512/1024-byte packets
WHOLE_PACKETS_CHUNK = 8192 - U.HEADER_SIZE


@pytest.fixture
def units():
    made = []
    yield made
    for u in made:
        u.close()


def _open(units, query="", **kw):
    s, unit = open_usb_on_sim(query, **kw)
    units.append(unit)
    return s, unit


def _assert_clean_scan(s) -> None:
    r = s.scan(reconstruct=False)
    cap = r.capture
    white, black = cap.sequence.indices("white")[0], cap.sequence.indices("black")[0]
    assert cap.left[white].mean() > cap.left[black].mean() + 10
    assert r.counters["attempts"] == 1, r.counters
    assert not r.counters.get("usb_bad_transfers") and not r.counters.get("usb_frames_lost"), r.counters
    # every pattern's frame is the one its header names: nothing shifted
    assert cap.metadata["pattern_indices"]["left"] == list(range(len(cap.sequence)))


# -- finding 4: bulk framing --------------------------------------------------------------------
@pytest.mark.parametrize("max_packet", [512, 1024])
def test_no_zlp_whole_packet_transfers_reassemble(units, max_packet) -> None:
    """Firmware that omits the ZLP after a whole-packet transfer: a read runs on into the next
    transfer (the old 262,192-byte buffer then overflowed: EOVERFLOW, a generic USB error)."""
    link = UsbLink(speed=4, max_packet=max_packet, zlp=False)
    s, _ = _open(units, link=link, chunk_size=WHOLE_PACKETS_CHUNK)
    with s:
        _assert_clean_scan(s)
        # the reader thread's ring buffers, which the scan's reads went into
        assert s.board.read_size % max_packet == 0
        assert s.board.last_reader is not None and s.board.last_reader.buffer_size == s.board.read_size
        assert s.board.max_packet == max_packet


def test_partial_reads_on_timeout_lose_nothing(units) -> None:
    """pyusb returns a partial count when a read times out mid-transfer; both halves used to be
    dropped as bad transfers."""
    s, _ = _open(units, link=UsbLink(timeout_split=0.5, seed=3))
    with s:
        _assert_clean_scan(s)
        _assert_clean_scan(s)


def test_read_buffer_is_whole_packets() -> None:
    for mp in (64, 512, 1024):
        n = read_buffer_size(mp)
        assert n % mp == 0 and n >= U.HEADER_SIZE + U.MAX_CHUNK


def _transfers(k: int, seed: int) -> list[bytes]:
    rng = random.Random(seed)
    out = []
    for i in range(k):
        size = rng.choice([8, 40, 1000, 4096])
        payload = os.urandom(size)
        hdr = U.FrameHeader(i % 2, i // 2, 3, 1000 * i, 4, 2, 10, 10, 0, 0, size)
        # width/height are irrelevant to the stream cutter; only the header layout counts
        out.append(hdr.pack() + payload)
    return out


@pytest.mark.parametrize("seed", range(5))
def test_stream_reassembles_any_cut(seed) -> None:
    ts = _transfers(30, seed)
    blob = b"".join(ts)
    rng = random.Random(seed)
    st, got, pos = BulkStream(), [], 0
    while pos < len(blob):
        n = rng.choice([0, 1, 47, 48, 49, 512, 1024, 5000])
        got += st.feed(blob[pos : pos + n])
        pos += n
    assert got == ts and st.buffered == 0


def test_stream_resyncs_after_garbage() -> None:
    ts = _transfers(6, 9)
    st = BulkStream()
    got = st.feed(ts[0] + b"\x00garbage SLFR not a header" + ts[1][:100]) + st.feed(ts[1][100:] + ts[2])
    assert got == ts[:3]
    assert st.counters["usb_resync_bytes"] > 0


# -- finding 5: link speed ---------------------------------------------------------------------
def test_usb2_link_reduces_the_rate_with_a_warning(units, caplog) -> None:
    unit = make_usb_unit(link=usb2_link(), image_size=(1280, 800))
    units.append(unit)
    with caplog.at_level(logging.WARNING, "scanner"):
        s, _ = _open(units, unit=unit)
    with s:
        cap = link_max_fps(3, 1280, 800)
        assert cap is not None and s._conn.fps == int(cap) < 120
        assert any("USB 2.0" in r.getMessage() and "USB 3 port" in r.getMessage() for r in caplog.records)


def test_usb2_link_refuses_an_explicit_rate_it_cannot_carry(units) -> None:
    unit = make_usb_unit(link=usb2_link(), image_size=(1280, 800))
    units.append(unit)
    with pytest.raises(ScannerError) as ei:
        _open(units, "fps=120", unit=unit)
    assert ei.value.code == "link_speed"
    assert "USB 2.0" in ei.value.message and "USB 3 port" in ei.value.message and "fps=15" in ei.value.message


def test_usb3_link_keeps_the_full_rate(units) -> None:
    unit = make_usb_unit(link=UsbLink(speed=4), image_size=(1280, 800))
    units.append(unit)
    s, _ = _open(units, unit=unit)
    with s:
        assert s._conn.fps == 120


# -- finding 6: opening --------------------------------------------------------------------------
def test_set_configuration_only_when_unconfigured(units) -> None:
    link = UsbLink()
    s, unit = _open(units, link=link)
    s.close()
    assert link.set_configuration_calls == 1  # fresh after plug-in: unconfigured
    s, _ = _open(units, unit=unit)  # configured now (as after a previous process)
    with s:
        _assert_clean_scan(s)
    assert link.set_configuration_calls == 1


def test_eacces_names_the_udev_rules(units) -> None:
    with pytest.raises(ScannerError) as ei:
        _open(units, link=UsbLink(open_errno=errno.EACCES))
    assert ei.value.code == "permission"
    assert "udev rules" in ei.value.message and "udevadm" in ei.value.message


def test_ebusy_names_the_other_process(units) -> None:
    with pytest.raises(ScannerError) as ei:
        _open(units, link=UsbLink(open_errno=errno.EBUSY, configured=1))
    assert ei.value.code == "busy" and "another process" in ei.value.message


# -- finding 3: pairing ------------------------------------------------------------------------
class _Port:
    def __init__(self, device: str, serial: str, pid: int = U.PID_PROJECTOR) -> None:
        self.device, self.serial_number, self.vid, self.pid = device, serial, U.VID, pid


def test_find_projector_port_by_the_partner_serial() -> None:
    from scanner.backends.usb import find_projector_port

    ports = [_Port("/dev/ttyACM0", "UNITAP"), _Port("/dev/ttyACM1", "UNITBP"), _Port("/dev/ttyS0", "x", 1)]
    assert find_projector_port("UNITBP", ports) == "/dev/ttyACM1"
    assert find_projector_port("UNITAP", ports) == "/dev/ttyACM0"
    with pytest.raises(DeviceNotFoundError, match="paired with projector UNITCP"):
        find_projector_port("UNITCP", ports)
    with pytest.raises(ParameterError, match="2 projectors attached"):
        find_projector_port(None, ports)  # no pairing: never guess between two units
    assert find_projector_port(None, ports[1:]) == "/dev/ttyACM1"


def test_the_paired_projector_is_found_without_a_port(units, monkeypatch) -> None:
    a, b = make_usb_unit("UNITA"), make_usb_unit("UNITB")
    units += [a, b]
    ports = [_Port(b.pty.path, b.projector_serial), _Port(a.pty.path, a.projector_serial)]
    monkeypatch.setattr("serial.tools.list_ports.comports", lambda: ports)
    s, _ = _open(units, unit=a, projector=None)
    with s:
        assert s._conn.port == a.pty.path and s.projector.identity.serial == "UNITAP"


def test_a_wrong_projector_is_refused(units) -> None:
    a, b = make_usb_unit("UNITA"), make_usb_unit("UNITB")
    units += [a, b]
    with pytest.raises(ScannerError) as ei:
        _open(units, unit=a, projector=b.pty.path)
    assert ei.value.code == "pairing"
    msg = ei.value.message
    assert "UNITBP" in msg and "UNITAP" in msg and "another unit" in msg
    assert b.firmware.state == P.State.IDLE  # unit B's laser never armed


def test_pairing_record_round_trip_and_erased() -> None:
    rec = PairRecord("B1", "P1")
    assert PairRecord.unpack(rec.pack() + b"\xff" * 16) == rec
    assert PairRecord.unpack(b"\xff" * PairRecord.SIZE) is None
    bad = bytearray(rec.pack())
    bad[20] ^= 1
    with pytest.raises(ScannerError, match="CRC"):
        PairRecord.unpack(bytes(bad))
    assert pairing_offset(16384) == 16384 - 64


def test_unpaired_board_with_an_explicit_port_warns(units, caplog) -> None:
    unit = make_usb_unit()
    units.append(unit)
    off = pairing_offset(len(unit.board.eeprom))
    unit.board.eeprom[off : off + PairRecord.SIZE] = b"\xff" * PairRecord.SIZE
    with caplog.at_level(logging.WARNING, "scanner"):
        s, _ = _open(units, unit=unit)
    with s:
        assert s._conn.pairing is None
    assert any("no pairing record" in r.getMessage() for r in caplog.records)
