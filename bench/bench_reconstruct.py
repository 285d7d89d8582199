"""Benchmark: decode + triangulation of one 1280x800 stereo capture vs OpenCV's GrayCodePattern.

Prints, from one run of this script:

* our reconstruction (decode of both cameras + filter + rectify + match + triangulate +
  outlier removal), frames already in memory: median / min of ``--runs`` runs after warm-up,
  per step;
* ``cv2.structured_light.GrayCodePattern.decode`` on a stereo pair of the same size (its own
  42-odd pattern images, generated with ``generate`` + ``getImagesForShadowMasks`` and warped
  by a constant disparity, as its sample does), median of ``--cv-runs`` runs;
* the ratio, and the peak resident memory of the process (ru_maxrss).

The capture is ``--capture DIR`` or, by default, the synthetic head at 350 mm rendered by
hil_sim in a child process (so the renderer's memory is not counted).  Usage::

    PYTHONPATH=. python bench/bench_reconstruct.py [--runs 15] [--cv-runs 3] [--params JSON]

``--scene plane --fractions 10,25,50,100`` renders a plane that fills the frame (2 x 2 m at
``--distance`` mm, under the projector that floods the whole view with auto-exposure, as
``--scene fullframe``: the plain plane is half outside the default projector's cone and
saturates at its centre, so only ~50 % of its pixels decode) and reports cost against the
share of valid pixels: outside a centred
rectangle of the given share of the frame both cameras' frames are zeroed (shadow), so the
same surface is measured at each share; the table gives the measured valid-pixel share of the
left camera, per-stage median ms and ns per valid left pixel.  Run it twice, in a quiet and a
loaded window; the OpenCV ratio is robust to load, absolute ms are not.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path


def _plane_capture(distance_mm: float, size: str = "1280x800", sequence: str = "default",
                   full_frame: bool = False):
    """A 2 x 2 m plane at ``distance_mm`` rendered in a child process (its memory not counted).

    ``size``: camera ``WxH``; ``sequence``: ``default`` (white, black, 7+1 Gray, 8 phase steps:
    18 frames) or ``12+7`` (12 phase steps + 6 Gray bits + the complementary bit, no white/black:
    19 frames, period 20 px); ``full_frame``: a projector that floods both cameras' whole view
    (``proj_focal`` 760 px) and auto-exposure, so 100 % of the pixels decode."""
    import subprocess
    import tempfile

    from scanner.capture import read_capture

    pset = ("PatternSet(steps=12, gray_bits=6, period_px=20.0, white_black=False)" if sequence == "12+7"
            else "None")
    rig_params = {"size": size, **({"proj_focal": "760"} if full_frame else {})}
    code = ("from hil_sim.render import simulate_capture, write_sim_capture; import sys; "
            "from hil_sim.rig import rig_from_params; from scanner.patterns import PatternSet; "
            f"rig = rig_from_params({rig_params!r}); "
            "write_sim_capture(sys.argv[1], simulate_capture('plane', distance_mm=float(sys.argv[2]), "
            f"seed=1, rig=rig, pattern_set={pset}, auto_exposure={full_frame}, "
            "width_mm=2000.0, height_mm=2000.0))")
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root))
    # the capture is read into memory: its folder goes as soon as it is read
    with tempfile.TemporaryDirectory(prefix="bench-plane-") as d:
        tmp = Path(d) / "cap"
        subprocess.run([sys.executable, "-c", code, str(tmp), str(distance_mm), size], check=True, env=env,
                       cwd=root)
        cap = read_capture(tmp)
    what = "full-frame " if full_frame else ""
    return cap, (f"hil_sim {what}plane 2 x 2 m @ {distance_mm:g} mm, {size}, "
                 f"sequence {sequence} (rendered for this run)")


def _masked(cap, fraction: float):
    """A copy of ``cap`` with both cameras' frames zeroed outside a centred rectangle holding
    ``fraction`` of the frame (the aspect ratio kept)."""
    import dataclasses

    import numpy as np

    _F, H, W = cap.left.shape
    s = fraction ** 0.5
    h, w = round(H * s), round(W * s)
    y0, x0 = (H - h) // 2, (W - w) // 2
    sides = []
    for a in (cap.left, cap.right):
        b = np.zeros_like(a)
        b[:, y0:y0 + h, x0:x0 + w] = a[:, y0:y0 + h, x0:x0 + w]
        sides.append(b)
    return dataclasses.replace(cap, left=sides[0], right=sides[1])


def bench_fractions(cap, fractions: list[float], runs: int, params: dict | None) -> list[dict]:
    rows = []
    for f in fractions:
        c = cap if f >= 1.0 else _masked(cap, f)
        r = bench_ours(c, runs, params)
        rows.append({"fraction": f, **r})
    return rows


def _capture(path: str | None):
    """Read a capture folder; without one, render the head in a child process (so the
    renderer's memory does not count in this process's peak RSS) into a temporary folder."""
    import subprocess
    import tempfile

    from scanner.capture import read_capture

    if path:
        return read_capture(path), path
    code = ("from hil_sim.render import simulate_capture, write_sim_capture; import sys; "
            "write_sim_capture(sys.argv[1], simulate_capture('head', distance_mm=350.0, seed=1))")
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root))
    with tempfile.TemporaryDirectory(prefix="bench-capture-") as d:  # removed once read
        tmp = Path(d) / "cap"
        subprocess.run([sys.executable, "-c", code, str(tmp)], check=True, env=env, cwd=root)
        cap = read_capture(tmp)
    return cap, "hil_sim head @ 350 mm (rendered for this run)"


def bench_ours(cap, runs: int, params: dict | None = None) -> dict:
    from scanner.reconstruct import Reconstructor, ReconstructParams

    t0 = time.perf_counter()
    rec = Reconstructor(cap.calibration, cap.sequence, bit_depth=cap.bit_depth,
                        params=ReconstructParams(**(params or {})))
    setup_ms = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    r = rec.reconstruct(cap.left, cap.right)  # warm-up (numba compile or cache load)
    warm_ms = (time.perf_counter() - t0) * 1e3
    for _ in range(2):
        rec.reconstruct(cap.left, cap.right)
    totals, cpu, steps, csteps = [], [], [], []
    for _ in range(runs):
        c0 = time.process_time()
        t0 = time.perf_counter()
        r = rec.reconstruct(cap.left, cap.right)
        totals.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        steps.append(r.timings_ms)
        csteps.append(r.cpu_ms)
    med_steps = {k: statistics.median(s[k] for s in steps) for k in steps[0]}
    med_cpu = {k: statistics.median(s[k] for s in csteps) for k in csteps[0]}
    return {"median_ms": statistics.median(totals), "min_ms": min(totals),
            "valid_left": r.stats["valid_left"], "pixels": r.stats["pixels"],
            "cpu_median_ms": statistics.median(cpu), "steps_median_ms": med_steps,
            "steps_cpu_median_ms": med_cpu, "setup_ms": setup_ms,
            "first_call_ms": warm_ms, "points": len(r.cloud)}


def bench_opencv(width: int, height: int, runs: int) -> dict:
    import cv2
    import numpy as np

    gc = cv2.structured_light.GrayCodePattern_create(width, height)
    _ok, patterns = gc.generate()
    black = np.zeros((height, width), np.uint8)
    white = np.full((height, width), 255, np.uint8)
    black, white = gc.getImagesForShadowMasks(black, white)
    shift = 40  # a constant disparity: the right camera sees the pattern shifted
    left = [np.ascontiguousarray(p) for p in patterns]
    right = [np.ascontiguousarray(np.roll(p, -shift, axis=1)) for p in patterns]
    blacks = [black, np.roll(black, -shift, axis=1)]
    whites = [white, np.roll(white, -shift, axis=1)]
    times = []
    disp = None
    for _ in range(runs):
        t0 = time.perf_counter()
        _ok, disp = gc.decode([left, right], None, blacks, whites, cv2.structured_light.DECODE_3D_UNDERWORLD)
        times.append((time.perf_counter() - t0) * 1e3)
    nd = int(np.count_nonzero(disp)) if disp is not None else 0
    return {"median_ms": statistics.median(times), "min_ms": min(times), "pattern_images": len(patterns),
            "disparity_nonzero": nd}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--cv-runs", type=int, default=3)
    ap.add_argument("--capture", default=None, help="capture folder (default: render the head)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--params", default=None,
                    help="ReconstructParams overrides as JSON, e.g. the former filter: "
                         '\'{"smooth_filter": "box", "smooth_radius": 2}\'')
    ap.add_argument("--scene", choices=("head", "plane", "fullframe"), default="head",
                    help="rendered scene when no --capture is given (plane: a 2 x 2 m plane; fullframe: "
                         "the same under a projector that floods the whole view, 100 %% valid)")
    ap.add_argument("--size", default="1280x800", help="camera WxH of a rendered plane (e.g. 1280x1024)")
    ap.add_argument("--sequence", choices=("default", "12+7"), default="default",
                    help="pattern sequence of the rendered plane (12+7: 12 phase steps + 7 Gray, 19 frames)")
    ap.add_argument("--distance", type=float, default=350.0, help="plane distance (mm)")
    ap.add_argument("--fractions", default=None,
                    help="comma-separated valid-pixel shares in %% (e.g. 10,25,50,100): cost table")
    args = ap.parse_args()
    if args.capture is None and args.scene in ("plane", "fullframe"):
        # a fraction table needs a frame that is full at 100 % (see the module docstring)
        full = args.scene == "fullframe" or bool(args.fractions)
        cap, source = _plane_capture(args.distance, args.size, args.sequence, full)
    else:
        cap, source = _capture(args.capture)
    if args.fractions:
        return _fraction_report(cap, source, args)
    H, W = cap.left.shape[1:]
    ours = bench_ours(cap, args.runs, json.loads(args.params) if args.params else None)
    cv = bench_opencv(W, H, args.cv_runs)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    import numba

    out = {
        "source": source, "image": f"{W}x{H}", "frames_per_camera": int(cap.left.shape[0]),
        "numba_threads": numba.get_num_threads(), "cpus": os.cpu_count(),
        "ours": ours, "opencv_graycode_decode": cv,
        "speedup_median": cv["median_ms"] / ours["median_ms"], "speedup_best": cv["min_ms"] / ours["min_ms"],
        "peak_rss_mb": peak_mb,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"capture: {source}, {W}x{H}, {out['frames_per_camera']} frames per camera, "
          f"{out['numba_threads']} numba threads on {out['cpus']} CPUs")
    print(f"{'':34s}{'median ms':>12s}{'best ms':>10s}")
    print(f"{'ours: decode + triangulation':34s}{ours['median_ms']:12.1f}{ours['min_ms']:10.1f}   "
          f"({ours['points']} points, CPU {ours['cpu_median_ms']:.0f} ms)")
    for k, v in ours["steps_median_ms"].items():
        print(f"{'   ' + k:34s}{v:12.1f}")
    print(f"{'OpenCV GrayCodePattern.decode':34s}{cv['median_ms']:12.1f}{cv['min_ms']:10.1f}   "
          f"({cv['pattern_images']} pattern images per camera)")
    print(f"speed-up: {out['speedup_median']:.1f}x (median), {out['speedup_best']:.1f}x (best)")
    print(f"peak process memory (RSS): {peak_mb:.0f} MB; set-up {ours['setup_ms']:.0f} ms, "
          f"first call {ours['first_call_ms']:.0f} ms")
    return 0


def _fraction_report(cap, source: str, args: argparse.Namespace) -> int:
    import numba

    H, W = cap.left.shape[1:]
    fr = [float(x) / 100.0 for x in args.fractions.split(",")]
    rows = bench_fractions(cap, fr, args.runs, json.loads(args.params) if args.params else None)
    cv = bench_opencv(W, H, args.cv_runs)
    load = os.getloadavg()
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if args.json:
        print(json.dumps({"source": source, "rows": rows, "opencv_graycode_decode": cv, "load_average": load,
                          "peak_rss_mb": peak_mb}, indent=2))
        return 0
    print(f"capture: {source}, {W}x{H}, {cap.left.shape[0]} frames per camera, "
          f"{numba.get_num_threads()} numba threads on {os.cpu_count()} CPUs, warm, compute only")
    window = "loaded" if load[0] > 0.5 * (os.cpu_count() or 1) else "quiet"
    print(f"load average (1/5/15 min) at the end of the run: {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} "
          f"on {os.cpu_count()} CPUs ({window} window)")
    stages = list(dict.fromkeys(k for r in rows for k in r["steps_median_ms"]))
    print(f"{'share':>6s}{'valid':>7s}{'med ms':>9s}{'min ms':>9s}{'cpu ms':>9s}"
          + "".join(f"{k[:9]:>10s}" for k in stages) + f"{'ns/valid':>10s}{'x OpenCV':>10s}")
    for r in rows:
        nv = max(r["valid_left"], 1)
        print(f"{100 * r['fraction']:5.0f}%{100 * nv / r['pixels']:6.1f}%"
              f"{r['median_ms']:9.1f}{r['min_ms']:9.1f}{r['cpu_median_ms']:9.1f}"
              + "".join(f"{r['steps_median_ms'].get(k, 0.0):10.1f}" for k in stages)
              + f"{r['median_ms'] * 1e6 / nv:10.0f}{cv['median_ms'] / r['median_ms']:10.1f}")
        print(f"{'cpu ms per stage':>40s}"
              + "".join(f"{r['steps_cpu_median_ms'].get(k, 0.0):10.1f}" for k in stages))
    print("per stage: median wall ms (and median CPU ms of all threads, time.process_time, below);"
          " ns/valid: median total per valid left pixel; x OpenCV: OpenCV median / ours")
    if rows[-1]["fraction"] >= 1.0 and rows[-1]["valid_left"] < 0.95 * rows[-1]["pixels"]:
        print(f"WARNING: the 100 % row has only {100 * rows[-1]['valid_left'] / rows[-1]['pixels']:.1f} % "
              "valid pixels: the scene does not fill the frame")
    print(f"OpenCV GrayCodePattern.decode (same run): {cv['median_ms']:.1f} ms median, "
          f"{cv['min_ms']:.1f} ms best")
    print(f"peak process memory (ru_maxrss, capture in memory included): {peak_mb:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
