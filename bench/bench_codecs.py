"""Benchmark: accuracy of every shipped pattern codec on the still simulated head.

For each codec the head (seed 1 unless ``--seeds``) is rendered at ``--distance`` mm with
:func:`hil_sim.render.simulate_capture` under the codec's shipped sequence and reconstructed
with the default :class:`scanner.reconstruct.ReconstructParams` (motion analysis on, as
shipped); figures from :func:`hil_sim.evaluate.evaluate`: RMS / median / p99 (mm), completeness
(% of the truth's valid left pixels), outliers (% of points > 1 mm off), plus frames, the
capture time at 120 fps, the still head's motion estimate (``motion_mm_s``), the wrong fringe
orders the shared stage repaired (``repaired_orders``, both cameras) and the warm
reconstruction time (second run, same reconstructor; the machine is shared - indicative only).

    PYTHONPATH=. python bench/bench_codecs.py [--scale 1] [--distance 350] [--seeds 1] [--only stereo]
        [--json]

The acceptance bar (issue 14): RMS <= 0.062 mm, completeness >= 97 %, outliers <= 0.1 %, the
stereo code with at most 6 frames.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

from hil_sim.evaluate import evaluate
from hil_sim.render import simulate_capture
from hil_sim.rig import default_rig, scaled_rig
from scanner.codecs.heterodyne import heterodyne_sequence
from scanner.codecs.stereo_phase import stereo_phase_sequence
from scanner.patterns import Sequence, default_pattern_set
from scanner.reconstruct import Reconstructor

CODECS: dict[str, Callable[[int, int], Sequence]] = {
    "phase-shift+gray (default, 18 frames)": lambda w, h: default_pattern_set(w, h).sequence(),
    "heterodyne 16/17.45/18.93 px x 4 steps, sine": lambda w, h: heterodyne_sequence(w, h),
    "stereo-phase 64 px sine x 2 + 16 px binary x 4": lambda w, h: stereo_phase_sequence(w, h),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="camera resolution scale (1 = 1280 x 800)")
    ap.add_argument("--distance", type=float, default=350.0, help="head distance, mm")
    ap.add_argument("--seeds", default="1", help="comma-separated head seeds")
    ap.add_argument("--json", action="store_true", help="print JSON rows instead of the table")
    ap.add_argument("--only", default="",
                    help="comma-separated substrings: run only the codecs whose name has one")
    args = ap.parse_args()
    rig = default_rig() if args.scale == 1 else scaled_rig(default_rig(), args.scale)
    assert rig.projector is not None
    w, h = rig.projector.width, rig.projector.height
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        for name, make in CODECS.items():
            if args.only and not any(o in name for o in args.only.split(",")):
                continue
            seq = make(w, h)
            res = simulate_capture("head", args.distance, seed=seed, rig=rig, pattern_set=seq)
            rec = Reconstructor(res.capture.calibration, seq)
            out = rec.reconstruct(res.capture.left, res.capture.right)
            t0 = time.perf_counter()
            out = rec.reconstruct(res.capture.left, res.capture.right)
            ms = (time.perf_counter() - t0) * 1e3
            a = evaluate(out, res.ground_truth)
            rows.append(
                {
                    "codec": name,
                    "seed": seed,
                    "frames": len(seq),
                    "capture_ms_120fps": 1e3 * len(seq) / 120,
                    "rms_mm": a.rms_mm,
                    "median_mm": a.median_mm,
                    "p99_mm": a.p99_mm,
                    "completeness_pct": a.completeness_pct,
                    "outliers_pct": a.outliers_pct,
                    "motion_mm_s": out.stats.get("motion_mm_s"),
                    "repaired_orders": out.stats.get("repaired_orders"),
                    "reconstruct_ms": ms,
                }
            )
            if args.json:
                print(json.dumps(rows[-1]), flush=True)
    if not args.json:
        W, H = rig.image_size
        print(
            f"head at {args.distance:g} mm, cameras {W}x{H}, default noise; bar: RMS <= 0.062 mm, "
            "complete >= 97 %, outliers <= 0.1 %"
        )
        print(
            "| codec | seed | frames | ms @120 fps | RMS mm | median mm | p99 mm | complete % | > 1 mm % "
            "| motion_mm_s (still) | orders repaired | reconstruct ms (warm, loaded machine) |"
        )
        print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            print(
                f"| {r['codec']} | {r['seed']} | {r['frames']} | {r['capture_ms_120fps']:.0f} "
                f"| {r['rms_mm']:.3f} "
                f"| {r['median_mm']:.3f} | {r['p99_mm']:.3f} | {r['completeness_pct']:.2f} "
                f"| {r['outliers_pct']:.3f} | {r['motion_mm_s']} | {r['repaired_orders']} "
                f"| {r['reconstruct_ms']:.0f} |"
            )


if __name__ == "__main__":
    main()
