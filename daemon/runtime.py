"""What the daemon's threads share: parameters, counters, the state machine and the event stream.

One :class:`Runtime` per daemon; the capture loop (daemon.capture), the processing step
(daemon.processing) and the control API (daemon.control_api) each hold it.  Everything here
is safe to call from any of those threads.
"""

from __future__ import annotations

import collections
import enum
import logging
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from daemon.config import DaemonConfig
from daemon.memory import CycleCollector, HeapKeeper
from daemon.notify import sd_notify
from daemon.publisher import Publisher

__all__ = ["DEFAULT_PREVIEW_EVERY", "Counters", "Runtime", "State"]

#: the ``preview_every`` parameter's default: every 6th frame of the sequence is also previewed
#: (daemon.frame_preview; 3 frame previews per 18-frame scan besides the scan preview)
DEFAULT_PREVIEW_EVERY = 6

log = logging.getLogger("scanner.daemon")


class State(enum.StrEnum):
    """The daemon's state, as reported by ``state`` events and the ``status`` command."""

    CONNECTING = "connecting"
    IDLE = "idle"
    SCANNING = "scanning"
    PROCESSING = "processing"
    SELFTEST = "selftest"
    CALIBRATING = "calibrating"
    FAULT = "fault"
    RECOVERING = "recovering"
    STOPPED = "stopped"


@dataclass
class Counters:
    """Running totals (counts) and recent timings (ms, the last 512 of each) for ``status``."""

    scans_requested: int = 0
    scans_captured: int = 0
    scans_published: int = 0
    scans_failed: int = 0
    #: captures of still scans withheld because the subject moved (a retry followed)
    scans_withheld_moving: int = 0
    ticks_missed: int = 0
    faults: int = 0
    recoveries: int = 0
    control_requests: int = 0
    control_errors: int = 0
    loop_errors: int = 0
    latency_ms: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=512))
    capture_ms: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=512))
    process_ms: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=512))

    def to_dict(self) -> dict[str, Any]:
        """Counts as they are; each timing series as ``{n, p50, p95, max}`` (ms)."""
        out: dict[str, Any] = {}
        for k, v in vars(self).items():
            if isinstance(v, collections.deque):
                a = np.asarray(v, dtype=float)
                out[k] = ({"n": len(a), "p50": round(float(np.median(a)), 3),
                           "p95": round(float(np.percentile(a, 95)), 3), "max": round(float(a.max()), 3)}
                          if len(a) else {"n": 0})
            else:
                out[k] = v
        return out


class Runtime:
    """The shared part of a daemon: config, settable params, counters, state and events.

    ``shutdown`` is set once the daemon is to stop; ``wake`` interrupts the capture loop's
    waits (a control change).  ``publisher`` is set when the sockets are bound; until then
    events go nowhere.  ``notify_env`` replaces ``os.environ`` for sd_notify (tests).
    """

    def __init__(self, config: DaemonConfig, notify_env: dict[str, str] | None = None) -> None:
        self.config = config
        self.notify_env = notify_env
        self.session = secrets.token_hex(8)
        self.counters = Counters()
        #: full collections of reference cycles after scans and recoveries (daemon.memory)
        self.gc = CycleCollector()
        #: the heap kept while scanning, returned once idle (daemon.memory)
        self.heap = HeapKeeper()
        self.params: dict[str, Any] = {
            "rate_hz": config.rate_hz, "capture_timeout_s": config.capture_timeout_s,
            "publish_raw": config.publish_raw, "backoff_max_s": config.backoff_max_s,
            "preview_frame": 0, "preview_every": DEFAULT_PREVIEW_EVERY}
        self.shutdown = threading.Event()
        self.wake = threading.Event()
        self.publisher: Publisher | None = None
        self.t0 = time.monotonic()
        self._state = State.CONNECTING
        self.state_since = time.monotonic()
        self._state_lock = threading.Lock()

    @property
    def state(self) -> State:
        return self._state

    def set_state(self, new: State, reason: str = "") -> None:
        """Change state; a change is logged, published as a ``state`` event and sent to systemd."""
        with self._state_lock:
            old = self._state
            if old == new:
                return
            self._state = new
            self.state_since = time.monotonic()
        log.info("state %s -> %s%s", old.value, new.value, f" ({reason})" if reason else "")
        self.event("state", state=new.value, previous=old.value, reason=reason)
        if new != State.STOPPED:
            self.notify(f"STATUS={new.value}{': ' + reason if reason else ''}")

    def event(self, event_type: str, **data: Any) -> None:
        """Publish an event of this session (dropped before the publisher exists)."""
        if self.publisher is not None:
            self.publisher.event(event_type, session=self.session, **data)

    def notify(self, state: str) -> None:
        """Tell systemd (sd_notify); a no-op outside a notify service."""
        sd_notify(state, env=self.notify_env)
