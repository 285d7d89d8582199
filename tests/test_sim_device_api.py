"""The simulated unit's public surface the self-test and technicians use.

Header pattern indices in the capture metadata, ``SimScanner.set_scene``, the driver's public
state (patterns uploaded, projector limits, exposure / current settings), the ``defocus`` and
``dead_stripe`` URL options and the exposure setting driving the renderer's brightness.
Renderer scenes run on a rig with cameras shrunk 4x (320 x 200 px) to stay quick.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import scanner
from hil_sim.interlock import SimInterlockFixture
from hil_sim.stripes import open_test_sim, small_rig
from scanner.errors import ParameterError, ScannerError
from scanner.selftest.checks import DeviceProbe, RunContext, check_trigger_sync, header_disagreement
from scanner.selftest.limits import load_limits
from scanner.selftest.stage import SceneStage


def _open_rendered(query: str, **kw):
    return scanner.open(f"sim://?{query}", rig=small_rig(4), **kw)


# -- 1. header pattern indices ----------------------------------------------------------------
def test_capture_records_header_pattern_indices_and_capture_json(tmp_path) -> None:
    from scanner.commands import scan as scan_cmd

    with open_test_sim() as s:
        res = s.scan(reconstruct=False)
        n = len(res.capture.sequence)
        pi = res.capture.metadata["pattern_indices"]
        assert pi == {"left": list(range(n)), "right": list(range(n))}
        ctx = RunContext(load_limits())
        check_trigger_sync(ctx, DeviceProbe(s), res.capture, res.counters)
        c = ctx.results[-1]
        assert c.details["headers_checked"] is True
        assert "frame headers" in c.reason
        scan_cmd.scan_to_folder(s, tmp_path / "cap", reconstruct=False)
    saved = json.loads((tmp_path / "cap" / "capture.json").read_text())
    assert saved["pattern_indices"] == {"left": list(range(n)), "right": list(range(n))}


def test_header_indices_that_disagree_fail_the_sync_check() -> None:
    with open_test_sim() as s:
        cap = s.capture()
    n = len(cap.sequence)
    cap.metadata["pattern_indices"] = {"left": list(range(n)), "right": [*range(1, n), 0xFFFF]}
    ctx = RunContext(load_limits())
    check_trigger_sync(ctx, DeviceProbe(None), cap, {})
    c = ctx.results[-1]
    assert c.status == "fail" and "right camera: frame 0 carries 1" in c.reason


def test_late_trigger_error_carries_what_the_headers_said() -> None:
    with open_test_sim("faults=late_trigger:right&attempts=1") as s, pytest.raises(ScannerError) as ei:
        s.scan(reconstruct=False)
    err = ei.value
    assert err.code == "trigger_sync"
    hdr = err.pattern_indices
    n = len(err.projected_indices)
    assert hdr["left"] == err.projected_indices
    assert hdr["right"][: n - 1] == err.projected_indices[1:]  # exposed under the next pattern
    assert header_disagreement(hdr)["right_minus_left_frames"] == 1


# -- 2. public driver state and set_scene -----------------------------------------------------
def test_driver_public_state() -> None:
    with open_test_sim("exposure=3000&current=500") as s:
        assert not s.patterns_uploaded and s.uploaded_slots == []
        s.capture_flood()
        assert s.patterns_uploaded and len(s.uploaded_slots) >= len(s.sequence)
        lim = s.projector_limits
        assert lim.max_on_time_us > 0 and lim.min_off_us >= 0
        assert (s.exposure_us, s.laser_current_ma) == (3000, 500)
        s.exposure_us = 2500
        s.laser_current_ma = 400
        assert (s.settings.exposure_us, s.settings.current_ma) == (2500, 400)
        for bad in (5, 200_000, 12.5):
            with pytest.raises(ParameterError, match="exposure"):
                s.exposure_us = bad
        with pytest.raises(ParameterError, match="laser current"):
            s.laser_current_ma = -1
        # the simulated interlock fixture works from the public state only
        r = SimInterlockFixture(s).run(timeout_s=0.5)
        assert r["laser_was_on"] and r["cut_off"] and r["cutoff_ms"] is not None


def test_set_scene_changes_what_the_cameras_see() -> None:
    with _open_rendered("scene=plane&distance=400&seed=3&faults=usb_drop:0.02") as s:
        faults = s.sim.faults
        g0 = s.scene_geometry()
        assert g0["offset_mm"] == pytest.approx(400.0)
        flat = s.capture_flood()[0].astype(np.float64)
        s.set_scene("sphere", 350.0)
        g = s.scene_geometry()
        assert g["center_mm"][2] == pytest.approx(350.0 + g["diameter_mm"] / 2, abs=1e-6)
        sph = s.capture_flood()[0].astype(np.float64)
        assert s.sim.faults is faults and s.sim.scene[:2] == ("sphere", 350.0)
        # a sphere leaves most of the field dark where the plane lit it
        assert (sph < 100).mean() > (flat < 100).mean() + 0.3
        s.set_scene("plane", 300.0, width_mm=200.0, height_mm=150.0)
        assert s.scene_geometry()["size_mm"] == [200.0, 150.0]
        with pytest.raises(ParameterError, match="scene name"):
            s.set_scene("no such/scene")
        with pytest.raises(ParameterError, match=r"150\.\.1500"):
            s.set_scene("plane", 50.0)
        with pytest.raises(ParameterError, match="unknown or invalid"):
            s.set_scene("plane", 300.0, no_such_param=1.0)


def test_sim_stage_uses_set_scene_not_the_board() -> None:
    with _open_rendered("scene=plane&distance=400&seed=3") as s:
        st = SceneStage()
        sc, art = st.place(s, "sphere", 420.0)
        assert sc is s and art.exact and s.sim.scene[:2] == ("sphere", 420.0)
        assert art.geometry["center_mm"][2] == pytest.approx(420.0 + art.geometry["diameter_mm"] / 2)


# -- 3. optical defects from the URL ----------------------------------------------------------
def test_dead_stripe_and_defocus_url_options() -> None:
    with _open_rendered("scene=plane&distance=400&noise=0") as s:
        ok = s.capture_flood()[0].astype(np.float64)
        assert s.sim.ground_truth().info["optics"]["defocus_scale"] == 1.0
    with _open_rendered("scene=plane&distance=400&noise=0&dead_stripe=600:680") as s:
        dead = s.capture_flood()[0].astype(np.float64)
        assert s.sim.defects.dead == ((600, 680, 0, 800),)
        s.set_scene("plane", 350.0)  # the defect belongs to the unit, not the scene
        assert s.sim.defects.dead == ((600, 680, 0, 800),)
    dark = (ok > 200) & (dead < 0.5 * ok)
    cols = np.flatnonzero(dark.any(axis=0))
    assert dark.sum() > 500 and cols.max() - cols.min() < 40  # one vertical stripe, not a patch
    assert dark.any(axis=1).mean() > 0.8  # the whole height
    with _open_rendered("scene=plane&distance=400&defocus=4") as s:
        assert s.sim.ground_truth().info["optics"]["defocus_scale"] == 4.0
        s.set_scene("sphere", 400.0)
        assert s.sim.ground_truth().info["optics"]["defocus_scale"] == 4.0


@pytest.mark.parametrize(
    "query,match",
    [
        ("defocus=0.1", "defocus"),
        ("defocus=abc", "defocus"),
        ("dead_stripe=640", "START:END"),
        ("dead_stripe=644:640", "START < END"),
        ("dead_stripe=0:2000", "START < END <= 1280"),
        ("dead_stripe=1:2,3:4,5:6", "C0:C1"),
        ("dead_stripe=1:2,a:b", "rows"),
    ],
)
def test_defect_url_options_are_validated(query: str, match: str) -> None:
    with pytest.raises(ParameterError, match=match):
        scanner.open(f"sim://?scene=testcard&{query}", rig=small_rig(4))


def test_defocus_needs_the_renderer() -> None:
    with pytest.raises(ParameterError, match="defocus needs"):
        open_test_sim("defocus=3")


# -- 4. exposure -------------------------------------------------------------------------------
def test_exposure_setting_drives_rendered_brightness() -> None:
    """A matte plane at 300 mm: saturates at long exposure, dark at short, linear between (the
    eye-safety duty limit caps the on-time at half the frame period, hence 20 fps)."""
    with _open_rendered("scene=plane&distance=300&noise=0&fps=20") as s:  # 20000 us needs 50 ms
        lit = s.sim.ground_truth().left.lit
        out = {}
        for us in (500, 1000, 4000, 20000):
            s.exposure_us = us
            out[us] = s.capture_flood()[0].astype(np.float64)[lit]
    sat = {us: float((v >= 1023).mean()) for us, v in out.items()}
    med = {us: float(np.median(v)) for us, v in out.items()}
    assert sat[20000] > 0.9 and sat[500] == 0.0 and sat[1000] == 0.0
    assert med[500] < 0.2 * 1023
    assert med[1000] / med[500] == pytest.approx(2.0, rel=0.1)
    assert med[4000] > 3 * med[1000] or sat[4000] > 0.5


def test_exposure_is_ignored_by_sources_without_exposure() -> None:
    with open_test_sim() as s:
        a = s.capture_flood()[0]
        s.exposure_us = 1000
        b = s.capture_flood()[0]
    assert np.array_equal(a, b)


def test_selftest_chooses_an_exposure_per_position() -> None:
    """The matte plane saturates at 300 mm with the skin exposure: the self-test lowers it for
    that position (public exposure setting) and leaves it at 450 mm, where nothing clips."""
    from scanner.selftest.checks import choose_exposure

    ctx = RunContext(load_limits())
    with _open_rendered("scene=plane&distance=300&noise=0") as s:
        s.set_scene("plane", 300.0, width_mm=200.0, height_mm=150.0)
        e300 = choose_exposure(ctx, s, "plane at 300 mm")
        lit = s.sim.ground_truth().left.lit
        v = s.capture_flood()[0].astype(np.float64)[lit]
        s.exposure_us = 4000
        s.set_scene("plane", 450.0, width_mm=200.0, height_mm=150.0)
        e450 = choose_exposure(ctx, s, "plane at 450 mm")
    assert 1500 <= e300 <= 3000, e300
    assert (v >= 1023).mean() < 0.005 and 0.7 * 1023 < np.percentile(v, 99) < 0.95 * 1023
    assert e450 == 4000
    steps = ctx.artifacts["exposures"][0]["steps"]
    assert steps[0]["exposure_us"] == 4000 and steps[0]["saturated_fraction"] > 0.5
    assert choose_exposure(RunContext(load_limits().with_overrides(plan={"auto_exposure": False})), s,
                           "off") is None
