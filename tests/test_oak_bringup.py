"""Day-one hardware behaviour of the OAK path, on a fake module that misbehaves like hardware.

Findings of issue 17: the trigger mode (snapshot, one frame per pulse) with the pattern index
checked (a stray frame or a dropped pulse shifts the sequence: detected, rescanned, never
reconstructed), DISARM after every run (also when it fails), depthai errors in the tree, the
distortion model and the USB link speed."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hil_sim.rig import default_rig
from scanner.backends.oak import (
    build_pipeline,
    calibration_from_handler,
    handler_from_calibration,
)
from scanner.errors import CalibrationError, DeviceDisconnectedError, ScannerError
from scanner.projector import protocol as P  # noqa: N812
from scanner.roles import translate_error
from tests.sim_sources import open_fake_oak

dai = pytest.importorskip("depthai")
pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def oak():
    made = []

    def make(query: str = ""):
        s, sink, pty = open_fake_oak(query)
        made.append((s, pty))
        return s, sink, pty

    yield make
    for s, pty in made:
        s.close()
        pty.close()


def _frame_means(cap) -> np.ndarray:
    return np.array([[cap.left[i].mean(), cap.right[i].mean()] for i in range(cap.left.shape[0])])


@pytest.mark.parametrize(
    ("stray", "drop"),
    [({3}, set()), ({3}, {10}), (set(), {0}), ({0}, set())],
    ids=["stray", "stray+dropped", "dropped-first", "stray-first"],
)
def test_shifted_sequence_is_detected_and_rescanned(oak, stray, drop) -> None:
    s, sink, pty = oak()
    ref = _frame_means(s.scan(reconstruct=False).capture)
    base = sink.pulses
    sink.stray_after = {base + k for k in stray}
    sink.drop_pulses = {base + k for k in drop}
    r = s.scan(reconstruct=False)
    got = _frame_means(r.capture)
    np.testing.assert_allclose(got, ref, atol=2.0)  # every frame is its own pattern
    assert r.counters["rescans"] == 1 and r.counters["attempts"] == 2
    assert r.counters.get("oak_shifted_sequences", 0) + r.counters.get("oak_short_sequences", 0) == 1
    assert pty.firmware.state == P.State.IDLE


def test_a_sequence_that_never_matches_is_refused(oak) -> None:
    s, sink, _pty = oak("attempts=2")
    sink.stray_after = set(range(0, 10_000, 4))
    with pytest.raises(ScannerError) as ei:
        s.scan(reconstruct=False)
    assert ei.value.code == "trigger_sync" and "snapshot" in ei.value.message


def test_disarm_after_every_run(oak) -> None:
    s, _sink, pty = oak()
    s.scan(reconstruct=False)
    assert pty.firmware.state == P.State.IDLE  # a finished run leaves the firmware ARMED
    s.capture_flood()
    assert pty.firmware.state == P.State.IDLE


def test_disarm_when_the_run_fails_and_the_error_is_translated(oak) -> None:
    s, sink, pty = oak()
    q = sink.queues[0]
    calls = {"n": 0}
    real = q.tryGet

    def failing():
        calls["n"] += 1
        if calls["n"] > 5:
            raise RuntimeError("Communication exception - possible device error/misconfiguration. "
                               "Original message 'Couldn't read data from stream: X_LINK_ERROR'")
        return real()

    q.tryGet = failing
    with pytest.raises(DeviceDisconnectedError, match="X_LINK_ERROR"):
        s.scan(reconstruct=False)
    assert pty.firmware.state == P.State.IDLE


def test_depthai_errors_join_the_tree() -> None:
    msg = "Failed to find device after booting, error message: X_LINK_DEVICE_NOT_FOUND"
    e = translate_error(RuntimeError(msg), "oak")
    assert isinstance(e, DeviceDisconnectedError) and "cable" in e.message
    e = translate_error(RuntimeError("pipeline node build failed"), "oak")
    assert type(e) is ScannerError and e.code == "oak"
    qexc = dai.MessageQueue.QueueException("queue closed")
    assert isinstance(translate_error(qexc, "oak"), DeviceDisconnectedError)


class _Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def __getattr__(self, name):
        def rec(*a, **kw):
            self.calls.append((name, *a))
            return self

        return rec


class _FakeCam:
    def __init__(self) -> None:
        self.initialControl = _Recorder()

    def build(self, socket):
        return self

    def requestOutput(self, size, typ, fps):
        return _Recorder()


class _FakePipeline:
    def __init__(self) -> None:
        self.cams: list[_FakeCam] = []

    def create(self, node):
        self.cams.append(_FakeCam())
        return self.cams[-1]


def test_pipeline_uses_snapshot_trigger() -> None:
    p = _FakePipeline()
    build_pipeline(p, fps=120, exposure_us=3000)
    assert len(p.cams) == 2
    for cam in p.cams:
        names = [c[0] for c in cam.initialControl.calls]
        assert ("setExternalTrigger", 1, 0) in cam.initialControl.calls
        assert "setFrameSyncMode" not in names


class _FisheyeHandler:
    def __init__(self, real) -> None:
        self.real = real

    def __getattr__(self, name):
        return getattr(self.real, name)

    def getDistortionModel(self, socket):
        m = dai.CameraModel
        return m.Fisheye if socket == dai.CameraBoardSocket.CAM_C else m.Perspective


def test_fisheye_calibration_is_refused() -> None:
    h = handler_from_calibration(default_rig())
    calibration_from_handler(h)  # perspective: fine
    with pytest.raises(CalibrationError, match="Fisheye"):
        calibration_from_handler(_FisheyeHandler(h))


def test_oak_usb2_link_is_refused_at_full_rate() -> None:
    from scanner.backends.oak import check_oak_usb_speed

    check_oak_usb_speed("SUPER", 120)
    with pytest.raises(ScannerError) as ei:
        check_oak_usb_speed("HIGH", 120)
    assert ei.value.code == "link_speed" and "USB 3 port" in ei.value.message and "fps=19" in ei.value.message


def test_a_module_slow_to_start_gets_the_whole_timeout(oak) -> None:
    """The first pulse reaches the sensors 0.8 s late (past the sequence's end plus the 0.3 s
    straggler grace, inside the timeout): the run waits for its frames, no rescan."""
    s, sink, _pty = oak()
    ref = _frame_means(s.scan(reconstruct=False).capture)
    trigger = sink.trigger
    delayed = []

    def late_first(*a):
        if not delayed:
            delayed.append(a)
            time.sleep(0.8)
        trigger(*a)

    sink.trigger = late_first
    r = s.scan(reconstruct=False)
    assert delayed and r.counters["attempts"] == 1
    np.testing.assert_allclose(_frame_means(r.capture), ref, atol=2.0)
