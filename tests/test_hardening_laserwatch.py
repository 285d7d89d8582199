"""Issue 15 soak support: the simulator observes the laser in every unplugged span (hil_sim.laserwatch)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hil_sim.laserwatch import LaserWatch
from hil_sim.stripes import open_test_sim
from scanner.errors import DeviceDisconnectedError

pytestmark = pytest.mark.timeout(120)


class _Sink:
    def __init__(self) -> None:
        self.n = 0

    def trigger(self, *a) -> None:
        self.n += 1

    def sequence_end(self, t_us) -> None:
        pass


def test_light_inside_a_span_is_counted_and_logged(tmp_path) -> None:
    log = tmp_path / "laser.jsonl"
    sink = _Sink()
    w = LaserWatch(sink, serial="S1", log_path=log)
    lit, dark = np.ones(8, np.uint8), np.zeros(8, np.uint8)
    w.trigger(1, lit, 5000, 500, 0, 3)
    w.cut(None)
    w.trigger(2, dark, 5000, 500, 0, 3)  # a dark pattern: no light
    w.trigger(3, lit, 5000, 0, 0, 3)  # 0 mA: no light
    w.trigger(4, lit, 4000, 500, 0, 3)  # light while unplugged: must show
    w.restore("replug")
    w.close()
    assert sink.n == 4  # everything forwarded to the board
    span, unit = (json.loads(x) for x in log.read_text().splitlines())
    assert span["kind"] == "span" and span["end"] == "replug" and span["t_end"] >= span["t_cut"]
    assert span["laser_on_us"] == 4000 and span["pulses"] == 1
    assert unit["kind"] == "unit" and unit["laser_on_us"] == 9000 and unit["pulses"] == 2


def test_sim_unplug_span_has_the_laser_off(tmp_path) -> None:
    log = tmp_path / "laser.jsonl"
    with open_test_sim(f"faults=unplug:10&laser_log={log}") as s:
        with pytest.raises(DeviceDisconnectedError):
            s.scan(reconstruct=False)  # the unit vanishes mid-sequence, laser running
        s.sim.plug()
        s.scan(reconstruct=False)
    recs = [json.loads(x) for x in log.read_text().splitlines()]
    spans = [r for r in recs if r["kind"] == "span"]
    units = [r for r in recs if r["kind"] == "unit"]
    assert len(spans) == 1 and spans[0]["end"] == "replug"
    # cut while the laser was enabled (the frames arrive after the sequence's triggers)
    assert spans[0]["state_at_cut"] in ("ARMED", "RUNNING") and spans[0]["laser_enabled_at_cut"]
    assert spans[0]["laser_on_us"] == 0 and spans[0]["pulses"] == 0
    assert len(units) == 1 and units[0]["pulses"] >= 10  # the laser did fire while plugged in


def test_unit_closed_while_unplugged_stays_away_until_replug(tmp_path) -> None:
    """A daemon closes the unit on the fault and reopens its URL: it must find no unit until
    the replug time, so the unplugged span (laser off) is as long as the fault says."""
    import time

    from scanner.errors import DeviceNotFoundError

    q = "faults=unplug:10,replug:1.5&serial=AWAY1"
    s = open_test_sim(q)
    try:
        with pytest.raises(DeviceDisconnectedError):
            s.scan(reconstruct=False)
    finally:
        s.close()
    with pytest.raises(DeviceNotFoundError, match="unplugged"):
        open_test_sim(q)
    time.sleep(1.6)
    with open_test_sim(q) as s2:
        assert s2.sim.plugged


def test_the_span_opens_once_the_projector_is_stopped(tmp_path) -> None:
    """The unplug's own order: the board's frame count pulls the plug while the projector still
    has triggers of the running sequence to fire, and the firmware thread is slow to stop (a
    loaded host).  The unit's power is gone only once that thread has stopped, so the unplugged
    span opens after it and holds no light; CI once saw a 4000 us pulse in the span when the
    span opened before the firmware was stopped."""
    import time

    log = tmp_path / "laser.jsonl"
    # 10 fps: the sequence's next trigger is 100 ms after the frame that pulls the plug
    with open_test_sim(f"fps=10&faults=unplug:2&laser_log={log}") as s:
        pty = s.sim.pty
        stop = pty.unplug

        def slow_stop() -> None:
            time.sleep(0.25)  # the firmware thread keeps ticking: two or three more triggers
            stop()

        pty.unplug = slow_stop
        with pytest.raises(DeviceDisconnectedError):
            s.scan(reconstruct=False)
        pty.unplug = stop
        s.sim.plug()
    recs = [json.loads(x) for x in log.read_text().splitlines()]
    spans = [r for r in recs if r["kind"] == "span"]
    assert len(spans) == 1 and spans[0]["end"] == "replug"
    assert spans[0]["laser_on_us"] == 0 and spans[0]["pulses"] == 0, spans[0]
