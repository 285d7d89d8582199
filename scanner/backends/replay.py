"""``replay://CAPTURE_DIR[,CAPTURE_DIR...]?rate=HZ&loop=1``: recorded captures played back.

A ``.mcap`` path (a ROS 2 MCAP recording with raw frames, scanner/mcap_io.py) stands for every
scan in it; its sequence and calibration come from the file's attachments unless
``sequence=FILE.json`` / ``calibration=FILE`` are given.

Like librealsense's playback device: the capture folders (docs/formats.md) are read once at
open and each :meth:`~scanner.device.Scanner.capture` returns the next one, paced at device
speed (``rate`` = sensor frame rate in frames/s, default 120; a 14-frame capture then takes
14/120 s = 117 ms; ``rate=0`` plays as fast as possible), so the daemon and the benchmarks run
the same pipeline as with hardware.  ``loop=1`` (default) starts again after the last folder;
with ``loop=0`` the capture after the last raises a ScannerError with code ``end_of_replay``.
``calibration=PATH`` overrides the folders' calibration.yaml; ``timeout=S`` (s, default 5) bounds
a capture as on hardware.  ``preload=0`` keeps no frames in memory: every folder is read and
checked once at open, then read again from disk (PNG decoded) each time it is played, so the
process holds at most the capture in flight instead of every folder's uint16 frames (a 1280x800
18-frame capture is 70 MB decoded); the decoding counts in the capture time (the pacing sleep is
shortened by it).  ``preload=1`` (default) decodes every folder once at open.  MCAP recordings
are always held in memory.  Device timestamps are
synthesised from the host clock at the replay rate (us).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from scanner.calib import StereoCalibration, load_calibration
from scanner.capture import Capture, read_capture
from scanner.device import DeviceInfo, Scanner, ScanResult
from scanner.errors import CalibrationError, CaptureFormatError, ParameterError, ScannerError
from scanner.patterns import Sequence
from scanner.registry import DeviceURL

__all__ = ["ReplayScanner", "open_replay_scanner"]

log = logging.getLogger("scanner.device.replay")


class ReplayScanner(Scanner):
    """Plays capture folders back (see module docstring)."""

    backend = "replay"

    def __init__(self, url: str, folders: list[Path], *, rate_hz: float = 120.0, loop: bool = True,
                 calibration: StereoCalibration | None = None, timeout_s: float = 5.0,
                 sequence: Sequence | None = None, preload: bool = True) -> None:
        super().__init__(url, timeout_s=timeout_s)
        if not folders:
            raise ParameterError(f"{url}: replay:// needs at least one capture folder")
        self.rate_hz = float(rate_hz)
        self.loop = bool(loop)
        self.preload = bool(preload)
        #: one per replayed scan; with ``preload=0`` a folder's entry has its frames dropped
        #: (stride-0 zero arrays), read again by :meth:`_capture`
        self.captures: list[Capture] = []
        self._lazy: list[bool] = []
        sources: list[Path] = []
        for f in folders:
            if f.suffix.lower() == ".mcap":  # an MCAP recording with raw frames: every scan in it
                from scanner.mcap_io import mcap_captures

                caps = mcap_captures(f, calibration=calibration, sequence=sequence)
                lazy = False
            else:
                caps = [read_capture(f, calibration=calibration)]  # read once: every defect now
                lazy = not self.preload
            for cap in caps:
                if lazy:  # keep the header, drop the frames: read again when played
                    cap = _header_only(cap)
                for arr in (cap.left, cap.right):
                    arr.flags.writeable = False  # shared by every replayed scan: nobody may edit it
                self.captures.append(cap)
                self._lazy.append(lazy)
                sources.append(f)
        first = self.captures[0]
        for f, cap in zip(sources[1:], self.captures[1:]):
            if cap.image_size != first.image_size:
                raise CaptureFormatError(f"{f}: image size {cap.image_size} differs from {folders[0]}'s "
                                         f"{first.image_size}")
        self.folders = folders
        self._sources = sources
        self._index = 0
        self._next_start = 0.0
        self.played = 0
        calib = first.calibration
        serial = (calib.metadata.get("device_serial") if calib is not None else None) or \
            str(first.metadata.get("device_serial", "REPLAY"))
        self._serial = serial

    def _info(self) -> DeviceInfo:
        return DeviceInfo(self.url, self.backend, self._serial, firmware="replay",
                          extra={"folders": [str(f) for f in self.folders], "rate_hz": self.rate_hz,
                                 "loop": self.loop})

    def _calibration(self) -> StereoCalibration:
        calib = self.captures[0].calibration
        if calib is None:
            raise CalibrationError(f"{self.url}: the capture has no calibration.yaml (pass calibration=)")
        return calib

    def _sequence(self) -> Sequence:
        return self.captures[0].sequence

    def _capture(self, *, timeout_s: float) -> Capture:
        if self._index >= len(self.captures):
            if not self.loop:
                raise ScannerError(f"{self.url}: end of the recording ({len(self.captures)} capture(s))",
                                   code="end_of_replay")
            self._index = 0
        src = self.captures[self._index]
        lazy = self._lazy[self._index]
        self._index += 1
        n = len(src.sequence)
        duration = n / self.rate_hz if self.rate_hz > 0 else 0.0
        if duration > timeout_s:
            from scanner.errors import DeviceTimeoutError

            raise DeviceTimeoutError(f"{self.url}: a {n}-frame capture at {self.rate_hz:g} fps takes "
                                     f"{duration:.3f} s, beyond the {timeout_s:g} s timeout")
        # the sensor cannot start before the previous sequence ended
        start = max(time.monotonic(), self._next_start)
        t0_us = time.time_ns() // 1000 + int((start - time.monotonic()) * 1e6)
        end = start + duration
        left, right = src.left, src.right
        if lazy:  # read from disk now; the decoding is part of the capture's duration
            cap = read_capture(self._sources[self._index - 1], calibration=src.calibration)
            left, right = cap.left, cap.right
            del cap
        delay = end - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self._next_start = end
        self.played += 1
        meta: dict[str, Any] = dict(src.metadata)
        period_us = 1e6 / self.rate_hz if self.rate_hz > 0 else 0.0
        meta.update({"replay_source": str(self._sources[self._index - 1]), "replay_count": self.played,
                     "device_timestamps_us": [t0_us + round(i * period_us) for i in range(n)]})
        return Capture(src.sequence, left, right, src.calibration, src.bit_depth, meta)

    def _scan(self, *, timeout_s: float) -> ScanResult:
        """As every backend: the device timestamps (us) and the sequence's device duration (ms)."""
        result = super()._scan(timeout_s=timeout_s)
        ts = [int(t) for t in result.capture.metadata.get("device_timestamps_us", [])]
        result.device_timestamps_us = ts
        if ts and self.rate_hz > 0:
            result.timings_ms["device_sequence"] = (ts[-1] - ts[0]) / 1e3 + 1e3 / self.rate_hz
        return result

    def _status(self) -> dict[str, Any]:
        return {"url": self.url, "backend": self.backend, "played": self.played,
                "captures": len(self.captures), "rate_hz": self.rate_hz, "preload": self.preload}


