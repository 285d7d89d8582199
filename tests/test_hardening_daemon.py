"""Issue 15 regression suite, daemon side: continuous-scan leases, bind failures, request ids.

Each test reproduces a defect a hostile probe found (it failed before the fix).
"""

from __future__ import annotations

import json
import math
import socket
import time

import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon import Daemon
from daemon.control import DEFAULT_LEASE_S, ControlError, parse_request
from scanner.client import ScannerClient
from scanner.errors import ScannerError
from scanner.stream import decode_message
from tests.daemon_fakes import FakeDevice, ipc_config, marker_processor

pytestmark = pytest.mark.timeout(120)


def _wait_for(pred, timeout_s: float = 10.0, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return False


@pytest.fixture
def daemon(tmp_path):
    d = Daemon(ipc_config(tmp_path), opener=FakeDevice(fps=2000.0).opener, processor=marker_processor(50))
    d.start()
    yield d
    d.stop()


def _dealer(ctx: zmq.Context, ep: str) -> zmq.Socket:
    s = ctx.socket(zmq.DEALER)
    s.linger = 0
    s.connect(ep)
    return s


def _ask(s: zmq.Socket, cmd: str, args: dict | None = None, rid: int = 1) -> dict:
    s.send(json.dumps({"id": rid, "cmd": cmd, "args": args or {}}).encode())
    assert s.poll(5000), f"no answer to {cmd}"
    return json.loads(s.recv())


# -- 1. continuous scanning on a lease ----------------------------------------------------------
def test_continuous_lapses_without_a_client_and_says_so(daemon) -> None:
    ctx = zmq.Context()
    try:
        owner = _dealer(ctx, daemon.control_endpoint)
        with ScannerClient(daemon.control_endpoint) as watcher:
            sub = watcher.subscribe(clouds=False, events=True, timeout_s=0.2)
            r = _ask(owner, "scan", {"continuous": True, "rate_hz": 50, "lease_s": 0.4})
            assert r["ok"], r
            assert r["result"]["lease_s"] == 0.4
            assert watcher.status()["continuous"]["request"] == r["result"]["request"]
            owner.close()  # the client dies without a word
            # another client's requests do not renew someone else's lease
            assert _wait_for(lambda: watcher.status()["continuous"] is None, 5.0)
            events = []
            end = time.monotonic() + 3
            while time.monotonic() < end and not any(e.get("type") == "lease_expired" for e in events):
                events.extend(sub)
                sub = watcher.subscribe(clouds=False, events=True, timeout_s=0.2) if sub.sock.closed else sub
            lapsed = [e for e in events if e.get("type") == "lease_expired"]
            assert lapsed and lapsed[0]["request"] == r["result"]["request"]
            assert lapsed[0]["lease_s"] == 0.4
    finally:
        ctx.destroy(linger=0)


def test_a_stall_of_the_daemon_is_not_the_clients_silence(daemon) -> None:
    """The control loop held up for longer than the lease (here by a slow command; a full GC
    pause, swap or a suspended VM do the same) while the owner's keepalive waits in the
    socket: the lease holds, because the renewal is read before the lease is judged.  (The
    stall seen in CI was outside the loop's own work - another thread holding the interpreter
    while the loop polled - which this test does not reproduce; the loop now skips the lease
    check on the turn after any stall, wherever it happened.)"""
    real_ping = daemon.api.commands["ping"]

    def slow_ping(args):
        time.sleep(0.9)  # the loop does nothing else meanwhile
        return real_ping(args)

    daemon.api.commands["ping"] = slow_ping
    ctx = zmq.Context()
    try:
        owner, other = _dealer(ctx, daemon.control_endpoint), _dealer(ctx, daemon.control_endpoint)
        rid = _ask(owner, "scan", {"continuous": True, "rate_hz": 20, "lease_s": 0.6})["result"]["request"]
        other.send(json.dumps({"id": 1, "cmd": "ping", "args": {}}).encode())
        time.sleep(0.4)  # the loop is inside the slow ping now
        owner.send(json.dumps({"id": 2, "cmd": "keepalive", "args": {}}).encode())
        assert other.poll(5000) and owner.poll(5000)
        ka = json.loads(owner.recv())
        assert ka["ok"] and ka["result"]["renewed"] is True, ka
        st_ = _ask(owner, "status", rid=3)["result"]
        assert st_["continuous"] is not None and st_["continuous"]["request"] == rid, st_["continuous"]
        _ask(owner, "stop", rid=4)
    finally:
        ctx.destroy(linger=0)


def test_lease_renewed_by_keepalive_and_by_the_owners_requests(daemon) -> None:
    ctx = zmq.Context()
    try:
        owner = _dealer(ctx, daemon.control_endpoint)
        # a 1.5 s lease renewed every ~0.15 s: a loaded CI host once held this client thread off
        # for 0.7 s, which a 0.5 s lease (rightly) did not survive
        rid = _ask(owner, "scan", {"continuous": True, "rate_hz": 20, "lease_s": 1.5})["result"]["request"]
        end = time.monotonic() + 3.3
        i = 0
        while time.monotonic() < end:  # over 2 leases long, renewed alternately
            i += 1
            if i % 2:
                ka = _ask(owner, "keepalive", {}, rid=i)
                assert ka["ok"] and ka["result"]["renewed"] is True, ka
                assert ka["result"]["request"] == rid
            else:
                assert _ask(owner, "status", rid=i)["result"]["continuous"]["request"] == rid
            time.sleep(0.15)
        st_ = _ask(owner, "status", rid=999)["result"]
        assert st_["continuous"]["request"] == rid and 0 < st_["continuous"]["lease_left_s"] <= 1.5
        # a new connection renews by naming the request (a client whose socket was re-made)
        other = _dealer(ctx, daemon.control_endpoint)
        assert _ask(other, "keepalive", {"request": rid})["result"]["renewed"] is True
        assert _ask(other, "keepalive", {"request": rid + 100})["result"]["renewed"] is False
        # stop naming another request leaves this one running
        assert _ask(other, "stop", {"request": rid + 100})["result"]["stopped_continuous"] is False
        assert _ask(other, "stop", {"request": rid})["result"]["stopped_continuous"] is True
    finally:
        ctx.destroy(linger=0)


def test_default_lease_is_documented_and_applied(daemon) -> None:
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "stream.md").read_text()
    assert f"default {DEFAULT_LEASE_S:g} s" in doc
    with ScannerClient(daemon.control_endpoint) as c:
        res = c.start_continuous(5.0)
        assert res["lease_s"] == DEFAULT_LEASE_S
        assert c.status()["continuous"]["lease_s"] == DEFAULT_LEASE_S
        c.stop()


