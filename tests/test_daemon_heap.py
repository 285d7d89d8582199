"""daemon.memory.HeapKeeper: the heap kept while the daemon scans, returned once it is idle."""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from daemon import memory
from daemon.memory import (
    DEFAULT_TRIM_THRESHOLD,
    HOLD_MMAP_THRESHOLD,
    HOLD_TRIM_THRESHOLD,
    MMAP_THRESHOLD,
    HeapKeeper,
)
from scanner.client import ScannerClient
from tests.daemon_fakes import FakeDevice

pytestmark = pytest.mark.timeout(120)

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3


class _FakeLibc:
    """Records mallopt / malloc_trim calls instead of changing this process's malloc."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def mallopt(self, param: int, value: int) -> int:
        self.calls.append(("mallopt", param, value))
        return 1

    def malloc_trim(self, pad: int) -> int:
        self.calls.append(("malloc_trim", pad))
        return 1


def test_heap_keeper_does_nothing_unless_tune_malloc_fixed_the_threshold(monkeypatch) -> None:
    monkeypatch.setattr(memory, "_tuned_libc", None)  # an embedding app, or the operator's env
    k = HeapKeeper()
    assert not k.hold() and not k.held
    assert not k.release() and k.releases == 0


def test_tune_malloc_with_the_operators_trim_threshold_leaves_the_heap_alone(monkeypatch) -> None:
    if ctypes.util.find_library("c") is None:
        pytest.skip("no C library found")
    monkeypatch.setattr(memory, "_tuned_libc", None)
    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_", raising=False)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", str(64 << 20))
    memory.tune_malloc()
    assert not HeapKeeper().hold()


def test_hold_and_release_set_and_restore_the_thresholds(monkeypatch) -> None:
    libc = _FakeLibc()
    monkeypatch.setattr(memory, "_tuned_libc", libc)
    k = HeapKeeper()
    assert k.hold() and k.held
    assert not k.hold()  # already held: nothing more
    assert libc.calls == [("mallopt", M_TRIM_THRESHOLD, HOLD_TRIM_THRESHOLD),
                          ("mallopt", M_MMAP_THRESHOLD, HOLD_MMAP_THRESHOLD)]
    libc.calls.clear()
    assert k.release() and not k.held and k.releases == 1
    assert not k.release()
    assert libc.calls == [("mallopt", M_MMAP_THRESHOLD, MMAP_THRESHOLD),
                          ("mallopt", M_TRIM_THRESHOLD, DEFAULT_TRIM_THRESHOLD),
                          ("malloc_trim", 0)]


_HEAP_PROBE = r"""
import json, os, sys
import numpy as np
from daemon import memory

def rss_mb():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6

def touched_then_freed(nbytes):
    a = np.empty(nbytes, np.uint8)
    a.fill(1)
    full = rss_mb()
    del a
    return full, rss_mb()

if "MALLOC_MMAP_THRESHOLD_" not in memory.tune_malloc():
    print(json.dumps({"skip": "mallopt unavailable"}))
    sys.exit(0)
nbytes = int(sys.argv[1])
k = memory.HeapKeeper()
out = {"hold": k.hold()}
out["held_full"], out["held_freed"] = touched_then_freed(nbytes)
out["release"] = k.release()
out["released"] = rss_mb()
out["fixed_full"], out["fixed_freed"] = touched_then_freed(nbytes)
print(json.dumps(out))
"""


def test_a_held_heap_keeps_freed_arrays_and_release_returns_them() -> None:
    """With glibc: while held, a freed 24 MB array stays resident (the next scan's arrays reuse
    its pages instead of faulting new ones in); released, it goes back to the kernel; then, with
    the fixed threshold, every large array goes back as soon as it is freed.  Run in a fresh
    interpreter: the test suite's own process has other threads allocating (its RSS moves under
    the test) and must not keep this test's malloc settings."""
    if ctypes.util.find_library("c") is None or not os.path.exists("/proc/self/statm"):
        pytest.skip("needs glibc on Linux")
    env = {k: v for k, v in os.environ.items()
           if k not in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_ARENA_MAX")}
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH", "")])
    mb = 24
    run = subprocess.run([sys.executable, "-c", _HEAP_PROBE, str(mb << 20)], env=env, capture_output=True,
                         text=True, timeout=60, check=False)
    assert run.returncode == 0, run.stderr
    r = json.loads(run.stdout.strip().splitlines()[-1])
    if "skip" in r:
        pytest.skip(r["skip"])
    assert r["hold"] and r["release"], r
    assert r["held_full"] - r["held_freed"] < 0.25 * mb, r  # kept in the heap
    assert r["held_freed"] - r["released"] > 0.75 * mb, r  # returned by the release
    assert r["fixed_full"] - r["fixed_freed"] > 0.75 * mb, r  # the fixed threshold: back at once


def _wait_for(pred, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_daemon_holds_the_heap_while_scanning_and_releases_it_when_idle(make_daemon, monkeypatch) -> None:
    libc = _FakeLibc()
    monkeypatch.setattr(memory, "_tuned_libc", libc)
    d = make_daemon(FakeDevice(fps=600.0))
    heap = d.runtime.heap
    assert not heap.held
    with ScannerClient(d.control_endpoint, timeout_s=5) as c:
        it = c.subscribe(max_messages=6, timeout_s=10)
        c.start_continuous(rate_hz=0)
        msgs = list(it)
        assert heap.held and heap.releases == 0  # back-to-back scans: never returned between them
        c.stop()
        assert _wait_for(lambda: c.status()["state"] == "idle" and not heap.held)
        assert heap.releases == 1 and ("malloc_trim", 0) in libc.calls
        c.scan(timeout_s=10)  # a single scan holds it for its time, then it goes back
        assert _wait_for(lambda: heap.releases == 2 and not heap.held)
    assert len(msgs) == 6
