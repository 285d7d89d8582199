"""The daemon's capture thread: device lifecycle, the state machine and pipelined capturing.

:class:`CaptureLoop` owns the :class:`~scanner.device.Scanner` (through :class:`DeviceLink`) and
runs ``connecting -> idle <-> scanning/processing``, ``fault -> recovering -> idle`` (reconnect
with exponential backoff).  It takes the next scan from the plan (daemon.plan), paces captures
so each finishes when the previous one's processing does, and hands every capture over to the
processing step (daemon.processing).  Scan ids are assigned once, when a capture completes; a
capture that raised is never processed, so a device fault cannot produce a corrupt cloud.
"""

from __future__ import annotations

import itertools
import logging
import queue
import statistics
import time
from collections.abc import Callable
from typing import Any

from daemon.frame_preview import FramePreviews
from daemon.plan import ScanPlan
from daemon.processing import Captured, Processing
from daemon.runtime import Runtime, State
from daemon.truth import true_points_of
from scanner.capture import Capture
from scanner.errors import ScannerError
from scanner.stream import encode_frames, now_us

__all__ = ["CaptureLoop", "DeviceLink", "EndOfReplayError", "Task"]

log = logging.getLogger("scanner.daemon")

#: work run on the capture thread between scans: ``(fn(scanner) -> result, done(result, exc))``
Task = tuple[Callable[[Any], Any], Callable[[Any, BaseException | None], None]]


class EndOfReplayError(Exception):
    """The replayed recording has no more captures (not a device fault)."""


class DeviceLink:
    """The open scanner (or None) and what the daemon knows of the device.

    ``info`` and ``calibration`` are those of the device last opened (kept while reconnecting);
    ``last_fault`` is ``{code, message, time_us}`` of the last device fault, or None.
    """

    def __init__(self, session: str) -> None:
        self.session = session
        self.scanner: Any = None
        self.info: dict[str, Any] = {}
        self.calibration: Any = None
        self.last_fault: dict[str, Any] | None = None

    def open(self, opener: Callable[[str], Any], url: str) -> None:
        """Open ``url``; read its info and calibration (the scanner is closed if that fails)."""
        scanner = opener(url)
        try:
            info = scanner.info
            self.info = info.to_dict() if hasattr(info, "to_dict") else dict(info)
            try:
                self.calibration = scanner.calibration
            except ScannerError as exc:
                log.warning("device has no usable calibration: %s", exc)
                self.calibration = None
        except BaseException:
            scanner.close()
            raise
        self.scanner = scanner

    def close(self) -> None:
        """Close the scanner if one is open (errors are logged, not raised)."""
        s, self.scanner = self.scanner, None
        if s is not None:
            try:
                s.close()
            except Exception:
                log.exception("error closing the device")

    def meta(self, item: Captured) -> dict[str, Any]:
        """The stream metadata of one scan (times in us)."""
        cap = item.capture
        ts = cap.metadata.get("device_timestamps_us")
        calib = cap.calibration or self.calibration
        return {
            "session": self.session, "scan_id": item.scan_id, "request": item.request,
            "device_serial": str(self.info.get("serial", "")),
            "device_backend": str(self.info.get("backend", "")),
            "calibration_id": calib.calibration_id if calib is not None else None,
            "capture_start_us": item.start_us, "capture_end_us": item.end_us,
            "device_timestamps_us": [int(t) for t in ts] if isinstance(ts, (list, tuple)) else None,
            "frames": int(cap.left.shape[0]), "image_width": cap.image_size[0],
            "image_height": cap.image_size[1], "bit_depth": int(cap.bit_depth),
        }


def _recent_median(values: Any, n: int = 8) -> float:
    """Median of the last ``n`` entries of a deque (without copying the whole deque)."""
    return float(statistics.median(itertools.islice(reversed(values), n)))


