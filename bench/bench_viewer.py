"""Viewer figures: camera preview rate and cloud refresh latency in a real browser, and the
daemon's cloud rate with and without the viewer attached.

The unit is the tests' fake (tests.daemon_fakes.FakeDevice): full-size 1280x800 frames, an
18-frame sequence at ``--fps`` frames/s, and a processor that makes a ``--points`` cloud and
full-size decode maps without reconstructing (so the figures are the viewer's path, not the
reconstruction's).  The daemon runs in this process on ipc:// endpoints; the viewer reaches it
only through them; the page is Debian's headless chromium (Playwright), SwiftShader WebGL.

Cloud refresh latency = the page's clock when it has drawn a cloud (after gl.finish) minus the daemon's
``published_us`` of that cloud (same host clock).  Preview rate = previews drawn by the page
per second.  Run: ``python bench/bench_viewer.py [--seconds 20] [--fps 120] [--points 200000]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from daemon.core import Daemon
from scanner.client import ScannerClient
from scanner.viewer.server import ViewerServer
from tests.daemon_fakes import FakeDevice, ipc_config
from tests.viewer_helpers import CHROMIUM, CHROMIUM_ARGS, dome_processor


def daemon_rate(d: Daemon, seconds: float) -> float:
    """Clouds/s the daemon publishes while continuous (counted from status, after 2 s warm-up)."""
    with ScannerClient(d.control_endpoint) as c:
        c.start_continuous(rate_hz=0, lease_s=3600)  # the run outlasts the default 10 s lease
        time.sleep(2.0)
        n0, t0 = c.status()["counters"]["scans_published"], time.monotonic()
        time.sleep(seconds)
        n1, t1 = c.status()["counters"]["scans_published"], time.monotonic()
        c.stop()
        time.sleep(0.5)
    return (n1 - n0) / (t1 - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--fps", type=float, default=120.0, help="sensor frame rate (frames/s)")
    ap.add_argument("--points", type=int, default=200_000, help="points per cloud")
    ap.add_argument("--preview-every", type=int, default=None,
                    help="the daemon's preview_every (default its own, 6; 0: one preview per scan)")
    a = ap.parse_args()
    from playwright.sync_api import sync_playwright

    tmp = tempfile.mkdtemp(prefix="bench-viewer-")
    dev = FakeDevice(size=(1280, 800), fps=a.fps)
    d = Daemon(ipc_config(tmp), opener=dev.opener, processor=dome_processor(a.points)).start()
    print(f"load average {os.getloadavg()[0]:.2f} (2-core machine shared with other jobs)")
    if a.preview_every is not None:
        d.params["preview_every"] = a.preview_every
    print(f"fake unit: 1280x800, 18 frames/scan at {a.fps:g} fps (max {a.fps / 18:.2f} scans/s), "
          f"{a.points} points/cloud, {a.seconds:g} s per run after 2 s warm-up")
    try:
        time.sleep(1.0)
        r0 = daemon_rate(d, a.seconds)
        print(f"daemon cloud rate, no viewer:           {r0:6.2f} clouds/s")
        with ViewerServer(d.control_endpoint, d.stream_endpoint, port=0) as v, sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = b.new_page(viewport={"width": 1400, "height": 1300}, bypass_csp=True)
            page.goto(v.url)
            page.wait_for_function("window.viewer && window.viewer.streamReady", timeout=20000)
            page.evaluate("""() => { window.lat = []; const orig = window.viewer;
                setInterval(() => { const c = orig.lastCloud;
                  if (c && c.scan_id !== window._last) { window._last = c.scan_id;
                    window.lat.push(c.drawn_ms - c.published_us / 1000);
                    window.stages.push([c.received_us / 1000 - c.published_us / 1000,
                      c.packed_us / 1000 - c.received_us / 1000, c.recv_ms - c.packed_us / 1000,
                      c.parse_ms, c.upload_ms, c.render_ms]); }
                  const pv = orig.lastPreview;
                  if (pv && pv !== window._lastPv) { window._lastPv = pv;
                    window.pv.push([pv.frame_preview ? 1 : 0, pv.draw_ms]); } }, 2); }""")
            r1_box = {}
            with ScannerClient(d.control_endpoint) as c:
                c.start_continuous(rate_hz=0, lease_s=3600)  # the run outlasts the default 10 s lease
                time.sleep(2.0)
                p0 = page.evaluate("window.viewer.previews")
                f0 = d.frame_previews.published
                page.evaluate("window.lat = []; window.stages = []; window.pv = []")
                la0 = os.getloadavg()[0]
                n0, t0 = c.status()["counters"]["scans_published"], time.monotonic()
                time.sleep(a.seconds)
                n1, t1 = c.status()["counters"]["scans_published"], time.monotonic()
                p1 = page.evaluate("window.viewer.previews")
                f1 = d.frame_previews.published
                lat = np.array(page.evaluate("window.lat"), float)
                stages = np.array(page.evaluate("window.stages"), float).reshape(-1, 6)
                pv = np.array(page.evaluate("window.pv"), float).reshape(-1, 2)
                la1 = os.getloadavg()[0]
                c.stop()
                r1_box["r"] = (n1 - n0) / (t1 - t0)
            r1 = r1_box["r"]
            drop = 100 * (r1 - r0) / r0
            print(f"daemon cloud rate, viewer + 1 browser:  {r1:6.2f} clouds/s ({drop:+.1f} %)")
            print(f"previews published by the daemon:       {(f1 - f0 + n1 - n0) / (t1 - t0):6.2f} /s "
                  "(frame previews + one scan preview per scan)")
            print(f"camera preview drawn by the page:       {(p1 - p0) / (t1 - t0):6.2f} previews/s "
                  f"(scan previews + frame previews, preview_every {d.params['preview_every']})")
            if len(lat):
                print(f"cloud refresh latency (publish -> drawn, {len(lat)} clouds, sampled every 2 ms): "
                      f"p50 {np.median(lat):.0f} ms, p95 {np.percentile(lat, 95):.0f} ms, "
                      f"max {lat.max():.0f} ms")
            if len(stages):
                names = ("daemon publish -> viewer decoded", "viewer decoded -> packed",
                         "packed -> page received (asyncio + WebSocket)", "page: parse packet",
                         "page: GL upload + colours", "page: render (gl.finish)")
                for name, col in zip(names, stages.T, strict=True):
                    print(f"  {name:46s} p50 {np.median(col):7.1f} ms, p95 {np.percentile(col, 95):7.1f} ms")
            for flag, what in ((0, "scan previews (camera + 5 decode maps)"),
                               (1, "frame previews (camera only)")):
                sel = pv[pv[:, 0] == flag, 1]
                if len(sel):
                    print(f"  page: draw {what:38s} {len(sel) / (t1 - t0):5.2f} /s sampled, "
                          f"p50 {np.median(sel):6.1f} ms, "
                          f"p95 {np.percentile(sel, 95):6.1f} ms")
            print(f"load average during the viewer run: {la0:.2f} -> {la1:.2f}")
            print(f"clouds the page skipped (newest-only): {max(0, n1 - n0 - len(lat))} of {n1 - n0}")
            b.close()
    finally:
        d.stop()


if __name__ == "__main__":
    main()
