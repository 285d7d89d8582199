"""One contract suite over every backend this machine can run: the simulator (through pyserial +
pyusb), the real ``usb://`` opener (device found by serial number on a pyusb backend) driving a
simulated unit, the OAK backend's host side fed by a fake module, and ``replay://`` of a recorded
capture.  Each must show the same behaviour, timeouts and error types.

:class:`BackendContract` holds the tests; each backend is one subclass that says how to open a
unit, how to make its cameras blind and where its projector firmware is (python-can's style: no
``if name ==`` branches).  A backend without a projector (replay) overrides the laser tests with
what it does instead."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hil_sim.stripes import open_test_sim
from scanner.calib import StereoCalibration
from scanner.capabilities import LaserControl
from scanner.capture import write_capture
from scanner.errors import DeviceDisconnectedError, DeviceTimeoutError, SafetyError, ScannerError
from tests.sim_sources import open_fake_oak, open_usb_on_sim

pytestmark = pytest.mark.timeout(120)


class BackendContract:
    """The contract; subclasses fill in ``open``, ``open_blind`` and ``firmware``."""

    name = "abstract"
    #: the flood image's mean must exceed this (DN; the OAK fake scales 10-bit values down)
    flood_min_mean = 100.0
    #: whether a scan runs background threads (which close() must join)
    starts_threads = True

    @pytest.fixture(autouse=True)
    def _backend(self, tmp_path):
        self.tmp_path = tmp_path
        self._cleanups: list = []
        yield
        self.cleanup()

    def open(self, query: str = ""):
        raise NotImplementedError

    def open_blind(self):
        """A unit (1 attempt, 0.5 s timeout) whose cameras deliver nothing in time."""
        raise NotImplementedError

    def firmware(self, s):
        raise NotImplementedError

    def cleanup(self) -> None:
        while self._cleanups:
            self._cleanups.pop().close()

    def test_identity_and_calibration(self) -> None:
        with self.open() as s:
            info = s.info
            assert info.backend == self.name and info.serial
            assert isinstance(s.calibration, StereoCalibration)
            assert "projector" in s.status()


    def test_scan_contract(self) -> None:
        with self.open() as s:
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


    def test_flood_capture(self) -> None:
        with self.open() as s:
            left, right = s.capture_flood()
            assert left.ndim == 2 and left.shape == right.shape
            assert left.mean() > self.flood_min_mean


    def test_lifecycle(self) -> None:
        s = self.open()
        s.close()
        s.close()
        assert s.closed
        with pytest.raises(DeviceDisconnectedError, match="closed"):
            s.scan(reconstruct=False)
        with pytest.raises(DeviceDisconnectedError):
            _ = s.info


    def test_unsafe_current_refused(self) -> None:
        with self.open() as s:
            s.settings.current_ma = 4000
            with pytest.raises(SafetyError, match="4000 mA"):
                s.scan(reconstruct=False)
            assert self.firmware(s).current_ma <= 1000


    def test_blind_cameras_time_out(self) -> None:
        with self.open_blind() as s, pytest.raises(DeviceTimeoutError):
            s.scan(reconstruct=False)


    def test_close_joins_every_thread(self) -> None:
        import threading

        before = {t.ident for t in threading.enumerate()}
        s = self.open()
        s.scan(reconstruct=False)
        started = [t for t in threading.enumerate() if t.ident not in before]
        assert bool(started) == self.starts_threads and all(t.daemon for t in started)
        s.close()
        self.cleanup()
        for t in started:
            t.join(timeout=2)
        assert not [t.name for t in started if t.is_alive()]


class TestSim(BackendContract):
    name = "sim"

    def open(self, query: str = ""):
        return open_test_sim(query)

    def open_blind(self):
        s = self.open("attempts=1&timeout=0.5")
        s.sim.faults.set("usb_drop", 1.0)
        return s

    def firmware(self, s):
        return s.sim.firmware


class TestUsb(BackendContract):
    name = "usb"

    def open(self, query: str = ""):
        s, unit = open_usb_on_sim(query)
        self._cleanups.append(unit)
        self._unit = unit
        return s

    def open_blind(self):
        s = self.open("attempts=1&timeout=0.5")
        self._unit.faults.set("usb_drop", 1.0)
        return s

    def firmware(self, s):
        return self._unit.firmware


class TestUsbHardwareLink(TestUsb):
    """usb:// over the packetizing fake as a USB 2 port shows it: 512-byte packets, firmware
    without ZLPs, whole-packet transfers, reads that time out mid-transfer, ~40 MB/s."""

    def open(self, query: str = ""):
        from hil_sim.usblink import usb2_link

        link = usb2_link(zlp=False, timeout_split=0.3, seed=1)
        s, unit = open_usb_on_sim(query, link=link, chunk_size=8192 - 48)
        self._cleanups.append(unit)
        self._unit = unit
        return s


class TestOak(BackendContract):
    name = "oak"
    flood_min_mean = 25.0

    def open(self, query: str = ""):
        s, self._sink, pty = open_fake_oak(query)
        self._cleanups.append(pty)
        self._pty = pty
        return s

    def open_blind(self):
        s = self.open("attempts=1&timeout=0.5")
        self._sink.blind = True
        return s

    def firmware(self, s):
        return self._pty.firmware


class TestOakMisbehaving(TestOak):
    """oak:// on a fake module that emits a stray frame and drops a pulse in the first run."""

    def open(self, query: str = ""):
        s = super().open(query)
        self._sink.stray_after = {4}
        self._sink.drop_pulses = {9}
        return s


class TestReplay(BackendContract):
    """replay:// of a capture recorded from the simulator (no projector: laser tests differ)."""

    name = "replay"
    starts_threads = False

    def _recording(self):
        folder = self.tmp_path / "rec"
        if not folder.exists():
            with open_test_sim() as s:
                write_capture(folder, s.capture())
        return folder

    def open(self, query: str = ""):
        import scanner

        return scanner.open(f"replay://{self._recording()}{'?' + query if query else ''}")

    def open_blind(self):
        return self.open("rate=1&timeout=0.5")  # the recorded sequence takes longer than the timeout

    def firmware(self, s):
        raise AssertionError("replay:// has no projector")

    def test_identity_and_calibration(self) -> None:
        with self.open() as s:
            assert s.info.backend == "replay" and s.info.serial
            assert isinstance(s.calibration, StereoCalibration)
            assert s.status()["captures"] == 1

    def test_flood_capture(self) -> None:
        with self.open() as s, pytest.raises(ScannerError) as ei:
            s.capture_flood()
        assert ei.value.code == "unsupported"

    def test_unsafe_current_refused(self) -> None:
        with self.open() as s:
            assert not isinstance(s, LaserControl)  # nothing to drive: no laser setting offered
