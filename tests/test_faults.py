"""Fault injection on the simulated unit: what the driver recovers from, and how it fails.

Uses the cheap placeholder frame source with noise=0, so a capture taken through faults can be
compared bit for bit with a clean one (the real renderer is exercised in test_contract/bench).
"""

from __future__ import annotations

import gc
import itertools
import time

import numpy as np
import pytest

from hil_sim.faults import FaultConfig
from hil_sim.firmware import ProjectorFirmware, PtyFirmware
from hil_sim.stripes import open_test_sim
from scanner.errors import (
    CalibrationError,
    DeviceDisconnectedError,
    ParameterError,
    SafetyError,
    ScannerError,
)
from scanner.projector import SeqFrame, SerialProjector
from scanner.projector import protocol as P  # noqa: N812

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def clean_capture():
    with open_test_sim() as s:
        r = s.scan(reconstruct=False)
    return r


def test_clean_scan_is_complete_and_fast_in_device_time(clean_capture) -> None:
    r = clean_capture
    assert r.capture.left.shape[0] == len(r.capture.sequence) == 18
    assert r.counters.get("rescans", 0) == 0
    ts = r.device_timestamps_us
    assert all(b > a for a, b in itertools.pairwise(ts))
    # 120 fps: 18 frames in <= 200 ms of *device* time (device timestamps, not wall clock)
    assert r.timings_ms["device_sequence"] <= 200.0
    assert np.allclose(np.diff(ts), 1e6 / 120, atol=1.0)


def test_lossy_links_recover_with_identical_frames(clean_capture) -> None:
    with open_test_sim("faults=serial_corrupt:0.01,usb_drop:0.05&seed=3") as s:
        r = s.scan(reconstruct=False)
        inj = dict(s.sim.injector.injected)
    assert inj.get("serial_corrupt", 0) > 0 and inj.get("usb_drop", 0) > 0
    assert np.array_equal(r.capture.left, clean_capture.capture.left)
    assert np.array_equal(r.capture.right, clean_capture.capture.right)
    c = r.counters
    assert c["serial_retries"] > 0 and c["rescans"] >= 1 and c["frames_recaptured"] >= 1
    assert c["usb_frames_lost"] >= 1
    assert r.capture.metadata["recovered"]["rescans"] == c["rescans"]


@pytest.mark.parametrize(
    "faults,counter",
    [
        ("usb_crc:0.1", "usb_crc_errors"),
        ("usb_dup:0.2", "usb_duplicates"),
        ("usb_stall:0.02", "usb_stalls"),
        ("usb_chunk_drop:0.05", "usb_frames_lost"),
        ("serial_drop:0.003", "serial_retries"),
    ],
)
def test_each_link_fault_is_recovered_and_counted(clean_capture, faults: str, counter: str) -> None:
    with open_test_sim(f"faults={faults}&seed=5") as s:
        r = s.scan(reconstruct=False)
    assert np.array_equal(r.capture.left, clean_capture.capture.left)
    assert r.counters.get(counter, 0) > 0, r.counters


def test_slow_transfers_still_complete(clean_capture) -> None:
    with open_test_sim("faults=usb_slow:2") as s:
        r = s.scan(reconstruct=False)
    assert np.array_equal(r.capture.right, clean_capture.capture.right)


def test_unplug_mid_scan_then_replug_same_scanner(tmp_path) -> None:
    with open_test_sim("faults=unplug:10") as s:
        t0 = time.monotonic()
        with pytest.raises(DeviceDisconnectedError, match=r"no capture was saved.*call scan\(\) again") as ei:
            s.scan(reconstruct=False)
        s.sim.unplug_to_error_s = time.monotonic() - t0
        assert "disconnected" in str(ei.value)
        assert not s.connected
        # still unplugged: a clear message on how to recover
        with pytest.raises(DeviceDisconnectedError, match=r"still disconnected.*scanner\.open"):
            s.scan(reconstruct=False)
        s.sim.plug()
        r = s.scan(reconstruct=False)
        assert r.capture.left.shape[0] == 18 and s.sim.unplugs == 1


def test_unplug_with_automatic_replug() -> None:
    with open_test_sim("faults=unplug:5,replug:0.2") as s:
        with pytest.raises(DeviceDisconnectedError):
            s.scan(reconstruct=False)
        deadline = time.monotonic() + 5
        while not s.sim.plugged and time.monotonic() < deadline:
            time.sleep(0.05)
        assert s.scan(reconstruct=False).capture.left.shape[0] == 18


