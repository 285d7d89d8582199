"""The bring-up viewer in a real browser (Debian's headless chromium driven by Playwright).

The daemon runs on a fake unit (tests.daemon_fakes) with a processor that makes a dome cloud
and decode maps, so these tests run in seconds; the viewer reaches it only through its
control and stream endpoints, as it would reach a daemon in another process.
"""

from __future__ import annotations

import itertools
import json
import time

import pytest

from scanner.client import DaemonError, ScannerClient
from scanner.viewer.server import Channel, Hub, ViewerServer
from tests.daemon_fakes import FakeDevice
from tests.viewer_helpers import CHROMIUM, CHROMIUM_ARGS, chromium_available, dome_processor, lit_pixels

pytestmark = pytest.mark.timeout(180)

CLOUD_BG = (13, 13, 18)  # the cloud canvas's clear colour (0.05, 0.05, 0.07)


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    if not chromium_available():
        pytest.skip(f"{CHROMIUM} is not installed (./run installs Debian's chromium)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


@pytest.fixture
def setup(make_daemon):
    """(daemon, viewer) on a fake 160x120 unit at 200 frames/s."""
    # frames of scan n hold 300 + 100 n everywhere (mid-grey, neither saturated nor dark)
    dev = FakeDevice(size=(160, 120), fps=200.0, markers=itertools.count(400, 100))
    d = make_daemon(dev, processor=dome_processor())
    v = ViewerServer(d.control_endpoint, d.stream_endpoint, port=0).start()
    yield d, v
    v.stop()


def open_page(browser, url):
    # bypass_csp: Playwright evaluates its wait predicates as strings, which the page's CSP forbids
    page = browser.new_page(viewport={"width": 1400, "height": 1300}, bypass_csp=True) \
        if hasattr(browser, "new_context") else browser.new_page()
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.goto(url)
    # the stream is subscribed (hello seen) before anything is asked for
    page.wait_for_function("window.viewer && window.viewer.statuses > 0 && window.viewer.streamReady",
                           timeout=15000)
    return page, problems


def test_scan_draws_cloud_and_camera_images_update(browser, setup) -> None:
    _d, v = setup
    page, problems = open_page(browser, v.url)
    assert lit_pixels(page.locator("#cloud").screenshot(), CLOUD_BG) < 50  # blank before a scan
    page.click("#scan-once")
    page.wait_for_function("window.viewer.clouds >= 1 && window.viewer.previews >= 1", timeout=60000)
    assert "5,000 points" in page.inner_text("#cloud-info")
    assert lit_pixels(page.locator("#cloud").screenshot(), CLOUD_BG) > 500
    first = page.evaluate("window.viewer.lastPreview.scan_id")
    grey = "document.getElementById('cam-left').getContext('2d').getImageData(80, 60, 1, 1).data[0]"
    grey1 = page.evaluate(grey)
    page.click("#scan-once")
    page.wait_for_function(f"window.viewer.lastPreview.scan_id > {first}", timeout=60000)
    page.wait_for_timeout(200)
    grey2 = page.evaluate(grey)
    assert grey2 > grey1  # the fake unit's frames brighten per scan: 400 -> 500 of 1023
    assert "shown 1:1" in page.inner_text("#cam-info")
    assert "unwrapped phase" in page.inner_text("#cap-phase")
    page.click("#reset-view")
    assert problems == []
    page.close()


def test_bad_parameter_shows_the_daemons_error(browser, setup) -> None:
    d, v = setup
    with ScannerClient(d.control_endpoint) as c, pytest.raises(DaemonError) as err:
        c.set_params(rate_hz=500)
    page, problems = open_page(browser, v.url)
    page.select_option("#param-name", "rate_hz")
    page.fill("#param-value", "500")
    page.click("#set-param")
    page.wait_for_function("document.getElementById('error').textContent.length > 0", timeout=10000)
    text = page.inner_text("#error")
    assert err.value.message in text and "[bad_parameter]" in text, text
    assert problems == []
    page.close()


def test_two_browsers_at_once(browser, setup) -> None:
    _d, v = setup
    ctx2 = browser.new_context(bypass_csp=True)  # a second browser profile: own cookies, own socket
    p1, e1 = open_page(browser, v.url)
    p2, e2 = open_page(ctx2, v.url)
    p1.click("#scan-once")
    for p in (p1, p2):
        p.wait_for_function("window.viewer.clouds >= 1", timeout=60000)
    p2.click("#scan-once")
    for p in (p1, p2):
        p.wait_for_function("window.viewer.clouds >= 2", timeout=60000)
    assert e1 == [] and e2 == []
    p1.close()
    ctx2.close()


def test_unplug_fault_and_recovery_show_in_the_device_panel(browser, setup) -> None:
    d, v = setup
    deadline = time.monotonic() + 60
    while d.device.scanner is None and time.monotonic() < deadline:  # opened by the capture thread
        time.sleep(0.05)
    dev = d.device.scanner.device  # the fake unit: switches shared by every reopen
    page, problems = open_page(browser, v.url)
    page.click("#scan-continuous")
    page.wait_for_function("window.viewer.clouds >= 1", timeout=60000)
    dev.unplugged = True
    page.wait_for_function("document.getElementById('dev-faults').textContent === '1'", timeout=60000)
    dev.unplugged = False
    page.wait_for_function("document.getElementById('dev-recoveries').textContent === '1'", timeout=60000)
    log = page.inner_text("#event-log")
    assert "fault" in log and "disconnected" in log and "recovered" in log
    page.click("#stop")
    assert problems == []
    page.close()


def test_token_required_beyond_loopback(make_daemon) -> None:
    import urllib.error
    import urllib.request

    d = make_daemon(FakeDevice(), processor=dome_processor(10))
    with pytest.raises(Exception, match="CURVE"):
        ViewerServer(d.control_endpoint, d.stream_endpoint, host="0.0.0.0", port=0)
    v = ViewerServer(d.control_endpoint, d.stream_endpoint, host="0.0.0.0", port=0, daemon_is_local=True)
    v.start()
    try:
        base = f"http://127.0.0.1:{v.port}/"
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base, timeout=5)
        assert e.value.code == 403
        with urllib.request.urlopen(f"{base}?token={v.token}", timeout=5) as r:
            assert r.status == 200 and b"scanner viewer" in r.read()
    finally:
        v.stop()


