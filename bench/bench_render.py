"""Renderer benchmark: scene build, geometry set-up, per-frame cost, a full stereo capture.

Run: ``PYTHONPATH=. .venv/bin/python bench/bench_render.py [--scene head] [--distance 350]
[--repeat 3]``.  Prints wall-clock and process CPU seconds (the machine may be shared: CPU
seconds divided by the cores in use are the better figure then).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _since(t: tuple[float, float]) -> tuple[float, float]:
    w, c = _clock()
    return w - t[0], c - t[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", default="head")
    ap.add_argument("--distance", type=float, default=350.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    t = _clock()
    import numpy as np

    from hil_sim.render import Renderer, simulate_capture, write_sim_capture
    from hil_sim.scenes import make_scene
    from scanner.patterns import default_pattern_set, render_frame
    imp = _since(t)

    seq = default_pattern_set().sequence()
    # warm-up: numba kernels load from their cache (compiled on the very first run)
    warm = Renderer(make_scene("plane", 400), seed=1)
    warm.render_projector_image(render_frame(seq, 0), 0)

    t = _clock()
    scene = make_scene(args.scene, args.distance, 1)
    sc = _since(t)
    t = _clock()
    r = Renderer(scene, seed=1)
    setup = _since(t)
    frames = [render_frame(seq, i) for i in range(len(seq))]
    per = []
    for k in range(args.repeat):
        t = _clock()
        r.render_projector_image(frames[-1], k)
        per.append(_since(t))
    img2d = frames[-1].copy()
    img2d[100:200, 600:700] = 0  # not row-constant: the general 2-D path
    per2 = []
    for k in range(args.repeat):
        t = _clock()
        r.render_projector_image(img2d, k)
        per2.append(_since(t))
    t = _clock()
    r.render_sequence(seq)
    seqt = _since(t)
    t = _clock()
    res = simulate_capture(args.scene, args.distance, seed=1)
    full = _since(t)
    with tempfile.TemporaryDirectory() as tmp:
        t = _clock()
        write_sim_capture(Path(tmp) / "cap", res)
        wr = _since(t)
    gt = res.ground_truth
    threads = os.environ.get("NUMBA_NUM_THREADS", str(os.cpu_count()))

    def fmt(x: tuple[float, float]) -> str:
        return f"{x[0]:7.3f} s wall {x[1]:7.3f} s cpu"

    def med(xs: list[tuple[float, float]]) -> tuple[float, float]:
        return statistics.median(w for w, _ in xs), statistics.median(c for _, c in xs)

    print(f"renderer benchmark: scene {args.scene} at {args.distance:g} mm, 1280x800 stereo, "
          f"{len(seq)} frames, {os.cpu_count()} cores, numba threads {threads}")
    print(f"  imports (numpy, cv2, open3d, numba)   {fmt(imp)}")
    print(f"  scene build                           {fmt(sc)}")
    print(f"  geometry set-up (rays, shadows, vis)  {fmt(setup)}")
    print(f"  one stereo frame, stripes (median)    {fmt(med(per))}")
    print(f"  one stereo frame, 2-D image (median)  {fmt(med(per2))}")
    print(f"  {len(seq)}-frame sequence (set-up done)     {fmt(seqt)}")
    print(f"  simulate_capture total (scene..frames) {fmt(full)}")
    print(f"  write_sim_capture (PNG + ground truth) {fmt(wr)}")
    print(f"  surface pixels left/right: {int(gt.left.hit.sum())}/{int(gt.right.hit.sum())}, "
          f"valid left: {int(gt.left.valid.sum())} ({100 * gt.left.valid.mean():.1f}% of the image)")
    white = res.capture.left[seq.indices("white")[0]]
    m = gt.left.lit
    print(f"  white frame on lit skin: median {np.median(white[m]) / 1023:.2f}, "
          f"p99 {np.percentile(white[m], 99) / 1023:.2f} of full scale")


if __name__ == "__main__":
    main()
