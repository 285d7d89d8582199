"""``scanner doctor [--device URL] [--json] [--pair]``: bring-up checks for a new machine and unit.

Like ``rs-enumerate-devices`` plus the RealSense viewer's health hints: every check prints
pass / fail / skip, what it saw and - when it fails - the command that fixes it.  Checks, in
order: libusb found by pyusb; our udev rules installed and matching the packaged file; the
unit opens (permissions, not busy, found); USB link speed carries the full trigger rate;
projector paired with its sensor board; firmware versions; calibration present and valid;
laser safety state (no latched fault) and, where the unit offers it, the interlock cut-off
self-test.  Exit status 0 when nothing failed, 1 otherwise (docs/bringup.md).

``--pair`` (``usb://`` only, with ``projector=PORT`` in the URL) records that projector as the
sensor board's partner in the board's EEPROM (docs/protocol.md, part 3).
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from scanner.capabilities import InterlockTest
from scanner.commands.devices import RULES_DIRS, RULES_NAME, udev_rules_installed
from scanner.errors import ScannerError
from scanner.roles import UDEV_FIX

__all__ = ["Check", "pair_unit", "register", "run_checks"]

log = logging.getLogger("scanner.doctor")

#: the rules file shipped in the repository (compared with the installed one)
PACKAGED_RULES = Path(__file__).resolve().parents[2] / "udev" / RULES_NAME
#: error code of a failed open -> the check it fails
_OPEN_CODES = {
    "permission": "permissions",
    "busy": "permissions",
    "link_speed": "link speed",
    "pairing": "projector pairing",
    "bad_calibration": "calibration",
}

#: error code of a failed open -> the fix to print
_OPEN_FIXES = {
    "permission": UDEV_FIX + ", then unplug and replug the unit",
    "busy": "stop the process holding the unit (find it: sudo fuser -v /dev/bus/usb/*/* /dev/ttyACM*)",
    "link_speed": "plug the unit into a USB 3 port (SS, usually blue) with a USB 3 cable, or lower fps=",
    "pairing": "give the paired projector's port (or leave projector= out: it is found by serial); "
    "after replacing the projector: scanner doctor --device '{url}' --pair",
    "not_found": "check the USB cable and power, then: scanner devices",
    "bad_calibration": "scanner calibrate --device '{url}' (or pass calibration=FILE)",
}


@dataclass
class Check:
    """One doctor check: ``status`` is "pass", "fail" or "skip"; ``fix`` the command to run."""

    name: str
    status: str
    detail: str
    fix: str = ""


def _libusb() -> Check:
    try:
        import usb.backend.libusb1 as libusb1

        be = libusb1.get_backend()
    except Exception as exc:  # pyusb missing or broken
        be, why = None, str(exc)
    else:
        why = "pyusb found no libusb-1.0 library"
    if be is None:
        return Check(
            "libusb", "fail", why, "sudo apt install libusb-1.0-0 (or your distribution's libusb 1.0)"
        )
    return Check("libusb", "pass", "pyusb uses libusb-1.0")


def _udev(dirs: tuple[str, ...], needed: bool) -> Check:
    if not needed:
        return Check("udev rules", "skip", "sim:// needs no device nodes")
    path = udev_rules_installed(dirs)
    if path is None:
        return Check("udev rules", "fail", f"{RULES_NAME} is not installed in {', '.join(dirs)}", UDEV_FIX)
    text = Path(path).read_text(errors="replace")
    if "5ca1" not in text.lower() or "5ca0" not in text.lower():
        return Check(
            "udev rules", "fail", f"{path} does not match our USB IDs 1209:5ca1 / 1209:5ca0", UDEV_FIX
        )
    if PACKAGED_RULES.is_file() and PACKAGED_RULES.read_text(errors="replace") != text:
        return Check(
            "udev rules",
            "fail",
            f"{path} differs from the packaged {PACKAGED_RULES.name} (outdated)",
            UDEV_FIX,
        )
    return Check("udev rules", "pass", f"installed: {path}")


def _unit_checks(s: Any, url: str) -> list[Check]:
    from scanner.backends.usb import UsbScanner

    out: list[Check] = []
    info = s.info
    out.append(Check("permissions", "pass", f"opened {info.backend} unit {info.serial}"))
    if isinstance(s, UsbScanner):
        c = s._ensure()
        bi = c.board.identity
        from scanner.usb.bulk import USB_SPEEDS

        speed = USB_SPEEDS.get(int(c.board.link_speed or 0), (f"unknown speed {c.board.link_speed}", 0))[0]
        if c.fps < bi.max_fps:
            out.append(
                Check(
                    "link speed",
                    "fail",
                    f"sensor board on a {speed} link: scans run at {c.fps} fps, not {bi.max_fps}",
                    "plug the board into a USB 3 port (SS, usually blue) with a USB 3 cable",
                )
            )
        else:
            out.append(
                Check("link speed", "pass", f"{speed}, {c.fps} fps ({c.board.max_packet}-byte packets)")
            )
        if c.pairing is None:
            out.append(
                Check(
                    "projector pairing",
                    "fail",
                    f"sensor board {bi.serial} has no pairing record "
                    f"(projector {c.projector.identity.serial} unverified)",
                    f"scanner doctor --device '{_with_projector(url, c.port)}' --pair",
                )
            )
        else:
            out.append(
                Check(
                    "projector pairing",
                    "pass",
                    f"board {bi.serial} paired with projector {c.pairing.projector_serial}, "
                    f"found on {c.port}",
                )
            )
    else:
        out.append(Check("link speed", "skip", f"{info.backend}:// link checked at open"))
        out.append(Check("projector pairing", "skip", f"{info.backend}:// has no pairing record"))
    out.append(Check("firmware", "pass", info.firmware or "(not reported)"))
    try:
        calib = s.calibration
        out.append(
            Check(
                "calibration",
                "pass",
                f"{calib.image_width}x{calib.image_height}, baseline {float(abs(calib.T[0])):.1f} mm",
            )
        )
    except ScannerError as exc:
        out.append(
            Check(
                "calibration",
                "fail",
                exc.message,
                f"scanner calibrate --device '{url}' (or pass calibration=FILE)",
            )
        )
    try:
        st = s.status().get("projector", {})
    except ScannerError as exc:
        st = {"error": exc.message}
    flags = st.get("fault_flags", 0) if isinstance(st, dict) else 0
    if "error" in st or flags:
        out.append(
            Check(
                "laser safety",
                "fail",
                f"projector reports {st}",
                "close the cover interlock / let the unit cool, then: scanner doctor again",
            )
        )
    else:
        out.append(Check("laser safety", "pass", "no latched projector fault"))
    if isinstance(s, InterlockTest):
        try:
            r = s.interlock_test()
            ok = r.get("interlock_seen_open") and r.get("cutoff_ms") is not None
            out.append(
                Check(
                    "interlock cut-off",
                    "pass" if ok else "fail",
                    f"cut-off {r.get('cutoff_ms')} ms ({r.get('method')})",
                    "" if ok else "the laser did not cut off: do not use the unit; see docs/bringup.md",
                )
            )
        except ScannerError as exc:
            out.append(Check("interlock cut-off", "fail", exc.message, "see docs/bringup.md, step 7"))
    else:
        out.append(
            Check(
                "interlock cut-off",
                "skip",
                "needs the factory fixture: scanner selftest --device URL with the interlock jig",
            )
        )
    return out


def _with_projector(url: str, port: str) -> str:
    return url if "projector=" in url else f"{url}{'&' if '?' in url else '?'}projector={port}"


def run_checks(
    url: str | None, *, rules_dirs: tuple[str, ...] = RULES_DIRS, **open_kwargs: Any
) -> list[Check]:
    """All checks for ``url`` (None: the machine only); ``open_kwargs`` go to scanner.open."""
    import scanner

    sim = bool(url) and url.startswith("sim:")
    checks = [_libusb(), _udev(rules_dirs, needed=not sim)]
    if not url:
        return checks
    try:
        s = scanner.open(url, **open_kwargs)
    except ScannerError as exc:
        name = _OPEN_CODES.get(exc.code, "permissions" if exc.code != "not_found" else "device found")
        fix = _OPEN_FIXES.get(exc.code, "see docs/bringup.md").format(url=url)
        checks.append(Check(name, "fail", f"[{exc.code}] {exc.message}", fix))
        return checks
    with s:
        checks += _unit_checks(s, url)
    return checks


def pair_unit(url: str, **open_kwargs: Any) -> str:
    """Record the URL's projector as the board's partner (``usb://?serial=...&projector=PORT``)."""
    from scanner.backends.usb import SensorBoard, find_boards
    from scanner.errors import DeviceNotFoundError, ParameterError
    from scanner.projector.client import SerialProjector
    from scanner.registry import parse_url

    parsed = parse_url(url)
    port = parsed.params.get("projector")
    if parsed.scheme != "usb" or not port:
        raise ParameterError("--pair needs a usb:// URL with serial= and projector=PORT")
    devs = find_boards(open_kwargs.get("usb_backend"), parsed.params.get("serial") or None)
    if len(devs) != 1:
        raise DeviceNotFoundError(f"--pair needs exactly one matching sensor board, found {len(devs)}")
    board = SensorBoard(devs[0])
    try:
        with SerialProjector(port) as proj:
            rec = board.write_pairing(proj.identity.serial)
    finally:
        board.close()
    return f"sensor board {rec.board_serial} is now paired with projector {rec.projector_serial} ({port})"


def run(args: argparse.Namespace) -> int:
    if args.pair:
        msg = pair_unit(args.device)
        print(json.dumps({"ok": True, "paired": msg}) if args.json else msg)
        return 0
    checks = run_checks(args.device)
    ok = not any(c.status == "fail" for c in checks)
    if args.json:
        print(json.dumps({"ok": ok, "device": args.device, "checks": [asdict(c) for c in checks]}))
        return 0 if ok else 1
    for c in checks:
        print(f"[{c.status.upper():4s}] {c.name:18s} {c.detail}")
        if c.status == "fail" and c.fix:
            print(f"       fix: {c.fix}")
    print("all checks passed" if ok else f"{sum(c.status == 'fail' for c in checks)} check(s) failed")
    return 0 if ok else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("doctor", help="bring-up checks of this machine and a unit, each with its fix")
    p.add_argument("--device", default=None, help="unit URL (usb://?serial=..., oak://..., sim://)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--pair", action="store_true", help="record the URL's projector= as the board's partner (usb:// only)"
    )
    p.set_defaults(func=run)
