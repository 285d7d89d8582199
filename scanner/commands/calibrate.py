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

The workflow itself is :func:`calibration.workflow.run_calibration`; this command turns the
arguments into its :class:`~calibration.workflow.CalibrationJob` and prints the result.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import Any

import numpy as np

from scanner.errors import ParameterError

__all__ = ["add_board_options", "board_from_args", "register", "run"]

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


def _job_from_args(args: argparse.Namespace) -> Any:
    """The :class:`calibration.workflow.CalibrationJob` the arguments describe (ParameterError
    naming the option when they are inconsistent)."""
    from calibration.workflow import CalibrationJob

    if not args.device and not args.from_dir:
        raise ParameterError("give --device URL (live capture) or --from-dir DIR (saved views)")
    if args.write_device and not args.device:
        raise ParameterError("--write-device needs --device URL")
    if args.views is not None and args.views < 1:
        raise ParameterError(f"--views {args.views} must be >= 1")
    return CalibrationJob(
        out=args.out,
        device=args.device,
        from_dir=args.from_dir,
        views=args.views,
        report=args.report,
        save_dir=args.save_dir,
        write_device=bool(args.write_device),
        truth=args.truth,
        min_views=args.min_views,
        allow_incomplete_coverage=bool(args.allow_incomplete_coverage),
        board=board_from_args(args),
    )


def _stderr_progress(text: str) -> None:
    sys.stderr.write(text)
    sys.stderr.flush()


def _print_summary(run: Any) -> None:
    """The human-readable lines of a finished :class:`calibration.workflow.CalibrationRun`."""
    summary = run.result.summary()
    truth_fig = run.truth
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
    print(f"wrote {run.out} and {run.report}" + (" and the device EEPROM" if run.written_to_device else ""))


def run(args: argparse.Namespace) -> int:
    """``scanner calibrate``: the workflow (:func:`calibration.workflow.run_calibration`) with
    the arguments' options, progress on stderr unless ``--quiet`` / ``--json``, then the figures."""
    from calibration.workflow import run_calibration

    job = _job_from_args(args)
    quiet = args.json or args.quiet
    done = run_calibration(job, None if quiet else _stderr_progress)
    if args.json:
        print(json.dumps(_clean(done.to_dict()), default=_json_default))
    else:
        _print_summary(done)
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
