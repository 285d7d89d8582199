"""Frames are not retained: replay://?preload=0 holds no decoded frames between scans, and the
daemon lets go of every capture (frames, Reconstruction) once its cloud is published, so memory
does not grow with the number of scans or folders (issue 16, footprint on the board)."""

from __future__ import annotations

import gc
import time
import weakref
from typing import Any

import numpy as np
import pytest

import scanner
from daemon import Daemon
from scanner.capture import Capture
from scanner.client import ScannerClient
from scanner.pointcloud import PointCloud
from tests.daemon_fakes import ipc_config
from tests.test_replay import _folders

pytestmark = pytest.mark.timeout(300)


def test_preload_0_plays_the_same_frames_and_holds_none(tmp_path) -> None:
    a, b = _folders(tmp_path)
    with scanner.open(f"replay://{a},{b}?rate=0") as held, \
            scanner.open(f"replay://{a},{b}?rate=0&preload=0") as lazy:
        assert lazy.status()["preload"] is False
        # between scans the lazy scanner keeps headers only: stride-0 arrays, no frame memory
        assert all(c.left.strides == (0, 0, 0) and c.right.strides == (0, 0, 0) for c in lazy.captures)
        for _ in range(3):
            x, y = held.capture(), lazy.capture()
            assert np.array_equal(x.left, y.left) and np.array_equal(x.right, y.right)
            assert y.left.strides != (0, 0, 0) and x.metadata["note"] == y.metadata["note"]
            assert y.calibration.calibration_id == x.calibration.calibration_id


class _Rec:
    """Stands for a Reconstruction (the processor's ``info["reconstruction"]``)."""


def test_daemon_keeps_no_capture_after_its_cloud(tmp_path) -> None:
    a, b = _folders(tmp_path)
    refs: list[weakref.ref[Any]] = []

    def processor(scanner_: Any, capture: Capture) -> tuple[PointCloud, dict[str, Any]]:
        rec = _Rec()
        refs.extend([weakref.ref(capture), weakref.ref(capture.left), weakref.ref(capture.right),
                     weakref.ref(rec)])
        return PointCloud(np.full((10, 3), float(capture.left.mean()), np.float32)), {"reconstruction": rec}

    n = 6
    cfg = ipc_config(tmp_path, device=f"replay://{a},{b}?rate=0&preload=0")
    with Daemon(cfg, processor=processor) as d, ScannerClient(d.control_endpoint, d.stream_endpoint) as c:
        for _ in range(n):
            assert len(c.scan(timeout_s=180)) == 10  # generous: it once took > 60 s at load 17
        end = time.monotonic() + 10
        while c.status()["state"] != "idle" and time.monotonic() < end:
            time.sleep(0.02)
        gc.collect()
        alive = [r() for r in refs if r() is not None]
        assert len(refs) == 4 * n
        # every scan's capture, its frames and its reconstruction are gone, the last one's too
        assert alive == [], f"{len(alive)} of {len(refs)} objects still referenced: " \
                            f"{sorted({type(o).__name__ for o in alive})}"


def test_tune_malloc_leaves_what_the_environment_chose(monkeypatch) -> None:
    import ctypes.util

    from daemon import memory
    from daemon.memory import ARENA_MAX, MMAP_THRESHOLD, tune_malloc

    if ctypes.util.find_library("c") is None:
        pytest.skip("no C library found")
    monkeypatch.setattr(memory, "_tuned_libc", memory._tuned_libc)  # restored afterwards
    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")
    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_", raising=False)
    assert tune_malloc() == {"MALLOC_MMAP_THRESHOLD_": MMAP_THRESHOLD}
    monkeypatch.delenv("MALLOC_ARENA_MAX")
    assert tune_malloc() == {"MALLOC_ARENA_MAX": ARENA_MAX, "MALLOC_MMAP_THRESHOLD_": MMAP_THRESHOLD}