def test_slow_browser_queue_is_bounded_and_keeps_the_newest() -> None:
    class _WS:
        closed = False

    hub = Hub()
    ch = Channel(_WS(), max_queued=8)  # type: ignore[arg-type]
    hub.channels.add(ch)
    for i in range(100):
        hub.publish("event", json.dumps({"i": i}))
        hub.publish("cloud", b"cloud %d" % i)
    assert len(ch.queue) == 8 and json.loads(ch.queue[0])["i"] == 92  # oldest dropped
    assert ch.latest == {"cloud": b"cloud 99"}
    assert ch.dropped == 92 + 99


def test_stalled_browser_does_not_slow_the_daemon_or_other_browsers(browser, setup) -> None:
    """A WebSocket client that never reads: the page and the daemon go on."""
    import socket

    d, v = setup
    s = socket.create_connection(("127.0.0.1", v.port))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.sendall(b"GET /ws HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
    page, problems = open_page(browser, v.url)
    try:
        page.click("#scan-continuous")
        page.wait_for_function("window.viewer.clouds >= 20", timeout=60000)
        page.click("#stop")
        with ScannerClient(d.control_endpoint) as c:
            assert c.status()["counters"]["scans_published"] >= 20
    finally:
        s.close()
    assert problems == []
    page.close()


def test_unplug_injected_into_sim_shows_fault_and_recovery(browser, tmp_path) -> None:
    """sim:// with ``faults=unplug:40,replug:0.5``: the unit vanishes mid-scan and comes back."""
    from daemon.core import Daemon
    from tests.daemon_fakes import ipc_config
    from tests.test_daemon_sim import _Unit

    unit = _Unit("faults=unplug:40,replug:0.5")
    cfg = ipc_config(tmp_path, device="sim://?scene=testcard")
    try:
        with Daemon(cfg, opener=unit.opener, processor=dome_processor(2000)) as d, \
                ViewerServer(d.control_endpoint, d.stream_endpoint, port=0) as v:
            page, problems = open_page(browser, v.url)
            page.click("#scan-continuous")
            page.wait_for_function("document.getElementById('dev-recoveries').textContent === '1'",
                                   timeout=60000)
            page.wait_for_function("window.viewer.events.some(e => e.type === 'recovered') && "
                                   "window.viewer.clouds >= 3", timeout=60000)
            page.click("#stop")
            log = page.inner_text("#event-log")
            assert "fault code=disconnected" in log and "recovered" in log, log
            assert page.inner_text("#dev-faults") == "1"
            assert "[disconnected]" in page.inner_text("#device-table")  # last fault, in the daemon's words
            assert problems == []
            page.close()
    finally:
        unit.scanner.close()


def test_record_and_selftest_from_the_page(browser, tmp_path) -> None:
    from daemon.core import Daemon
    from tests.daemon_fakes import ipc_config

    def hook(scanner, args):
        return {"passed": False, "summary": {"pass": 1, "fail": 1}, "report_path": None, "checks": [
            {"id": "a", "name": "laser current", "status": "pass", "passed": True, "value": 600,
             "unit": "mA"},
            {"id": "b", "name": "flatness", "status": "fail", "passed": False, "value": 0.4, "unit": "mm",
             "reason": "above 0.2 mm"}]}

    dev = FakeDevice(size=(64, 48))
    with Daemon(ipc_config(tmp_path), opener=dev.opener, processor=dome_processor(100), selftest=hook) as d, \
            ViewerServer(d.control_endpoint, d.stream_endpoint, port=0) as v:
        page, problems = open_page(browser, v.url)
        out = tmp_path / "rec"
        page.fill("#record-folder", str(out))
        page.fill("#record-count", "2")
        page.click("#record")
        page.wait_for_function("document.getElementById('reply').textContent.startsWith('recorded')",
                               timeout=30000)
        assert len(list(out.glob("scan_*.ply"))) == 2
        page.click("#selftest")
        page.wait_for_function("document.getElementById('selftest-result').textContent.includes('FAILED')",
                               timeout=30000)
        text = page.inner_text("#selftest-result")
        assert "flatness" in text and "above 0.2 mm" in text and "600 mA" in text
        assert problems == []
        page.close()
