"""Per-stage wall and CPU time of ``Reconstructor.reconstruct`` on saved captures, for
interleaved before/after comparisons (one tree per process: run it with ``PYTHONPATH`` set to
the tree under test).

    PYTHONPATH=. python bench/bench_stages.py CAPTURE_DIR [--runs 7] [--fraction 100] [--json]

Prints, per stage: median and best wall ms and median CPU ms (``time.process_time`` over all
threads; less distorted by load than wall time), total wall median / best, total CPU median,
ns of CPU per valid left pixel, minor page faults per call (``ru_minflt``: frame-sized
allocations that the allocator returned to the kernel and touched again), the load average,
the numba thread count (``NUMBA_NUM_THREADS``) and memory: ``ru_maxrss`` of the process, and
its RSS before the first reconstruction (imports + capture in memory), so the reconstruction's
own share is the difference.  Stage CPU times come
from ``Reconstruction.cpu_ms`` where the tree has it.  Frames are in memory; warm (kernels
loaded, two calls before measuring), compute only.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("capture")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--fraction", type=float, default=100.0, help="valid share in %% (centred rectangle)")
    ap.add_argument("--label", default="")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    import numba
    import numpy as np

    import scanner
    from scanner.capture import read_capture
    from scanner.reconstruct import Reconstructor

    cap = read_capture(a.capture)
    if a.fraction < 100:
        import dataclasses
        _F, H, W = cap.left.shape
        s = (a.fraction / 100.0) ** 0.5
        h, w = round(H * s), round(W * s)
        y0, x0 = (H - h) // 2, (W - w) // 2
        sides = []
        for arr in (cap.left, cap.right):
            b = np.zeros_like(arr)
            b[:, y0:y0 + h, x0:x0 + w] = arr[:, y0:y0 + h, x0:x0 + w]
            sides.append(b)
        cap = dataclasses.replace(cap, left=sides[0], right=sides[1])
    rss_before = _rss_mb()
    rec = Reconstructor(cap.calibration, cap.sequence, bit_depth=int(cap.bit_depth))
    for _ in range(3):
        r = rec.reconstruct(cap.left, cap.right)
    walls, cpus, faults, steps, csteps = [], [], [], [], []
    for _ in range(a.runs):
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        c0 = time.process_time()
        t0 = time.perf_counter()
        r = rec.reconstruct(cap.left, cap.right)
        walls.append((time.perf_counter() - t0) * 1e3)
        cpus.append((time.process_time() - c0) * 1e3)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - ru0.ru_minflt)
        steps.append(r.timings_ms)
        csteps.append(getattr(r, "cpu_ms", {}) or {})
    nv = max(int(r.stats["valid_left"]), 1)
    out = {
        "label": a.label, "tree": os.path.dirname(os.path.dirname(scanner.__file__)),
        "capture": a.capture, "size": f"{cap.left.shape[2]}x{cap.left.shape[1]}", "frames": cap.left.shape[0],
        "fraction": a.fraction, "valid_share": nv / r.stats["pixels"], "points": len(r.cloud),
        "wall_median_ms": statistics.median(walls), "wall_best_ms": min(walls),
        "cpu_median_ms": statistics.median(cpus), "cpu_ns_per_valid": statistics.median(cpus) * 1e6 / nv,
        "minflt_per_call": statistics.median(faults),
        "stages_wall_median_ms": {k: statistics.median(s.get(k, 0.0) for s in steps) for k in steps[0]},
        "stages_wall_best_ms": {k: min(s.get(k, 0.0) for s in steps) for k in steps[0]},
        "stages_cpu_median_ms": ({k: statistics.median(s.get(k, 0.0) for s in csteps) for k in csteps[0]}
                                 if csteps[0] else {}),
        "load_average": os.getloadavg(), "threads": numba.get_num_threads(), "rss_before_mb": rss_before,
        "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"[{a.label}] {out['capture']} {out['size']} x{out['frames']} "
          f"valid {100 * out['valid_share']:.1f} % "
          f"points {out['points']} load {out['load_average'][0]:.1f}, {out['threads']} numba threads")
    print(f"  total wall median {out['wall_median_ms']:.1f} best {out['wall_best_ms']:.1f} ms, CPU "
          f"{out['cpu_median_ms']:.1f} ms ({out['cpu_ns_per_valid']:.0f} ns/valid), minflt/call "
          f"{out['minflt_per_call']:.0f}")
    for k, v in out["stages_wall_median_ms"].items():
        c = out["stages_cpu_median_ms"].get(k)
        print(f"    {k:12s} wall {v:7.1f} (best {out['stages_wall_best_ms'][k]:7.1f})"
              + (f"  cpu {c:7.1f}" if c is not None else ""))
    print(f"  RSS before first call {out['rss_before_mb']:.0f} MB, ru_maxrss {out['maxrss_mb']:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
