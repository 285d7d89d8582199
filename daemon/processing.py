"""The daemon's processing step: captures in, published clouds (or ``scan_failed``) out.

The capture loop hands each completed capture over as a :class:`Captured`; the queue holds one,
so the capture of scan n+1 overlaps the processing of scan n (numba kernels release the GIL).
A capture is processed at most once and each scan id is published at most once, as a whole
message, or reported by a ``scan_failed`` event.

A **still** scan's capture (``scan {"still": true}``, :mod:`daemon.plan`) whose ``motion_flag``
is set is not published: a ``still_retry`` event names it and the plan captures again, up to
``still_attempts`` captures.  Each published still scan's header carries ``still`` =
``{ok, attempt, attempts}``; when the last attempt still moves it is published with ``ok``
false (and ``motion_flag`` true) and a ``still_failed`` event follows; without a motion estimate
(no ``motion_flag`` from the processor) ``ok`` is null - stillness unknown (docs/stream.md).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from daemon.preview import VIEW_MAX_POINTS, preview_images
from daemon.runtime import Runtime
from daemon.truth import add_error_field
from scanner.capture import Capture
from scanner.codecs import reference_timestamp
from scanner.errors import ScannerError
from scanner.pointcloud import PointCloud
from scanner.stream import TOPIC_PREVIEW, TOPIC_VIEW, encode_cloud, encode_preview, encode_view, now_us

__all__ = ["Captured", "Processing", "Processor", "default_processor"]

log = logging.getLogger("scanner.daemon")

#: ``processor(scanner, capture) -> PointCloud`` or ``(PointCloud, info dict)``; the info's
#: ``"reconstruction"`` (a scanner.reconstruct.Reconstruction) feeds the ``preview`` topic and
#: is not put in the stream header
Processor = Callable[[Any, Capture], Any]


def default_processor(scanner: Any, capture: Capture) -> tuple[PointCloud, dict[str, Any]]:
    """Reconstruct with the scanner's cached :class:`scanner.reconstruct.Reconstructor`."""
    calib = capture.calibration or scanner.calibration
    params = None
    fps = capture.metadata.get("fps")
    if isinstance(fps, (int, float)) and not isinstance(fps, bool) and 1 <= fps <= 1e5 and fps != 120.0:
        from scanner.reconstruct import ReconstructParams

        params = ReconstructParams(frame_rate_hz=float(fps))  # the motion estimate needs the real rate
    kw = {"params": params} if params is not None else {}
    rec = scanner.reconstructor(calib, capture.sequence, capture.bit_depth, **kw).reconstruct(
        capture.left, capture.right)
    info: dict[str, Any] = {"timings_ms": {k: round(float(v), 3) for k, v in rec.timings_ms.items()},
                            "reconstruction": rec}
    stats = getattr(rec, "stats", None)
    if isinstance(stats, dict):
        info["stats"] = {k: v for k, v in stats.items() if isinstance(v, (int, float, str, bool))}
        if "reference_frame" in stats:  # the instant the cloud represents (docs/formats.md)
            info["reference_frame"] = stats["reference_frame"]
            frames = getattr(rec, "reference_frames", None)
            info["reference_device_us"] = (
                reference_timestamp(tuple(frames), capture.metadata.get("device_timestamps_us"))
                if frames else None)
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
        #: set each time a capture's processing ends (the capture loop's pacing waits on it)
        self.finished = threading.Event()
        #: the daemon's scan plan (daemon.plan.ScanPlan), for still scans; None: no retries
        self.plan: Any = None
        self._last_moving = False
        self._last_speed: Any = None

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
                self.finished.set()
                self._rt.wake.set()
            self._rt.gc.maybe_collect()  # cycles holding frames (daemon.memory.CycleCollector)

    def process_one(self, item: Captured) -> None:
        """Make, encode and publish one cloud; any failure becomes a ``scan_failed`` event."""
        t0 = time.perf_counter()
        plan = self.plan
        still = plan.still_attempt(item.request) if plan is not None else None
        try:
            cloud, frames, pms, rec = self._encode(item, t0, still)
        except Exception as exc:
            self._rt.counters.scans_failed += 1
            code = exc.code if isinstance(exc, ScannerError) else "internal"
            if isinstance(exc, ScannerError):
                log.error("scan %d failed in processing [%s]: %s", item.scan_id, code, exc)
            else:
                log.exception("scan %d: processing raised", item.scan_id)
            self._rt.event("scan_failed", request=item.request, scan_id=item.scan_id, code=code,
                           message=str(exc)[:500], stage="processing")
            if still is not None and item.request is not None:
                plan.finish_still(item.request)
            return
        if still is not None and item.request is not None and self._last_moving:
            attempt, attempts = still
            if plan.retry_still(item.request):
                self._rt.counters.scans_withheld_moving += 1
                log.info("still scan %d (request %d) moved at %s mm/s: attempt %d of %d, retrying",
                         item.scan_id, item.request, self._last_speed, attempt, attempts)
                self._rt.event("still_retry", request=item.request, scan_id=item.scan_id, attempt=attempt,
                               attempts=attempts, motion_mm_s=self._last_speed)
                return
            self._publish(item, cloud, frames, pms)
            log.warning("still scan %d (request %d): still moving after %d attempt(s) (%s mm/s)",
                        item.scan_id, item.request, attempt, self._last_speed)
            self._rt.event("still_failed", request=item.request, scan_id=item.scan_id, attempts=attempt,
                           motion_mm_s=self._last_speed,
                           message=f"the subject moved in all {attempt} attempt(s); "
                                   "the last one is published with motion_flag and still.ok false")
        else:
            if still is not None and item.request is not None:
                plan.finish_still(item.request)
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

    def _encode(self, item: Captured, t0: float, still: tuple[int, int] | None = None
                ) -> tuple[PointCloud, list[Any], float, Any]:
        """(cloud, stream frames, processing ms since ``t0`` = ``time.perf_counter()``,
        the processor's Reconstruction or None); ``still``: (attempt, attempts) of a still
        scan, whose header then gets ``still`` (see module docstring)."""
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
        flag = meta.get("motion_flag")
        self._last_moving = flag is True
        self._last_speed = meta.get("motion_mm_s")
        if still is not None:
            meta["still"] = {"ok": None if not isinstance(flag, bool) else not flag,
                             "attempt": still[0], "attempts": still[1]}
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
        if rt.publisher.wants(TOPIC_VIEW):  # a live display's cloud (daemon.preview)
            try:
                rt.publisher.send(encode_view(cloud, bytes(frames[1]), VIEW_MAX_POINTS))
            except Exception:  # a display's cloud must never cost a scan
                log.exception("scan %d: cannot publish its view cloud", item.scan_id)
        rt.event("timing", scan_id=item.scan_id, request=item.request, points=len(cloud),
                 capture_ms=round(item.capture_ms, 3), processing_ms=round(pms, 3),
                 daemon_latency_ms=round(lat, 3))