@pytest.mark.parametrize("lease", [0, -1, 1e9, "10", True, float("nan")])
def test_bad_lease_refused(daemon, lease) -> None:
    ctx = zmq.Context()
    try:
        s = _dealer(ctx, daemon.control_endpoint)
        body = json.dumps({"id": 1, "cmd": "scan", "args": {"continuous": True, "lease_s": lease}})
        s.send(body.encode())
        assert s.poll(5000)
        r = json.loads(s.recv())
        assert not r["ok"] and r["error"]["code"] in ("bad_parameter", "bad_request")
        assert _ask(s, "status", rid=2)["result"]["continuous"] is None
    finally:
        ctx.destroy(linger=0)


def test_config_continuous_runs_without_lease(tmp_path) -> None:
    d = Daemon(ipc_config(tmp_path, continuous=True, rate_hz=50.0), opener=FakeDevice(fps=2000.0).opener,
               processor=marker_processor(10))
    with d, ScannerClient(d.control_endpoint) as c:
        assert c.status()["continuous"]["lease_s"] is None


# -- 2. bind failure ------------------------------------------------------------------------------
def test_bind_failure_is_a_clear_error_and_does_not_hang(tmp_path) -> None:
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    try:
        for which in ("control", "stream"):
            cfg = ipc_config(tmp_path / which, **{which: f"tcp://127.0.0.1:{port}"})
            (tmp_path / which).mkdir()
            d = Daemon(cfg, opener=FakeDevice().opener, processor=marker_processor(10))
            t0 = time.monotonic()
            with pytest.raises(ScannerError) as ei:
                d.start(timeout_s=5)
            assert time.monotonic() - t0 < 5
            assert ei.value.code == "bind_failed"
            assert f"tcp://127.0.0.1:{port}" in ei.value.message and which in ei.value.message
            assert "in use" in ei.value.message.lower()
            d._run_thread.join(5)
            assert not d._run_thread.is_alive()  # the context terminated: nothing left open
    finally:
        busy.close()


