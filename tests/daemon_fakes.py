"""Test doubles for the daemon: a fake scanner with fault injection and a synthetic processor.

Used by the daemon's tests and benchmarks where the full decoder or the simulator are not
needed.  :class:`FakeScanner` delivers small captures at a configurable frame rate; each
capture's frames hold one marker value, and :func:`marker_processor` makes a cloud whose
every coordinate encodes that marker, so a consumer can prove a cloud belongs wholly to one
capture (nothing mixed, nothing half-written).
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.calib import StereoCalibration
from scanner.capture import Capture
from scanner.device import DeviceInfo, Scanner
from scanner.errors import DeviceDisconnectedError
from scanner.patterns import Sequence, default_pattern_set
from scanner.pointcloud import PointCloud

__all__ = ["FakeDevice", "FakeScanner", "ipc_config", "marker_processor"]


def _calibration(serial: str) -> StereoCalibration:
    from hil_sim.rig import default_rig

    return default_rig(serial=serial)


@dataclass
class FakeDevice:
    """Shared state of one fake unit (survives reopening): the fault switches live here.

    ``unplugged``: opening and capturing raise DeviceDisconnectedError; ``fail_next``: the
    next N captures raise half way through; ``fps``: frames per second (0 = instant).
    """

    serial: str = "FAKE0001"
    fps: float = 0.0
    size: tuple[int, int] = (16, 12)
    unplugged: bool = False
    fail_next: int = 0
    opens: int = 0
    markers: itertools.count = field(default_factory=lambda: itertools.count(1))
    lock: threading.Lock = field(default_factory=threading.Lock)
    _calib: StereoCalibration | None = None

    @property
    def calibration(self) -> StereoCalibration:
        if self._calib is None:
            self._calib = _calibration(self.serial)
        return self._calib

    def opener(self, url: str) -> FakeScanner:
        with self.lock:
            if self.unplugged:
                raise DeviceDisconnectedError(f"{url}: no device (unplugged)")
            self.opens += 1
        return FakeScanner(url, self)


class FakeScanner(Scanner):
    """A :class:`~scanner.device.Scanner` that captures marker-filled frames at ``device.fps``."""

    backend = "fake"

    def __init__(self, url: str, device: FakeDevice) -> None:
        super().__init__(url)
        self.device = device
        self._seq: Sequence = default_pattern_set().sequence()

    def _info(self) -> DeviceInfo:
        return DeviceInfo(self.url, self.backend, self.device.serial)

    def _calibration(self) -> StereoCalibration:
        return self.device.calibration

    def _sequence(self) -> Sequence:
        return self._seq

    def _capture(self, *, timeout_s: float) -> Capture:
        d = self.device
        n = len(self._seq)
        if d.unplugged:
            raise DeviceDisconnectedError(f"{self.url}: device unplugged")
        duration = n / d.fps if d.fps > 0 else 0.0
        with d.lock:
            fail = d.fail_next > 0
            if fail:
                d.fail_next -= 1
        time.sleep(duration / 2)
        if fail or d.unplugged:
            raise DeviceDisconnectedError(f"{self.url}: device vanished during capture")
        time.sleep(duration / 2)
        marker = next(d.markers)
        w, h = d.size
        frames = np.full((n, h, w), marker % 1024, np.uint16)
        ts0 = time.time_ns() // 1000
        meta = {"marker": marker, "device_serial": d.serial,
                "device_timestamps_us": [ts0 + int(i * 1e6 / d.fps) if d.fps else ts0 for i in range(n)]}
        return Capture(self._seq, frames, frames.copy(), d.calibration, 10, meta)


def marker_processor(points: int = 1000, delay_s: float = 0.0):
    """A processor making ``points`` points whose x, y, z all equal the capture's marker."""

    def process(scanner: Any, capture: Capture) -> tuple[PointCloud, dict[str, Any]]:
        if delay_s:
            time.sleep(delay_s)
        marker = float(capture.metadata["marker"])
        pts = np.full((points, 3), marker, np.float32)
        conf = np.full(points, marker, np.float32)
        pix = np.zeros((points, 2), np.uint16)
        return PointCloud(pts, {"confidence": conf, "pixel": pix}), {"marker": int(marker)}

    return process


def ipc_config(tmp_dir: Any, **overrides: Any) -> Any:
    """A :class:`~daemon.config.DaemonConfig` on ipc endpoints inside ``tmp_dir`` (no ports)."""
    from daemon.config import DaemonConfig

    cfg = DaemonConfig(device="fake://", control=f"ipc://{tmp_dir}/control", stream=f"ipc://{tmp_dir}/stream",
                       backoff_initial_s=0.02, backoff_max_s=0.1)
    cfg.update(overrides)
    return cfg
