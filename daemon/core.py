"""The capture daemon: device state machine, pipelined scanning, control API and stream.

Threads (each loop catches and reports its own errors, so none dies silently):

* **control** (the caller of :meth:`Daemon.run`): the ROUTER socket; parses requests
  (daemon.control) and answers them (daemon.control_api), changing what the capture loop
  should do (the scan plan, daemon.plan).
* **capture** (daemon.capture): owns the :class:`~scanner.device.Scanner`; runs the state machine
  ``connecting -> idle <-> scanning/processing``, ``fault -> recovering -> idle`` (reconnect with
  exponential backoff), paces continuous scans and hands each capture to the processing queue.
* **processing** (daemon.processing): turns captures into clouds (``processor(scanner, capture)``,
  by default the scanner's cached Reconstructor) and publishes them.  The queue holds one
  capture, so the capture of scan n+1 overlaps the processing of scan n (numba kernels release
  the GIL).
* **publisher** (daemon.publisher) and, under systemd, the **watchdog** (daemon.notify).

What they share (config, params, counters, state, events) is a :class:`daemon.runtime.Runtime`;
:class:`Daemon` composes the parts and owns the sockets and the threads.

Scan ids are assigned once, when a capture completes; each id is published at most once, as a
whole message, or reported by a ``scan_failed`` event.  A capture that raised is never
processed, so a device fault cannot produce a corrupt cloud.
"""

from __future__ import annotations

import logging
import tempfile
import threading
import time
from collections.abc import Callable
from typing import Any

import zmq

from daemon.auth import CurveServer
from daemon.capture import CaptureLoop, DeviceLink
from daemon.config import DaemonConfig
from daemon.control_api import ControlAPI
from daemon.frame_preview import FramePreviews
from daemon.notify import Watchdog
from daemon.plan import ScanPlan
from daemon.processing import Processing, Processor, default_processor
from daemon.publisher import BindError, Publisher, bind_or_raise
from daemon.runtime import Counters, Runtime, State
from scanner.errors import ParameterError, ScannerError

__all__ = ["Daemon", "Processor", "State", "default_processor", "factory_selftest"]

log = logging.getLogger("scanner.daemon")


def factory_selftest(scanner: Any, args: dict[str, Any]) -> dict[str, Any]:
    """The ``selftest`` hook: :func:`scanner.selftest.checks.run_selftest` on the open scanner.

    Control clients may pass only ``operator`` and ``station`` (strings); limits, database and
    report locations are the daemon operator's business, not a network peer's.  The HTML report
    comes back in the result as ``report_html`` (figures inlined; ``report_path`` is None).
    """
    extra = sorted(set(args) - {"operator", "station"})
    if extra or not all(isinstance(args.get(k, ""), str) for k in ("operator", "station")):
        raise ParameterError("selftest takes only 'operator' and 'station' (strings)")
    try:
        from scanner.selftest.checks import run_selftest
    except ImportError as exc:
        raise ScannerError(f"the factory self-test is not installed ({exc})", code="unsupported") from exc
    from scanner.selftest.report import self_contained_html

    with tempfile.TemporaryDirectory(prefix="scanner-selftest-") as tmp:
        result = run_selftest(scanner, operator=args.get("operator", ""), station=args.get("station"),
                              report_dir=tmp)
        doc = result.to_dict()
        # the report travels in the reply (one HTML text, figures inlined): the daemon's
        # temporary folder is gone once it returns, and clients never read its file system
        doc["report_html"] = self_contained_html(result.report_path) if result.report_path else None
    doc["report_path"] = None
    return doc