def test_bind_failure_tells_systemd(tmp_path) -> None:
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(tmp_path / "notify"))
    ns.settimeout(5)
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    try:
        cfg = ipc_config(tmp_path, control=f"tcp://127.0.0.1:{busy.getsockname()[1]}")
        d = Daemon(cfg, opener=FakeDevice().opener, notify_env={"NOTIFY_SOCKET": str(tmp_path / "notify")})
        with pytest.raises(ScannerError):
            d.start(timeout_s=5)
        msg = ns.recv(4096).decode()
        assert "ERRNO=" in msg and "STATUS=" in msg and "bind" in msg
    finally:
        busy.close()
        ns.close()


# -- 7. request ids -----------------------------------------------------------------------------
@pytest.mark.parametrize("raw_id", ["NaN", "1e400", "-Infinity", "Infinity", "-1e400"])
def test_non_finite_request_id_is_bad_request(raw_id) -> None:
    body = f'{{"id": {raw_id}, "cmd": "ping"}}'.encode()
    with pytest.raises(ControlError) as ei:
        parse_request(body, max_bytes=65536)
    assert ei.value.code == "bad_request"
    assert getattr(ei.value, "request_id", "x") is None


@pytest.mark.parametrize("raw_id", ['{"a": 1}', "[1, 2]"])
def test_structured_request_id_is_bad_request(raw_id) -> None:
    with pytest.raises(ControlError) as ei:
        parse_request(f'{{"id": {raw_id}, "cmd": "ping"}}'.encode(), max_bytes=65536)
    assert ei.value.code == "bad_request" and "id" in ei.value.message


_scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.text(max_size=20),
                     st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -0.0]))
_ids = st.recursive(_scalars, lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c,
                                                                                   max_size=3), max_leaves=6)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rid=_ids)
def test_any_request_id_answer_is_strict_json(rid) -> None:
    """Whatever the id, the answer (ok or error) is strict JSON and echoes only a valid id."""
    from daemon.control import error_response, ok_response

    body = json.dumps({"id": rid, "cmd": "ping"}).encode()  # Python writes NaN/Infinity
    try:
        req = parse_request(body, max_bytes=1 << 20)
        out = ok_response(req.id, {})
    except ControlError as exc:
        out = error_response(getattr(exc, "request_id", None), exc.code, exc.message)
    doc = json.loads(out, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    echoed = doc["id"]
    assert echoed is None or isinstance(echoed, (str, int, float, bool))
    if isinstance(echoed, float):
        assert math.isfinite(echoed)


def test_hello_event_carries_session(daemon) -> None:
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.SUB)
        s.linger = 0
        s.setsockopt(zmq.SUBSCRIBE, b"event")
        s.connect(daemon.stream_endpoint)
        assert s.poll(5000)
        kind, ev = decode_message(s.recv_multipart())
        assert kind == "event" and ev["type"] == "hello"
        assert ev["session"] == daemon.session
    finally:
        ctx.destroy(linger=0)


# -- 6. self-test through the daemon leaves the unit as it found it -------------------------------
def test_selftest_restores_unit_and_reports_state(tmp_path) -> None:
    import threading

    from scanner.capabilities import ExposureControl, SceneRestore
    from tests.daemon_fakes import FakeScanner

    class Unit(FakeScanner, ExposureControl, SceneRestore):
        scene = "head"
        _exp = 4000

        @property
        def exposure_us(self) -> int:
            return self._exp

        @exposure_us.setter
        def exposure_us(self, us: int) -> None:
            type(self)._exp = int(us)

        def scene_snapshot(self):
            return type(self).scene

        def restore_scene(self, snap) -> None:
            type(self).scene = snap

    fake = FakeDevice(fps=2000.0)
    seen: dict = {}
    go = threading.Event()

    def hook(scanner, args):
        type(scanner).scene = "plane600"
        scanner.exposure_us = 900
        go.wait(10)
        raise RuntimeError("the self-test crashed half way")

    d = Daemon(ipc_config(tmp_path), opener=lambda url: Unit(url, fake), processor=marker_processor(10),
               selftest=hook)
    with d, ScannerClient(d.control_endpoint) as c:
        assert _wait_for(lambda: c.status()["device"]["connected"])
        t = threading.Thread(target=lambda: seen.setdefault("r", _try(lambda: c.selftest(timeout_s=30))))
        t.start()
        with ScannerClient(d.control_endpoint) as watcher:
            assert _wait_for(lambda: watcher.status()["state"] == "selftest", 10)
            go.set()
            t.join(30)
            assert isinstance(seen["r"], ScannerError)
            assert Unit.scene == "head" and Unit._exp == 4000
            assert _wait_for(lambda: watcher.status()["state"] == "idle", 10)


def _try(fn):
    try:
        return fn()
    except ScannerError as exc:
        return exc
