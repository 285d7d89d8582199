"""A live subject on the simulated unit: ``sim://?...&motion=...&blink=...`` renders each frame at
its own instant (hil_sim.live), through the real driver; the daemon's still scan of a head turn."""

from __future__ import annotations

import numpy as np
import pytest

import scanner
from daemon import Daemon
from hil_sim.live import LiveFrameSource
from hil_sim.rig import default_rig, scaled_rig
from scanner.client import ScannerClient
from scanner.errors import ParameterError
from tests.daemon_fakes import ipc_config

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def small_rig():
    return scaled_rig(default_rig(), 0.5)


@pytest.mark.parametrize("query, msg", [
    ("scene=head&motion=wobble:1", "'wobble' is unknown"),
    ("scene=head&motion=drift:x", "'drift:x'.*not a number"),
    ("scene=head&motion=turn:2000", "turn 2000.0 deg/s"),
    ("scene=head&blink=6-14", "blink='6-14'"),
    ("scene=plane&blink=6:14", "blink needs the head scene"),
])
def test_url_motion_and_blink_are_validated(small_rig, query, msg) -> None:
    with pytest.raises(ParameterError, match=msg):
        scanner.open(f"sim://?{query}", rig=small_rig)


def test_frame_time_is_the_sequence_position() -> None:
    assert LiveFrameSource.frame_time(0, 18, 1 / 120) == pytest.approx((-8.5 / 120, 0.0))
    assert LiveFrameSource.frame_time(17, 18, 1 / 120) == pytest.approx((8.5 / 120, 17.0))
    assert LiveFrameSource.frame_time(-1, 18, 1 / 120) == (0.0, 8.5)  # not a sequence frame
    assert LiveFrameSource.frame_time(3, 0, 0.0) == (0.0, -0.5)  # nothing configured


@pytest.mark.slow
def test_axial_drift_on_the_device_is_measured_and_repeatable(small_rig) -> None:
    """Each frame at its instant: the scan's motion estimate reads the URL's 4 mm/s; a second
    scan sees the same motion (renderers reused, no new pose)."""
    with scanner.open("sim://?scene=sphere&motion=axial:4&noise=0.5", rig=small_rig) as dev:
        src = dev.sim.source
        assert isinstance(src, LiveFrameSource)
        a = dev.scan()
        st = a.reconstruction.stats
        assert st["motion_mm_s"] == pytest.approx(4.0, rel=0.2), st
        assert st["motion_velocity_mm_s"][2] == pytest.approx(4.0, rel=0.2)
        gt = src.ground_truth()  # the reference instant (t = 0: no frame of an 18-frame sequence)
        assert np.isfinite(gt.left.points[..., 2]).any()
        poses = len(src._renderers)
        assert poses == 19 <= src.max_poses
        b = dev.scan()
        assert len(src._renderers) == poses
        assert b.reconstruction.stats["motion_mm_s"] == pytest.approx(st["motion_mm_s"], rel=0.1)
        assert a.capture.metadata["fps"] == pytest.approx(120.0, rel=1e-3)


@pytest.mark.slow
def test_head_turn_is_flagged_and_a_still_scan_is_not_published_as_good(tmp_path, small_rig) -> None:
    """``motion=turn:20`` (20 deg/s yaw): flagged; ``scan {"still": true}`` retries and, moving
    every time, publishes the last attempt with ``still.ok`` false and a ``still_failed`` event."""

    def opener(url: str):
        return scanner.open(url, rig=small_rig)

    d = Daemon(ipc_config(tmp_path, device="sim://?scene=head&motion=turn:20"), opener=opener)
    d.start()
    try:
        with ScannerClient(d.control_endpoint, timeout_s=10) as c:
            with c.subscribe(clouds=False, events=True, timeout_s=1.0) as sub:
                cloud = c.scan(timeout_s=500, still=True, still_attempts=2)
                evs = [m for m in sub if isinstance(m, dict)]
            h = cloud.metadata
            assert h["motion_flag"] is True and h["motion_mm_s"] > 5.0, h
            assert h["still"] == {"ok": False, "attempt": 2, "attempts": 2}
            types = [e.get("type") for e in evs]
            assert "still_retry" in types and "still_failed" in types
            assert c.status()["counters"]["scans_published"] == 1
    finally:
        d.stop()
