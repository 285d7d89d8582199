"""Benchmark: a live subject - accuracy against drift speed, tremor, a blink and a head turn.

For each motion condition the synthetic head is rendered with :func:`hil_sim.motion.
simulate_motion_capture` (geometry re-cast per frame, 18-frame default phase + Gray set at
``--fps``) and reconstructed three times:

* ``off``: no motion analysis (``motion=False``), against the truth at the cloud's stated instant;
* ``phase`` (the default): motion analysis (detection, blink, estimate), the cloud at the mean
  exposure of its phase frames (frame 13.5 of 18; docs/reconstruction.md "Which instant a cloud
  represents"), against the ground truth at that instant;
* ``middle``: ``motion_reference="middle"``, the points moved to the middle of the sequence by the
  velocity fit (the former default), against the truth at the middle (``truth_at``).

Figures: RMS / median (mm), completeness (% of the truth's valid left pixels), outliers (% of
points > 1 mm off), the estimated speed ``motion_mm_s`` and the flag (limit 5 mm/s); for a blink,
the largest error in the eye region (pixels whose surface the lids move).  The cloud's stated
instant (stats ``reference_frame``) is checked against the truth's.  Prints the load average and
the CPU time of each condition.

    PYTHONPATH=. python bench/bench_motion.py [--scale 0.5] [--resolution 512] [--only axial:5;...]
        [--codec phase-shift+gray|heterodyne|stereo-phase] [--seed 1[,2,3]]

``--codec`` renders each condition under that codec's shipped sequence instead of the default
(a blink that does not fit in its frames is skipped); ``--seed`` takes a comma-separated list
of head seeds (each seed is another head shape and another sensor noise), one row per seed and
condition.  The estimate's column shows ``motion_mm_s`` (flag), the velocity (x, y, z mm/s, left
camera frame) and its standard error per axis.

Default: the half-size rig (640 x 400 px) and a 512-vertex head mesh, so a run takes minutes on a
loaded 2-core machine; ``--scale 1 --resolution 1024`` is the full rig (about 90 s per condition
to render).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np

from hil_sim.evaluate import evaluate
from hil_sim.motion import simulate_motion_capture
from hil_sim.rig import default_rig, scaled_rig
from scanner import motion as motion_analysis
from scanner.capture import Capture
from scanner.codecs.heterodyne import heterodyne_sequence
from scanner.codecs.stereo_phase import stereo_phase_sequence
from scanner.motion import MotionEstimate
from scanner.patterns import Sequence, default_pattern_set
from scanner.reconstruct import Reconstruction, ReconstructParams, reconstruct_capture

SEQUENCES = {
    "phase-shift+gray": lambda w, h: default_pattern_set(w, h).sequence(),
    "heterodyne": heterodyne_sequence,
    "stereo-phase": stereo_phase_sequence,
}

CONDITIONS: list[tuple[str, str, str]] = [
    ("static", "", ""),
    ("lateral 1 mm/s", "drift:1", ""),
    ("lateral 2 mm/s", "drift:2", ""),
    ("lateral 5 mm/s", "drift:5", ""),
    ("lateral 10 mm/s", "drift:10", ""),
    ("axial 1 mm/s", "axial:1", ""),
    ("axial 2 mm/s", "axial:2", ""),
    ("axial 5 mm/s", "axial:5", ""),
    ("axial 10 mm/s", "axial:10", ""),
    ("lateral 2 + tremor 0.05 mm @ 8 Hz", "drift:2,tremor:0.05@8hz", ""),
    ("axial 2 + tremor 0.05 mm @ 8 Hz", "axial:2,tremor:0.05@8hz", ""),
    ("tremor 0.05 mm @ 8 Hz", "tremor:0.05@8hz", ""),
    ("blink frames 6:14", "", "6:14"),
    ("blink frames 12:16 (phase frames)", "", "12:16"),
    ("head turn 20 deg/s", "turn:20", ""),
]


def _reconstruct(capture: Capture, params: ReconstructParams, est: dict[str, MotionEstimate | None]
                 ) -> Reconstruction:
    """reconstruct_capture, keeping the velocity fit's estimate (its standard error is not in
    the stats) in ``est["e"]``."""
    fit = motion_analysis.estimate_velocity

    def keep(*a: Any, **k: Any) -> Any:
        out = fit(*a, **k)
        est["e"] = out[0]
        return out

    motion_analysis.estimate_velocity = keep
    try:
        return reconstruct_capture(capture, params)
    finally:
        motion_analysis.estimate_velocity = fit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=0.5, help="rig scale (1 = 1280 x 800)")
    ap.add_argument("--resolution", type=int, default=512, help="head mesh resolution")
    ap.add_argument("--distance", type=float, default=350.0)
    ap.add_argument("--fps", type=float, default=120.0)
    ap.add_argument("--seed", default="1", help="head seed(s), comma-separated")
    ap.add_argument("--only", default="", help="motion texts or names to run, ;-separated (default: all)")
    ap.add_argument("--json", action="store_true", help="one JSON object per condition")
    ap.add_argument("--codec", default="phase-shift+gray", choices=sorted(SEQUENCES),
                    help="the shipped sequence to render (default: the 18-frame phase + Gray set)")
    args = ap.parse_args()
    rig = default_rig() if args.scale == 1 else scaled_rig(default_rig(), args.scale)
    conds = CONDITIONS
    if args.only:
        want = set(args.only.split(";"))
        conds = [c for c in CONDITIONS if c[1] in want or c[0] in want]
    assert rig.projector is not None
    seq: Sequence = SEQUENCES[args.codec](rig.projector.width, rig.projector.height)
    seeds = [int(v) for v in str(args.seed).split(",")]
    print(f"# head at {args.distance:g} mm, rig {rig.image_width}x{rig.image_height}, "
          f"mesh {args.resolution}, {args.fps:g} fps, seed {args.seed}, codec {args.codec} "
          f"({len(seq)} frames); load {os.getloadavg()[0]:.1f}")
    if not args.json:
        print("| condition | seed | off: RMS / median mm | complete % | outliers % | phase instant "
              "(default): RMS / median mm | complete % | outliers % | motion_mm_s (flag), velocity, "
              "stderr mm/s | middle + compensation: RMS mm | outliers % | eye max err mm (off / phase / "
              "middle) | load, CPU s |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for seed, (name, motion, blink) in ((s_, c_) for s_ in seeds for c_ in conds):
        if blink and int(blink.split(":")[1]) > len(seq):
            print(f"# {name}: skipped (the blink does not fit in {len(seq)} frames)")
            continue
        t0, c0 = time.perf_counter(), time.process_time()
        res = simulate_motion_capture("head", args.distance, seed, motion, fps=args.fps, rig=rig,
                                      pattern_set=seq, blink=blink, resolution=args.resolution)
        t_render = time.perf_counter() - t0
        assert res.truth_at is not None
        mid = (len(res.capture.sequence) - 1) / 2.0
        out = {}
        for key, params, truth in (
                ("off", ReconstructParams(motion=False, frame_rate_hz=args.fps), res.ground_truth),
                ("phase", ReconstructParams(frame_rate_hz=args.fps), res.ground_truth),
                ("middle", ReconstructParams(frame_rate_hz=args.fps, motion_reference="middle"),
                 res.truth_at(mid))):
            est: dict[str, MotionEstimate | None] = {}
            rec = _reconstruct(res.capture, params, est)
            want = res.reference_frame if key != "middle" else mid
            assert abs(rec.stats["reference_frame"] - want) < 1e-3, (rec.stats["reference_frame"], want)
            acc = evaluate(rec, truth)
            eye = None
            if res.eye_region is not None:
                pix = rec.cloud.fields["pixel"].astype(np.int64)
                e = acc.error_map[pix[:, 1], pix[:, 0]]
                m = res.eye_region[pix[:, 1], pix[:, 0]]
                eye = float(np.nanmax(e[m])) if m.any() else 0.0
            out[key] = {**acc.to_dict(), "eye_max_mm": eye, "motion_mm_s": rec.stats.get("motion_mm_s"),
                        "motion_flag": rec.stats.get("motion_flag"),
                        "stderr": (None if est.get("e") is None
                                   else [round(float(v), 3) for v in est["e"].stderr_mm_s]),
                        "velocity": rec.stats.get("motion_velocity_mm_s"),
                        "reference_frame": rec.stats.get("reference_frame"),
                        "rejected_inconsistent": rec.stats.get("rejected_inconsistent")}
        cpu = time.process_time() - c0
        load = os.getloadavg()[0]
        if args.json:
            print(json.dumps({"condition": name, "seed": seed, "motion": motion, "blink": blink,
                              "render_s": round(t_render, 1), "cpu_s": round(cpu, 1), "load": round(load, 2),
                              **out}), flush=True)
            continue
        a, b, c = out["off"], out["phase"], out["middle"]
        eye = (f"{a['eye_max_mm']:.2f} / {b['eye_max_mm']:.2f} / {c['eye_max_mm']:.2f}"
               if a["eye_max_mm"] is not None else "-")
        flag = " FLAG" if b["motion_flag"] else ""
        vel = ""
        if b["velocity"] is not None:
            vel = " (" + ", ".join(f"{v:.2f}" for v in b["velocity"]) + ")"
        if b["stderr"] is not None:
            vel += " +- (" + ", ".join(f"{v:.2f}" for v in b["stderr"]) + ")"
        print(f"| {name} | {seed} | {a['rms_mm']:.3f} / {a['median_mm']:.3f} | {a['completeness_pct']:.1f} | "
              f"{a['outliers_pct']:.3f} | {b['rms_mm']:.3f} / {b['median_mm']:.3f} | "
              f"{b['completeness_pct']:.1f} | {b['outliers_pct']:.3f} | {b['motion_mm_s']}{flag}{vel} | "
              f"{c['rms_mm']:.3f} | {c['outliers_pct']:.3f} | {eye} | {load:.1f}, {cpu:.0f} |", flush=True)


if __name__ == "__main__":
    main()
