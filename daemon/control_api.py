"""The daemon's control API: the ROUTER loop and the command handlers (a table name -> handler).

Requests are parsed and checked by daemon.control (pure); here they are answered.  Commands in
:attr:`ControlAPI.commands` answer at once from their arguments; those in
:attr:`ControlAPI.deferred_commands` (``selftest``) answer later from the capture thread, their
reply queued for the control thread to send (also ``calibrate``, ``write_calibration``:
daemon.calibrate).  docs/stream.md describes each command.
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import zmq

from daemon.calibrate import CalibrationService, validate_calibrate_args
from daemon.control import (
    COMMANDS,
    DEVICE_PARAMS,
    ControlError,
    Request,
    error_response,
    ok_response,
    parse_request,
    validate_params,
    validate_scan_args,
    validate_still_args,
)
from daemon.device_params import apply_device_params
from daemon.selftest_guard import run_selftest_guarded
from scanner.errors import ParameterError, ScannerError
from scanner.stream import now_us

if TYPE_CHECKING:
    from daemon.core import Daemon

__all__ = ["DEFERRED", "ControlAPI"]

log = logging.getLogger("scanner.daemon")

#: what a deferred handler returns: its reply is sent later, from :attr:`ControlAPI.deferred`
DEFERRED = object()
#: s; a control-loop turn longer than this (it polls every 50 ms) means the daemon stalled
STALL_S = 0.25


def _no_args(args: dict[str, Any], cmd: str) -> None:
    if args:
        names = ", ".join(k[:32] for k in list(args)[:5])
        raise ParameterError(f"{cmd} takes no arguments (got {names})")


def _request_arg(args: dict[str, Any], cmd: str) -> int | None:
    """The optional integer ``request`` argument of ``stop`` / ``keepalive``."""
    extra = sorted(set(args) - {"request"})
    if extra:
        raise ParameterError(f"{cmd}: unknown argument(s) {', '.join(k[:32] for k in extra[:5])} "
                             "(known: request)")
    rid = args.get("request")
    if rid is not None and (isinstance(rid, bool) or not isinstance(rid, int)):
        raise ParameterError(f"{cmd}: request must be an integer request id, not {rid!r}"[:200])
    return rid


class ControlAPI:
    """Serves the control socket of ``daemon`` (a :class:`daemon.core.Daemon`)."""

    def __init__(self, daemon: Daemon) -> None:
        self._d = daemon
        self._rt = daemon.runtime
        self._router: zmq.Socket[Any] | None = None
        #: routing id of the peer whose request is being answered (control thread only)
        self._peer = b""
        #: replies of deferred commands: (envelope, body), sent by the control thread
        self.deferred: queue.Queue[tuple[list[bytes], bytes]] = queue.Queue()
        #: commands answered at once: name -> handler(args) -> result
        self.commands: dict[str, Callable[[dict[str, Any]], Any]] = {
            "ping": self.cmd_ping, "status": self.cmd_status, "scan": self.cmd_scan,
            "stop": self.cmd_stop, "get_calibration": self.cmd_get_calibration,
            "get_params": self.cmd_get_params, "set_params": self.cmd_set_params,
            "shutdown": self.cmd_shutdown, "keepalive": self.cmd_keepalive}
        #: commands answered later: name -> handler(request, envelope) -> DEFERRED
        self.deferred_commands: dict[str, Callable[[Request, list[bytes]], Any]] = {
            "selftest": self.cmd_selftest, "device_status": self.cmd_device_status,
            "calibrate": self.cmd_calibrate, "write_calibration": self.cmd_write_calibration}
        #: guided calibration (daemon.calibrate): runs on the capture thread, holds the result
        self.calibration = CalibrationService(daemon)
        missing = set(COMMANDS) ^ (set(self.commands) | set(self.deferred_commands))
        if missing:
            raise RuntimeError(f"control commands without a handler or not known: {sorted(missing)}")

    # -- transport ------------------------------------------------------------------------------
    def serve(self, router: zmq.Socket[Any]) -> None:
        """The control loop: answer requests on ``router`` until shutdown (or the context ends)."""
        self._router = router
        poller = zmq.Poller()
        poller.register(router, zmq.POLLIN)
        t_prev = time.monotonic()
        while not self._rt.shutdown.is_set():
            try:
                ready = dict(poller.poll(50))
                now = time.monotonic()
                # the loop itself held up (a full GC, swap, a suspended VM): the client's renewals
                # may be waiting in the socket, so its lease is judged after they are read, on the
                # next turn, not now - the daemon's own stall is not the client's silence
                stalled = now - t_prev > STALL_S
                t_prev = now
                while True:
                    try:
                        env, body = self.deferred.get_nowait()
                    except queue.Empty:
                        break
                    router.send_multipart([*env, body])
                if router in ready:
                    for _ in range(32):
                        try:
                            frames = router.recv_multipart(zmq.NOBLOCK)
                        except zmq.Again:
                            break
                        self.handle_frames(frames)
                if not stalled:
                    self.expire_lease()
            except zmq.ContextTerminated:
                break
            except Exception as exc:  # never die silently
                self._rt.counters.loop_errors += 1
                log.exception("control loop error (continuing)")
                self._rt.event("error", where="control", code="internal", message=repr(exc)[:500])

    def handle_frames(self, frames: list[bytes]) -> None:
        """Answer one ROUTER message ``[identity, (b""), body]``; every request gets a reply."""
        router = self._router
        assert router is not None
        counters = self._rt.counters
        counters.control_requests += 1
        ident = frames[0]
        rest = frames[1:]
        if len(rest) == 2 and rest[0] == b"":
            env, body = [ident, b""], rest[1]
        elif len(rest) == 1:
            env, body = [ident], rest[0]
        else:
            counters.control_errors += 1
            env = [ident, b""] if rest and rest[0] == b"" else [ident]
            router.send_multipart([*env, error_response(
                None, "bad_request", f"request must be one frame (got {len(rest)})")])
            return
        try:
            req = parse_request(body, max_bytes=self._rt.config.max_request_bytes)
        except ControlError as exc:
            counters.control_errors += 1
            router.send_multipart([*env, error_response(getattr(exc, "request_id", None),
                                                        exc.code, exc.message)])
            return
        try:
            result = self.dispatch(req, env)
        except ScannerError as exc:
            counters.control_errors += 1
            reply = error_response(req.id, exc.code, exc.message)
        except Exception as exc:
            counters.control_errors += 1
            log.exception("command %s raised", req.cmd)
            reply = error_response(req.id, "internal", f"{type(exc).__name__}: {exc}")
        else:
            if result is DEFERRED:
                return
            reply = ok_response(req.id, result)
        router.send_multipart([*env, reply])

    def dispatch(self, req: Request, env: list[bytes]) -> Any:
        """Run the handler of ``req.cmd`` (a parsed request, so a known command)."""
        self._peer = env[0]
        self._d.plan.touch(self._peer)  # any request of the client that asked renews its lease
        deferred = self.deferred_commands.get(req.cmd)
        if req.cmd == "set_params" and set(req.args) & set(DEVICE_PARAMS):
            deferred = self.cmd_set_device_params
        if deferred is not None:
            return deferred(req, env)
        return self.commands[req.cmd](req.args)

    def expire_lease(self) -> None:
        """End continuous scanning whose lease lapsed, with a ``lease_expired`` event."""
        lapsed = self._d.plan.expire()
        if lapsed is not None:
            log.warning("continuous request %d: no word from its client for %.1f s (lease %.1f s): "
                        "stopping", lapsed["request"], lapsed["idle_s"], lapsed["lease_s"])
            self._rt.event("lease_expired", **lapsed)
            self._rt.wake.set()

    # -- commands -------------------------------------------------------------------------------
    def cmd_ping(self, args: dict[str, Any]) -> dict[str, Any]:
        _no_args(args, "ping")
        return {"pong": True, "session": self._rt.session, "time_us": now_us()}

    def cmd_status(self, args: dict[str, Any]) -> dict[str, Any]:
        """Everything a client may want to know: state, device, plan, counters, endpoints."""
        _no_args(args, "status")
        d, rt = self._d, self._rt
        cont, pending = d.plan.snapshot()
        dev = d.device
        pub = rt.publisher
        return {
            "state": rt.state.value,
            "state_for_s": round(time.monotonic() - rt.state_since, 3),
            "session": rt.session,
            "uptime_s": round(time.monotonic() - rt.t0, 3),
            "device": {"url": rt.config.device, "connected": dev.scanner is not None,
                       **{k: v for k, v in dev.info.items() if k != "url"}},
            "calibration_id": dev.calibration.calibration_id if dev.calibration is not None else None,
            "continuous": cont, "pending_scans": pending,
            "processing": d.processing.busy, "params": dict(rt.params),
            "counters": rt.counters.to_dict(),
            "last_fault": dev.last_fault,
            "control_endpoint": d.control_endpoint, "stream_endpoint": d.stream_endpoint,
            "curve": rt.config.curve, "healthy": d.healthy(),
            "stream": {"messages": pub.messages if pub else 0,
                       "subscriptions": pub.subscriptions if pub else 0,
                       "sndhwm": rt.config.sndhwm},
        }

    def cmd_scan(self, args: dict[str, Any]) -> dict[str, Any]:
        cont, count, rate, lease = validate_scan_args(args, self._rt.params["rate_hz"])
        still = validate_still_args(args)
        if still:
            rid = self._d.plan.add_scans(1, still_attempts=still)
            return {"request": rid, "mode": "still", "count": 1, "still_attempts": still}
        if cont:
            rid = self._d.plan.start_continuous(rate, lease_s=lease, owner=self._peer)
            return {"request": rid, "mode": "continuous", "rate_hz": rate, "lease_s": lease}
        rid = self._d.plan.add_scans(count)
        return {"request": rid, "mode": "single", "count": count}

    def cmd_stop(self, args: dict[str, Any]) -> dict[str, Any]:
        """Stop continuous mode and pending scans; with ``request``, only that continuous request."""
        rid = _request_arg(args, "stop")
        was, cancelled = self._d.plan.stop(rid)
        out = {"stopped_continuous": was, "cancelled_scans": cancelled}
        if rid is None and self.calibration.cancel():
            out["cancelled_calibration"] = True
        return out

    def cmd_keepalive(self, args: dict[str, Any]) -> dict[str, Any]:
        """Renew a continuous lease: the one this peer asked for, or ``request``'s."""
        return self._d.plan.keepalive(self._peer, _request_arg(args, "keepalive"))

    def cmd_get_calibration(self, args: dict[str, Any]) -> dict[str, Any]:
        _no_args(args, "get_calibration")
        calib = self._d.device.calibration
        if calib is None:
            raise ScannerError("no calibration known (device not connected yet or uncalibrated)",
                               code="not_connected")
        return {"calibration_id": calib.calibration_id, "calibration": calib.to_dict()}

    def cmd_get_params(self, args: dict[str, Any]) -> dict[str, Any]:
        _no_args(args, "get_params")
        return dict(self._rt.params)

    def cmd_set_params(self, args: dict[str, Any]) -> dict[str, Any]:
        rt = self._rt
        values = validate_params(args)  # all checked before any is applied
        rt.params.update(values)
        if "rate_hz" in values:
            self._d.plan.set_rate(values["rate_hz"])
        rt.event("params", params=dict(rt.params))
        rt.wake.set()
        return dict(rt.params)

    def cmd_set_device_params(self, req: Request, env: list[bytes]) -> Any:
        """``set_params`` naming a unit parameter (:data:`daemon.control.DEVICE_PARAMS`): applied on
        the capture thread between scans, through the device's capability classes; the daemon's
        own parameters of the request only once the unit took its values."""
        values = validate_params(req.args)
        dev_values = {k: values.pop(k) for k in list(values) if k in DEVICE_PARAMS}
        if self._d.device.scanner is None:
            raise ScannerError("device not connected", code="not_connected")

        def apply(scanner: Any) -> dict[str, Any]:
            applied = apply_device_params(scanner, dev_values)
            result = self.cmd_set_params(values) if values else dict(self._rt.params)
            self._rt.event("device_params", **applied)
            return {**result, **applied}

        self._d.capture.submit(apply, self._deferred_reply(req, env, "set_params"))
        return DEFERRED

    def cmd_shutdown(self, args: dict[str, Any]) -> dict[str, Any]:
        _no_args(args, "shutdown")
        log.info("shutdown requested over the control API")
        self._rt.shutdown.set()
        self._rt.wake.set()
        return {"shutting_down": True}

    def cmd_selftest(self, req: Request, env: list[bytes]) -> Any:
        """Run the daemon's self-test hook on the capture thread between scans; replies later."""
        hook = self._d.selftest_hook
        if hook is None:
            raise ScannerError("this daemon has no self-test installed", code="unsupported")
        if self._d.device.scanner is None:
            raise ScannerError("device not connected", code="not_connected")
        args = req.args

        done = self._deferred_reply(req, env, "selftest")

        rt = self._rt
        self._d.capture.submit(lambda scanner: run_selftest_guarded(rt, hook, scanner, args), done)
        return DEFERRED

    def _deferred_reply(self, req: Request, env: list[bytes],
                        what: str) -> Callable[[Any, BaseException | None], None]:
        """The ``done`` callback of a capture-thread task: queues the reply to ``req``."""

        def done(res: Any, exc: BaseException | None) -> None:
            if exc is None:
                body = ok_response(req.id, res)
            elif isinstance(exc, ScannerError):
                body = error_response(req.id, exc.code, exc.message)
            else:
                log.error("%s raised", what, exc_info=exc)
                body = error_response(req.id, "internal", f"{type(exc).__name__}: {exc}")
            self.deferred.put((env, body))
        return done

    def cmd_calibrate(self, req: Request, env: list[bytes]) -> Any:
        """Guided ChArUco calibration on the capture thread (daemon.calibrate); replies when done."""
        opts = validate_calibrate_args(req.args)
        if self._d.device.scanner is None:
            raise ScannerError("device not connected", code="not_connected")
        if self.calibration.running:
            raise ScannerError("a calibration is already running", code="busy")
        svc = self.calibration
        self._d.capture.submit(lambda scanner: svc.run(scanner, opts),
                               self._deferred_reply(req, env, "calibrate"))
        return DEFERRED

    def cmd_write_calibration(self, req: Request, env: list[bytes]) -> Any:
        """Write the held result of ``calibrate`` to the unit (verified), between scans."""
        calib = self.calibration.check_write(req.args)
        if self._d.device.scanner is None:
            raise ScannerError("device not connected", code="not_connected")
        svc = self.calibration
        self._d.capture.submit(lambda scanner: svc.write(scanner, calib),
                               self._deferred_reply(req, env, "write_calibration"))
        return DEFERRED

    def cmd_device_status(self, req: Request, env: list[bytes]) -> Any:
        """The open device's health figures (``Scanner.status()``: temperature, laser, interlock,
        counters; backend-specific keys), read on the capture thread between scans."""
        _no_args(req.args, "device_status")
        if self._d.device.scanner is None:
            raise ScannerError("device not connected", code="not_connected")

        done = self._deferred_reply(req, env, "device_status")

        self._d.capture.submit(lambda scanner: scanner.status(), done)
        return DEFERRED
