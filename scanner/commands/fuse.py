"""``scanner fuse INPUT... --out MESH.ply [--json]``: a head model from several views.

INPUT is a cloud PLY (reconstruct / scan / record) or a capture folder.  No pose prior; the
first input defines the output frame (its left camera optical frame, mm).  The mesh is written
atomically (binary PLY, or OBJ / STL by the extension); with ``--json`` one object: ``views``
(per input: registered, fitness, residual_mm, pose 4x4 into the first view's frame, note),
``pairs``, ``vertices``, ``triangles``, ``coverage`` (share of fused points seen by two views or
more), ``timings_ms``.  Bad input: a one-line error naming the input, non-zero exit, nothing
written.  A view that does not register is reported and left out (docs/fusion.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from scanner.errors import ParameterError

__all__ = ["register", "run"]


def run(args: argparse.Namespace) -> int:
    from scanner.fusion import FuseParams, FusionError, fuse, load_view, write_mesh

    out = Path(args.out)
    if out.suffix.lower() not in (".ply", ".obj", ".stl"):
        raise ParameterError(f"--out {out}: expected a .ply, .obj or .stl file name")
    if not args.inputs:
        raise ParameterError("no INPUT given (cloud PLYs or capture folders)")
    t0 = time.perf_counter()
    views = [load_view(p) for p in args.inputs]
    t_load = (time.perf_counter() - t0) * 1e3
    res = fuse(views, FuseParams(keep_closed=args.closed))
    if len(res.mesh.triangles) == 0:
        raise FusionError("the fused surface is empty")
    write_mesh(out, res.mesh)
    s = res.summary()
    s["timings_ms"] = {"load": round(t_load, 1), **s["timings_ms"]}
    s["coverage"] = round(s["fused_points_seen_twice"] / max(1, s["fused_points"]), 4)
    if args.json:
        print(json.dumps({"ok": True, "out": str(out), **s}))
    else:
        for v in s["views"]:
            state = "registered" if v["registered"] else "LEFT OUT"
            print(f"{v['input']}: {state}, fitness {v['fitness']:.3f}, residual {v['residual_mm']} mm"
                  + (f" ({v['note']})" if v["note"] else ""))
        print(f"{s['vertices']} vertices, {s['triangles']} triangles, {s['area_mm2']:.0f} mm2 -> {out} "
              f"({s['timings_ms']['total'] / 1e3:.1f} s)")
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
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
