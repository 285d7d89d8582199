"""Viewer figures: camera preview rate and cloud refresh latency in a real browser, and the
daemon's cloud rate with and without the viewer attached.

The unit is the tests' fake (tests.daemon_fakes.FakeDevice): full-size 1280x800 frames, an
18-frame sequence at ``--fps`` frames/s, and a processor that makes a ``--points`` cloud and
full-size decode maps without reconstructing (so the figures are the viewer's path, not the
reconstruction's).  The daemon runs in this process on ipc:// endpoints; the viewer reaches it
only through them; the page is Debian's headless chromium (Playwright), software rendering.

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

_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _cpu_s(stat_path: str) -> float:
    """utime + stime (s) of a /proc stat file (0 when it is gone)."""
    try:
        with open(stat_path) as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _TICK
    except (OSError, IndexError, ValueError):
        return 0.0


def cpu_snapshot() -> dict[str, float]:
    """CPU seconds so far of this process's threads (by thread name) and of chromium's
    processes (by --type), for the breakdown the bench prints."""
    import threading

    out: dict[str, float] = {}
    names = {t.native_id: t.name for t in threading.enumerate()}
    for tid in os.listdir("/proc/self/task"):
        name = names.get(int(tid), "python (other threads)")
        name = name.rstrip("0123456789").rstrip("-_") if name.startswith("viewer-request") else name
        out[f"py:{name}"] = out.get(f"py:{name}", 0.0) + _cpu_s(f"/proc/self/task/{tid}/stat")
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").split()  # chromium rewrites its children's
        except OSError:
            continue
        if not cmd or (not cmd[0].endswith(b"chromium") and b"/chromium/" not in cmd[0]):
            continue
        kind = next((c.split(b"=", 1)[1].decode() for c in cmd if c.startswith(b"--type=")), "browser")
        if kind == "utility":
            kind += ":" + next((c.split(b"=", 1)[1].decode().rsplit(".", 1)[-1] for c in cmd
                                if c.startswith(b"--utility-sub-type=")), "")
        out[f"chromium:{kind}"] = out.get(f"chromium:{kind}", 0.0) + _cpu_s(f"/proc/{pid}/stat")
    return out


def print_cpu(before: dict[str, float], after: dict[str, float], seconds: float) -> None:
    """Per thread / process CPU use between two snapshots, in % of one core."""
    rows = sorted(((after[k] - before.get(k, 0.0), k) for k in after), reverse=True)
    total = sum(d for d, _ in rows)
    print(f"CPU use during the run ({total / seconds * 100:.0f} % of one core in all):")
    for d, k in rows:
        if d / seconds >= 0.005:
            print(f"  {k:40s} {d / seconds * 100:5.1f} %")


def daemon_rate(d: Daemon, seconds: float) -> float:
    """Clouds/s the daemon publishes while continuous (counted from status, after 2 s warm-up)."""
    with ScannerClient(d.control_endpoint) as c:
        c.start_continuous(rate_hz=0, lease_s=3600)  # the run outlasts the default 10 s lease
        time.sleep(2.0)
        n0, t0, cpu0 = c.status()["counters"]["scans_published"], time.monotonic(), cpu_snapshot()
        time.sleep(seconds)
        n1, t1, cpu1 = c.status()["counters"]["scans_published"], time.monotonic(), cpu_snapshot()
        c.stop()
        time.sleep(0.5)
    print_cpu(cpu0, cpu1, t1 - t0)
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
            r1_box = {}
            with ScannerClient(d.control_endpoint) as c:
                c.start_continuous(rate_hz=0, lease_s=3600)  # the run outlasts the default 10 s lease
                time.sleep(2.0)
                p0, m0 = page.evaluate("[window.viewer.previews, window.viewer.maps]")
                f0 = d.frame_previews.published
                page.evaluate("window.viewer.cloudLog.length = 0; window.viewer.previewLog.length = 0")
                la0 = os.getloadavg()[0]
                cpu0 = cpu_snapshot()
                n0, t0 = c.status()["counters"]["scans_published"], time.monotonic()
                time.sleep(a.seconds)
                n1, t1 = c.status()["counters"]["scans_published"], time.monotonic()
                p1, m1 = page.evaluate("[window.viewer.previews, window.viewer.maps]")
                f1 = d.frame_previews.published
                # the page's own log of what it drew (no polling: a 2 ms poll costs the page CPU)
                clouds = page.evaluate("window.viewer.cloudLog")
                lat = np.array([c["drawn_ms"] - c["published_us"] / 1000 for c in clouds], float)
                stages = np.array([[c["received_us"] / 1000 - c["published_us"] / 1000,
                                    c["packed_us"] / 1000 - c["received_us"] / 1000,
                                    c["recv_ms"] - c["packed_us"] / 1000, c["parse_ms"], c["upload_ms"],
                                    c["render_ms"]] for c in clouds], float).reshape(-1, 6)
                pvs = page.evaluate("window.viewer.previewLog")
                pv = np.array([[p["frame_preview"], p["draw_ms"]] for p in pvs], float).reshape(-1, 2)
                pv_lat = np.array([p["drawn_ms"] - p["published_us"] / 1000 for p in pvs], float)
                la1 = os.getloadavg()[0]
                cpu1 = cpu_snapshot()
                c.stop()
                r1_box["r"] = (n1 - n0) / (t1 - t0)
            r1 = r1_box["r"]
            drop = 100 * (r1 - r0) / r0
            print(f"daemon cloud rate, viewer + 1 browser:  {r1:6.2f} clouds/s ({drop:+.1f} %)")
            print(f"previews published by the daemon:       {(f1 - f0 + n1 - n0) / (t1 - t0):6.2f} /s "
                  "(frame previews + one scan preview per scan)")
            print(f"camera preview drawn by the page:       {(p1 - p0) / (t1 - t0):6.2f} previews/s "
                  f"(scan previews + frame previews, preview_every {d.params['preview_every']})")
            print(f"decode maps drawn by the page:          {(m1 - m0) / (t1 - t0):6.2f} /s "
                  "(at most 1 per scan, at most 2 /s)")
            if len(pv_lat):
                print(f"camera preview latency (publish -> drawn, {len(pv_lat)} previews): "
                      f"p50 {np.median(pv_lat):.0f} ms, p95 {np.percentile(pv_lat, 95):.0f} ms")
            if len(lat):
                print(f"cloud refresh latency (publish -> drawn, {len(lat)} clouds): "
                      f"p50 {np.median(lat):.0f} ms, p95 {np.percentile(lat, 95):.0f} ms, "
                      f"max {lat.max():.0f} ms")
            if len(stages):
                names = ("daemon publish -> viewer decoded", "viewer decoded -> packed",
                         "packed -> page received (asyncio + WebSocket)", "page: parse packet",
                         "page: centre + colours", "page: render (2-D canvas)")
                for name, col in zip(names, stages.T, strict=True):
                    print(f"  {name:46s} p50 {np.median(col):7.1f} ms, p95 {np.percentile(col, 95):7.1f} ms")
            for flag, what in ((0, "scan previews (camera)"),
                               (1, "frame previews (camera only)")):
                sel = pv[pv[:, 0] == flag, 1]
                if len(sel):
                    print(f"  page: draw {what:38s} {len(sel) / (t1 - t0):5.2f} /s, "
                          f"p50 {np.median(sel):6.1f} ms, "
                          f"p95 {np.percentile(sel, 95):6.1f} ms")
            print(f"load average during the viewer run: {la0:.2f} -> {la1:.2f}")
            print_cpu(cpu0, cpu1, t1 - t0)
            print(f"clouds the page skipped (newest-only): {max(0, n1 - n0 - len(lat))} of {n1 - n0}")
            b.close()
    finally:
        d.stop()


if __name__ == "__main__":
    main()
