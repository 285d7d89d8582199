"""``scanner daemon --device URL [--control EP] [--stream EP] [--config FILE]``: the capture daemon.

Flags override the TOML config (daemon.config); nothing binds beyond loopback unless asked,
and then CURVE is required.  Runs in the foreground until SIGTERM/SIGINT or a ``shutdown``
request; under systemd (Type=notify) it reports READY/STATUS and pings the watchdog.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading

__all__ = ["register", "run"]


def run(args: argparse.Namespace) -> int:
    # the command lives in scanner.commands but the daemon package is imported only here, lazily
    from daemon.config import load_config
    from daemon.core import Daemon, factory_selftest
    from daemon.logs import configure_logging
    from daemon.memory import CycleCollector, tune_malloc

    configure_logging(args.log_format, logging.DEBUG if args.verbose else logging.INFO)
    tune_malloc()  # before any thread starts: fewer arenas, large arrays returned on free
    CycleCollector.freeze()  # the imports' objects out of the collector's sight (daemon.memory)
    overrides = {"device": args.device, "control": args.control, "stream": args.stream,
                 "rate_hz": args.rate, "publish_raw": True if args.publish_raw else None,
                 "continuous": True if args.continuous else None}
    if args.curve_secret or args.allowed_clients:
        overrides.update({"curve": True, "server_secret_key": args.curve_secret,
                          "allowed_clients": args.allowed_clients})
    cfg = load_config(args.config, **overrides)
    hook = factory_selftest  # answers "unsupported" while scanner.selftest is not installed
    if args.selftest_hook:
        import importlib

        from scanner.errors import ParameterError

        mod_name, _, func = args.selftest_hook.partition(":")
        try:
            hook = getattr(importlib.import_module(mod_name), func)
        except (ImportError, AttributeError, ValueError) as exc:
            raise ParameterError(f"--selftest-hook {args.selftest_hook!r}: {exc}") from exc
    d = Daemon(cfg, selftest=hook)

    def on_signal(signum: int, _frame: object) -> None:
        logging.getLogger("scanner.daemon").info("signal %d: shutting down", signum)
        threading.Thread(target=d.stop, daemon=True).start()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
    d.run()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("daemon", help="run the capture daemon (ZeroMQ control API + cloud stream)")
    p.add_argument("--device", default=None, help="device URL (sim://, usb://, oak://, replay://...)")
    p.add_argument("--control", default=None, help="control endpoint (default tcp://127.0.0.1:5560)")
    p.add_argument("--stream", default=None, help="stream endpoint (default tcp://127.0.0.1:5561)")
    p.add_argument("--config", default=None, help="TOML config file (flags override it)")
    p.add_argument("--rate", type=float, default=None, help="continuous scan rate in Hz (0 = max)")
    p.add_argument("--continuous", action="store_true", help="start scanning continuously")
    p.add_argument("--publish-raw", action="store_true", help="also publish raw frames (topic frames)")
    p.add_argument("--curve-secret", default=None, help="server .key_secret file (enables CURVE)")
    p.add_argument("--allowed-clients", default=None, help="folder of allowed client .key files")
    p.add_argument("--selftest-hook", default=None, metavar="MODULE:FUNC",
                   help="callable(scanner, args) -> dict run by the selftest command")
    p.add_argument("--log-format", choices=("text", "json"), default="text", help="log line format")
    p.set_defaults(func=run)