class CaptureLoop:
    """The capture thread (see module docstring); ``beat`` is its heartbeat (monotonic s)."""

    def __init__(self, runtime: Runtime, plan: ScanPlan, processing: Processing, device: DeviceLink,
                 opener: Callable[[str], Any], frame_previews: FramePreviews | None = None) -> None:
        self._rt = runtime
        self._frame_previews = frame_previews
        self._plan = plan
        self._processing = processing
        self.device = device
        self.opener = opener
        self.beat = time.monotonic()
        self._tasks: queue.Queue[Task] = queue.Queue()
        self._scan_ids = itertools.count(1)

    def submit(self, fn: Callable[[Any], Any], done: Callable[[Any, BaseException | None], None]) -> None:
        """Run ``fn(scanner)`` on the capture thread before the next scan; ``done`` gets the outcome."""
        self._tasks.put((fn, done))
        self._rt.wake.set()

    def loop(self) -> None:
        """The capture thread: connect, then scan what the plan asks for until shutdown."""
        rt = self._rt
        if self.device.scanner is None:
            rt.set_state(State.CONNECTING, "starting")
            self._connect(recovering=False)
        while not rt.shutdown.is_set():
            self.beat = time.monotonic()
            if self.device.scanner is None:
                self._connect(recovering=True)
                continue
            self._run_tasks()
            request, wait = self._plan.next_job()
            if request is None:
                busy = self._processing.in_flight > 0
                if not busy and wait <= 0:  # idle, no continuous tick due: the scans' heap
                    rt.heap.release()         # goes back to the kernel (daemon.memory)
                rt.set_state(State.PROCESSING if busy else State.IDLE,
                             "processing" if busy else "waiting for requests")
                self._wait(wait if wait > 0 else 0.25)
                continue
            self._pace_pipeline()
            rt.heap.hold()  # scanning: the reconstructions reuse one heap (daemon.memory)
            rt.set_state(State.SCANNING, f"request {request}")
            try:
                item = self._capture_one(request)
            except EndOfReplayError as exc:
                self._plan.clear()
                self._drain_processing()  # the event comes after the recording's last cloud
                rt.event("end_of_stream", message=str(exc)[:500])
                continue
            except Exception as exc:
                self._fault(exc, request)
                continue
            self._hand_over(item)
            del item  # held by the queue and processing only: freed once its cloud is out

    # -- device lifecycle -----------------------------------------------------------------------
    def _wait(self, seconds: float) -> None:
        """Sleep up to ``seconds`` (woken by control changes or shutdown), heartbeat kept."""
        rt = self._rt
        end = time.monotonic() + seconds
        while not rt.shutdown.is_set():
            self.beat = time.monotonic()
            left = end - time.monotonic()
            if left <= 0:
                return
            if rt.wake.wait(min(left, 0.25)):
                rt.wake.clear()
                return

    def _connect(self, recovering: bool) -> None:
        """Open the device, retrying with exponential backoff (s) until it opens or shutdown."""
        rt = self._rt
        url = rt.config.device
        backoff = rt.config.backoff_initial_s
        attempts = 0
        t_fault = time.monotonic()
        while not rt.shutdown.is_set():
            attempts += 1
            try:
                self.device.open(self.opener, url)
            except Exception as exc:
                code = exc.code if isinstance(exc, ScannerError) else "internal"
                if attempts == 1 or attempts % 10 == 0:
                    log.warning("cannot open %s (attempt %d): [%s] %s", url, attempts, code, exc)
                if not isinstance(exc, ScannerError):
                    log.debug("open failed", exc_info=True)
                self._wait(backoff)
                backoff = min(backoff * 2, rt.params["backoff_max_s"])
                continue
            if recovering:
                rt.counters.recoveries += 1
                down = time.monotonic() - t_fault
                log.info("device back after %.2f s (%d attempt(s))", down, attempts)
                rt.event("recovered", device=self.device.info.get("serial", ""), attempts=attempts,
                         downtime_s=round(down, 3), fault=self.device.last_fault)
                rt.gc.maybe_collect(force=True)  # the fault's tracebacks hold the lost unit's frames
            rt.set_state(State.IDLE, "device connected")
            return

    def _fault(self, exc: BaseException, scan_request: int | None) -> None:
        """Report a device fault (and the scan it cost), close the device, start recovering."""
        rt = self._rt
        rt.counters.faults += 1
        code = exc.code if isinstance(exc, ScannerError) else "internal"
        self.device.last_fault = {"code": code, "message": str(exc)[:500], "time_us": now_us()}
        if isinstance(exc, ScannerError):
            log.error("device fault [%s]: %s", code, exc)
        else:
            log.exception("unexpected capture error", exc_info=exc)
        rt.set_state(State.FAULT, f"{code}: {str(exc)[:200]}")
        rt.event("fault", code=code, message=str(exc)[:500], request=scan_request,
                 device=self.device.info.get("serial", ""))
        if scan_request is not None:
            rt.event("scan_failed", request=scan_request, scan_id=None, code=code,
                     message=str(exc)[:500], stage="capture")
        self.device.close()
        rt.set_state(State.RECOVERING, "reconnecting")

    def _run_tasks(self) -> None:
        while True:
            try:
                fn, done = self._tasks.get_nowait()
            except queue.Empty:
                return
            try:
                res = fn(self.device.scanner)
            except BaseException as exc:
                done(None, exc)
            else:
                done(res, None)

    # -- pipelined capturing ----------------------------------------------------------------------
    def _pace_pipeline(self) -> None:
        """Start the next capture just in time to finish when the current processing does.

        Capturing earlier would only make the capture wait in the queue (latency) without
        raising the rate; starting later would leave the processor idle.  With nothing in
        flight, or no timing history yet, the capture starts at once.  The wait is one sleep
        until the planned start, cut short when a processing ends (``Processing.finished``),
        not a poll: the capture thread takes no CPU (and no GIL) from the processing meanwhile.
        """
        counters, proc = self._rt.counters, self._processing
        while not self._rt.shutdown.is_set():
            now = time.monotonic()
            self.beat = now
            n = proc.in_flight
            if n == 0:
                return
            history = len(counters.process_ms) >= 2 and len(counters.capture_ms) >= 2
            if n == 1 and not history:
                return  # no timing history yet: overlap fully
            if n == 1:
                p_est = _recent_median(counters.process_ms) / 1e3
                c_est = _recent_median(counters.capture_ms) / 1e3
                # a scan handed over but not yet picked up starts processing now at the earliest
                started = proc.started if proc.busy else now
                left = started + 0.9 * p_est - c_est - now
                if left <= 0:
                    return
                # woken when this processing ends (then in_flight is 0: start at once); a scan
                # handed over but not picked up yet is looked at again after 5 ms
                wait = min(left, 0.25) if proc.busy else min(left, 0.005)
            else:
                wait = 0.25
            if proc.finished.wait(wait):
                proc.finished.clear()

    def _drain_processing(self, timeout_s: float = 60.0) -> None:
        end = time.monotonic() + timeout_s
        while self._processing.in_flight > 0 and time.monotonic() < end \
                and not self._rt.shutdown.is_set():
            self.beat = time.monotonic()
            time.sleep(0.005)

    def _capture_one(self, request: int) -> Captured:
        scanner = self.device.scanner
        t0 = time.perf_counter()
        start = now_us()
        try:
            cap = scanner.capture(timeout_s=self._rt.params["capture_timeout_s"])
        except ScannerError as exc:
            if exc.code == "end_of_replay":
                raise EndOfReplayError(str(exc)) from exc
            raise
        end = now_us()
        if not isinstance(cap, Capture):
            raise ScannerError(f"device returned {type(cap).__name__}, not a Capture", code="internal")
        self._rt.counters.scans_captured += 1
        cms = (time.perf_counter() - t0) * 1e3
        self._rt.counters.capture_ms.append(cms)
        # the truth at the instant the default processor's cloud states (docs/reconstruction.md
        # "Which instant a cloud represents"): the codec's reference frame
        return Captured(next(self._scan_ids), request, cap, scanner, start, end, cms,
                        truth=true_points_of(scanner, cap.sequence.codec.reference_frame(cap.sequence)))

    def _hand_over(self, item: Captured) -> None:
        """Publish the raw frames if asked to, then queue the capture for processing."""
        rt = self._rt
        if rt.params["publish_raw"]:
            meta = self.device.meta(item)
            try:
                rt.publisher.send(encode_frames(item.capture.left, item.capture.right, meta))  # type: ignore[union-attr]
            except ScannerError as exc:
                log.error("cannot publish raw frames of scan %d: %s", item.scan_id, exc)
        if self._frame_previews is not None:  # never waits (daemon.frame_preview)
            self._frame_previews.offer(item.scan_id, item.capture, item.capture_ms / 1e3)
        self._processing.add_in_flight()
        while not rt.shutdown.is_set():
            self.beat = time.monotonic()
            try:
                self._processing.queue.put(item, timeout=0.25)
                return
            except queue.Full:
                rt.set_state(State.PROCESSING, "waiting for the processing step")
