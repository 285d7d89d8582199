"""The viewer's side of the daemon: stream subscription, status polling and control requests.

Everything goes through the daemon's documented endpoints (:class:`scanner.client.ScannerClient`,
docs/stream.md); nothing here touches a device.  Each thread has its own client (clients are
not thread-safe).  What arrives is handed to ``sink(kind, payload)`` (payload: JSON text or a
binary packet, :mod:`scanner.viewer.packets`), which must not block (the server queues it per
browser, dropping the oldest).  The SUB socket's receive queue is bounded (ScannerClient: 8
messages) and the daemon's XPUB drops at its high-water mark, so a slow viewer loses previews
and clouds but never slows the daemon.

Decode maps (``maps`` packets) go out at most every ``maps_period_s``: a scan preview's maps
arriving sooner wait (newest only) and are packed when their turn comes, so maps the page
would never see cost nothing.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from scanner.client import ClientKeys, ScannerClient
from scanner.errors import ParameterError, ProtocolError, ScannerError
from scanner.stream import CloudMessage, PreviewMessage, decode_message
from scanner.viewer.packets import (
    MAPS_PERIOD_S,
    cloud_packet,
    has_maps,
    json_text,
    maps_packet,
    preview_packet,
)

__all__ = ["PAGE_COMMANDS", "Bridge"]

log = logging.getLogger("scanner.viewer")

#: control commands the page may send (``shutdown`` is the daemon operator's, not a page's)
PAGE_COMMANDS = frozenset({"ping", "status", "scan", "stop", "get_calibration", "get_params",
                           "set_params", "selftest", "device_status", "calibrate",
                           "write_calibration"})

#: how long the page's long commands may take (s); others get the client's default
_TIMEOUTS_S = {"selftest": 600.0, "calibrate": 1800.0, "write_calibration": 60.0, "device_status": 30.0,
               "set_params": 30.0}

Sink = Callable[[str, "str | bytes"], None]


def _error(exc: BaseException) -> dict[str, Any]:
    if isinstance(exc, ScannerError):
        return {"code": exc.code, "message": exc.message}
    return {"code": "internal", "message": f"{type(exc).__name__}: {exc}"}


class Bridge:
    """Feeds ``sink`` from the daemon at ``control`` (stream endpoint asked from it if None).

    ``status_period_s``: how often ``status`` is polled (s); ``health_period_s``: how often the
    device's own figures (``device_status``, answered between scans) are asked for (s);
    ``maps_period_s``: the least time between two ``maps`` packets (s).
    """

    def __init__(self, control: str, stream: str | None, sink: Sink, *, keys: ClientKeys | None = None,
                 status_period_s: float = 0.5, health_period_s: float = 2.0,
                 maps_period_s: float = MAPS_PERIOD_S) -> None:
        self.control = control
        self.stream = stream
        self.keys = keys
        self.sink = sink
        self.status_period_s = status_period_s
        self.health_period_s = health_period_s
        self.maps_period_s = maps_period_s
        #: the newest scan preview whose maps wait for their turn, and when maps last went out
        self._maps_waiting: PreviewMessage | None = None
        self._maps_sent = -1e9
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._local = threading.local()
        self._clients: list[ScannerClient] = []
        self._lock = threading.Lock()
        #: counts of what came from the stream, and scan ids missing between clouds
        self.received: dict[str, int] = {"cloud": 0, "preview": 0, "event": 0}
        self.dropped = 0
        self._last_scan: dict[str, int] = {}
        #: CPU seconds (this thread's, time.thread_time) the stream thread spent per step:
        #: ``decode`` (stream messages), ``cloud`` / ``preview`` / ``maps`` (packing them for
        #: the page); bench/bench_viewer.py prints them
        self.cpu_s: dict[str, float] = {"decode": 0.0, "cloud": 0.0, "preview": 0.0, "maps": 0.0}

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> Bridge:
        for name, fn in (("stream", self._stream_loop), ("status", self._status_loop),
                         ("health", self._health_loop)):
            t = threading.Thread(target=fn, name=f"viewer-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        with self._lock:
            for c in self._clients:
                c.close()
            self._clients.clear()

    def _new_client(self, timeout_s: float = 5.0) -> ScannerClient:
        c = ScannerClient(self.control, self.stream, keys=self.keys, timeout_s=timeout_s)
        with self._lock:
            self._clients.append(c)
        return c

    def client(self) -> ScannerClient:
        """This thread's control client (made on first use)."""
        c = getattr(self._local, "client", None)
        if c is None:
            c = self._local.client = self._new_client()
        return c

    # -- page requests (run on the server's worker threads) ---------------------------------------
    def request(self, cmd: str, args: dict[str, Any]) -> dict[str, Any]:
        """``{"ok": True, "result"}`` or ``{"ok": False, "error": {code, message}}``: the daemon's words."""
        if cmd not in PAGE_COMMANDS:
            return {"ok": False, "error": {"code": "bad_request",
                                           "message": f"the viewer does not forward {cmd[:40]!r}"}}
        try:
            timeout = _TIMEOUTS_S.get(cmd)
            return {"ok": True, "result": self.client().request(cmd, args, timeout_s=timeout)}
        except Exception as exc:
            return {"ok": False, "error": _error(exc)}

    def record(self, folder: str, count: int, scan: bool) -> dict[str, Any]:
        """Save ``count`` clouds to ``folder`` (``scanner record``'s layout), asking for them if ``scan``."""
        from scanner.commands.record import record

        try:
            if not folder or not isinstance(folder, str):
                raise ParameterError("record needs a folder")
            if not isinstance(count, int) or isinstance(count, bool) or not 1 <= count <= 10000:
                raise ParameterError(f"record count = {count!r} is outside [1, 10000]")
            res = record(self.client(), Path(folder).expanduser(), count=count, duration_s=None,
                         request="count" if scan else None, quiet=True)
            return {"ok": True, "result": res}
        except Exception as exc:
            return {"ok": False, "error": _error(exc)}

    # -- the stream -----------------------------------------------------------------------------
    def _stream_loop(self) -> None:
        client = self._new_client()
        while not self._stop.is_set():
            try:
                # the daemon's display clouds (topic view: every k-th point, at most what the
                # canvas draws), not its full clouds: a seventh of a 200 000-point cloud's bytes
                sub = client.subscribe(clouds=False, view=True, events=True, preview=True,
                                       ready_timeout_s=3.0)
            except Exception as exc:
                self.sink("link:stream", json_text({"type": "link", "ok": False, "where": "stream",
                                             "error": _error(exc)}))
                self._stop.wait(1.0)
                continue
            self.sink("link:stream", json_text({"type": "link", "ok": True, "where": "stream"}))
            try:
                self._pump(sub.sock, sub.pending)
            finally:
                sub.close()

    def _pump(self, sock: Any, pending: Any) -> None:
        while not self._stop.is_set():
            wait_ms = 250
            if self._maps_waiting is not None:
                due_s = self._maps_sent + self.maps_period_s - time.monotonic()
                if due_s <= 0:
                    self._send_maps()
                    continue
                wait_ms = max(1, min(wait_ms, int(due_s * 1000) + 1))
            if pending:
                raw = pending.popleft()
            elif sock.poll(wait_ms):
                raw = sock.recv_multipart(copy=False)
            else:
                continue
            try:
                t0 = time.thread_time()
                kind, msg = decode_message(raw)
                self.cpu_s["decode"] += time.thread_time() - t0
                self._forward(kind, msg)
            except ProtocolError as exc:
                log.warning("skipping an undecodable stream message: %s", exc)
            except Exception:
                log.exception("cannot forward a stream message")

    def _forward(self, kind: str, msg: Any) -> None:
        if kind in ("cloud", "view") and isinstance(msg, CloudMessage):
            self.received["cloud"] += 1
            session = str(msg.header.get("session", ""))
            last = self._last_scan.get(session)
            if last is not None and msg.scan_id > last + 1:
                self.dropped += msg.scan_id - last - 1
            self._last_scan[session] = max(msg.scan_id, last or 0)
            t0 = time.thread_time()
            packet = cloud_packet(msg)
            self.cpu_s["cloud"] += time.thread_time() - t0
            self.sink("cloud", packet)
        elif kind == "preview" and isinstance(msg, PreviewMessage):
            self.received["preview"] += 1
            t0 = time.thread_time()
            camera = preview_packet(msg)
            self.cpu_s["preview"] += time.thread_time() - t0
            if camera is not None:
                self.sink("preview", camera)
            if has_maps(msg):
                self._maps_waiting = msg
                if time.monotonic() - self._maps_sent >= self.maps_period_s:
                    self._send_maps()
        elif kind == "event" and msg.get("type") != "hello":
            self.received["event"] += 1
            self.sink("event", json_text({"type": "event", "event": msg}))

    def _send_maps(self) -> None:
        msg, self._maps_waiting = self._maps_waiting, None
        self._maps_sent = time.monotonic()
        if msg is not None:
            try:
                t0 = time.thread_time()
                packet = maps_packet(msg)
                self.cpu_s["maps"] += time.thread_time() - t0
                self.sink("maps", packet)
            except Exception:
                log.exception("cannot pack a scan preview's decode maps")

    # -- polling --------------------------------------------------------------------------------
    def _status_loop(self) -> None:
        client = self._new_client(timeout_s=3.0)
        while not self._stop.is_set():
            try:
                st = client.status()
                self.sink("status", json_text({"type": "status", "status": st, "viewer": {
                    "received": dict(self.received), "dropped": self.dropped}}))
            except Exception as exc:
                self.sink("link:control", json_text({"type": "link", "ok": False, "where": "control",
                                             "error": _error(exc)}))
            self._stop.wait(self.status_period_s)

    def _health_loop(self) -> None:
        client = self._new_client(timeout_s=30.0)
        while not self._stop.is_set():
            try:
                h = client.request("device_status")
                self.sink("health", json_text({"type": "health", "ok": True, "health": h,
                                               "time": time.time()}))
            except Exception as exc:
                self.sink("health", json_text({"type": "health", "ok": False, "error": _error(exc)}))
            self._stop.wait(self.health_period_s)