def test_scan_command_saves_nothing_on_unplug(tmp_path, capsys) -> None:
    from scanner.commands import scan as scan_cmd

    out = tmp_path / "cap"
    with open_test_sim("faults=unplug:8") as s, pytest.raises(DeviceDisconnectedError):
        scan_cmd.scan_to_folder(s, out, reconstruct=False)
    assert not out.exists() and not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "fault,match", [("overtemp:1", "over_temperature"), ("interlock_open:1", "interlock")]
)
def test_safety_faults_keep_the_laser_off(fault: str, match: str) -> None:
    with open_test_sim() as s:
        s.sim.faults.set(*fault.split(":"))
        time.sleep(0.15)
        with pytest.raises(SafetyError, match=match):
            s.scan(reconstruct=False)
        fw = s.sim.firmware
        assert not fw.laser_enabled and fw.fault_flags
        assert s.status()["projector"]["faults"]
        # cause removed + faults cleared -> scanning works again
        s.sim.faults.set(fault.split(":")[0], 0)
        fw.temperature_c = 30.0
        assert s.scan(reconstruct=False).capture.left.shape[0] == 18


def test_fault_during_sequence_cuts_laser_and_reports_event() -> None:
    with open_test_sim() as s:
        proj = s.projector
        s.scan(reconstruct=False)
        events = []
        proj.on_event = events.append
        proj.arm()
        s.sim.faults.set("interlock_open", 1)
        deadline = time.monotonic() + 2
        while not events and time.monotonic() < deadline:
            time.sleep(0.01)
        assert events and events[0].kind == "fault" and "interlock_open" in events[0].fields["names"]
        assert not s.sim.firmware.laser_enabled


def test_late_trigger_is_detected() -> None:
    with (
        open_test_sim("faults=late_trigger:right&attempts=2") as s,
        pytest.raises(ScannerError, match="right camera's trigger is late by 1 frame") as ei,
    ):
        s.scan(reconstruct=False)
    assert ei.value.code == "trigger_sync"


def test_corrupt_eeprom_refused_unless_file_given(tmp_path) -> None:
    from scanner.calib import save_calibration

    with open_test_sim("faults=eeprom_corrupt:1") as s:
        with pytest.raises(CalibrationError, match="refuse"):
            s.scan(reconstruct=False)
        rig = s.sim.rig
    f = save_calibration(rig, tmp_path / "c.yaml")
    with open_test_sim(f"faults=eeprom_corrupt:1&calibration={f}") as s:
        assert s.scan(reconstruct=False).capture.calibration.calibration_id == rig.calibration_id


def test_write_and_read_back_device_calibration() -> None:
    from dataclasses import replace

    with open_test_sim() as s:
        c = s.read_calibration()
        c2 = replace(c, T=c.T * 1.001)
        s.write_calibration(c2)
        assert s.read_calibration().calibration_id == c2.calibration_id
        assert s.calibration.calibration_id == c2.calibration_id


# -- eye safety -------------------------------------------------------------------------------
@pytest.fixture()
def pty_firmware():
    fw = ProjectorFirmware(serial="SAFE1")
    pf = PtyFirmware(fw)
    yield fw, pf
    pf.close()


def _upload_white(proj: SerialProjector) -> None:
    proj.upload_profile(0, np.full(proj.identity.width, 255, np.uint8))


def test_driver_refuses_unsafe_settings_before_sending(pty_firmware) -> None:
    fw, pf = pty_firmware
    with SerialProjector(pf.path) as proj:
        _upload_white(proj)
        n = fw.stats["requests"]
        with pytest.raises(SafetyError, match="exceeds the eye-safety limit"):
            proj.set_laser_current(proj.limits.max_current_ma + 1)
        with pytest.raises(SafetyError, match="off"):
            proj.configure_sequence(10_000, [SeqFrame(0, 8000, 0)])
        with pytest.raises(SafetyError, match="on-time"):
            proj.configure_sequence(10_000, [SeqFrame(0, 4000, i) for i in range(40)])
        assert fw.stats["requests"] - n <= 1  # at most a heartbeat went out, no unsafe request
        assert not fw.safety_refusals
        # the same requests sent raw: the firmware refuses them
        with pytest.raises(SafetyError, match="projector refused SET_LASER_CURRENT"):
            proj.request(P.Cmd.SET_LASER_CURRENT, P.U16.pack(3000))
        with pytest.raises(SafetyError, match="projector refused CONFIGURE_SEQUENCE"):
            proj.request(P.Cmd.CONFIGURE_SEQUENCE, P.pack_sequence(10_000, [SeqFrame(0, 8000, 0)]))
        assert len(fw.safety_refusals) == 2 and fw.current_ma <= fw.limits.max_current_ma


