"""The state of one self-test run that the checks read and write: the device probe, the health
scan, the status reading, the measured artefact positions and the run context (limits, results,
artifacts)."""

from __future__ import annotations

import logging
import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from scanner.capabilities import InterlockTest
from scanner.errors import ParameterError, ScannerError
from scanner.selftest import analysis as an
from scanner.selftest import metrology as met
from scanner.selftest.limits import Limit, Limits
from scanner.selftest.registry import (
    get_check,
)
from scanner.selftest.result import CheckResult
from scanner.selftest.stage import Artefact

__all__ = [
    "METROLOGY_KINDS",
    "DeviceProbe",
    "HealthScan",
    "PositionSet",
    "Progress",
    "RunContext",
    "StatusReading",
]

log = logging.getLogger("scanner.selftest")

Progress = Callable[[str, float], None]

#: the artefacts measured after the interlock test, in run order (also their phase names)
METROLOGY_KINDS = ("sphere", "ball_bar", "plane")


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _version_tuple(text: str) -> tuple[int, ...]:
    """The first dotted number in ``text`` as a tuple (``"projector sim-1.0.2"`` -> (1, 0, 2))."""
    m = re.search(r"\d+(?:\.\d+)*", str(text))
    return tuple(int(p) for p in m.group(0).split(".")) if m else ()


def _pad(v: tuple[int, ...], n: int = 4) -> tuple[int, ...]:
    return tuple(v) + (0,) * max(0, n - len(v))


def _firmware_versions(text: str) -> list[tuple[int, ...]]:
    """Every dotted version in a firmware string (one per component, e.g. projector and board)."""
    return [tuple(int(p) for p in m.split(".")) for m in re.findall(r"\d+(?:\.\d+)+", str(text))]


def _first(d: dict[str, Any], *names: str) -> Any:
    for n in names:
        cur: Any = d
        for part in n.split("."):
            if isinstance(cur, dict) and part in cur:
                cur = cur[part]
            else:
                cur = None
                break
        if cur is not None:
            return cur
    return None


# ----------------------------------------------------------------------------------------------
# the device boundary
# ----------------------------------------------------------------------------------------------
class DeviceProbe:
    """Reads what the checks need from a :class:`~scanner.device.Scanner` (any backend).

    Subclass to adapt a backend whose status keys differ; the defaults understand the names
    listed in each method.
    """

    def __init__(self, scanner: Any) -> None:
        self.scanner = scanner

    def identity(self) -> dict[str, Any]:
        info = self.scanner.info
        d = info.to_dict() if hasattr(info, "to_dict") else dict(info)
        return {"serial": str(d.get("serial", "")), "model": str(d.get("model", "")),
                "firmware": str(d.get("firmware", "")),
                "hardware_revision": str(d.get("hardware_revision", "")),
                "backend": str(d.get("backend", "")), "url": str(d.get("url", ""))}

    def status(self) -> dict[str, Any]:
        """Normalised status: ``laser_current_ma``, ``temperature_c``, ``interlock_closed``,
        ``laser_on``, ``faults`` (list) plus the raw status under ``raw``."""
        raw = self.scanner.status()
        cur = _first(raw, "laser_current_ma", "laser.current_ma", "projector.laser_current_ma",
                     "laser_current_measured_ma", "projector.laser.current_ma")
        temp = _first(raw, "temperature_c", "laser_temperature_c", "projector.temperature_c",
                      "laser.temperature_c", "projector.laser_temperature_c")
        inter = _first(raw, "interlock_closed", "projector.interlock_closed", "interlock",
                       "projector.interlock")
        if isinstance(inter, str):
            inter = inter.lower() in ("closed", "ok", "1", "true")
        laser_on = _first(raw, "laser_on", "projector.laser_on", "laser.on")
        faults = _first(raw, "faults", "projector.faults", "fault_flags") or []
        return {"laser_current_ma": None if cur is None else float(cur),
                "temperature_c": None if temp is None else float(temp),
                "interlock_closed": None if inter is None else bool(inter),
                "laser_on": None if laser_on is None else bool(laser_on),
                "faults": list(faults) if isinstance(faults, (list, tuple)) else [str(faults)],
                "raw": raw}

    def interlock_test(self, timeout_s: float = 0.5) -> dict[str, Any]:
        """Open the interlock with the laser on and time the cut-off.

        Returns ``laser_was_on``, ``cut_off`` (bool), ``cutoff_ms`` (None if never),
        ``interlock_seen_open`` and ``method``, from the backend's ``interlock_test`` (the
        factory fixture's actuator; ``sim://`` units simulate it), which a backend declares
        by inheriting :class:`~scanner.capabilities.InterlockTest`.
        """
        if isinstance(self.scanner, InterlockTest):
            r = dict(self.scanner.interlock_test(timeout_s=timeout_s))
            r.setdefault("method", "device interlock_test")
            return r
        raise ScannerError(
            f"{self.scanner.url}: the backend offers no interlock test "
            "(needs Scanner.interlock_test(timeout_s))", code="unsupported")

    def scan(self) -> Any:
        from scanner.reconstruct import metrology_params

        return self.scanner.scan(reconstruct=True, params=metrology_params())

    @staticmethod
    def header_pattern_indices(capture: Any) -> dict[str, list[int]] | None:
        """Per camera, the pattern index each frame's header carried (None if not recorded)."""
        md = getattr(capture, "metadata", {}) or {}
        for key in ("pattern_indices", "frame_pattern_indices"):
            v = md.get(key)
            if isinstance(v, dict) and "left" in v and "right" in v:
                return {"left": [int(x) for x in v["left"]], "right": [int(x) for x in v["right"]]}
        headers = md.get("frame_headers") or md.get("frames_meta")
        if isinstance(headers, dict) and "left" in headers:
            return {cam: [int(h.get("pattern_index", h.get("pattern", -1))) for h in headers[cam]]
                    for cam in ("left", "right")}
        return None

    @staticmethod
    def frame_counts(scan: Any) -> tuple[int, int]:
        """(dropped or re-sent frames, frames delivered) of one scan."""
        c = dict(getattr(scan, "counters", {}) or {})
        dropped = 0
        for k, v in c.items():
            bad_word = any(w in k for w in ("drop", "lost", "missing", "crc", "duplicate", "incomplete"))
            if bad_word and isinstance(v, (int, float)):
                dropped += int(v)
        cap = scan.capture
        delivered = int(cap.left.shape[0] + cap.right.shape[0])
        return dropped, delivered


