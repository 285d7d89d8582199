"""The self-test's check registry: one place for ids, names, phases and shipped limits; a new
check is one registered function; device features are found by capability class, not probing."""

from __future__ import annotations

import json
import logging
import tomllib
from pathlib import Path

import numpy as np
import pytest

from scanner.capabilities import ExposureControl
from scanner.errors import ParameterError, ScannerError
from scanner.selftest import CHECK_NAMES, load_limits, run_selftest
from scanner.selftest.checks import DeviceProbe, RunContext, choose_exposure
from scanner.selftest.limits import DEFAULT_LIMITS_PATH, from_dict
from scanner.selftest.registry import (
    PHASES,
    check_ids,
    get_check,
    register_check,
    registered_checks,
    unregister_check,
)
from scanner.selftest.report import read_report
from scanner.selftest.stage import OperatorStage, SceneStage, default_stage
from tests.selftest_fakes import QUICK_PLAN, FakeScanner

#: the report order of the built-in checks (as CHECK_NAMES listed them before the registry)
BUILTIN_IDS = [
    "identity", "laser_current", "temperature", "interlock", "trigger_sync", "frame_drops",
    "fringe_modulation", "projector_uniformity", "decode_coverage", "epipolar_error",
    "probing_form", "probing_size", "sphere_spacing", "flatness",
]


def test_builtin_checks_are_registered_in_report_order():
    assert list(check_ids()) == BUILTIN_IDS
    assert list(CHECK_NAMES) == BUILTIN_IDS
    assert CHECK_NAMES["interlock"] == ("Interlock cuts the laser", "safety")
    assert CHECK_NAMES["flatness"] == ("Flatness measurement error F", "metrology")
    assert all(c.phase in PHASES for c in registered_checks())


def test_registry_defaults_are_the_shipped_limits_file():
    shipped = tomllib.loads(DEFAULT_LIMITS_PATH.read_text())["limits"]
    assert set(shipped) == set(BUILTIN_IDS)
    for cid in BUILTIN_IDS:
        assert dict(get_check(cid).default_limit) == shipped[cid], cid


def test_a_file_without_limits_gets_every_shipped_default(caplog):
    lim = load_limits()
    doc = json.loads(json.dumps(lim.doc))
    doc["limits"] = {}
    with caplog.at_level(logging.WARNING, logger="scanner.selftest.limits"):
        bare = from_dict(doc)
    for cid in BUILTIN_IDS:
        assert bare.limit(cid) == lim.limit(cid), cid
        assert f"[limits.{cid}]" in caplog.text


def test_registration_is_validated():
    with pytest.raises(ParameterError, match="registered twice"):
        register_check("flatness", name="again", group="metrology", phase="plane")(lambda ctx: None)
    with pytest.raises(ParameterError, match="unknown phase"):
        register_check("toy_x", name="x", group="optics", phase="lunch")
    with pytest.raises(ParameterError, match="unknown key"):
        register_check("toy_x", name="x", group="optics", phase="end", default_limit={"maximum": 1})
    assert "toy_x" not in check_ids()


# ----------------------------------------------------------------------------------------------
# a toy check, defined and registered here only
# ----------------------------------------------------------------------------------------------
def check_toy_white_level(ctx: RunContext) -> None:
    """Median white-frame level (DN) of the health scan's left camera."""
    cap = ctx.health.scan.capture
    white = cap.sequence.indices("white")[0]
    level = float(np.median(cap.left[white]))
    ctx.judge("toy_white_level", level, f"white level {level:.0f} DN", f"white level only {level:.0f} DN",
              details={"frame": white})


@pytest.fixture
def toy_check():
    register_check("toy_white_level", name="Toy white level", group="optics", phase="health",
                   default_limit={"min": 100.0, "unit": "DN"})(check_toy_white_level)
    try:
        yield "toy_white_level"
    finally:
        unregister_check("toy_white_level")


def test_a_registered_toy_check_runs_is_reported_and_gets_its_default_limit(toy_check, tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="scanner.selftest.limits"):
        lim = load_limits()  # the shipped file has no [limits.toy_white_level]
    assert "[limits.toy_white_level]" in caplog.text and "shipped default" in caplog.text
    assert lim.limit(toy_check).min == 100.0 and lim.limit(toy_check).unit == "DN"
    res = run_selftest(FakeScanner(), lim.with_overrides(plan=QUICK_PLAN), report_dir=str(tmp_path))
    assert [c.id for c in res.checks] == [*BUILTIN_IDS, toy_check]  # new checks report last
    toy = res.check(toy_check)
    assert toy.status == "pass" and toy.name == "Toy white level" and toy.group == "optics"
    assert toy.value > 100.0 and toy.unit == "DN" and toy.limit["text"] == ">= 100 DN"
    assert res.passed
    page = read_report(res.report_path)
    assert next(c for c in page["checks"] if c["id"] == toy_check)["status"] == "pass"
    assert "Toy white level" in Path(res.report_path).read_text()
    # a failing toy fails the run
    strict = lim.with_overrides(plan=QUICK_PLAN, limits={toy_check: {"min": 5000.0}})
    res = run_selftest(FakeScanner(), strict)
    assert res.check(toy_check).status == "fail" and not res.passed
    assert toy_check in res.summary()


def test_toy_check_is_an_error_when_the_health_scan_fails(toy_check):
    from tests.test_selftest_checks import _BrokenScanner

    res = run_selftest(_BrokenScanner(), load_limits().with_overrides(plan=QUICK_PLAN))
    c = res.check(toy_check)
    assert c.status == "error" and "health scan failed" in c.reason


# ----------------------------------------------------------------------------------------------
# capabilities by class
# ----------------------------------------------------------------------------------------------
class _DuckScene:
    """Has the scene methods but does not declare SceneControl."""

    url = "duck://unit"

    def set_scene(self, *a, **k):  # pragma: no cover - must not be called
        raise AssertionError

    def scene_geometry(self):  # pragma: no cover
        raise AssertionError

    def interlock_test(self, timeout_s=0.5):  # pragma: no cover
        raise AssertionError


def test_capabilities_are_declared_not_probed():
    assert SceneStage.supports(FakeScanner()) and isinstance(default_stage(FakeScanner(), {}), SceneStage)
    duck = _DuckScene()
    assert not SceneStage.supports(duck) and isinstance(default_stage(duck, {}), OperatorStage)
    with pytest.raises(ScannerError, match="no interlock test") as ei:
        DeviceProbe(duck).interlock_test(0.5)
    assert ei.value.code == "unsupported"
    assert DeviceProbe(FakeScanner()).interlock_test(0.5)["cutoff_ms"] == 11.5


class _NoFlood(FakeScanner, ExposureControl):
    """Declares exposure control; its capture_flood says "unsupported" like the base Scanner's."""

    def __init__(self) -> None:
        super().__init__()
        self._exposure = 4000

    @property
    def exposure_us(self) -> int:
        return self._exposure

    @exposure_us.setter
    def exposure_us(self, us: int) -> None:
        self._exposure = int(us)

    def capture_flood(self, *, timeout_s=None):
        raise ScannerError("fake:// cannot capture flood-lit frames", code="unsupported")


def test_exposure_needs_the_capability_and_a_flood_frame():
    ctx = RunContext(load_limits())
    assert choose_exposure(ctx, FakeScanner(), "no exposure control") is None
    s = _NoFlood()
    assert choose_exposure(ctx, s, "no flood frame") is None
    assert s.exposure_us == 4000 and "exposures" not in ctx.artifacts
