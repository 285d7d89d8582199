"""The scan plan: the pending single scans and continuous mode.

The control thread changes it (``scan``, ``stop``, ``set_params``, ``keepalive``); the capture
thread takes the next scan from it (:meth:`ScanPlan.next_job`).  Every access holds the plan's lock.

Continuous scanning asked for by a control client runs on a **lease** (s): every request of the
peer that asked (its ZeroMQ routing id), or a ``keepalive`` naming the request, renews it; once
it lapses the capture thread ends continuous mode (:meth:`ScanPlan.expire`) and says so, so a
client that died cannot leave the projector pulsing.  Continuous mode started by the daemon's
own configuration has no lease.

A **still** scan (``scan {"still": true}``, :meth:`ScanPlan.add_scans` with ``still_attempts``)
is one scan that the processing step retries while its motion flag is set: the plan keeps its
attempt count (:meth:`ScanPlan.still_attempt`) and puts the retry at the head of the queue
(:meth:`ScanPlan.retry_still`), at most ``still_attempts`` captures in all (docs/stream.md).
"""

from __future__ import annotations

import collections
import itertools
import threading
import time
from dataclasses import dataclass
from typing import Any

from daemon.runtime import Counters
from scanner.errors import ParameterError, ScannerError

__all__ = ["MAX_PENDING", "MAX_STILL_ATTEMPTS", "Job", "ScanPlan"]

