"""The scan plan: the pending single scans and continuous mode.

The control thread changes it (``scan``, ``stop``, ``set_params``); the capture thread takes the
next scan from it (:meth:`ScanPlan.next_job`).  Every access holds the plan's lock.
"""

from __future__ import annotations

import collections
import itertools
import threading
import time
from dataclasses import dataclass
from typing import Any

from daemon.runtime import Counters
from scanner.errors import ScannerError

__all__ = ["MAX_PENDING", "Job", "ScanPlan"]

#: most single scans that may wait at once
MAX_PENDING = 10000


@dataclass
class Job:
    """``remaining`` scans still to do for control request ``request``."""

    request: int
    remaining: int


class ScanPlan:
    """What the capture loop should scan next (see module docstring)."""

    def __init__(self, counters: Counters, wake: threading.Event) -> None:
        self._counters = counters
        self._wake = wake
        self._requests = itertools.count(1)
        self._jobs: collections.deque[Job] = collections.deque()
        self._continuous: dict[str, Any] | None = None
        self._lock = threading.Lock()

    def start_continuous(self, rate_hz: float) -> int:
        """Scan at ``rate_hz`` (Hz; 0 = back to back) until stopped; drops pending singles."""
        rid = next(self._requests)
        with self._lock:
            self._jobs.clear()
            self._continuous = {"request": rid, "rate_hz": float(rate_hz), "next": time.monotonic()}
        self._wake.set()
        return rid

    def add_scans(self, count: int) -> int:
        """Queue ``count`` single scans as one request; returns its id (``busy`` if refused)."""
        rid = next(self._requests)
        with self._lock:
            if self._continuous is not None:
                raise ScannerError("continuous scanning is on: stop it first", code="busy")
            if sum(j.remaining for j in self._jobs) + count > MAX_PENDING:
                raise ScannerError(f"more than {MAX_PENDING} scans pending", code="busy")
            self._jobs.append(Job(rid, count))
            self._counters.scans_requested += count
        self._wake.set()
        return rid

    def stop(self) -> tuple[bool, int]:
        """End continuous mode and cancel pending scans: (continuous was on, scans cancelled)."""
        with self._lock:
            was = self._continuous is not None
            cancelled = sum(j.remaining for j in self._jobs)
            self._continuous = None
            self._jobs.clear()
        self._wake.set()
        return was, cancelled

    def clear(self) -> None:
        """Forget everything planned, without waking the capture loop (end of a recording)."""
        with self._lock:
            self._continuous = None
            self._jobs.clear()

    def set_rate(self, rate_hz: float) -> None:
        """New continuous rate (Hz), if continuous mode is on."""
        with self._lock:
            if self._continuous is not None:
                self._continuous["rate_hz"] = rate_hz

    def snapshot(self) -> tuple[dict[str, Any] | None, int]:
        """(continuous mode ``{request, rate_hz}`` or None, single scans pending) for ``status``."""
        with self._lock:
            cont = dict(self._continuous) if self._continuous else None
            pending = sum(j.remaining for j in self._jobs)
        if cont:
            cont.pop("next", None)
        return cont, pending

    def next_job(self) -> tuple[int | None, float]:
        """(request id, seconds to wait) — request None with wait 0 means nothing to do.

        A continuous tick that is more than one period late is skipped (``ticks_missed``), so a
        slow scan does not make the following ones run back to back.
        """
        with self._lock:
            if self._continuous is not None:
                c = self._continuous
                now = time.monotonic()
                if now < c["next"]:
                    return None, c["next"] - now
                period = 1.0 / c["rate_hz"] if c["rate_hz"] > 0 else 0.0
                if period and now - c["next"] > period:
                    missed = int((now - c["next"]) / period)
                    self._counters.ticks_missed += missed
                    c["next"] += missed * period
                c["next"] += period
                self._counters.scans_requested += 1
                return c["request"], 0.0
            if self._jobs:
                job = self._jobs[0]
                job.remaining -= 1
                if job.remaining <= 0:
                    self._jobs.popleft()
                return job.request, 0.0
        return None, 0.0
