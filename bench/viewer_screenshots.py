"""Screenshots of the viewer's panels for docs/viewer.md (docs/img/viewer_*.png).

The daemon runs in-process on ``sim://?scene=head`` with the default processor (the real
reconstruction and decode); the page is Debian's headless chromium (Playwright).  One scan,
then one PNG per panel and one of the whole page.  Run: ``python bench/viewer_screenshots.py``.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from daemon.config import load_config
from daemon.core import Daemon
from scanner.viewer.server import ViewerServer
from tests.viewer_helpers import CHROMIUM, CHROMIUM_ARGS

OUT = Path(__file__).resolve().parent.parent / "docs" / "img"
PANELS = ("cameras", "cloud", "controls", "device", "decode", "selftest")


def main() -> None:
    from playwright.sync_api import sync_playwright

    tmp = tempfile.mkdtemp(prefix="viewer-shots-")
    cfg = load_config(None, device="sim://?scene=head", control=f"ipc://{tmp}/c", stream=f"ipc://{tmp}/s")
    OUT.mkdir(parents=True, exist_ok=True)
    with Daemon(cfg) as d, ViewerServer(d.control_endpoint, d.stream_endpoint, port=0) as v, \
            sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = b.new_page(viewport={"width": 1380, "height": 1250}, bypass_csp=True)
        page.goto(v.url)
        page.wait_for_function("window.viewer && window.viewer.streamReady && window.viewer.statuses > 0")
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
        page.screenshot(path=str(OUT / "viewer_page.png"), full_page=True)
        print(page.inner_text("#cloud-info"))
        b.close()
    for f in sorted(OUT.glob("viewer_*.png")):
        print(f, f.stat().st_size)


if __name__ == "__main__":
    main()
