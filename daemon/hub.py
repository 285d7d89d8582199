"""The stream hub: one endpoint re-publishing the clouds and events of several daemons.

Consumers on other hosts subscribe to the hub instead of to each scanner board, so a board
serves one subscriber (the hub) however many consumers there are.  The hub is a SUB -> XPUB
forwarder with topic rewriting (a plain XSUB/XPUB proxy cannot rename topics):

* one SUB socket per upstream daemon, subscribed to ``cloud`` and ``event`` (and ``frames``
  with ``forward_frames``); ``RCVHWM`` a few dozen messages;
* one XPUB socket bound to the hub's stream endpoint; each message goes out under the topic
  ``KIND/SERIAL/`` (:func:`scanner.stream.hub_topic`, docs/stream.md), its other frames
  forwarded untouched and without a copy;
* ``SNDHWM`` a few messages per subscriber, sends never block: a consumer that stops reading
  loses messages at its own queue (XPUB drops there) while the others and the hub go on.

The serial of a message: configured per upstream (``SERIAL=ENDPOINT``), else the cloud or
frames header's ``device_serial``; an event takes the upstream's configured serial, else the
last serial seen in its clouds, else ``upstreamN`` (N its index) until a cloud has arrived.

A daemon's ``hello`` events are not forwarded (they answer the hub's own subscription and mark
the upstream ready); the hub answers each downstream subscription that can see them with its
own ``hello`` event under ``event/hub/``, listing the upstreams.  Loss between a daemon and the
hub is counted from gaps in each session's ``scan_id``; loss at a slow consumer's queue is seen
by the consumer (gaps in ``scan_id`` per serial).  CURVE on both sides: the upstream SUB sockets
are CURVE clients (:class:`scanner.client.ClientKeys`), the XPUB a CURVE server with a ZAP
allow-list (:class:`daemon.auth.CurveServer`).
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass, field
from typing import Any

import zmq

from daemon.auth import CurveServer
from daemon.publisher import bind_or_raise
from scanner.client import ClientKeys
from scanner.errors import ParameterError
from scanner.stream import TOPIC_CLOUD, TOPIC_EVENT, TOPIC_FRAMES, encode_event, hub_topic

__all__ = ["HUB_SERIAL", "StreamHub", "Upstream", "parse_upstream"]

log = logging.getLogger("scanner.daemon.hub")

#: the "serial" under which the hub publishes its own events (``event/hub/``)
HUB_SERIAL = "hub"

_KINDS = (TOPIC_CLOUD, TOPIC_EVENT, TOPIC_FRAMES)


@dataclass
class Upstream:
    """One daemon's stream: its endpoint, the serial configured for it and what came from it."""

    endpoint: str
    serial: str | None = None
    index: int = 0
    #: the daemon's hello arrived: the hub's subscription is active there
    ready: bool = False
    learned_serial: str | None = None
    received: dict[str, int] = field(default_factory=lambda: {"cloud": 0, "event": 0, "frames": 0})
    #: clouds the daemon published that never reached the hub (gaps in scan_id per session)
    missed_clouds: int = 0
    bad: int = 0
    _last_scan: dict[str, int] = field(default_factory=dict)

    def event_serial(self) -> str:
        return self.serial or self.learned_serial or f"upstream{self.index}"

    def to_dict(self) -> dict[str, Any]:
        return {"endpoint": self.endpoint, "serial": self.serial or self.learned_serial, "ready": self.ready,
                "received": dict(self.received), "missed_clouds": self.missed_clouds, "bad": self.bad}


def parse_upstream(spec: str, index: int = 0) -> Upstream:
    """``ENDPOINT`` or ``SERIAL=ENDPOINT`` (e.g. ``SN0042=tcp://board1:5561``)."""
    serial, sep, endpoint = spec.partition("=")
    if not sep:
        serial, endpoint = "", spec
    if "://" not in endpoint:
        raise ParameterError(f"--upstream {spec!r}: expected [SERIAL=]ENDPOINT such as tcp://host:5561")
    if sep and (not serial or "/" in serial):
        raise ParameterError(f"--upstream {spec!r}: the serial must be non-empty and hold no '/'")
    return Upstream(endpoint=endpoint, serial=serial or None, index=index)


