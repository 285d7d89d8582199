"""``scanner demo [--out DIR]``: the whole pipeline on the simulator, with a picture.

Renders a synthetic head at 350 mm through the hardware-in-the-loop renderer (default noise),
reconstructs it with the production decoder, writes ``cloud.ply`` and ``preview.png`` (shaded
cloud beside the signed error heatmap against ground truth) and prints the accuracy and timings.
``--motion TERMS`` / ``--blink K0:K1`` / ``--fps HZ``: a live head (hil_sim.motion; the truth is
the surface at the middle of the sequence), with the scan's motion estimate printed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import ParameterError


class _Progress:
    """One-line progress on stderr (a bar when stderr is a terminal)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()

    def step(self, text: str) -> None:
        if self.enabled:
            print(f"[{time.perf_counter() - self.t0:6.1f} s] {text}", file=sys.stderr, flush=True)

    def frames(self, step: str, done: int, total: int) -> None:
        if not self.enabled or step != "frames":
            return
        if self.tty:
            bar = "#" * int(30 * done / max(total, 1))
            end = "\n" if done >= total else ""
            print(f"\r           rendering frames [{bar:<30}] {done}/{total}", end=end,
                  file=sys.stderr, flush=True)
        elif done == total:
            self.step(f"rendered {total} frames")


def signed_error_map(cloud: Any, truth_points: np.ndarray) -> np.ndarray:
    """Per left pixel: |p| - |p_true| in mm (positive = reconstructed too far along the ray)."""
    h, w = truth_points.shape[:2]
    emap = np.full((h, w), np.nan, np.float32)
    pix = cloud.fields["pixel"].astype(np.int64)
    ref = truth_points[pix[:, 1], pix[:, 0]].astype(np.float64)
    emap[pix[:, 1], pix[:, 0]] = (np.linalg.norm(cloud.points.astype(np.float64), axis=1)
                                  - np.linalg.norm(ref, axis=1)).astype(np.float32)
    return emap


