"""USB bulk throughput of the driver through the packetizing fake (hil_sim.usblink).

    python bench/bench_usb.py [--frames 480] [--no-zlp] [--repeat 3]

(in the project environment: ``. .venv/bin/activate``)

What is timed: the host side of a scan's frame collection - ``SensorBoard.read_transfer``
(8 asynchronous transfers in flight on the simulator's host controller, hil_sim/usbasync.py -
the driver's default; or pyusb reads on the reader thread into a ring of whole-packet buffers;
:class:`scanner.usb.bulk.BulkStream` reassembly) and ``FrameAssembler.feed`` (header checks,
chunk reassembly, payload CRC-32, RAW10 unpacking) - for 1280 x 800 RAW10 frames from two
cameras, through a ``UsbLink`` that packetizes by ``wMaxPacketSize``, once limited to ~400 MB/s
of bulk data (USB 3 link model) and once uncapped.  Each is run with async transfers, with the
pyusb reader thread and with the oldest path (one synchronous read at a time in the consuming
thread).  The
firmware side replays one prebuilt frame (headers rewritten per frame), so neither rendering
nor packing is timed.  Target: 2 x 120 fps RAW10 = 307.2 MB/s of payload (plus 48-byte headers).

"gap between reads": time with no read posted between consecutive reads (what a real link idles,
besides the wake-up inside each read; synchronous paths only).  "link idle": the link model's
own sum of idle time between booked runs of packets within the stream, as a share of the run
(all paths; for async transfers up to ``UsbLink.hc_jitter_s`` = 2 ms of the simulated host
controller thread's wake-up delay is not idle time, since a real controller needs no CPU
between two queued transfers - only an empty submission queue idles the link).  The fake's link
only moves data while a read is posted, so with one read in flight the thread's wake-up latency
after each read is idle link time, as with one URB in flight on real hardware.  Throughput is
timed up to the last frame (the bench's first version also counted the 0.2 s timeout that
ends the loop).
The machine is shared - the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from hil_sim.usblink import UsbLink, usb3_link
from scanner.backends.usb import TRANSFERS_IN_FLIGHT, FrameAssembler, SensorBoard, find_boards
from scanner.framing import crc32
from scanner.usb import protocol as U  # noqa: N812
from tests.sim_sources import make_usb_unit

W, H = 1280, 800


def _replayer(frames: int):
    """The firmware side at no host cost to speak of: one frame's transfers, prebuilt once in
    their own buffers; per camera frame only the 48-byte headers are rewritten in place (the
    link has handed each buffer on before it is reused)."""
    rng = np.random.default_rng(0)
    payload = U.pack_raw10(rng.integers(0, 1024, (H, W), dtype=np.uint16)).tobytes()
    pcrc = crc32(payload)
    bufs = [
        (off, bytearray(U.HEADER_SIZE) + payload[off : off + U.MAX_CHUNK])
        for off in range(0, len(payload), U.MAX_CHUNK)
    ]
    state = {"i": 0, "k": len(bufs)}

    def read_transfer(timeout_ms: int) -> bytearray:
        if state["k"] == len(bufs):
            i = state["i"]
            if i >= frames:
                import usb.core

                raise usb.core.USBTimeoutError("Operation timed out")
            state["i"], state["k"] = i + 1, 0
            cam, counter = i % 2, i // 2
            for off, b in bufs:
                b[: U.HEADER_SIZE] = U.FrameHeader(
                    cam, counter, counter % 20, counter * 8333, W, H, 10, len(payload), pcrc, off,
                    len(b) - U.HEADER_SIZE,
                ).pack()
        k = state["k"]
        state["k"] = k + 1
        return bufs[k][1]

    return read_transfer, len(payload)


def _sync_reader(board: SensorBoard):
    """The driver's read path before the reader thread: one synchronous pyusb read at a time,
    in the consuming thread, into one whole-packet buffer (error handling left out)."""
    import array

    import usb.core

    buf = array.array("B", bytes(board.read_size))
    ready: list[bytes] = []

    def read_transfer(timeout_s: float) -> bytes | None:
        deadline = time.monotonic() + timeout_s
        while not ready:
            left = deadline - time.monotonic()
            try:
                n = board.dev.read(U.BULK_IN, buf, timeout=max(1, int(left * 1e3)))
            except usb.core.USBTimeoutError:
                return None
            ready.extend(board.stream.feed(memoryview(buf)[:n]))
        return ready.pop(0)

    return read_transfer


def _time_reads(board: SensorBoard) -> list[tuple[float, float]]:
    """Record (call, return) times of every pyusb read the driver makes."""
    spans: list[tuple[float, float]] = []
    inner = board.dev.read

    def timed(*a, **kw):
        t0 = time.perf_counter()
        try:
            return inner(*a, **kw)
        finally:
            spans.append((t0, time.perf_counter()))

    board.dev.read = timed
    return spans


def _gaps(spans: list[tuple[float, float]]) -> str:
    """Time with no read in flight between consecutive reads (us): what a real link would idle."""
    g = np.diff(np.array(spans).ravel())[1::2] * 1e6 if len(spans) > 1 else np.zeros(1)
    return (
        f"gap between reads median {np.median(g):.0f} us, p99 {np.percentile(g, 99):.0f} us, "
        f"max {g.max():.0f} us"
    )


def run(frames: int, link: UsbLink, label: str, *, threaded: bool = True, in_flight: int = 0) -> float:
    unit = make_usb_unit("BENCH01", link=link, image_size=(W, H))
    try:
        board = SensorBoard(find_boards(unit.backend, "BENCH01")[0], transfers_in_flight=in_flight)
        unit.board.read_transfer, fbytes = _replayer(frames)
        read_transfer = board.read_transfer if threaded else _sync_reader(board)
        spans = _time_reads(board)
        asm = FrameAssembler()
        got = 0
        t0 = t_last = time.perf_counter()
        while True:
            t = read_transfer(0.2)
            if t is None:
                break
            if asm.feed(t) is not None:
                got += 1
                t_last = time.perf_counter()
        # up to the last frame: the 0.2 s timeout that ends the loop is not transfer time
        dt = t_last - t0
        board.stream_stop()  # joins the reader thread
        ring = dict(board.last_reader.stats) if board.last_reader is not None else {}
        board.close()
    finally:
        unit.close()
    mbps = got * fbytes / dt / 1e6
    idle = (
        f"link idle {100 * link.wire_idle_s / dt:4.1f} % ({link.wire_gap_count} gaps, "
        f"max {link.wire_gap_max_s * 1e3:.1f} ms)"
        if link.bandwidth_Bps > 0 else ""
    )
    print(
        f"{label:46s} {got}/{frames} frames in {dt:.3f} s: {mbps:6.1f} MB/s payload = "
        f"{got / dt / 2:6.1f} fps per camera; "
        + (f"{idle}; " if idle else "")
        + (_gaps(spans) if not in_flight else f"max in flight {ring.get('max_in_flight', 0)}")
        + (f"; ring full {ring.get('ring_full', 0)}x" if threaded else "")
        + (f"; counters {dict(asm.counters)}" if asm.counters else "")
    )
    return mbps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=480, help="camera frames (both cameras together)")
    ap.add_argument("--no-zlp", action="store_true", help="firmware without zero-length packets")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each mode (best and all printed)")
    a = ap.parse_args()
    zlp = not a.no_zlp
    print(
        f"1280x800 RAW10, {a.frames} frames, warm (numba kernels compiled by a first run), "
        f"ZLP {'on' if zlp else 'off'}, loadavg {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs (shared); "
        "target 2 x 120 fps = 307.2 MB/s payload"
    )
    run(16, UsbLink(zlp=zlp), "warm-up")
    run(16, UsbLink(zlp=zlp), "warm-up", in_flight=TRANSFERS_IN_FLIGHT)
    uncapped = lambda **kw: UsbLink(speed=4, **kw)  # noqa: E731
    n = TRANSFERS_IN_FLIGHT
    modes = [
        ("USB 3 link (~400 MB/s), synchronous read", usb3_link, False, 0),
        ("USB 3 link (~400 MB/s), pyusb reader thread", usb3_link, True, 0),
        (f"USB 3 link (~400 MB/s), {n} async transfers", usb3_link, True, n),
        ("USB 3 packets, no cap, synchronous read", uncapped, False, 0),
        ("USB 3 packets, no cap, pyusb reader thread", uncapped, True, 0),
        (f"USB 3 packets, no cap, {n} async transfers", uncapped, True, n),
    ]
    best: dict[str, list[float]] = {}
    for _ in range(a.repeat):
        for label, mk, threaded, k in modes:
            mbps = run(a.frames, mk(zlp=zlp), label, threaded=threaded, in_flight=k)
            best.setdefault(label, []).append(mbps)
    if a.repeat > 1:
        for label, v in best.items():
            print(
                f"{label:46s} best {max(v):6.1f} worst {min(v):6.1f} MB/s of "
                f"{', '.join(f'{x:.0f}' for x in v)}"
            )
    print(f"loadavg after {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
