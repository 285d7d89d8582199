"""ROS 2 MCAP recordings: clouds as ``sensor_msgs/msg/PointCloud2``, frames, calibration, events.

An MCAP file (profile ``ros2``, CDR messages, zstd chunks) that Foxglove, ``ros2 bag`` and the
``mcap`` / ``rosbags`` readers open (docs/formats.md, "MCAP recording"):

=============================  ==============================  =====================================
topic                          type                            log time (ns)
=============================  ==============================  =====================================
``/scanner/points``            sensor_msgs/msg/PointCloud2     device timestamp of the scan's 1st frame
``/scanner/left/image_raw``    sensor_msgs/msg/Image mono16    device timestamp of that frame
``/scanner/right/image_raw``   sensor_msgs/msg/Image mono16    device timestamp of that frame
``/scanner/left/camera_info``  sensor_msgs/msg/CameraInfo      once per scan, as the cloud
``/scanner/right/camera_info`` sensor_msgs/msg/CameraInfo      once per scan, as the cloud
``/scanner/scan``              std_msgs/msg/String: JSON       as the cloud (the stream header)
``/scanner/events``            std_msgs/msg/String: JSON       the event's ``time_us`` (sl-event)
=============================  ==============================  =====================================

Points are in **metres** (ROS REP 103) in frame ``left_camera_optical`` (OpenCV axes); the other
point fields are those of the stream (``confidence``, ``intensity`` float32, ``pixel`` uint16 x 2),
interleaved.  :func:`read_mcap` converts back to mm.  The JSON documents travel as
``std_msgs/msg/String`` because the ros2 profile admits only CDR channels (``ros2 bag`` and
rosbags refuse a ``json`` channel in such a file).  Attachments ``calibration.yaml`` (the
sl-stereo-calibration file) and ``sequence.json`` (when known) make a recording with frames
playable by ``replay://FILE.mcap``.  The mcap libraries are imported only when this module's
functions run.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import BackendUnavailableError, CaptureFormatError, ParameterError
from scanner.fsutil import hidden_temp_path

__all__ = ["McapRecorder", "McapRecording", "mcap_captures", "read_mcap", "write_capture_mcap"]

log = logging.getLogger("scanner.mcap")

TOPIC_POINTS = "/scanner/points"
TOPIC_SCAN = "/scanner/scan"
TOPIC_EVENTS = "/scanner/events"
FRAME_LEFT, FRAME_RIGHT = "left_camera_optical", "right_camera_optical"

_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_SEP = "=" * 80 + "\n"
_POINTFIELD = ("MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\n"
               "uint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\n"
               "string name\nuint32 offset\nuint8 datatype\nuint32 count\n")
_ROI = ("MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\n"
        "bool do_rectify\n")
MSGDEFS = {
    "std_msgs/msg/String": "string data\n",
    "sensor_msgs/msg/PointCloud2": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\n"
        "bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n"
        + _SEP + _HEADER + _SEP + _TIME + _SEP + _POINTFIELD),
    "sensor_msgs/msg/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data\n" + _SEP + _HEADER + _SEP + _TIME),
    "sensor_msgs/msg/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "sensor_msgs/RegionOfInterest roi\n" + _SEP + _HEADER + _SEP + _TIME + _SEP + _ROI),
}
# PointField datatype codes <-> numpy
_PF = {np.dtype("int8"): 1, np.dtype("uint8"): 2, np.dtype("int16"): 3, np.dtype("uint16"): 4,
       np.dtype("int32"): 5, np.dtype("uint32"): 6, np.dtype("float32"): 7, np.dtype("float64"): 8}
_PF_DT = {v: k for k, v in _PF.items()}


def _need() -> tuple[Any, Any]:
    try:
        from mcap.writer import CompressionType, Writer
        from mcap_ros2._dynamic import serialize_dynamic  # the encoder mcap_ros2.writer uses
    except ImportError as exc:
        raise BackendUnavailableError("MCAP needs the 'mcap' and 'mcap-ros2-support' packages "
                                      "(pip install mcap mcap-ros2-support)") from exc
    return (Writer, CompressionType), serialize_dynamic


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}


def _camera_infos(calib: Any, stamp_ns: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """CameraInfo for both cameras: raw K, D; R, P of the rectified stereo pair (P in metres)."""
    import cv2

    size = (int(calib.image_width), int(calib.image_height))
    R1, R2, P1, P2, *_ = cv2.stereoRectify(calib.K1, calib.D1, calib.K2, calib.D2, size, calib.R,
                                           np.asarray(calib.T, np.float64).reshape(3, 1) / 1000.0, alpha=0)
    out = []
    cams = ((FRAME_LEFT, calib.K1, calib.D1, R1, P1), (FRAME_RIGHT, calib.K2, calib.D2, R2, P2))
    for frame, K, D, R, P in cams:
        d = np.asarray(D, np.float64).ravel()
        model = {4: "plumb_bob", 5: "plumb_bob", 8: "rational_polynomial"}.get(len(d), "opencv")
        if len(d) == 4:
            d = np.append(d, 0.0)
        out.append({"header": {"stamp": _stamp(stamp_ns), "frame_id": frame}, "height": size[1],
                    "width": size[0], "distortion_model": model, "d": d.tolist(),
                    "k": np.asarray(K, np.float64).ravel().tolist(), "r": np.asarray(R).ravel().tolist(),
                    "p": np.asarray(P).ravel().tolist(), "binning_x": 0, "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}})
    return out[0], out[1]


def _pointcloud2(cloud: Any, stamp_ns: int) -> dict[str, Any]:
    """An interleaved PointCloud2 (xyz float32 in metres, then the cloud's fields as they are)."""
    cols: list[tuple[str, np.ndarray, int]] = [("x", cloud.points[:, 0] / np.float32(1000), 1),
                                               ("y", cloud.points[:, 1] / np.float32(1000), 1),
                                               ("z", cloud.points[:, 2] / np.float32(1000), 1)]
    for name, arr in cloud.fields.items():
        if arr.dtype not in _PF:
            raise ParameterError(f"cloud field {name!r} has dtype {arr.dtype}, which PointCloud2 cannot hold")
        cols.append((name, arr, 1 if arr.ndim == 1 else int(np.prod(arr.shape[1:]))))
    dtype = np.dtype([(n, a.dtype.newbyteorder("<"), (c,)) if c > 1 else (n, a.dtype.newbyteorder("<"))
                      for n, a, c in cols])
    rec = np.empty(len(cloud), dtype)
    fields = []
    for n, a, c in cols:
        rec[n] = a.reshape(len(cloud), c) if c > 1 else a
        fields.append({"name": n, "offset": dtype.fields[n][1], "datatype": _PF[a.dtype], "count": c})
    return {"header": {"stamp": _stamp(stamp_ns), "frame_id": FRAME_LEFT}, "height": 1,
            "width": len(cloud), "fields": fields, "is_bigendian": False, "point_step": dtype.itemsize,
            "row_step": dtype.itemsize * len(cloud), "data": rec.tobytes(),
            "is_dense": bool(np.isfinite(cloud.points).all())}


class McapRecorder:
    """Write a ROS 2 MCAP recording (see module docstring), atomically: ``path`` appears at close.

    ``calibration`` (StereoCalibration) adds CameraInfo per scan and the ``calibration.yaml``
    attachment; ``sequence`` (scanner.patterns.Sequence) the ``sequence.json`` attachment.
    """

    def __init__(self, path: str | os.PathLike[str], *, calibration: Any = None, sequence: Any = None,
                 metadata: dict[str, str] | None = None, compress: bool = True) -> None:
        (Writer, Compression), self._serialize = _need()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = hidden_temp_path(self.path, "")
        try:  # the name is known before the file exists: an interruption leaves nothing behind
            self._fh = open(self._tmp, "xb")  # noqa: SIM115 (closed by close() / abort())
            self._w = Writer(self._fh, compression=Compression.ZSTD if compress else Compression.NONE)
            self._w.start(profile="ros2", library="sl-scanner")
            self._schemas: dict[str, int] = {}
            self._encoders: dict[str, Any] = {}
            self._channels: dict[str, int] = {}
            self._seq: dict[str, int] = {}
            self.calibration = calibration
            self._infos: tuple[dict[str, Any], dict[str, Any]] | None = None
            self.counts = {"clouds": 0, "frames": 0, "events": 0}
            meta = {"format": "sl-mcap", "version": "1", "units": "m", "frame": FRAME_LEFT}
            meta.update({k: str(v) for k, v in (metadata or {}).items()})
            self._w.add_metadata("sl-scanner", meta)
            if calibration is not None:
                self._attach_calibration(calibration)
            if sequence is not None:
                self._w.add_attachment(0, 0, "sequence.json", "application/json",
                                       json.dumps(sequence.to_dict()).encode())
        except BaseException:
            if getattr(self, "_fh", None) is not None:
                self._fh.close()
            self._tmp.unlink(missing_ok=True)
            raise
        self._closed = False

    def set_calibration(self, calib: Any) -> None:
        """Known only now (a daemon reports it once the unit is open): attach it, add CameraInfo."""
        if self.calibration is None and calib is not None:
            self.calibration = calib
            self._attach_calibration(calib)

    def _attach_calibration(self, calib: Any) -> None:
        from scanner.calib import save_calibration

        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "calibration.yaml"
            save_calibration(calib, p)
            self._w.add_attachment(0, 0, "calibration.yaml", "application/x-yaml", p.read_bytes())

    # -- channels -------------------------------------------------------------------------------
    def _channel(self, topic: str, schema: str) -> int:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        sid = self._schemas.get(schema)
        if sid is None:
            sid = self._w.register_schema(schema, "ros2msg", MSGDEFS[schema].encode())
            self._schemas[schema] = sid
            self._encoders[schema] = self._serialize(schema, MSGDEFS[schema])[schema]
        ch = self._w.register_channel(topic, "cdr", sid)
        self._channels[topic] = ch
        return ch

    def _put(self, topic: str, schema: str, msg: Any, log_ns: int) -> None:
        if schema == "json":
            schema, msg = "std_msgs/msg/String", {"data": json.dumps(msg)}
        ch = self._channel(topic, schema)
        data = self._encoders[schema](msg)
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w.add_message(channel_id=ch, log_time=int(log_ns), publish_time=int(log_ns), sequence=seq,
                            data=data)

    # -- public ---------------------------------------------------------------------------------
    @staticmethod
    def scan_time_ns(header: dict[str, Any]) -> int:
        """Log time of a scan: its first device timestamp (us -> ns), else the capture start."""
        ts = header.get("device_timestamps_us") or []
        t = ts[0] if ts else header.get("capture_start_us") or header.get("published_us") or 0
        return int(t) * 1000

    def write_cloud(self, cloud: Any, header: dict[str, Any]) -> None:
        """One scan's cloud (mm, left camera frame) with its stream ``header`` (a JSON object)."""
        t = self.scan_time_ns(header)
        self._put(TOPIC_SCAN, "json", {k: v for k, v in header.items() if k != "fields"}, t)
        self._put(TOPIC_POINTS, "sensor_msgs/msg/PointCloud2", _pointcloud2(cloud, t), t)
        if self.calibration is not None:
            if self._infos is None:  # the rectification is computed once per recording
                self._infos = _camera_infos(self.calibration, 0)
            left, right = self._infos
            left["header"]["stamp"] = right["header"]["stamp"] = _stamp(t)
            self._put("/scanner/left/camera_info", "sensor_msgs/msg/CameraInfo", left, t)
            self._put("/scanner/right/camera_info", "sensor_msgs/msg/CameraInfo", right, t)
        self.counts["clouds"] += 1

    def write_frames(self, left: np.ndarray, right: np.ndarray, header: dict[str, Any]) -> None:
        """Raw frames (uint16 (frames, H, W) per camera) as ``mono16`` Images at device times."""
        n = left.shape[0]
        ts = header.get("device_timestamps_us") or []
        t0 = self.scan_time_ns(header)
        for i in range(n):
            t = int(ts[i]) * 1000 if i < len(ts) else t0 + i
            for topic, frame, stack in (("/scanner/left/image_raw", FRAME_LEFT, left),
                                        ("/scanner/right/image_raw", FRAME_RIGHT, right)):
                img = np.ascontiguousarray(stack[i], dtype="<u2")
                self._put(topic, "sensor_msgs/msg/Image",
                          {"header": {"stamp": _stamp(t), "frame_id": frame}, "height": img.shape[0],
                           "width": img.shape[1], "encoding": "mono16", "is_bigendian": 0,
                           "step": img.shape[1] * 2, "data": img.tobytes()}, t)
        self.counts["frames"] += n

    def write_event(self, event: dict[str, Any]) -> None:
        """A daemon event (sl-event JSON) at its ``time_us``."""
        self._put(TOPIC_EVENTS, "json", event, int(event.get("time_us") or 0) * 1000)
        self.counts["events"] += 1

    def close(self) -> Path:
        """Finish the file and move it into place (a second call does nothing)."""
        if not self._closed:
            self._closed = True
            try:
                self._w.finish()
                self._fh.flush()
                os.fsync(self._fh.fileno())
                self._fh.close()
                os.replace(self._tmp, self.path)
            except BaseException:
                self.abort()
                raise
        return self.path

    def abort(self) -> None:
        """Drop the half-written file."""
        self._closed = True
        try:
            self._fh.close()
        finally:
            Path(self._tmp).unlink(missing_ok=True)

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            self.close()  # what was recorded before Ctrl-C is kept
        else:
            self.abort()


def write_capture_mcap(path: str | os.PathLike[str], cloud: Any, capture: Any, *, source: str = "") -> Path:
    """One capture and its cloud as an MCAP recording (frames included, so it replays)."""
    ts = capture.metadata.get("device_timestamps_us")
    n = capture.left.shape[0]
    if not isinstance(ts, list) or len(ts) != n:
        t0 = int(capture.metadata.get("capture_start_us") or 0)
        ts = [t0 + i for i in range(n)]
    calib = capture.calibration
    header = {"scan_id": 1, "source": source, "device_timestamps_us": [int(t) for t in ts],
              "calibration_id": calib.calibration_id if calib is not None else None,
              "frames": n, "image_width": capture.image_size[0], "image_height": capture.image_size[1],
              "bit_depth": int(capture.bit_depth),
              "device_serial": str(capture.metadata.get("device_serial", ""))}
    with McapRecorder(path, calibration=calib, sequence=capture.sequence,
                      metadata={"source": source}) as rec:
        rec.write_frames(capture.left, capture.right, header)
        rec.write_cloud(cloud, header)
    return Path(path)


@dataclass
class McapRecording:
    """What :func:`read_mcap` found: clouds (mm) with their headers, events, frames, attachments."""

    clouds: list[tuple[dict[str, Any], Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    frames: dict[str, list[tuple[int, np.ndarray]]] = field(default_factory=lambda: {"left": [], "right": []})
    attachments: dict[str, bytes] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def _cloud_from_msg(msg: Any) -> Any:
    from scanner.pointcloud import PointCloud

    n = int(msg.width) * int(msg.height)
    dtype = np.dtype({"names": [f.name for f in msg.fields],
                      "formats": [(_PF_DT[f.datatype].newbyteorder(">" if msg.is_bigendian else "<"),
                                   (f.count,)) if f.count > 1 else
                                  _PF_DT[f.datatype].newbyteorder(">" if msg.is_bigendian else "<")
                                  for f in msg.fields],
                      "offsets": [f.offset for f in msg.fields], "itemsize": int(msg.point_step)})
    rec = np.frombuffer(bytes(msg.data), dtype, n)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float64) * 1000.0
    fields = {f.name: np.array(rec[f.name]).astype(rec.dtype[f.name].base.newbyteorder("="))
              for f in msg.fields if f.name not in ("x", "y", "z")}
    return PointCloud(pts.astype(np.float32), fields)


def read_mcap(path: str | os.PathLike[str], *, frames: bool = True) -> McapRecording:
    """Read a recording written by :class:`McapRecorder` (clouds back in mm, left camera frame)."""
    try:
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory
    except ImportError as exc:
        raise BackendUnavailableError("reading MCAP needs 'mcap' and 'mcap-ros2-support'") from exc
    path = Path(path)
    out = McapRecording()
    scans: dict[int, dict[str, Any]] = {}
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for att in reader.iter_attachments():
                out.attachments[att.name] = bytes(att.data)
            for md in reader.iter_metadata():
                out.metadata[md.name] = dict(md.metadata)
            topics = None if frames else [TOPIC_POINTS, TOPIC_SCAN, TOPIC_EVENTS]
            factory, decoders = DecoderFactory(), {}
            for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
                t = channel.topic
                dec = decoders.get(channel.id)
                if dec is None:
                    dec = decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                if dec is None:
                    continue  # a channel of another tool's encoding: not ours to read
                msg = dec(message.data)
                if t in (TOPIC_SCAN, TOPIC_EVENTS):
                    doc = json.loads(msg.data)
                    if t == TOPIC_SCAN:
                        scans[message.log_time] = doc
                    else:
                        out.events.append(doc)
                elif t == TOPIC_POINTS:
                    out.clouds.append((scans.get(message.log_time, {}), _cloud_from_msg(msg)))
                elif t.endswith("/image_raw") and msg.encoding == "mono16":
                    cam = "left" if "/left/" in t else "right"
                    img = np.frombuffer(bytes(msg.data), ">u2" if msg.is_bigendian else "<u2")
                    out.frames[cam].append((message.log_time, img.reshape(msg.height, msg.width)))
    except CaptureFormatError:
        raise
    except Exception as exc:  # the mcap readers raise their own types for a damaged file
        if isinstance(exc, OSError) and not path.is_file():
            raise CaptureFormatError(f"{path}: MCAP file not found") from exc
        raise CaptureFormatError(f"{path}: not a readable MCAP recording "
                                 f"({type(exc).__name__}: {exc})") from exc
    return out


def mcap_captures(path: str | os.PathLike[str], *, calibration: Any = None,
                  sequence: Any = None) -> list[Any]:
    """The captures of a recording with raw frames (for ``replay://FILE.mcap``).

    Frames are grouped by the sequence length; the sequence and calibration come from the
    attachments unless given.
    """
    from scanner.calib import load_calibration
    from scanner.capture import Capture
    from scanner.patterns import Sequence

    rec = read_mcap(path)
    if sequence is None:
        if "sequence.json" not in rec.attachments:
            raise CaptureFormatError(f"{path}: no sequence.json attachment: pass sequence=FILE")
        sequence = Sequence.from_dict(json.loads(rec.attachments["sequence.json"]))
    if calibration is None:
        if "calibration.yaml" not in rec.attachments:
            raise CaptureFormatError(f"{path}: no calibration.yaml attachment: pass calibration=FILE")
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "calibration.yaml"
            p.write_bytes(rec.attachments["calibration.yaml"])
            calibration = load_calibration(p)
    left, right = rec.frames["left"], rec.frames["right"]
    n = len(sequence.frames)
    if not left or len(left) != len(right) or len(left) % n:
        raise CaptureFormatError(f"{path}: {len(left)} left and {len(right)} right mono16 frames, expected "
                                 f"the same non-zero multiple of the sequence's {n} frames")
    bit_depth = int(next((h.get("bit_depth") for h, _ in rec.clouds if h.get("bit_depth")), 10))
    caps = []
    for k in range(0, len(left), n):
        ts = [t // 1000 for t, _ in left[k:k + n]]
        caps.append(Capture(sequence, np.stack([a for _, a in left[k:k + n]]),
                            np.stack([a for _, a in right[k:k + n]]), calibration, bit_depth,
                            {"device_timestamps_us": ts, "source": str(path)}))
    return caps
