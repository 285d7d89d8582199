"""``scanner sim``: the simulator's tools.

``scanner sim capture --scene head --distance 350 --seed 1 --out DIR [--noise X] [--param k=v]
[pattern options] [--json]``
    renders a capture folder (capture.json, calibration.yaml = the rig's true calibration,
    left/, right/) plus ``ground_truth/`` (docs/simulator.md).
``scanner sim session --scene head --yaws -60,-30,0,30,60 [--sway MM] [--pitch DEG] --out DIR``
    renders one capture folder per head pose plus ``truth/`` (hil_sim.session).
``scanner sim truth [--device URL] --out true.yaml``
    writes the simulated unit's true rig calibration (for ``sim://`` URLs: ``serial``,
    ``baseline`` and ``toe_in`` parameters are honoured).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from scanner.commands.patterns import add_pattern_options, pattern_set_from_args
from scanner.errors import ParameterError

__all__ = ["register"]


def _parse_params(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ParameterError(f"--param {item!r} is not KEY=VALUE")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


class _Progress:
    """One-line progress on stderr for the long steps (quiet with --json unless a TTY)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.t0 = time.perf_counter()

    def __call__(self, step: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        if step == "geometry":
            msg = "casting geometry..." if done == 0 else f"geometry ready ({el:.1f} s)"
        else:
            bar = "#" * int(20 * done / max(total, 1))
            msg = f"rendering frames [{bar:<20}] {done}/{total} ({el:.1f} s)"
        end = "\n" if (step == "geometry" and done) or (step != "geometry" and done == total) else ""
        print(f"\r{msg}", end=end, file=sys.stderr, flush=True)


def run_capture(args: argparse.Namespace) -> int:
    from hil_sim.render import simulate_capture, write_sim_capture

    params = _parse_params(args.param)
    pset = pattern_set_from_args(args)
    prog = _Progress(not args.quiet)
    t0 = time.perf_counter()
    from hil_sim.rig import default_rig

    optics = {"exposure_scale": args.exposure} if args.exposure is not None else None
    rig = default_rig(projector_size=(int(pset.width), int(pset.height)))  # projector of that size
    if args.motion or args.blink:
        from hil_sim.motion import simulate_motion_capture

        if args.auto_exposure:
            raise ParameterError("--auto-exposure is not available with --motion/--blink")
        res = simulate_motion_capture(args.scene, args.distance, args.seed, args.motion, fps=args.fps,
                                      rig=rig,
                                      pattern_set=pset, noise=args.noise, optics=optics, blink=args.blink,
                                      **params)
    else:
        res = simulate_capture(args.scene, args.distance, args.seed, rig=rig, pattern_set=pset,
                               noise=args.noise, progress=prog, optics=optics,
                               auto_exposure=args.auto_exposure, **params)
    if not args.quiet:
        print("writing capture folder...", file=sys.stderr, flush=True)
    write_sim_capture(args.out, res, overwrite=args.overwrite)
    total = time.perf_counter() - t0
    gt = res.ground_truth
    summary = {
        "ok": True, "out": str(args.out), "scene": args.scene, "distance_mm": args.distance,
        "seed": args.seed, "noise": args.noise, "frames": len(res.capture.sequence),
        "valid_pixels": int(gt.left.valid.sum()), "hit_pixels": int(gt.left.hit.sum()),
        "exposure_scale": gt.info.get("exposure_scale", 1.0),
        "timings_s": {**{k: round(v, 3) for k, v in res.timings_s.items()}, "total": round(total, 3)},
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {summary['frames']} frames of scene {args.scene!r} at {args.distance:g} mm to "
              f"{args.out} ({summary['valid_pixels']} valid left pixels, {total:.1f} s)")
    return 0


def run_truth(args: argparse.Namespace) -> int:
    from hil_sim.rig import rig_from_params
    from scanner.calib import save_calibration
    from scanner.registry import parse_url

    url = args.device or "sim://"
    parsed = parse_url(url)
    if parsed.scheme != "sim":
        raise ParameterError(f"--device {url!r}: only simulated units (sim://) have a known true calibration")
    rig = rig_from_params(parsed.params)
    save_calibration(rig, args.out)
    if args.json:
        print(json.dumps({"ok": True, "out": str(args.out), "device": url,
                          "calibration_id": rig.calibration_id, "baseline_mm": rig.baseline_mm}))
    else:
        print(f"wrote the true calibration of {url} to {args.out} (baseline {rig.baseline_mm:.3f} mm)")
    return 0


def _floats(text: str, name: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise ParameterError(f"{name} {text!r} must be comma-separated numbers") from exc


def run_session(args: argparse.Namespace) -> int:
    from hil_sim.session import write_session

    if args.scene != "head":
        raise ParameterError(f"--scene {args.scene!r}: sessions turn the head only (--scene head)")
    yaws = _floats(args.yaws, "--yaws")
    params = _parse_params(args.param)
    t0 = time.perf_counter()

    def prog(k: int, n: int) -> None:
        if not args.quiet:
            print(f"\rrendering view {k + 1}/{n} ({time.perf_counter() - t0:.0f} s)", end="",
                  file=sys.stderr, flush=True)

    summary = write_session(args.out, yaws, args.distance, args.seed, args.sway, args.pitch, args.noise,
                            args.backdrop, overwrite=args.overwrite, progress=prog, filler_ml=args.filler,
                            **params)
    if not args.quiet:
        print(file=sys.stderr)
    if args.json:
        print(json.dumps({"ok": True, "out": str(args.out), "views": len(summary["views"]),
                          "total_s": round(time.perf_counter() - t0, 2)}))
    else:
        print(f"wrote {len(summary['views'])} views and truth/ to {args.out} "
              f"({time.perf_counter() - t0:.0f} s)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from hil_sim.scenes import SCENE_NAMES

    p = sub.add_parser("sim", help="simulator tools: render captures, reveal the true calibration")
    ss = p.add_subparsers(dest="sim_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
    c = ss.add_parser("capture", help="render a simulated capture folder with ground truth")
    c.add_argument("--scene", default="head", help=f"scene name ({', '.join(SCENE_NAMES)})")
    c.add_argument("--distance", type=float, default=350.0, help="distance along the optical axis (mm)")
    c.add_argument("--seed", type=int, default=1, help="scene and noise seed")
    c.add_argument("--noise", type=float, default=1.0, help="sensor noise multiplier (1 = physical)")
    c.add_argument("--exposure", type=float, default=None,
                   help="relative exposure (1 = calibrated for skin at 350 mm)")
    c.add_argument("--auto-exposure", action="store_true",
                   help="expose the white frame's 99th percentile to 75%% of full scale")
    c.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="scene parameter, e.g. tilt_x_deg=20 or radius_mm=25 (repeatable)")
    c.add_argument("--motion", default="", metavar="TERMS",
                   help="a moving subject, e.g. drift:2,tremor:0.05@8hz (docs/simulator.md 'Live subjects')")
    c.add_argument("--blink", default="", metavar="K0:K1", help="lids closed over frames K0..K1-1 (head)")
    c.add_argument("--fps", type=float, default=120.0, help="frame rate of the sequence for --motion (Hz)")
    c.add_argument("--out", required=True, help="output capture folder")
    c.add_argument("--overwrite", action="store_true", help="replace an existing non-empty folder")
    c.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_pattern_options(c)
    c.add_argument("--json", action="store_true", help="print a JSON summary")
    c.set_defaults(func=run_capture)
    se = ss.add_parser("session", help="render a person turning: one capture folder per pose + truth/")
    se.add_argument("--scene", default="head", help="the scene (head)")
    se.add_argument("--yaws", default="-60,-30,0,30,60", help="head yaw per view (deg, comma-separated)")
    se.add_argument("--sway", type=float, default=0.0, help="random sway per view within +-MM on each axis")
    se.add_argument("--pitch", type=float, default=0.0, help="random pitch per view within +-DEG")
    se.add_argument("--distance", type=float, default=350.0, help="rest pose front point distance (mm)")
    se.add_argument("--backdrop", type=float, default=650.0, help="static backdrop distance (mm, 0 = none)")
    se.add_argument("--filler", type=float, default=0.0, metavar="ML",
                    help="a bump of exactly this volume (ml, 0..5) on the left cheek (truth/poses.json)")
    se.add_argument("--seed", type=int, default=1, help="head, sway and noise seed")
    se.add_argument("--noise", type=float, default=1.0, help="sensor noise multiplier (1 = physical)")
    se.add_argument("--param", action="append", default=[], metavar="KEY=VALUE", help="head parameter")
    se.add_argument("--out", required=True, help="output session folder")
    se.add_argument("--overwrite", action="store_true", help="replace an existing non-empty folder")
    se.add_argument("--quiet", action="store_true", help="no progress on stderr")
    se.add_argument("--json", action="store_true", help="print a JSON summary")
    se.set_defaults(func=run_session)
    t = ss.add_parser("truth", help="write the simulated unit's true rig calibration")
    t.add_argument("--device", default="sim://", help="device URL (sim://?serial=...&baseline=...)")
    t.add_argument("--out", required=True, help="output calibration YAML")
    t.add_argument("--json", action="store_true", help="print a JSON summary")
    t.set_defaults(func=run_truth)
