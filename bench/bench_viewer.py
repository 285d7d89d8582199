"""Viewer figures: camera preview rate and cloud refresh latency in a real browser, and the
daemon's cloud rate with and without the viewer attached.

The unit is the tests' fake (tests.daemon_fakes.FakeDevice): full-size 1280x800 frames, an
18-frame sequence at ``--fps`` frames/s, and a processor that makes a ``--points`` cloud and
full-size decode maps without reconstructing (so the figures are the viewer's path, not the
reconstruction's).  The daemon runs in this process on ipc:// endpoints; the viewer reaches it
only through them, in this process too (as ``scanner viewer --device`` runs) or, with
``--viewer-process``, in a process of its own (as ``scanner viewer --daemon`` runs).  The page
is Debian's headless chromium, software-rendered, driven over the DevTools protocol with
nothing but ``Runtime.evaluate`` (Playwright, which the tests use, has the browser copy every
WebSocket frame to it as base64: measured 9 % of a core in the browser process, plus its
driver's; ``--playwright`` measures that way).  The browser runs in a session of its own, as
a user's browser does (``--browser-session bench`` puts it in the bench's: where the kernel
shares CPU between sessions (autogroup), it then takes its CPU from the daemon's share).

The daemon's rate without the viewer is measured before and after each viewer run
(``--cycles`` of them, alternating), and the drop is the mean with against the mean without
(the machine's load drifts).  Cloud refresh latency = the page's
clock when it has drawn a cloud minus the daemon's ``published_us`` of it (same host clock);
camera preview rate = camera previews drawn by the page per second (from the page's own log,
``window.viewer.previewLog``).  Run: ``python bench/bench_viewer.py [--seconds 20] [--fps 120]
[--points 200000] [--cycles 3] [--viewer-process] [--browser-session own|bench] [--playwright]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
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


def _descendants(root: int) -> list[int]:
    """The processes below ``root`` (children, theirs, ...), from /proc/*/stat's parent ids."""
    children: dict[int, list[int]] = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(pid))
    out, todo = [], list(children.get(root, []))
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(children.get(pid, []))
    return out


def cpu_snapshot(viewer_pid: int | None = None) -> dict[str, float]:
    """CPU seconds so far of this process's threads (by thread name), of the viewer's process
    (``viewer_pid``, when it has one), of chromium's processes (by --type) and of Playwright's
    driver, for the breakdown the bench prints: those this bench started (a shared machine
    runs other jobs' browsers too)."""
    import threading

    out: dict[str, float] = {}
    if viewer_pid is not None:
        out["viewer process"] = _cpu_s(f"/proc/{viewer_pid}/stat")
    names = {t.native_id: t.name for t in threading.enumerate()}
    for tid in os.listdir("/proc/self/task"):
        name = names.get(int(tid))
        if name is None:  # a thread Python did not start: libzmq's I/O threads, the main thread
            try:
                with open(f"/proc/self/task/{tid}/comm") as f:
                    name = "native " + f.read().strip()
            except OSError:
                name = "native"
            name = "native zmq I/O" if "ZMQ" in name else name
        name = name.rstrip("0123456789").rstrip("-_") if name.startswith("viewer-request") else name
        out[f"py:{name}"] = out.get(f"py:{name}", 0.0) + _cpu_s(f"/proc/self/task/{tid}/stat")
    for pid in _descendants(os.getpid()):  # this bench's browsers only, not another job's
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").split()  # chromium rewrites its children's
        except OSError:
            continue
        if cmd and cmd[0].endswith(b"node") and any(b"playwright" in c for c in cmd):
            out["playwright driver"] = out.get("playwright driver", 0.0) + _cpu_s(f"/proc/{pid}/stat")
            continue
        if not cmd or (not cmd[0].endswith(b"chromium") and b"/chromium/" not in cmd[0]):
            continue
        kind = next((c.split(b"=", 1)[1].decode() for c in cmd if c.startswith(b"--type=")), "browser")
        if kind == "utility":
            kind += ":" + next((c.split(b"=", 1)[1].decode().rsplit(".", 1)[-1] for c in cmd
                                if c.startswith(b"--utility-sub-type=")), "")
        out[f"chromium:{kind}"] = out.get(f"chromium:{kind}", 0.0) + _cpu_s(f"/proc/{pid}/stat")
    return out


def group(key: str) -> str:
    """Which of daemon / viewer / chromium / other a cpu_snapshot key belongs to."""
    if key.startswith(("py:daemon-", "py:stream-publisher")):
        return "daemon"
    if key.startswith(("py:viewer-", "viewer process")):
        return "viewer"
    if key.startswith("chromium:"):
        return "chromium"
    return "other"


def cpu_delta(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    return {k: after[k] - before.get(k, 0.0) for k in after}


def group_delta(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    out = {"daemon": 0.0, "viewer": 0.0, "chromium": 0.0, "other": 0.0}
    for k, d in cpu_delta(before, after).items():
        out[group(k)] += d
    return out


def sample_cpu(seconds: float, viewer_pid: int | None = None) -> tuple[dict[str, float], dict[str, float],
                                                                       list[dict[str, float]]]:
    """Sleep ``seconds`` while taking a CPU snapshot every second: (first, last, per-second
    group use in % of a core)."""
    first = prev = cpu_snapshot(viewer_pid)
    t_prev, end, series = time.monotonic(), time.monotonic() + seconds, []
    while (left := end - time.monotonic()) > 0:
        time.sleep(min(1.0, left))
        cur, t = cpu_snapshot(viewer_pid), time.monotonic()
        series.append({k: 100 * v / (t - t_prev) for k, v in group_delta(prev, cur).items()})
        prev, t_prev = cur, t
    return first, prev, series


def print_cpu(delta: dict[str, float], seconds: float, scans: int, series: list[dict[str, float]],
              off_daemon: dict[str, float] | None = None) -> None:
    """Per process / thread CPU use (% of one core, and ms of CPU per published cloud), grouped
    into daemon, viewer, chromium and the rest, with the spread of the per-second samples;
    ``off_daemon``: the daemon threads' ms of CPU per cloud in the runs without the viewer."""
    total = sum(delta.values())
    print(f"CPU use during the viewer runs ({total / seconds * 100:.0f} % of one core in all; "
          f"{seconds:.0f} s, {scans} clouds):")
    for g in ("daemon", "viewer", "chromium", "other"):
        rows = sorted(((d, k) for k, d in delta.items() if group(k) == g), reverse=True)
        gs = sum(d for d, _ in rows)
        per_s = [x[g] for x in series]
        spread = (f"; per second {min(per_s):.0f} / {np.median(per_s):.0f} / {max(per_s):.0f} % "
                  "min / median / max") if per_s else ""
        extra = ""
        if g == "daemon" and off_daemon is not None and scans:
            off_total = sum(off_daemon.values())
            more = 1e3 * gs / scans - off_total
            extra = (f"; without the viewer {off_total:.1f} ms/cloud, so the viewer's "
                     f"subscription costs the daemon {more:+.1f} ms/cloud")
        print(f"  {g:9s} {gs / seconds * 100:5.1f} % of a core, {1e3 * gs / max(scans, 1):6.1f} ms/cloud"
              f"{spread}{extra}")
        for d, k in rows:
            if d / seconds >= 0.002:
                was = (f" (without the viewer {off_daemon.get(k, 0.0):5.1f})"
                       if g == "daemon" and off_daemon is not None else "")
                print(f"    {k:40s} {d / seconds * 100:5.1f} %  {1e3 * d / max(scans, 1):6.1f} ms/cloud{was}")


def _autogroup() -> str:
    """Whether the kernel groups processes by session for CPU fairness ("on", "off", "unknown")."""
    try:
        with open("/proc/sys/kernel/sched_autogroup_enabled") as f:
            return "on" if f.read().strip() == "1" else "off"
    except OSError:
        return "unknown"


def stage_ms(d: Daemon, n: int) -> str:
    """The daemon's capture and processing times (ms, p50) of its last ``n`` scans."""
    cap, proc = list(d.counters.capture_ms)[-n:], list(d.counters.process_ms)[-n:]
    if not cap or not proc:
        return "no scans"
    return f"capture p50 {np.median(cap):.0f} ms, processing p50 {np.median(proc):.0f} ms per scan"


def daemon_rate(d: Daemon, seconds: float) -> tuple[float, dict[str, float], tuple[float, float]]:
    """(clouds/s the daemon publishes while continuous, counted from status after 2 s warm-up;
    CPU ms per cloud of each of the daemon's threads; load average at start and end)."""
    with ScannerClient(d.control_endpoint) as c:
        c.start_continuous(rate_hz=0, lease_s=3600)  # the run outlasts the default 10 s lease
        time.sleep(2.0)
        la0 = os.getloadavg()[0]
        n0, t0, cpu0 = c.status()["counters"]["scans_published"], time.monotonic(), cpu_snapshot()
        time.sleep(seconds)
        n1, t1, cpu1 = c.status()["counters"]["scans_published"], time.monotonic(), cpu_snapshot()
        la1 = os.getloadavg()[0]
        c.stop()
        time.sleep(0.5)
    per_thread = {k: 1e3 * x / max(1, n1 - n0) for k, x in cpu_delta(cpu0, cpu1).items()
                  if group(k) == "daemon"}
    busy = group_delta(cpu0, cpu1)["daemon"]
    print(f"  (load {la0:.2f} -> {la1:.2f}; {stage_ms(d, n1 - n0)}; daemon threads "
          f"{100 * busy / (t1 - t0):.0f} % of a core, {sum(per_thread.values()):.1f} ms/cloud)")
    return (n1 - n0) / (t1 - t0), per_thread, (la0, la1)


class Cdp:
    """The page in a plain headless chromium, read over the DevTools protocol (``Runtime.evaluate`` only)."""

    def __init__(self, url: str, profile: str, nice: int = 0, extra: list[str] | None = None,
                 own_session: bool = True) -> None:
        import subprocess

        # own_session: the browser in a session of its own, as a user's browser is (started from
        # the desktop, not by the daemon); where the kernel groups processes by session for CPU
        # fairness (autogroup), a browser in the bench's session takes its CPU from the daemon's
        # group share instead of competing as a process of its own
        self.proc = subprocess.Popen([CHROMIUM, *CHROMIUM_ARGS, *(extra or []), f"--user-data-dir={profile}",
                                      "--window-size=1400,1300", "--remote-debugging-port=0", url],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     preexec_fn=(lambda: os.nice(nice)) if nice else None,
                                     start_new_session=own_session,
                                     # chromium's own temp folder (org.chromium.Chromium.*) inside
                                     # the profile, which the bench removes: a terminated browser
                                     # leaves it behind
                                     env={**os.environ, "TMPDIR": profile})
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            if line.startswith(b"DevTools listening on "):
                self.port = int(line.split(b":")[2].split(b"/")[0])
                break
        else:
            raise RuntimeError("chromium gave no DevTools address")
        self._ws_url: str | None = None
        self._id = 0

    def evaluate(self, expression: str, timeout_s: float = 30.0) -> object:
        import asyncio

        import aiohttp

        async def run() -> object:
            async with aiohttp.ClientSession() as http:
                if self._ws_url is None:
                    async with http.get(f"http://127.0.0.1:{self.port}/json/list") as r:
                        pages = [t for t in await r.json() if t.get("type") == "page"]
                    self._ws_url = pages[0]["webSocketDebuggerUrl"]
                async with http.ws_connect(self._ws_url, max_msg_size=0) as ws:
                    self._id += 1
                    await ws.send_json({"id": self._id, "method": "Runtime.evaluate", "params": {
                        "expression": expression, "returnByValue": True, "awaitPromise": True}})
                    async for msg in ws:
                        m = msg.json()
                        if m.get("id") == self._id:
                            res = m["result"]
                            if "exceptionDetails" in res:
                                raise RuntimeError(str(res["exceptionDetails"])[:300])
                            return res["result"].get("value")
            raise RuntimeError("DevTools connection closed")

        return asyncio.run(asyncio.wait_for(run(), timeout_s))

    def wait_for(self, expression: str, timeout_s: float = 30.0) -> None:
        end = time.monotonic() + timeout_s
        while not self.evaluate(f"!!({expression})"):
            if time.monotonic() > end:
                raise TimeoutError(expression)
            time.sleep(0.2)

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


class PlaywrightPage:
    """The same page in Playwright's chromium (what the tests use; instrumented)."""

    def __init__(self, url: str) -> None:
        from playwright.sync_api import sync_playwright

        self._pw = sync_playwright().start()
        self._browser = self._pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        self._page = self._browser.new_page(viewport={"width": 1400, "height": 1300}, bypass_csp=True)
        self._page.goto(url)

    def evaluate(self, expression: str) -> object:
        return self._page.evaluate(expression)

    def wait_for(self, expression: str, timeout_s: float = 30.0) -> None:
        self._page.wait_for_function(expression, timeout=timeout_s * 1000)

    def close(self) -> None:
        self._browser.close()
        self._pw.stop()


def _serve_viewer(control: str, stream: str, conn: object) -> None:
    """(child process) a viewer for the daemon at control/stream; its URL goes back on conn.
    In a session of its own, as ``scanner viewer --daemon`` started from a terminal is (not the
    daemon's, a service's), for the reason :class:`Cdp` gives."""
    os.setsid()
    v = ViewerServer(control, stream, port=0).start()
    conn.send(v.url)  # type: ignore[attr-defined]
    conn.recv()  # type: ignore[attr-defined]  # told to stop
    v.stop()


class ViewerProcess:
    """:class:`ViewerServer` in a process of its own (``scanner viewer --daemon``)."""

    def __init__(self, control: str, stream: str) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve_viewer, args=(control, stream, child), daemon=True)
        self.proc.start()
        self.url = self._conn.recv()

    def stop(self) -> None:
        self._conn.send("stop")
        self.proc.join(10)


def viewer_run(d: Daemon, a: argparse.Namespace, tmp: str) -> dict[str, object]:
    """One run with the viewer and a browser attached: the daemon's rate and what the page drew."""
    import json

    vp = ViewerProcess(d.control_endpoint, d.stream_endpoint) if a.viewer_process else None
    v = None if vp else ViewerServer(d.control_endpoint, d.stream_endpoint, port=0).start()
    url = vp.url if vp else v.url  # type: ignore[union-attr]
    page = PlaywrightPage(url) if a.playwright else Cdp(url, tempfile.mkdtemp(prefix="profile-", dir=tmp),
                                                             a.browser_nice, a.chromium_flag,
                                                             a.browser_session == "own")
    try:
        page.wait_for("window.viewer && window.viewer.streamReady", 30)
        with ScannerClient(d.control_endpoint) as c:
            c.start_continuous(rate_hz=0, lease_s=3600)  # the run outlasts the default 10 s lease
            time.sleep(2.0)
            f0 = d.frame_previews.published
            la0 = os.getloadavg()[0]
            bcpu0 = dict(getattr(v.bridge, "cpu_s", {})) if v else {}
            n0, t0, w0 = c.status()["counters"]["scans_published"], time.monotonic(), time.time() * 1e3
            cpu0, cpu1, series = sample_cpu(a.seconds, vp.proc.pid if vp else None)
            n1, t1, w1 = c.status()["counters"]["scans_published"], time.monotonic(), time.time() * 1e3
            bcpu = {k: x - bcpu0.get(k, 0.0) for k, x in getattr(v.bridge, "cpu_s", {}).items()} if v else {}
            la1 = os.getloadavg()[0]
            f1 = d.frame_previews.published
            stages = stage_ms(d, n1 - n0)
            c.stop()
        # the page's own log of what it drew (no polling: a 2 ms poll costs the page CPU)
        logs = page.evaluate("JSON.stringify([window.viewer.cloudLog, window.viewer.previewLog, "
                             "window.viewer.mapsLog])")
    finally:
        page.close()
        if vp:
            vp.stop()
        elif v:
            v.stop()
        time.sleep(0.5)
    clouds, pvs, maps = ([e for e in log if w0 <= e["drawn_ms"] <= w1] for log in json.loads(str(logs)))
    return {"rate": (n1 - n0) / (t1 - t0), "seconds": t1 - t0, "scans": n1 - n0,
            "published": f1 - f0 + n1 - n0, "clouds": clouds, "previews": pvs, "maps": maps,
            "load": (la0, la1), "cpu": (cpu0, cpu1), "stages": stages, "series": series, "bridge_cpu": bcpu}


def report(d: Daemon, a: argparse.Namespace, offs: list[float], ons: list[float],
           runs: list[dict[str, object]], off_ms: list[dict[str, float]],
           off_loads: list[tuple[float, float]]) -> None:
    """The figures of all runs together."""
    dt = sum(float(r["seconds"]) for r in runs)  # type: ignore[arg-type]
    clouds = [e for r in runs for e in r["clouds"]]  # type: ignore[attr-defined]
    pvs = [e for r in runs for e in r["previews"]]  # type: ignore[attr-defined]
    maps = [e for r in runs for e in r["maps"]]  # type: ignore[attr-defined]
    off, on = float(np.mean(offs)), float(np.mean(ons))
    print(f"daemon cloud rate: no viewer {off:.2f} clouds/s (runs {', '.join(f'{x:.2f}' for x in offs)}), "
          f"viewer + 1 browser {on:.2f} clouds/s (runs {', '.join(f'{x:.2f}' for x in ons)}): "
          f"{100 * (on - off) / off:+.1f} %")
    # per cycle: the viewer run against the mean of the runs without it just before and after
    drops = [100 * (ons[i] / ((offs[i] + offs[i + 1]) / 2) - 1) for i in range(len(ons))]
    for i, x in enumerate(drops):
        lo, hi = runs[i]["load"]  # type: ignore[misc]
        la_lo, la_hi = min(off_loads[i][0], lo), max(off_loads[i + 1][1], hi)
        print(f"  cycle {i + 1}: {offs[i]:.2f} / {ons[i]:.2f} / {offs[i + 1]:.2f} clouds/s (before / with / "
              f"after): {x:+.1f} %, load {la_lo:.2f} .. {la_hi:.2f}")
    print(f"rate change with the viewer, per cycle: median {np.median(drops):+.1f} %, "
          f"spread {min(drops):+.1f} .. {max(drops):+.1f} % ({len(drops)} cycles)")
    print(f"previews published by the daemon:       {sum(r['published'] for r in runs) / dt:6.2f} /s "  # type: ignore[misc]
          "(frame previews + one scan preview per scan)")
    print(f"camera preview drawn by the page:       {len(pvs) / dt:6.2f} /s "
          f"(scan previews + frame previews, preview_every {d.params['preview_every']})")
    print(f"decode maps drawn by the page:          {len(maps) / dt:6.2f} /s (at most one per 0.5 s)")
    lat = np.array([e["drawn_ms"] - e["published_us"] / 1000 for e in clouds], float)
    pv_lat = np.array([e["drawn_ms"] - e["published_us"] / 1000 for e in pvs], float)
    if len(pv_lat):
        print(f"camera preview latency (publish -> drawn, {len(pv_lat)} previews): "
              f"p50 {np.median(pv_lat):.0f} ms, p95 {np.percentile(pv_lat, 95):.0f} ms")
    if len(lat):
        print(f"cloud refresh latency (publish -> drawn, {len(lat)} clouds): "
              f"p50 {np.median(lat):.0f} ms, p95 {np.percentile(lat, 95):.0f} ms, max {lat.max():.0f} ms")
        stages = np.array([[e["received_us"] / 1000 - e["published_us"] / 1000,
                            e["packed_us"] / 1000 - e["received_us"] / 1000,
                            e["recv_ms"] - e["packed_us"] / 1000, e["parse_ms"], e["upload_ms"],
                            e["render_ms"]] for e in clouds], float)
        names = ("daemon publish -> viewer decoded", "viewer decoded -> packed",
                 "packed -> page received (asyncio + WebSocket)", "page: parse packet",
                 "page: centre + colours", "page: render (2-D canvas)")
        for name, col in zip(names, stages.T, strict=True):
            print(f"  {name:46s} p50 {np.median(col):7.1f} ms, p95 {np.percentile(col, 95):7.1f} ms")
    for flag, what in ((False, "scan previews (camera)"), (True, "frame previews (camera)")):
        sel = np.array([e["draw_ms"] for e in pvs if e["frame_preview"] == flag], float)
        if len(sel):
            print(f"  page: draw {what:38s} {len(sel) / dt:5.2f} /s, p50 {np.median(sel):6.1f} ms, "
                  f"p95 {np.percentile(sel, 95):6.1f} ms")
    sel = np.array([e["draw_ms"] for e in maps], float)
    if len(sel):
        print(f"  page: draw {'decode maps':38s} {len(sel) / dt:5.2f} /s, p50 {np.median(sel):6.1f} ms, "
              f"p95 {np.percentile(sel, 95):6.1f} ms")
    loads = [x for r in runs for x in r["load"]]  # type: ignore[attr-defined]
    print(f"load average during the viewer runs: {min(loads):.2f} .. {max(loads):.2f}")
    delta: dict[str, float] = {}
    for r in runs:  # CPU of all viewer runs together
        b, e = r["cpu"]  # type: ignore[misc]
        for k, x in cpu_delta(b, e).items():
            delta[k] = delta.get(k, 0.0) + x
    scans = sum(int(r["scans"]) for r in runs)  # type: ignore[call-overload]
    print_cpu(delta, dt, scans, [x for r in runs for x in r["series"]],  # type: ignore[attr-defined]
              {k: float(np.mean([m.get(k, 0.0) for m in off_ms])) for k in {k for m in off_ms for k in m}})
    bcpu: dict[str, float] = {}
    for r in runs:
        for k, x in r["bridge_cpu"].items():  # type: ignore[attr-defined]
            bcpu[k] = bcpu.get(k, 0.0) + x
    if bcpu:
        print("  viewer stream thread by step (% of a core): " + ", ".join(
            f"{k} {100 * x / dt:.1f}" for k, x in bcpu.items()) + " (decode: stream messages; cloud / "
            "preview / maps: packing for the page); the rest of viewer-stream is receiving")
    print(f"clouds the page skipped (newest-only): {max(0, scans - len(lat))} of {scans}")


def bench(d: Daemon, a: argparse.Namespace, tmp: str) -> None:
    """The alternating runs without and with the viewer, then their report."""
    print(f"load average {os.getloadavg()[0]:.2f} (2-core machine shared with other jobs)")
    if a.preview_every is not None:
        d.params["preview_every"] = a.preview_every
    print(f"fake unit: 1280x800, 18 frames/scan at {a.fps:g} fps (max {a.fps / 18:.2f} scans/s), "
          f"{a.points} points/cloud, {a.seconds:g} s per run after 2 s warm-up; viewer "
          f"{'in its own process' if a.viewer_process else 'in the daemon process'}, page driven by "
          f"{'Playwright' if a.playwright else 'DevTools Runtime.evaluate'}"
          + (f", chromium at nice {a.browser_nice}" if a.browser_nice else "")
          + f"; chromium in {'a session of its own' if a.browser_session == 'own' else 'the bench session'}"
          + f" (autogroup {_autogroup()})")
    time.sleep(1.0)
    offs: list[float] = []
    ons: list[float] = []
    runs: list[dict[str, object]] = []
    off_ms: list[dict[str, float]] = []
    off_loads: list[tuple[float, float]] = []

    def off_run() -> float:
        rate, ms, loads = daemon_rate(d, a.seconds)
        off_ms.append(ms)
        off_loads.append(loads)
        return rate

    for cycle in range(a.cycles):
        offs.append(off_run())
        print(f"[{cycle + 1}/{a.cycles}] daemon cloud rate, no viewer:  {offs[-1]:6.2f} clouds/s")
        runs.append(viewer_run(d, a, tmp))
        ons.append(float(runs[-1]["rate"]))  # type: ignore[arg-type]
        lo, hi = runs[-1]["load"]  # type: ignore[misc]
        print(f"[{cycle + 1}/{a.cycles}] daemon cloud rate, viewer + 1 browser: {ons[-1]:6.2f} clouds/s "
              f"(load {lo:.2f} -> {hi:.2f}; {runs[-1]['stages']})")
    offs.append(off_run())
    print(f"[end] daemon cloud rate, no viewer:  {offs[-1]:6.2f} clouds/s")
    report(d, a, offs, ons, runs, off_ms, off_loads)

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--cycles", type=int, default=1,
                    help="runs without and with the viewer, alternating (one more without at the end)")
    ap.add_argument("--fps", type=float, default=120.0, help="sensor frame rate (frames/s)")
    ap.add_argument("--points", type=int, default=200_000, help="points per cloud")
    ap.add_argument("--preview-every", type=int, default=None,
                    help="the daemon's preview_every (default its own, 6; 0: one preview per scan)")
    ap.add_argument("--viewer-process", action="store_true",
                    help="run the viewer in its own process (as 'scanner viewer --daemon')")
    ap.add_argument("--playwright", action="store_true", help="drive the page with Playwright")
    ap.add_argument("--browser-session", choices=("own", "bench"), default="own",
                    help="chromium in a session of its own (as a user's browser; default) or in the "
                         "bench's (where autogroup is on, it then shares the daemon's CPU share)")
    ap.add_argument("--browser-nice", type=int, default=0,
                    help="run chromium at this niceness (a browser on the daemon's host below the daemon)")
    ap.add_argument("--chromium-flag", action="append", default=[],
                    help="a further chromium command-line flag (repeatable; DevTools page only)")
    a = ap.parse_args()

    # the daemon's ipc endpoints and the browser profiles; removed at the end, whatever happens
    tmp = tempfile.mkdtemp(prefix="bench-viewer-")
    try:
        dev = FakeDevice(size=(1280, 800), fps=a.fps)
        d = Daemon(ipc_config(tmp), opener=dev.opener, processor=dome_processor(a.points)).start()
        try:
            bench(d, a, tmp)
        finally:
            d.stop()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
