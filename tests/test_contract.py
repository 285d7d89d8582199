"""One contract suite, parametrized over every backend this machine can run: the simulator
(through pyserial + pyusb), the real ``usb://`` opener (device found by serial number on a
pyusb backend) driving a simulated unit, and the OAK backend's host side fed by a fake module.  Each must show
the same behaviour, timeouts and error types."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hil_sim.stripes import open_test_sim
from scanner.calib import StereoCalibration
from scanner.errors import DeviceDisconnectedError, DeviceTimeoutError, SafetyError
from tests.sim_sources import open_fake_oak, open_usb_on_sim

pytestmark = pytest.mark.timeout(120)


class Backend:
    def __init__(self, name: str) -> None:
        self.name = name
        self._pty = None
        self._sink = None
        self._unit = None

    def open(self, query: str = ""):
        if self.name == "sim":
            return open_test_sim(query)
        if self.name == "usb":
            s, self._unit = open_usb_on_sim(query)
            return s
        s, self._sink, self._pty = open_fake_oak(query)
        return s

    def make_blind(self, s) -> None:
        """Cameras stop delivering frames."""
        if self.name == "sim":
            s.sim.faults.set("usb_drop", 1.0)
        elif self.name == "usb":
            self._unit.faults.set("usb_drop", 1.0)
        else:
            self._sink.blind = True

    def firmware(self, s):
        if self.name == "sim":
            return s.sim.firmware
        return self._unit.firmware if self.name == "usb" else self._pty.firmware

    def cleanup(self) -> None:
        if self._pty is not None:
            self._pty.close()
        if self._unit is not None:
            self._unit.close()


@pytest.fixture(params=["sim", "usb", "oak"])
def backend(request):
    b = Backend(request.param)
    yield b
    b.cleanup()


def test_identity_and_calibration(backend) -> None:
    with backend.open() as s:
        info = s.info
        assert info.backend == backend.name and info.serial
        assert isinstance(s.calibration, StereoCalibration)
        assert "projector" in s.status()


def test_scan_contract(backend) -> None:
    with backend.open() as s:
        r = s.scan(reconstruct=False)
        cap = r.capture
        n = len(cap.sequence)
        assert cap.left.shape[0] == cap.right.shape[0] == n
        assert cap.left.dtype == np.uint16 and int(cap.left.max()) < (1 << cap.bit_depth)
        assert (cap.calibration.image_height, cap.calibration.image_width) == cap.left.shape[1:]
        ts = r.device_timestamps_us
        assert len(ts) == n and all(b > a for a, b in itertools.pairwise(ts))
        assert r.timings_ms["device_sequence"] <= 200.0  # 120 fps, device clock
        white, black = cap.sequence.indices("white")[0], cap.sequence.indices("black")[0]
        assert cap.left[white].mean() > cap.left[black].mean() + 10
        r2 = s.scan(reconstruct=False)
        assert r2.scan_id == r.scan_id + 1


def test_flood_capture(backend) -> None:
    with backend.open() as s:
        left, right = s.capture_flood()
        assert left.ndim == 2 and left.shape == right.shape
        assert left.mean() > 100 / (4 if backend.name == "oak" else 1)


def test_lifecycle(backend) -> None:
    s = backend.open()
    s.close()
    s.close()
    assert s.closed
    with pytest.raises(DeviceDisconnectedError, match="closed"):
        s.scan(reconstruct=False)
    with pytest.raises(DeviceDisconnectedError):
        _ = s.info


def test_unsafe_current_refused(backend) -> None:
    with backend.open() as s:
        s.settings.current_ma = 4000
        with pytest.raises(SafetyError, match="4000 mA"):
            s.scan(reconstruct=False)
        assert backend.firmware(s).current_ma <= 1000


def test_blind_cameras_time_out(backend) -> None:
    with backend.open("attempts=1&timeout=0.5") as s:
        backend.make_blind(s)
        with pytest.raises(DeviceTimeoutError):
            s.scan(reconstruct=False)


def test_close_joins_every_thread(backend) -> None:
    import threading

    before = {t.ident for t in threading.enumerate()}
    s = backend.open()
    s.scan(reconstruct=False)
    started = [t for t in threading.enumerate() if t.ident not in before]
    assert started and all(t.daemon for t in started)
    s.close()
    backend.cleanup()
    for t in started:
        t.join(timeout=2)
    assert not [t.name for t in started if t.is_alive()]
