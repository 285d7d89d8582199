"""The stream hub (daemon.hub): 3 daemons, 20 subscribers on loopback, every cloud of every unit
under its serial's topic; a slow consumer loses only its own messages; CURVE on both sides."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zmq

from daemon.auth import CurveServer, generate_keypair
from daemon.hub import StreamHub, parse_upstream
from scanner.client import ClientKeys, ScannerClient
from scanner.errors import ParameterError, ProtocolError
from scanner.stream import decode_hub_message, hub_topic, split_hub_topic
from tests.daemon_fakes import FakeDevice

pytestmark = pytest.mark.timeout(180)

SERIALS = ["SN-HUB-A", "SN-HUB-B", "SN-HUB-C"]


def _daemons(make_daemon, tmp_path, fps: float = 1500.0, **cfg):
    return [make_daemon(FakeDevice(serial=sn, fps=fps), control=f"ipc://{tmp_path}/c{i}",
                        stream=f"ipc://{tmp_path}/s{i}", **cfg) for i, sn in enumerate(SERIALS)]


def _wait(cond, timeout_s: float = 20.0, what: str = "", diag=None) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}" + (f": {diag()}" if diag else ""))


class Consumer:
    """One subscriber thread: clouds per serial (scan ids), hello seen, topic/serial mismatches."""

    def __init__(self, ctx: zmq.Context, endpoint: str, keys: ClientKeys | None = None,
                 topics: tuple[bytes, ...] = (b"cloud/",), read: bool = True, rcvhwm: int = 1000) -> None:
        self.sock = ctx.socket(zmq.SUB)
        self.sock.linger = 0
        self.sock.rcvhwm = rcvhwm
        if keys is not None:
            keys.apply(self.sock)
        for t in topics:
            self.sock.setsockopt(zmq.SUBSCRIBE, t)
        self.sock.setsockopt(zmq.SUBSCRIBE, hub_topic(b"event", "hub"))
        self.sock.connect(endpoint)
        self.clouds: dict[str, list[int]] = {}
        self.events: list[tuple[str, dict]] = []
        self.hello = threading.Event()
        self.bad: list[str] = []
        self.read = read
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.read:
                time.sleep(0.05)
                continue
            if not self.sock.poll(50):
                continue
            frames = self.sock.recv_multipart(copy=False)
            try:
                kind, serial, msg = decode_hub_message(frames)
            except ProtocolError as exc:
                self.bad.append(repr(exc))
                continue
            if kind == "event":
                if msg.get("type") == "hello" and serial == "hub":
                    self.hello.set()
                else:
                    self.events.append((serial, msg))
            elif kind == "cloud":
                if msg.header["device_serial"] != serial:
                    self.bad.append(f"topic {serial} carries {msg.header['device_serial']}")
                marker = float(msg.cloud.points[0, 0])
                if not np.all(msg.cloud.points == marker):
                    self.bad.append(f"{serial} scan {msg.header['scan_id']}: corrupted points")
                self.clouds.setdefault(serial, []).append(int(msg.header["scan_id"]))

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)
        self.sock.close(linger=0)


def _scan_all(daemons, n: int, keys: ClientKeys | None = None) -> None:
    for d in daemons:
        with ScannerClient(d.control_endpoint, keys=keys) as c:
            c.request("scan", {"count": n})


def test_topics_and_upstream_specs():
    assert hub_topic(b"cloud", "SN/1") == b"cloud/SN_1/"
    assert split_hub_topic(b"event/SN0042/") == ("event", "SN0042")
    with pytest.raises(ProtocolError, match="KIND/SERIAL/"):
        split_hub_topic(b"cloud")
    u = parse_upstream("SN7=tcp://board:5561")
    assert (u.serial, u.endpoint) == ("SN7", "tcp://board:5561")
    assert parse_upstream("ipc:///run/s").serial is None
    with pytest.raises(ParameterError, match="SERIAL"):
        parse_upstream("board:5561")
    up = parse_upstream("ipc:///x")  # loss between a daemon and the hub: gaps in scan_id per session
    for sid in (1, 2, 5, 6):
        StreamHub._count_gap(up, {"scan_id": sid, "session": "s1"})
    StreamHub._count_gap(up, {"scan_id": 1, "session": "s2"})  # a restarted daemon starts again
    assert up.missed_clouds == 2
    with pytest.raises(ParameterError, match="at least one"):
        StreamHub([], "tcp://127.0.0.1:*")


def test_three_daemons_twenty_subscribers(make_daemon, tmp_path):
    # the daemons' queue toward the hub is deeper than their default (4): here the hub shares one
    # loaded process (and its GIL) with 20 consumer threads and 3 daemons, and this test is about
    # the hub's fan-out; loss on that leg is counted by the hub (missed_clouds, test below)
    daemons = _daemons(make_daemon, tmp_path, sndhwm=200)
    # the first upstream names its serial, the other two learn it from their clouds
    ups = [f"{SERIALS[0]}=ipc://{tmp_path}/s0", f"ipc://{tmp_path}/s1", f"ipc://{tmp_path}/s2"]
    n = 12
    ctx = zmq.Context()
    with StreamHub(ups, "tcp://127.0.0.1:*", sndhwm=64) as hub:
        subs = [Consumer(ctx, hub.bound_endpoint, topics=(b"cloud/", b"event/") if i == 0 else (b"cloud/",))
                for i in range(20)]
        try:
            _wait(lambda: all(s.hello.is_set() for s in subs), what="hello from the hub")
            _wait(lambda: all(u["ready"] for u in hub.stats()["upstreams"]), what="upstreams ready")
            _scan_all(daemons, n)
            _wait(lambda: all(sum(map(len, s.clouds.values())) >= 3 * n or s.bad for s in subs), 60,
                  "every cloud at every subscriber")
            time.sleep(0.2)  # nothing extra (no duplicates) arrives afterwards
            for s in subs:
                assert s.bad == []
                assert sorted(s.clouds) == sorted(SERIALS)
                for sn in SERIALS:
                    assert s.clouds[sn] == list(range(1, n + 1)), sn
            # events too, under the unit's serial (timing events follow each unit's clouds)
            _wait(lambda: sum(e.get("type") == "timing" for _, e in subs[0].events) >= 3 * n, 10, "events")
            timing = {}
            for sn, e in subs[0].events:
                if e.get("type") == "timing":
                    timing.setdefault(sn, []).append(e["scan_id"])
            assert timing == {sn: list(range(1, n + 1)) for sn in SERIALS}
            assert all(not s.events for s in subs[1:])  # not subscribed to events: none sent
            st = hub.stats()
            assert [u["serial"] for u in st["upstreams"]] == SERIALS
            assert all(u["received"]["cloud"] == n and u["missed_clouds"] == 0 for u in st["upstreams"])
            assert st["errors"] == 0 and st["subscriptions"] >= 40
        finally:
            for s in subs:
                s.close()
    ctx.term()


def test_slow_consumer_does_not_block_the_others(make_daemon, tmp_path):
    # paced units (about 17 scans/s each) and deeper daemon queues (see the test above): the fast
    # consumers keep up even on a loaded machine, the stalled one cannot
    daemons = _daemons(make_daemon, tmp_path, fps=300.0, sndhwm=200)
    ctx = zmq.Context()
    with StreamHub([d.stream_endpoint for d in daemons], f"ipc://{tmp_path}/hub", sndhwm=16) as hub:
        stalled = Consumer(ctx, hub.bound_endpoint, read=False, rcvhwm=2)
        fast = [Consumer(ctx, hub.bound_endpoint, topics=(hub_topic(b"cloud", sn),)) for sn in SERIALS]
        try:
            _wait(lambda: all(s.hello.is_set() for s in fast)
                  and all(u["ready"] for u in hub.stats()["upstreams"]), what="ready")
            n = 30
            _scan_all(daemons, n)
            _wait(lambda: all(len(s.clouds.get(sn, [])) >= n for s, sn in zip(fast, SERIALS, strict=True)),
                  60, "the fast consumers' clouds",
                  lambda: (hub.stats(), [(s.clouds, s.bad) for s in fast]))
            for s, sn in zip(fast, SERIALS, strict=True):
                assert list(s.clouds) == [sn]  # a per-unit subscription sees that unit only
                assert s.clouds[sn] == list(range(1, n + 1))
            assert hub.stats()["forwarded"] >= 3 * n  # the hub went on while one consumer stalled
            stalled.read = True
            time.sleep(0.5)
            got = sum(map(len, stalled.clouds.values()))
            assert got < 3 * n  # it lost what did not fit its queues, and nobody else did
        finally:
            for s in (stalled, *fast):
                s.close()
    ctx.term()


def test_curve_on_both_sides(make_daemon, tmp_path):
    kd = tmp_path / "keys"
    daemon_srv = generate_keypair(kd, "daemon")
    hub_srv = generate_keypair(kd, "hubserver")
    hub_client = generate_keypair(kd, "hubclient")
    viewer = generate_keypair(kd, "viewer")
    intruder = generate_keypair(kd, "intruder")
    d_allowed = tmp_path / "daemon-allowed"
    d_allowed.mkdir()
    (d_allowed / "hubclient.key").write_bytes(hub_client[0].read_bytes())
    (d_allowed / "viewer.key").write_bytes(viewer[0].read_bytes())  # lets the test ask for scans
    h_allowed = tmp_path / "hub-allowed"
    h_allowed.mkdir()
    (h_allowed / "viewer.key").write_bytes(viewer[0].read_bytes())
    daemons = _daemons(make_daemon, tmp_path, fps=300.0, sndhwm=200, curve=True,
                       server_secret_key=str(daemon_srv[1]),
                       allowed_clients=str(d_allowed))
    ctx = zmq.Context()
    hub = StreamHub([d.stream_endpoint for d in daemons], "tcp://127.0.0.1:*",
                    curve_server=CurveServer(str(hub_srv[1]), str(h_allowed)),
                    upstream_keys=ClientKeys(hub_client[1], daemon_srv[0]))
    with hub:
        good = Consumer(ctx, hub.bound_endpoint, keys=ClientKeys(viewer[1], hub_srv[0]))
        bad = Consumer(ctx, hub.bound_endpoint, keys=ClientKeys(intruder[1], hub_srv[0]))
        plain = Consumer(ctx, hub.bound_endpoint)
        try:
            _wait(lambda: good.hello.is_set() and all(u["ready"] for u in hub.stats()["upstreams"]),
                  what="CURVE hub ready")
            _scan_all(daemons, 3, keys=ClientKeys(viewer[1], daemon_srv[0]))
            _wait(lambda: sum(map(len, good.clouds.values())) >= 9, 30, "clouds through CURVE",
                  lambda: (hub.stats(), good.clouds, good.bad))
            assert {sn: v for sn, v in good.clouds.items()} == {sn: [1, 2, 3] for sn in SERIALS}
            time.sleep(0.3)
            assert not bad.hello.is_set() and bad.clouds == {}
            assert not plain.hello.is_set() and plain.clouds == {}
        finally:
            for s in (good, bad, plain):
                s.close()
    ctx.term()
