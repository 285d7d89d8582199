"""Peak memory of a reconstruction (issue 11: <= 500 MB at 1280x1024), in-process and by the CLI.

    PYTHONPATH=. .venv/bin/python bench/mem_reconstruct.py [--capture DIR] [--size 1280x1024]
        [--sequence 12+7] [--calls 6] [--fixed-mmap]

Without ``--capture`` renders the full-frame plane (hil_sim, in a child process, so the
renderer's memory is not counted) at ``--size`` with ``--sequence`` (``12+7``: 12 phase steps +
6 Gray bits + the complementary bit, 19 frames; ``default``: 18 frames) into a temporary folder.
Then, in a fresh child interpreter: the resident memory (/proc/self/statm, MB = 10^6 bytes)
after the imports, after reading the capture and after the Reconstructor's set-up, and for each
of ``--calls`` reconstructions (the previous result released first, the capture held, as a
caller does) the peak per stage, sampled every 0.5 ms from a thread (numba's kernels release
the GIL), with ru_maxrss at the end.  ``--fixed-mmap`` runs that child with glibc's mmap
threshold fixed at 128 KiB, so freed arrays leave the count and each stage's own peak shows.
Last, ``scanner reconstruct DIR --out x.ply`` in a child process: its ru_maxrss.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r"""
import resource, sys, threading, time
def statm():
    return int(open('/proc/self/statm').read().split()[1]) * 4096 / 1e6
print(f"  imports: start {statm():.0f} MB", end="")
import scanner
from scanner.capture import read_capture
from scanner.reconstruct import Reconstructor
print(f", after {statm():.0f} MB")
cap = read_capture(sys.argv[1])
print(f"  capture read: {statm():.0f} MB (frames {cap.left.dtype} {cap.left.shape} x 2 = "
      f"{2 * cap.left.nbytes / 1e6:.0f} MB)")
t0 = time.perf_counter()
rec = Reconstructor(cap.calibration, cap.sequence, bit_depth=cap.bit_depth)
print(f"  set-up: {statm():.0f} MB ({(time.perf_counter() - t0) * 1e3:.0f} ms)")
samples, stop = [], []
def sample():
    while not stop:
        samples.append((time.perf_counter(), statm()))
        time.sleep(0.0005)
threading.Thread(target=sample, daemon=True).start()
for i in range(int(sys.argv[2])):
    before = statm()
    t0 = time.perf_counter()
    r = rec.reconstruct(cap.left, cap.right)
    t1 = time.perf_counter()
    edges, t = [], t0
    for k, v in r.timings_ms.items():  # the stages run one after the other
        edges.append((k, t, t + v / 1e3))
        t += v / 1e3
    peaks = {}
    for ts, m in samples:
        for k, a, b in edges:
            if a <= ts <= b:
                peaks[k] = max(peaks.get(k, 0.0), m)
    inside = [m for ts, m in samples if t0 <= ts <= t1]
    print(f"  call {i + 1}: before {before:.0f} MB, peak {max(inside, default=0):.0f} MB, result held "
          f"{statm():.0f} MB, {len(r.cloud)} points, {(t1 - t0) * 1e3:.0f} ms")
    print("    stage peaks (MB): " + ", ".join(f"{k} {v:.0f}" for k, v in peaks.items()))
    del r
stop.append(1)
print(f"  ru_maxrss {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB = "
      f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6:.0f} MB")
"""


def _render(out: Path, size: str, sequence: str) -> None:
    pset = ("PatternSet(steps=12, gray_bits=6, period_px=20.0, white_black=False)" if sequence == "12+7"
            else "None")
    code = ("from hil_sim.render import simulate_capture, write_sim_capture; import sys; "
            "from hil_sim.rig import rig_from_params; from scanner.patterns import PatternSet; "
            f"rig = rig_from_params({{'size': {size!r}, 'proj_focal': '760'}}); "
            "write_sim_capture(sys.argv[1], simulate_capture('plane', distance_mm=350.0, seed=1, rig=rig, "
            f"pattern_set={pset}, auto_exposure=True, width_mm=2000.0, height_mm=2000.0))")
    subprocess.run([sys.executable, "-c", code, str(out)], check=True, cwd=ROOT,
                   env=dict(os.environ, PYTHONPATH=str(ROOT)))


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--capture", help="capture folder (default: render the full-frame plane)")
    ap.add_argument("--size", default="1280x1024")
    ap.add_argument("--sequence", choices=("12+7", "default"), default="12+7")
    ap.add_argument("--calls", type=int, default=6)
    ap.add_argument("--fixed-mmap", action="store_true",
                    help="glibc mmap threshold fixed at 128 KiB in the in-process child")
    a = ap.parse_args()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with tempfile.TemporaryDirectory(prefix="mem-reconstruct-") as tmp:
        cap = Path(a.capture) if a.capture else Path(tmp) / "cap"
        if not a.capture:
            _render(cap, a.size, a.sequence)
            print(f"rendered the full-frame plane: {a.size}, sequence {a.sequence}")
        print(f"in one process, {a.calls} reconstructions of {cap.name}, the capture held:")
        child_env = dict(env, MALLOC_MMAP_THRESHOLD_="131072") if a.fixed_mmap else env
        subprocess.run([sys.executable, "-c", _CHILD, str(cap), str(a.calls)], check=True, cwd=ROOT,
                       env=child_env)
        cli = ("import resource, sys\nfrom scanner.cli import main\ntry:\n    main(sys.argv[1:])\n"
               "finally:\n    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
               "    print(f'scanner reconstruct --out cloud.ply: ru_maxrss {kib / 1024:.0f} MiB = "
               "{kib * 1024 / 1e6:.0f} MB')")
        out = Path(tmp) / "cloud.ply"
        subprocess.run([sys.executable, "-c", cli, "reconstruct", str(cap), "--out", str(out)],
                       check=True, cwd=ROOT, env=env)
    print(f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
