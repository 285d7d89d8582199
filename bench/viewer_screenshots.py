"""Screenshots of the viewer's panels for docs/viewer.md (docs/img/viewer_*.png).

Two daemons run in-process, each with the default processor (the real reconstruction and
decode); the page is Debian's headless chromium (Playwright):

1. ``sim://?scene=head``: one scan, then one PNG per panel (the cloud coloured by depth and,
   ``viewer_cloud_error.png``, by error against the simulator's ground truth), the self-test
   panel after a run, and the whole page (``viewer_page.png``).
2. ``sim://?scene=charuco``: a guided calibration from the page (6 views, as the test), the
   calibration panel during the capture (``viewer_calibration_live.png``) and with its result
   (``viewer_calibration.png``).

Run: ``python bench/viewer_screenshots.py [--skip-selftest] [--only head|charuco]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from daemon.config import load_config
from daemon.core import Daemon, factory_selftest
from scanner.viewer.server import ViewerServer
from tests.viewer_helpers import CHROMIUM, CHROMIUM_ARGS

OUT = Path(__file__).resolve().parent.parent / "docs" / "img"
PANELS = ("cameras", "cloud", "controls", "device", "decode")
VIEWPORT = {"width": 1380, "height": 1250}


def _trim(path: Path, margin: int = 10) -> None:
    """Crop the empty panel background below a panel's content (the grid gives every panel
    of a row the same height), so the PNGs stay small and show what they are about."""
    import cv2
    import numpy as np

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    h, w = img.shape[:2]
    bg = img[h - 4, w // 2].astype(int)
    inner = img[:h - 3, 4:w - 4].astype(int)  # not the panel's border
    rows = np.flatnonzero((np.abs(inner - bg).max(axis=2) > 12).any(axis=1))
    if len(rows) and rows[-1] + margin < h - 4:
        cv2.imwrite(str(path), img[:rows[-1] + margin])


def _wait(page, condition: str, timeout_s: float, fail_on_error: bool = True) -> None:
    """Wait for ``condition`` (JS), saying every 20 s what the page shows; the page's error
    (the daemon's words) ends the wait with an exception."""
    import time

    end = time.monotonic() + timeout_s
    while not page.evaluate(condition):
        err = page.inner_text("#error")
        if err and fail_on_error:
            raise RuntimeError(f"the page shows an error: {err}")
        if time.monotonic() > end:
            raise TimeoutError(f"{condition} not true after {timeout_s:g} s")
        print(f"  waiting: state {page.inner_text('#state-badge')!r}, calibration "
              f"{page.inner_text('#cal-status')[:120]!r}, "
              f"self-test {page.inner_text('#selftest-result')[:80]!r}",
              flush=True)
        page.wait_for_timeout(20000)


def _open(browser, url: str):
    page = browser.new_page(viewport=VIEWPORT, bypass_csp=True)
    page.goto(url)
    page.wait_for_function("window.viewer && window.viewer.streamReady && window.viewer.statuses > 0",
                           timeout=120000)
    return page


def head(browser, tmp: str, selftest: bool) -> None:
    """Panels after one scan of the simulated head."""
    cfg = load_config(None, device="sim://?scene=head", control=f"ipc://{tmp}/hc", stream=f"ipc://{tmp}/hs")
    with Daemon(cfg, selftest=factory_selftest) as d, \
            ViewerServer(d.control_endpoint, d.stream_endpoint, port=0) as v:
        page = _open(browser, v.url)
        _wait(page, "document.getElementById('dev-state').textContent === 'idle'", 300)  # the unit is open
        page.fill("#preview-frame", "3")
        page.click("#set-frame")
        page.click("#scan-once")
        page.wait_for_function("window.viewer.clouds >= 1 && window.viewer.previews >= 1", timeout=300000)
        page.select_option("#param-name", "rate_hz")
        page.fill("#param-value", "500")
        page.click("#set-param")  # so the controls panel shows a daemon error
        page.wait_for_timeout(2500)  # a device_status round
        for name in PANELS:
            page.locator(f"#panel-{name}").screenshot(path=str(OUT / f"viewer_{name}.png"))
            _trim(OUT / f"viewer_{name}.png")
        page.select_option("#colour-by", "error")
        page.wait_for_timeout(500)
        page.locator("#panel-cloud").screenshot(path=str(OUT / "viewer_cloud_error.png"))
        print("error colouring:", page.inner_text("#cloud-info"))
        page.select_option("#colour-by", "depth")
        page.screenshot(path=str(OUT / "viewer_page.png"), full_page=True)
        if selftest:
            page.click("#selftest")
            _wait(page, "document.getElementById('selftest-result').textContent !== 'not run' && "
                  "!document.getElementById('selftest-result').textContent.startsWith('running')", 900,
                  fail_on_error=False)  # the controls panel shows the rate_hz error on purpose
            page.locator("#panel-selftest").screenshot(path=str(OUT / "viewer_selftest.png"))
            _trim(OUT / "viewer_selftest.png")
            page.screenshot(path=str(OUT / "viewer_page.png"), full_page=True)
        page.close()


def charuco(browser, tmp: str) -> None:
    """The calibration panel during and after a guided capture on the simulated board."""
    cfg = load_config(None, device="sim://?scene=charuco&seed=1", control=f"ipc://{tmp}/cc",
                      stream=f"ipc://{tmp}/cs")
    with Daemon(cfg) as d, ViewerServer(d.control_endpoint, d.stream_endpoint, port=0) as v:
        page = _open(browser, v.url)
        _wait(page, "document.getElementById('dev-state').textContent === 'idle'", 300)  # the unit is open
        page.fill("#cal-views", "6")
        page.fill("#cal-min-views", "6")
        page.check("#cal-incomplete")
        page.click("#cal-start")
        _wait(page, "window.viewer.cal.views >= 3", 900)
        panel = page.locator("#panel-calibration")
        panel.screenshot(path=str(OUT / "viewer_calibration_live.png"))
        _trim(OUT / "viewer_calibration_live.png")
        _wait(page, "window.viewer.cal.result !== null", 900)
        page.wait_for_timeout(500)
        panel.screenshot(path=str(OUT / "viewer_calibration.png"))
        _trim(OUT / "viewer_calibration.png")
        print("calibration:", page.inner_text("#cal-result"))
        page.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-selftest", action="store_true", help="keep the existing self-test PNG")
    ap.add_argument("--only", choices=("head", "charuco"))
    ap.add_argument("--trim-only", action="store_true", help="only crop the existing panel PNGs")
    a = ap.parse_args()
    if a.trim_only:
        for f in sorted(OUT.glob("viewer_*.png")):
            if f.name != "viewer_page.png":
                _trim(f)
        return
    from playwright.sync_api import sync_playwright

    OUT.mkdir(parents=True, exist_ok=True)
    # the daemons' ipc endpoints, removed at the end
    with tempfile.TemporaryDirectory(prefix="viewer-shots-") as tmp, sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        if a.only in (None, "head"):
            head(b, tmp, not a.skip_selftest)
        if a.only in (None, "charuco"):
            charuco(b, tmp)
        b.close()
    for f in sorted(OUT.glob("viewer_*.png")):
        print(f, f.stat().st_size)


if __name__ == "__main__":
    main()
