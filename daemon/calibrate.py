"""Guided ChArUco calibration run by the daemon (commands ``calibrate`` and ``write_calibration``).

A calibration needs the unit for minutes; through the daemon it runs on the capture thread
between scans (as ``selftest`` does), in state ``calibrating``, so every client - the bring-up
viewer in particular - reaches the unit through the daemon's one path.  The workflow is
:func:`calibration.workflow.run_calibration` on the daemon's open scanner (on ``sim://`` the
simulated person follows the guided capture's hints).  While it runs the daemon publishes:

* a ``calibration`` event per candidate view (``stage: "view"``): the attempt's number,
  accepted or the gate's reason, views accepted / asked for, the board corners detected in
  each image (px, full resolution), the image-corner coverage (zones, counts, need) and the
  hints of what is still missing; then ``stage: "solving"``, and ``"done"`` or ``"failed"``;
* a ``preview`` message per candidate (``calibration: true``; ``left`` / ``right`` flood-lit
  frames subsampled like the scan previews) while someone subscribes to ``preview``.

The reply is the run's document (:meth:`calibration.workflow.CalibrationRun.to_dict` without
the daemon host's temporary paths) plus ``error_distribution``
(:func:`calibration.residuals.error_distribution`) and ``yaml`` (the calibration file's text).
Nothing is written to the unit until ``write_calibration`` names the result's
``calibration_id`` (after the operator has looked at it); ``stop`` cancels a running capture.
"""

from __future__ import annotations

import logging
import math
import tempfile
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from daemon.control import get_number
from daemon.preview import PREVIEW_MAX_WIDTH
from daemon.runtime import State
from scanner.errors import CalibrationError, ParameterError, ScannerError
from scanner.stream import TOPIC_PREVIEW, encode_preview

if TYPE_CHECKING:
    from calibration.capture import Attempt
    from daemon.core import Daemon

__all__ = ["CALIBRATE_ARGS", "CalibrationService", "validate_calibrate_args"]

log = logging.getLogger("scanner.daemon")

#: ``calibrate`` arguments: name -> (default, what)
CALIBRATE_ARGS: dict[str, tuple[Any, str]] = {
    "views": (25, "views to accept, 1..200"),
    "min_views": (8, "fewest usable views the solve accepts, 4..200"),
    "allow_incomplete_coverage": (False, "stop after 'views' even if image corners lack corners"),
}


def validate_calibrate_args(args: dict[str, Any]) -> dict[str, Any]:
    """The checked ``calibrate`` arguments with defaults filled in (ParameterError otherwise)."""
    extra = sorted(set(args) - set(CALIBRATE_ARGS))
    if extra:
        raise ParameterError(f"calibrate: unknown argument(s) {', '.join(k[:32] for k in extra[:5])} "
                             f"(known: {', '.join(CALIBRATE_ARGS)})")
    views = int(get_number(args, "views", 25, 1, 200, "", integer=True))
    min_views = int(get_number(args, "min_views", 8, 4, 200, "", integer=True))
    allow = args.get("allow_incomplete_coverage", False)
    if not isinstance(allow, bool):
        raise ParameterError(f"allow_incomplete_coverage must be true or false, not {allow!r}"[:200])
    if min_views > views:
        raise ParameterError(f"calibrate: min_views = {min_views} is more than views = {views}")
    return {"views": views, "min_views": min_views, "allow_incomplete_coverage": allow}


def _corners(det: Any) -> list[list[float]]:
    return [[round(float(x), 1), round(float(y), 1)] for x, y in np.asarray(det.corners).reshape(-1, 2)]


