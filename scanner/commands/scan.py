"""``scanner scan --device URL --out DIR [--json]``: one scan saved as a capture folder + cloud.ply.

The capture folder is written atomically (nothing is left behind when the device vanishes
mid-scan); ``--json`` prints the counters of recovered faults and the device timestamps.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

from scanner.capture import write_capture
from scanner.errors import ParameterError

__all__ = ["register", "scan_to_folder"]

log = logging.getLogger("scanner.commands.scan")


def scan_to_folder(
    device: Any, out: Path, *, reconstruct: bool = True, overwrite: bool = False
) -> dict[str, Any]:
    """Scan with an open ``device`` and write ``out`` (capture folder + cloud.ply); a summary dict."""
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ParameterError(f"{out}: exists and is not empty (use --overwrite)")
    rec_error = None
    if reconstruct:
        try:
            import scanner.reconstruct  # noqa: F401
        except ImportError as exc:
            rec_error = f"reconstruction unavailable ({exc}); capture saved without cloud.ply"
            reconstruct = False
    result = device.scan(reconstruct=reconstruct)
    write_capture(out, result.capture, overwrite=overwrite)
    summary: dict[str, Any] = {
        "ok": True,
        "out": str(out),
        "scan_id": result.scan_id,
        "device": device.info.to_dict(),
        "frames": int(result.capture.left.shape[0]),
        "counters": result.counters,
        "device_timestamps_us": result.device_timestamps_us,
        "device_sequence_ms": result.timings_ms.get("device_sequence"),
        "timings_ms": result.timings_ms,
    }
    if result.reconstruction is not None:
        from scanner.pointcloud import write_ply

        write_ply(out / "cloud.ply", result.cloud)
        summary["cloud"] = str(out / "cloud.ply")
        summary["points"] = len(result.cloud)
    if rec_error:
        summary["warning"] = rec_error
    return summary


def run(args: argparse.Namespace) -> int:
    import scanner

    with scanner.open(args.device) as dev:
        summary = scan_to_folder(
            dev, Path(args.out), reconstruct=not args.no_reconstruct, overwrite=args.overwrite
        )
    if args.json:
        print(json.dumps(summary))
    else:
        c = summary["counters"]
        rec = ", ".join(f"{k}={v}" for k, v in c.items() if k != "attempts") or "nothing"
        print(
            f"scan {summary['scan_id']}: {summary['frames']} frames in "
            f"{summary['device_sequence_ms']:.1f} ms device time -> {summary['out']}"
        )
        if "points" in summary:
            print(f"  cloud.ply: {summary['points']} points")
        print(f"  recovered from: {rec}")
        if "warning" in summary:
            print(f"  warning: {summary['warning']}", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scan", help="scan once: capture folder + cloud.ply")
    p.add_argument("--device", default="sim://", help="device URL (sim://, usb://, oak://, replay://)")
    p.add_argument("--out", required=True, help="output capture folder")
    p.add_argument("--no-reconstruct", action="store_true", help="save the capture only")
    p.add_argument("--overwrite", action="store_true", help="replace an existing folder")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
