"""Issue 15 regression suite, ``scanner record``: wire names, kill-safety, stopping what it started."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon import Daemon
from scanner.client import ScannerClient
from scanner.commands.record import record
from scanner.pointcloud import PointCloud
from scanner.stream import decode_cloud, encode_cloud
from tests.daemon_fakes import FakeDevice, ipc_config, marker_processor

pytestmark = pytest.mark.timeout(180)
ROOT = Path(__file__).resolve().parents[1]
GOOD_SESSION = "0123456789abcdef"


def _cloud_msg(session, scan_id):
    cloud = PointCloud(np.zeros((3, 3), np.float32), {})
    frames = encode_cloud(cloud, {"session": session, "scan_id": scan_id})
    return decode_cloud([f if isinstance(f, bytes) else f.tobytes() for f in frames])


class _FakeSub:
    def __init__(self, msgs):
        self.msgs = list(msgs)

    def __iter__(self):
        return self

    def __next__(self):
        if not self.msgs:
            raise KeyboardInterrupt  # the user presses Ctrl-C once the stream is drained
        return self.msgs.pop(0)

    def poll(self, timeout_s):
        return next(self)

    def __enter__(self):
        return self

    def __exit__(self, *a):
        pass

    def close(self):
        pass


class _FakeClient:
    dropped = 0
    continuous_request = None

    def __init__(self, msgs):
        self.msgs = msgs
        self.calls: list[tuple] = []

    def subscribe(self, **kw):
        return _FakeSub(self.msgs)

    def start_continuous(self, rate_hz=None, lease_s=None):
        self.calls.append(("start", rate_hz))
        self.continuous_request = 7
        return {"request": 7, "lease_s": 10.0}

    def stop(self, request=None):
        self.calls.append(("stop", request))
        return {"stopped_continuous": True}

    def request(self, *a, **k):
        self.calls.append(("request", a))
        return {"request": 1}


def _rec(c, out, request=None) -> dict:
    """record() until the fake stream's Ctrl-C (which the old record() did not catch)."""
    try:
        return record(c, out, count=None, duration_s=None, request=request, quiet=True)
    except KeyboardInterrupt:
        return {"saved": None, "rejected": None, "interrupted": "escaped record()"}


# -- 3. names from the wire --------------------------------------------------------------------
@pytest.mark.parametrize("session, scan_id", [
    ("x/../../../escaped", 1), ("../" * 3 + "abc", 2), ("/tmp/abs", 3), ("0123456789ABCDEF", 4),
    ("0123456789abcde", 5), (GOOD_SESSION + "0", 6), (12345, 7), (GOOD_SESSION, "8/../../x"),
    (GOOD_SESSION, -1), (GOOD_SESSION, True), (GOOD_SESSION, 1.5), (None, 9)])
def test_record_drops_messages_with_bad_names(tmp_path, caplog, session, scan_id) -> None:
    out = tmp_path / "a" / "b" / "out"
    c = _FakeClient([_cloud_msg(session, scan_id), _cloud_msg(GOOD_SESSION, 11)])
    summary = _rec(c, out)
    files = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file())
    assert files == ["a/b/out/events.jsonl", f"a/b/out/scan_{GOOD_SESSION}_000011.json",
                     f"a/b/out/scan_{GOOD_SESSION}_000011.ply"]
    assert summary["saved"] == 1 and summary["rejected"] == 1
    assert any("dropped" in r.getMessage() for r in caplog.records)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(session=st.one_of(st.text(max_size=40), st.from_regex(r"[0-9a-f]{16}", fullmatch=True)),
       scan_id=st.one_of(st.integers(-5, 10**7), st.text(max_size=8),
                         st.floats(allow_nan=False, allow_infinity=False)))
def test_record_never_writes_outside_out(tmp_path_factory, session, scan_id) -> None:
    base = tmp_path_factory.mktemp("rec")
    out = base / "o"
    _rec(_FakeClient([_cloud_msg(session, scan_id)]), out)
    for p in base.rglob("*"):
        assert p == out or p.parent == out, p
        assert p == out or p.name == "events.jsonl" or p.name.startswith(f"scan_{session}_")


# -- 4. kill-safe files ------------------------------------------------------------------------
def test_header_json_is_written_atomically(tmp_path, monkeypatch) -> None:
    """A kill before the header's rename leaves no header at all, not a partial one."""
    import scanner.fsutil as fsutil

    real = os.replace

    def killed(src, dst, *a, **k):
        if str(dst).endswith(".json"):
            raise KeyboardInterrupt  # SIGTERM between writing the header and renaming it
        return real(src, dst, *a, **k)

    c = _FakeClient([_cloud_msg(GOOD_SESSION, 1)])
    monkeypatch.setattr(fsutil.os, "replace", killed)
    _rec(c, tmp_path)
    assert list(tmp_path.glob("scan_*.ply")) and not list(tmp_path.glob("scan_*.json"))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # temporaries removed


def test_files_honour_the_umask(tmp_path) -> None:
    old = os.umask(0o022)
    try:
        _rec(_FakeClient([_cloud_msg(GOOD_SESSION, 1)]), tmp_path)
    finally:
        os.umask(old)
    for p in tmp_path.glob("scan_*"):
        assert p.stat().st_mode & 0o777 == 0o644, (p, oct(p.stat().st_mode))


def test_continuous_stopped_on_interrupt_in_process() -> None:
    c = _FakeClient([_cloud_msg(GOOD_SESSION, 1)])
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        s = _rec(c, Path(d), request="continuous")
    assert s["interrupted"] is True and ("stop", 7) in c.calls


# -- 1 + 4 as processes: signals to record --------------------------------------------------------
def _spawn_record(ep: str, out: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "scanner.cli", "record", "--endpoint", ep,
                             "--out", str(out), "--continuous", "--rate", "20"], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_record_process_signals(tmp_path, sig) -> None:
    d = Daemon(ipc_config(tmp_path), opener=FakeDevice(fps=2000.0).opener, processor=marker_processor(50))
    with d, ScannerClient(d.control_endpoint) as c:
        out = tmp_path / "out"
        p = _spawn_record(d.control_endpoint, out)
        try:
            assert _wait(lambda: len(list(out.glob("*.json"))) >= 3, 60), p.stderr and p.stderr.read()
            for i in range(3):  # events to record
                c.set_params(publish_raw=bool(i % 2))
            assert _wait(lambda: (out / "events.jsonl").exists()
                         and (out / "events.jsonl").read_text().count("\n") >= 3, 10)
            p.send_signal(sig)
            p.communicate(timeout=30)
            if sig != signal.SIGKILL:
                assert p.returncode == 0
                # the client stopped what it started, long before the 10 s lease would
                assert c.status()["continuous"] is None
            else:
                st_ = c.status()["continuous"]
                assert st_ is None or st_["lease_s"] == 10.0  # the lease will end it
        finally:
            if p.poll() is None:
                p.kill()
        for j in out.glob("*.json"):
            json.loads(j.read_text())  # every header complete
        lines = (out / "events.jsonl").read_text().splitlines()
        assert len(lines) >= 3 and all(json.loads(x)["type"] for x in lines)
        assert not [q for q in out.iterdir() if q.name.startswith(".")] or sig == signal.SIGKILL