class Daemon:
    """The capture daemon (see module docstring).

    ``opener(url) -> Scanner`` opens the device (default :func:`scanner.open`); ``processor``
    makes the cloud (default :func:`default_processor`); ``selftest(scanner, args) -> dict`` is
    run between scans by the ``selftest`` command.  ``notify_env`` replaces ``os.environ`` for
    sd_notify (tests).

    Parts: ``runtime`` (shared state), ``plan`` (what to scan), ``device`` (the open scanner),
    ``processing``, ``capture`` (the two worker loops) and ``api`` (the control commands).
    """

    def __init__(self, config: DaemonConfig, *, opener: Callable[[str], Any] | None = None,
                 processor: Processor | None = None,
                 selftest: Callable[[Any, dict[str, Any]], Any] | None = None,
                 notify_env: dict[str, str] | None = None) -> None:
        self.config = config.validate()
        if opener is None:
            import scanner

            opener = scanner.open
        self.opener = opener
        self.processor: Processor = processor or default_processor
        self.selftest_hook = selftest
        self.notify_env = notify_env
        self.runtime = rt = Runtime(self.config, notify_env)
        self.session: str = rt.session
        self.counters: Counters = rt.counters
        self.params: dict[str, Any] = rt.params
        self.plan = ScanPlan(rt.counters, rt.wake)
        self.device = DeviceLink(rt.session)
        self.processing = Processing(rt, self.processor, self.device.meta)
        self.processing.plan = self.plan  # still scans are retried through the plan
        self.frame_previews = FramePreviews(rt)
        self.capture = CaptureLoop(rt, self.plan, self.processing, self.device, opener,
                                   frame_previews=self.frame_previews)
        self.api = ControlAPI(self)
        self._threads: list[threading.Thread] = []
        self._started = threading.Event()
        self._start_error: BaseException | None = None
        self._run_thread: threading.Thread | None = None
        self.ctx: zmq.Context[Any] | None = None
        self._router: zmq.Socket[Any] | None = None
        self._curve: CurveServer | None = None
        self.watchdog: Watchdog | None = None
        self.control_endpoint = config.control
        self.stream_endpoint = config.stream

    @property
    def publisher(self) -> Publisher | None:
        """The stream publisher (None until the sockets are bound)."""
        return self.runtime.publisher

    # -- lifecycle ----------------------------------------------------------------------------
    def _bind(self) -> None:
        cfg = self.config
        self.ctx = zmq.Context()
        secure = None
        if cfg.curve:
            assert cfg.server_secret_key and cfg.allowed_clients
            self._curve = CurveServer(cfg.server_secret_key, cfg.allowed_clients)
            self._curve.start(self.ctx)
            secure = self._curve.apply
        publisher = Publisher(self.ctx, cfg.stream, sndhwm=cfg.sndhwm, secure=secure,
                              session=self.runtime.session)
        self.runtime.publisher = publisher
        self.stream_endpoint = publisher.bound_endpoint
        r = self.ctx.socket(zmq.ROUTER)
        r.linger = 0
        self._router = r  # closed by _close_sockets whatever happens next
        r.rcvhwm = 64
        r.sndhwm = 64
        # libzmq drops a peer whose message is beyond this; below it, over-long requests get a
        # "too_large" error response
        r.maxmsgsize = max(4 * cfg.max_request_bytes, 1 << 20)
        if secure is not None:
            secure(r)
        bind_or_raise(r, cfg.control, "control")
        self.control_endpoint = r.getsockopt_string(zmq.LAST_ENDPOINT)

    def start(self, timeout_s: float = 10.0) -> Daemon:
        """Run the daemon in a background thread; returns once the sockets are bound."""
        def run() -> None:
            try:
                self.run()
            except BaseException:
                if self._start_error is None:
                    raise
                # a start failure is raised to start()'s caller, not printed by the thread

        self._run_thread = threading.Thread(target=run, name="daemon-control", daemon=True)
        self._run_thread.start()
        if not self._started.wait(timeout_s):
            raise ScannerError(f"daemon did not start within {timeout_s} s")
        if self._start_error is not None:
            raise self._start_error
        return self

    def run(self) -> None:
        """Bind, start the worker threads and serve control requests until shutdown."""
        try:
            self._bind()
        except BaseException as exc:
            self._close_sockets()
            if isinstance(exc, BindError):
                log.error("%s", exc.message)
                # Type=notify: systemd sees why the start failed (and the non-zero exit)
                self.runtime.notify(f"STATUS={exc.message}\nERRNO={exc.errno}")
            self._start_error = exc
            self._started.set()
            raise
        assert self.publisher is not None and self._router is not None
        self.publisher.start()
        for name, target in (("capture", self.capture.loop), ("processing", self.processing.loop),
                             ("frame-preview", self.frame_previews.loop)):
            t = threading.Thread(target=self._guard(target, name), name=f"daemon-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        self.watchdog = Watchdog(self.healthy, env=self.notify_env)
        self.watchdog.start()
        if self.config.continuous:
            self.plan.start_continuous(self.params["rate_hz"])
        log.info("daemon up: control %s, stream %s, device %s, curve %s", self.control_endpoint,
                 self.stream_endpoint, self.config.device, self.config.curve)
        self.runtime.notify(f"READY=1\nSTATUS=control {self.control_endpoint}, stream {self.stream_endpoint}")
        self._started.set()
        try:
            self.api.serve(self._router)
        finally:
            self._teardown()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask the daemon to shut down and wait for it (from another thread)."""
        self.runtime.shutdown.set()
        self.runtime.wake.set()
        if self._run_thread is not None:
            self._run_thread.join(timeout_s)

    def __enter__(self) -> Daemon:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _teardown(self) -> None:
        rt = self.runtime
        rt.shutdown.set()
        rt.wake.set()
        rt.notify("STOPPING=1")
        for t in self._threads:
            t.join(timeout=max(5.0, self.params["capture_timeout_s"] + 2))
            if t.is_alive():
                log.error("thread %s did not stop", t.name)
        if self.watchdog is not None:
            self.watchdog.stop()
        self.device.close()
        rt.set_state(State.STOPPED, "shutdown")
        self._close_sockets()
        log.info("daemon stopped")

    def _close_sockets(self) -> None:
        """Close every socket (linger 0), then the context: term() blocks while one is open."""
        if self.publisher is not None:
            self.publisher.close()
        if self._router is not None:
            self._router.close(linger=0)
        if self._curve is not None:
            self._curve.stop()
        if self.ctx is not None:
            self.ctx.destroy(linger=0)

    def _guard(self, target: Callable[[], None], name: str) -> Callable[[], None]:
        """``target`` restarted (after an ``error`` event) whenever it raises, until shutdown."""
        rt = self.runtime

        def run() -> None:
            while not rt.shutdown.is_set():
                try:
                    target()
                    return
                except Exception as exc:  # never die silently
                    rt.counters.loop_errors += 1
                    log.exception("%s loop crashed; restarting it", name)
                    rt.event("error", where=name, code="internal", message=repr(exc)[:500])
                    time.sleep(0.2)
        return run

    # -- state --------------------------------------------------------------------------------
    @property
    def state(self) -> State:
        return self.runtime.state

    def healthy(self) -> bool:
        """True while the capture loop iterates and processing is not stuck."""
        now = time.monotonic()
        # a capture may take its timeout; beyond 1.5x that (+1 s) the driver is hung
        stale = now - self.capture.beat > 1.5 * self.params["capture_timeout_s"] + 1.0
        # the first reconstruction JIT-compiles the numba kernels (minutes on a loaded board)
        stuck = self.processing.busy and now - self.processing.started > 600.0
        return not (stale or stuck or self.runtime.shutdown.is_set())

    _healthy = healthy

    # -- direct command calls (tests drive handlers without a socket) ---------------------------
    def _cmd_status(self, args: dict[str, Any]) -> dict[str, Any]:
        return self.api.cmd_status(args)

    def _cmd_set_params(self, args: dict[str, Any]) -> dict[str, Any]:
        return self.api.cmd_set_params(args)
