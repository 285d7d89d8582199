"""``scan {"still": true}``: a scan retried while the motion flag is set, never published as good
while moving (daemon.plan / daemon.processing, docs/stream.md)."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest

from scanner.capture import Capture
from scanner.client import DaemonError, ScannerClient
from scanner.pointcloud import PointCloud

pytestmark = pytest.mark.timeout(120)


def _moving_processor(flags: list[bool | None]):
    """Each capture in turn is reported moving (True), still (False) or without an estimate (None)."""
    lock = threading.Lock()
    calls = {"n": 0}

    def process(scanner: Any, capture: Capture) -> tuple[PointCloud, dict[str, Any]]:
        with lock:
            i = calls["n"]
            calls["n"] += 1
        flag = flags[min(i, len(flags) - 1)]
        pts = np.zeros((10, 3), np.float32)
        info: dict[str, Any] = {"marker": int(capture.metadata["marker"]), "capture_no": i}
        if flag is not None:
            info.update(motion_mm_s=9.5 if flag else 0.4, motion_flag=flag)
        return PointCloud(pts, {"confidence": np.ones(10, np.float32)}), info

    return process, calls


def _events(c: ScannerClient, fn, want: dict[str, int] | None = None
            ) -> tuple[Any, list[dict[str, Any]]]:
    """Run ``fn()`` with an event subscription open; (its result, events seen meanwhile).

    Events go through the daemon's publisher thread while the cloud comes back on the control
    channel, so some may still be on their way when ``fn`` returns (a full collection in this
    busy test process can hold them back for a while): the events are read until ``want``
    (event type -> count) has been seen, or for 0.5 s of silence when ``want`` is None, and at
    most 20 s - a missing event still fails the test's assertions."""
    with c.subscribe(clouds=False, events=True, timeout_s=0.5 if want is None else 20) as sub:
        out = fn()
        evs: list[dict[str, Any]] = []
        for m in sub:
            if not isinstance(m, dict):
                continue
            evs.append(m)
            if want is not None and all(
                    sum(e.get("type") == k for e in evs) >= n for k, n in want.items()):
                break
    return out, evs


def test_still_scan_retried_until_still(make_daemon) -> None:
    proc, calls = _moving_processor([True, True, False])
    d = make_daemon(processor=proc, sndhwm=64)  # see the next test
    with ScannerClient(d.control_endpoint, timeout_s=5) as c:
        cloud, evs = _events(c, lambda: c.scan(timeout_s=60, still=True), {"still_retry": 2})
        h = cloud.metadata
        assert h["still"] == {"ok": True, "attempt": 3, "attempts": 5}
        assert h["motion_flag"] is False and h["capture_no"] == 2
        retries = [e for e in evs if e.get("type") == "still_retry"]
        assert [e["attempt"] for e in retries] == [1, 2] and retries[0]["motion_mm_s"] == 9.5
        st = c.status()["counters"]
        assert st["scans_published"] == 1 and st["scans_withheld_moving"] == 2
    assert calls["n"] == 3


def test_still_scan_moving_every_time_is_not_published_as_good(make_daemon) -> None:
    proc, calls = _moving_processor([True])
    # a still scan that fails three times sends 10 events in about a second (6 state changes,
    # 2 still_retry, timing, still_failed): more than the default per-subscriber queue of 8, which
    # a starved test process (CI, load 15) did not drain in time and so lost still_failed
    d = make_daemon(processor=proc, sndhwm=64)
    with ScannerClient(d.control_endpoint, timeout_s=5) as c:
        cloud, evs = _events(c, lambda: c.scan(timeout_s=60, still=True, still_attempts=3),
                            {"still_failed": 1})
        h = cloud.metadata
        assert h["still"] == {"ok": False, "attempt": 3, "attempts": 3} and h["motion_flag"] is True
        failed = [e for e in evs if e.get("type") == "still_failed"]
        assert len(failed) == 1 and failed[0]["attempts"] == 3 and failed[0]["scan_id"] == h["scan_id"]
        assert c.status()["counters"]["scans_published"] == 1
        # an ordinary scan of a moving subject is published at once, flagged, with no still block
        plain = c.scan(timeout_s=20)
        assert plain.metadata["motion_flag"] is True and "still" not in plain.metadata
    assert calls["n"] == 4


def test_still_scan_without_estimate_says_unknown(make_daemon) -> None:
    proc, _ = _moving_processor([None])
    d = make_daemon(processor=proc)
    with ScannerClient(d.control_endpoint, timeout_s=5) as c:
        h = c.scan(timeout_s=60, still=True).metadata
        assert h["still"] == {"ok": None, "attempt": 1, "attempts": 5}


def test_still_arguments_validated(make_daemon) -> None:
    proc, _ = _moving_processor([False])
    d = make_daemon(processor=proc)
    with ScannerClient(d.control_endpoint, timeout_s=5) as c:
        for args, msg in [({"still": 1}, "still must be true or false"),
                          ({"still": True, "count": 2}, "one single scan"),
                          ({"still": True, "continuous": True}, "one single scan"),
                          ({"still": True, "still_attempts": 0}, "still_attempts"),
                          ({"still_attempts": 3}, "still scans only")]:
            with pytest.raises(DaemonError, match=msg):
                c.request("scan", args)
        r = c.request("scan", {"still": True, "still_attempts": 2})
        assert r["mode"] == "still" and r["still_attempts"] == 2