class StreamHub:
    """Forward ``upstreams`` to one XPUB at ``stream``; :meth:`start`, :meth:`stats`, :meth:`stop`.

    ``sndhwm``: messages queued per downstream subscriber before it loses messages;
    ``rcvhwm``: messages queued per upstream before the daemon's own queue fills;
    ``curve_server``: CURVE (and ZAP allow-list) on the hub's stream; ``upstream_keys``: the
    hub's client keys for daemons that run CURVE (one key pair for all upstreams).
    """

    def __init__(self, upstreams: list[Upstream | str], stream: str, *, sndhwm: int = 8, rcvhwm: int = 32,
                 forward_frames: bool = False, curve_server: CurveServer | None = None,
                 upstream_keys: ClientKeys | None = None, ctx: zmq.Context[Any] | None = None) -> None:
        if not upstreams:
            raise ParameterError("the hub needs at least one --upstream")
        self.upstreams = [u if isinstance(u, Upstream) else parse_upstream(u, i)
                          for i, u in enumerate(upstreams)]
        for i, u in enumerate(self.upstreams):
            u.index = i
        if sndhwm < 1 or rcvhwm < 1:
            raise ParameterError(f"high-water marks must be >= 1 message (sndhwm {sndhwm}, rcvhwm {rcvhwm})")
        self.stream = stream
        self.sndhwm = int(sndhwm)
        self.rcvhwm = int(rcvhwm)
        self.forward_frames = bool(forward_frames)
        self.curve_server = curve_server
        self.upstream_keys = upstream_keys
        self._own_ctx = ctx is None
        self.ctx = ctx if ctx is not None else zmq.Context()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subs: list[zmq.Socket[Any]] = []
        self._xpub: zmq.Socket[Any] | None = None
        self.bound_endpoint = ""
        self.forwarded = 0
        self.subscriptions = 0
        self.unsubscriptions = 0
        self.errors = 0

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> StreamHub:
        try:
            if self.curve_server is not None:
                self.curve_server.start(self.ctx)
            x = self.ctx.socket(zmq.XPUB)
            self._xpub = x
            x.linger = 0
            x.sndhwm = self.sndhwm
            x.setsockopt(zmq.XPUB_VERBOSE, 1)  # see every subscription (each gets a hello)
            if self.curve_server is not None:
                self.curve_server.apply(x)
            bind_or_raise(x, self.stream, "hub stream")
            self.bound_endpoint = x.getsockopt_string(zmq.LAST_ENDPOINT)
            for u in self.upstreams:
                s = self.ctx.socket(zmq.SUB)
                self._subs.append(s)
                s.linger = 0
                s.rcvhwm = self.rcvhwm
                s.reconnect_ivl = 100
                s.reconnect_ivl_max = 2000
                if self.upstream_keys is not None:
                    self.upstream_keys.apply(s)
                for t in (TOPIC_CLOUD, *((TOPIC_FRAMES,) if self.forward_frames else ()), TOPIC_EVENT):
                    s.setsockopt(zmq.SUBSCRIBE, t)
                try:
                    s.connect(u.endpoint)
                except zmq.ZMQError as exc:
                    raise ParameterError(f"--upstream {u.endpoint}: {exc.strerror}") from exc
        except BaseException:
            self._close_sockets()
            raise
        self._thread = threading.Thread(target=self._run, name="stream-hub", daemon=True)
        self._thread.start()
        log.info("hub on %s forwarding %d upstream(s): %s", self.bound_endpoint, len(self.upstreams),
                 ", ".join(u.endpoint for u in self.upstreams))
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close_sockets()
        if self.curve_server is not None:
            self.curve_server.stop()
        if self._own_ctx:
            self.ctx.term()

    def __enter__(self) -> StreamHub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _close_sockets(self) -> None:
        for s in self._subs:
            s.close(linger=0)
        self._subs = []
        if self._xpub is not None:
            self._xpub.close(linger=0)
            self._xpub = None

    def stats(self) -> dict[str, Any]:
        """Counters (read without a lock: each is written by the hub thread only)."""
        return {"stream_endpoint": self.bound_endpoint, "forwarded": self.forwarded,
                "subscriptions": self.subscriptions, "unsubscriptions": self.unsubscriptions,
                "errors": self.errors, "upstreams": [u.to_dict() for u in self.upstreams]}

    # -- the forwarding thread -----------------------------------------------------------------
    def _run(self) -> None:
        assert self._xpub is not None
        xpub = self._xpub
        poller = zmq.Poller()
        poller.register(xpub, zmq.POLLIN)
        by_sock = {}
        for s, u in zip(self._subs, self.upstreams, strict=True):
            poller.register(s, zmq.POLLIN)
            by_sock[s] = u
        while not self._stop.is_set():
            try:
                ready = dict(poller.poll(100))
                if xpub in ready:
                    for _ in range(64):
                        try:
                            self._subscription(xpub.recv(zmq.NOBLOCK))
                        except zmq.Again:
                            break
                for s, u in by_sock.items():
                    if s not in ready:
                        continue
                    for _ in range(16):  # a burst per upstream, then the others get their turn
                        try:
                            frames = s.recv_multipart(zmq.NOBLOCK, copy=False)
                        except zmq.Again:
                            break
                        self._forward(u, frames)
            except zmq.ContextTerminated:
                break
            except Exception:  # never die silently: log, count and keep forwarding
                self.errors += 1
                log.exception("stream hub error (continuing)")

    def _forward(self, u: Upstream, frames: list[Any]) -> None:
        kind = frames[0].bytes if frames else b""
        if kind not in _KINDS or len(frames) < 2:
            u.bad += 1
            log.warning("upstream %s: message with topic %r dropped", u.endpoint, kind[:32])
            return
        if kind == TOPIC_EVENT:
            serial = u.event_serial()
            if b'"hello"' in frames[1].bytes:
                try:
                    if json.loads(frames[1].bytes).get("type") == "hello":
                        if not u.ready:
                            log.info("upstream %s ready", u.endpoint)
                        u.ready = True
                        return
                except ValueError:
                    pass
        else:
            try:
                header = json.loads(frames[1].bytes)
            except ValueError:
                u.bad += 1
                log.warning("upstream %s: %s message with an unreadable header dropped", u.endpoint,
                            kind.decode())
                return
            serial = u.serial or str(header.get("device_serial") or "") or u.event_serial()
            if not u.serial and header.get("device_serial"):
                u.learned_serial = str(header["device_serial"])
            if kind == TOPIC_CLOUD:
                self._count_gap(u, header)
        u.received[kind.decode()] += 1
        self._send([hub_topic(kind, serial), *frames[1:]])

    @staticmethod
    def _count_gap(u: Upstream, header: dict[str, Any]) -> None:
        scan, session = header.get("scan_id"), str(header.get("session"))
        if not isinstance(scan, int):
            return
        last = u._last_scan.get(session)
        if last is not None and scan > last + 1:
            u.missed_clouds += scan - last - 1
        if last is None or scan > last:
            u._last_scan[session] = scan

    def _send(self, frames: list[Any]) -> None:
        assert self._xpub is not None
        try:
            # XPUB drops at a subscriber's high-water mark instead of blocking: never stalls
            self._xpub.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
            self.forwarded += 1
        except zmq.Again:  # only with XPUB_NODROP, which the hub does not set
            pass

    def _subscription(self, msg: bytes) -> None:
        if not msg or msg[0] not in (0, 1):
            return
        topic = msg[1:]
        if msg[0] == 0:
            self.unsubscriptions += 1
            return
        self.subscriptions += 1
        own = hub_topic(TOPIC_EVENT, HUB_SERIAL)
        if own.startswith(topic):
            frames = encode_event("hello", topic=topic.decode("utf-8", "replace"), hub=True,
                                  upstreams=[{"endpoint": u.endpoint, "serial": u.serial or u.learned_serial,
                                              "ready": u.ready} for u in self.upstreams])
            self._send([own, *frames[1:]])