def test_lost_heartbeat_turns_laser_off_within_watchdog(pty_firmware) -> None:
    fw, pf = pty_firmware
    proj = SerialProjector(pf.path, watchdog_ms=300, heartbeat_s=0.03)
    _upload_white(proj)
    proj.configure_sequence(10_000, [SeqFrame(0, 4000, 0)])
    proj.arm()
    time.sleep(0.8)  # heartbeats keep it armed well past the watchdog period
    assert fw.laser_enabled and not fw.watchdog_trips
    proj.stop_heartbeat()
    deadline = time.monotonic() + 3
    while fw.laser_enabled and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not fw.laser_enabled and fw.fault_flags & P.Fault.WATCHDOG
    trip = fw.watchdog_trips[0]
    # cut at the first firmware tick after the watchdog period (device clock; the sim's tick is
    # host-scheduled, so its worst observed gap bounds the lateness)
    assert trip["watchdog_us"] <= trip["latency_us"] <= trip["watchdog_us"] + fw.max_tick_gap_us
    assert "watchdog" in proj.status().to_dict()["faults"]
    proj.close()


def test_heartbeat_stops_when_owner_is_collected(pty_firmware) -> None:
    fw, pf = pty_firmware
    proj = SerialProjector(pf.path, watchdog_ms=200, heartbeat_s=0.05)
    _upload_white(proj)
    proj.configure_sequence(10_000, [SeqFrame(0, 4000, 0)])
    proj.arm()
    thread = proj._hb_thread
    del proj  # the host program drops its projector without closing it
    gc.collect()
    thread.join(timeout=2)
    assert not thread.is_alive()
    deadline = time.monotonic() + 3
    while fw.laser_enabled and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not fw.laser_enabled


def test_url_parameters_are_validated() -> None:
    import scanner

    for bad in (
        "sim://?distance=5",
        "sim://?fps=0",
        "sim://?faults=usb_drop:2",
        "sim://?faults=nosuch:1",
        "sim://?bogus=1",
        "sim://?seed=x",
        "sim://?retry=sometimes",
        "sim://?current=-1",
        "sim://?scene=../etc",
    ):
        with pytest.raises(ParameterError):
            scanner.open(bad)
    assert FaultConfig.parse("usb_drop:0.5,late_trigger:right").active() == {
        "usb_drop": 0.5,
        "late_trigger": 1,
    }


def test_current_above_limit_from_url_is_a_safety_error() -> None:
    with open_test_sim("current=1500") as s:
        with pytest.raises(SafetyError, match="1500 mA"):
            s.scan(reconstruct=False)
        assert s.sim.firmware.current_ma <= 1000


def test_stuck_interlock_and_current_error_are_visible_in_status() -> None:
    with open_test_sim("faults=interlock_stuck:1,current_error:20") as s:
        s.sim.faults.set("interlock_open", 1)  # the cover opens, but the switch is stuck closed
        time.sleep(0.05)
        st = s.status()["projector"]
        assert st["interlock_closed"] and not st["faults"]
        s.projector.set_laser_current(500)
        assert s.status()["projector"]["laser_current_ma"] == 600


def test_a_board_slow_to_start_gets_the_whole_timeout(clean_capture) -> None:
    """The first trigger reaches the sensor board 0.8 s late (a loaded host, a projector
    firmware thread that was not scheduled): far past the sequence's end plus the 0.3 s
    straggler grace, well inside the 5 s timeout - the scan waits for its frames instead of
    failing with "no frame within 5 s"."""
    with open_test_sim() as s:
        board = s.sim.board
        trigger = board.trigger
        delayed = []

        def late_first(*a, **kw):
            if not delayed:
                delayed.append(a)
                time.sleep(0.8)
            return trigger(*a, **kw)

        board.trigger = late_first
        r = s.scan(reconstruct=False)
    assert delayed and np.array_equal(r.capture.left, clean_capture.capture.left)
