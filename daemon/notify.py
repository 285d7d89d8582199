"""systemd notification without systemd's Python bindings.

``sd_notify`` is one datagram (``KEY=VALUE`` lines) to the AF_UNIX socket named by
``$NOTIFY_SOCKET``; a leading ``@`` names an abstract socket (first byte NUL).  The
:class:`Watchdog` pings ``WATCHDOG=1`` every half ``$WATCHDOG_USEC`` but only while a health
callback says the capture loop is alive, so a hung loop gets the daemon restarted.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from collections.abc import Callable

__all__ = ["Watchdog", "sd_notify", "watchdog_interval_s"]

log = logging.getLogger("scanner.daemon.notify")


def sd_notify(state: str, *, env: dict[str, str] | None = None) -> bool:
    """Send ``state`` (e.g. ``"READY=1\\nSTATUS=idle"``); False when not run by systemd."""
    addr = (env if env is not None else os.environ).get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(addr)
            s.sendall(state.encode("utf-8"))
        return True
    except OSError as exc:
        log.warning("sd_notify to %r failed: %s", addr, exc)
        return False


def watchdog_interval_s(env: dict[str, str] | None = None) -> float | None:
    """Half of ``$WATCHDOG_USEC`` in seconds, or None if the watchdog is off (or not ours)."""
    e = env if env is not None else os.environ
    usec = e.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = e.get("WATCHDOG_PID")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    try:
        v = int(usec)
    except ValueError:
        return None
    return v / 2e6 if v > 0 else None


class Watchdog:
    """Pings ``WATCHDOG=1`` at ``interval_s`` while ``healthy()`` is true (its own thread)."""

    def __init__(self, healthy: Callable[[], bool], interval_s: float | None = None,
                 env: dict[str, str] | None = None) -> None:
        self.healthy = healthy
        self.env = env
        self.interval_s = interval_s if interval_s is not None else watchdog_interval_s(env)
        self.pings = 0
        self.skipped = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if not self.interval_s:
            return
        self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        assert self.interval_s
        while not self._stop.wait(self.interval_s):
            try:
                ok = bool(self.healthy())
            except Exception:
                log.exception("watchdog health check raised")
                ok = False
            if ok:
                sd_notify("WATCHDOG=1", env=self.env)
                self.pings += 1
            else:
                self.skipped += 1
                log.warning("capture loop unhealthy: watchdog not pinged")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
