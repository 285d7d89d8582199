"""``scanner fuse INPUT... --out MESH.ply [--json]``: a head model from several views.

INPUT is a cloud PLY (reconstruct / scan / record) or a capture folder.  No pose prior; the
first input defines the output frame (its left camera optical frame, mm).  The mesh is written
atomically (binary PLY, or OBJ / STL by the extension); with ``--json`` one object: ``views``
(per input: registered, fitness, residual_mm, pose 4x4 into the first view's frame, note),
``pairs``, ``vertices``, ``triangles``, ``coverage`` (share of fused points seen by two views or
more), ``timings_ms``.  Bad input: a one-line error naming the input, non-zero exit, nothing
written.  A view that does not register is reported and left out (docs/fusion.md).  Next to
the mesh, ``MESH.views.json`` holds each view's pose (and camera) for ``scanner measure --view``.

``scanner fuse --stream ENDPOINT [--control ENDPOINT] [--scan] [--views N | --until-coverage X]
--out MESH.ply`` fuses a running daemon's clouds as they arrive (scanner.fusion.live): one
progress line per view (registered, coverage, missing yaw sectors), lost scans and views that
do not register reported and skipped, the mesh written at the end.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import DeviceNotFoundError, ParameterError, ScannerError

__all__ = ["register", "run"]

log = logging.getLogger("scanner.commands.fuse")


def _print_result(args: argparse.Namespace, out: Path, s: dict[str, Any]) -> None:
    if args.json:
        print(json.dumps({"ok": True, "out": str(out), **s}))
        return
    for v in s["views"]:
        state = "registered" if v["registered"] else "LEFT OUT"
        print(f"{v['input']}: {state}, fitness {v['fitness']:.3f}, residual {v['residual_mm']} mm"
              + (f" ({v['note']})" if v["note"] else ""))
    print(f"{s['vertices']} vertices, {s['triangles']} triangles, {s['area_mm2']:.0f} mm2 -> {out} "
          f"(poses: {s['views_file']})")


def _wait_connected(c: Any, timeout_s: float) -> None:
    """Wait until the daemon's device is open (a simulated unit takes a while to come up)."""
    end = time.monotonic() + timeout_s
    while True:
        st = c.status()
        if (st.get("device") or {}).get("connected"):
            return
        if time.monotonic() > end:
            raise DeviceNotFoundError(f"the daemon's device is still not connected after {timeout_s:g} s "
                                      f"(state {st.get('state')})")
        time.sleep(0.5)


