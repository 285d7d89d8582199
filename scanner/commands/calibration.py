"""``scanner calibration check --device URL``: does the device's calibration still hold?

Looks at the ChArUco board (epipolar error, triangulated scale) or scans a known sphere /
plane (size, form, flatness); see :mod:`calibration.check`.  Exit status 0 when every check
passes, 4 (bad_calibration) when one fails.
"""

from __future__ import annotations

import argparse
import json

from scanner.errors import CalibrationError


def run_check_cmd(args: argparse.Namespace) -> int:
    import scanner
    from calibration.charuco import DEFAULT_BOARD
    from calibration.check import CheckLimits, run_check
    from scanner.calib import load_calibration
    from scanner.commands.calibrate import board_from_args

    board = board_from_args(args) or DEFAULT_BOARD
    calib = load_calibration(args.calibration) if args.calibration else None
    limits = CheckLimits(epipolar_rms_px=args.max_epipolar_px, scale_error_pct=args.max_scale_pct)
    with scanner.open(args.device) as dev:
        rep = run_check(
            dev,
            board=board,
            artefact=args.artefact,
            sphere_diameter_mm=args.sphere_diameter,
            calibration=calib,
            limits=limits,
        )
        calib_id = (calib or dev.calibration).calibration_id
    doc = {"ok": rep.ok, "device": args.device, "calibration_id": calib_id, "checks": rep.checks}
    if args.json:
        print(json.dumps(doc))
    else:
        for c in rep.checks:
            mark = "PASS" if c["pass"] else "FAIL"
            print(f"{mark} {c['name']}: {c['value']:.4f} {c['unit']} (limit {c['limit']:g}) - {c['reason']}")
        print("calibration holds" if rep.ok else "calibration does NOT hold: recalibrate (scanner calibrate)")
    if not rep.ok:
        return CalibrationError.exit_status
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from scanner.commands.calibrate import add_board_options

    p = sub.add_parser("calibration", help="calibration tools (check)")
    sp = p.add_subparsers(dest="calibration_command", metavar="ACTION")
    c = sp.add_parser("check", help="check that the device calibration still holds")
    c.add_argument("--device", required=True, help="device URL")
    c.add_argument("--calibration", help="check this calibration YAML instead of the device's")
    c.add_argument("--artefact", choices=("auto", "board", "sphere", "plane"), default="auto")
    c.add_argument("--sphere-diameter", type=float, default=40.0, help="sphere artefact diameter, mm")
    c.add_argument("--max-epipolar-px", type=float, default=0.25, help="epipolar RMS limit, px")
    c.add_argument("--max-scale-pct", type=float, default=0.15, help="board scale error limit, %%")
    add_board_options(c)
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.set_defaults(func=run_check_cmd)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
