"""Daemon footprint on replay://: RSS at start, after warm-up and after head scans; modules loaded.

Renders one simulated head capture (1280x800, the default pattern sequence, 350 mm; or takes
``--capture DIR``), runs ``scanner daemon --device replay://DIR?rate=0`` in a child process,
asks for ``--scans`` scans one after the other through the client and reads the child's RSS
(/proc VmRSS) after each, once the daemon is idle again.  "Warm-up" is the first scan (numba
kernels compiled or loaded from their cache); "steady" is the RSS after the last scan.  Also
prints the child's ``scanner --help`` wall time (best of 5) for the same machine state.

    python bench/bench_footprint.py [--scans 6] [--capture DIR] [--preload 0|1]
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _rss_mb(pid: int, key: str = "VmRSS") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=6)
    ap.add_argument("--capture", default=None, help="a capture folder (default: render a head)")
    ap.add_argument("--preload", type=int, choices=(0, 1), default=1,
                    help="replay:// preload= (1: frames decoded once and held; 0: read per scan)")
    a = ap.parse_args()

    from scanner.client import ScannerClient

    tmp = Path(tempfile.mkdtemp(prefix="bench-foot-"))
    if a.capture:
        folder = Path(a.capture)
    else:
        from hil_sim.render import simulate_capture, write_sim_capture

        t = time.perf_counter()
        folder = write_sim_capture(tmp / "head", simulate_capture("head", 350.0, seed=1))
        print(f"rendered a head capture in {time.perf_counter() - t:.1f} s: {folder}")
    ctl, stream = f"ipc://{tmp}/c", f"ipc://{tmp}/s"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "scanner.cli", "daemon", "--device", f"replay://{folder}?rate=0&preload={a.preload}",
                          "--control", ctl, "--stream", stream], cwd=ROOT, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with ScannerClient(ctl, stream, timeout_s=60) as c:
            c.ping()
            start = _rss_mb(p.pid)
            rows = []
            for i in range(a.scans):
                t = time.perf_counter()
                cloud = c.scan(timeout_s=600)
                dt = time.perf_counter() - t
                _wait_idle(c)  # the cloud is out before the processing step has let go of the scan
                rows.append((i + 1, len(cloud), dt, _rss_mb(p.pid)))
            hwm = _rss_mb(p.pid, "VmHWM")  # the high-water mark, in the middle of a scan
            c.shutdown()
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        shutil.rmtree(tmp, ignore_errors=True)  # the rendered capture (18 MB) and the sockets
    print(f"bench_footprint: scanner daemon on replay://...?preload={a.preload} of a 1280x800 head "
          f"capture, {a.scans} scans back to back, "
          f"{os.cpu_count()} cores shared with other jobs (loaded machine)")
    print(f"  RSS at start (control answering, no scan yet): {start:.0f} MB")
    for i, n, dt, rss in rows:
        print(f"  scan {i}: {n} points, {dt:.2f} s, RSS {rss:.0f} MB")
    peak = max(r[3] for r in rows)
    after = [r[3] for r in rows[1:]] or [rows[-1][3]]
    print(f"  steady RSS after warm-up (last scan): {rows[-1][3]:.0f} MB; scans 2-{len(rows)}: "
          f"{min(after):.0f}-{max(after):.0f} MB; peak seen {peak:.0f} MB (idle samples)")
    print(f"  high-water mark (VmHWM, during a scan): {hwm:.0f} MB")
    best = min(_timed([sys.executable, "-m", "scanner.cli", "--help"], env) for _ in range(5))
    print(f"  scanner --help: {best:.3f} s (best of 5, wall, this interpreter)")


def _wait_idle(c: object, timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while c.status()["state"] != "idle" and time.monotonic() < end:  # type: ignore[attr-defined]
        time.sleep(0.02)


def _timed(cmd: list[str], env: dict[str, str]) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t


if __name__ == "__main__":
    main()
