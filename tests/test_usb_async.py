"""Several bulk transfers in flight (scanner/usb/transfers.py) on the simulator's asynchronous
host controller (hil_sim/usbasync.py): transfers queue ahead while the consumer works, arrive
once and in order across partial and ZLP-less reads, a stall halts the endpoint until the
driver cancels, clears and resubmits, an unplug ends the stream after its data, and stopping
cancels every transfer and joins the threads.  Counts, never time."""

from __future__ import annotations

import errno

import pytest
import usb.core

from hil_sim.usbasync import SimAsyncBulkEndpoint
from hil_sim.usblink import UsbLink
from scanner.backends.usb import TRANSFERS_IN_FLIGHT, SensorBoard, find_boards
from scanner.errors import DeviceDisconnectedError
from scanner.framing import crc32
from scanner.usb import protocol as U  # noqa: N812
from scanner.usb.libusb_async import _usb_error, open_libusb1_endpoint
from scanner.usb.transfers import AsyncBulkReader, Status
from tests.sim_sources import make_usb_unit
from tests.test_usb_reader import _Firmware, _transfer, _wait_for

pytestmark = pytest.mark.timeout(120)

SERIAL = "ASYNC01"


def _big(i: int, size: int) -> bytes:
    """A valid transfer of a ``size``-byte RAW10 chunk (frame of size bytes: 4*size/5 pixels)."""
    payload = bytes((i * 13 + k) & 0xFF for k in range(size))
    w = 4 * size // 5  # one row
    hdr = U.FrameHeader(i % 2, i // 2, 0, 1000 * i, w, 1, 10, size, crc32(payload), 0, size)
    return hdr.pack() + payload


def _rig(link: UsbLink):
    unit = make_usb_unit(SERIAL, link=link)
    board = SensorBoard(find_boards(unit.backend, SERIAL)[0])
    return unit, board


def test_transfers_queue_ahead_while_the_consumer_is_busy() -> None:
    """After one read_transfer the consumer does nothing; the host controller still has
    several transfers submitted at once (one synchronous read in flight never has two)."""
    unit, board = _rig(UsbLink(speed=4))
    try:
        k = 40
        sent = [_transfer(i) for i in range(k)]
        unit.board.read_transfer = _Firmware(sent)
        assert board.read_transfer(5.0) == sent[0]
        assert board.bulk_path.startswith(f"{TRANSFERS_IN_FLIGHT} async transfers")
        ep = board._async_ep
        assert isinstance(ep, SimAsyncBulkEndpoint)
        _wait_for(lambda: ep.served >= 16, "the ring filled while the consumer was busy")
        assert ep.max_queued == TRANSFERS_IN_FLIGHT > 1
        assert [board.read_transfer(5.0) for _ in range(k - 1)] == sent[1:]
    finally:
        board.close()
        unit.close()


@pytest.mark.parametrize("zlp", [True, False])
def test_order_kept_across_partial_and_zlp_less_transfers(zlp: bool) -> None:
    """Transfers of whole-packet length (the ZLP case), short ones, and reads cut mid-transfer
    by timeouts: every device transfer arrives once, intact and in order."""
    link = UsbLink(speed=4, zlp=zlp, timeout_split=0.3, seed=3)
    unit, board = _rig(link)
    try:
        sizes = [1024 * 4 - U.HEADER_SIZE, 1000, 5 * 700, 1024 - U.HEADER_SIZE, 20, 1024 * 9 - U.HEADER_SIZE]
        sizes = [s - s % 5 for s in sizes for _ in range(5)]
        sent = [_big(i, s) for i, s in enumerate(sizes)]
        unit.board.read_transfer = _Firmware(sent)
        got = []
        while len(got) < len(sent):
            t = board.read_transfer(2.0)
            if t is None:
                break
            got.append(t)
        assert got == sent
        assert not board.stream.counters.get("usb_resync_bytes")
    finally:
        board.close()
        unit.close()


def test_stall_halts_the_endpoint_until_cleared() -> None:
    """The fake's endpoint after a stall serves nothing more until CLEAR_HALT (so a driver that
    did not cancel and clear would hang); the driver reads on in order after the stall."""
    unit, board = _rig(UsbLink(speed=4))
    try:
        stall = usb.core.USBError("Pipe error", errno=errno.EPIPE)
        dev = unit.backend._devs[0]
        ep = SimAsyncBulkEndpoint(dev.board, dev.link)
        unit.board.read_transfer = _Firmware([stall, _transfer(0)])
        buf = [memoryview(bytearray(4096)) for _ in range(2)]
        ep.submit(0, buf[0], 1000)
        ep.submit(1, buf[1], 1000)
        first = []
        while not first:
            first = ep.handle_events(1.0)
        assert [(c.tag, c.status) for c in first] == [(0, Status.STALL)]
        assert ep.handle_events(0.2) == []  # halted: transfer 1 waits
        ep.clear_halt()
        c = ep.handle_events(2.0)
        assert [(x.tag, x.status) for x in c] == [(1, Status.COMPLETED)]
        assert bytes(buf[1][: c[0].length]) == _transfer(0)
        ep.close()
        assert not ep.threads_alive()
    finally:
        board.close()
        unit.close()


def test_timed_out_transfer_is_reaped_empty_and_resubmitted() -> None:
    """With nothing to read each transfer times out (from its submission) and is submitted
    again; the consumer sees a plain timeout, and data after that still arrives."""
    unit, board = _rig(UsbLink(speed=4))
    try:
        unit.board.read_transfer = _Firmware([])
        assert board.read_transfer(0.3) is None
        reader = board._reader
        assert isinstance(reader, AsyncBulkReader)
        assert reader.stats["empty_reads"] >= TRANSFERS_IN_FLIGHT
        assert board.counters["usb_timeouts"] == 1
        unit.board.read_transfer = _Firmware([_transfer(0)])
        assert board.read_transfer(5.0) == _transfer(0)
    finally:
        board.close()
        unit.close()


def test_unplug_mid_stream_raises_after_the_data_and_refuses_new_transfers() -> None:
    unit, board = _rig(UsbLink(speed=4))
    try:
        sent = [_transfer(i) for i in range(3)]
        script = _Firmware(sent)

        def firmware(ms: int) -> bytes:
            if not script.script:
                unit.board.plugged = False
                unit.board._check_plugged()
            return script(ms)

        unit.board.read_transfer = firmware
        assert [board.read_transfer(5.0) for _ in range(3)] == sent
        with pytest.raises(DeviceDisconnectedError):
            board.read_transfer(5.0)
        with pytest.raises(usb.core.USBError) as exc:
            board._async_ep.submit(0, memoryview(bytearray(1024)), 10)  # type: ignore[union-attr]
        assert exc.value.errno == errno.ENODEV
        with pytest.raises(DeviceDisconnectedError):
            board.read_transfer(1.0)  # a fresh reader meets the same state
    finally:
        unit.board.plugged = True
        board.close()
        unit.close()


def test_stream_stop_cancels_transfers_and_close_joins_every_thread() -> None:
    unit, board = _rig(UsbLink(speed=4))
    try:
        unit.board.read_transfer = _Firmware([_transfer(0)])
        board.stream_start()
        assert board.read_transfer(5.0) == _transfer(0)
        reader = board._reader
        ep = board._async_ep
        assert isinstance(reader, AsyncBulkReader) and isinstance(ep, SimAsyncBulkEndpoint)
        board.stream_stop()
        assert not reader.alive and board._reader is None
        # every transfer submitted was either served or cancelled and reaped (whether any was still
        # pending at the stop is a matter of timing: each times out after 20 ms and is resubmitted)
        assert ep.submitted == ep.served + ep.cancelled, ep
        assert not reader._inflight  # nothing left submitted
        board.close()
        assert not ep.threads_alive()
    finally:
        unit.close()


def test_pyusb_reader_thread_when_asked_or_without_an_async_binding() -> None:
    link = UsbLink(speed=4)
    unit = make_usb_unit(SERIAL, link=link)
    try:
        dev = find_boards(unit.backend, SERIAL)[0]
        assert open_libusb1_endpoint(dev, U.BULK_IN) is None  # not pyusb's libusb1 backend
        board = SensorBoard(dev, transfers_in_flight=0)
        unit.board.read_transfer = _Firmware([_transfer(0)])
        assert board.read_transfer(5.0) == _transfer(0)
        assert board.bulk_path == "pyusb reader thread" and board._async_ep is None
        board.close()
    finally:
        unit.close()


def test_libusb1_errors_become_the_errno_of_a_synchronous_read() -> None:
    usb1 = pytest.importorskip("usb1")
    for cls, no in ((usb1.USBErrorPipe, errno.EPIPE), (usb1.USBErrorNoDevice, errno.ENODEV),
                    (usb1.USBErrorBusy, errno.EBUSY), (usb1.USBErrorAccess, errno.EACCES)):
        e = _usb_error(cls())
        assert isinstance(e, usb.core.USBError) and e.errno == no
