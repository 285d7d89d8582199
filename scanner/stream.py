"""The daemon's stream wire format: encode/decode of cloud, event and raw-frame messages.

Shared by the daemon (``daemon.publisher``) and the consumer library (``scanner.client``);
docs/stream.md defines every frame byte for byte.  Summary:

* **cloud** message, topic ``b"cloud"``: frame 0 topic, frame 1 UTF-8 JSON header (schema
  ``sl-cloud`` version 1), then one frame per field in header order, each a C-ordered
  little-endian array of ``points * count`` elements of the field's dtype (planar layout,
  struct of arrays).  The first field is always ``points`` (float32, count 3: x, y, z in mm,
  left camera optical frame).
* **event** message, topic ``b"event"``: frame 0 topic, frame 1 UTF-8 JSON (schema
  ``sl-event`` version 1) with ``type`` (``state``, ``fault``, ``recovered``, ``timing``,
  ``error``, ``scan_failed``, ``hello``, ...).
* **frames** message (optional raw frames), topic ``b"frames"``: frame 0 topic, frame 1 JSON
  header (schema ``sl-frames`` version 1), frame 2 left stack, frame 3 right stack, each
  uint16 little-endian (frames, height, width).
* **preview** message, topic ``b"preview"``: frame 0 topic, frame 1 JSON header (schema
  ``sl-preview`` version 1) listing named 2-D images (``images``: name, dtype, shape, frame),
  then one frame per image: reduced-resolution camera frames and decode maps of one scan,
  published only while someone subscribes to ``preview`` (the bring-up viewer).
* **view** message, topic ``b"view"``: a cloud message (schema ``sl-cloud``) of every k-th
  point of the scan's cloud, what a live display draws (header ``points_total``,
  ``decimation``), published only while someone subscribes to ``view``.

Decoding validates everything (schema, version, sizes, dtypes, frame count) and raises
:class:`~scanner.errors.ProtocolError` naming what was wrong; it never returns half a cloud.
Arrays returned by :func:`decode_cloud` are zero-copy views of the received frames (no copy made).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.errors import ProtocolError
from scanner.pointcloud import PointCloud

__all__ = [
    "CLOUD_SCHEMA",
    "EVENT_SCHEMA",
    "FRAMES_SCHEMA",
    "MAX_HEADER_BYTES",
    "PREVIEW_SCHEMA",
    "STREAM_VERSION",
    "TOPIC_CLOUD",
    "TOPIC_EVENT",
    "TOPIC_FRAMES",
    "TOPIC_PREVIEW",
    "TOPIC_VIEW",
    "CloudMessage",
    "FramesMessage",
    "PreviewMessage",
    "decode_cloud",
    "decode_event",
    "decode_frames",
    "decode_hub_message",
    "decode_message",
    "decode_preview",
    "encode_cloud",
    "encode_event",
    "encode_frames",
    "encode_preview",
    "encode_view",
    "hub_topic",
    "now_us",
    "split_hub_topic",
]

TOPIC_CLOUD = b"cloud"
TOPIC_EVENT = b"event"
TOPIC_FRAMES = b"frames"
TOPIC_PREVIEW = b"preview"
#: decimated clouds for live displays; not a prefix of (nor prefixed by) another topic
TOPIC_VIEW = b"view"
CLOUD_SCHEMA = "sl-cloud"
EVENT_SCHEMA = "sl-event"
FRAMES_SCHEMA = "sl-frames"
PREVIEW_SCHEMA = "sl-preview"
#: at most this many images in one preview message
MAX_PREVIEW_IMAGES = 32
STREAM_VERSION = 1
#: a header larger than this is refused by decoders (bytes)
MAX_HEADER_BYTES = 1 << 20
MAX_FIELDS = 64

#: dtypes a field may have on the wire (numpy ``dtype.str`` -> PointCloud2-like datatype name)
WIRE_DTYPES: dict[str, str] = {
    "|i1": "int8", "|u1": "uint8", "<i2": "int16", "<u2": "uint16", "<i4": "int32",
    "<u4": "uint32", "<f4": "float32", "<f8": "float64", "<i8": "int64", "<u8": "uint64",
}

_LITTLE = sys.byteorder == "little"


def now_us() -> int:
    """Host wall-clock time (CLOCK_REALTIME) in integer microseconds since the Unix epoch."""
    return time.time_ns() // 1000


def _wire_array(name: str, arr: np.ndarray) -> np.ndarray:
    """``arr`` as a C-contiguous little-endian array (no copy when it already is one)."""
    a = np.ascontiguousarray(arr)
    if a.dtype.byteorder == ">" or (a.dtype.byteorder == "=" and not _LITTLE):
        a = a.astype(a.dtype.newbyteorder("<"))
    if a.dtype.str not in WIRE_DTYPES:
        raise ProtocolError(f"field {name!r} has dtype {a.dtype}, which the stream cannot carry")
    return a


def _json(obj: dict[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


def encode_cloud(cloud: PointCloud, meta: dict[str, Any]) -> list[Any]:
    """The multipart frames of one cloud message: ``[topic, header, points, field...]``.

    ``meta`` supplies the header's scan keys (``device_serial``, ``scan_id``, ``session``,
    ``calibration_id``, capture timestamps ...); the layout keys (``schema``, ``version``,
    ``points``, ``fields``, ``point_step``, ``units``, ``frame``) are filled in here.  The
    array frames are the cloud's own buffers (numpy arrays), so ``send_multipart(...,
    copy=False)`` sends them without copying (libzmq still copies frames < 64 KiB).
    """
    n = len(cloud)
    cols: list[tuple[str, np.ndarray]] = [("points", _wire_array("points", cloud.points))]
    for name, arr in cloud.fields.items():
        if name == "points":
            raise ProtocolError("a cloud field may not be called 'points'")
        cols.append((name, _wire_array(name, arr)))
    if len(cols) > MAX_FIELDS:
        raise ProtocolError(f"{len(cols)} fields, the stream carries at most {MAX_FIELDS}")
    fields = []
    offset = 0
    for i, (name, a) in enumerate(cols):
        count = 1 if a.ndim == 1 else int(np.prod(a.shape[1:]))
        item = a.dtype.itemsize
        fields.append({"name": name, "dtype": a.dtype.str, "datatype": WIRE_DTYPES[a.dtype.str],
                       "count": count, "itemsize": item, "offset": offset, "frame": 2 + i,
                       "nbytes": int(a.nbytes)})
        offset += item * count
    header = dict(meta)
    header.update({
        "schema": CLOUD_SCHEMA, "version": STREAM_VERSION, "units": "mm",
        "frame": "left_camera_optical", "points": n, "point_step": offset,
        "is_dense": bool(np.isfinite(cloud.points).all()) if n else True,
        "layout": "planar", "fields": fields,
    })
    header.setdefault("published_us", now_us())
    return [TOPIC_CLOUD, _json(header), *(a for _, a in cols)]


def encode_view(cloud: PointCloud, header_json: bytes, max_points: int) -> list[Any]:
    """The frames of one ``view`` message: every k-th point of ``cloud`` (k = ceil(n /
    ``max_points``), all fields alike) as a cloud message on topic ``b"view"``.

    ``header_json`` is frame 1 of the scan's own cloud message (its scan keys are kept, its
    layout keys remade); the header adds ``points_total`` (the scan's point count) and
    ``decimation`` (k).  The kept points are strided views of the cloud made contiguous:
    ``max_points`` x (12 + field) bytes copied, nothing recomputed.
    """
    n = len(cloud)
    step = max(1, -(-n // max_points)) if max_points > 0 else 1
    view = PointCloud(cloud.points[::step], {k: v[::step] for k, v in cloud.fields.items()})
    meta = {k: v for k, v in json.loads(header_json).items() if k != "fields"}
    meta.update({"points_total": n, "decimation": step})
    frames = encode_cloud(view, meta)
    frames[0] = TOPIC_VIEW
    return frames


def _buffer(frame: Any) -> memoryview:
    if isinstance(frame, (bytes, bytearray, memoryview)):
        return memoryview(frame)
    buf = getattr(frame, "buffer", None)  # zmq.Frame
    if buf is None:
        raise ProtocolError(f"message frame of type {type(frame).__name__} is not a buffer")
    return buf


def _header(frame: Any, schema: str) -> dict[str, Any]:
    buf = _buffer(frame)
    if buf.nbytes > MAX_HEADER_BYTES:
        raise ProtocolError(f"{schema} header is {buf.nbytes} bytes, more than {MAX_HEADER_BYTES}")
    try:
        header = json.loads(bytes(buf).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError(f"{schema} header is not UTF-8 JSON ({exc})") from exc
    if not isinstance(header, dict):
        raise ProtocolError(f"{schema} header is not a JSON object")
    if header.get("schema") != schema:
        raise ProtocolError(f"header schema is {header.get('schema')!r}, expected {schema!r}")
    if header.get("version") != STREAM_VERSION:
        raise ProtocolError(f"{schema} version {header.get('version')!r} is not supported "
                            f"(this reader speaks version {STREAM_VERSION})")
    return header


def _topic(frames: list[Any], topic: bytes) -> None:
    if not frames:
        raise ProtocolError("empty message")
    got = bytes(_buffer(frames[0]))
    if got != topic:
        raise ProtocolError(f"topic {got[:32]!r}, expected {topic!r}")


@dataclass
class CloudMessage:
    """A decoded cloud: the JSON header and the cloud (arrays are views of the frames)."""

    header: dict[str, Any]
    cloud: PointCloud
    received_us: int = field(default_factory=now_us)

    @property
    def scan_id(self) -> int:
        return int(self.header["scan_id"])

    @property
    def nbytes(self) -> int:
        return int(sum(f["nbytes"] for f in self.header["fields"]))


def decode_cloud(frames: list[Any], topic: bytes = TOPIC_CLOUD) -> CloudMessage:
    """Decode a cloud message (``recv_multipart(copy=False)`` frames or bytes); ``topic``
    :data:`TOPIC_VIEW` for a ``view`` message (the same layout)."""
    _topic(frames, topic)
    if len(frames) < 3:
        raise ProtocolError(f"cloud message has {len(frames)} frames, at least 3 expected")
    header = _header(frames[1], CLOUD_SCHEMA)
    n = header.get("points")
    fields = header.get("fields")
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise ProtocolError(f"cloud header 'points' is {n!r}, expected a non-negative integer")
    if not isinstance(fields, list) or not fields or len(fields) > MAX_FIELDS:
        raise ProtocolError("cloud header 'fields' must list 1 to 64 fields")
    if len(frames) != 2 + len(fields):
        raise ProtocolError(f"cloud message has {len(frames)} frames, header describes {2 + len(fields)}")
    arrays: dict[str, np.ndarray] = {}
    for i, f in enumerate(fields):
        if not isinstance(f, dict):
            raise ProtocolError(f"cloud field {i} is not an object")
        name, dt, count = f.get("name"), f.get("dtype"), f.get("count")
        if not isinstance(name, str) or not name or name in arrays:
            raise ProtocolError(f"cloud field {i} has a missing or repeated name {name!r}")
        if dt not in WIRE_DTYPES:
            raise ProtocolError(f"cloud field {name!r} has unsupported dtype {dt!r}")
        if not isinstance(count, int) or isinstance(count, bool) or not (1 <= count <= 1024):
            raise ProtocolError(f"cloud field {name!r} has count {count!r}, expected 1..1024")
        dtype = np.dtype(dt)
        buf = _buffer(frames[2 + i])
        want = n * count * dtype.itemsize
        if buf.nbytes != want:
            raise ProtocolError(
                f"cloud field {name!r} frame holds {buf.nbytes} bytes, expected {want} "
                f"({n} points x {count} x {dtype.itemsize} bytes)"
            )
        a = np.frombuffer(buf, dtype=dtype)
        arrays[name] = a.reshape(n, count) if count > 1 else a
    pts = arrays.pop(fields[0]["name"])
    if fields[0]["name"] != "points" or pts.dtype != np.float32 or pts.ndim != 2 or pts.shape[1] != 3:
        raise ProtocolError("the first cloud field must be 'points', float32 with count 3")
    meta = {k: v for k, v in header.items() if k not in ("fields",)}
    return CloudMessage(header, PointCloud(pts, arrays, meta))


def encode_event(event_type: str, **data: Any) -> list[bytes]:
    """The frames of one event message: ``[b"event", json]`` (``time_us`` added if absent)."""
    body = {"schema": EVENT_SCHEMA, "version": STREAM_VERSION, "type": event_type}
    body.update(data)
    body.setdefault("time_us", now_us())
    return [TOPIC_EVENT, _json(body)]


def decode_event(frames: list[Any]) -> dict[str, Any]:
    _topic(frames, TOPIC_EVENT)
    if len(frames) != 2:
        raise ProtocolError(f"event message has {len(frames)} frames, expected 2")
    ev = _header(frames[1], EVENT_SCHEMA)
    if not isinstance(ev.get("type"), str):
        raise ProtocolError("event has no string 'type'")
    return ev


@dataclass
class FramesMessage:
    """Raw frames of one scan: header and uint16 (frames, height, width) stacks."""

    header: dict[str, Any]
    left: np.ndarray
    right: np.ndarray


def encode_frames(left: np.ndarray, right: np.ndarray, meta: dict[str, Any]) -> list[Any]:
    """The frames of one raw-frames message (``left``/``right``: uint16 (frames, H, W))."""
    lw, rw = _wire_array("left", left.astype(np.uint16, copy=False)), _wire_array(
        "right", right.astype(np.uint16, copy=False))
    if lw.shape != rw.shape or lw.ndim != 3:
        raise ProtocolError(f"raw frame stacks {lw.shape} and {rw.shape} must match and be 3-D")
    header = dict(meta)
    header.update({"schema": FRAMES_SCHEMA, "version": STREAM_VERSION, "dtype": "<u2",
                   "frames": int(lw.shape[0]), "height": int(lw.shape[1]), "width": int(lw.shape[2]),
                   "cameras": ["left", "right"]})
    return [TOPIC_FRAMES, _json(header), lw, rw]


def decode_frames(frames: list[Any]) -> FramesMessage:
    _topic(frames, TOPIC_FRAMES)
    if len(frames) != 4:
        raise ProtocolError(f"frames message has {len(frames)} frames, expected 4")
    h = _header(frames[1], FRAMES_SCHEMA)
    try:
        shape = (int(h["frames"]), int(h["height"]), int(h["width"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError(f"frames header lacks a valid shape ({exc})") from exc
    if h.get("dtype") != "<u2" or min(shape) < 0:
        raise ProtocolError("frames header must describe non-negative '<u2' stacks")
    out = []
    for cam, fr in zip(("left", "right"), frames[2:]):
        buf = _buffer(fr)
        want = shape[0] * shape[1] * shape[2] * 2
        if buf.nbytes != want:
            raise ProtocolError(f"{cam} frame stack holds {buf.nbytes} bytes, expected {want}")
        out.append(np.frombuffer(buf, dtype="<u2").reshape(shape))
    return FramesMessage(h, out[0], out[1])


@dataclass
class PreviewMessage:
    """Preview images of one scan: header and name -> 2-D array (views of the frames)."""

    header: dict[str, Any]
    images: dict[str, np.ndarray]


def encode_preview(images: dict[str, np.ndarray], meta: dict[str, Any]) -> list[Any]:
    """The frames of one preview message: ``[b"preview", header, image...]``.

    ``images``: name -> 2-D array (any wire dtype; e.g. uint16 raw camera values, float32
    maps with NaN where undefined, uint8 flags); ``meta``: the scan keys and what the images
    are (``stride``, ``frame_index`` ...), copied into the header.
    """
    if len(images) > MAX_PREVIEW_IMAGES:
        raise ProtocolError(f"{len(images)} preview images, at most {MAX_PREVIEW_IMAGES}")
    arrays, descr = [], []
    for i, (name, img) in enumerate(images.items()):
        a = _wire_array(name, img)
        if a.ndim != 2:
            raise ProtocolError(f"preview image {name!r} must be 2-D, not {a.shape}")
        descr.append({"name": name, "dtype": a.dtype.str, "shape": [int(a.shape[0]), int(a.shape[1])],
                      "frame": 2 + i})
        arrays.append(a)
    header = dict(meta)
    header.update({"schema": PREVIEW_SCHEMA, "version": STREAM_VERSION, "images": descr})
    header.setdefault("published_us", now_us())
    return [TOPIC_PREVIEW, _json(header), *arrays]


def decode_preview(frames: list[Any]) -> PreviewMessage:
    """Decode a preview message; sizes and dtypes are checked against the header."""
    _topic(frames, TOPIC_PREVIEW)
    if len(frames) < 2:
        raise ProtocolError(f"preview message has {len(frames)} frames, at least 2 expected")
    h = _header(frames[1], PREVIEW_SCHEMA)
    descr = h.get("images")
    if not isinstance(descr, list) or len(descr) > MAX_PREVIEW_IMAGES:
        raise ProtocolError(f"preview header 'images' must list at most {MAX_PREVIEW_IMAGES} images")
    if len(frames) != 2 + len(descr):
        raise ProtocolError(f"preview message has {len(frames)} frames, header describes {2 + len(descr)}")
    images: dict[str, np.ndarray] = {}
    for i, d in enumerate(descr):
        try:
            name, dt = str(d["name"]), d["dtype"]
            shape = (int(d["shape"][0]), int(d["shape"][1]))
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ProtocolError(f"preview image {i} is not described by name, dtype, shape ({exc})") from exc
        if dt not in WIRE_DTYPES or min(shape) < 0 or name in images:
            raise ProtocolError(f"preview image {name!r}: bad or repeated description {d!r}"[:200])
        buf = _buffer(frames[2 + i])
        want = shape[0] * shape[1] * np.dtype(dt).itemsize
        if buf.nbytes != want:
            raise ProtocolError(f"preview image {name!r} holds {buf.nbytes} bytes, expected {want}")
        images[name] = np.frombuffer(buf, dtype=dt).reshape(shape)
    return PreviewMessage(h, images)


def decode_message(frames: list[Any]) -> tuple[str, Any]:
    """Decode any stream message: ``("cloud", CloudMessage)``, ``("event", dict)``,
    ``("frames", FramesMessage)``, ``("preview", PreviewMessage)`` or ``("view",
    CloudMessage)``; unknown topics raise ProtocolError."""
    if not frames:
        raise ProtocolError("empty message")
    topic = bytes(_buffer(frames[0]))
    if topic == TOPIC_CLOUD:
        return "cloud", decode_cloud(frames)
    if topic == TOPIC_EVENT:
        return "event", decode_event(frames)
    if topic == TOPIC_FRAMES:
        return "frames", decode_frames(frames)
    if topic == TOPIC_PREVIEW:
        return "preview", decode_preview(frames)
    if topic == TOPIC_VIEW:
        return "view", decode_cloud(frames, TOPIC_VIEW)
    raise ProtocolError(f"unknown stream topic {topic[:32]!r}")


# -- the stream hub's topics (daemon.hub; docs/stream.md "Hub") ------------------------------------
def hub_topic(kind: bytes, serial: str) -> bytes:
    """``KIND/SERIAL/`` (e.g. ``b"cloud/SN0042/"``): the hub's topic for one unit's messages.

    The trailing ``/`` makes a prefix subscription exact: ``cloud/SN1/`` never matches ``SN12``.
    A ``/`` inside a serial becomes ``_``."""
    return kind + b"/" + serial.replace("/", "_").encode("utf-8") + b"/"


def split_hub_topic(topic: bytes) -> tuple[str, str]:
    """``b"cloud/SN0042/"`` -> ``("cloud", "SN0042")``; anything else raises ProtocolError."""
    parts = bytes(topic).split(b"/")
    if len(parts) != 3 or parts[2] != b"" or not parts[0] or not parts[1]:
        raise ProtocolError(f"hub topic {bytes(topic)[:64]!r} is not KIND/SERIAL/")
    return parts[0].decode("ascii", "replace"), parts[1].decode("utf-8", "replace")


def decode_hub_message(frames: list[Any]) -> tuple[str, str, Any]:
    """Decode a message re-published by the hub: ``(kind, serial, message)`` where ``message``
    is what :func:`decode_message` returns for the daemon's original (same frames after the topic)."""
    if not frames:
        raise ProtocolError("empty message")
    kind, serial = split_hub_topic(bytes(_buffer(frames[0])))
    _, msg = decode_message([kind.encode("ascii"), *frames[1:]])
    return kind, serial, msg
