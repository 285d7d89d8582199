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
import sys

from scanner.errors import ScannerError

__all__ = ["COMMAND_MODULES", "main"]

#: command modules, in the order ``scanner --help`` lists them
COMMAND_MODULES = (
    "demo", "patterns", "sim", "reconstruct", "devices", "scan", "calibrate", "calibration",
    "daemon", "keys", "record", "selftest", "doctor", "viewer",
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
    try:
        return int(args.func(args) or 0)
    except ScannerError as exc:
        if getattr(args, "json", False):
            print(json.dumps({"ok": False, "error": exc.to_dict()}))
        else:
            print(f"scanner {args.command}: error [{exc.code}]: {exc.message}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        print(f"scanner {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
