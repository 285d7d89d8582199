"""The stream wire format: round trips, byte layout, validation and zero-copy over sockets."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import zmq

from scanner.errors import ProtocolError
from scanner.pointcloud import PointCloud
from scanner.stream import (
    TOPIC_CLOUD,
    decode_cloud,
    decode_event,
    decode_frames,
    decode_message,
    encode_cloud,
    encode_event,
    encode_frames,
)


def _cloud(n: int = 50, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 100, (n, 3)).astype(np.float32)
    pts[:, 2] += 400
    return PointCloud(pts,
                      {"confidence": rng.random(n).astype(np.float32),
                       "pixel": rng.integers(0, 1280, (n, 2)).astype(np.uint16)})


def _bytes(frames: list) -> list[bytes]:
    return [bytes(memoryview(f)) if not isinstance(f, bytes) else f for f in frames]


def test_cloud_round_trip_exact() -> None:
    c = _cloud()
    frames = _bytes(encode_cloud(c, {"scan_id": 7, "device_serial": "SN1", "calibration_id": "abc"}))
    msg = decode_cloud(frames)
    assert msg.scan_id == 7 and msg.header["device_serial"] == "SN1"
    np.testing.assert_array_equal(msg.cloud.points, c.points)
    np.testing.assert_array_equal(msg.cloud.fields["confidence"], c.fields["confidence"])
    np.testing.assert_array_equal(msg.cloud.fields["pixel"], c.fields["pixel"])
    assert msg.cloud.fields["pixel"].shape == (50, 2)


def test_cloud_byte_layout_matches_docs() -> None:
    """Frame 2 is x0 y0 z0 x1 ... as little-endian float32, as docs/formats.md says."""
    c = _cloud(3)
    frames = _bytes(encode_cloud(c, {"scan_id": 1}))
    assert frames[0] == TOPIC_CLOUD
    h = json.loads(frames[1].decode("utf-8"))
    assert h["schema"] == "sl-cloud" and h["version"] == 1 and h["units"] == "mm"
    assert h["frame"] == "left_camera_optical" and h["points"] == 3 and h["layout"] == "planar"
    assert [f["name"] for f in h["fields"]] == ["points", "confidence", "pixel"]
    assert [(f["dtype"], f["count"], f["offset"], f["frame"]) for f in h["fields"]] == [
        ("<f4", 3, 0, 2), ("<f4", 1, 12, 3), ("<u2", 2, 16, 4)]
    assert h["point_step"] == 20
    vals = struct.unpack("<9f", frames[2])
    assert vals == tuple(float(v) for v in c.points.ravel())
    assert struct.unpack("<6H", frames[4]) == tuple(int(v) for v in c.fields["pixel"].ravel())


def test_big_endian_input_is_sent_little_endian() -> None:
    pts = np.arange(12, dtype=">f4").reshape(4, 3)
    frames = _bytes(encode_cloud(PointCloud(pts), {"scan_id": 1}))
    assert struct.unpack("<12f", frames[2]) == tuple(range(12))


def test_empty_cloud() -> None:
    msg = decode_cloud(_bytes(encode_cloud(PointCloud(np.zeros((0, 3), np.float32)), {"scan_id": 2})))
    assert len(msg.cloud) == 0


@pytest.mark.parametrize("mutate, match", [
    (lambda f: f[:-1], "frames"),
    (lambda f: [*f[:2], f[2][:-4], *f[3:]], "bytes"),
    (lambda f: [b"clouds", *f[1:]], "topic"),
    (lambda f: [f[0], b"\xff\xfe", *f[2:]], "UTF-8"),
    (lambda f: [f[0], b"[1,2]", *f[2:]], "object"),
    (lambda f: [f[0], f[1].replace(b'"version":1', b'"version":2'), *f[2:]], "version"),
    (lambda f: [f[0], f[1].replace(b'"schema":"sl-cloud"', b'"schema":"x"'), *f[2:]], "schema"),
    (lambda f: [f[0], f[1].replace(b'"dtype":"<f4"', b'"dtype":">f4"', 1), *f[2:]], "dtype"),
    (lambda f: [f[0], f[1].replace(b'"points":50', b'"points":-1'), *f[2:]], "points"),
    (lambda f: [f[0], f[1].replace(b'"name":"confidence"', b'"name":"points"'), *f[2:]], "name"),
])
def test_corrupt_cloud_messages_raise(mutate, match) -> None:
    frames = _bytes(encode_cloud(_cloud(), {"scan_id": 1}))
    with pytest.raises(ProtocolError, match=match):
        decode_cloud(mutate(frames))


def test_event_and_frames_round_trip() -> None:
    ev = decode_event(encode_event("fault", code="disconnected", message="gone"))
    assert ev["type"] == "fault" and ev["code"] == "disconnected" and isinstance(ev["time_us"], int)
    left = np.arange(2 * 3 * 4, dtype=np.uint16).reshape(2, 3, 4)
    fm = decode_frames(_bytes(encode_frames(left, left + 1, {"scan_id": 3})))
    np.testing.assert_array_equal(fm.left, left)
    np.testing.assert_array_equal(fm.right, left + 1)
    assert fm.header["scan_id"] == 3
    with pytest.raises(ProtocolError, match="unknown stream topic"):
        decode_message([b"nope", b"{}"])


def test_zero_copy_over_ipc(tmp_path) -> None:
    """Big frames travel without copies: the decoded array is a view of the received frame."""
    ctx = zmq.Context()
    try:
        pull, push = ctx.socket(zmq.PULL), ctx.socket(zmq.PUSH)
        for s in (pull, push):
            s.linger = 0
        pull.bind(f"ipc://{tmp_path}/z")
        push.connect(f"ipc://{tmp_path}/z")
        c = _cloud(20000)
        push.send_multipart(encode_cloud(c, {"scan_id": 9}), copy=False)
        assert pull.poll(5000)
        frames = pull.recv_multipart(copy=False)
        msg = decode_cloud(frames)
        np.testing.assert_array_equal(msg.cloud.points, c.points)
        base = msg.cloud.points
        while getattr(base, "base", None) is not None and not isinstance(base, memoryview):
            base = base.base
        assert isinstance(base, memoryview)
    finally:
        ctx.destroy(linger=0)


@pytest.mark.parametrize(("n", "max_points", "k"), [(0, 30, 1), (30, 30, 1), (31, 30, 2), (95, 30, 4)])
def test_view_message_read_from_the_documented_layout(n: int, max_points: int, k: int) -> None:
    """A consumer written from docs/formats.md (`view`) alone: the frames of a view message
    read as a cloud message, kept point i is point i * k of the scan's cloud, header keys
    kept from the cloud's, plus points_total and decimation."""
    from scanner.stream import TOPIC_VIEW, encode_view

    c = _cloud(n, seed=n)
    cloud_frames = _bytes(encode_cloud(c, {"scan_id": 9, "session": "ab" * 8, "published_us": 123}))
    frames = _bytes(encode_view(c, cloud_frames[1], max_points))
    assert frames[0] == b"view" == TOPIC_VIEW
    head, cloud_head = json.loads(frames[1]), json.loads(cloud_frames[1])
    m = len(range(0, n, k))
    assert head["points_total"] == n and head["decimation"] == k and head["points"] == m <= max(1, max_points)
    assert head["schema"] == "sl-cloud" and head["version"] == 1 and head["point_step"] == 12 + 4 + 4
    for key, value in cloud_head.items():  # the scan's keys (published_us too), layout remade
        if key not in ("points", "fields", "is_dense"):
            assert head[key] == value, key
    assert [f["name"] for f in head["fields"]] == ["points", "confidence", "pixel"]
    assert len(frames) == 2 + len(head["fields"])
    for f in head["fields"]:
        raw = frames[f["frame"]]
        assert len(raw) == f["nbytes"] == m * f["count"] * f["itemsize"]
        got = np.frombuffer(raw, f["dtype"]).reshape(m, f["count"])
        full = c.points if f["name"] == "points" else c.fields[f["name"]]
        np.testing.assert_array_equal(got, np.asarray(full).reshape(n, f["count"])[::k])
    kind, msg = decode_message(frames)
    assert kind == "view" and len(msg.cloud) == m and msg.scan_id == 9
    with pytest.raises(ProtocolError):
        decode_cloud(frames)  # a view message is not on the cloud topic
