"""What the simulated projector's laser did while the unit was unplugged (an observer for soaks).

:class:`LaserWatch` sits on the projector's trigger line, between the firmware and the sensor
board: every trigger of a lit pattern (a slot whose profile has light, at a current > 0 mA)
is a laser pulse of ``exposure_us``.  The unit tells it when it vanishes (:meth:`cut`) and when it
is plugged back or closed (:meth:`restore`); each such *unplugged span* records the laser-on
time (us) and pulses inside it, and what the firmware's state was at the cut.

With ``sim://?laser_log=PATH`` every span (and, at close, the unit's totals) is appended to
``PATH`` as one JSON line, so a process outside the daemon (``bench/soak_faults.py``) can check
the laser stayed off.  Times ``t_cut`` / ``t_end`` are the host's ``time.monotonic()`` (s), the
same clock in every process of the machine.

Line formats::

    {"kind": "span", "serial", "pid", "t_cut", "t_end", "end": "replug"|"close",
     "laser_on_us", "pulses", "state_at_cut", "laser_enabled_at_cut"}
    {"kind": "unit", "serial", "pid", "t_open", "t_close", "laser_on_us", "pulses"}
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil_sim.firmware import TriggerSink

__all__ = ["LaserWatch"]

log = logging.getLogger("hil_sim.laserwatch")


class LaserWatch(TriggerSink):
    """Forwards triggers to ``sink`` and accounts the laser's light against the plugged state.

    ``serial``: the unit's, for the log; ``log_path``: the JSON-lines file (None: in memory only).
    """

    def __init__(self, sink: TriggerSink, *, serial: str = "", log_path: str | Path | None = None) -> None:
        self.sink = sink
        self.serial = serial
        self.log_path = None if log_path is None else Path(log_path)
        self._lock = threading.Lock()
        self.t_open = time.monotonic()
        #: laser-on time (us) and pulses over the unit's life
        self.on_us = 0
        self.pulses = 0
        #: the open unplugged span (dict) or None; closed ones in :attr:`spans`
        self._span: dict[str, Any] | None = None
        self.spans: list[dict[str, Any]] = []
        self._closed = False

    # -- the trigger line ---------------------------------------------------------------------
    def trigger(
        self, tag: int, profile: np.ndarray | None, exposure_us: int, current_ma: int, t_us: int, mask: int
    ) -> None:
        if profile is not None and current_ma > 0 and exposure_us > 0 and bool(np.any(profile)):
            with self._lock:
                self.on_us += int(exposure_us)
                self.pulses += 1
                if self._span is not None:
                    self._span["laser_on_us"] += int(exposure_us)
                    self._span["pulses"] += 1
        self.sink.trigger(tag, profile, exposure_us, current_ma, t_us, mask)

    def sequence_end(self, t_us: int) -> None:
        self.sink.sequence_end(t_us)

    # -- plugged state ------------------------------------------------------------------------
    def cut(self, firmware: Any) -> None:
        """The unit vanished: call once the firmware has stopped (the unit's power is gone) and
        before the board and its port disappear."""
        state = getattr(firmware, "state", None)
        with self._lock:
            if self._span is not None:
                return
            self._span = {"kind": "span", "serial": self.serial, "pid": os.getpid(),
                          "t_cut": time.monotonic(), "t_end": None, "end": None,
                          "laser_on_us": 0, "pulses": 0,
                          "state_at_cut": getattr(state, "name", str(state)),
                          "laser_enabled_at_cut": bool(getattr(firmware, "laser_enabled", False))}

    def restore(self, end: str) -> None:
        """The unplugged span ends: ``end`` is ``"replug"`` or ``"close"``."""
        with self._lock:
            span, self._span = self._span, None
        if span is None:
            return
        span["t_end"] = time.monotonic()
        span["end"] = end
        self.spans.append(span)
        if span["laser_on_us"]:
            log.error("laser light while unit %s was unplugged: %d us in %d pulse(s)", self.serial,
                      span["laser_on_us"], span["pulses"])
        self._write(span)

    def close(self) -> None:
        """End an open span (``"close"``) and log the unit's totals; idempotent."""
        if self._closed:
            return
        self._closed = True
        self.restore("close")
        self._write({"kind": "unit", "serial": self.serial, "pid": os.getpid(), "t_open": self.t_open,
                     "t_close": time.monotonic(), "laser_on_us": self.on_us, "pulses": self.pulses})

    def _write(self, rec: dict[str, Any]) -> None:
        if self.log_path is None:
            return
        try:  # one write(2) of one line in append mode: lines of several units never interleave
            fd = os.open(self.log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            try:
                os.write(fd, (json.dumps(rec) + "\n").encode())
            finally:
                os.close(fd)
        except OSError as exc:
            log.warning("cannot append to the laser log %s: %s", self.log_path, exc)
