"""The ``scanner`` command line: one sub-command per module in ``scanner.commands``.

Each command module exposes ``register(subparsers)`` which adds its parser and sets
``func(args) -> int``.  A :class:`~scanner.errors.ScannerError` ends a command with a one-line
message (or a JSON error object with ``--json``) and the error's exit status, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import signal
import sys
import threading

from scanner.errors import FileAccessError, ScannerError

__all__ = ["COMMAND_MODULES", "Terminated", "main"]

#: command modules, in the order ``scanner --help`` lists them
COMMAND_MODULES = (
    "demo", "patterns", "sim", "reconstruct", "devices", "scan", "calibrate", "calibration",
    "daemon", "hub", "keys", "record", "selftest", "doctor", "fuse", "measure",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scanner",
        description="Structured-light face scanner: driver, simulator, reconstruction, daemon.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(f"scanner.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"scanner.commands.{name}":
                continue  # command not built yet
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    old: dict[int, object] = {}
    if threading.current_thread() is threading.main_thread():
        # SIGTERM / SIGHUP unwind like Ctrl-C, so writers remove their temporaries and a
        # recorder stops what it started (the daemon installs its own handlers)
        for sig in (signal.SIGTERM, signal.SIGHUP):
            old[sig] = signal.signal(sig, _terminate)
    try:
        return int(args.func(args) or 0)
    except ScannerError as exc:
        _report(args, exc)
        return exc.exit_status
    except OSError as exc:  # an OS error no command turned into a ScannerError: still a message
        err = FileAccessError.from_os_error(exc)
        _report(args, err)
        return err.exit_status
    except Terminated as exc:
        print(f"scanner {args.command}: terminated by signal {exc.signum}", file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print(f"scanner {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread so a command unwinds as on Ctrl-C."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"signal {signum}")
        self.signum = signum


def _terminate(signum: int, _frame: object) -> None:
    raise Terminated(signum)


def _report(args: argparse.Namespace, exc: ScannerError) -> None:
    if getattr(args, "json", False):
        print(json.dumps({"ok": False, "error": exc.to_dict()}))
    else:
        print(f"scanner {args.command}: error [{exc.code}]: {exc.message}", file=sys.stderr)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
