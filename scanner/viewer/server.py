"""The viewer's web server: the page (static files of this package) and one WebSocket per tab.

aiohttp serves HTTP and WebSockets from one asyncio loop on its own thread.  The daemon side
(:class:`scanner.viewer.bridge.Bridge`) runs on plain threads and hands every message to the
:class:`Hub` with ``call_soon_threadsafe``, which never blocks.  Each browser gets a
:class:`Channel`: events and replies in a bounded queue (oldest dropped first), clouds,
previews and status as "latest only" slots, so a slow or stalled tab sees fewer frames while
the daemon, the bridge and the other tabs go on at full rate.

Loopback by default.  On any other address the page needs a token (``?token=...`` once, then
a cookie, as Jupyter does) and the daemon must be reached with CURVE keys.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import hmac
import ipaddress
import json
import logging
import secrets
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from scanner.client import ClientKeys
from scanner.errors import ParameterError, ScannerError
from scanner.viewer.bridge import Bridge
from scanner.viewer.packets import json_text

__all__ = ["LATEST_ONLY", "MAX_UNACKED", "Channel", "Hub", "ViewerServer", "is_loopback"]

log = logging.getLogger("scanner.viewer")

STATIC = Path(__file__).with_name("static")
#: message kinds of which a browser only needs the newest
LATEST_ONLY = frozenset({"cloud", "preview", "maps", "status", "health", "link:stream", "link:control"})
_COOKIE = "scanner_viewer_token"


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


#: binary packets (clouds, previews) a page may have received and not yet acknowledged
MAX_UNACKED = 2


class Channel:
    """What one browser is still to be sent (see module docstring); runs on the loop thread.

    Flow control: a browser reads its socket eagerly and queues what it has not yet handled
    inside itself, so newest-only slots on the server alone would let a busy page fall seconds
    behind.  The page acknowledges each binary packet once it has drawn it (``{"op": "ack"}``)
    and the channel holds further binary packets (only the newest of each kind) while
    :data:`MAX_UNACKED` are unacknowledged; text (events, replies, status) is not held.
    """

    def __init__(self, ws: web.WebSocketResponse, max_queued: int = 256) -> None:
        self.ws = ws
        #: binary packets sent and not yet acknowledged by the page
        self.unacked = 0
        self.queue: collections.deque[str | bytes] = collections.deque(maxlen=max_queued)
        self.latest: dict[str, str | bytes] = {}
        self.wake = asyncio.Event()
        #: messages this browser never got (queue overflow or a newer "latest" replacing one)
        self.dropped = 0
        self.sent = 0

    def put(self, kind: str, payload: str | bytes) -> None:
        if kind in LATEST_ONLY:
            if kind in self.latest:
                self.dropped += 1
            self.latest[kind] = payload
        else:
            if len(self.queue) == self.queue.maxlen:
                self.dropped += 1
            self.queue.append(payload)
        self.wake.set()

    def ack(self, n: int = 1) -> None:
        """The page has handled ``n`` binary packets (it acknowledges a frame's worth at once)."""
        self.unacked = max(0, self.unacked - n)
        self.wake.set()

    async def pump(self) -> None:
        """Send until the socket closes; one message at a time, newest state last."""
        while not self.ws.closed:
            await self.wake.wait()
            self.wake.clear()
            while not self.ws.closed:
                if self.queue:
                    item = self.queue.popleft()
                else:
                    kind = next((k for k, v in self.latest.items()
                                 if not isinstance(v, bytes) or self.unacked < MAX_UNACKED), None)
                    if kind is None:
                        break
                    item = self.latest.pop(kind)
                try:
                    if isinstance(item, bytes):
                        self.unacked += 1
                        await self.ws.send_bytes(item)
                    else:
                        await self.ws.send_str(item)
                    self.sent += 1
                except (ConnectionError, RuntimeError):
                    return


class Hub:
    """The browsers and the last of everything (a new tab starts from it); loop thread only."""

    def __init__(self) -> None:
        self.channels: set[Channel] = set()
        self.last: dict[str, str | bytes] = {}
        self.events: collections.deque[str | bytes] = collections.deque(maxlen=200)

    def publish(self, kind: str, payload: str | bytes) -> None:
        if kind in LATEST_ONLY:
            self.last[kind] = payload
        elif kind == "event":
            self.events.append(payload)
        for ch in self.channels:
            ch.put(kind, payload)

    def join(self, ch: Channel) -> None:
        for ev in self.events:
            ch.put("event", ev)
        for kind, payload in self.last.items():
            ch.put(kind, payload)
        self.channels.add(ch)


class ViewerServer:
    """Serves the page on ``http://host:port`` for the daemon at ``control`` (and ``stream``).

    ``port=0`` picks a free port (:attr:`port` says which).  ``token``: the page's token
    (generated when binding beyond loopback; None on loopback = no token).  ``keys``: CURVE
    keys towards the daemon, required beyond loopback unless ``daemon_is_local`` (the daemon
    runs in-process on private ipc:// endpoints).
    """

    def __init__(self, control: str, stream: str | None = None, *, host: str = "127.0.0.1", port: int = 8080,
                 keys: ClientKeys | None = None, token: str | None = None,
                 daemon_is_local: bool = False) -> None:
        if not is_loopback(host):
            if keys is None and not daemon_is_local:
                raise ParameterError(f"serving the viewer on {host} (beyond loopback) needs CURVE keys "
                                     "towards the daemon (--key CLIENT.key_secret --server-key SERVER.key)")
            token = token or secrets.token_urlsafe(24)
        self.host = host
        self.port = int(port)
        self.token = token
        self.hub = Hub()
        self.bridge = Bridge(control, stream, self._from_thread, keys=keys)
        self.pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="viewer-request")
        self.loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stopped: asyncio.Event | None = None
        #: self-test reports the daemon returned (run id -> HTML), the newest few, served at
        #: /report/<run id> (the page's link); the daemon's file system is never read
        self.reports: collections.OrderedDict[str, str] = collections.OrderedDict()
        self.max_reports = 8

    @property
    def url(self) -> str:
        """The page's address (with the token, when one is needed)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> ViewerServer:
        """Serve in a background thread; returns once the port is bound."""
        self._thread = threading.Thread(target=self._run, name="viewer-http", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise ScannerError(f"viewer did not start within {timeout_s} s")
        if self._error is not None:
            raise self._error
        self.bridge.start()
        return self

    def stop(self) -> None:
        self.bridge.stop()
        if self.loop is not None and self._stopped is not None:
            self.loop.call_soon_threadsafe(self._stopped.set)
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        self.pool.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> ViewerServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self.loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/report/{run_id}", self._report)
        app.router.add_static("/static/", STATIC, follow_symlinks=False)
        self._runner = web.AppRunner(app, access_log=None)
        try:
            await self._runner.setup()
            site = web.TCPSite(self._runner, self.host, self.port)
            await site.start()
            sock = site._server.sockets[0]  # type: ignore[union-attr]
            self.port = int(sock.getsockname()[1])
        except OSError as exc:
            why = exc.strerror or exc
            self._error = ScannerError(f"viewer cannot listen on {self.host}:{self.port}: {why}", code="bind")
            self._ready.set()
            await self._runner.cleanup()
            return
        log.info("viewer on %s", self.url)
        self._ready.set()
        await self._stopped.wait()
        for ch in list(self.hub.channels):
            await ch.ws.close()
        await self._runner.cleanup()

    def _from_thread(self, kind: str, payload: str | bytes) -> None:
        loop = self.loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self.hub.publish, kind, payload)

    # -- HTTP -----------------------------------------------------------------------------------
    @web.middleware
    async def _guard(self, request: web.Request, handler: Any) -> web.StreamResponse:
        if self.token is not None:
            given = request.query.get("token") or request.cookies.get(_COOKIE) or ""
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return web.Response(status=403, text="scanner viewer: token missing or wrong; open the "
                                    "address that 'scanner viewer' printed (with ?token=...)\n")
        resp = await handler(request)
        resp.headers.setdefault("Content-Security-Policy", ("default-src 'self'; connect-src 'self'; "
                                                   "img-src 'self' data: blob:; style-src 'self'"))
        resp.headers["Cache-Control"] = "no-store"
        if self.token is not None and request.query.get("token"):
            resp.set_cookie(_COOKIE, self.token, httponly=True, samesite="Strict")
        return resp

    def keep_report(self, result: Any) -> None:
        """Move a ``selftest`` result's ``report_html`` into :attr:`reports`; the result gets
        ``report_url`` (this server's address of it) instead."""
        if not isinstance(result, dict) or not isinstance(result.get("report_html"), str):
            return
        run_id = str(result.get("run_id") or secrets.token_hex(8))
        run_id = "".join(c for c in run_id if c.isalnum() or c == "-")[:64] or secrets.token_hex(8)
        self.reports[run_id] = result.pop("report_html")
        self.reports.move_to_end(run_id)
        while len(self.reports) > self.max_reports:
            self.reports.popitem(last=False)
        result["report_url"] = f"/report/{run_id}"

    async def _report(self, request: web.Request) -> web.StreamResponse:
        text = self.reports.get(request.match_info["run_id"])
        if text is None:
            return web.Response(status=404, text="no such self-test report (the viewer keeps the last "
                                f"{self.max_reports})\n")
        resp = web.Response(text=text, content_type="text/html")
        # the report is the daemon's page: inline styles and inlined figures, no script
        resp.headers["Content-Security-Policy"] = ("default-src 'none'; img-src data:; "
                                                   "style-src 'unsafe-inline'")
        return resp

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html")

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        # no permessage-deflate: compressing megabytes of float32 per cloud costs more CPU than loopback saves
        ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=1 << 20, compress=False)
        await ws.prepare(request)
        ch = Channel(ws)
        ch.put("hello", json_text({"type": "hello", "control": self.bridge.control}))
        self.hub.join(ch)
        pump = asyncio.create_task(ch.pump())
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._page_message(ch, msg.data)
                elif msg.type == WSMsgType.ERROR:
                    break
        finally:
            self.hub.channels.discard(ch)
            ch.wake.set()
            pump.cancel()
        return ws

    def _page_message(self, ch: Channel, text: str) -> None:
        try:
            m = json.loads(text)
            op, rid = m["op"], m.get("rid")
        except (ValueError, KeyError, TypeError):
            ch.put("reply", json_text({"type": "reply", "rid": None, "ok": False, "error": {
                "code": "bad_request", "message": "page message is not {op, rid, ...} JSON"}}))
            return
        if op == "ack":
            n = m.get("n", 1)
            ch.ack(n if isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= 1000 else 1)
            return
        if op == "request" and isinstance(m.get("cmd"), str) and isinstance(m.get("args", {}), dict):
            fut = self.pool.submit(self.bridge.request, m["cmd"], m.get("args") or {})
        elif op == "record":
            fut = self.pool.submit(self.bridge.record, m.get("folder"), m.get("count", 1),
                                   bool(m.get("scan", True)))
        else:
            ch.put("reply", json_text({"type": "reply", "rid": rid, "ok": False, "error": {
                "code": "bad_request", "message": f"unknown page operation {str(op)[:40]!r}"}}))
            return
        loop = self.loop
        assert loop is not None

        def done(f: Any) -> None:
            res = f.result() if not f.cancelled() else {"ok": False, "error": {"code": "cancelled",
                                                                               "message": "viewer stopping"}}
            if m.get("cmd") == "selftest" and res.get("ok"):
                loop.call_soon_threadsafe(self._reply_with_report, ch, rid, op, res)
                return
            text = json_text({"type": "reply", "rid": rid, "op": op, "cmd": m.get("cmd"), **res})
            loop.call_soon_threadsafe(ch.put, "reply", text)

        fut.add_done_callback(done)

    def _reply_with_report(self, ch: Channel, rid: Any, op: str, res: dict[str, Any]) -> None:
        """(loop thread) keep the self-test's report, then reply with its link."""
        self.keep_report(res.get("result"))
        ch.put("reply", json_text({"type": "reply", "rid": rid, "op": op, "cmd": "selftest", **res}))
