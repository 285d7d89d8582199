"""The ``scanner`` command line: one sub-command per module in ``scanner.commands``.

Each command module exposes ``register(subparsers)`` which adds its parser and sets
``func(args) -> int``.  Only the module of the command being run is imported: the others are
listed from :data:`COMMAND_HELP` (so ``scanner --help`` imports no numpy, OpenCV or open3d); a
command missing from that table is imported to be listed.  A
:class:`~scanner.errors.ScannerError` ends a command with a one-line message (or a JSON error
object with ``--json``) and the error's exit status, never a traceback.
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

__all__ = ["COMMAND_HELP", "COMMAND_MODULES", "Terminated", "build_parser", "main"]

#: command modules, in the order ``scanner --help`` lists them
COMMAND_MODULES = (
    "demo", "patterns", "sim", "reconstruct", "devices", "scan", "calibrate", "calibration",
    "daemon", "hub", "keys", "record", "selftest", "doctor", "fuse", "measure", "viewer",
)


#: each command's one-line help, as its module's ``register`` gives it (tests/test_cli_lazy.py
#: checks that they agree): what ``scanner --help`` lists without importing the modules
COMMAND_HELP = {
    "demo": "scan a synthetic head on the simulator and report accuracy",
    "patterns": "write the projected pattern set (PNGs + sequence.json)",
    "sim": "simulator tools: render captures, reveal the true calibration",
    "reconstruct": "reconstruct capture folders into PLY point clouds",
    "devices": "list attached units of every backend",
    "scan": "scan once: capture folder + cloud.ply",
    "calibrate": "ChArUco stereo calibration (live or --from-dir)",
    "calibration": "calibration tools (check)",
    "daemon": "run the capture daemon (ZeroMQ control API + cloud stream)",
    "hub": "one stream endpoint for several daemons (serial in the topic)",
    "keys": "CurveZMQ keys for the daemon and its clients",
    "record": "save the daemon's cloud stream (PLY + header JSON per scan)",
    "selftest": "factory self-test: metrology, device health, results database",
    "doctor": "bring-up checks of this machine and a unit, each with its fix",
    "fuse": "fuse several views into one mesh of the surface they saw (mm)",
    "measure": "measure a mesh: distance, angle, geodesic, area, volume (mm)",
    "viewer": "live web page: cameras, decode maps, 3-D cloud, device, controls",
}


def _command_in(argv: list[str]) -> str | None:
    """The sub-command named in ``argv`` (the first word that is not a top-level option)."""
    for a in argv:
        if a == "--":
            return None
        if not a.startswith("-"):
            return a
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; with ``argv``, only the command it names is imported (all of them with None)."""
    parser = argparse.ArgumentParser(
        prog="scanner",
        description="Structured-light face scanner: driver, simulator, reconstruction, daemon.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = _command_in(argv) if argv is not None else None
    for name in COMMAND_MODULES:
        if argv is not None and name != wanted and name in COMMAND_HELP:
            sub.add_parser(name, help=COMMAND_HELP[name], add_help=False)  # listed, not imported
            continue
        try:
            mod = importlib.import_module(f"scanner.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"scanner.commands.{name}":
                continue  # command not built yet
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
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
