"""Daemon end to end: continuous scanning, latency, rate, CPU and memory (soak).

    PYTHONPATH=. .venv/bin/python bench/bench_daemon.py --device 'replay://DIR?rate=120' \
        [--duration 60] [--warmup 10] [--rate 0]
    PYTHONPATH=. .venv/bin/python bench/bench_daemon.py --make-capture DIR --frames 14 [--scene fullframe]
    PYTHONPATH=. .venv/bin/python bench/bench_daemon.py --device 'sim://?scene=head' --duration 600

Starts ``scanner daemon`` as a separate process on ipc endpoints, subscribes with
ScannerClient, scans continuously and prints: clouds/s, scan ids lost or duplicated at the
client, latency from the capture's last frame (``capture_end_us``) to the cloud decoded at the
client (p50/p95/p99/max, ms), the daemon's CPU use (% of one core, and of the machine), and
its resident memory after warm-up and at the end (growth %, acceptance <= 5 %); from the
clouds' headers, the daemon's reconstruction stages (p50 ms), its processing outside them, and
the interval between consecutive captures' ends (the pipeline's period: with processing shorter
than the capture, the capture's own duration).

``MALLOC_MMAP_THRESHOLD_=131072`` in the environment runs the daemon as before
daemon.memory.HeapKeeper (every large array its own mapping, also while scanning), for an A/B.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

from scanner.client import ScannerClient
from scanner.stream import CloudMessage, now_us


def make_capture(out: str, frames: int, seed: int = 1, scene: str = "head") -> None:
    """Render a capture with a ``frames``-frame pattern set (14: 4-step + 7+1 Gray + w/b):
    ``scene`` ``head`` (the synthetic head at 350 mm, ~17 % of the pixels valid) or
    ``fullframe`` (a 2 x 2 m plane at 350 mm under a projector that floods the whole view,
    auto-exposure: ~100 % valid, as bench_reconstruct's ``--scene fullframe``)."""
    from hil_sim.render import simulate_capture, write_sim_capture
    from scanner.patterns import PatternSet

    steps = {14: 4, 18: 8}.get(frames)
    if steps is None:
        raise SystemExit("--frames must be 14 or 18")
    if scene == "fullframe":
        from hil_sim.rig import rig_from_params

        res = simulate_capture("plane", 350.0, seed=seed, pattern_set=PatternSet(steps=steps),
                               rig=rig_from_params({"proj_focal": "760"}), auto_exposure=True,
                               width_mm=2000.0, height_mm=2000.0)
    else:
        res = simulate_capture("head", 350.0, seed=seed, pattern_set=PatternSet(steps=steps))
    write_sim_capture(out, res, overwrite=True)
    print(f"wrote {out}: {len(res.capture.sequence)} frames, scene {scene}")


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--device", help="device URL for the daemon")
    ap.add_argument("--duration", type=float, default=30.0, help="measured seconds after warm-up")
    ap.add_argument("--warmup", type=float, default=10.0,
                    help="seconds from the first cloud before measuring (caches, allocator)")
    ap.add_argument("--rate", type=float, default=0.0, help="continuous rate in Hz (0 = device speed)")
    ap.add_argument("--make-capture", help="render a capture folder here and exit")
    ap.add_argument("--frames", type=int, default=14)
    ap.add_argument("--scene", choices=("head", "fullframe"), default="head",
                    help="scene of --make-capture (fullframe: a plane filling the frame, ~100 %% valid)")
    a = ap.parse_args()
    if a.make_capture:
        make_capture(a.make_capture, a.frames, scene=a.scene)
        return
    if not a.device:
        raise SystemExit("--device is required")
    tmp = tempfile.mkdtemp(prefix="bench-daemon-")
    ctl, stream = f"ipc://{tmp}/control", f"ipc://{tmp}/stream"
    env = dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", "."))
    proc = subprocess.Popen([sys.executable, "-m", "scanner.cli", "daemon", "--device", a.device,
                             "--control", ctl, "--stream", stream, "--log-format", "json"],
                            env=env, stderr=open(Path(tmp) / "daemon.log", "w"))  # noqa: SIM115
    pp = psutil.Process(proc.pid)
    try:
        with ScannerClient(ctl, timeout_s=5) as c:
            end = time.monotonic() + 300
            while True:
                try:
                    if c.status()["device"]["connected"]:
                        break
                except Exception:
                    pass
                if time.monotonic() > end or proc.poll() is not None:
                    raise SystemExit(f"daemon did not come up; log in {tmp}/daemon.log")
                time.sleep(0.5)
            sub = c.subscribe(events=True, timeout_s=900)  # the first scan JIT-compiles the decoder
            c.start_continuous(a.rate)
            t_start = None
            measuring = False
            lat, over, ids, faults, failed = [], [], [], 0, 0
            stages: dict[str, list[float]] = {}
            outside: list[float] = []  # processing_ms minus the reconstruction stages' sum
            gaps: list[float] = []  # capture end of scan n+1 - capture end of scan n (ms)
            last_end = None
            rss_warm = rss_peak = 0
            cpu0 = None
            t_meas = 0.0
            rss_samples = []
            for m in sub:
                now = time.monotonic()
                if t_start is None:
                    if not isinstance(m, CloudMessage):
                        continue
                    t_start = now  # warm-up counts from the first cloud
                if not measuring and now - t_start >= a.warmup:
                    measuring, t_meas = True, now
                    cpu0 = pp.cpu_times()
                    rss_warm = pp.memory_info().rss
                    c0 = c.dropped
                if measuring and now - t_meas >= a.duration:
                    break
                if isinstance(m, CloudMessage):
                    if measuring:
                        lat.append((m.received_us - m.header["capture_end_us"]) / 1e3)
                        over.append((m.received_us - m.header["capture_end_us"]) / 1e3
                                    - float(m.header.get("processing_ms", 0.0)))
                        ids.append(m.scan_id)
                        h = m.header
                        tm = h.get("timings_ms") or {}
                        for k, v in tm.items():
                            stages.setdefault(k, []).append(float(v))
                        outside.append(float(h.get("processing_ms", 0.0)) - sum(map(float, tm.values())))
                        if last_end is not None:
                            gaps.append((h["capture_end_us"] - last_end) / 1e3)
                        if len(ids) % 10 == 0:
                            rss = pp.memory_info().rss
                            rss_samples.append(rss)
                            rss_peak = max(rss_peak, rss)
                    last_end = m.header["capture_end_us"]
                elif isinstance(m, dict):
                    faults += m["type"] == "fault"
                    failed += m["type"] == "scan_failed"
            elapsed = time.monotonic() - t_meas
            cpu1 = pp.cpu_times()
            rss_end = pp.memory_info().rss
            st = c.status()
            c.stop()
            lost = c.dropped - c0 if measuring else 0
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
    if not ids:
        raise SystemExit(f"no clouds measured; log in {tmp}/daemon.log")
    dup = len(ids) - len(set(ids))
    cpu = (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / elapsed * 100
    L = np.asarray(lat)
    print(f"device {a.device}")
    print(f"measured {elapsed:.1f} s after {a.warmup:.0f} s warm-up: {len(ids)} clouds, "
          f"{len(ids) / elapsed:.2f} clouds/s, lost {lost}, duplicated {dup}, faults {faults}, "
          f"failed {failed}")
    print(f"latency last frame -> client (ms): p50 {np.median(L):.1f}  p95 {np.percentile(L, 95):.1f}  "
          f"p99 {np.percentile(L, 99):.1f}  max {L.max():.1f}")
    O = np.asarray(over)
    print(f"  of which not processing (queueing + daemon + transport + client decode): p50 "
          f"{np.median(O):.1f} ms, p95 {np.percentile(O, 95):.1f} ms")
    print(f"daemon CPU {cpu:.0f} % of one core ({cpu / psutil.cpu_count():.0f} % of {psutil.cpu_count()} "
          f"cores); daemon-side p50 capture {st['counters']['capture_ms'].get('p50')} ms, "
          f"processing {st['counters']['process_ms'].get('p50')} ms")
    if stages:
        med = {k: float(np.median(v)) for k, v in stages.items()}
        print("daemon-side reconstruction stages, p50 ms: "
              + ", ".join(f"{k} {v:.1f}" for k, v in med.items()) + f"; sum {sum(med.values()):.1f}")
        print(f"  processing outside those stages (processor call, error field, header): p50 "
              f"{np.median(outside):.1f} ms")
    if gaps:
        print(f"interval between consecutive capture ends p50 {np.median(gaps):.1f} ms "
              f"(the capture alone: {st['counters']['capture_ms'].get('p50')} ms)")
    growth = (rss_end - rss_warm) / rss_warm * 100
    print(f"daemon RSS after warm-up {rss_warm / 1e6:.0f} MB, end {rss_end / 1e6:.0f} MB "
          f"(growth {growth:+.1f} %), peak {rss_peak / 1e6:.0f} MB")
    print(f"(now {now_us()} us; load average {os.getloadavg()[0]:.1f})")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
