"""MCAP (ROS 2) recordings read back by third-party readers (mcap + mcap-ros2-support, rosbags)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mcap_ros2")

from scanner.calib import StereoCalibration
from scanner.capture import Capture
from scanner.errors import CaptureFormatError
from scanner.mcap_io import McapRecorder, mcap_captures, read_mcap, write_capture_mcap
from scanner.patterns import default_pattern_set
from scanner.pointcloud import PointCloud

W, H = 32, 24


def _calib() -> StereoCalibration:
    K = np.array([[30.0, 0, W / 2], [0, 31.0, H / 2], [0, 0, 1]])
    return StereoCalibration(W, H, K, np.array([0.01, -0.02, 0, 0, 0.001]), K, np.zeros(5), np.eye(3),
                             np.array([-60.0, 0, 0]), metadata={"device_serial": "REC00042"})


def _cloud(n: int = 300, seed: int = 1) -> PointCloud:
    rng = np.random.default_rng(seed)
    return PointCloud((rng.normal(size=(n, 3)) * 30 + [0, 0, 400]).astype(np.float32), {
        "confidence": rng.random(n).astype(np.float32), "intensity": rng.random(n).astype(np.float32),
        "pixel": rng.integers(0, 1280, (n, 2)).astype(np.uint16)})


def _capture(seed: int = 2) -> Capture:
    seq = default_pattern_set().sequence()
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 1024, (len(seq), H, W)).astype(np.uint16)
    ts = [1_700_000_000_000_000 + 8333 * i for i in range(len(seq))]
    return Capture(seq, left, left[::-1].copy(), _calib(), 10, {"device_timestamps_us": ts})


def _header(scan_id: int, t0_us: int, frames: int = 0) -> dict:
    return {"scan_id": scan_id, "session": "abc", "device_serial": "REC00042", "bit_depth": 10,
            "device_timestamps_us": [t0_us + 8333 * i for i in range(frames or 1)]}


@pytest.fixture
def recording(tmp_path):
    path = tmp_path / "rec.mcap"
    clouds = [_cloud(seed=s) for s in (1, 2)]
    cap = _capture()
    with McapRecorder(path, calibration=_calib(), sequence=cap.sequence) as rec:
        rec.write_event({"schema": "sl-event", "version": 1, "type": "hello", "time_us": 1_600_000_000_000})
        for i, c in enumerate(clouds):
            h = _header(i + 1, cap.metadata["device_timestamps_us"][0] + i * 10**6, len(cap.sequence.frames))
            rec.write_frames(cap.left, cap.right, h)
            rec.write_cloud(c, h)
    return path, clouds, cap


def test_mcap_ros2_reader_decodes_pointcloud2(recording):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, clouds, cap = recording
    got: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for _s, ch, m, msg in reader.iter_decoded_messages(
                topics=["/scanner/points", "/scanner/left/camera_info", "/scanner/left/image_raw"]):
            got.setdefault(ch.topic, []).append((m.log_time, msg))
    (t0, pc), (t1, _) = got["/scanner/points"]
    assert t0 == cap.metadata["device_timestamps_us"][0] * 1000 and t1 == t0 + 10**9
    assert pc.header.frame_id == "left_camera_optical" and pc.width == len(clouds[0]) and pc.height == 1
    names = [f.name for f in pc.fields]
    assert names == ["x", "y", "z", "confidence", "intensity", "pixel"]
    dt = np.dtype({"names": names, "formats": ["<f4"] * 5 + [("<u2", (2,))],
                   "offsets": [f.offset for f in pc.fields], "itemsize": pc.point_step})
    rec = np.frombuffer(bytes(pc.data), dt)
    xyz_m = np.stack([rec["x"], rec["y"], rec["z"]], 1)
    np.testing.assert_allclose(xyz_m * 1000, clouds[0].points, rtol=1e-6)  # ROS: metres
    np.testing.assert_array_equal(rec["pixel"], clouds[0].fields["pixel"])
    np.testing.assert_array_equal(rec["confidence"], clouds[0].fields["confidence"])
    _, info = got["/scanner/left/camera_info"][0]
    np.testing.assert_array_equal(np.reshape(info.k, (3, 3)), _calib().K1)
    assert info.distortion_model == "plumb_bob" and len(info.d) == 5 and info.width == W
    imgs = got["/scanner/left/image_raw"]
    assert len(imgs) == 2 * len(cap.sequence.frames)
    assert [t for t, _ in imgs[:3]] == [t * 1000 for t in cap.metadata["device_timestamps_us"][:3]]
    first = imgs[0][1]
    assert first.encoding == "mono16"
    np.testing.assert_array_equal(np.frombuffer(bytes(first.data), "<u2").reshape(H, W), cap.left[0])


def test_rosbags_reads_clouds_and_images(recording):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path, clouds, cap = recording
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.topic == "/scanner/points"]
        msgs = [reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages(connections=conns)]
        imgs = [c for c in reader.connections if c.topic == "/scanner/right/image_raw"]
        right = [reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages(connections=imgs)]
    assert len(msgs) == 2
    from rosbags.typesys.stores.ros2_humble import sensor_msgs__msg__PointField as PF

    m = msgs[1]
    assert [(f.name, f.datatype, f.count) for f in m.fields][-1] == ("pixel", PF.UINT16, 2)
    off = {f.name: f.offset for f in m.fields}
    data = m.data.reshape(-1, m.point_step)
    z = data[:, off["z"]:off["z"] + 4].copy().view("<f4").ravel()
    np.testing.assert_allclose(z * 1000, clouds[1].points[:, 2], rtol=1e-6)
    pix = data[:, off["pixel"]:off["pixel"] + 4].copy().view("<u2").reshape(-1, 2)
    np.testing.assert_array_equal(pix, clouds[1].fields["pixel"])
    np.testing.assert_array_equal(right[1].data.view("<u2").reshape(H, W), cap.right[1])


def test_our_reader_and_replay_round_trip(recording, tmp_path):
    import scanner

    path, clouds, cap = recording
    rec = read_mcap(path)
    assert [h["scan_id"] for h, _ in rec.clouds] == [1, 2]
    np.testing.assert_allclose(rec.clouds[0][1].points, clouds[0].points, rtol=1e-6)
    assert rec.clouds[0][1].fields["pixel"].dtype == np.uint16
    np.testing.assert_array_equal(rec.clouds[0][1].fields["pixel"], clouds[0].fields["pixel"])
    assert rec.events[0]["type"] == "hello"
    assert rec.metadata["sl-scanner"]["format"] == "sl-mcap"
    caps = mcap_captures(path)
    assert len(caps) == 2
    np.testing.assert_array_equal(caps[1].left, cap.left)
    with scanner.open(f"replay://{path}?rate=0&loop=0") as dev:
        got = dev.capture()
        np.testing.assert_array_equal(got.right, cap.right)
        assert got.calibration.calibration_id == _calib().calibration_id
        dev.capture()
        with pytest.raises(scanner.errors.ScannerError, match="end of the recording"):
            dev.capture()


def test_capture_mcap_and_errors(tmp_path):
    cap = _capture()
    p = write_capture_mcap(tmp_path / "one.mcap", _cloud(), cap, source="take1")
    (only,) = mcap_captures(p)
    np.testing.assert_array_equal(only.left, cap.left)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(CaptureFormatError, match=r"bad\.mcap"):
        read_mcap(bad)
    with McapRecorder(tmp_path / "nof.mcap") as r:
        r.write_cloud(_cloud(), _header(1, 10))
    with pytest.raises(CaptureFormatError, match=r"sequence\.json"):
        mcap_captures(tmp_path / "nof.mcap")


@pytest.mark.timeout(120)
def test_record_format_mcap_from_a_daemon(make_daemon, tmp_path):
    from scanner.cli import main
    from tests.daemon_fakes import FakeDevice, marker_processor

    d = make_daemon(FakeDevice(fps=600.0), processor=marker_processor(points=300), publish_raw=True)
    out = tmp_path / "rec.mcap"
    rc = main(["record", "--endpoint", d.control_endpoint, "--out", str(out), "--format", "mcap", "--frames",
               "--scan", "--count", "3", "--json"])
    assert rc == 0 and out.is_file() and not list(tmp_path.glob(".rec.mcap.*"))
    rec = read_mcap(out)
    assert [h["scan_id"] for h, _ in rec.clouds] == [1, 2, 3]
    for h, c in rec.clouds:
        assert len(c) == 300 and h["device_serial"] == "FAKE0001"
        np.testing.assert_allclose(c.points, h["marker"], rtol=1e-6)  # the fake's marker value, mm
    assert rec.events and all(e["schema"] == "sl-event" for e in rec.events)
    assert len(rec.frames["left"]) >= 3 and len(rec.frames["left"]) == len(rec.frames["right"])
    assert "calibration.yaml" in rec.attachments
