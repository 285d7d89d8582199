"""Per-view poses of a fused mesh (``MESH.views.json``) and points given as a pixel of a view.

``scanner fuse`` writes, next to ``MESH.ply``, the sidecar ``MESH.ply.views.json``::

    {"format": "sl-fusion-views", "version": 1, "mesh": "<file name of the mesh>",
     "frame": "left camera optical frame of the first view, mm",
     "views": [{"input": "<as given>", "path": "<absolute path or null>", "registered": bool,
                "pose": 4x4 or null, "camera": {"K": 3x3, "dist": [k1, k2, p1, p2, k3...]} or null}]}

``pose`` maps the view's left camera frame into the mesh's frame (mm).  ``camera`` is the
view's left camera (a capture folder's calibration, or the daemon's for ``--stream``); null for
a cloud PLY, whose pixel rays are then read off the cloud itself.

:func:`pixel_ray` gives the left-camera ray of pixel (u, v) of a view (OpenCV pixel centres on
integers): with a camera model, undistorted with OpenCV; for a cloud PLY with ``pixel_0`` /
``pixel_1`` fields, the normalised coordinates (x/z, y/z) of the cloud's points at the pixels
within 4 px are fitted by a quadratic in (u, v) (the undistortion is smooth; at least 6
points needed).  :func:`pixel_point` intersects that ray, moved into the mesh's frame, with the
mesh (first hit).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import CaptureFormatError, ParameterError
from scanner.fsutil import atomic_write_text

__all__ = ["VIEWS_FORMAT", "find_view", "pixel_point", "pixel_ray", "read_views", "views_path",
           "write_views"]

log = logging.getLogger("scanner.fusion.viewpose")

VIEWS_FORMAT = "sl-fusion-views"


def views_path(mesh: str | Path) -> Path:
    """The sidecar of a mesh: ``MESH.ext.views.json``."""
    m = Path(mesh)
    return m.with_name(m.name + ".views.json")


def camera_of_input(path: str | Path) -> dict[str, Any] | None:
    """The left camera (K, dist) of a capture folder's calibration; None for anything else."""
    p = Path(path)
    cal = p / "calibration.yaml"
    if not (p.is_dir() and cal.is_file()):
        return None
    from scanner.calib import load_calibration

    c = load_calibration(cal)
    return {"K": np.asarray(c.K1, float).tolist(), "dist": np.asarray(c.D1, float).ravel().tolist()}


def write_views(mesh: str | Path, views: list[dict[str, Any]], inputs: list[str | None],
                cameras: list[dict[str, Any] | None] | None = None) -> Path:
    """Write the sidecar of ``mesh`` atomically; ``views``: the fusion report's per-view dicts
    (``input``, ``registered``, ``pose``), ``inputs``: each view's path (None: not a file)."""
    cams = cameras if cameras is not None else [None] * len(views)
    doc = {"format": VIEWS_FORMAT, "version": 1, "mesh": Path(mesh).name,
           "frame": "left camera optical frame of the first view, mm",
           "views": [{"input": v["input"] if path is None else str(path),
                      "path": None if path is None else str(Path(path).resolve()),
                      "registered": bool(v["registered"]), "pose": v["pose"], "camera": cam}
                     for v, path, cam in zip(views, inputs, cams)]}
    out = views_path(mesh)
    atomic_write_text(out, json.dumps(doc, indent=1) + "\n")
    return out


