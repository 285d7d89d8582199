"""USB bulk throughput of the driver through the packetizing fake (hil_sim.usblink).

    PYTHONPATH=. /work/main/.venv/bin/python bench/bench_usb.py [--frames 480] [--no-zlp]

What is timed: the host side of a scan's frame collection - ``SensorBoard.read_transfer``
(pyusb reads into a whole-packet buffer, :class:`scanner.usb.bulk.BulkStream` reassembly) and
``FrameAssembler.feed`` (header checks, chunk reassembly, payload CRC-32, RAW10 unpacking) -
for 1280 x 800 RAW10 frames from two cameras, through a ``UsbLink`` that packetizes by
``wMaxPacketSize`` and, with ``--link usb3``, limits the link to ~400 MB/s of bulk data.  The
firmware side replays one pre-packed frame (fresh headers and counters per frame), so rendering
is not timed.  Target: 2 x 120 fps RAW10 = 307.2 MB/s of payload (plus 48-byte headers).

The fake's link runs on the host's wall clock in the same thread as the driver (one synchronous
read in flight, as pyusb allows); a real host controller keeps filling its buffers while Python
works, so this is the driver's ceiling on this machine, not a measurement of USB hardware.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from hil_sim.usblink import UsbLink, usb3_link
from scanner.backends.usb import FrameAssembler, SensorBoard, find_boards
from scanner.framing import crc32
from scanner.usb import protocol as U  # noqa: N812
from tests.sim_sources import make_usb_unit

W, H = 1280, 800


def _replayer(frames: int):
    rng = np.random.default_rng(0)
    payload = U.pack_raw10(rng.integers(0, 1024, (H, W), dtype=np.uint16)).tobytes()
    pcrc = crc32(payload)
    state = {"i": 0}
    chunks = [(off, payload[off : off + U.MAX_CHUNK]) for off in range(0, len(payload), U.MAX_CHUNK)]
    queue: list[bytes] = []

    def read_transfer(timeout_ms: int) -> bytes:
        if not queue:
            i = state["i"]
            if i >= frames:
                import usb.core

                raise usb.core.USBTimeoutError("Operation timed out")
            state["i"] += 1
            cam, counter = i % 2, i // 2
            for off, ch in chunks:
                hdr = U.FrameHeader(
                    cam, counter, counter % 20, counter * 8333, W, H, 10, len(payload), pcrc, off, len(ch)
                )
                queue.append(hdr.pack() + ch)
        return queue.pop(0)

    return read_transfer, len(payload)


def run(frames: int, link: UsbLink, label: str) -> None:
    unit = make_usb_unit("BENCH01", link=link, image_size=(W, H))
    try:
        board = SensorBoard(find_boards(unit.backend, "BENCH01")[0])
        unit.board.read_transfer, fbytes = _replayer(frames)
        asm = FrameAssembler()
        got = 0
        t0 = time.perf_counter()
        while True:
            t = board.read_transfer(0.2)
            if t is None:
                break
            if asm.feed(t) is not None:
                got += 1
        dt = time.perf_counter() - t0
        board.close()
    finally:
        unit.close()
    mbps = got * fbytes / dt / 1e6
    print(
        f"{label:34s} {got}/{frames} frames in {dt:.3f} s: {mbps:6.1f} MB/s payload = "
        f"{got / dt / 2:6.1f} fps per camera (target 120 fps, 307.2 MB/s); counters {dict(asm.counters)}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=480, help="camera frames (both cameras together)")
    ap.add_argument("--no-zlp", action="store_true", help="firmware without zero-length packets")
    a = ap.parse_args()
    zlp = not a.no_zlp
    print(
        f"1280x800 RAW10, {a.frames} frames, warm (numba kernels compiled by a first run), "
        f"ZLP {'on' if zlp else 'off'}, loadavg {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs (shared)"
    )
    run(16, UsbLink(zlp=zlp), "warm-up")
    run(a.frames, usb3_link(zlp=zlp), "USB 3 link (~400 MB/s cap)")
    run(a.frames, UsbLink(speed=4, zlp=zlp), "USB 3 packets, no bandwidth cap")


if __name__ == "__main__":
    main()