def _header_only(cap: Capture) -> Capture:
    """``cap`` without its frames: read-only stride-0 zero arrays of the same shape (no memory)."""
    empty = np.broadcast_to(np.zeros((), cap.left.dtype), cap.left.shape)
    return Capture(cap.sequence, empty, empty, cap.calibration, cap.bit_depth, dict(cap.metadata))


def open_replay_scanner(url: str, parsed: DeviceURL, **kwargs: Any) -> ReplayScanner:
    """Registry opener for ``replay://`` (see module docstring for the parameters)."""
    parsed.check_keys({"rate", "loop", "calibration", "timeout", "sequence", "preload"})
    folders = [Path(p) for p in parsed.location.split(",") if p.strip()]
    if not folders:
        raise ParameterError(f"{url}: name at least one capture folder: replay://DIR[,DIR...]")
    rate = parsed.get_float("rate", 120.0, 0.0, 100000.0, " fps")
    loop = parsed.get_bool("loop", True)
    kwargs.setdefault("preload", parsed.get_bool("preload", True))
    kwargs.setdefault("timeout_s", parsed.get_float("timeout", 5.0, 0.1, 600.0, " s"))
    calib = None
    if "calibration" in parsed.params:
        calib = load_calibration(parsed.params["calibration"])
    seq = None
    if "sequence" in parsed.params:
        import json

        try:
            seq = Sequence.from_dict(json.loads(Path(parsed.params["sequence"]).read_text()),
                                     source=parsed.params["sequence"])
        except (OSError, json.JSONDecodeError) as exc:
            raise CaptureFormatError(f"{url}: sequence={parsed.params['sequence']}: {exc}") from exc
    return ReplayScanner(url, folders, rate_hz=rate, loop=loop, calibration=calib, sequence=seq, **kwargs)
