"""What the page receives over its WebSocket: JSON text messages and binary array packets.

Binary packet layout (all little-endian)::

    uint32  header length L (bytes)
    L bytes UTF-8 JSON header: {"type": ..., "arrays": [{"name", "dtype", "shape", "offset",
            "nbytes"}], ...}; offsets count from the first byte after the header's padding
    0..3    zero bytes, so the arrays start on a 4-byte boundary
    arrays  each at its offset, C order, dtype "<f4", "<u2", "<i2" or "|u1" (padded to 4 bytes)

``cloud`` packets carry ``points`` (int16 (N, 3), multiples of ``points_step_mm`` = 1/16 mm,
left camera optical frame; points beyond +-2047 mm or non-finite are left out),
``confidence`` (uint8 (N,), 0..1 as 0..255) and, from units with ground truth, ``error_mm``
(float32 (N,), mm, NaN where no truth), decimated to at most :data:`MAX_VIEW_POINTS` points
(every k-th point; the header keeps the scan's ``points_total`` and the overall ``decimation``;
the viewer receives the daemon's ``view`` clouds, already decimated to that bound).

A daemon ``preview`` becomes up to two packets: ``preview`` (:func:`preview_packet`) with
the camera images ``left``, ``right`` as uint8 display codes (:func:`camera_codes`: 0
under-exposed, 255 saturated, 1..254 the grey level; the histograms and the saturated and
under-exposed shares in the header, computed from the raw values) and ``maps``
(:func:`maps_packet`) with the decode maps of a scan preview: ``modulation``, ``phase``,
``wrapped``, ``depth`` as uint8 0..254 over the header's ``ranges[name]`` = [lo, hi], 255
where undefined; ``flags`` uint8 as they came.  Camera images are what refreshes fast; the
maps change once per scan and are sent at most :data:`MAPS_PERIOD_S` apart
(scanner.viewer.bridge), each quantised to the 256 colours the page shows anyway, so the
page draws them with one table look-up per pixel.
"""

from __future__ import annotations

import functools
import json
import math
import struct
from typing import Any

import numpy as np

from scanner.stream import CloudMessage, PreviewMessage, now_us

__all__ = ["HIST_BINS", "MAPS_PERIOD_S", "MAP_UNDEFINED", "MAX_VIEW_POINTS", "POINT_STEP_MM", "UNDER_EXPOSED",
           "camera_codes", "cloud_packet", "has_maps", "json_text", "map_range", "maps_packet", "pack",
           "preview_packet", "quantise_map"]

#: the page draws at most this many points of a cloud: 2 x 2 px splats of them cover what a
#: 640 x 420 canvas shows of a face, and the page's point loop pays per point (the daemon's
#: ``view`` clouds have the same bound, daemon.preview.VIEW_MAX_POINTS)
MAX_VIEW_POINTS = 30_000
#: decode maps go to a page at most this often (s): they change once per scan
MAPS_PERIOD_S = 0.5
#: camera display codes: at or below this share of full scale a pixel is under-exposed (code 0)
UNDER_EXPOSED = 0.02
#: bins of the camera histograms (over 0 .. 2^bit_depth - 1)
HIST_BINS = 128
#: the uint8 code of a decode-map pixel with no value (NaN)
MAP_UNDEFINED = 255
#: decode maps whose range is the 1st..99th percentile of their finite values; the others
#: have a fixed range (modulation 0..99th percentile, wrapped phase 0..2 pi)
_MAP_NAMES = ("modulation", "phase", "wrapped", "depth")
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
    """A ``cloud`` packet of one stream cloud (decimated, quantised, header keys kept)."""
    cloud = msg.cloud
    n = len(cloud)
    step = max(1, math.ceil(n / max_points)) if max_points > 0 else 1
    # the decimation first (a view), then one float32 pass over the points kept
    pts = np.asarray(cloud.points, np.float32)[::step]
    q = np.rint(pts * np.float32(1.0 / POINT_STEP_MM))
    with np.errstate(invalid="ignore"):
        keep = (np.abs(q) <= 32767).all(axis=1)  # NaN compares false: left out too
    sel = slice(None) if keep.all() else keep
    arrays = {"points": q[sel].astype("<i2")}
    conf = cloud.fields.get("confidence")
    if conf is not None:
        c = np.asarray(conf, np.float32).reshape(-1)[::step][sel]
        arrays["confidence"] = np.rint(np.clip(np.nan_to_num(c), 0, 1) * 255).astype(np.uint8)
    err = cloud.fields.get("error_mm")
    if err is not None:
        arrays["error_mm"] = np.asarray(err, np.float32).reshape(-1)[::step][sel]
    h = {k: v for k, v in msg.header.items() if k != "fields"}
    # a daemon view cloud (topic view) is already decimated: its header has the scan's count
    total, k0 = int(h.get("points_total", n)), int(h.get("decimation", 1))
    h.update({"type": "cloud", "points_total": total, "points_shown": len(arrays["points"]),
              "decimation": step * k0, "points_step_mm": POINT_STEP_MM,
              "received_us": msg.received_us, "packed_us": now_us()})
    return pack(h, arrays)


