"""The capture daemon with a fake scanner: control API, stream, pipelining, faults, health."""

from __future__ import annotations

import itertools
import json
import socket
import threading
import time

import numpy as np
import psutil
import pytest
import zmq

from daemon import Daemon, DaemonConfig, State, load_config
from daemon.notify import Watchdog, sd_notify, watchdog_interval_s
from scanner.client import DaemonError, ScannerClient
from scanner.errors import ParameterError, ScannerError
from scanner.stream import CloudMessage, decode_message
from tests.daemon_fakes import FakeDevice, ipc_config, marker_processor

pytestmark = pytest.mark.timeout(120)


def _consistent(msg: CloudMessage) -> bool:
    """Every coordinate and the confidence equal the capture's marker: one whole capture."""
    m = float(msg.header["marker"])
    return bool(np.all(msg.cloud.points == m) and np.all(msg.cloud.fields["confidence"] == m))


def _wait_for(pred, timeout_s: float = 10.0, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return False


@pytest.fixture
def fake() -> FakeDevice:
    return FakeDevice(fps=600.0)


@pytest.fixture
def daemon(make_daemon, fake):
    return make_daemon(fake)


def test_single_scan_status_and_calibration(daemon, fake) -> None:
    with ScannerClient(daemon.control_endpoint, timeout_s=5) as c:
        st = c.status()
        assert st["stream_endpoint"] == daemon.stream_endpoint
        cloud = c.scan(timeout_s=10)
        assert len(cloud) == 1000
        assert np.all(cloud.points == cloud.metadata["marker"])
        h = cloud.metadata
        assert h["device_serial"] == "FAKE0001" and h["units"] == "mm"
        assert h["calibration_id"] == fake.calibration.calibration_id
        assert h["capture_start_us"] <= h["capture_end_us"] <= h["published_us"]
        assert len(h["device_timestamps_us"]) == 18
        cal = c.get_calibration()
        assert cal.calibration_id == fake.calibration.calibration_id
        st = c.status()
        assert st["counters"]["scans_published"] == 1 and st["device"]["connected"]
        assert st["device"]["serial"] == "FAKE0001"
        assert st["counters"]["latency_ms"]["n"] == 1
        assert _wait_for(lambda: c.status()["state"] == "idle")


def test_continuous_every_cloud_whole_and_once(daemon) -> None:
    with ScannerClient(daemon.control_endpoint) as c:
        it = c.subscribe(max_messages=24, timeout_s=10)  # live once subscribe() returns
        c.start_continuous(rate_hz=0)
        msgs = list(it)
        c.stop()
    ids = [m.scan_id for m in msgs]
    assert ids == list(range(1, 25)), "lost or duplicated scan ids"
    assert all(_consistent(m) for m in msgs)
    assert c.dropped == 0


def test_pipelining_overlaps_capture_with_processing(tmp_path) -> None:
    """Capture of scan n+1 runs while scan n is processed (timestamps prove the overlap)."""
    dev = FakeDevice(fps=180.0)  # 18 frames: 100 ms per capture
    spans: dict[int, tuple[float, float]] = {}
    inner = marker_processor(delay_s=0.1)

    def proc(scanner, capture):
        t0 = time.time()
        out = inner(scanner, capture)
        spans[int(capture.metadata["marker"])] = (t0, time.time())
        return out

    with Daemon(ipc_config(tmp_path), opener=dev.opener, processor=proc) as d, \
            ScannerClient(d.control_endpoint) as c:
        it = c.subscribe(max_messages=6, timeout_s=10)
        c.request("scan", {"count": 5})
        msgs = list(it)
    assert [m.scan_id for m in msgs] == [1, 2, 3, 4, 5]
    overlaps = 0
    for a, b in itertools.pairwise(msgs):
        p_start, p_end = spans[a.header["marker"]]
        c_start, c_end = b.header["capture_start_us"] / 1e6, b.header["capture_end_us"] / 1e6
        overlaps += (c_start < p_end) and (c_end > p_start)
    assert overlaps >= 3, f"only {overlaps} of 4 captures overlapped the previous processing"


def test_three_subscribers_one_stalled(tmp_path) -> None:
    """Two readers get every cloud; the stalled one loses clouds; memory stays bounded."""
    dev = FakeDevice(fps=180.0)  # 100 ms per capture: 10 clouds/s, 30 MB/s
    n_pts = 150_000  # 150k x (12 + 4 + 4) B = 3 MB per cloud
    cfg = ipc_config(tmp_path)  # the default SNDHWM (8 messages per subscriber)
    proc = psutil.Process()
    with Daemon(cfg, opener=dev.opener, processor=marker_processor(points=n_pts)) as d, \
            ScannerClient(d.control_endpoint) as c1, ScannerClient(d.control_endpoint) as c2:
        stalled_ctx = zmq.Context()
        stalled = stalled_ctx.socket(zmq.SUB)
        stalled.rcvhwm = 1
        stalled.linger = 0
        stalled.subscribe(b"cloud")
        stalled.connect(d.stream_endpoint)
        n = 40
        got: dict[int, list[int]] = {1: [], 2: []}
        bad: list[int] = []

        def reader(k: int, cl: ScannerClient, ready: threading.Event) -> None:
            it = cl.subscribe(max_messages=n, timeout_s=20)  # the client is only used here
            ready.set()
            for m in it:
                got[k].append(m.scan_id)
                if not _consistent(m):
                    bad.append(m.scan_id)

        readies = [threading.Event(), threading.Event()]
        threads = [threading.Thread(target=reader, args=(k, cl, r))
                   for k, cl, r in ((1, c1, readies[0]), (2, c2, readies[1]))]
        for t in threads:
            t.start()
        assert all(r.wait(10) for r in readies)
        time.sleep(0.3)
        rss0 = proc.memory_info().rss
        c1.request("scan", {"count": n})
        for t in threads:
            t.join(60)
        rss1 = proc.memory_info().rss
        stalled_got = 0
        while stalled.poll(200):
            stalled.recv_multipart()
            stalled_got += 1
        stalled.close()
        stalled_ctx.term()
    assert got[1] == got[2] == list(range(1, n + 1))
    assert not bad
    assert stalled_got < n // 2, f"stalled subscriber got {stalled_got} of {n}: clouds were queued"
    published = n * 3e6
    # bounded by the stalled subscriber's queue (SNDHWM clouds, plus a few in flight and in the
    # socket buffers), not by what was published
    bound = (cfg.sndhwm + 6) * n_pts * 20
    assert rss1 - rss0 < bound, (f"RSS grew {(rss1 - rss0) / 1e6:.0f} MB for {published / 1e6:.0f} MB "
                                 f"published (bound {bound / 1e6:.0f} MB)")


def test_unplug_fault_recovery_no_corrupt_cloud(tmp_path) -> None:
    dev = FakeDevice(fps=600.0)
    with Daemon(ipc_config(tmp_path), opener=dev.opener, processor=marker_processor()) as d, \
            ScannerClient(d.control_endpoint) as c:
        it = c.subscribe(events=True, timeout_s=15)
        # a realistic rate: flooding the stream (rate_hz=0) fills this reader's queue with clouds,
        # and an event published then is dropped by design (docs/stream.md, "falls behind")
        c.start_continuous(rate_hz=30)
        clouds: list[CloudMessage] = []
        events: list[dict] = []
        phase = "before"
        for m in it:
            if isinstance(m, dict):
                events.append(m)
                if m["type"] == "fault" and phase == "before":
                    phase = "fault"
                    dev.fail_next = 0
                    # stays unplugged a while (reconnect attempts fail); replugged from a timer so
                    # that this reader keeps up with the stream (a reader that sleeps here lets
                    # the events of the reconnect overflow its high-water mark, as documented)
                    threading.Timer(0.2, setattr, (dev, "unplugged", False)).start()
                if m["type"] == "recovered":
                    phase = "after"
                continue
            clouds.append(m)
            if phase == "before" and len(clouds) == 5:
                dev.unplugged = True  # unplug mid-stream (the next capture raises)
            if phase == "after" and sum(1 for x in clouds if x.header.get("_after")) >= 5:
                break
            if phase == "after":
                m.header["_after"] = True
        c.stop()
        st = c.status()
    types = [e["type"] for e in events]
    assert "fault" in types and "recovered" in types
    assert types.index("fault") < types.index("recovered")
    fault = events[types.index("fault")]
    assert fault["code"] == "disconnected"
    states = [e["state"] for e in events if e["type"] == "state"]
    assert "fault" in states and "recovering" in states
    ids = [m.scan_id for m in clouds]
    assert ids == sorted(set(ids)), "duplicated or reordered scan ids"
    assert all(_consistent(m) for m in clouds)
    assert st["counters"]["faults"] >= 1 and st["counters"]["recoveries"] >= 1
    assert dev.opens >= 2


def test_vanish_during_capture_publishes_nothing_for_it(tmp_path) -> None:
    dev = FakeDevice(fps=600.0)
    dev.fail_next = 1
    with Daemon(ipc_config(tmp_path), opener=dev.opener, processor=marker_processor()) as d, \
            ScannerClient(d.control_endpoint) as c:
        it = c.subscribe(events=True, timeout_s=10)
        c.request("scan", {"count": 3})
        clouds, failed = [], []
        for m in it:
            if isinstance(m, dict):
                if m["type"] == "scan_failed":
                    failed.append(m)
                continue
            clouds.append(m)
            if len(clouds) == 2:  # the failed one is dropped from its job; 2 remain
                break
    assert len(failed) == 1 and failed[0]["stage"] == "capture"
    assert [m.scan_id for m in clouds] == [1, 2]
    assert all(_consistent(m) for m in clouds)


def test_processing_errors_are_reported_and_loop_continues(tmp_path) -> None:
    dev = FakeDevice(fps=0.0)
    inner = marker_processor()

    def flaky(scanner, capture):
        if capture.metadata["marker"] == 2:
            raise ZeroDivisionError("bug in the decoder")
        return inner(scanner, capture)

    with Daemon(ipc_config(tmp_path), opener=dev.opener, processor=flaky) as d, \
            ScannerClient(d.control_endpoint) as c:
        assert len(c.scan()) == 1000
        with pytest.raises(DaemonError) as ei:
            c.scan()
        assert ei.value.code == "internal" and "bug in the decoder" in ei.value.message
        assert len(c.scan()) == 1000
        st = c.status()
        assert st["counters"]["scans_failed"] == 1 and st["counters"]["scans_published"] == 2


def test_set_params_validated_all_or_nothing(daemon) -> None:
    with ScannerClient(daemon.control_endpoint) as c:
        before = c.request("get_params")
        for bad in ({"rate_hz": 1000}, {"rate_hz": "fast"}, {"nope": 1}, {"rate_hz": 5, "publish_raw": 3},
                    {"capture_timeout_s": float("nan")} if False else {"capture_timeout_s": -1}, {}):
            with pytest.raises(DaemonError) as ei:
                c.set_params(**bad)
            assert ei.value.code == "bad_parameter"
        assert c.request("get_params") == before
        res = c.set_params(rate_hz=4.5, publish_raw=True)
        assert res["rate_hz"] == 4.5 and res["publish_raw"] is True
        with pytest.raises(DaemonError, match="continuous or count"):
            c.request("scan", {"continuous": True, "count": 3})


def test_raw_frames_topic(tmp_path) -> None:
    dev = FakeDevice(fps=0.0)
    cfg = ipc_config(tmp_path, publish_raw=True)
    with Daemon(cfg, opener=dev.opener, processor=marker_processor()) as d, \
            ScannerClient(d.control_endpoint) as c:
        it = c.subscribe(clouds=True, frames=True, timeout_s=30, max_messages=2)
        c.request("scan", {"count": 1})
        msgs = list(it)
    raw = [m for m in msgs if not isinstance(m, CloudMessage)]
    assert len(raw) == 1
    fm, cloud = raw[0], next(m for m in msgs if isinstance(m, CloudMessage))
    assert fm.header["scan_id"] == cloud.scan_id == 1
    assert fm.left.shape == (18, 12, 16) and np.all(fm.left == cloud.header["marker"] % 1024)


def test_shutdown_command_stops_daemon(tmp_path, fake) -> None:
    d = Daemon(ipc_config(tmp_path), opener=fake.opener, processor=marker_processor()).start()
    with ScannerClient(d.control_endpoint) as c:
        assert c.shutdown() == {"shutting_down": True}
    d._run_thread.join(15)
    assert not d._run_thread.is_alive()
    assert d.state == State.STOPPED


def test_selftest_hook_runs_between_scans(tmp_path, fake) -> None:
    calls = []

    def selftest(scanner, args):
        calls.append(scanner.info.serial)
        if args.get("fail"):
            raise ScannerError("sphere probing error 0.9 mm above limit", code="selftest_failed")
        return {"passed": True}

    with Daemon(ipc_config(tmp_path), opener=fake.opener, processor=marker_processor(),
                selftest=selftest) as d, ScannerClient(d.control_endpoint) as c:
        assert _wait_for(lambda: c.status()["device"]["connected"])
        assert c.selftest() == {"passed": True}
        with pytest.raises(DaemonError) as ei:
            c.selftest(fail=True)
        assert ei.value.code == "selftest_failed"
    assert calls == ["FAKE0001", "FAKE0001"]


def test_selftest_without_hook_is_an_error(daemon) -> None:
    with ScannerClient(daemon.control_endpoint) as c, pytest.raises(DaemonError) as ei:
        c.selftest()
    assert ei.value.code == "unsupported"


def test_device_absent_at_start_then_appears(tmp_path) -> None:
    dev = FakeDevice(fps=0.0, unplugged=True)
    with Daemon(ipc_config(tmp_path), opener=dev.opener, processor=marker_processor()) as d, \
            ScannerClient(d.control_endpoint) as c:
        time.sleep(0.2)
        st = c.status()
        assert st["state"] == "connecting" and not st["device"]["connected"]
        dev.unplugged = False
        assert _wait_for(lambda: c.status()["state"] == "idle")
        assert len(c.scan()) == 1000


# -- health: sd_notify and watchdog ---------------------------------------------------------------
def _dgram(path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(5)
    return s


def test_sd_notify_datagram_and_abstract(tmp_path) -> None:
    s = _dgram(tmp_path / "notify")
    try:
        assert sd_notify("READY=1\nSTATUS=up", env={"NOTIFY_SOCKET": str(tmp_path / "notify")})
        assert s.recv(4096) == b"READY=1\nSTATUS=up"
    finally:
        s.close()
    name = f"scanner-test-{time.time_ns()}"
    a = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    a.bind("\0" + name)
    a.settimeout(5)
    try:
        assert sd_notify("WATCHDOG=1", env={"NOTIFY_SOCKET": "@" + name})
        assert a.recv(64) == b"WATCHDOG=1"
    finally:
        a.close()
    assert not sd_notify("READY=1", env={})
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000"}) == 2.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}) is None


def test_watchdog_pings_only_while_healthy(tmp_path) -> None:
    s = _dgram(tmp_path / "wd")
    healthy = {"ok": True}
    env = {"NOTIFY_SOCKET": str(tmp_path / "wd"), "WATCHDOG_USEC": "60000"}
    wd = Watchdog(lambda: healthy["ok"], env=env)
    assert wd.interval_s == pytest.approx(0.03)
    wd.start()
    try:
        assert s.recv(64) == b"WATCHDOG=1"
        healthy["ok"] = False
        time.sleep(0.1)
        s.settimeout(0.01)
        while True:  # drain pings sent before the flip
            try:
                s.recv(64)
            except TimeoutError:
                break
        skipped = wd.skipped
        s.settimeout(0.2)
        with pytest.raises(TimeoutError):
            s.recv(64)
        assert wd.skipped > skipped
    finally:
        wd.stop()
        s.close()


def test_daemon_notifies_ready_status_and_watchdog(tmp_path, fake) -> None:
    s = _dgram(tmp_path / "n")
    env = {"NOTIFY_SOCKET": str(tmp_path / "n"), "WATCHDOG_USEC": "100000"}
    with Daemon(ipc_config(tmp_path), opener=fake.opener, processor=marker_processor(), notify_env=env):
        msgs = []
        end = time.monotonic() + 5
        while time.monotonic() < end and not (any(m.startswith(b"READY=1") for m in msgs)
                                              and b"WATCHDOG=1" in msgs):
            msgs.append(s.recv(4096))
    s.close()
    assert any(m.startswith(b"READY=1") for m in msgs)
    assert any(b"STATUS=" in m for m in msgs)
    assert b"WATCHDOG=1" in msgs


def test_hung_capture_stops_watchdog(tmp_path) -> None:
    dev = FakeDevice(fps=18 / 3.0)  # a 3 s capture: the loop looks hung for a short timeout
    d = Daemon(ipc_config(tmp_path, capture_timeout_s=0.05), opener=dev.opener,
               processor=marker_processor())
    with d, ScannerClient(d.control_endpoint) as c:
        assert _wait_for(lambda: c.status()["state"] == "idle")
        assert d._healthy()
        c.request("scan", {"count": 1})
        assert _wait_for(lambda: not d._healthy(), timeout_s=10)


# -- configuration ---------------------------------------------------------------------------------
def test_config_toml_and_flag_override(tmp_path) -> None:
    p = tmp_path / "d.toml"
    p.write_text('device = "sim://?seed=2"\n[endpoints]\ncontrol = "tcp://127.0.0.1:7000"\n'
                 '[scan]\nrate_hz = 3.0\n[stream]\nsndhwm = 3\n')
    cfg = load_config(p, control="tcp://127.0.0.1:7100")
    assert cfg.device == "sim://?seed=2" and cfg.control == "tcp://127.0.0.1:7100"
    assert cfg.rate_hz == 3.0 and cfg.sndhwm == 3 and cfg.stream == "tcp://127.0.0.1:5561"
    assert DaemonConfig().control == "tcp://127.0.0.1:5560"


@pytest.mark.parametrize("text, match", [
    ('[endpoints]\ncontrol = "tcp://0.0.0.0:5560"\n', "beyond loopback needs CURVE"),
    ('[endpoints]\nstream = "tcp://*:5561"\n', "beyond loopback needs CURVE"),
    ('[endpoints]\nstream = "tcp://192.168.1.4:5561"\n', "beyond loopback needs CURVE"),
    ('[scan]\nrate_hz = 500.0\n', "rate_hz"),
    ('[scan]\nrate = 5\n', "unknown key scan.rate"),
    ('[scan]\nrate_hz = "x"\n', "must be a number"),
    ('bogus = 1\n', "unknown key"),
    ('[auth]\ncurve = true\n', "server_secret_key"),
    ('not toml = = 1', "not valid TOML"),
])
def test_config_refusals(tmp_path, text, match) -> None:
    p = tmp_path / "d.toml"
    p.write_text(text)
    with pytest.raises(ParameterError, match=match):
        load_config(p)


def test_loopback_endpoints_accepted() -> None:
    for ep in ("tcp://127.0.0.1:1", "tcp://localhost:2", "tcp://[::1]:3", "ipc:///tmp/x"):
        DaemonConfig(control=ep, stream="tcp://127.0.0.1:9").validate()


def test_events_are_json_with_schema(tmp_path, fake) -> None:
    """Events carry schema, version, type and time; state events name old and new states."""
    with Daemon(ipc_config(tmp_path), opener=fake.opener, processor=marker_processor()) as d:
        ctx = zmq.Context()
        sub = ctx.socket(zmq.SUB)
        sub.linger = 0
        sub.subscribe(b"event")
        sub.connect(d.stream_endpoint)
        evs = []
        with ScannerClient(d.control_endpoint) as c:
            end = time.monotonic() + 5
            while time.monotonic() < end and len([e for e in evs if e["type"] == "timing"]) < 1:
                if not evs:
                    if sub.poll(2000):
                        evs.append(decode_message(sub.recv_multipart())[1])
                        c.request("scan", {"count": 1})
                    continue
                if sub.poll(500):
                    evs.append(decode_message(sub.recv_multipart())[1])
        sub.close()
        ctx.term()
    assert evs[0]["type"] == "hello"
    for e in evs:
        assert e["schema"] == "sl-event" and e["version"] == 1 and isinstance(e["time_us"], int)
        json.dumps(e)
    states = [(e["previous"], e["state"]) for e in evs if e["type"] == "state"]
    assert ("idle", "scanning") in states
    timing = next(e for e in evs if e["type"] == "timing")
    assert timing["scan_id"] == 1 and timing["points"] == 1000


def test_factory_selftest_hook_refuses_network_supplied_paths() -> None:
    from daemon.core import factory_selftest

    for bad in ({"db_url": "sqlite:////etc/x"}, {"report_dir": "/"}, {"operator": 5}):
        with pytest.raises(ParameterError):
            factory_selftest(None, bad)
