"""``scanner devices [--json]``: attached units of every backend, and a udev-rules check.

Like librealsense's ``rs-enumerate-devices``, it warns when our udev rules are not installed
(without them the sensor board's strings cannot be read and the projector port belongs to
root or to ModemManager).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

__all__ = ["RULES_NAME", "list_devices", "register", "udev_rules_installed"]

RULES_NAME = "60-sl-scanner.rules"
RULES_DIRS = ("/etc/udev/rules.d", "/lib/udev/rules.d", "/usr/lib/udev/rules.d")


def udev_rules_installed(dirs: tuple[str, ...] = RULES_DIRS) -> str | None:
    """Path of our installed rules file, or None."""
    for d in dirs:
        p = Path(d) / RULES_NAME
        if p.is_file():
            return str(p)
    return None


def list_devices(*, include_sim: bool = True) -> dict[str, Any]:
    """Units of every registered backend plus warnings (never raises for a missing backend).

    Loops over the registry (:func:`scanner.registry.list_units`): the built-in backends, the
    simulator and any backend another package registers through the entry-point group."""
    from scanner.registry import backend_targets
    from scanner.registry import list_units as registry_units

    schemes = [s for s in sorted(backend_targets()) if include_sim or s != "sim"]
    units: list[dict[str, Any]] = []
    warnings: list[str] = []
    for u in registry_units(schemes):
        if "error" in u:
            warnings.append(f"{u['backend']}: {u['error']}")
        else:
            units.append(u)
    rules = udev_rules_installed()
    if rules is None:
        warnings.append(
            f"udev rules {RULES_NAME} are not installed: USB units may be inaccessible to "
            f"non-root users; install with: sudo cp udev/{RULES_NAME} /etc/udev/rules.d/ && "
            "sudo udevadm control --reload && sudo udevadm trigger"
        )
    return {"ok": True, "units": units, "udev_rules": rules, "warnings": warnings}


def run(args: argparse.Namespace) -> int:
    d = list_devices(include_sim=not args.no_sim)
    if args.json:
        print(json.dumps(d))
        return 0
    if not d["units"]:
        print("no units found")
    for u in d["units"]:
        ident = u.get("serial") or u.get("mxid") or u.get("port") or ""
        extra = ", ".join(f"{k}={v}" for k, v in u.items() if k not in ("backend", "url", "serial", "mxid"))
        print(f"{u['backend']:14s} {ident:16s} {u.get('url', '')}  {extra}")
    for w in d["warnings"]:
        print(f"warning: {w}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("devices", help="list attached units of every backend")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-sim", action="store_true", help="leave the simulator out")
    p.set_defaults(func=run)
