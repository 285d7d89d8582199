"""Consumer library for the capture daemon (``scanner daemon``).

::

    from scanner.client import ScannerClient
    with ScannerClient("tcp://127.0.0.1:5560") as c:
        print(c.status()["state"])
        cloud = c.scan()                       # one scan -> PointCloud (mm, left camera frame)
        for msg in c.subscribe(max_messages=10):
            print(msg.scan_id, len(msg.cloud))

The control channel is a DEALER socket speaking the JSON request/response protocol of
docs/stream.md; the stream is a SUB socket.  With ``keys=ClientKeys(secret, server_public)``
both use CurveZMQ.  A client object is not thread-safe: use one per thread.
"""

from __future__ import annotations

import collections
import itertools
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq

from scanner.errors import DeviceTimeoutError, ParameterError, ProtocolError, ScannerError
from scanner.pointcloud import PointCloud
from scanner.stream import (
    TOPIC_CLOUD,
    TOPIC_EVENT,
    TOPIC_FRAMES,
    TOPIC_PREVIEW,
    TOPIC_VIEW,
    CloudMessage,
    decode_message,
)

__all__ = ["DEFAULT_ENDPOINT", "ClientKeys", "DaemonError", "ScannerClient", "Subscription"]

log = logging.getLogger("scanner.client")

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5560"


class DaemonError(ScannerError):
    """An error response from the daemon (``code`` is the daemon's error code)."""


@dataclass(frozen=True)
class ClientKeys:
    """CurveZMQ keys: the client's ``*.key_secret`` file and the server's public ``*.key``."""

    client_secret: str | Path
    server_public: str | Path

    def apply(self, sock: zmq.Socket[Any]) -> None:
        import zmq.auth

        try:
            pub, sec = zmq.auth.load_certificate(str(self.client_secret))
            server, _ = zmq.auth.load_certificate(str(self.server_public))
        except (OSError, ValueError) as exc:
            raise ParameterError(f"cannot read CURVE key files: {exc}") from exc
        if not sec:
            raise ParameterError(f"{self.client_secret} holds no secret key (pass the .key_secret file)")
        sock.curve_secretkey = sec
        sock.curve_publickey = pub
        sock.curve_serverkey = server


def _keys(keys: Any) -> ClientKeys | None:
    if keys is None or isinstance(keys, ClientKeys):
        return keys
    if isinstance(keys, (tuple, list)) and len(keys) == 2:
        return ClientKeys(keys[0], keys[1])
    raise ParameterError("keys must be ClientKeys(client_secret, server_public) or a 2-tuple of paths")


