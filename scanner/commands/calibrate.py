"""``scanner calibrate``: ChArUco stereo calibration, live from a device or offline from a folder.

    scanner calibrate --device URL --views N --out calib.yaml [--write-device] [--json]
    scanner calibrate --from-dir DIR --out calib.yaml [--device URL --write-device] [--json]

Live: guided capture (progress bar, coverage hints, rejected views with the reason) of N
flood-lit views, then the solve.  Offline: the same solve over a saved view folder
(``--save-dir`` of a live run, or any ``left/*.png`` + ``right/*.png`` pairs).  The calibration
is written only when the solve succeeded (atomically); every failure is a CalibrationError
with the reason and a non-zero exit status.  The report PNG goes beside the YAML
(``--report`` to choose).  ``--truth FILE`` compares the result against a known calibration
(``scanner sim truth`` writes the simulator's).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import CalibrationError, ParameterError

log = logging.getLogger("scanner.commands.calibrate")


def add_board_options(p: argparse.ArgumentParser) -> None:
    from calibration.charuco import DEFAULT_BOARD as B

    p.add_argument(
        "--board",
        default=None,
        help=f"board squares WxH (default {B.squares_x}x{B.squares_y}; a view folder's views.json wins)",
    )
    p.add_argument("--square-mm", type=float, default=None, help=f"square size, mm (default {B.square_mm})")
    p.add_argument("--marker-mm", type=float, default=None, help=f"marker size, mm (default {B.marker_mm})")
    p.add_argument("--dictionary", default=None, help=f"ArUco dictionary (default {B.dictionary})")
    p.add_argument(
        "--legacy-board",
        action="store_true",
        help="board printed with OpenCV < 4.6 (legacy layout, matters for even row counts)",
    )


def board_from_args(args: argparse.Namespace) -> Any:
    from calibration.charuco import DEFAULT_BOARD, BoardSpec

    if not any([args.board, args.square_mm, args.marker_mm, args.dictionary, args.legacy_board]):
        return None
    sx, sy = DEFAULT_BOARD.squares_x, DEFAULT_BOARD.squares_y
    if args.board:
        try:
            sx, sy = (int(v) for v in args.board.lower().split("x"))
        except ValueError as exc:
            raise ParameterError(f"--board {args.board!r} is not WxH (squares)") from exc
    return BoardSpec(
        sx,
        sy,
        args.square_mm or DEFAULT_BOARD.square_mm,
        args.marker_mm or DEFAULT_BOARD.marker_mm,
        args.dictionary or DEFAULT_BOARD.dictionary,
        bool(args.legacy_board),
    )


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _clean(d: Any) -> Any:
    if isinstance(d, float) and not np.isfinite(d):
        return None
    if isinstance(d, dict):
        return {k: _clean(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_clean(v) for v in d]
    return d


def sim_operator(dev: Any) -> Any:
    """Whoever follows the guided capture's hints on this unit (the simulator's hand-held board
    comes with a simulated person); None for real devices, where a person reads the printed hints."""
    from scanner.capabilities import GuidedOperator

    return dev.calibration_operator() if isinstance(dev, GuidedOperator) else None


def _coverage_doc(cov: Any) -> dict[str, Any]:
    from calibration.capture import CAMERAS, CORNERS

    return {
        "corners_complete": cov.corners_complete,
        "corner_zone_px": list(cov.zone_px),
        "corner_need": cov.corner_need,
        "corner_counts": {
            CAMERAS[c]: {n: int(cov.corners[c, j]) for j, n in enumerate(CORNERS)} for c in (0, 1)
        },
        "cells_fraction": cov.fraction,
    }


def run(args: argparse.Namespace) -> int:
    from calibration.capture import CaptureOptions, Coverage, ViewGate, guided_capture, load_view_dir
    from calibration.charuco import DEFAULT_BOARD
    from calibration.report import write_report
    from calibration.solve import SolveOptions, compare_to_truth, solve
    from calibration.storage import write_to_device
    from scanner.calib import load_calibration, save_calibration

    if not args.device and not args.from_dir:
        raise ParameterError("give --device URL (live capture) or --from-dir DIR (saved views)")
    if args.write_device and not args.device:
        raise ParameterError("--write-device needs --device URL")
    if args.views is not None and args.views < 1:
        raise ParameterError(f"--views {args.views} must be >= 1")
    board = board_from_args(args)
    out = Path(args.out)
    report_path = Path(args.report) if args.report else out.with_suffix(".report.png")
    quiet = args.json or args.quiet
    stream = None if quiet else sys.stderr
    scanner_dev = None
    try:
        nominal = None
        projector = None
        meta: dict[str, str] = {}
        if args.device:
            import scanner

            scanner_dev = scanner.open(args.device)
            try:
                nominal = scanner_dev.calibration
                projector = nominal.projector
            except CalibrationError as exc:
                log.warning("device calibration unusable (%s); capturing without a nominal model", exc)
            info = scanner_dev.info
            meta["device_serial"] = info.serial
        if args.from_dir:
            pairs, board_dir, size_dir = load_view_dir(args.from_dir, board)
            board = board_dir
            if nominal is not None:
                size = nominal.image_size
            elif size_dir is not None:
                size = size_dir
            else:
                h, w = pairs[0][1].shape[:2]
                size = (w, h)
            copts = CaptureOptions()
            gate = ViewGate(board, size, nominal, copts)
            views = []
            attempts = []
            cov = Coverage(size, copts.grid, copts.corner_zone, copts.corner_need)
            for name, left, right in pairs:
                view, why = gate.assess(left, right, name)
                attempts.append({"name": name, "accepted": view is not None, "reason": why})
                if view is not None:
                    gate.accepted.append(view)
                    views.append(view)
                    cov.add(view, gate.tilt(view))
                elif stream:
                    stream.write(f"view {name}: rejected: {why}\n")
            if not cov.corners_complete:
                log.warning("saved views leave image corners uncovered: %s", "; ".join(cov.missing()))
            first_pair = (pairs[0][1], pairs[0][2])
            source = str(args.from_dir)
        else:
            assert scanner_dev is not None
            board = board or DEFAULT_BOARD
            size = nominal.image_size if nominal is not None else None
            if size is None:
                left0, _ = scanner_dev.capture_flood()
                size = (left0.shape[1], left0.shape[0])
            copts = CaptureOptions(require_corners=not args.allow_incomplete_coverage)
            gate = ViewGate(board, size, nominal, copts)
            n = args.views or 25
            views, cov, attempts = guided_capture(
                scanner_dev.capture_flood,
                n,
                gate,
                save_dir=args.save_dir,
                stream=stream,
                operator=sim_operator(scanner_dev),
            )
            first_pair = gate.first_pair
            source = args.device
        if not views:
            reasons = sorted({a["reason"] for a in attempts if not a["accepted"]})
            raise CalibrationError(
                f"no board found: none of {len(attempts)} view(s) passed ({'; '.join(reasons[:4])})",
                code="no_board",
            )
        meta["source"] = f"scanner calibrate from {source}"
        opts = SolveOptions(min_views=args.min_views)
        result = solve(views, size, board, opts, projector=projector, metadata=meta)
        truth_fig = None
        if args.truth:
            truth_fig = compare_to_truth(result.calibration, load_calibration(args.truth))
        # everything succeeded: write outputs
        save_calibration(result.calibration, out)
        write_report(report_path, result, first_pair, truth_figures=truth_fig)
        written_device = False
        if args.write_device:
            assert scanner_dev is not None
            write_to_device(scanner_dev, result.calibration)
            written_device = True
    finally:
        if scanner_dev is not None:
            scanner_dev.close()

    summary = result.summary()
    doc = {
        "ok": True,
        "out": str(out),
        "report": str(report_path),
        "written_to_device": written_device,
        **summary,
        "attempts": len(attempts),
        "coverage": _coverage_doc(cov),
        "rejected_candidates": [a for a in attempts if not a["accepted"]],
        "per_view": result.per_view,
        "calibration": result.calibration.to_dict(),
    }
    if truth_fig is not None:
        doc["truth"] = truth_fig
    if args.json:
        print(json.dumps(_clean(doc), default=_json_default))
    else:
        print(
            f"calibrated from {summary['views_used']} views: RMS {summary['rms_px']:.3f} px, "
            f"epipolar {summary['epipolar_rms_px']:.3f} px, baseline {summary['baseline_mm']:.3f} mm, "
            f"fx {summary['fx1']:.2f} / {summary['fx2']:.2f} px"
        )
        for v in summary["views_rejected"]:
            print(f"  view {v['name']} not used: {v['reason']}")
        if truth_fig:
            _dd = max(truth_fig["distortion_diff_max_left_px"], truth_fig["distortion_diff_max_right_px"])
            print(
                f"  vs truth: focal {truth_fig['focal_rel_error_max'] * 100:.4f}%, baseline "
                f"{truth_fig['baseline_rel_error'] * 100:.4f}%, distortion diff max "
                f"{_dd:.3f} px"
            )
        print(f"wrote {out} and {report_path}" + (" and the device EEPROM" if written_device else ""))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="ChArUco stereo calibration (live or --from-dir)")
    p.add_argument(
        "--device", help="device URL (live capture; with --from-dir: nominal model + --write-device)"
    )
    p.add_argument("--from-dir", help="calibrate offline from a saved view folder")
    p.add_argument("--views", type=int, default=None, help="views to capture (default 25)")
    p.add_argument("--out", required=True, help="calibration YAML to write")
    p.add_argument("--report", help="report PNG (default: OUT with .report.png)")
    p.add_argument("--save-dir", help="keep the accepted views in this folder (for --from-dir later)")
    p.add_argument("--write-device", action="store_true", help="store the result in the device EEPROM")
    p.add_argument("--truth", help="compare against this calibration YAML (e.g. scanner sim truth)")
    p.add_argument("--min-views", type=int, default=8, help="fewest usable views to accept (default 8)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument(
        "--allow-incomplete-coverage",
        action="store_true",
        help="stop after --views even if image corners lack board corners (default: keep capturing "
        "until every image corner of both cameras is covered, or give up with an error)",
    )
    add_board_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object with the figures")
    p.set_defaults(func=run)
