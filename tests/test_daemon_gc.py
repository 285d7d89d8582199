"""The daemon frees reference cycles that hold frames on its own schedule (daemon.memory.
CycleCollector), not when Python's oldest generation happens to run: a faulty unit's tracebacks
kept the lost scans' raw frames for minutes (a 30-min fault soak grew 950 -> 1360 MB)."""

from __future__ import annotations

import gc
import time
import weakref
from typing import Any, ClassVar

import numpy as np
import pytest

from daemon import Daemon
from daemon.memory import CycleCollector
from scanner.client import DaemonError, ScannerClient
from scanner.errors import DeviceDisconnectedError
from tests.daemon_fakes import FakeDevice, FakeScanner, ipc_config, marker_processor

pytestmark = pytest.mark.timeout(300)


class _Cycle:
    """Garbage only the cyclic collector can free: it refers to itself and holds a frame."""

    def __init__(self, refs: list[weakref.ref[Any]]) -> None:
        self.me = self
        self.frame = np.zeros((800, 1280), np.uint16)
        refs.append(weakref.ref(self.frame))


class _LeakyScanner(FakeScanner):
    """Leaves a cycle behind in every capture; the first capture also fails (a fault)."""

    refs: ClassVar[list[weakref.ref[Any]]] = []
    fail_first = True

    def _capture(self, *, timeout_s: float) -> Any:
        _Cycle(self.refs)
        if _LeakyScanner.fail_first:
            _LeakyScanner.fail_first = False
            try:
                raise OSError(19, "No such device")
            except OSError as exc:  # the traceback's frames now form a cycle with the error
                raise DeviceDisconnectedError(f"{self.url}: vanished") from exc
        return super()._capture(timeout_s=timeout_s)


@pytest.fixture
def no_automatic_gc():
    """A long-lived daemon's collector: the oldest generation effectively never runs by itself."""
    was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def test_cycles_holding_frames_are_freed_after_scans_and_faults(tmp_path, no_automatic_gc) -> None:
    dev = FakeDevice()
    _LeakyScanner.refs, _LeakyScanner.fail_first = [], True
    cfg = ipc_config(tmp_path, device="fake://leaky", backoff_initial_s=0.05)
    with Daemon(cfg, opener=lambda url: _LeakyScanner(url, dev), processor=marker_processor(50)) as d, \
            ScannerClient(d.control_endpoint, d.stream_endpoint) as c:
        # collect after every scan (the defaults wait 2 s, and 100 x the last collection's time)
        d.runtime.gc.interval_s, d.runtime.gc.time_share = 0.0, 1e9
        with pytest.raises(DaemonError, match="vanished"):
            c.scan(timeout_s=120)
        for _ in range(3):
            assert len(c.scan(timeout_s=120)) == 50
        end = time.monotonic() + 10
        while c.status()["state"] != "idle" and time.monotonic() < end:
            time.sleep(0.02)
        time.sleep(0.3)  # the processing thread collects right after its last scan
        assert d.runtime.counters.recoveries >= 1
        refs = list(_LeakyScanner.refs)
        assert len(refs) >= 4  # the failed capture and three good ones
        alive = sum(r() is not None for r in refs[:-1])  # the newest cycle may postdate the last sweep
        assert alive == 0, f"{alive} of {len(refs) - 1} frames held by reference cycles are still in memory"
        assert d.runtime.gc.collections >= 2 and d.runtime.gc.freed > 0


def test_collections_are_rate_limited() -> None:
    cc = CycleCollector(interval_s=3600.0)
    assert cc.maybe_collect(force=True) is not None
    assert cc.maybe_collect() is None  # too soon
    assert cc.collections == 1
    slow = CycleCollector(interval_s=0.0, time_share=0.01)
    slow.maybe_collect(force=True)
    slow.last_ms = 1000.0  # a 1 s collection: the next one waits 100 s
    assert slow.maybe_collect() is None and slow.maybe_collect(force=True) is not None