class CalibrationService:
    """Runs calibrations for ``daemon`` and holds the last result until it is written."""

    def __init__(self, daemon: Daemon) -> None:
        self._d = daemon
        self._rt = daemon.runtime
        self._cancel = threading.Event()
        self.running = False
        self._allow_incomplete = False
        #: the last successful calibration (a StereoCalibration), until written or replaced
        self.held: Any = None

    def cancel(self) -> bool:
        """Ask a running calibration to stop after the current candidate; True if one runs."""
        if self.running:
            self._cancel.set()
        return self.running

    # -- calibrate ------------------------------------------------------------------------------
    def run(self, scanner: Any, opts: dict[str, Any]) -> dict[str, Any]:
        """The ``calibrate`` command's work on the capture thread (see module docstring)."""
        from calibration.charuco import DEFAULT_BOARD
        from calibration.residuals import error_distribution
        from calibration.workflow import CalibrationJob, run_calibration

        rt = self._rt
        self._cancel.clear()
        self._allow_incomplete = bool(opts["allow_incomplete_coverage"])
        self.running = True
        rt.set_state(State.CALIBRATING, f"guided calibration, {opts['views']} views")
        try:
            with tempfile.TemporaryDirectory(prefix="scanner-calibrate-") as tmp:
                job = CalibrationJob(out=Path(tmp) / "calibration.yaml", views=opts["views"],
                                     min_views=opts["min_views"],
                                     allow_incomplete_coverage=opts["allow_incomplete_coverage"])
                try:
                    run = run_calibration(job, progress=None, device=scanner, on_attempt=self._on_attempt)
                except ScannerError as exc:
                    rt.event("calibration", stage="failed", code=exc.code, message=exc.message[:500])
                    raise
                yaml_text = job.out_path.read_text()
            self.held = run.result.calibration
            doc = run.to_dict()
            for k in ("out", "report"):
                doc.pop(k, None)
            doc["error_distribution"] = error_distribution(run.result, DEFAULT_BOARD)
            doc["yaml"] = yaml_text
            rt.event("calibration", stage="done", calibration_id=doc["calibration_id"],
                     rms_px=doc["rms_px"], views_used=doc["views_used"])
            return doc
        finally:
            self.running = False
            rt.set_state(State.IDLE, "calibration done")

    def _on_attempt(self, a: Attempt) -> None:
        from calibration.workflow import coverage_doc

        rt = self._rt
        if self._cancel.is_set():
            raise CalibrationError("calibration cancelled (stop)", code="cancelled")
        if rt.shutdown.is_set():
            raise CalibrationError("daemon shutting down", code="cancelled")
        dets = a.detections
        rt.event("calibration", stage="view", attempt=a.number, accepted=a.accepted, reason=a.reason,
                 views=a.views, n_views=a.n_views, image_size=[int(a.left.shape[1]), int(a.left.shape[0])],
                 detections={"left": _corners(dets[0]) if dets else [],
                             "right": _corners(dets[1]) if dets else []},
                 coverage=coverage_doc(a.coverage), hints=a.hints)
        if a.views >= a.n_views and (self._allow_incomplete or a.coverage.corners_complete):
            rt.event("calibration", stage="solving", views=a.views)
        pub = rt.publisher
        if pub is None or not pub.wants(TOPIC_PREVIEW) or a.left.ndim != 2:
            return
        h, w = a.left.shape
        stride = max(1, math.ceil(w / PREVIEW_MAX_WIDTH))
        images = {name: np.ascontiguousarray(img[::stride, ::stride]).astype(np.uint16, copy=False)
                  for name, img in (("left", a.left), ("right", a.right))}
        bit_depth = int(self._d.device.info.get("bit_depth") or 10)
        meta = {"calibration": True, "attempt": a.number, "scan_id": None, "stride": stride,
                "frame_index": 0, "frames": 1, "image_width": int(w), "image_height": int(h),
                "bit_depth": bit_depth}
        try:
            pub.send(encode_preview(images, meta))
        except ScannerError as exc:
            log.error("cannot publish a calibration preview: %s", exc)

    # -- write_calibration ----------------------------------------------------------------------
    def check_write(self, args: dict[str, Any]) -> Any:
        """The held calibration ``write_calibration`` may write (ParameterError / ScannerError)."""
        extra = sorted(set(args) - {"calibration_id"})
        if extra:
            names = ", ".join(k[:32] for k in extra[:5])
            raise ParameterError(f"write_calibration: unknown argument(s) {names} (known: calibration_id)")
        cid = args.get("calibration_id")
        if not isinstance(cid, str) or not cid:
            raise ParameterError("write_calibration needs calibration_id (the id calibrate returned)")
        held = self.held
        if held is None:
            raise ScannerError("no calibration to write: run calibrate first", code="no_calibration")
        if held.calibration_id != cid:
            raise ScannerError(f"calibration {cid[:40]} is not the last result of calibrate "
                               f"({held.calibration_id})", code="no_calibration")
        return held

    def write(self, scanner: Any, calib: Any) -> dict[str, Any]:
        """Store ``calib`` on the unit (verified read-back) and make it the daemon's calibration."""
        from calibration.storage import write_to_device

        back = write_to_device(scanner, calib)
        dev = self._d.device
        try:
            dev.calibration = scanner.calibration
        except ScannerError:
            dev.calibration = back
        self.held = None
        self._rt.event("calibration", stage="written", calibration_id=back.calibration_id)
        return {"written": True, "calibration_id": back.calibration_id,
                "active_calibration_id": dev.calibration.calibration_id}
