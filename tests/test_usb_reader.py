"""The sensor board's bulk readers on the packetizing fake: the pyusb reader thread
(scanner/usb/reader.py, ``transfers_in_flight=0``) and asynchronous transfers
(scanner/usb/transfers.py over hil_sim/usbasync.py, the default) - every test runs on both.

Reads overlap the consumer's work (counted by the fake's bulk-read counter, never by time),
the ring of buffers bounds how far the reader runs ahead, every transfer arrives once and in
order, errors reach the consumer in stream order as the same counters and exceptions as a
synchronous read, and close() joins the thread."""

from __future__ import annotations

import errno
import threading
import time

import pytest
import usb.core

from hil_sim.usblink import UsbLink
from scanner.backends.usb import READER_BUFFERS, TRANSFERS_IN_FLIGHT, SensorBoard, find_boards
from scanner.errors import DeviceDisconnectedError
from scanner.framing import crc32
from scanner.usb import protocol as U  # noqa: N812
from tests.sim_sources import make_usb_unit

pytestmark = pytest.mark.timeout(120)

SERIAL = "READER01"


def _transfer(i: int) -> bytes:
    """A small valid transfer: camera i % 2, counter i // 2, a 4 x 2 RAW10 frame in one chunk."""
    payload = bytes((i * 7 + k) & 0xFF for k in range(10))
    hdr = U.FrameHeader(i % 2, i // 2, 0, 1000 * i, 4, 2, 10, 10, crc32(payload), 0, 10)
    return hdr.pack() + payload


class _Firmware:
    """Replaces the simulated board's transfer source: ``script`` items are transfers (bytes)
    or exceptions to raise from the read that reaches them."""

    def __init__(self, script: list[bytes | BaseException]) -> None:
        self.script = list(script)

    def __call__(self, timeout_ms: int) -> bytes:
        if not self.script:
            raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)
        item = self.script.pop(0)
        if isinstance(item, BaseException):
            raise item
        return item


@pytest.fixture(params=[0, TRANSFERS_IN_FLIGHT], ids=["pyusb-thread", "async"])
def rig(request):
    """(unit, link, board): a simulated unit on a 1024-byte-packet link, its board opened
    with the pyusb reader thread or with asynchronous transfers."""
    link = UsbLink(speed=4)
    unit = make_usb_unit(SERIAL, link=link)
    board = SensorBoard(find_boards(unit.backend, SERIAL)[0], transfers_in_flight=request.param)
    yield unit, link, board
    board.close()
    unit.close()


def _wait_for(cond, what: str, limit_s: float = 20.0) -> None:
    """Poll ``cond`` (a guard against hanging; the assertions are about counts, not time)."""
    t_end = time.monotonic() + limit_s
    while not cond():
        if time.monotonic() > t_end:
            pytest.fail(f"never happened: {what}")
        time.sleep(0.005)


def test_reader_keeps_reading_while_the_consumer_is_busy(rig) -> None:
    """After one read_transfer the consumer does nothing; the fake still counts the bulk reads
    of every later transfer (a synchronous driver makes exactly one read per call)."""
    unit, link, board = rig
    k = 8
    sent = [_transfer(i) for i in range(k)]
    unit.board.read_transfer = _Firmware(sent)
    all_read = threading.Event()
    link.on_read = lambda n: all_read.set() if n >= k else None
    assert board.read_transfer(5.0) == sent[0]
    # the consumer is busy: it calls nothing while the reader fetches the other k - 1 transfers
    assert all_read.wait(20.0), f"only {link.reads} bulk reads while the consumer was busy"
    assert link.reads >= k
    got = [board.read_transfer(5.0) for _ in range(k - 1)]
    assert got == sent[1:]  # each once, in order
    assert board.read_transfer(0.1) is None and board.counters["usb_timeouts"] == 1


