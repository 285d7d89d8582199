"""The daemon's processing step: captures in, published clouds (or ``scan_failed``) out.

The capture loop hands each completed capture over as a :class:`Captured`; the queue holds one,
so the capture of scan n+1 overlaps the processing of scan n (numba kernels release the GIL).
A capture is processed at most once and each scan id is published at most once, as a whole
message, or reported by a ``scan_failed`` event.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from daemon.preview import preview_images
from daemon.runtime import Runtime
from daemon.truth import add_error_field
from scanner.capture import Capture
from scanner.errors import ScannerError
from scanner.pointcloud import PointCloud
from scanner.stream import TOPIC_PREVIEW, encode_cloud, encode_preview, now_us

__all__ = ["Captured", "Processing", "Processor", "default_processor"]

log = logging.getLogger("scanner.daemon")

#: ``processor(scanner, capture) -> PointCloud`` or ``(PointCloud, info dict)``; the info's
#: ``"reconstruction"`` (a scanner.reconstruct.Reconstruction) feeds the ``preview`` topic and
#: is not put in the stream header
Processor = Callable[[Any, Capture], Any]


def default_processor(scanner: Any, capture: Capture) -> tuple[PointCloud, dict[str, Any]]:
    """Reconstruct with the scanner's cached :class:`scanner.reconstruct.Reconstructor`."""
    calib = capture.calibration or scanner.calibration
    rec = scanner.reconstructor(calib, capture.sequence, capture.bit_depth).reconstruct(
        capture.left, capture.right)
    info: dict[str, Any] = {"timings_ms": {k: round(float(v), 3) for k, v in rec.timings_ms.items()},
                            "reconstruction": rec}
    stats = getattr(rec, "stats", None)
    if isinstance(stats, dict):
        info["stats"] = {k: v for k, v in stats.items() if isinstance(v, (int, float, str, bool))}
        if "motion_mm_s" in stats:  # the live-subject estimate, top level (docs/formats.md)
            info["motion_mm_s"] = stats["motion_mm_s"]
            info["motion_flag"] = bool(stats.get("motion_flag", False))
    return rec.cloud, info


@dataclass
class Captured:
    """One completed capture on its way to processing (times: us on the host clock, ms)."""

    scan_id: int
    request: int | None
    capture: Capture
    scanner: Any
    start_us: int
    end_us: int
    capture_ms: float
    #: the unit's true points per left pixel (daemon.truth), None when it has no ground truth
    truth: Any = None


class Processing:
    """The processing thread's loop and the hand-over queue from the capture loop.

    ``meta(item)`` gives a scan's stream metadata (daemon.capture.DeviceLink.meta).
    ``in_flight`` counts captures handed over and not yet processed; ``busy``/``started``
    (``time.monotonic()`` s) say whether one is being processed and since when.
    """

    def __init__(self, runtime: Runtime, processor: Processor,
                 meta: Callable[[Captured], dict[str, Any]]) -> None:
        self._rt = runtime
        self.processor = processor
        self._meta = meta
        self.queue: queue.Queue[Captured] = queue.Queue(maxsize=1)
        self.busy = False
        self.started = 0.0
        self.in_flight = 0
        self._in_flight_lock = threading.Lock()

    def add_in_flight(self) -> None:
        """Count a capture about to be put on :attr:`queue`."""
        with self._in_flight_lock:
            self.in_flight += 1

    def loop(self) -> None:
        """The processing thread: process queued captures until shutdown."""
        while not self._rt.shutdown.is_set():
            try:
                item = self.queue.get(timeout=0.25)
            except queue.Empty:
                continue
            self.busy = True
            self.started = time.monotonic()
            try:
                self.process_one(item)
            finally:
                del item  # the frames go now, not when the next capture arrives (footprint)
                self.busy = False
                with self._in_flight_lock:
                    self.in_flight -= 1
                self._rt.wake.set()

    def process_one(self, item: Captured) -> None:
        """Make, encode and publish one cloud; any failure becomes a ``scan_failed`` event."""
        t0 = time.perf_counter()
        try:
            cloud, frames, pms, rec = self._encode(item, t0)
        except Exception as exc:
            self._rt.counters.scans_failed += 1
            code = exc.code if isinstance(exc, ScannerError) else "internal"
            if isinstance(exc, ScannerError):
                log.error("scan %d failed in processing [%s]: %s", item.scan_id, code, exc)
            else:
                log.exception("scan %d: processing raised", item.scan_id)
            self._rt.event("scan_failed", request=item.request, scan_id=item.scan_id, code=code,
                           message=str(exc)[:500], stage="processing")
            return
        self._publish(item, cloud, frames, pms)
        self._preview(item, rec)

    def _preview(self, item: Captured, rec: Any) -> None:
        """Publish the scan's preview images while someone subscribes to them (daemon.preview)."""
        pub = self._rt.publisher
        if pub is None or not pub.wants(TOPIC_PREVIEW):
            return
        try:
            images, meta = preview_images(item.capture, rec, int(self._rt.params["preview_frame"]))
            meta.update({"session": self._rt.session, "scan_id": item.scan_id, "request": item.request})
            pub.send(encode_preview(images, meta))
        except Exception:  # a preview must never cost a scan
            log.exception("scan %d: cannot make its preview", item.scan_id)

    def _encode(self, item: Captured, t0: float) -> tuple[PointCloud, list[Any], float, Any]:
        """(cloud, stream frames, processing ms since ``t0`` = ``time.perf_counter()``,
        the processor's Reconstruction or None)."""
        out = self.processor(item.scanner, item.capture)
        cloud, info = out if isinstance(out, tuple) else (out, {})
        info = dict(info)
        rec = info.pop("reconstruction", None)
        if not isinstance(cloud, PointCloud):
            raise ScannerError(f"processor returned {type(cloud).__name__}, not a PointCloud",
                               code="internal")
        if item.truth is not None:
            add_error_field(cloud, item.truth)
        meta = self._meta(item)
        pms = (time.perf_counter() - t0) * 1e3
        meta["processing_ms"] = round(pms, 3)
        meta["capture_ms"] = round(item.capture_ms, 3)
        meta.update({k: v for k, v in info.items() if k not in meta})
        return cloud, encode_cloud(cloud, meta), pms, rec

    def _publish(self, item: Captured, cloud: PointCloud, frames: list[Any], pms: float) -> None:
        rt = self._rt
        assert rt.publisher is not None
        lat = (now_us() - item.end_us) / 1e3
        # counted first: a client may ask for status right after receiving the cloud
        rt.counters.scans_published += 1
        rt.counters.latency_ms.append(lat)
        rt.counters.process_ms.append(pms)
        if not rt.publisher.send(frames):
            rt.counters.scans_published -= 1
            rt.counters.scans_failed += 1
            rt.event("scan_failed", request=item.request, scan_id=item.scan_id, code="publish",
                     message="publisher queue full", stage="publish")
            return
        rt.event("timing", scan_id=item.scan_id, request=item.request, points=len(cloud),
                 capture_ms=round(item.capture_ms, 3), processing_ms=round(pms, 3),
                 daemon_latency_ms=round(lat, 3))
