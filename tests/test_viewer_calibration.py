"""The viewer's calibration, unit parameters and self-test report, in a real browser.

Everything goes through the daemon's control API: the page asks ``calibrate`` /
``write_calibration`` / ``set_params`` and the viewer serves the self-test report the
daemon's reply carried.  The calibration runs on ``sim://?scene=charuco`` (the simulated
person follows the guided capture's hints) with as few views as the solve accepts (6).
"""

from __future__ import annotations

import numpy as np
import pytest

from scanner.client import ScannerClient
from scanner.pointcloud import PointCloud
from scanner.viewer.server import ViewerServer
from tests.daemon_fakes import FakeDevice
from tests.test_viewer import browser, open_page  # noqa: F401  (the module's browser fixture)
from tests.viewer_helpers import dome_processor

pytestmark = pytest.mark.timeout(600)


@pytest.mark.slow
def test_guided_calibration_from_the_page_is_stored_on_the_unit(browser, tmp_path) -> None:  # noqa: F811
    from daemon.core import Daemon
    from tests.daemon_fakes import ipc_config

    cfg = ipc_config(tmp_path, device="sim://?scene=charuco&seed=1")
    with Daemon(cfg) as d, ViewerServer(d.control_endpoint, d.stream_endpoint, port=0) as v:
        page, problems = open_page(browser, v.url)
        page.wait_for_function("window.viewer.statuses > 0 && document.getElementById('dev-state')"
                               ".textContent === 'idle'", timeout=60000)
        before = page.evaluate("document.getElementById('device-table').innerText")
        # unit parameters: the unit's own range check, word for word; a good value is applied
        page.select_option("#param-name", "exposure_us")
        page.fill("#param-value", "5")
        page.click("#set-param")
        page.wait_for_function("window.viewer.lastError.includes('exposure')", timeout=30000)
        assert "set_params: [bad_parameter] exposure 5 us must be a whole number in 10..100000 us" \
            in page.inner_text("#error")
        page.select_option("#param-name", "laser_current_ma")
        page.fill("#param-value", "450")
        page.click("#set-param")
        page.wait_for_function("document.getElementById('reply').textContent.includes('\"laser_current_ma\":450')",
                               timeout=30000)

        page.fill("#cal-views", "6")
        page.fill("#cal-min-views", "6")
        page.check("#cal-incomplete")
        page.click("#cal-start")
        page.wait_for_function("window.viewer.cal.result !== null", timeout=500000)
        cal = page.evaluate("(({images, ...rest}) => ({...rest, images: images && images.head}))"
                            "(window.viewer.cal)")
        assert page.inner_text("#error") == "", page.inner_text("#error")
        # live: detections of the last candidate and its flood-lit images were drawn
        assert cal["attempts"] >= 6 and cal["views"] == 6
        assert len(cal["lastView"]["detections"]["left"]) >= 12 and cal["images"]["calibration"] is True
        assert set(cal["lastView"]["coverage"]["corner_counts"]["right"]) == {
            "top-left", "top-right", "bottom-left", "bottom-right"}
        # the corner dots are drawn in green (accepted) or orange (rejected) on the grey image
        dots = page.evaluate("(() => { const d = document.getElementById('cal-left').getContext('2d')"
                             ".getImageData(0, 0, 320, 200).data; let n = 0;"
                             " for (let i = 0; i < d.length; i += 4)"
                             " if (d[i + 1] > 200 && d[i + 2] < 80) n++;"
                             " return n; })()")
        assert dots > 12 * 4
        res = cal["result"]
        assert res["views_used"] == 6 and 0 < res["rms_px"] < 0.5
        assert len(res["per_view"]) == 6
        dist = res["error_distribution"]
        assert dist["left"]["rms_all_px"] > 0 and sum(map(sum, dist["left"]["count"])) > 6 * 12
        assert "RMS reprojection error per cell" in page.inner_text("#cap-err-left")
        cid = res["calibration_id"]
        page.click("#cal-write")
        page.wait_for_function("document.getElementById('cal-status').textContent.startsWith('written')",
                               timeout=60000)
        # stored: the daemon now scans with it, and the unit's EEPROM holds it
        with ScannerClient(d.control_endpoint, d.stream_endpoint, timeout_s=10) as c:
            assert c.request("get_calibration")["calibration_id"] == cid
            assert c.status()["calibration_id"] == cid
        assert d.device.scanner.read_calibration().calibration_id == cid
        assert cid not in before
        assert problems == []
        page.close()


def test_selftest_report_opens_from_the_page(browser, tmp_path) -> None:  # noqa: F811
    from daemon.core import Daemon
    from tests.daemon_fakes import ipc_config

    def hook(scanner, args):
        return {"passed": True, "run_id": "run-1", "summary": {"pass": 1}, "report_path": None,
                "report_html": "<html><body><h1>Self-test report</h1><p>laser current 600 mA</p>"
                               "</body></html>",
                "checks": [{"id": "a", "name": "laser current", "status": "pass", "passed": True,
                            "value": 600, "unit": "mA"}]}

    dev = FakeDevice(size=(64, 48))
    with Daemon(ipc_config(tmp_path), opener=dev.opener, processor=dome_processor(100), selftest=hook) as d, \
            ViewerServer(d.control_endpoint, d.stream_endpoint, port=0) as v:
        page, problems = open_page(browser, v.url)
        page.click("#selftest")
        page.wait_for_selector("#selftest-report", timeout=30000)
        with page.context.expect_page() as new:
            page.click("#selftest-report")
        report = new.value
        report.wait_for_load_state()
        assert "laser current 600 mA" in report.inner_text("body")
        assert "report_html" not in str(page.evaluate("window.viewer.replies.map(r => JSON.stringify(r))"))
        assert problems == []
        report.close()
        page.close()


def test_error_field_against_ground_truth() -> None:
    """daemon.truth: error_mm is the distance to the true point behind each left pixel."""
    from daemon.truth import add_error_field
    from scanner.viewer.packets import cloud_packet  # noqa: F401  (packet carries it: see below)

    truth = np.full((4, 5, 3), np.nan, np.float32)
    truth[1, 2] = (0, 0, 400)
    truth[3, 4] = (10, 0, 500)
    pts = np.array([[0, 0, 400.5], [10, 3, 504], [1, 1, 1]], np.float32)
    px = np.array([[2, 1], [4, 3], [0, 0]], np.uint16)
    cloud = PointCloud(pts, {"pixel": px})
    assert add_error_field(cloud, truth)
    err = cloud.fields["error_mm"]
    assert err[0] == pytest.approx(0.5) and err[1] == pytest.approx(5.0) and np.isnan(err[2])
    # no pixel field (or pixels outside the truth's image): no error field, no exception
    assert not add_error_field(PointCloud(pts, {}), truth)
    assert not add_error_field(PointCloud(pts, {"pixel": px + 10}), truth)
