"""The daemon's default processor sets a unit's reconstruction up once, not once per scan."""

from __future__ import annotations

import numpy as np
import pytest

import scanner
from daemon.processing import default_processor
from scanner.capture import Capture, write_capture
from scanner.codecs import clear_plan_cache
from scanner.codecs.phase_gray import PhaseGrayCodec
from scanner.patterns import PatternSet
from scanner.reconstruct import Reconstructor
from scanner.stereo import Rectification
from tests.synth import render_sphere_scene, small_rig

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    rig = small_rig()
    seq = PatternSet().sequence()
    sr = render_sphere_scene(rig, seq, seed=3)
    out = tmp_path_factory.mktemp("replay") / "cap"
    # a frame rate other than the default 120 fps: the processor then passes its own params
    write_capture(out, Capture(seq, sr.left, sr.right, rig, 10, {"fps": 60.0}))
    return out


def _count_setup(monkeypatch) -> dict[str, int]:
    calls = {"reconstructor": 0, "rectification": 0, "plan": 0}
    init, rect, plan = Reconstructor.__init__, Rectification.from_calibration.__func__, PhaseGrayCodec.plan

    def counted_init(self, *a, **kw):
        calls["reconstructor"] += 1
        init(self, *a, **kw)

    def counted_rect(cls, calib, **kw):
        calls["rectification"] += 1
        return rect(cls, calib, **kw)

    def counted_plan(self, seq):
        calls["plan"] += 1
        return plan(self, seq)

    monkeypatch.setattr(Reconstructor, "__init__", counted_init)
    monkeypatch.setattr(Rectification, "from_calibration", classmethod(counted_rect))
    monkeypatch.setattr(PhaseGrayCodec, "plan", counted_plan)
    Rectification.clear_cache()
    clear_plan_cache()
    return calls


def test_second_scan_of_a_unit_does_no_setup_work(capture_dir, monkeypatch) -> None:
    calls = _count_setup(monkeypatch)
    with scanner.open(f"replay://{capture_dir}?rate=0") as unit:
        first = unit.capture(timeout_s=5)
        a, info = default_processor(unit, first)
        assert calls == {"reconstructor": 1, "rectification": 1, "plan": 1}
        assert info["timings_ms"] and len(a) > 1000
        # the next scans: new Capture objects (and a fresh calibration object from the unit)
        second = unit.capture(timeout_s=5)
        assert second is not first
        b, _ = default_processor(unit, second)
        third = unit.capture(timeout_s=5)
        c, _ = default_processor(unit, Capture(third.sequence, third.left.copy(), third.right.copy(),
                                               unit.calibration, third.bit_depth, dict(third.metadata)))
    assert calls == {"reconstructor": 1, "rectification": 1, "plan": 1}, calls
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.points, c.points)
