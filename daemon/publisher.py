"""The stream publisher: one thread owns the XPUB socket; other threads hand it messages.

ZeroMQ sockets are not thread-safe, so every producing thread gets its own ``inproc`` PUSH
socket (made on first use) and the publisher thread forwards what its PULL socket receives to
the XPUB socket, frame objects and all (no copy of the array payloads).  XPUB instead of PUB
lets the daemon see subscriptions arrive: it answers each with a ``hello`` event, which a
client waits for before it asks for a scan (ZeroMQ's "slow joiner": messages published before
a subscription has reached the publisher are lost).

Slow consumers: ``SNDHWM`` is a few messages, so a subscriber that stops reading loses clouds
(XPUB drops at the high-water mark; never ZMQ_CONFLATE for multipart) while the daemon's memory
stays bounded.  Each subscriber has its own queue, so the others are not affected.
"""

from __future__ import annotations

import errno
import itertools
import logging
import threading
from collections.abc import Callable
from typing import Any

import zmq

from scanner.errors import ScannerError
from scanner.stream import TOPIC_EVENT, encode_event

__all__ = ["BindError", "Publisher", "bind_or_raise"]

log = logging.getLogger("scanner.daemon.publisher")

_ids = itertools.count(1)


class BindError(ScannerError):
    """A daemon socket could not bind its endpoint (``errno``: the OS / libzmq error number)."""

    code = "bind_failed"
    exit_status = 15

    def __init__(self, message: str, *, errno: int = 0) -> None:
        super().__init__(message)
        self.errno = errno


def bind_or_raise(sock: zmq.Socket[Any], endpoint: str, role: str) -> None:
    """``sock.bind(endpoint)``; a failure becomes a :class:`BindError` naming both and the reason."""
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        hint = {errno.EADDRINUSE: " (another process, or another daemon, holds it)",
                errno.EADDRNOTAVAIL: " (no such local address on this host)",
                errno.EACCES: " (permission denied: a privileged port or a protected folder)"}
        raise BindError(f"cannot bind the {role} endpoint {endpoint}: {exc.strerror}"
                        f"{hint.get(exc.errno, '')}", errno=exc.errno or 0) from exc


class Publisher:
    """Owns the stream socket; :meth:`send` is safe from any thread."""

    def __init__(self, ctx: zmq.Context[Any], endpoint: str, *, sndhwm: int = 8,
                 secure: Callable[[zmq.Socket[Any]], None] | None = None, session: str | None = None) -> None:
        self.ctx = ctx
        self.endpoint = endpoint
        #: the daemon session named in ``hello`` events (docs/stream.md)
        self.session = session
        self._inproc = f"inproc://scanner-daemon-publisher-{id(self)}-{next(_ids)}"
        self._pull = ctx.socket(zmq.PULL)
        self._pull.linger = 0
        self._pull.rcvhwm = 256
        self._xpub = ctx.socket(zmq.XPUB)
        self._xpub.linger = 0
        try:
            self._pull.bind(self._inproc)
            self._xpub.sndhwm = int(sndhwm)
            self._xpub.setsockopt(zmq.XPUB_VERBOSE, 1)
            if secure is not None:
                secure(self._xpub)
            bind_or_raise(self._xpub, endpoint, "stream")
        except BaseException:
            # an open socket would make the context's termination block for ever
            self._pull.close(linger=0)
            self._xpub.close(linger=0)
            raise
        self.bound_endpoint = self._xpub.getsockopt_string(zmq.LAST_ENDPOINT)
        self._local = threading.local()
        self._pushes: list[zmq.Socket[Any]] = []
        self._pushes_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.messages = 0
        self.subscriptions = 0
        #: topic prefixes someone subscribes to (XPUB reports an unsubscription only when the
        #: last subscriber of a prefix leaves, closed connections included)
        self._wanted: set[bytes] = set()
        self.errors = 0

    # -- producers -----------------------------------------------------------------------------
    def _push(self) -> zmq.Socket[Any]:
        s = getattr(self._local, "sock", None)
        if s is None:
            s = self.ctx.socket(zmq.PUSH)
            s.linger = 0
            s.sndhwm = 64
            s.connect(self._inproc)
            self._local.sock = s
            with self._pushes_lock:
                self._pushes.append(s)
        return s

    def send(self, frames: list[Any], *, timeout_s: float = 2.0) -> bool:
        """Queue one multipart message for publishing (zero-copy); False if it timed out."""
        if self._stop.is_set():
            return False
        s = self._push()
        s.sndtimeo = int(timeout_s * 1000)
        try:
            s.send_multipart(frames, copy=False)
            return True
        except zmq.Again:
            log.error("publisher queue full for %.1f s: message dropped", timeout_s)
            return False
        except zmq.ZMQError as exc:
            if not self._stop.is_set():
                log.error("cannot queue a stream message: %s", exc)
            return False

    def wants(self, topic: bytes) -> bool:
        """True while at least one subscriber's prefix matches ``topic`` (e.g. ``b"preview"``)."""
        return any(topic.startswith(t) for t in tuple(self._wanted))

    def event(self, event_type: str, **data: Any) -> bool:
        """Publish an event (topic ``event``)."""
        return self.send(encode_event(event_type, **data))

    # -- the publishing thread -----------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="stream-publisher", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        poller = zmq.Poller()
        poller.register(self._pull, zmq.POLLIN)
        poller.register(self._xpub, zmq.POLLIN)
        while not self._stop.is_set():
            try:
                ready = dict(poller.poll(100))
                if self._xpub in ready:
                    self._subscription(self._xpub.recv(zmq.NOBLOCK))
                if self._pull in ready:
                    for _ in range(64):  # drain a burst, then look at subscriptions again
                        try:
                            frames = self._pull.recv_multipart(zmq.NOBLOCK, copy=False)
                        except zmq.Again:
                            break
                        self._xpub.send_multipart(frames, copy=False)
                        self.messages += 1
            except zmq.ContextTerminated:
                break
            except Exception:  # never die silently: log, count and keep publishing
                self.errors += 1
                log.exception("stream publisher error (continuing)")

    def _subscription(self, msg: bytes) -> None:
        if not msg or msg[0] not in (0, 1):
            return
        topic = msg[1:]
        if msg[0] == 0:
            self._wanted.discard(topic)
        if msg[0] == 1:
            self._wanted.add(topic)
            self.subscriptions += 1
            log.debug("subscription to %r", topic)
            # answer so the new subscriber knows its subscription is active; only subscribers
            # of the event topic (or of everything) can see it
            if topic == b"" or TOPIC_EVENT.startswith(topic):
                extra = {} if self.session is None else {"session": self.session}
                frames = encode_event("hello", topic=topic.decode("utf-8", "replace"), **extra)
                self._xpub.send_multipart(frames)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._pushes_lock:
            for s in self._pushes:
                s.close(linger=0)
            self._pushes.clear()
        self._pull.close(linger=0)
        self._xpub.close(linger=0)
