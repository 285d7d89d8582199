"""CurveZMQ: peers without an allowed key receive nothing and change nothing."""

from __future__ import annotations

import time

import pytest
import zmq
from zmq.utils.monitor import recv_monitor_message

from daemon import Daemon
from daemon.auth import generate_keypair
from scanner.client import ClientKeys, ScannerClient
from scanner.errors import DeviceTimeoutError
from tests.daemon_fakes import FakeDevice, ipc_config, marker_processor

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def keys(tmp_path):
    kd = tmp_path / "keys"
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    server = generate_keypair(kd, "server")
    good = generate_keypair(kd, "good")
    bad = generate_keypair(kd, "intruder")
    (allowed / "good.key").write_bytes(good[0].read_bytes())
    return {"server": server, "good": good, "bad": bad, "allowed": allowed}


@pytest.fixture
def secure_daemon(tmp_path, keys):
    dev = FakeDevice(fps=600.0)
    cfg = ipc_config(tmp_path, control="tcp://127.0.0.1:*", stream="tcp://127.0.0.1:*", curve=True,
                     server_secret_key=str(keys["server"][1]), allowed_clients=str(keys["allowed"]))
    with Daemon(cfg, opener=dev.opener, processor=marker_processor()) as d:
        yield d


def _auth_failed(sock: zmq.Socket, timeout_s: float = 5.0) -> bool:
    """True when the socket's monitor reports HANDSHAKE_FAILED_AUTH."""
    mon = sock.get_monitor_socket()
    end = time.monotonic() + timeout_s
    try:
        while time.monotonic() < end:
            if mon.poll(200):
                ev = recv_monitor_message(mon)
                if ev["event"] == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
                    return True
        return False
    finally:
        sock.disable_monitor()
        mon.close(linger=0)


def test_allowed_client_works(secure_daemon, keys) -> None:
    k = ClientKeys(keys["good"][1], keys["server"][0])
    with ScannerClient(secure_daemon.control_endpoint, keys=k) as c:
        assert c.status()["curve"] is True
        assert len(c.scan(timeout_s=10)) == 1000


def test_intruder_controller_gets_nothing_changes_nothing(secure_daemon, keys) -> None:
    before = secure_daemon.counters.control_requests
    k = ClientKeys(keys["bad"][1], keys["server"][0])  # knows the server key, not allowed
    with ScannerClient(secure_daemon.control_endpoint, keys=k, timeout_s=1.0) as c:
        with pytest.raises(DeviceTimeoutError):
            c.request("scan", {"continuous": True})
        with pytest.raises(DeviceTimeoutError):
            c.shutdown()
    ctx = zmq.Context()
    try:  # a plain (NULL security) peer: also nothing
        s = ctx.socket(zmq.DEALER)
        s.linger = 0
        s.connect(secure_daemon.control_endpoint)
        s.send(b'{"id": 1, "cmd": "shutdown"}')
        assert not s.poll(1000)
        s2 = ctx.socket(zmq.DEALER)
        s2.linger = 0
        k.apply(s2)
        s2.connect(secure_daemon.control_endpoint)
        assert _auth_failed(s2)
    finally:
        ctx.destroy(linger=0)
    assert secure_daemon.counters.control_requests == before
    assert secure_daemon.counters.scans_requested == 0
    assert secure_daemon._run_thread.is_alive()
    good = ClientKeys(keys["good"][1], keys["server"][0])
    with ScannerClient(secure_daemon.control_endpoint, keys=good) as c:
        st = c.status()
    assert st["continuous"] is None and st["counters"]["scans_requested"] == 0


def test_intruder_subscriber_receives_nothing(secure_daemon, keys) -> None:
    good = ClientKeys(keys["good"][1], keys["server"][0])
    bad = ClientKeys(keys["bad"][1], keys["server"][0])
    ctx = zmq.Context()
    try:
        intruder = ctx.socket(zmq.SUB)
        intruder.linger = 0
        bad.apply(intruder)
        intruder.subscribe(b"")
        mon = intruder.get_monitor_socket()
        intruder.connect(secure_daemon.stream_endpoint)
        plain = ctx.socket(zmq.SUB)
        plain.linger = 0
        plain.subscribe(b"")
        plain.connect(secure_daemon.stream_endpoint)
        with ScannerClient(secure_daemon.control_endpoint, keys=good) as c:
            sub = c.subscribe(max_messages=5, timeout_s=10)
            c.start_continuous(rate_hz=0)
            got = [m.scan_id for m in sub]
            c.stop()
        assert got == [1, 2, 3, 4, 5]
        assert not intruder.poll(300) and not plain.poll(300)
        failed = False
        end = time.monotonic() + 5
        while time.monotonic() < end and not failed:
            if mon.poll(200):
                failed = recv_monitor_message(mon)["event"] == zmq.EVENT_HANDSHAKE_FAILED_AUTH
        assert failed, "the intruder's handshake was not refused"
        mon.close(linger=0)
    finally:
        ctx.destroy(linger=0)


def test_keys_command_writes_usable_pair(tmp_path) -> None:
    from scanner.cli import main

    assert main(["keys", "generate", "--out", str(tmp_path / "k"), "--name", "viewer"]) == 0
    pub, sec = tmp_path / "k" / "viewer.key", tmp_path / "k" / "viewer.key_secret"
    assert pub.is_file() and sec.is_file() and (sec.stat().st_mode & 0o077) == 0
    assert main(["keys", "generate", "--out", str(tmp_path / "k"), "--name", "viewer"]) != 0
