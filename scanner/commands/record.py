"""``scanner record --endpoint E --out DIR``: save the daemon's stream, one PLY per scan.

Each cloud becomes ``DIR/scan_<session>_<scan id>.ply`` plus ``.json`` holding the stream
header (timestamps, calibration id, layout); ``DIR/events.jsonl`` collects the events.  Stops
after ``--count`` clouds, ``--duration`` seconds or Ctrl-C; ``--scan`` asks for the scans too.
``--format mcap`` writes one ROS 2 MCAP file instead (scanner/commands/record_mcap.py).
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import signal
import sys
import time
from pathlib import Path
from typing import Any

import zmq

from scanner.errors import DeviceTimeoutError, ParameterError, ScannerError

__all__ = ["SESSION_RE", "ScanGaps", "record", "register", "run", "safe_stem"]

log = logging.getLogger("scanner.record")

#: a daemon session as docs/formats.md defines it: 16 lower-case hex digits
SESSION_RE = re.compile(r"[0-9a-f]{16}")


def safe_stem(header: dict[str, Any]) -> str | None:
    """``scan_<session>_<scan id>`` from a cloud header, or None if a name is not as documented.

    The names come from the wire, so they are checked before they become a file name: the
    session must be 16 lower-case hex digits and the scan id a non-negative integer.
    """
    session, sid = header.get("session"), header.get("scan_id")
    if not isinstance(session, str) or not SESSION_RE.fullmatch(session):
        return None
    if isinstance(sid, bool) or not isinstance(sid, int) or not 0 <= sid < 10**12:
        return None
    return f"scan_{session}_{sid:06d}"


class ScanGaps:
    """Scan ids missing from what was received, per daemon session.

    The daemon numbers the clouds it publishes 1, 2, ... per session; an id between two received
    ones that was neither received nor reported by a ``scan_failed`` event (a processing failure
    names its scan id) was published while this recorder was not listening (or the stream's
    high-water mark dropped it).
    """

    def __init__(self) -> None:
        self._seen: dict[str, set[int]] = {}
        self._failed: dict[str, set[int]] = {}

    def see(self, session: Any, scan_id: int) -> None:
        self._seen.setdefault(str(session), set()).add(int(scan_id))

    def failed(self, session: Any, scan_id: Any) -> None:
        if isinstance(scan_id, int) and not isinstance(scan_id, bool):
            self._failed.setdefault(str(session), set()).add(scan_id)

    def missing(self) -> list[int]:
        """The missing scan ids (every session's, ascending per session)."""
        out: list[int] = []
        for session, ids in self._seen.items():
            skip = ids | self._failed.get(session, set())
            out += [i for i in range(min(ids), max(ids) + 1) if i not in skip]
        return out


def _ranges(ids: list[int], limit: int) -> list[str]:
    """``[3, 4, 5, 9]`` -> ``["3-5", "9"]`` (at most ``limit`` entries, then ``"..."``)."""
    runs: list[list[int]] = []
    for i in ids:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    text = [f"{a}" if a == b else f"{a}-{b}" for a, b in runs]
    return text[:limit] + (["..."] if len(text) > limit else [])


def _resubscribe(client: Any, end: float | None) -> Any:
    """A new subscription after a stream failure, retried (1 s apart) until ``end``."""
    while True:
        try:
            return client.subscribe(events=True, timeout_s=1.0)
        except (DeviceTimeoutError, zmq.ZMQError) as exc:
            if end is not None and time.monotonic() >= end:
                raise
            log.warning("cannot subscribe to the stream yet (%s): trying again", exc)
            time.sleep(1.0)


def record(client: Any, out: Path, *, count: int | None, duration_s: float | None, request: str | None,
           rate_hz: float | None = None, quiet: bool = False) -> dict[str, Any]:
    """Write clouds from ``client``'s stream into ``out``; returns a summary dict.

    Each cloud's PLY and header JSON are written atomically (PLY first: a header means its
    cloud is complete); ``events.jsonl`` is flushed after every line.  Continuous scanning
    started here (``request="continuous"``) is stopped on every way out (Ctrl-C, SIGTERM once
    :func:`run` maps it, errors); if even that fails, the daemon's lease ends it.
    """
    from scanner.fsutil import atomic_write_text, sweep_stale
    from scanner.pointcloud import write_ply
    from scanner.stream import CloudMessage

    out.mkdir(parents=True, exist_ok=True)
    sweep_stale(out, ".scan_")  # temporaries of a recorder killed earlier
    saved, failed, rejected, reconnects = 0, 0, 0, 0
    gaps = ScanGaps()
    interrupted = False
    started: int | None = None
    sub = client.subscribe(events=True, timeout_s=1.0)
    try:
        if request == "count":
            client.request("scan", {"count": int(count or 1)})
        elif request == "continuous":
            started = int(client.start_continuous(rate_hz)["request"])
        end = None if duration_s is None else time.monotonic() + duration_s
        # line-buffered and flushed per event: a kill loses at most the line being written
        with open(out / "events.jsonl", "a", encoding="utf-8", buffering=1) as ev_file:
            while (count is None or saved < count) and (end is None or time.monotonic() < end):
                if started is not None and client.continuous_request is None:
                    log.warning("continuous request %d has ended on the daemon: recording stops", started)
                    started = None
                    break
                left = 1.0 if end is None else min(1.0, max(end - time.monotonic(), 0.0))
                try:
                    msg = sub.poll(left)
                except zmq.ZMQError as exc:  # a real failure of the stream socket: open a new one
                    reconnects += 1
                    log.warning("stream subscription failed (%s): subscribing again; clouds published "
                                "meanwhile are lost and reported by scan id", exc)
                    sub.close()
                    sub = _resubscribe(client, end)
                    continue
                if msg is None:  # a quiet second: the same subscription stays open
                    continue
                if isinstance(msg, CloudMessage):
                    h = msg.header
                    stem = safe_stem(h)
                    if stem is None:
                        rejected += 1
                        log.warning("dropped a cloud whose session %r / scan id %r is not as documented "
                                    "(16 hex digits / integer)", str(h.get("session"))[:40],
                                    str(h.get("scan_id"))[:20])
                        continue
                    write_ply(out / f"{stem}.ply", msg.cloud,
                              comments=[f"scan_id {msg.scan_id}",
                                        f"device_serial {h.get('device_serial', '')}",
                                        f"calibration_id {h.get('calibration_id', '')}"])
                    atomic_write_text(out / f"{stem}.json", json.dumps(h, indent=2) + "\n")
                    saved += 1
                    gaps.see(h.get("session"), msg.scan_id)
                    if not quiet:
                        print(f"scan {msg.scan_id}: {len(msg.cloud)} points -> {stem}.ply", file=sys.stderr)
                else:
                    ev_file.write(json.dumps(msg) + "\n")
                    ev_file.flush()
                    if msg.get("type") == "scan_failed":
                        failed += 1
                        gaps.failed(msg.get("session"), msg.get("scan_id"))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        sub.close()
        if started is not None:
            try:
                client.stop(request=started)
            except (ScannerError, OSError) as exc:
                log.warning("could not stop continuous request %d (%s): the daemon ends it when its "
                            "lease lapses", started, exc)
    missing = gaps.missing()
    if missing:
        log.warning("%d scan id(s) published by the daemon were not received: %s", len(missing),
                    _ranges(missing, 20))
    summary = {"ok": True, "saved": saved, "failed": failed, "rejected": rejected,
               "dropped": client.dropped, "missing": len(missing), "missing_ids": _ranges(missing, 100),
               "reconnects": reconnects, "out": str(out)}
    if interrupted:
        summary["interrupted"] = True
    return summary


class _Terminated(KeyboardInterrupt):
    """SIGTERM / SIGHUP, raised in the main thread so ``record`` winds down as on Ctrl-C."""


def _on_signal(signum: int, _frame: object) -> None:
    raise _Terminated(f"signal {signum}")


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
    import threading

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, _on_signal)
    with ScannerClient(args.endpoint, args.stream, keys=keys) as c:
        try:
            if args.format == "mcap":
                from scanner.commands.record_mcap import record_mcap

                summary = record_mcap(c, Path(args.out), count=args.count, duration_s=args.duration,
                                      request=request, rate_hz=args.rate, quiet=args.json, frames=args.frames)
            else:
                summary = record(c, Path(args.out), count=args.count, duration_s=args.duration,
                                 request=request, rate_hz=args.rate, quiet=args.json)
        except KeyboardInterrupt:  # before recording began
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