def read_views(mesh: str | Path) -> dict[str, Any]:
    """The sidecar of ``mesh``; ParameterError naming it when missing or not ours."""
    p = views_path(mesh)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError as exc:
        raise ParameterError(f"{p}: no per-view poses next to {mesh} (written by scanner fuse); "
                             "a point given as --view/--px needs them") from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise CaptureFormatError(f"{p}: not a readable views file ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != VIEWS_FORMAT \
            or not isinstance(doc.get("views"), list):
        raise CaptureFormatError(f"{p}: not a {VIEWS_FORMAT} file")
    return doc


def find_view(doc: dict[str, Any], view: str) -> dict[str, Any]:
    """The entry of ``view`` (a path as given to fuse, the same file elsewhere, its name or the
    view's index); ParameterError listing the views otherwise."""
    views = doc["views"]
    if view.isdigit() and int(view) < len(views):
        return dict(views[int(view)])
    res = str(Path(view).resolve())
    hit = [v for v in views if v.get("path") == res] or [v for v in views if v.get("input") == view] \
        or [v for v in views if Path(str(v.get("input"))).name == Path(view).name]
    if len(hit) != 1:
        names = ", ".join(f"{k}: {v.get('input')}" for k, v in enumerate(views))
        what = "ambiguous among" if hit else "not one of"
        raise ParameterError(f"--view {view}: {what} the fused views ({names})")
    return dict(hit[0])


def _cloud_ray(path: Path, u: float, v: float, radius: float = 4.0) -> np.ndarray:
    from scanner.pointcloud import read_ply

    try:
        c = read_ply(path)
    except (OSError, ValueError, KeyError) as exc:
        raise CaptureFormatError(f"{path}: not a readable point cloud PLY ({exc})") from exc
    if "pixel_0" not in c.fields or "pixel_1" not in c.fields:
        raise ParameterError(f"--view {path}: the cloud has no pixel fields; give its capture folder")
    pu = c.fields["pixel_0"].astype(np.float64)
    pv = c.fields["pixel_1"].astype(np.float64)
    sel = (np.abs(pu - u) <= radius) & (np.abs(pv - v) <= radius)
    P = np.asarray(c.points, np.float64)[sel]
    ok = np.all(np.isfinite(P), axis=1) & (P[:, 2] > 0)
    if ok.sum() < 6:
        raise ParameterError(f"--px {u:g},{v:g}: {int(ok.sum())} points of {path} within {radius:g} px, "
                             "too few to read the pixel's ray (>= 6); give its capture folder")
    du, dv = pu[sel][ok] - u, pv[sel][ok] - v
    A = np.column_stack([np.ones_like(du), du, dv, du * du, du * dv, dv * dv])
    xy = P[ok, :2] / P[ok, 2:3]
    coef, *_ = np.linalg.lstsq(A, xy, rcond=None)
    return np.array([coef[0, 0], coef[0, 1], 1.0])


def pixel_ray(entry: dict[str, Any], u: float, v: float) -> np.ndarray:
    """Unit direction (3,) of the left-camera ray of pixel (u, v) of a view, its own frame."""
    cam = entry.get("camera")
    if cam:
        import cv2

        K = np.asarray(cam["K"], np.float64)
        D = np.asarray(cam["dist"], np.float64)
        x = cv2.undistortPoints(np.array([[[u, v]]], np.float64), K, D,
                                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
        d = np.array([x[0, 0, 0], x[0, 0, 1], 1.0])
    else:
        path = entry.get("path")
        if not path or not Path(path).is_file():
            raise ParameterError(f"view {entry.get('input')}: no camera model and no cloud file to read "
                                 "the pixel's ray from")
        d = _cloud_ray(Path(path), u, v)
    return d / np.linalg.norm(d)


def pixel_point(surface: Any, doc: dict[str, Any], view: str, u: float, v: float) -> np.ndarray:
    """The mesh point (3,) seen at pixel (u, v) of ``view``: its ray, moved by the view's pose
    into the mesh's frame, intersected with the mesh (first hit); ParameterError if it misses."""
    import open3d as o3d

    e = find_view(doc, view)
    if not e.get("registered") or e.get("pose") is None:
        raise ParameterError(f"--view {view}: this view was not registered, it has no pose")
    T = np.asarray(e["pose"], np.float64)
    d = T[:3, :3] @ pixel_ray(e, u, v)
    o = T[:3, 3]
    ray = np.concatenate([o, d]).astype(np.float32)[None]
    t = float(surface.scene.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
    if not np.isfinite(t):
        raise ParameterError(f"--px {u:g},{v:g} of view {view}: the pixel's ray misses {surface.name}")
    return o + t * d