def map_range(name: str, img: np.ndarray) -> tuple[float, float]:
    """The colour range [lo, hi] of a decode map (units of the map; see :data:`_MAP_NAMES`)."""
    if name == "wrapped":
        return 0.0, float(2 * math.pi)
    v = img[np.isfinite(img)]
    if v.size > 20000:  # a sample is enough for percentiles of a display range
        v = v[:: v.size // 20000]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = (float(x) for x in np.percentile(v, (1, 99)))
    if name == "modulation":
        lo = 0.0
    return lo, hi if hi > lo else lo + 1.0


def quantise_map(img: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """uint8 codes of a float map: 0..254 over [lo, hi] (clipped), :data:`MAP_UNDEFINED` where NaN."""
    a = np.asarray(img, np.float32)
    scale = np.float32(254.0 / (hi - lo))
    with np.errstate(invalid="ignore"):
        code = np.clip((a - np.float32(lo)) * scale + np.float32(0.5), 0, 254)
    out = np.where(np.isfinite(a), code, MAP_UNDEFINED).astype(np.uint8)
    return out


@functools.lru_cache(maxsize=4)
def _camera_tables(bit_depth: int) -> tuple[np.ndarray, np.ndarray]:
    """(display code, histogram bin) of every uint16 value, for :func:`camera_codes`."""
    codes, _ = _camera_codes(np.arange(1 << 16, dtype=np.uint16), bit_depth, stats=False)
    full = (1 << int(bit_depth)) - 1
    bins = np.minimum(np.arange(1 << 16, dtype=np.uint32) * HIST_BINS // (full + 1), HIST_BINS - 1)
    return codes, bins.astype(np.uint8)


def camera_codes(raw: np.ndarray, bit_depth: int) -> tuple[np.ndarray, dict[str, Any]]:
    """(uint8 display codes, statistics) of one raw camera image (see module docstring).

    Statistics, from the raw values: ``histogram`` (:data:`HIST_BINS` counts over
    0 .. 2^bit_depth - 1), ``saturated`` and ``under_exposed`` (shares of the pixels at full
    scale and at or below :data:`UNDER_EXPOSED` of it).  uint16 images (what the daemon's
    previews carry) go through two look-up tables of all 65 536 values, the same codes and
    counts as the arithmetic at half its CPU (every camera preview passes here, 10-20 a second).
    """
    v = np.asarray(raw)
    if v.dtype != np.uint16 or not 1 <= int(bit_depth) <= 16:
        return _camera_codes(v, bit_depth)
    code_of, bin_of = _camera_tables(int(bit_depth))
    codes = code_of[v]
    classes = np.bincount(codes.reshape(-1), minlength=256)  # code 0: under-exposed, 255: saturated
    n = max(1, v.size)
    return codes, {"histogram": np.bincount(bin_of[v].reshape(-1), minlength=HIST_BINS).tolist(),
                   "saturated": int(classes[255]) / n, "under_exposed": int(classes[0]) / n}


def _camera_codes(v: np.ndarray, bit_depth: int, stats: bool = True) -> tuple[np.ndarray, dict[str, Any]]:
    """:func:`camera_codes` by arithmetic on the values (any integer dtype)."""
    full = (1 << int(bit_depth)) - 1
    grey = np.multiply(v, np.float32(255.0 / full), dtype=np.float32)
    np.add(grey, np.float32(0.5), out=grey)
    np.clip(grey, 1, 254, out=grey)
    codes = grey.astype(np.uint8)
    sat = v >= full
    under = v <= UNDER_EXPOSED * full
    codes[under] = 0
    codes[sat] = 255
    if not stats:
        return codes, {}
    bins = np.minimum(v.reshape(-1).astype(np.uint32) * HIST_BINS // (full + 1), HIST_BINS - 1)
    n = max(1, v.size)
    return codes, {"histogram": np.bincount(bins, minlength=HIST_BINS).tolist(),
                   "saturated": int(np.count_nonzero(sat)) / n,
                   "under_exposed": int(np.count_nonzero(under)) / n}


def preview_packet(msg: PreviewMessage) -> bytes | None:
    """The ``preview`` packet of a daemon preview: its camera images as display codes with
    their statistics (None when it has none); a calibration preview keeps all its images as
    they came (``raw: true``)."""
    h = {k: v for k, v in msg.header.items() if k != "images"}
    h["type"] = "preview"
    if h.get("calibration"):
        return pack({**h, "raw": True}, dict(msg.images))
    bit_depth = int(h.get("bit_depth", 16))
    cams, stats = {}, {}
    for k in ("left", "right"):
        if k in msg.images:
            cams[k], stats[k] = camera_codes(msg.images[k], bit_depth)
    h.update({"raw": False, "camera_stats": stats, "packed_us": now_us()})
    return pack(h, cams) if cams else None


def has_maps(msg: PreviewMessage) -> bool:
    """True when a daemon preview carries decode maps (a scan preview; not a calibration one)."""
    return not msg.header.get("calibration") and any(k not in ("left", "right") for k in msg.images)


def maps_packet(msg: PreviewMessage) -> bytes:
    """The ``maps`` packet of a scan preview's decode maps (see module docstring)."""
    h = {k: v for k, v in msg.header.items() if k != "images"}
    ranges: dict[str, list[float]] = {}
    maps: dict[str, np.ndarray] = {}
    for name, img in msg.images.items():
        if name in ("left", "right"):
            continue
        if name in _MAP_NAMES:
            lo, hi = map_range(name, img)
            ranges[name] = [lo, hi]
            maps[name] = quantise_map(img, lo, hi)
        else:
            maps[name] = img
    h.update({"type": "maps", "ranges": ranges, "packed_us": now_us()})
    return pack(h, maps)
