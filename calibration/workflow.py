"""The calibration workflow: views (live guided capture or a saved folder), solve, truth, outputs.

One call, :func:`run_calibration`, does what ``scanner calibrate`` does, for any front end (the
CLI, a web viewer): open the device (or use one the caller holds), gather the views - a guided
capture of flood-lit views with the operator's hints, or a saved view folder through the same
gates - solve (:func:`calibration.solve.solve`), compare against a known calibration, then, only
when all of that succeeded, write the YAML (atomically), the report PNG and (optionally) the
device's EEPROM (verified by read-back).  Options come as a :class:`CalibrationJob`; progress
lines (the capture's progress bar and hints, rejected saved views) go to a callback; the result
is a :class:`CalibrationRun`.  Every failure is a :class:`~scanner.errors.CalibrationError` (or a
:class:`~scanner.errors.ParameterError` for an inconsistent job) naming the reason.
"""

from __future__ import annotations

import io
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO, cast

import numpy as np

from calibration.capture import (
    CAMERAS,
    CORNERS,
    AttemptFn,
    CaptureOptions,
    Coverage,
    OperatorFn,
    ViewGate,
    guided_capture,
    load_view_dir,
)
from calibration.charuco import DEFAULT_BOARD, BoardSpec
from calibration.report import write_report
from calibration.solve import CalibrationResult, SolveOptions, StereoView, compare_to_truth, solve
from calibration.storage import write_to_device
from scanner.calib import ProjectorModel, StereoCalibration, load_calibration, save_calibration
from scanner.capabilities import GuidedOperator
from scanner.device import Scanner
from scanner.errors import CalibrationError, ParameterError

__all__ = [
    "DEFAULT_VIEWS",
    "CalibrationJob",
    "CalibrationRun",
    "ProgressFn",
    "coverage_doc",
    "run_calibration",
    "sim_operator",
]

log = logging.getLogger("scanner.calibration.workflow")

#: views a live capture gathers unless the job says otherwise
DEFAULT_VIEWS = 25

#: receives the human-readable progress text as it comes (each piece ends with a newline; the
#: capture's progress lines start with a carriage return)
ProgressFn = Callable[[str], None]

PathLike = str | os.PathLike[str]


@dataclass(frozen=True)
class CalibrationJob:
    """What one calibration run does.

    ``device``: device URL for a live guided capture (with ``from_dir``: only the nominal model
    and ``write_device``); ``from_dir``: calibrate offline from this saved view folder (its
    ``views.json`` board wins over ``board``).  ``views``: views to capture live (default
    :data:`DEFAULT_VIEWS`); ``out``: calibration YAML; ``report``: report PNG (default ``out``
    with ``.report.png``); ``save_dir``: keep the accepted live views there; ``write_device``:
    store the result in the device EEPROM; ``truth``: compare against this calibration YAML;
    ``min_views``: fewest usable views the solve accepts; ``allow_incomplete_coverage``: stop
    after ``views`` even if image corners lack board corners; ``board``: the ChArUco board (None:
    the default board, or the view folder's).
    """

    out: PathLike
    device: str | None = None
    from_dir: PathLike | None = None
    views: int | None = None
    report: PathLike | None = None
    save_dir: PathLike | None = None
    write_device: bool = False
    truth: PathLike | None = None
    min_views: int = 8
    allow_incomplete_coverage: bool = False
    board: BoardSpec | None = None

    @property
    def out_path(self) -> Path:
        """The calibration YAML to write."""
        return Path(self.out)

    @property
    def report_path(self) -> Path:
        """The report PNG to write (``report``, or beside ``out``)."""
        return Path(self.report) if self.report else self.out_path.with_suffix(".report.png")

    def validate(self, have_device: bool = False) -> None:
        """ParameterError when the job cannot run (``have_device``: the caller hands an open
        device to :func:`run_calibration`)."""
        live = have_device or bool(self.device)
        if not live and not self.from_dir:
            raise ParameterError("a calibration needs a device (live capture) or a saved view folder")
        if self.write_device and not live:
            raise ParameterError("writing the calibration to the device needs a device")
        if self.views is not None and self.views < 1:
            raise ParameterError(f"number of views {self.views} must be >= 1")


