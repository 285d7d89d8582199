"""The self-test's checks and orchestration against a fake unit (analytic images and clouds).

The fake has the simulator's geometry conventions but no renderer or decoder, so every check's
logic is exercised in seconds; tests/test_selftest_sim.py runs the real simulator end to end.
"""

from __future__ import annotations

import json
import logging

import pytest

from scanner.errors import ParameterError
from scanner.selftest import CHECK_NAMES, load_limits, run_selftest
from scanner.selftest.db import ResultsDB
from scanner.selftest.limits import from_dict
from scanner.selftest.report import read_report
from scanner.selftest.result import SelftestResult
from tests.selftest_fakes import QUICK_PLAN, FakeScanner


@pytest.fixture(scope="module")
def quick_limits():
    return load_limits().with_overrides(plan=QUICK_PLAN)


def test_healthy_unit_passes_and_db_and_report_match_json(tmp_path, quick_limits):
    seen = []
    res = run_selftest(FakeScanner(), quick_limits, db_url=f"sqlite:///{tmp_path / 'r.sqlite'}",
                       report_dir=str(tmp_path / "rep"), progress=lambda m, f: seen.append((m, f)),
                       station="bench-1", operator="ann")
    assert [c.id for c in res.checks] == list(CHECK_NAMES)
    bad = [(c.id, c.reason) for c in res.checks if not c.passed]
    assert res.passed, bad
    assert abs(res.check("probing_size").value) < 0.01
    assert res.check("flatness").value < 0.05
    assert len(res.check("probing_form").details["positions"]) == 2
    assert len(res.check("flatness").details["positions"]) == 2
    assert seen[-1] == ("done", 1.0) and all(0 <= f <= 1 for _, f in seen)
    d = res.to_dict()
    json.dumps(d)  # JSON-able throughout
    assert SelftestResult.from_dict(d).to_dict() == d
    # the report page and its result.json carry exactly the JSON
    assert res.report_path and res.report_path.endswith("index.html")
    assert read_report(res.report_path) == d
    folder = tmp_path / "rep" / f"FAKE001-{res.run_id}"
    assert json.loads((folder / "result.json").read_text()) == d
    html = (folder / "index.html").read_text()
    assert ">PASS<" in html and "FAKE001" in html
    for png in ("error_map_sphere.png", "error_map_ball_bar.png", "error_map_plane.png",
                "residual_histograms.png", "modulation_map.png", "trigger_sync.png", "coverage_missing.png"):
        assert (folder / png).stat().st_size > 2000, png
        assert f'src="{png}"' in html
    # the database holds the same run
    row = ResultsDB(f"sqlite:///{tmp_path / 'r.sqlite'}").get_run(res.run_id)
    assert row["result_json"] == d
    assert row["checks"] == d["checks"]
    assert row["passed"] is True and row["station"] == "bench-1" and row["operator"] == "ann"
    assert row["limits"]["sha256"] == quick_limits.sha256


DEFECTS = [
    # defect, the check meant to catch it, words its reason must contain
    ("defocus", "fringe_modulation", ["washed out", "focus"]),
    ("dead_stripe", "projector_uniformity", ["vertical stripe", "dead"]),
    ("late_right", "trigger_sync", ["right camera", "late by 1 frame"]),
    ("interlock_stuck", "interlock", ["stuck closed", "NOT eye-safe"]),
    ("laser_high", "laser_current", ["1020 mA", "above"]),
    ("scale", "sphere_spacing", ["too long", "+0.30%", "baseline"]),
    ("epipolar", "epipolar_error", ["moved", "recalibrate"]),
    ("drops", "frame_drops", ["dropped", "cable"]),
]


@pytest.mark.parametrize(("defect", "check", "words"), DEFECTS, ids=[d[0] for d in DEFECTS])
def test_each_defect_is_caught_by_its_check(defect, check, words, quick_limits, tmp_path):
    res = run_selftest(FakeScanner([defect]), quick_limits, report_dir=str(tmp_path))
    c = res.check(check)
    assert c.status == "fail", (c.status, c.reason)
    for w in words:
        assert w in c.reason, (w, c.reason)
    assert not res.passed
    assert check in res.summary()
    # the report shows the failure
    page = read_report(res.report_path)
    assert page["passed"] is False
    assert next(x for x in page["checks"] if x["id"] == check)["status"] == "fail"