class ScannerClient:
    """Talks to one daemon: control requests, single scans and stream subscriptions.

    ``endpoint``: the control endpoint; ``stream_endpoint``: the stream (default: asked from the
    daemon's status); ``timeout_s``: per control request (s).
    """

    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, stream_endpoint: str | None = None, *,
                 keys: Any = None, timeout_s: float = 5.0) -> None:
        self.endpoint = endpoint
        self._stream_endpoint = stream_endpoint
        self.keys = _keys(keys)
        self.timeout_s = float(timeout_s)
        self.ctx = zmq.Context()
        self._ids = itertools.count(1)
        self._ctl: zmq.Socket[Any] | None = None
        self._sub: zmq.Socket[Any] | None = None
        self._pending: collections.deque[list[Any]] = collections.deque()
        self._last_scan: dict[str, int] = {}
        #: scan ids missing between consecutive clouds received (per daemon session)
        self.dropped = 0
        self.received = 0
        self._closed = False
        #: the continuous request this client started and keeps alive: [request, lease_s, renewed]
        self._lease: list[Any] | None = None

    # -- lifecycle ----------------------------------------------------------------------------
    def __enter__(self) -> ScannerClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the sockets; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        # closes every socket of this client, open subscriptions included (term() would block)
        self.ctx.destroy(linger=0)

    def _socket(self, kind: int) -> zmq.Socket[Any]:
        if self._closed:
            raise ScannerError("client is closed", code="closed")
        s = self.ctx.socket(kind)
        s.linger = 0
        if self.keys is not None:
            self.keys.apply(s)
        return s

    # -- control --------------------------------------------------------------------------------
    def _control(self) -> zmq.Socket[Any]:
        if self._ctl is None:
            s = self._socket(zmq.DEALER)
            s.connect(self.endpoint)
            self._ctl = s
        return self._ctl

    def request(self, cmd: str, args: dict[str, Any] | None = None, *, timeout_s: float | None = None) -> Any:
        """Send one control request and return its ``result`` (raises DaemonError on ``ok: false``)."""
        s = self._control()
        rid = next(self._ids)
        s.send(json.dumps({"id": rid, "cmd": cmd, "args": args or {}}).encode("utf-8"))
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not s.poll(int(left * 1000) + 1):
                # the DEALER keeps the request queued; drop the socket so a late answer cannot
                # be mistaken for the next request's
                s.close(linger=0)
                self._ctl = None
                raise DeviceTimeoutError(f"daemon at {self.endpoint} did not answer {cmd!r} "
                                         f"within {timeout_s or self.timeout_s:g} s")
            frames = s.recv_multipart()
            try:
                resp = json.loads(frames[-1].decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise ProtocolError(f"daemon sent a response that is not JSON: {exc}") from exc
            if not isinstance(resp, dict) or resp.get("id") != rid:
                continue  # a stale answer to an earlier, timed-out request
            if resp.get("ok"):
                return resp.get("result")
            err = resp.get("error") or {}
            raise DaemonError(str(err.get("message", "request failed")), code=str(err.get("code", "daemon")))

    def status(self) -> dict[str, Any]:
        return self.request("status")

    def ping(self) -> dict[str, Any]:
        return self.request("ping")

    def stop(self, request: int | None = None) -> dict[str, Any]:
        """Stop continuous scanning and pending scans (with ``request``: only that request)."""
        res = self.request("stop", {} if request is None else {"request": int(request)})
        if self._lease is not None and (request is None or request == self._lease[0]):
            self._lease = None
        return res

    def keepalive(self, request: int | None = None) -> dict[str, Any]:
        """Renew the lease of continuous ``request`` (default: the one this client started)."""
        if request is None and self._lease is not None:
            request = self._lease[0]
        res = self.request("keepalive", {} if request is None else {"request": int(request)})
        if self._lease is not None and request == self._lease[0]:
            if res.get("renewed"):
                self._lease[2] = time.monotonic()
            else:
                self._lease = None
        return res

    @property
    def continuous_request(self) -> int | None:
        """The continuous request this client started whose lease it still holds, or None."""
        return None if self._lease is None else int(self._lease[0])

    def _renew_lease(self) -> None:
        """Send a keepalive when a third of the lease has passed (called while streaming)."""
        lease = self._lease
        if lease is None or lease[1] is None or time.monotonic() - lease[2] < lease[1] / 3:
            return
        try:
            res = self.keepalive(lease[0])
        except ScannerError as exc:
            log.warning("cannot renew the lease of continuous request %s: %s", lease[0], exc)
            return
        if not res.get("renewed"):
            log.warning("continuous request %s has ended (lease lapsed or stopped elsewhere)", lease[0])

    def shutdown(self) -> dict[str, Any]:
        return self.request("shutdown")

    def set_params(self, **params: Any) -> dict[str, Any]:
        return self.request("set_params", params)

    def get_calibration(self) -> Any:
        """The device calibration as a :class:`scanner.calib.StereoCalibration`."""
        from scanner.calib import StereoCalibration

        res = self.request("get_calibration")
        return StereoCalibration.from_dict(res["calibration"], source="daemon get_calibration")

    def start_continuous(self, rate_hz: float | None = None, lease_s: float | None = None) -> dict[str, Any]:
        """Start continuous scanning (Hz; None: the daemon's rate) on a lease (s; None: default).

        The daemon stops by itself once ``lease_s`` passes without a request from this client;
        iterating a :class:`Subscription` of this client renews it (``keepalive``) as it goes.
        """
        args: dict[str, Any] = {"continuous": True}
        if rate_hz is not None:
            args["rate_hz"] = float(rate_hz)
        if lease_s is not None:
            args["lease_s"] = float(lease_s)
        res = self.request("scan", args)
        lease = res.get("lease_s") if isinstance(res, dict) else None
        self._lease = [res["request"], float(lease) if lease else None, time.monotonic()]
        return res

    def selftest(self, timeout_s: float = 120.0, **args: Any) -> Any:
        return self.request("selftest", args, timeout_s=timeout_s)

    # -- stream ---------------------------------------------------------------------------------
    @property
    def stream_endpoint(self) -> str:
        if self._stream_endpoint is None:
            ep = str(self.status()["stream_endpoint"])
            if ep.startswith("tcp://"):
                host, port = ep[6:].rsplit(":", 1)
                if host in ("0.0.0.0", "*", "[::]", "::"):
                    ctl_host = self.endpoint[6:].rsplit(":", 1)[0] if self.endpoint.startswith("tcp://") \
                        else "127.0.0.1"
                    ep = f"tcp://{ctl_host}:{port}"
            self._stream_endpoint = ep
        return self._stream_endpoint

    def _open_sub(self, topics: list[bytes], timeout_s: float,
                  pending: collections.deque[list[Any]]) -> zmq.Socket[Any]:
        """A SUB socket whose subscriptions the daemon has acknowledged (``hello`` event)."""
        s = self._socket(zmq.SUB)
        s.rcvhwm = 8
        for t in topics:
            s.setsockopt(zmq.SUBSCRIBE, t)
        s.setsockopt(zmq.SUBSCRIBE, TOPIC_EVENT)  # last, so its hello proves the others arrived
        s.connect(self.stream_endpoint)
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not s.poll(int(left * 1000) + 1):
                s.close(linger=0)
                raise DeviceTimeoutError(f"no answer from the stream at {self.stream_endpoint} within "
                                         f"{timeout_s:g} s (wrong endpoint or key?)")
            frames = s.recv_multipart(copy=False)
            if bytes(frames[0].buffer) == TOPIC_EVENT:
                try:
                    _kind, ev = decode_message(frames)
                except ProtocolError:
                    continue
                if ev.get("type") == "hello":
                    return s
            pending.append(frames)

    def _track(self, msg: CloudMessage) -> None:
        self.received += 1
        session = str(msg.header.get("session", ""))
        last = self._last_scan.get(session)
        if last is not None and msg.scan_id > last + 1:
            self.dropped += msg.scan_id - last - 1
        self._last_scan[session] = max(msg.scan_id, last or 0)

    def scan(self, timeout_s: float = 60.0, *, still: bool = False, still_attempts: int | None = None
             ) -> PointCloud:
        """Ask for one scan and return its cloud (``cloud.metadata`` holds the stream header).

        ``still``: a scan the daemon retries while the subject moves (up to ``still_attempts``
        captures, daemon default 5); its header's ``still.ok`` says whether it was still
        (false: it moved in every attempt; null: no motion estimate; docs/stream.md)."""
        if self._sub is None:
            self._sub = self._open_sub([TOPIC_CLOUD], min(timeout_s, self.timeout_s), self._pending)
        self._pending.clear()
        args: dict[str, Any] = {"count": 1}
        if still:
            args["still"] = True
            if still_attempts is not None:
                args["still_attempts"] = int(still_attempts)
        rid = self.request("scan", args)["request"]
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self._sub.poll(int(left * 1000) + 1):
                raise DeviceTimeoutError(f"scan request {rid}: no cloud within {timeout_s:g} s")
            kind, msg = decode_message(self._sub.recv_multipart(copy=False))
            if kind == "cloud" and msg.header.get("request") == rid:
                self._track(msg)
                return msg.cloud
            if kind == "event" and msg.get("type") == "scan_failed" and msg.get("request") == rid:
                raise DaemonError(f"scan failed in {msg.get('stage')}: {msg.get('message')}",
                                  code=str(msg.get("code", "scan_failed")))

    def subscribe(self, *, clouds: bool = True, events: bool = False, frames: bool = False,
                  preview: bool = False, view: bool = False, timeout_s: float | None = None,
                  max_messages: int | None = None, ready_timeout_s: float | None = None) -> Subscription:
        """Subscribe to the stream; returns once the daemon has acknowledged the subscription.

        The returned :class:`Subscription` iterates over :class:`~scanner.stream.CloudMessage`
        for clouds, ``dict`` for events (if ``events``) and
        :class:`~scanner.stream.FramesMessage` (if ``frames``) and
        :class:`~scanner.stream.PreviewMessage` (if ``preview``); ``view``: the decimated
        display clouds (topic ``view``, also :class:`~scanner.stream.CloudMessage`; the
        daemon makes them only while someone subscribes).  ``timeout_s``: the iteration
        ends after this long without a message (None = wait for ever); ``max_messages``: it
        ends after this many messages.  Gaps in scan ids are counted in :attr:`dropped`.
        """
        topics = ([TOPIC_CLOUD] if clouds else []) + ([TOPIC_FRAMES] if frames else []) \
            + ([TOPIC_PREVIEW] if preview else []) + ([TOPIC_VIEW] if view else [])
        pending: collections.deque[list[Any]] = collections.deque()
        sock = self._open_sub(topics, ready_timeout_s or self.timeout_s, pending)
        return Subscription(self, sock, pending, events=events, timeout_s=timeout_s,
                            max_messages=max_messages)


class Subscription:
    """An open stream subscription (iterator; close it or use it as a context manager)."""

    def __init__(self, client: ScannerClient, sock: zmq.Socket[Any], pending: collections.deque[list[Any]],
                 *, events: bool, timeout_s: float | None, max_messages: int | None) -> None:
        self.client = client
        self.sock = sock
        self.pending = pending
        self.events = events
        self.timeout_s = timeout_s
        self.max_messages = max_messages
        self.count = 0

    def __iter__(self) -> Subscription:
        return self

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if not self.sock.closed:
            self.sock.close(linger=0)

    def _wait(self, timeout_s: float | None) -> list[Any] | None:
        """The next raw message, or None after ``timeout_s`` of silence; keeps the lease alive."""
        end = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            self.client._renew_lease()
            lease = self.client._lease
            step = 1.0 if lease is None or not lease[1] else max(lease[1] / 6, 0.02)
            left = step if end is None else min(step, end - time.monotonic())
            if self.sock.poll(max(int(left * 1000), 0) + 1):
                return self.sock.recv_multipart(copy=False)
            if end is not None and time.monotonic() >= end:
                return None

    def _next(self, timeout_s: float | None) -> Any:
        """The next message; None after ``timeout_s`` of silence (the socket stays open)."""
        while True:
            if self.pending:
                raw = self.pending.popleft()
            else:
                raw = self._wait(timeout_s)
                if raw is None:
                    return None
            try:
                kind, msg = decode_message(raw)
            except ProtocolError as exc:
                log.warning("skipping an undecodable stream message: %s", exc)
                continue
            if kind == "cloud":
                self.client._track(msg)
            elif kind == "event" and (not self.events or msg.get("type") == "hello"):
                continue
            self.count += 1
            return msg

    def poll(self, timeout_s: float) -> Any:
        """The next message within ``timeout_s`` (s), or None; unlike iteration, a quiet spell
        leaves the subscription open, so nothing the daemon publishes meanwhile is missed.

        Raises :class:`~scanner.errors.ScannerError` (code ``closed``) on a closed subscription.
        """
        if self.sock.closed:
            raise ScannerError("subscription is closed", code="closed")
        return self._next(max(float(timeout_s), 0.0))

    def __next__(self) -> Any:
        if self.sock.closed or (self.max_messages is not None and self.count >= self.max_messages):
            self.close()
            raise StopIteration
        msg = self._next(self.timeout_s)
        if msg is None:
            self.close()
            raise StopIteration
        return msg