# ----------------------------------------------------------------------------------------------
# run context
# ----------------------------------------------------------------------------------------------
@dataclass
class HealthScan:
    """The health scan of the plane: the unit that scanned it (``scanner``, ``probe``), the
    :class:`~scanner.device.ScanResult`, the placed plane ``artefact``, ``t0`` (perf-counter
    time the health step began, s) and the modulation ``maps`` (set by the fringe check)."""

    scanner: Any
    probe: DeviceProbe
    scan: Any
    artefact: Artefact
    t0: float
    maps: dict[str, an.ModulationMaps] | None = None


@dataclass
class StatusReading:
    """The unit's status read once after the health scan: ``values`` (:meth:`DeviceProbe.status`)
    or ``error`` (why it could not be read), ``t0`` (perf-counter time before the read, s)."""

    values: dict[str, Any] | None
    error: str | None
    t0: float


@dataclass
class PositionSet:
    """Every position of one artefact kind: ``results``, ``errors`` (positions not measured)
    and ``t0`` (perf-counter time the kind's scans began, s)."""

    t0: float
    results: list[met.PositionResult] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


@dataclass
class RunContext:
    """State of one run: limits, results so far, scans, report artifacts, and what the phases
    measured for the checks to judge (``probe``, ``health``, ``status``, ``positions``,
    ``epipolar``)."""

    limits: Limits
    progress: Progress | None = None
    results: list[CheckResult] = field(default_factory=list)
    artifacts: dict[str, Any] = field(default_factory=dict)
    frames_dropped: int = 0
    frames_delivered: int = 0
    scans: int = 0
    probe: DeviceProbe | None = None
    health: HealthScan | None = None
    status: StatusReading | None = None
    positions: dict[str, PositionSet] = field(default_factory=dict)
    epipolar: list[dict[str, Any]] = field(default_factory=list)

    @property
    def device(self) -> DeviceProbe:
        """The probe of the unit under test (ParameterError when the run has none)."""
        if self.probe is None:
            raise ParameterError("the self-test run has no device probe")
        return self.probe

    def say(self, msg: str, frac: float) -> None:
        log.info("selftest: %s", msg)
        if self.progress is not None:
            try:
                self.progress(msg, max(0.0, min(1.0, frac)))
            except Exception:  # a broken progress callback must not break the test
                log.exception("progress callback failed")

    def add(self, check_id: str, status: str, value: Any, reason: str, *, limit: Limit | None = None,
            details: dict[str, Any] | None = None, t0: float | None = None,
            unit: str | None = None) -> CheckResult:
        check = get_check(check_id)
        lim = limit if limit is not None else self.limits.limit(check_id)
        c = CheckResult(check_id, check.name, check.group, status, value,
                        unit if unit is not None else lim.unit, lim.to_dict(), reason, details or {},
                        0.0 if t0 is None else time.perf_counter() - t0)
        self.results.append(c)
        log.log(logging.INFO if c.passed else logging.WARNING, "check %s: %s - %s", check_id, status, reason)
        return c

    def judge(self, check_id: str, value: float | None, ok_reason: str, bad_reason: str, *,
              details: dict[str, Any] | None = None, t0: float | None = None) -> CheckResult:
        lim = self.limits.limit(check_id)
        if value is None or not math.isfinite(float(value)):
            return self.add(check_id, "error", None, bad_reason, details=details, t0=t0)
        ok = lim.passes(value)
        return self.add(check_id, "pass" if ok else "fail", float(value), ok_reason if ok else bad_reason,
                        details=details, t0=t0)

    def error(self, check_id: str, reason: str, t0: float | None = None,
              details: dict[str, Any] | None = None) -> CheckResult:
        return self.add(check_id, "error", None, reason, details=details, t0=t0)

    def count_frames(self, probe: DeviceProbe, scan: Any) -> None:
        d, n = probe.frame_counts(scan)
        self.frames_dropped += d
        self.frames_delivered += n
        self.scans += 1


def _fmt(v: float, nd: int = 3) -> str:
    return f"{v:.{nd}f}"


def _health(ctx: RunContext) -> HealthScan:
    if ctx.health is None:
        raise ScannerError("no health scan was taken", code="selftest")
    return ctx.health