def run(args: argparse.Namespace) -> int:
    from hil_sim.evaluate import evaluate
    from hil_sim.render import simulate_capture, write_sim_capture
    from scanner.pointcloud import write_ply
    from scanner.preview import save_preview

    if not (150 <= args.distance <= 1500):
        raise ParameterError(f"--distance {args.distance} mm is outside [150, 1500] mm")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    prog = _Progress(not args.json)
    prog.step(f"rendering a synthetic head (seed {args.seed}) at {args.distance:g} mm, noise x{args.noise:g}")
    live = bool(args.motion or args.blink)
    if live:
        from hil_sim.motion import simulate_motion_capture

        prog.step(f"live subject: motion {args.motion or '-'}, blink {args.blink or '-'}, {args.fps:g} fps "
                  "(geometry re-cast per frame: slower)")
        sim = simulate_motion_capture("head", args.distance, args.seed, args.motion, fps=args.fps,
                                      noise=args.noise, blink=args.blink)
    else:
        sim = simulate_capture("head", distance_mm=args.distance, seed=args.seed, noise=args.noise,
                               progress=prog.frames)
    cap = sim.capture
    write_sim_capture(out / "capture", sim, overwrite=True)
    prog.step(f"wrote the capture folder {out / 'capture'} ({len(cap.sequence)} frames per camera)")

    from scanner.reconstruct import Reconstructor

    prog.step("preparing the reconstructor (numba kernels load from cache after the first run)")
    t0 = time.perf_counter()
    from scanner.reconstruct import ReconstructParams

    rec = Reconstructor(cap.calibration, cap.sequence, bit_depth=cap.bit_depth,
                        params=ReconstructParams(frame_rate_hz=float(args.fps)))
    result = rec.reconstruct(cap.left, cap.right)
    first_ms = (time.perf_counter() - t0) * 1e3
    # the figure users care about is the steady state: time it again now the kernels are warm
    t1 = time.perf_counter()
    result = rec.reconstruct(cap.left, cap.right)
    warm_ms = (time.perf_counter() - t1) * 1e3
    cloud = result.cloud
    write_ply(out / "cloud.ply", cloud,
              comments=[f"sl-scanner demo seed={args.seed} distance={args.distance}"])
    acc = evaluate(result, sim.ground_truth)
    prog.step(f"reconstructed {len(cloud):,} points; writing preview.png")
    emap = signed_error_map(cloud, sim.ground_truth.left.points)
    caption = (f"RMS {acc.rms_mm:.3f} mm   completeness {acc.completeness_pct:.1f} %   "
               f">1 mm {acc.outliers_pct:.3f} %   reconstruct {warm_ms:.0f} ms")
    save_preview(out / "preview.png", cloud, cap.image_size, error_map=emap,
                 title=f"synthetic head, seed {args.seed}, {args.distance:g} mm", caption=caption)
    summary = {
        "ok": True,
        "out": str(out),
        "cloud": str(out / "cloud.ply"),
        "preview": str(out / "preview.png"),
        "points": len(cloud),
        "accuracy": acc.to_dict(),
        "timings_ms": {**{k: round(v, 2) for k, v in result.timings_ms.items()},
                       "reconstruct_total_warm": round(warm_ms, 2),
                       "reconstruct_first_call": round(first_ms, 2)},
        "render_s": {k: round(v, 2) for k, v in sim.timings_s.items()},
    }
    motion = {k: result.stats[k] for k in ("motion_mm_s", "motion_flag", "motion_velocity_mm_s",
                                           "rejected_inconsistent") if k in result.stats}
    if live:
        summary["motion"] = {"model": args.motion, "blink": args.blink, "fps": args.fps, **motion}
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"\nsynthetic head, seed {args.seed}, {args.distance:g} mm, noise x{args.noise:g}")
    print(f"  points            {len(cloud):>10,}")
    print(f"  RMS error         {acc.rms_mm:>10.4f} mm   (median {acc.median_mm:.4f}, p99 {acc.p99_mm:.4f})")
    print(f"  mean bias         {acc.bias_mm:>+10.4f} mm")
    print(f"  completeness      {acc.completeness_pct:>10.2f} %    of lit pixels seen by both cameras")
    print(f"  outliers > 1 mm   {acc.outliers_pct:>10.4f} %")
    if live and "motion_mm_s" in motion:
        print(f"  motion estimate   {motion['motion_mm_s']:>10.3f} mm/s {motion['motion_velocity_mm_s']}"
              f"{'  FLAG (not a still scan)' if motion['motion_flag'] else ''}")
    print(f"  reconstruct       {warm_ms:>10.1f} ms   (first call {first_ms:.0f} ms)")
    for k, v in result.timings_ms.items():
        print(f"    {k:<16}{v:>10.1f} ms")
    print(f"  wrote {out / 'cloud.ply'}, {out / 'preview.png'}, {out / 'capture'}/")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="scan a synthetic head on the simulator and report accuracy")
    p.add_argument("--out", default="demo-out", help="output folder (default: demo-out)")
    p.add_argument("--distance", type=float, default=350.0, help="head distance in mm (default 350)")
    p.add_argument("--seed", type=int, default=1, help="head and noise seed (default 1)")
    p.add_argument("--noise", type=float, default=1.0, help="noise multiplier (default 1 = nominal)")
    p.add_argument("--motion", default="", metavar="TERMS",
                   help="a live head: drift:V[@x|y|z],axial:V,tremor:A[@Fhz],breath:A[@Fhz],turn:W "
                        "(docs/simulator.md)")
    p.add_argument("--blink", default="", metavar="K0:K1", help="lids closed over frames K0..K1-1")
    p.add_argument("--fps", type=float, default=120.0, help="frame rate of the sequence (Hz, default 120)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=run)
