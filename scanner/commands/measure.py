"""``scanner measure MESH ...``: distances, angles, geodesics, areas and volumes on a mesh (mm).

Points are ``X,Y,Z`` (mm, the mesh's frame), names from ``--landmarks FILE.json`` (an object
of name -> [x, y, z], e.g. truth/landmarks.json of a simulated session), or pixels of an input
view: ``px:U,V`` (a pixel of ``--view VIEW``) or ``px:VIEW:U,V`` (VIEW: the input as given to
``scanner fuse``, its file name, or its index) - the left-camera ray of the pixel, moved by the
view's pose from ``MESH.views.json`` (written by ``scanner fuse``), intersected with the mesh.
3-D points are snapped to the surface (farther than ``--max-snap`` from it: an error).
``--view VIEW --px U,V`` alone prints the mesh point of that pixel.  One measurement per call:

    --distance A B [--axis X,Y,Z]   straight (or projected on the axis) distance
    --angle A VERTEX C              angle at VERTEX (deg)
    --geodesic A B                  distance along the surface
    --area P1 P2 P3 ...             area of the region bounded by the closed polygon
    --volume OTHER_MESH P1 P2 ...   volume from MESH to OTHER_MESH over the polygon region, OTHER
                                    registered on MESH outside the region (mm^3 and ml)

``--json`` prints one object.  Bad input: a one-line error naming it, non-zero exit.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import ParameterError

__all__ = ["register", "run"]


def _pixel(text: str, args: argparse.Namespace, surface: Any) -> np.ndarray:
    """``px:U,V`` / ``px:VIEW:U,V`` -> the mesh point seen at that pixel (mm)."""
    from scanner.fusion.viewpose import pixel_point, read_views

    body = text[3:]
    view, _, uv = body.rpartition(":")
    view = view or args.view
    if not view:
        raise ParameterError(f"point {text!r}: a pixel needs --view VIEW (or px:VIEW:U,V)")
    try:
        u, v = (float(x) for x in uv.split(","))
    except ValueError as exc:
        raise ParameterError(f"point {text!r}: the pixel must be U,V (px)") from exc
    if not (np.isfinite(u) and np.isfinite(v)):
        raise ParameterError(f"point {text!r}: the pixel must be finite")
    if args._views_doc is None:
        args._views_doc = read_views(args.mesh)
    return pixel_point(surface, args._views_doc, view, u, v)


def _point(text: str, named: dict[str, Any], args: argparse.Namespace | None = None,
           surface: Any = None) -> np.ndarray:
    if text.startswith("px:") and args is not None:
        return _pixel(text, args, surface)
    if text in named:
        return np.asarray(named[text], np.float64)
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ParameterError(f"point {text!r} is neither X,Y,Z (mm) nor a landmark name"
                             + (f" (known: {', '.join(sorted(named))})" if named else ""))
    return v


def run(args: argparse.Namespace) -> int:
    from scanner.fusion import measure as m

    named: dict[str, Any] = {}
    if args.landmarks:
        try:
            named = json.loads(Path(args.landmarks).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ParameterError(f"--landmarks {args.landmarks}: not a readable JSON object ({exc})") from exc
    args._views_doc = None
    ops = [k for k in ("distance", "angle", "geodesic", "area", "volume") if getattr(args, k)]
    if args.px is not None and not ops:
        ops = ["point"]
    if len(ops) != 1:
        raise ParameterError("give exactly one of --distance, --angle, --geodesic, --area, --volume "
                             "(or --view VIEW --px U,V alone for the point of a pixel)")
    op = ops[0]
    s = m.load_mesh(args.mesh, args.max_snap)
    out: dict[str, Any] = {"ok": True, "mesh": args.mesh, "measure": op}
    if op == "point":
        q = _pixel("px:" + args.px, args, s)
        out.update({"value": np.round(q, 4).tolist(), "unit": "mm", "view": args.view, "px": args.px})
        print(json.dumps(out) if args.json else f"point {q[0]:.4f},{q[1]:.4f},{q[2]:.4f} mm")
        return 0
    if args.px is not None:
        raise ParameterError("--px goes alone; inside a measurement write the point as px:U,V")
    if op == "volume":
        other, *poly_txt = args.volume
        pts = s.snap([_point(t, named, args, s) for t in poly_txt], "polygon point")
        vol, info = m.volume_between(s, m.load_mesh(other, args.max_snap), pts)
        out.update({"value": vol, "unit": "mm3", "ml": vol / 1000.0, "other": other, **info})
        text = f"volume {vol:.2f} mm3 ({vol / 1000:.4f} ml) over {info['region_area_mm2']:.1f} mm2"
    else:
        txt = getattr(args, op)
        need = {"distance": 2, "angle": 3, "geodesic": 2}.get(op)
        if need is not None and len(txt) != need:
            raise ParameterError(f"--{op} takes {need} points, got {len(txt)}")
        pts = s.snap([_point(t, named, args, s) for t in txt])
        if op == "distance":
            axis = _point(args.axis, {}) if args.axis else None
            val = m.distance(pts[0], pts[1], axis)
            unit = "mm"
        elif op == "angle":
            val, unit = m.angle(pts[0], pts[1], pts[2]), "deg"
        elif op == "geodesic":
            val, _path = m.geodesic(s, pts[0], pts[1])
            unit = "mm"
        else:
            val, unit = m.area(s, pts), "mm2"
        out.update({"value": val, "unit": unit, "points_mm": np.round(pts, 4).tolist()})
        text = f"{op} {val:.3f} {unit}"
    print(json.dumps(out) if args.json else text)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("measure", help="measure a mesh: distance, angle, geodesic, area, volume (mm)")
    p.add_argument("mesh", help="triangle mesh (.ply, .obj, .stl), mm")
    p.add_argument("--landmarks", default=None, help="JSON object of named points (mm)")
    p.add_argument("--distance", nargs="+", metavar="P", help="two points")
    p.add_argument("--axis", default=None, metavar="X,Y,Z", help="project --distance on this axis")
    p.add_argument("--angle", nargs="+", metavar="P", help="three points, the vertex second")
    p.add_argument("--geodesic", nargs="+", metavar="P", help="two points")
    p.add_argument("--area", nargs="+", metavar="P", help="closed polygon of 3+ points")
    p.add_argument("--volume", nargs="+", metavar="ARG", help="OTHER_MESH then a closed polygon of 3+ points")
    p.add_argument("--view", default=None, metavar="VIEW",
                   help="the input view (as given to scanner fuse, its file name or index) of px:U,V points")
    p.add_argument("--px", default=None, metavar="U,V", help="with --view alone: print the point of a pixel")
    p.add_argument("--max-snap", type=float, default=5.0, help="largest point-to-surface distance (mm)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