@dataclass
class CalibrationRun:
    """A finished calibration: the solve's result, where it was written, the capture's log.

    ``attempts``: one dict per candidate view (``accepted``, ``reason``, ``name``...);
    ``coverage``: the image coverage of the accepted views; ``truth``: the errors against the
    known calibration (:func:`calibration.solve.compare_to_truth`) when the job gave one."""

    result: CalibrationResult
    out: Path
    report: Path
    written_to_device: bool
    attempts: list[dict[str, Any]]
    coverage: Coverage
    truth: dict[str, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        """The run as one JSON-able document (numpy values and non-finite floats left as they
        are): ``ok``, the output paths, the solve's summary, the attempts, the coverage, the
        rejected candidates, the per-view figures, the calibration and (if any) ``truth``."""
        doc = {
            "ok": True,
            "out": str(self.out),
            "report": str(self.report),
            "written_to_device": self.written_to_device,
            **self.result.summary(),
            "attempts": len(self.attempts),
            "coverage": coverage_doc(self.coverage),
            "rejected_candidates": [a for a in self.attempts if not a["accepted"]],
            "per_view": self.result.per_view,
            "calibration": self.result.calibration.to_dict(),
        }
        if self.truth is not None:
            doc["truth"] = self.truth
        return doc


def coverage_doc(cov: Coverage) -> dict[str, Any]:
    """The coverage as a plain dict: corner zones complete, zone size (px), corners needed per
    zone, corner counts per camera and image corner, covered fraction of the grid cells."""
    return {
        "corners_complete": cov.corners_complete,
        "corner_zone_px": list(cov.zone_px),
        "corner_need": cov.corner_need,
        "corner_counts": {
            CAMERAS[c]: {n: int(cov.corners[c, j]) for j, n in enumerate(CORNERS)} for c in (0, 1)
        },
        "cells_fraction": cov.fraction,
    }


def sim_operator(dev: Any) -> OperatorFn | None:
    """Whoever follows the guided capture's hints on this unit (the simulator's hand-held board
    comes with a simulated person); None for real devices, where a person reads the printed hints."""
    return dev.calibration_operator() if isinstance(dev, GuidedOperator) else None


class _ProgressStream(io.TextIOBase):
    """A text stream handing everything written to it to a :data:`ProgressFn`."""

    def __init__(self, progress: ProgressFn) -> None:
        super().__init__()
        self._progress = progress

    def write(self, s: str) -> int:
        self._progress(s)
        return len(s)


@dataclass
class _Views:
    """The views gathered for the solve: accepted views, image size (w, h px), board, log of
    every candidate, coverage, one raw (left, right) pair for the report, where they came from."""

    views: list[StereoView]
    size: tuple[int, int]
    board: BoardSpec
    attempts: list[dict[str, Any]]
    coverage: Coverage
    first_pair: tuple[np.ndarray, np.ndarray] | None
    source: str


def _nominal_model(dev: Scanner) -> tuple[StereoCalibration | None, ProjectorModel | None]:
    """The device's stored calibration and projector model; (None, None) when it is unusable
    (the capture then runs without a nominal model)."""
    try:
        nominal = dev.calibration
        return nominal, nominal.projector
    except CalibrationError as exc:
        log.warning("device calibration unusable (%s); capturing without a nominal model", exc)
        return None, None


def _views_from_dir(
    from_dir: PathLike,
    board: BoardSpec | None,
    nominal: StereoCalibration | None,
    progress: ProgressFn | None,
) -> _Views:
    """The saved views of ``from_dir`` through the capture's gates (the rejected ones reported to
    ``progress``); the image size from the nominal model, the folder's index or the first view."""
    pairs, board_dir, size_dir = load_view_dir(from_dir, board)
    if nominal is not None:
        size = nominal.image_size
    elif size_dir is not None:
        size = size_dir
    else:
        h, w = pairs[0][1].shape[:2]
        size = (w, h)
    copts = CaptureOptions()
    gate = ViewGate(board_dir, size, nominal, copts)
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
        elif progress:
            progress(f"view {name}: rejected: {why}\n")
    if not cov.corners_complete:
        log.warning("saved views leave image corners uncovered: %s", "; ".join(cov.missing()))
    return _Views(views, size, board_dir, attempts, cov, (pairs[0][1], pairs[0][2]), os.fspath(from_dir))


def _views_live(
    job: CalibrationJob,
    dev: Scanner,
    board: BoardSpec | None,
    nominal: StereoCalibration | None,
    progress: ProgressFn | None,
    on_attempt: AttemptFn | None = None,
) -> _Views:
    """A guided capture of ``job.views`` flood-lit views from ``dev`` (progress bar and hints to
    ``progress``, the simulator's operator following the hints); the image size from the nominal
    model or a first flood capture."""
    board = board or DEFAULT_BOARD
    size = nominal.image_size if nominal is not None else None
    if size is None:
        left0, _ = dev.capture_flood()
        size = (left0.shape[1], left0.shape[0])
    copts = CaptureOptions(require_corners=not job.allow_incomplete_coverage)
    gate = ViewGate(board, size, nominal, copts)
    views, cov, attempts = guided_capture(
        dev.capture_flood,
        job.views or DEFAULT_VIEWS,
        gate,
        save_dir=job.save_dir,
        stream=cast(TextIO, _ProgressStream(progress)) if progress else None,
        operator=sim_operator(dev),
        on_attempt=on_attempt,
    )
    return _Views(views, size, board, attempts, cov, gate.first_pair, job.device or dev.url)


def _solve_and_write(
    job: CalibrationJob,
    got: _Views,
    dev: Scanner | None,
    projector: ProjectorModel | None,
    meta: dict[str, str],
) -> CalibrationRun:
    """Solve the gathered views, compare with the truth, then write the YAML, the report and
    (with ``job.write_device``) the device's EEPROM."""
    if not got.views:
        reasons = sorted({a["reason"] for a in got.attempts if not a["accepted"]})
        raise CalibrationError(
            f"no board found: none of {len(got.attempts)} view(s) passed ({'; '.join(reasons[:4])})",
            code="no_board",
        )
    meta["source"] = f"scanner calibrate from {got.source}"
    opts = SolveOptions(min_views=job.min_views)
    result = solve(got.views, got.size, got.board, opts, projector=projector, metadata=meta)
    truth_fig = None
    if job.truth:
        truth_fig = compare_to_truth(result.calibration, load_calibration(job.truth))
    # everything succeeded: write outputs
    save_calibration(result.calibration, job.out_path)
    write_report(job.report_path, result, got.first_pair, truth_figures=truth_fig)
    written_device = False
    if job.write_device:
        assert dev is not None
        write_to_device(dev, result.calibration)
        written_device = True
    return CalibrationRun(
        result, job.out_path, job.report_path, written_device, got.attempts, got.coverage, truth_fig
    )


def run_calibration(
    job: CalibrationJob,
    progress: ProgressFn | None = None,
    *,
    device: Scanner | None = None,
    on_attempt: AttemptFn | None = None,
) -> CalibrationRun:
    """Run the calibration ``job`` (see the module docstring) and return what came of it.

    ``progress``: receives the progress text (None: silent).  ``device``: an open device to use
    instead of opening ``job.device`` (the caller keeps it and closes it); a device this call
    opens is closed before it returns.  ``on_attempt``: receives each live candidate view
    with its detections and the coverage (:class:`calibration.capture.Attempt`; a live
    display).  Raises CalibrationError (nothing written) when the views
    cannot give a trustworthy calibration, ParameterError for an inconsistent job.
    """
    job.validate(have_device=device is not None)
    dev = device
    try:
        nominal = None
        projector = None
        meta: dict[str, str] = {}
        if dev is None and job.device:
            import scanner

            dev = scanner.open(job.device)
        if dev is not None:
            nominal, projector = _nominal_model(dev)
            meta["device_serial"] = dev.info.serial
        if job.from_dir:
            got = _views_from_dir(job.from_dir, job.board, nominal, progress)
        else:
            assert dev is not None
            got = _views_live(job, dev, job.board, nominal, progress, on_attempt)
        return _solve_and_write(job, got, dev, projector, meta)
    finally:
        if dev is not None and dev is not device:
            dev.close()
