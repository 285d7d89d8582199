"""ScannerClient and ``scanner record`` against a daemon with a fake scanner."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import zmq

from scanner.client import ClientKeys, DaemonError, ScannerClient
from scanner.errors import DeviceTimeoutError, ParameterError
from scanner.pointcloud import PointCloud, read_ply
from scanner.stream import CloudMessage, decode_cloud, encode_cloud
from tests.daemon_fakes import FakeDevice, marker_processor

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def daemon(make_daemon):
    return make_daemon(FakeDevice(fps=600.0), processor=marker_processor(points=300))


def test_no_daemon_times_out(tmp_path) -> None:
    with ScannerClient(f"ipc://{tmp_path}/nobody", timeout_s=0.3) as c:
        with pytest.raises(DeviceTimeoutError, match="did not answer"):
            c.status()
        with pytest.raises(DeviceTimeoutError):  # the socket was renewed; still no answer
            c.ping()


def test_error_response_raises_with_code(daemon) -> None:
    with ScannerClient(daemon.control_endpoint) as c:
        with pytest.raises(DaemonError) as ei:
            c.request("warp_drive")
        assert ei.value.code == "unknown_command"
        assert c.ping()["pong"] is True  # the client still works after an error


def test_stream_endpoint_from_status_and_explicit(daemon) -> None:
    with ScannerClient(daemon.control_endpoint) as c:
        assert c.stream_endpoint == daemon.stream_endpoint
    with ScannerClient(daemon.control_endpoint, daemon.stream_endpoint) as c:
        cloud = c.scan()
        assert len(cloud) == 300 and cloud.metadata["scan_id"] == 1


def test_dropped_counts_gaps_per_session() -> None:
    c = ScannerClient("ipc:///nonexistent")
    try:
        for sid, session in ((1, "a"), (2, "a"), (5, "a"), (1, "b"), (3, "b")):
            frames = encode_cloud(PointCloud(np.zeros((1, 3), np.float32)),
                                  {"scan_id": sid, "session": session})
            c._track(decode_cloud([bytes(memoryview(f)) if not isinstance(f, bytes) else f for f in frames]))
        assert c.dropped == 2 + 1 and c.received == 5
    finally:
        c.close()


def test_subscription_closed_with_client(daemon) -> None:
    c = ScannerClient(daemon.control_endpoint)
    sub = c.subscribe(timeout_s=0.1)
    c.close()  # must not hang on the open subscription
    c.close()
    assert sub.sock.closed


def test_keys_argument_checked() -> None:
    with pytest.raises(ParameterError):
        ScannerClient("ipc:///x", keys="not keys")
    assert isinstance(ScannerClient("ipc:///x", keys=("a", "b")).keys, ClientKeys)


def test_record_command_writes_ply_and_header(daemon, tmp_path) -> None:
    from scanner.cli import main

    out = tmp_path / "rec"
    rc = main(["record", "--endpoint", daemon.control_endpoint, "--out", str(out), "--scan",
               "--count", "3", "--json"])
    assert rc == 0
    plys = sorted(out.glob("scan_*.ply"))
    assert len(plys) == 3
    for p in plys:
        cloud = read_ply(p)
        h = json.loads(p.with_suffix(".json").read_text())
        assert len(cloud) == 300 and h["points"] == 300 and h["schema"] == "sl-cloud"
        assert np.all(cloud.points == h["marker"])
        assert np.all(cloud.fields["confidence"] == h["marker"])
    assert (out / "events.jsonl").exists()


def test_two_clients_concurrent_scans(daemon) -> None:
    """Each client's scan() returns its own request's cloud."""
    results: dict[int, list] = {0: [], 1: []}

    def worker(k: int) -> None:
        with ScannerClient(daemon.control_endpoint) as c:
            for _ in range(3):
                results[k].append(c.scan(timeout_s=20).metadata)

    ts = [threading.Thread(target=worker, args=(k,)) for k in (0, 1)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(60)
    ids = [m["scan_id"] for k in (0, 1) for m in results[k]]
    assert len(ids) == 6 and len(set(ids)) == 6
    for k in (0, 1):
        reqs = [m["request"] for m in results[k]]
        assert len(set(reqs)) == 3


def test_cloud_message_nbytes() -> None:
    frames = [bytes(memoryview(f)) if not isinstance(f, bytes) else f
              for f in encode_cloud(PointCloud(np.zeros((10, 3), np.float32)), {"scan_id": 1})]
    msg = decode_cloud(frames)
    assert isinstance(msg, CloudMessage) and msg.nbytes == 120
    assert zmq.zmq_version_info() >= (4, 3)
