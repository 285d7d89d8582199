"""``scanner record --endpoint E --out DIR``: save the daemon's stream, one PLY per scan.

Each cloud becomes ``DIR/scan_<session>_<scan id>.ply`` plus ``.json`` holding the stream
header (timestamps, calibration id, layout); ``DIR/events.jsonl`` collects the events.  Stops
after ``--count`` clouds, ``--duration`` seconds or Ctrl-C; ``--scan`` asks for the scans too.
``--format mcap`` writes one ROS 2 MCAP file instead (scanner/commands/record_mcap.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from scanner.errors import ParameterError

__all__ = ["record", "register", "run"]


def record(client, out: Path, *, count: int | None, duration_s: float | None, request: str | None,
           rate_hz: float | None = None, quiet: bool = False) -> dict:
    """Write clouds from ``client``'s stream into ``out``; returns a summary dict."""
    from scanner.pointcloud import write_ply
    from scanner.stream import CloudMessage

    out.mkdir(parents=True, exist_ok=True)
    sub = client.subscribe(events=True, timeout_s=1.0)
    if request == "count":
        client.request("scan", {"count": int(count or 1)})
    elif request == "continuous":
        client.start_continuous(rate_hz)
    end = None if duration_s is None else time.monotonic() + duration_s
    saved, failed = 0, 0
    with sub, open(out / "events.jsonl", "a", encoding="utf-8") as ev_file:
        while (count is None or saved < count) and (end is None or time.monotonic() < end):
            try:
                msg = next(sub)
            except StopIteration:  # a quiet second: open a new one and go on
                sub.close()
                sub = client.subscribe(events=True, timeout_s=1.0)
                continue
            if isinstance(msg, CloudMessage):
                h = msg.header
                stem = f"scan_{h.get('session', 'x')}_{msg.scan_id:06d}"
                write_ply(out / f"{stem}.ply", msg.cloud,
                          comments=[f"scan_id {msg.scan_id}", f"device_serial {h.get('device_serial', '')}",
                                    f"calibration_id {h.get('calibration_id', '')}"])
                (out / f"{stem}.json").write_text(json.dumps(h, indent=2) + "\n")
                saved += 1
                if not quiet:
                    print(f"scan {msg.scan_id}: {len(msg.cloud)} points -> {stem}.ply", file=sys.stderr)
            else:
                ev_file.write(json.dumps(msg) + "\n")
                failed += msg.get("type") == "scan_failed"
    if request == "continuous":
        client.stop()
    return {"ok": True, "saved": saved, "failed": failed, "dropped": client.dropped, "out": str(out)}


def run(args: argparse.Namespace) -> int:
    from scanner.client import ClientKeys, ScannerClient

    keys = None
    if args.key or args.server_key:
        if not (args.key and args.server_key):
            raise ParameterError("CURVE needs both --key (client .key_secret) and --server-key (server .key)")
        keys = ClientKeys(args.key, args.server_key)
    request = "count" if args.scan else ("continuous" if args.continuous else None)
    if args.scan and args.count is None:
        args.count = 1
    with ScannerClient(args.endpoint, args.stream, keys=keys) as c:
        try:
            if args.format == "mcap":
                from scanner.commands.record_mcap import record_mcap

                summary = record_mcap(c, Path(args.out), count=args.count, duration_s=args.duration,
                                      request=request, rate_hz=args.rate, quiet=args.json, frames=args.frames)
            else:
                summary = record(c, Path(args.out), count=args.count, duration_s=args.duration,
                                 request=request, rate_hz=args.rate, quiet=args.json)
        except KeyboardInterrupt:
            summary = {"ok": True, "interrupted": True, "dropped": c.dropped}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"saved {summary.get('saved', '?')} scan(s) to {args.out} "
              f"({summary.get('dropped', 0)} missed in the stream)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="save the daemon's cloud stream (PLY + header JSON per scan)")
    p.add_argument("--endpoint", default="tcp://127.0.0.1:5560", help="daemon control endpoint")
    p.add_argument("--stream", default=None, help="stream endpoint (default: asked from the daemon)")
    p.add_argument("--out", required=True, help="output folder (--format mcap: FILE.mcap or a folder)")
    p.add_argument("--format", choices=("ply", "mcap"), default="ply",
                   help="ply: PLY + header JSON per scan; mcap: one ROS 2 MCAP file (PointCloud2, "
                        "CameraInfo, events; docs/formats.md)")
    p.add_argument("--frames", action="store_true",
                   help="--format mcap: also record raw frames as Images (the daemon must publish_raw)")
    p.add_argument("--count", type=int, default=None, help="stop after this many clouds")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--scan", action="store_true", help="request --count scans (default 1) from the daemon")
    p.add_argument("--continuous", action="store_true", help="start continuous scanning, stop at the end")
    p.add_argument("--rate", type=float, default=None, help="rate for --continuous (Hz)")
    p.add_argument("--key", default=None, help="client .key_secret file (CURVE)")
    p.add_argument("--server-key", default=None, help="server public .key file (CURVE)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=run)