class _LeaseKeeper:
    """Renews the continuous request's lease from its own connection while the fusion works
    (a view takes longer than the lease; the subscription only renews it while iterated)."""

    def __init__(self, control: str, stream: str | None, request: int, period_s: float = 2.0) -> None:
        import threading

        self._stop = threading.Event()
        self._args = (control, stream, request, period_s)
        self._thread = threading.Thread(target=self._run, name="fuse-lease", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from scanner.client import ScannerClient

        control, stream, request, period = self._args
        with ScannerClient(control, stream) as c:
            while not self._stop.wait(period):
                try:
                    c.keepalive(request)
                except ScannerError as exc:  # the daemon is away: the lease ends the scanning
                    log.warning("lease keepalive failed: %s", exc)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


def run_stream(args: argparse.Namespace, out: Path) -> int:
    from scanner.client import ScannerClient
    from scanner.fusion import FuseParams, write_mesh
    from scanner.fusion.live import LiveFusion, fuse_stream
    from scanner.fusion.viewpose import write_views

    if args.inputs:
        raise ParameterError("give INPUT files or --stream, not both")
    if args.views is not None and args.views < 1:
        raise ParameterError(f"--views {args.views}: at least 1")
    if args.until_coverage is not None and not 0 < args.until_coverage <= 1:
        raise ParameterError(f"--until-coverage {args.until_coverage}: a share in (0, 1]")
    if args.views is None and args.until_coverage is None:
        raise ParameterError("--stream needs --views N or --until-coverage X (when to stop)")
    control = args.control or "tcp://127.0.0.1:5560"
    lf = LiveFusion(FuseParams(keep_closed=args.closed))
    records: list[dict[str, Any]] = []

    def say(text: str, rec: dict[str, Any]) -> None:
        records.append(rec)
        if args.json:
            print(json.dumps({"progress": rec}), flush=True)
        else:
            print(text, flush=True)

    with ScannerClient(control, args.stream) as c:
        sub = c.subscribe(events=True, timeout_s=args.timeout)
        req = None
        keeper: _LeaseKeeper | None = None
        try:
            if args.scan:
                _wait_connected(c, args.timeout)
                req = c.start_continuous(rate_hz=0)["request"]
                keeper = _LeaseKeeper(control, args.stream, req)
            info = fuse_stream(sub, lf, views=args.views, until_coverage=args.until_coverage, progress=say)
        finally:
            sub.close()
            if keeper is not None:
                keeper.stop()
            if req is not None:
                c.stop(req)
        cal = None
        if args.control or args.scan:  # the views' camera, for scanner measure --view (px:U,V)
            try:
                cal = c.get_calibration()
            except ScannerError as exc:
                print(f"scanner fuse: no camera model for the views ({exc})", file=sys.stderr)
    res = lf.finish()
    write_mesh(out, res.mesh)
    cam = None
    if cal is not None:
        cam = {"K": np.asarray(cal.K1, float).tolist(), "dist": np.asarray(cal.D1, float).ravel().tolist()}
    vf = write_views(out, res.views, [None] * len(res.views), [cam] * len(res.views))
    s = res.summary()
    s["views_file"] = str(vf)
    s["lost_scans"] = info["lost_scans"]
    s["per_view_work_ms"] = [round(r.work_ms, 1) for r in lf.reports]
    _print_result(args, out, s)
    if args.views is not None and lf.registered < args.views:
        print(f"scanner fuse: the stream ended after {lf.registered} registered view(s), "
              f"{args.views} asked for", file=sys.stderr)
        return 1
    return 0


def run(args: argparse.Namespace) -> int:
    from scanner.fusion import FuseParams, FusionError, fuse, load_views, write_mesh
    from scanner.fusion.viewpose import camera_of_input, write_views

    out = Path(args.out)
    if out.suffix.lower() not in (".ply", ".obj", ".stl"):
        raise ParameterError(f"--out {out}: expected a .ply, .obj or .stl file name")
    if args.stream:
        return run_stream(args, out)
    if args.views is not None or args.until_coverage is not None or args.scan or args.control:
        raise ParameterError("--views, --until-coverage, --scan and --control go with --stream")
    if not args.inputs:
        raise ParameterError("no INPUT given (cloud PLYs or capture folders)")
    t0 = time.perf_counter()
    views = load_views(list(args.inputs))
    t_load = (time.perf_counter() - t0) * 1e3
    res = fuse(views, FuseParams(keep_closed=args.closed))
    if len(res.mesh.triangles) == 0:
        raise FusionError("the fused surface is empty")
    write_mesh(out, res.mesh)
    vf = write_views(out, res.views, list(args.inputs), [camera_of_input(p) for p in args.inputs])
    s = res.summary()
    s["views_file"] = str(vf)
    s["timings_ms"] = {"load": round(t_load, 1), **s["timings_ms"]}
    s["coverage"] = round(s["fused_points_seen_twice"] / max(1, s["fused_points"]), 4)
    _print_result(args, out, s)
    left = [v for v in s["views"] if not v["registered"]]
    if left:
        print(f"scanner fuse: {len(left)} view(s) left out: " + ", ".join(v["input"] for v in left),
              file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fuse", help="fuse several views into one mesh of the surface they saw (mm)")
    p.add_argument("inputs", nargs="*", metavar="INPUT",
                   help="cloud PLYs or capture folders; the first sets the frame")
    p.add_argument("--out", required=True, help="output mesh (.ply binary, .obj or .stl), mm")
    p.add_argument("--closed", action="store_true",
                   help="a closed (watertight) screened-Poisson surface instead (slow)")
    p.add_argument("--stream", default=None, metavar="ENDPOINT",
                   help="fuse a running daemon's clouds as they arrive (its stream endpoint)")
    p.add_argument("--control", default=None, metavar="ENDPOINT",
                   help="the daemon's control endpoint (default tcp://127.0.0.1:5560; with --stream)")
    p.add_argument("--scan", action="store_true",
                   help="ask the daemon to scan continuously meanwhile (stopped at the end)")
    p.add_argument("--views", type=int, default=None, metavar="N", help="stop after N registered views")
    p.add_argument("--until-coverage", type=float, default=None, metavar="X",
                   help="stop once this share (0..1] of the 30-deg yaw sectors has been seen")
    p.add_argument("--timeout", type=float, default=120.0,
                   help="give up after this long without a stream message (s)")
    p.add_argument("--json", action="store_true", help="print one JSON object (and progress lines)")
    p.set_defaults(func=run)