def test_defects_do_not_fail_unrelated_device_checks(quick_limits):
    # a miscalibrated baseline must not be blamed on the optics or the laser
    res = run_selftest(FakeScanner(["scale"]), quick_limits)
    for cid in ("identity", "laser_current", "interlock", "fringe_modulation", "projector_uniformity",
                "decode_coverage", "epipolar_error", "trigger_sync", "flatness", "probing_form"):
        assert res.check(cid).passed, (cid, res.check(cid).reason)
    assert res.check("probing_size").value == pytest.approx(0.12, abs=0.01)


class _BrokenScanner(FakeScanner):
    def scan(self, reconstruct=True, params=None):
        from scanner.errors import DeviceTimeoutError

        raise DeviceTimeoutError("fake://unit: the sensor board delivered no frame")


def test_unmeasurable_checks_are_errors_and_fail_the_run(quick_limits):
    res = run_selftest(_BrokenScanner(), quick_limits)
    assert not res.passed
    for cid in ("fringe_modulation", "decode_coverage", "probing_form", "sphere_spacing", "flatness"):
        c = res.check(cid)
        assert c.status == "error" and "no frame" in c.reason, (cid, c.reason)
    assert res.check("identity").passed and res.check("laser_current").passed


def test_limits_loader_rejects_bad_files(tmp_path, caplog):
    lim = load_limits()
    assert lim.revision == "v1" and len(lim.sha256) == 64
    assert lim.limit("probing_size").text() == "within +-0.05 mm"
    assert lim.limit("flatness").passes(0.1) and not lim.limit("flatness").passes(0.1001)
    assert not lim.limit("flatness").passes(float("nan"))
    doc = json.loads(json.dumps(lim.doc))
    doc["limits"]["flatness"]["max"] = "small"
    with pytest.raises(ParameterError, match=r"limits\.flatness\.max"):
        from_dict(doc)
    doc = json.loads(json.dumps(lim.doc))
    doc["metrology"]["exclude_fraction"] = 0.01
    with pytest.raises(ParameterError, match=r"0\.3 %"):
        from_dict(doc)
    # a file without a registered check's section gets its shipped default, with a warning
    doc = json.loads(json.dumps(lim.doc))
    del doc["limits"]["interlock"]
    with caplog.at_level(logging.WARNING, logger="scanner.selftest.limits"):
        filled = from_dict(doc)
    assert filled.limit("interlock") == lim.limit("interlock")
    assert "[limits.interlock]" in caplog.text
    # a check nobody registered stays an error
    doc["limits"]["no_such_check"] = {"max": 1.0}
    with pytest.raises(ParameterError, match=r"unknown check.*no_such_check"):
        from_dict(doc)
    bad = tmp_path / "bad.toml"
    bad.write_text("format = [")
    with pytest.raises(ParameterError, match="not valid TOML"):
        load_limits(bad)
    with pytest.raises(ParameterError, match="not found"):
        load_limits(tmp_path / "missing.toml")


def test_command_line_json_and_exit_status(tmp_path, capsys, quick_limits):
    from scanner import cli
    from scanner.registry import BACKENDS, register_backend

    lim_file = tmp_path / "quick.toml"
    from scanner.selftest.limits import DEFAULT_LIMITS_PATH

    text = DEFAULT_LIMITS_PATH.read_text()
    text = text.replace("sphere_positions_mm = [300.0, 450.0, 600.0]", "sphere_positions_mm = [300.0]")
    text = text.replace("ball_bar_positions_mm = [350.0, 500.0]", "ball_bar_positions_mm = [450.0]")
    text = text.replace("plane_positions_mm = [300.0, 450.0, 600.0]", "plane_positions_mm = [400.0]")
    lim_file.write_text(text)
    register_backend("fake", "tests.selftest_fakes:open_fake")
    try:
        db = f"sqlite:///{tmp_path / 'cli.sqlite'}"
        rc = cli.main(["selftest", "--device", "fake://?defects=", "--db", db, "--limits", str(lim_file),
                       "--report", str(tmp_path / "rep"), "--json"])
        out = json.loads(capsys.readouterr().out)
        assert rc == 0 and out["ok"] and out["passed"]
        assert out["limits"]["source"] == str(lim_file)
        assert ResultsDB(db).get_run(out["run_id"])["result_json"]["checks"] == out["checks"]
        rc = cli.main(["selftest", "--device", "fake://?defects=laser_high", "--limits", str(lim_file),
                       "--quiet"])
        text_out = capsys.readouterr().out
        assert rc == 1
        assert "FAIL" in text_out and "laser current 1020 mA" in text_out
    finally:
        BACKENDS.pop("fake", None)
