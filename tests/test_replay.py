"""replay:// plays capture folders back at device speed, alone and through the daemon."""

from __future__ import annotations

import time

import numpy as np
import pytest

import scanner
from daemon import Daemon
from scanner.calib import StereoCalibration
from scanner.capture import Capture, write_capture
from scanner.client import ScannerClient
from scanner.errors import CaptureFormatError, ParameterError, ScannerError
from scanner.patterns import default_pattern_set
from scanner.pointcloud import PointCloud
from tests.daemon_fakes import ipc_config

pytestmark = pytest.mark.timeout(300)

W, H = 32, 24


def _calib() -> StereoCalibration:
    K = np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]])
    return StereoCalibration(W, H, K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-60.0, 0, 0]),
                             metadata={"device_serial": "REC00042"})


def _folders(tmp_path, n: int = 2) -> list:
    seq = default_pattern_set().sequence()
    rng = np.random.default_rng(3)
    out = []
    for i in range(n):
        left = rng.integers(0, 1024, (len(seq), H, W)).astype(np.uint16)
        left[0, 0, 0] = i  # tag: which folder a capture came from
        cap = Capture(seq, left, left[::-1].copy(), _calib(), 10, {"note": f"take {i}"})
        out.append(write_capture(tmp_path / f"take{i}", cap))
    return out


def test_plays_folders_in_order_and_loops(tmp_path) -> None:
    a, b = _folders(tmp_path)
    with scanner.open(f"replay://{a},{b}?rate=0") as s:
        assert s.info.backend == "replay" and s.info.serial == "REC00042"
        assert s.calibration.calibration_id == _calib().calibration_id
        tags = [int(s.capture().left[0, 0, 0]) for _ in range(5)]
        assert tags == [0, 1, 0, 1, 0]
        cap = s.capture()
        assert cap.metadata["note"] == "take 1" and cap.metadata["replay_source"] == str(b)
        with pytest.raises(ValueError):
            cap.left[0, 0, 0] = 5  # shared frames are read-only


def test_loop_off_ends_with_end_of_replay(tmp_path) -> None:
    a, b = _folders(tmp_path)
    with scanner.open(f"replay://{a},{b}?rate=0&loop=0") as s:
        s.capture()
        s.capture()
        with pytest.raises(ScannerError) as ei:
            s.capture()
        assert ei.value.code == "end_of_replay"


def test_paced_at_device_speed_with_timestamps(tmp_path) -> None:
    (a,) = _folders(tmp_path, 1)
    rate = 600.0  # 18 frames -> 30 ms per capture
    with scanner.open(f"replay://{a}?rate={rate}") as s:
        t0 = time.monotonic()
        caps = [s.capture() for _ in range(4)]
        elapsed = time.monotonic() - t0
    assert elapsed >= 4 * 18 / rate * 0.99  # never faster than the sensor
    ts = caps[0].metadata["device_timestamps_us"]
    assert len(ts) == 18 and np.allclose(np.diff(ts), 1e6 / rate, atol=1)


@pytest.mark.parametrize("url, err, match", [
    ("replay://", ParameterError, "capture folder"),
    ("replay://{a}?speed=2", ParameterError, "does not take"),
    ("replay://{a}?rate=-1", ParameterError, "rate"),
    ("replay://{a}?loop=maybe", ParameterError, "boolean"),
    ("replay://{a},/nonexistent/x", CaptureFormatError, "not found"),
])
def test_bad_urls(tmp_path, url, err, match) -> None:
    (a,) = _folders(tmp_path, 1)
    with pytest.raises(err, match=match):
        scanner.open(url.format(a=a))


def _mean_processor(scanner_, capture):
    m = float(capture.left.mean())
    return PointCloud(np.full((10, 3), m, np.float32)), {"tag": int(capture.left[0, 0, 0])}


def test_daemon_over_replay_publishes_each_take_then_end_event(tmp_path) -> None:
    a, b = _folders(tmp_path)
    cfg = ipc_config(tmp_path, device=f"replay://{a},{b}?rate=2000&loop=0")
    with Daemon(cfg, processor=_mean_processor) as d, ScannerClient(d.control_endpoint) as c:
        sub = c.subscribe(events=True, timeout_s=10)
        c.start_continuous(rate_hz=0)
        clouds, ended = [], False
        for m in sub:
            if isinstance(m, dict):
                if m["type"] == "end_of_stream":
                    ended = True
                    break
                continue
            clouds.append(m)
        st = c.status()
    assert ended and [m.header["tag"] for m in clouds] == [0, 1]
    assert all(m.header["device_backend"] == "replay" and m.header["device_serial"] == "REC00042"
               for m in clouds)
    assert st["continuous"] is None and st["counters"]["faults"] == 0


@pytest.mark.slow
def test_replay_of_rendered_capture_reconstructs(tmp_path) -> None:
    """A rendered head capture replayed through the daemon's default (real) processing."""
    from hil_sim.render import simulate_capture, write_sim_capture

    res = simulate_capture("head", 350.0, seed=1)
    folder = write_sim_capture(tmp_path / "head", res)
    cfg = ipc_config(tmp_path, device=f"replay://{folder}?rate=120")
    with Daemon(cfg) as d, ScannerClient(d.control_endpoint, timeout_s=10) as c:
        cloud = c.scan(timeout_s=600)
    assert len(cloud) > 10000
    z = cloud.points[:, 2]
    assert 250 < float(np.median(z)) < 450  # the head at ~350 mm, in mm, left camera frame
    assert cloud.metadata["calibration_id"] == res.capture.calibration.calibration_id