#: most single scans that may wait at once
MAX_PENDING = 10000
#: most captures one still scan may take
MAX_STILL_ATTEMPTS = 20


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
        self._owner: bytes | None = None
        self._renewed = 0.0
        #: still requests: request id -> [captures so far, most captures, cancelled]
        self._still: dict[int, list[Any]] = {}
        self._lock = threading.Lock()

    def start_continuous(self, rate_hz: float, *, lease_s: float | None = None,
                         owner: bytes | None = None) -> int:
        """Scan at ``rate_hz`` (Hz; 0 = back to back) until stopped; drops pending singles.

        ``lease_s``: stop by itself this long (s) after the last renewal (None: no lease);
        ``owner``: the control peer whose requests renew it (see :meth:`touch`).
        """
        rid = next(self._requests)
        now = time.monotonic()
        with self._lock:
            self._jobs.clear()
            self._continuous = {"request": rid, "rate_hz": float(rate_hz), "next": now,
                                "lease_s": None if lease_s is None else float(lease_s)}
            self._owner = owner
            self._renewed = now
        self._wake.set()
        return rid

    def _lease_left(self, now: float) -> float | None:
        c = self._continuous
        if c is None or c["lease_s"] is None:
            return None
        return self._renewed + c["lease_s"] - now

    def touch(self, peer: bytes) -> None:
        """A request from control peer ``peer``: renews the lease if that peer asked for it."""
        with self._lock:
            if self._continuous is not None and self._owner is not None and peer == self._owner:
                self._renewed = time.monotonic()

    def keepalive(self, peer: bytes, request: int | None) -> dict[str, Any]:
        """Renew the lease of continuous request ``request`` (None: the one ``peer`` asked for).

        Returns ``{renewed, request, lease_s, lease_left_s}`` (``renewed`` false, the others
        null, when no such continuous request runs any more).
        """
        now = time.monotonic()
        with self._lock:
            c = self._continuous
            ok = c is not None and (c["request"] == request if request is not None
                                    else self._owner is not None and peer == self._owner)
            if not ok:
                return {"renewed": False, "request": None, "lease_s": None, "lease_left_s": None}
            assert c is not None
            self._renewed = now
            left = self._lease_left(now)
            return {"renewed": True, "request": c["request"], "lease_s": c["lease_s"],
                    "lease_left_s": None if left is None else round(left, 3)}

    def expire(self) -> dict[str, Any] | None:
        """End continuous mode if its lease has lapsed: ``{request, lease_s, idle_s}`` or None."""
        now = time.monotonic()
        with self._lock:
            left = self._lease_left(now)
            if left is None or left > 0:
                return None
            c = self._continuous
            assert c is not None
            self._continuous = None
            self._owner = None
            return {"request": c["request"], "lease_s": c["lease_s"], "idle_s": round(now - self._renewed, 3)}

    def add_scans(self, count: int, *, still_attempts: int = 0) -> int:
        """Queue ``count`` single scans as one request; returns its id (``busy`` if refused).

        ``still_attempts`` > 0: a still scan (``count`` must be 1) retried while moving, at most
        that many captures."""
        if still_attempts and (count != 1 or not 1 <= still_attempts <= MAX_STILL_ATTEMPTS):
            raise ParameterError(f"a still scan is one scan of 1..{MAX_STILL_ATTEMPTS} attempts")
        rid = next(self._requests)
        with self._lock:
            if self._continuous is not None:
                raise ScannerError("continuous scanning is on: stop it first", code="busy")
            if sum(j.remaining for j in self._jobs) + count > MAX_PENDING:
                raise ScannerError(f"more than {MAX_PENDING} scans pending", code="busy")
            self._jobs.append(Job(rid, count))
            self._counters.scans_requested += count
            if still_attempts:
                self._still[rid] = [1, int(still_attempts), False]
        self._wake.set()
        return rid

    def still_attempt(self, request: int | None) -> tuple[int, int] | None:
        """(this capture's attempt number from 1, most attempts) of a still request, else None."""
        with self._lock:
            st = self._still.get(request) if request is not None else None
            return None if st is None else (int(st[0]), int(st[1]))

    def retry_still(self, request: int) -> bool:
        """Queue one more capture of still request ``request`` at the head of the queue; False
        (and the request forgotten) when its attempts are used up or it was stopped."""
        with self._lock:
            st = self._still.get(request)
            if st is None or st[2] or st[0] >= st[1] or self._continuous is not None:
                self._still.pop(request, None)
                return False
            st[0] += 1
            self._jobs.appendleft(Job(request, 1))
        self._wake.set()
        return True

    def finish_still(self, request: int) -> None:
        """Forget still request ``request`` (published)."""
        with self._lock:
            self._still.pop(request, None)

    def stop(self, request: int | None = None) -> tuple[bool, int]:
        """End continuous mode and cancel pending scans: (continuous was on, scans cancelled).

        With ``request``, only if that is the continuous request running (nothing else changes
        otherwise): a client stopping what it started leaves another client's scanning alone.
        """
        with self._lock:
            if request is not None and (self._continuous is None or self._continuous["request"] != request):
                return False, 0
            was = self._continuous is not None
            cancelled = sum(j.remaining for j in self._jobs)
            self._continuous = None
            self._jobs.clear()
            for st in self._still.values():
                st[2] = True  # a scan in flight is not retried
        self._wake.set()
        return was, cancelled

    def clear(self) -> None:
        """Forget everything planned, without waking the capture loop (end of a recording)."""
        with self._lock:
            self._continuous = None
            self._jobs.clear()
            self._still.clear()

    def set_rate(self, rate_hz: float) -> None:
        """New continuous rate (Hz), if continuous mode is on."""
        with self._lock:
            if self._continuous is not None:
                self._continuous["rate_hz"] = rate_hz

    def snapshot(self) -> tuple[dict[str, Any] | None, int]:
        """(continuous ``{request, rate_hz, lease_s, lease_left_s}`` or None, singles pending)."""
        with self._lock:
            cont = dict(self._continuous) if self._continuous else None
            left = self._lease_left(time.monotonic())
            pending = sum(j.remaining for j in self._jobs)
        if cont:
            cont.pop("next", None)
            cont["lease_left_s"] = None if left is None else round(max(left, 0.0), 3)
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
                    left = self._lease_left(now)  # wake up in time to end a lapsing lease
                    wait = c["next"] - now if left is None else min(c["next"] - now, max(left, 0.0) + 0.001)
                    return None, wait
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
