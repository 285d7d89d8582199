"""What the page receives over its WebSocket: JSON text messages and binary array packets.

Binary packet layout (all little-endian)::

    uint32  header length L (bytes)
    L bytes UTF-8 JSON header: {"type": ..., "arrays": [{"name", "dtype", "shape", "offset",
            "nbytes"}], ...}; offsets count from the first byte after the header's padding
    0..3    zero bytes, so the arrays start on a 4-byte boundary
    arrays  each at its offset, C order, dtype "<f4", "<u2", "<i2" or "|u1" (padded to 4 bytes)

``cloud`` packets carry ``points`` (int16 (N, 3), multiples of ``points_step_mm`` = 1/16 mm,
left camera optical frame; points beyond +-2047 mm or non-finite are left out) and
``confidence`` (float32 (N,), 0..1) and, from units with ground truth, ``error_mm`` (float32
(N,), mm, NaN where no truth), decimated to at most :data:`MAX_VIEW_POINTS` points
(every k-th point; the header keeps the full ``points_total``).  ``preview`` packets carry
the daemon's preview images unchanged (daemon/preview.py).
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import numpy as np

from scanner.stream import CloudMessage, PreviewMessage, now_us

__all__ = ["MAX_VIEW_POINTS", "cloud_packet", "json_text", "pack", "preview_packet"]

#: the page draws at most this many points of a cloud (WebGL handles more, the link is the limit)
MAX_VIEW_POINTS = 150_000
#: cloud points cross to the page as int16 multiples of this (mm): 1/16 mm steps, +-2047 mm
POINT_STEP_MM = 1.0 / 16.0

_PAGE_DTYPES = {"<f4", "<u2", "|u1", "<i2"}


def json_text(obj: dict[str, Any]) -> str:
    """One JSON text message (NaN/Infinity become null so the browser's JSON.parse accepts it)."""
    return json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False, default=str)


def _finite(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    return v


def pack(header: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytes:
    """One binary packet (layout in the module docstring)."""
    descr, blobs, offset = [], [], 0
    for name, arr in arrays.items():
        a = np.ascontiguousarray(arr)
        if a.dtype.str not in _PAGE_DTYPES:
            a = a.astype(np.float32)
        raw = a.tobytes()
        pad = (-len(raw)) % 4
        descr.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset,
                      "nbytes": len(raw)})
        blobs.append(raw + b"\0" * pad)
        offset += len(raw) + pad
    head = json_text({**header, "arrays": descr}).encode("utf-8")
    head_pad = (-(4 + len(head))) % 4
    return b"".join([struct.pack("<I", len(head)), head, b"\0" * head_pad, *blobs])


def cloud_packet(msg: CloudMessage, max_points: int = MAX_VIEW_POINTS) -> bytes:
    """A ``cloud`` packet of one stream cloud (decimated, header keys kept)."""
    cloud = msg.cloud
    n = len(cloud)
    step = max(1, math.ceil(n / max_points)) if max_points > 0 else 1
    pts = np.asarray(cloud.points[::step], np.float32)
    q = np.rint(pts / POINT_STEP_MM)
    keep = np.all(np.abs(q) <= 32767, axis=1)
    keep &= np.isfinite(pts).all(axis=1)
    sel = slice(None) if keep.all() else keep
    arrays = {"points": q[sel].astype("<i2")}
    for name in ("confidence", "error_mm"):
        f = cloud.fields.get(name)
        if f is not None:
            arrays[name] = np.asarray(f[::step], np.float32).reshape(-1)[sel]
    h = {k: v for k, v in msg.header.items() if k != "fields"}
    h.update({"type": "cloud", "points_total": n, "points_shown": len(arrays["points"]),
              "decimation": step, "points_step_mm": POINT_STEP_MM,
              "received_us": msg.received_us, "packed_us": now_us()})
    return pack(h, arrays)


def preview_packet(msg: PreviewMessage) -> bytes:
    """A ``preview`` packet: the daemon's preview images as they came."""
    h = {k: v for k, v in msg.header.items() if k != "images"}
    h["type"] = "preview"
    return pack(h, dict(msg.images))