def test_ring_bounds_how_far_the_reader_runs_ahead(rig) -> None:
    """A consumer that falls behind fills the ring; the reader then waits (the data stays in
    the board's FIFO) instead of reading on or dropping anything."""
    unit, link, board = rig
    k = READER_BUFFERS * 3
    sent = [_transfer(i) for i in range(k)]
    unit.board.read_transfer = _Firmware(sent)
    assert board.read_transfer(5.0) == sent[0]
    reader = board._reader
    assert reader is not None
    # the first buffer came back to the ring; then READER_BUFFERS more reads filled it (async:
    # the ring can be full for a moment before the consumer's first buffer comes back)
    _wait_for(lambda: reader.stats["ring_full"] > 0 and link.reads >= READER_BUFFERS + 1,
              "the ring filled up")
    time.sleep(0.1)  # room for a read beyond the bound (which must not happen)
    assert link.reads == READER_BUFFERS + 1
    got = [board.read_transfer(5.0) for _ in range(k - 1)]
    assert got == sent[1:]
    assert not board.stream.counters.get("usb_resync_bytes")


def test_stall_arrives_in_stream_order_and_is_cleared(rig) -> None:
    """Transfers read before a stall are delivered first; the stall is then counted (and the
    halt cleared) exactly as a synchronous read reports it, and reading goes on."""
    unit, _link, board = rig
    sent = [_transfer(i) for i in range(5)]
    stall = usb.core.USBError("Pipe error", errno=errno.EPIPE)
    unit.board.read_transfer = _Firmware([sent[0], sent[1], stall, sent[2], sent[3], sent[4]])
    assert [board.read_transfer(5.0) for _ in range(2)] == sent[:2]
    assert board.counters["usb_stalls"] == 0
    assert board.read_transfer(5.0) is None  # the stall, in its place in the stream
    assert board.counters["usb_stalls"] == 1
    assert [board.read_transfer(5.0) for _ in range(3)] == sent[2:]


def test_disconnect_after_data_raises_after_the_data(rig) -> None:
    unit, _link, board = rig
    sent = [_transfer(i) for i in range(3)]
    gone = usb.core.USBError("No such device (it may have been disconnected)", errno=errno.ENODEV)
    unit.board.read_transfer = _Firmware([*sent, gone])
    assert [board.read_transfer(5.0) for _ in range(3)] == sent
    with pytest.raises(DeviceDisconnectedError):
        board.read_transfer(5.0)
    # the reader stopped on the error; the next call reads anew and meets the state again
    unit.board.read_transfer = _Firmware([gone])
    with pytest.raises(DeviceDisconnectedError):
        board.read_transfer(5.0)


def test_a_read_blocking_past_its_timeout_is_waited_for(rig) -> None:
    """The simulator renders inside a read (and a numba kernel may compile first): such a read
    is still delivering, and the consumer waits for it as a synchronous caller did."""
    unit, _link, board = rig
    sent = _transfer(0)

    def slow(timeout_ms: int) -> bytes:
        time.sleep(0.5)  # far past the reader's 20 ms read timeout and the caller's 50 ms
        unit.board.read_transfer = _Firmware([])
        return sent

    unit.board.read_transfer = slow
    assert board.read_transfer(0.05) == sent
    assert board.counters["usb_timeouts"] == 0


def test_stream_stop_and_close_join_the_reader(rig) -> None:
    unit, _link, board = rig
    unit.board.read_transfer = _Firmware([_transfer(0)])
    board.stream_start()
    assert board.read_transfer(5.0) is not None
    thread = board._reader._thread  # type: ignore[union-attr]
    assert thread.is_alive() and thread.daemon
    board.stream_stop()
    assert not thread.is_alive() and board._reader is None
    assert board.read_transfer(0.05) is None  # a fresh reader, nothing to read
    thread = board._reader._thread  # type: ignore[union-attr]
    board.close()
    assert not thread.is_alive()


def test_the_links_gap_log_is_bounded(monkeypatch) -> None:
    """A simulated link lives as long as its unit (a re-plug keeps it): what it records per
    packet must not grow with the session (a 30-min soak books millions of packets)."""
    import hil_sim.usblink as ul

    monkeypatch.setattr(ul, "WIRE_GAPS_KEPT", 16)
    link = ul.UsbLink(speed=4, bandwidth_Bps=1e9)
    clock = iter(range(1, 10_000))
    monkeypatch.setattr(link, "_wire_now", lambda: float(next(clock)))
    for _ in range(100):
        link._book(1)
    assert link.wire_gap_count == 99 and len(link.wire_gaps) == 16
    assert link.wire_gap_max_s > 0.9
