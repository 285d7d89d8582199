"""``scanner record --format mcap``: the daemon's stream into one ROS 2 MCAP file.

Clouds become ``sensor_msgs/msg/PointCloud2``, raw frames (when the daemon publishes them,
``publish_raw``; ``--frames`` subscribes to them) ``sensor_msgs/msg/Image``, the device
calibration ``CameraInfo`` for both cameras, events JSON strings (scanner/mcap_io.py,
docs/formats.md).  The file appears atomically when recording stops (count, duration, Ctrl-C).
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Any

from scanner.errors import ParameterError, ScannerError

__all__ = ["mcap_path", "record_mcap"]

log = logging.getLogger("scanner.record")


def mcap_path(out: Path) -> Path:
    """``--out`` as an MCAP file: ``X.mcap`` itself, or ``DIR/recording_<UTC time>.mcap``."""
    if out.suffix.lower() == ".mcap":
        if out.is_dir():
            raise ParameterError(f"--out {out}: is a folder, expected an .mcap file name")
        return out
    if out.exists() and not out.is_dir():
        raise ParameterError(f"--out {out}: expected an .mcap file name or a folder")
    return out / time.strftime("recording_%Y%m%d-%H%M%S.mcap", time.gmtime())


def record_mcap(client: Any, out: Path, *, count: int | None, duration_s: float | None,
                request: str | None, rate_hz: float | None = None, quiet: bool = False,
                frames: bool = False) -> dict[str, Any]:
    """Record ``client``'s stream into an MCAP file (see module docstring); returns a summary."""
    from scanner.mcap_io import McapRecorder
    from scanner.stream import CloudMessage, FramesMessage

    path = mcap_path(out)

    def calibration() -> Any:
        try:
            return client.get_calibration()
        except ScannerError as exc:  # not open yet, or uncalibrated: clouds are still recorded
            log.info("no calibration from the daemon yet (%s)", exc)
            return None

    calib = calibration()
    asked_again = False
    status = client.status()
    meta = {"endpoint": str(client.endpoint), "device_serial": str(status.get("device_serial", ""))}
    saved = failed = nframes = 0
    with McapRecorder(path, calibration=calib, metadata=meta) as rec:
        sub = client.subscribe(events=True, frames=frames, timeout_s=1.0)
        if request == "count":
            client.request("scan", {"count": int(count or 1)})
        elif request == "continuous":
            client.start_continuous(rate_hz)
        end = None if duration_s is None else time.monotonic() + duration_s
        try:
            while (count is None or saved < count) and (end is None or time.monotonic() < end):
                left = 1.0 if end is None else min(1.0, max(end - time.monotonic(), 0.0))
                msg = sub.poll(left)  # a quiet second leaves the subscription open: nothing lost
                if msg is None:
                    continue
                if isinstance(msg, CloudMessage):
                    if rec.calibration is None and not asked_again:  # the unit is open by now
                        asked_again = True
                        rec.set_calibration(calibration())
                        if rec.calibration is None:
                            log.warning("the daemon has no calibration: recording without CameraInfo")
                    rec.write_cloud(msg.cloud, msg.header)
                    saved += 1
                    if not quiet:
                        print(f"scan {msg.scan_id}: {len(msg.cloud)} points -> {path.name}", file=sys.stderr)
                elif isinstance(msg, FramesMessage):
                    rec.write_frames(msg.left, msg.right, msg.header)
                    nframes += msg.left.shape[0]
                else:
                    rec.write_event(msg)
                    failed += msg.get("type") == "scan_failed"
        finally:
            sub.close()
            if request == "continuous":
                client.stop()
    return {"ok": True, "saved": saved, "failed": failed, "frames": nframes, "dropped": client.dropped,
            "out": str(path)}
