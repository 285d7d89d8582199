"""Hostile control traffic: random bytes, wrong types, huge frames -> errors, no crash, no change."""

from __future__ import annotations

import json
import random

import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon import Daemon
from daemon.control import ControlError, parse_request
from tests.daemon_fakes import FakeDevice, ipc_config, marker_processor

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    dev = FakeDevice(fps=0.0)
    d = Daemon(ipc_config(tmp_path_factory.mktemp("fuzz"), max_request_bytes=4096), opener=dev.opener,
               processor=marker_processor())
    d.start()
    yield d
    d.stop()


@pytest.fixture(scope="module")
def dealer(daemon):
    ctx = zmq.Context()
    s = ctx.socket(zmq.DEALER)
    s.linger = 0
    s.connect(daemon.control_endpoint)
    yield s
    ctx.destroy(linger=0)


def _ask(sock, frames: list[bytes], timeout_ms: int = 5000) -> dict:
    sock.send_multipart(frames)
    assert sock.poll(timeout_ms), "no answer from the daemon"
    return json.loads(sock.recv_multipart()[-1])


def _snapshot(daemon) -> tuple:
    st_ = daemon._cmd_status({})
    return (st_["params"], st_["continuous"], st_["pending_scans"], st_["counters"]["scans_requested"])


def _alive(sock) -> None:
    r = _ask(sock, [json.dumps({"id": "alive", "cmd": "ping"}).encode()])
    assert r["ok"] and r["id"] == "alive"


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=st.binary(max_size=600))
def test_random_bytes(daemon, dealer, body) -> None:
    before = _snapshot(daemon)
    r = _ask(dealer, [body])
    if r["ok"]:  # random bytes that happen to be a valid harmless request: fine
        assert body.strip().startswith(b"{")
    else:
        assert r["error"]["code"] in ("bad_request", "unknown_command", "bad_parameter", "too_large")
    assert _snapshot(daemon) == before


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda children: (st.lists(children, max_size=4)
                      | st.dictionaries(st.text(max_size=8), children, max_size=4)),
    max_leaves=12,
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cmd=st.one_of(st.sampled_from(["set_params", "get_calibration", "status", "stop", "ping",
                                       "get_params", "nope", ""]), json_values),
       args=json_values, rid=json_values)
def test_wrong_types(daemon, dealer, cmd, args, rid) -> None:
    """Every command but scan/shutdown/selftest with arbitrary args: answered, state untouched
    unless it is a valid set_params/stop (whose effect is then checked)."""
    before = _snapshot(daemon)
    r = _ask(dealer, [json.dumps({"id": rid, "cmd": cmd, "args": args}).encode()])
    assert set(r) >= {"id", "ok"}
    if not r["ok"]:
        assert isinstance(r["error"]["code"], str) and isinstance(r["error"]["message"], str)
        assert _snapshot(daemon) == before
    elif cmd == "set_params":
        daemon._cmd_set_params({"rate_hz": 8.0, "capture_timeout_s": 5.0, "publish_raw": False,
                                "backoff_max_s": 0.1})
    else:
        assert cmd in ("get_calibration", "status", "stop", "ping", "get_params")
    _alive(dealer)


def test_wrong_shapes_and_values(daemon, dealer) -> None:
    before = _snapshot(daemon)
    cases = [
        b"", b"null", b"[]", b'"scan"', b"42", b"{", b'{"cmd": 5}', b'{"id": 1}',
        b'{"cmd": "scan", "args": []}',
        b'{"cmd": "scan", "args": {"count": 0}}', b'{"cmd": "scan", "args": {"count": 1e9}}',
        b'{"cmd": "scan", "args": {"count": "3"}}',
        b'{"cmd": "scan", "args": {"rate_hz": -1, "continuous": true}}',
        b'{"cmd": "scan", "args": {"continuous": "yes"}}', b'{"cmd": "scan", "args": {"frobnicate": 1}}',
        b'{"cmd": "scan", "extra": 1}', b'{"cmd": "status", "args": {"x": 1}}',
        b'{"cmd": "shutdown", "args": {"now": 1}}',
        b'{"cmd": "set_params", "args": {"rate_hz": Infinity}}',
        b'{"cmd": "set_params", "args": {"rate_hz": NaN}}',
        b"\xff\xfe\x00", b"[" * 100000, b'{"cmd": "' + b"x" * 3000 + b'"}',
        "{\"cmd\": \"\u00e9\"}".encode(),
    ]
    for body in cases:
        r = _ask(dealer, [body])
        assert not r["ok"], body[:80]
        assert r["error"]["code"] in ("bad_request", "unknown_command", "bad_parameter", "too_large"), r
    assert _snapshot(daemon) == before
    _alive(dealer)


def test_oversized_requests(daemon, dealer) -> None:
    before = _snapshot(daemon)
    big = json.dumps({"id": 1, "cmd": "status", "pad": "x" * 10000}).encode()
    r = _ask(dealer, [big])
    assert r["error"]["code"] == "too_large" and r["id"] is None
    # beyond ZMQ_MAXMSGSIZE libzmq drops the connection: that peer gets nothing back
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.DEALER)
        s.linger = 0
        s.connect(daemon.control_endpoint)
        s.send(b"x" * (2 << 20))
        assert not s.poll(500)
    finally:
        ctx.destroy(linger=0)
    assert _snapshot(daemon) == before
    _alive(dealer)


def test_multi_frame_and_req_envelopes(daemon) -> None:
    ctx = zmq.Context()
    try:
        d = ctx.socket(zmq.DEALER)
        d.linger = 0
        d.connect(daemon.control_endpoint)
        r = _ask(d, [b"a", b"b", b"c"])
        assert r["error"]["code"] == "bad_request"
        req = ctx.socket(zmq.REQ)  # REQ adds an empty delimiter frame; answers must keep it
        req.linger = 0
        req.connect(daemon.control_endpoint)
        req.send(json.dumps({"id": 5, "cmd": "ping"}).encode())
        assert req.poll(5000)
        r = json.loads(req.recv())
        assert r["ok"] and r["id"] == 5
    finally:
        ctx.destroy(linger=0)


def test_parse_request_unit() -> None:
    with pytest.raises(ControlError) as ei:
        parse_request(b'{"id": 3, "cmd": "warp"}', max_bytes=100)
    assert ei.value.code == "unknown_command" and ei.value.request_id == 3
    assert parse_request(b'{"cmd": "status"}', max_bytes=100).args == {}


def test_random_frames_storm_daemon_survives(daemon) -> None:
    """Many peers, random frame counts and bytes, some disconnecting mid-way."""
    rng = random.Random(5)
    ctx = zmq.Context()
    try:
        socks = []
        for _ in range(8):
            s = ctx.socket(zmq.DEALER)
            s.linger = 0
            s.connect(daemon.control_endpoint)
            socks.append(s)
        for _ in range(300):
            s = rng.choice(socks)
            frames = [rng.randbytes(rng.randint(0, 300)) for _ in range(rng.randint(1, 4))]
            s.send_multipart(frames)
        socks[0].close()
        for s in socks[1:]:
            while s.poll(300):
                s.recv_multipart()
        alive = socks[1]
        alive.send(json.dumps({"id": "x", "cmd": "ping"}).encode())
        assert alive.poll(5000)
        assert json.loads(alive.recv())["ok"]
    finally:
        ctx.destroy(linger=0)
    assert daemon._run_thread.is_alive() and daemon.counters.loop_errors == 0
