"""The self-test checks and the run orchestration (:func:`run_selftest`).

A run goes: identity -> health scan of a plane (trigger sync, fringe modulation, projector
uniformity, decode coverage) -> laser current and temperature (read while the laser has been
working) -> interlock test -> spheres at several distances (PF, PS, epipolar error) ->
ball bar at several distances (SD) -> planes at several distances (F) -> frame drops over
the whole run.  Each check gives a :class:`~scanner.selftest.result.CheckResult` with value,
limit, verdict and a reason a technician understands; a check that cannot be measured is an
``error`` and fails the run (a unit is never passed on a check that did not run).

Every check here is registered with :func:`scanner.selftest.registry.register_check` (id,
display name, group, phase, shipped limit); :func:`run_checks` runs the registered checks of
each phase after that phase's scans, so a new check is one registered function.  The
functions below are defined in report order (the registration order).

What the device must offer (see :class:`DeviceProbe`): ``info`` (serial, model, firmware,
hardware revision), ``status()`` (laser current, temperature, interlock, counters), ``scan()``
-> :class:`~scanner.device.ScanResult` with capture + reconstruction; optional capabilities
(:mod:`scanner.capabilities`, tested with ``isinstance``): :class:`InterlockTest` for the
interlock check (the simulator's runs its simulated fixture), :class:`ExposureControl`
(+ ``capture_flood()``, :class:`SensorIdentity` for the bit depth) for the per-position
exposure, :class:`SceneControl` for the simulator's artefact stage.
"""

from __future__ import annotations

import logging
import math
import platform
import re
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from scanner.capabilities import ExposureControl, InterlockTest, SensorIdentity
from scanner.errors import ParameterError, ScannerError
from scanner.selftest import analysis as an
from scanner.selftest import metrology as met
from scanner.selftest.limits import Limit, Limits, load_limits
from scanner.selftest.registry import (
    CHECK_NAMES,
    check_ids,
    checks_in_phase,
    get_check,
    register_check,
    registered_checks,
)
from scanner.selftest.result import CheckResult, SelftestResult
from scanner.selftest.stage import Artefact, ArtefactStage, default_stage

__all__ = [
    "CHECK_NAMES",
    "DeviceProbe",
    "HealthScan",
    "PositionSet",
    "Progress",
    "RunContext",
    "StatusReading",
    "run_checks",
    "run_selftest",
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


# ----------------------------------------------------------------------------------------------
# device checks
# ----------------------------------------------------------------------------------------------
@register_check("identity", name="Identity and firmware", group="device", phase="identity",
                default_limit={"description": "unit answers with a known model, a serial number and "
                               "firmware >= min_firmware"})
def check_identity(ctx: RunContext) -> None:
    """The unit's serial, model and firmware against ``[identity]`` of the limits (also kept
    as the ``identity`` artifact, ``{}`` when the unit did not answer)."""
    t0 = time.perf_counter()
    try:
        ident = ctx.device.identity()
    except ScannerError as exc:
        ctx.error("identity", f"the unit did not identify itself: {exc.message}", t0)
        ctx.artifacts["identity"] = {}
        return
    ctx.artifacts["identity"] = ident
    cfg = ctx.limits.section("identity")
    models = list(cfg.get("models", []))
    min_fw = str(cfg.get("min_firmware", "0"))
    problems = []
    if not ident["serial"]:
        problems.append("it reports no serial number (EEPROM not programmed?)")
    if models and ident["model"] not in models:
        problems.append(f"model {ident['model']!r} is not one this test is for ({', '.join(models)})")
    fw = ident["firmware"]
    versions = _firmware_versions(fw)
    if not fw or not versions:
        problems.append(f"it reports no firmware version ({fw!r})")
    elif min(_pad(v) for v in versions) < _pad(_version_tuple(min_fw)):
        problems.append(f"firmware {fw} is older than the required {min_fw}: update the firmware first")
    desc = (f"unit {ident['serial'] or '?'} ({ident['model'] or '?'}, firmware {fw or '?'}, "
            f"hardware rev {ident['hardware_revision'] or '?'})")
    limit = Limit("identity", unit="", description=f"model in {models}, firmware >= {min_fw}")
    if problems:
        ctx.add("identity", "fail", fw or None, f"{desc}: " + "; ".join(problems), limit=limit,
                details=ident, t0=t0)
    else:
        ctx.add("identity", "pass", fw, f"{desc} identified", limit=limit, details=ident, t0=t0)


def _status(ctx: RunContext, check_id: str, key: str, what: str) -> tuple[float | None, float]:
    """(``key`` of the status reading, t0); None after recording the error of ``check_id``."""
    st = ctx.status
    if st is None:
        st = StatusReading(None, "it was not read", time.perf_counter())
    if st.values is None:
        ctx.error(check_id, f"the unit's status could not be read: {st.error}", st.t0)
        return None, st.t0
    v = st.values[key]
    if v is None:
        ctx.error(check_id, f"the unit's status reports no {what}", st.t0)
    return v, st.t0


@register_check("laser_current", name="Laser current", group="device", phase="status",
                default_limit={"min": 300.0, "max": 900.0, "unit": "mA"})
def check_laser_current(ctx: RunContext) -> None:
    """Laser current (mA) of the status read right after the health scan."""
    cur, t0 = _status(ctx, "laser_current", "laser_current_ma", "laser current")
    if cur is None:
        return
    lim = ctx.limits.limit("laser_current")
    if lim.passes(cur):
        why = f"laser current {cur:.0f} mA meets the limit {lim.text()}"
    elif lim.max is not None and cur > lim.max:
        why = (f"laser current {cur:.0f} mA is above the {lim.max:g} mA limit: the laser driver runs "
               "too hot (current sense or driver fault) - eye-safety margin lost, do not ship")
    else:
        why = (f"laser current {cur:.0f} mA is below the {lim.min:g} mA limit: weak or failing laser "
               "or driver (dim patterns, poor scans)")
    ctx.judge("laser_current", cur, why, why, details={"laser_current_ma": cur}, t0=t0)


@register_check("temperature", name="Projector temperature", group="device", phase="status",
                default_limit={"min": 10.0, "max": 55.0, "unit": "degC"})
def check_temperature(ctx: RunContext) -> None:
    """Projector temperature (degC) of the status read right after the health scan."""
    temp, t0 = _status(ctx, "temperature", "temperature_c", "temperature")
    if temp is None:
        return
    lim = ctx.limits.limit("temperature")
    if lim.passes(temp):
        why = f"projector temperature {temp:.1f} degC meets the limit {lim.text()}"
    elif lim.max is not None and temp > lim.max:
        why = (f"projector temperature {temp:.1f} degC is above {lim.max:g} degC: cooling or "
               "thermal contact of the laser is faulty")
    else:
        why = f"projector temperature {temp:.1f} degC is below {lim.min:g} degC: sensor faulty?"
    faults = ctx.status.values.get("faults", []) if ctx.status and ctx.status.values else []
    ctx.judge("temperature", temp, why, why, details={"temperature_c": temp, "faults": faults}, t0=t0)


@register_check("interlock", name="Interlock cuts the laser", group="safety", phase="interlock",
                default_limit={"max": 100.0, "unit": "ms"})
def check_interlock(ctx: RunContext) -> None:
    """Opening the interlock with the laser on must cut it within the limit (ms)."""
    t0 = time.perf_counter()
    lim = ctx.limits.limit("interlock")
    timeout_s = max(0.2, 5.0 * float(lim.max or 100.0) / 1000.0)
    try:
        r = ctx.device.interlock_test(timeout_s=timeout_s)
    except ScannerError as exc:
        ctx.error("interlock", f"the interlock test could not run: {exc.message}. The unit's laser "
                  "cut-off is unproven - do not ship it", t0)
        return
    details = {k: v for k, v in r.items() if isinstance(v, (bool, int, float, str, type(None)))}
    if not r.get("laser_was_on", True):
        ctx.add("interlock", "error", None, "the laser did not turn on for the interlock test, so the "
                "cut-off could not be proven; check the projector", details=details, t0=t0)
        return
    cutoff = r.get("cutoff_ms")
    if not r.get("cut_off") or cutoff is None:
        seen = r.get("interlock_seen_open")
        why = ("the unit never saw the interlock open: the interlock switch is stuck closed or its "
               "wiring is shorted" if seen is False else "the laser stayed on although the interlock "
               "opened: the cut-off path is broken")
        ctx.add("interlock", "fail", None, f"opening the interlock did not cut the laser within "
                f"{timeout_s * 1000:.0f} ms - {why}. NOT eye-safe: do not ship", details=details, t0=t0)
        return
    ok = lim.passes(cutoff)
    ctx.add("interlock", "pass" if ok else "fail", float(cutoff),
            f"opening the interlock cut the laser after {cutoff:.1f} ms (limit {lim.text()})" if ok else
            f"the laser went off only {cutoff:.1f} ms after the interlock opened (limit {lim.text()}): "
            "the cut-off is too slow - NOT eye-safe, do not ship", details=details, t0=t0)


# ----------------------------------------------------------------------------------------------
# image checks (health scan of the plane)
# ----------------------------------------------------------------------------------------------
@register_check("trigger_sync", name="Pattern/trigger synchronisation", group="device", phase="health",
                default_limit={"max": 0, "unit": "frames"})
def check_health_trigger_sync(ctx: RunContext) -> None:
    """:func:`check_trigger_sync` on the health scan."""
    h = _health(ctx)
    check_trigger_sync(ctx, h.probe, h.scan.capture, h.scan.counters)


def check_trigger_sync(ctx: RunContext, probe: DeviceProbe, capture: Any,
                       scan_counters: dict[str, Any] | None = None) -> None:
    """Frames of ``capture`` exposed under the wrong pattern (image content and frame headers)
    plus the pairs the driver re-captured (``scan_counters``), judged as ``trigger_sync``."""
    t0 = time.perf_counter()
    seq = capture.sequence
    n = len(seq)
    headers = probe.header_pattern_indices(capture)
    per_cam: dict[str, Any] = {}
    problems: list[str] = []
    bad_frames = 0
    for cam in ("left", "right"):
        frames = getattr(capture, cam)
        img = an.sync_from_images(frames, seq, cam)
        hdr = an.sync_from_headers(headers[cam] if headers else None, cam, n)
        per_cam[cam] = {"image_lag_frames": img.lag_frames, "image_mismatched": img.mismatched,
                        "levels": [round(v, 3) for v in img.levels],
                        "expected": [round(v, 3) for v in img.expected],
                        "header_mismatched": None if hdr is None else hdr.mismatched,
                        "header_lag_frames": None if hdr is None else hdr.lag_frames}
        cam_bad = set(img.mismatched)
        if img.lag_frames != 0 or img.mismatched:
            problems.append(img.detail)
        if hdr is not None and hdr.mismatched:
            problems.append(hdr.detail)
            cam_bad |= set(hdr.mismatched)
        bad_frames += len(cam_bad)
    recovered = int(scan_counters.get("trigger_mismatches", 0)) if scan_counters else 0
    if recovered:
        problems.append(f"the driver saw {recovered} left/right frame pair(s) with different pattern "
                        "indices and had to capture them again")
        bad_frames += recovered
    ctx.artifacts["sync"] = per_cam
    src = "frame headers and image content" if headers else "image content (no frame headers recorded)"
    ok_reason = f"all {2 * n} frames were exposed under their own pattern (checked by {src})"
    bad_reason = ("pattern and camera trigger are out of step: " + "; ".join(problems)
                  + ". Check the trigger cable and the sensor board's trigger delay")
    ctx.judge("trigger_sync", float(bad_frames), ok_reason, bad_reason,
              details={"cameras": per_cam, "headers_checked": headers is not None,
                       "recovered_mismatches": recovered}, t0=t0)


def header_disagreement(headers: dict[str, list[int]]) -> dict[str, Any]:
    """Frames (in trigger order) whose left and right headers carry different pattern indices,
    and the most common right-minus-left offset in sequence positions (+1: right one late)."""
    left, right = list(headers.get("left", [])), list(headers.get("right", []))
    pos = {v: i for i, v in enumerate(left)}
    bad = [i for i in range(min(len(left), len(right))) if left[i] != right[i]]
    offs = [pos[right[i]] - i for i in bad if right[i] in pos]
    lag = max(set(offs), key=offs.count) if offs else 0
    return {"frames": bad, "right_minus_left_frames": int(lag)}




@register_check("frame_drops", name="Frame drop rate", group="device", phase="end",
                default_limit={"max": 0.01, "unit": "fraction"})
def check_frame_drops(ctx: RunContext) -> None:
    """Dropped or corrupted frames / frames delivered over the whole run."""
    n, d = ctx.frames_delivered, ctx.frames_dropped
    if n == 0:
        ctx.error("frame_drops", "no frames were captured during the run")
        return
    rate = d / n
    lim = ctx.limits.limit("frame_drops")
    ctx.judge("frame_drops", rate,
              f"{d} of {n} frames dropped or corrupted over {ctx.scans} scans ({100 * rate:.2f}%, limit "
              f"{lim.text()})",
              f"{d} of {n} frames ({100 * rate:.2f}%) were dropped or corrupted over {ctx.scans} scans "
              f"(limit {100 * float(lim.max or 0):.2f}%): bad USB cable, hub or sensor board",
              details={"dropped": d, "delivered": n, "scans": ctx.scans})



@register_check("fringe_modulation", name="Fringe modulation", group="optics", phase="health",
                default_limit={"min": 0.30, "unit": "ratio"})
def check_modulation(ctx: RunContext) -> None:
    """Median fringe contrast of the health scan (its maps are kept for the checks after it)."""
    t0 = time.perf_counter()
    h = _health(ctx)
    capture = h.scan.capture
    maps = {cam: an.modulation_maps(getattr(capture, cam), capture.sequence, capture.bit_depth)
            for cam in ("left", "right")}
    ctx.artifacts["modulation"] = maps
    med = {cam: m.median_contrast() for cam, m in maps.items()}
    tiles = {cam: m.tile_contrast() for cam, m in maps.items()}
    worst_tile = {cam: float(np.nanmin(t)) if np.isfinite(t).any() else 0.0 for cam, t in tiles.items()}
    value = min(med.values())
    lim = ctx.limits.limit("fringe_modulation")
    weak = min(med, key=lambda c: med[c])
    ok = (f"fringe contrast {value:.2f} (median over the lit field; left {med['left']:.2f}, right "
          f"{med['right']:.2f}) meets the limit {lim.text()}")
    bad = (f"fringe contrast only {value:.2f} in the {weak} camera (limit {lim.text()}; left "
           f"{med['left']:.2f}, right {med['right']:.2f}): the projected stripes are washed out - "
           "projector out of focus, dirty or misted optics, or stray light")
    ctx.judge("fringe_modulation", value, ok, bad, t0=t0,
              details={"median_contrast": med, "worst_tile_contrast": worst_tile,
                       "tiles": {c: np.round(t, 3).tolist() for c, t in tiles.items()}})
    h.maps = maps


def _maps(ctx: RunContext) -> dict[str, an.ModulationMaps]:
    maps = _health(ctx).maps
    if maps is None:
        raise ScannerError("the fringe modulation of the health scan was not measured", code="selftest")
    return maps


@register_check("projector_uniformity", name="Projector uniformity (dead stripes)", group="optics",
                phase="health", default_limit={"max": 20, "unit": "px"})
def check_uniformity(ctx: RunContext) -> None:
    """Largest dim region (px) of the health scan's lit field (dead or dim projector stripes)."""
    t0 = time.perf_counter()
    maps = _maps(ctx)
    zones = {cam: an.find_dead_zones(m.signal, m.lit) for cam, m in maps.items()}
    ctx.artifacts["dead_zones"] = zones
    largest = {cam: (z.regions[0]["area_px"] if z.regions else 0) for cam, z in zones.items()}
    worst_cam = max(largest, key=lambda c: largest[c])
    value = float(largest[worst_cam])
    lim = ctx.limits.limit("projector_uniformity")
    regions = {cam: z.regions[:5] for cam, z in zones.items()}
    z = zones[worst_cam]
    if z.regions:
        r = z.regions[0]
        shape = "vertical stripe" if r["height_px"] >= 3 * r["width_px"] else "patch"
        where = (f"a dark {shape} of {r['width_px']} x {r['height_px']} px ({r['area_px']} px) at "
                 f"u={r['u0']}..{r['u0'] + r['width_px'] - 1}, v={r['v0']}..{r['v0'] + r['height_px'] - 1} "
                 f"in the {worst_cam} image gets only {100 * r['min_ratio']:.0f}% of the light around it")
    else:
        where = "no dark spot or stripe in the projected field"
    ok = f"{where} (largest dim region {value:.0f} px, limit {lim.text()})"
    bad = (f"{where} ({len(z.regions)} dim region(s) in that image; limit {lim.text()}): a projector "
           "stripe segment is dead or dim (VCSEL emitter or mask defect), or the window is dirty there")
    ctx.judge("projector_uniformity", value, ok, bad, t0=t0,
              details={"regions": regions, "dim_area_px": {c: zz.area_px for c, zz in zones.items()},
                       "dim_fraction": {c: zz.fraction for c, zz in zones.items()}})


@register_check("decode_coverage", name="Decode coverage", group="optics", phase="health",
                default_limit={"min": 0.97, "unit": "fraction"})
def check_coverage(ctx: RunContext) -> None:
    """Decoded points / pixels of the health plane that both cameras see lit."""
    h = _health(ctx)
    try:
        _decode_coverage(ctx, h.scan, _maps(ctx), h.artefact, scan_calibration(h.scan, h.scanner))
    except ScannerError as exc:
        ctx.error("decode_coverage", f"decode coverage not measurable: {exc.message}", h.t0)


def _decode_coverage(ctx: RunContext, scan: Any, maps: dict[str, an.ModulationMaps], artefact: Artefact,
                     calib: Any) -> None:
    t0 = time.perf_counter()
    rec = scan.reconstruction
    if rec is None:
        raise ScannerError("the scan was not reconstructed", code="decode_failed")
    cloud = rec.cloud
    pixels = cloud.fields.get("pixel")
    if pixels is None:
        ctx.error("decode_coverage", "the reconstruction gives no left-pixel field, coverage unknown", t0)
        return
    pts = np.asarray(cloud.points, np.float64)
    g = artefact.geometry
    idx = met.segment_plane(pts, g["normal"], g["offset_mm"], band_mm=5.0)
    if len(idx) < 100:
        ctx.add("decode_coverage", "fail", 0.0, f"only {len(idx)} points decoded on the plane at "
                f"{artefact.distance_mm:g} mm: the unit barely decodes (projector, cameras or sync)",
                details={"points": len(cloud)}, t0=t0)
        return
    fit = met.fit_plane(pts[idx], exclude_fraction=0.0)
    cov, missing = an.decode_coverage(pixels, maps["left"].lit, maps["right"].lit, calib, fit.normal,
                                      fit.offset)
    ctx.artifacts["coverage_missing"] = missing
    lim = ctx.limits.limit("decode_coverage")
    n_missing = int(missing.sum())
    if not missing.any() and cov == 0.0:
        ctx.add("decode_coverage", "fail", 0.0, "no pixel of the plane is lit in both cameras: the "
                "projector or a camera delivers no usable light", details={"points": len(cloud)}, t0=t0)
        return
    ok = (f"{100 * cov:.2f}% of the plane seen by both cameras decoded (limit {lim.text()})")
    bad = (f"only {100 * cov:.2f}% of the plane seen by both cameras decoded ({n_missing} pixels "
           f"missing; limit {lim.text()}): weak or wrong stripes (focus, dead segments, trigger) or "
           "a camera problem")
    ctx.judge("decode_coverage", cov, ok, bad, t0=t0,
              details={"missing_px": n_missing, "points": len(cloud), "distance_mm": artefact.distance_mm})


def scan_calibration(scan: Any, scanner: Any) -> Any:
    """The calibration a scan was reconstructed with (the capture's, else the device's)."""
    calib = getattr(scan.capture, "calibration", None)
    return calib if calib is not None else scanner.calibration


def epipolar_measure(scan: Any, calib: Any) -> dict[str, Any]:
    cap = scan.capture
    seq = cap.sequence
    w, b = seq.indices("white"), seq.indices("black")
    if w and b:
        sl = cap.left[w[0]].astype(np.float32) - cap.left[b[0]]
        sr = cap.right[w[0]].astype(np.float32) - cap.right[b[0]]
    else:
        ph = seq.indices("phase")
        sl = cap.left[ph].astype(np.float32).mean(axis=0)
        sr = cap.right[ph].astype(np.float32).mean(axis=0)
    return an.rectified_row_shift(sl, sr, calib)


@register_check("epipolar_error", name="Calibration plausibility (epipolar error)", group="calibration",
                phase="ball_bar", default_limit={"max": 0.3, "unit": "px"})
def check_epipolar(ctx: RunContext) -> None:
    """Largest vertical disparity (px) between the rectified images of the sphere and ball-bar scans."""
    t0 = time.perf_counter()
    valid = [m for m in ctx.epipolar if m["valid"]]
    lim = ctx.limits.limit("epipolar_error")
    if not valid:
        ctx.error("epipolar_error", "no scan with horizontal edges (sphere or ball bar) was usable to "
                  "measure the epipolar error", t0)
        return
    shifts = [abs(m["row_shift_px"]) for m in valid]
    value = max(shifts)
    ctx.artifacts["epipolar"] = valid[int(np.argmax(shifts))]
    ok = (f"scene rows agree between the rectified images within {value:.2f} px (limit {lim.text()}): "
          "the calibration still fits the cameras")
    bad = (f"the rectified images disagree by {value:.2f} px vertically (limit {lim.text()}): the cameras "
           "have moved against each other since calibration (knock, loose mount, thermal) or the "
           "stored calibration is not this unit's - recalibrate")
    ctx.judge("epipolar_error", value, ok, bad, t0=t0,
              details={"row_shifts_px": [m["row_shift_px"] for m in valid],
                       "distances_mm": [m.get("distance_mm") for m in valid]})


# ----------------------------------------------------------------------------------------------
# metrology
# ----------------------------------------------------------------------------------------------
def _cloud_points(scan: Any) -> np.ndarray:
    if scan.reconstruction is None:
        raise ScannerError("the scan was not reconstructed", code="decode_failed")
    return np.asarray(scan.reconstruction.cloud.points, np.float64)


def measure_sphere(ctx: RunContext, scan: Any, art: Artefact) -> met.PositionResult:
    m = ctx.limits.metrology
    band = float(m.get("segment_band_mm", 1.5))
    pts = _cloud_points(scan)
    g = art.geometry
    r = g["diameter_mm"] / 2
    search = r + (4 * band if art.exact else max(4 * band, 0.5 * r + 15.0))
    idx = met.segment_sphere(pts, g["center_mm"], r, band_mm=band, search_mm=search)
    _need_points(ctx, len(idx), art)
    return met.evaluate_sphere(pts[idx], g["diameter_mm"],
                               exclude_fraction=float(m.get("exclude_fraction", 0.003)),
                               position={"distance_mm": art.distance_mm})


def measure_ball_bar(ctx: RunContext, scan: Any, art: Artefact) -> met.PositionResult:
    m = ctx.limits.metrology
    band = float(m.get("segment_band_mm", 1.5))
    pts = _cloud_points(scan)
    g = art.geometry
    r = g["diameter_mm"] / 2
    c = np.asarray(g["centers_mm"], np.float64)
    axis = c[1] - c[0]
    sets = []
    for k in (0, 1):
        idx = met.segment_sphere(pts, c[k], r, band_mm=band, search_mm=r + 4 * band,
                                 exclude_axis=axis if k == 0 else -axis,
                                 exclude_half_angle_deg=float(g.get("rod_half_angle_deg", 0.0)))
        _need_points(ctx, len(idx), art)
        sets.append(pts[idx])
    return met.evaluate_ball_bar(sets[0], sets[1], g["center_distance_mm"],
                                 exclude_fraction=float(m.get("exclude_fraction", 0.003)),
                                 position={"distance_mm": art.distance_mm})


def measure_plane(ctx: RunContext, scan: Any, art: Artefact) -> met.PositionResult:
    m = ctx.limits.metrology
    band = float(m.get("segment_band_mm", 1.5))
    pts = _cloud_points(scan)
    g = art.geometry
    margin = float(m.get("plane_edge_margin_mm", 5.0))
    size = g.get("size_mm") or [0.0, 0.0]
    half = [size[0] / 2 - margin, size[1] / 2 - margin] if min(size) > 4 * margin else None
    idx = met.segment_plane(pts, g["normal"], g["offset_mm"], band_mm=band, center=g.get("center_mm"),
                            half_size_mm=half)
    _need_points(ctx, len(idx), art)
    return met.evaluate_plane(pts[idx], exclude_fraction=float(m.get("exclude_fraction", 0.003)),
                              position={"distance_mm": art.distance_mm})


def _need_points(ctx: RunContext, n: int, art: Artefact) -> None:
    need = int(ctx.limits.metrology.get("min_points", 2000))
    if n < need:
        raise ScannerError(f"only {n} points on the {art.kind.replace('_', ' ')} at {art.distance_mm:g} mm "
                           f"(at least {need} needed): artefact not seen or not decoded", code="artefact")


def _positions_text(res: list[met.PositionResult], key: str, unit: str = "mm") -> str:
    return ", ".join(f"{r.figures[key]:+.3f} {unit} at {r.position['distance_mm']:g} mm" for r in res)



def _measured(ctx: RunContext, kind: str, check_id: str) -> PositionSet | None:
    """The positions of ``kind``, or None after recording ``check_id`` as not measured."""
    ps = ctx.positions.get(kind)
    if ps is None:
        ps = PositionSet(time.perf_counter(), errors=[f"the {kind.replace('_', ' ')} was not scanned"])
    if ps.errors or not ps.results:
        why = "; ".join(ps.errors) if ps.errors else "no position was measured"
        ctx.error(check_id, f"not measured at every position: {why}", ps.t0)
        return None
    return ps


@register_check("probing_form", name="Probing error form PF", group="metrology", phase="sphere",
                default_limit={"max": 0.45, "unit": "mm"})
def check_probing_form(ctx: RunContext) -> None:
    """PF (mm, VDI/VDE 2634-2): the worst sphere form error over the sphere positions."""
    ps = _measured(ctx, "sphere", "probing_form")
    if ps is None:
        return
    results, t0 = ps.results, ps.t0
    per_pos = [r.to_dict() for r in results]
    pf = [r.figures["PF"] for r in results]
    k = int(np.argmax(pf))
    lim = ctx.limits.limit("probing_form")
    at = results[k].position["distance_mm"]
    ctx.judge("probing_form", pf[k],
              f"PF = {pf[k]:.3f} mm (worst of {len(pf)} positions, at {at:g} mm) meets the limit "
              f"{lim.text()}",
              f"PF = {pf[k]:.3f} mm at {at:g} mm exceeds {lim.text()}: the sphere is measured out of "
              "round - noisy or distorted points (focus, calibration distortion, stray light)",
              details={"positions": per_pos, "PF_mm": pf}, t0=t0)


@register_check("probing_size", name="Probing error size PS", group="metrology", phase="sphere",
                default_limit={"min": -0.05, "max": 0.05, "unit": "mm"})
def check_probing_size(ctx: RunContext) -> None:
    """PS (mm): the largest sphere diameter error (signed) over the sphere positions."""
    ps_set = _measured(ctx, "sphere", "probing_size")
    if ps_set is None:
        return
    results, t0 = ps_set.results, ps_set.t0
    per_pos = [r.to_dict() for r in results]
    ps = [r.figures["PS"] for r in results]
    k = int(np.argmax(np.abs(ps)))
    lim = ctx.limits.limit("probing_size")
    at = results[k].position["distance_mm"]
    word = "large" if ps[k] > 0 else "small"
    ctx.judge("probing_size", ps[k],
              f"PS = {ps[k]:+.3f} mm (worst of {len(ps)} positions: {_positions_text(results, 'PS')}) "
              f"meets the limit {lim.text()}",
              f"the sphere is measured {abs(ps[k]):.3f} mm too {word} at {at:g} mm "
              f"(PS limit {lim.text()}; "
              f"{_positions_text(results, 'PS')}): the unit's scale is off - recalibrate",
              details={"positions": per_pos, "PS_mm": ps}, t0=t0)


@register_check("sphere_spacing", name="Sphere-spacing error SD", group="metrology", phase="ball_bar",
                default_limit={"min": -0.15, "max": 0.15, "unit": "mm"})
def check_sphere_spacing(ctx: RunContext) -> None:
    """SD (mm): the largest ball-bar length error (signed) over the ball-bar positions."""
    ps = _measured(ctx, "ball_bar", "sphere_spacing")
    if ps is None:
        return
    results, t0 = ps.results, ps.t0
    per_pos = [r.to_dict() for r in results]
    sd = [r.figures["SD"] for r in results]
    k = int(np.argmax(np.abs(sd)))
    lim = ctx.limits.limit("sphere_spacing")
    at = results[k].position["distance_mm"]
    L = results[k].fit["calibrated_distance_mm"]
    scale = 100.0 * sd[k] / L
    word = "long" if sd[k] > 0 else "short"
    ctx.judge("sphere_spacing", sd[k],
              f"SD = {sd[k]:+.3f} mm (worst of {len(sd)} positions) meets the limit {lim.text()}",
              f"the ball bar is measured {abs(sd[k]):.3f} mm too {word} at {at:g} mm (SD limit "
              f"{lim.text()}; {_positions_text(results, 'SD')}): a length-scale error of {scale:+.2f}% - "
              "the stereo baseline (or focal length) in the calibration is wrong; recalibrate the unit",
              details={"positions": per_pos, "SD_mm": sd, "scale_error_percent": scale}, t0=t0)


@register_check("flatness", name="Flatness measurement error F", group="metrology", phase="plane",
                default_limit={"max": 0.10, "unit": "mm"})
def check_flatness(ctx: RunContext) -> None:
    """F (mm): the worst plane form error over the plane positions."""
    ps = _measured(ctx, "plane", "flatness")
    if ps is None:
        return
    results, t0 = ps.results, ps.t0
    per_pos = [r.to_dict() for r in results]
    f = [r.figures["F"] for r in results]
    k = int(np.argmax(f))
    lim = ctx.limits.limit("flatness")
    at = results[k].position["distance_mm"]
    ctx.judge("flatness", f[k],
              f"F = {f[k]:.3f} mm (worst of {len(f)} positions, at {at:g} mm) meets the limit "
              f"{lim.text()}",
              f"the plane is measured {f[k]:.3f} mm out of flat at {at:g} mm (F limit {lim.text()}): "
              "noisy or bent surfaces - lens distortion calibration, focus or stray light",
              details={"positions": per_pos, "F_mm": f}, t0=t0)
# ----------------------------------------------------------------------------------------------
# exposure per position
# ----------------------------------------------------------------------------------------------
def choose_exposure(ctx: RunContext, scanner: Any, where: str) -> int | None:
    """Lower the unit's exposure (us) until a flood-lit frame no longer saturates, as a factory
    auto-exposure does: matte artefacts near the unit are brighter than skin, for which the
    default exposure is set, and saturated pixels drop out of the decode.

    Needs :class:`~scanner.capabilities.ExposureControl` and ``capture_flood()`` (else: None,
    nothing changed); the full scale comes from :class:`~scanner.capabilities.SensorIdentity`
    (10 bits without it).  "Lit" pixels are those above 10 % of full scale in either camera's flood frame;
    while more than ``plan.exposure_max_saturated`` (default 0.5 %) of them sit at full scale
    the exposure is halved (at most 4 times), then set so the 99th percentile lands at
    ``plan.exposure_target_fraction`` (default 0.85) of full scale - never above the unit's
    own setting.  Returns the exposure chosen; the caller restores the setting.
    """
    plan = ctx.limits.plan
    if not plan.get("auto_exposure", True) or not isinstance(scanner, ExposureControl):
        return None
    base = int(scanner.exposure_us)
    target = float(plan.get("exposure_target_fraction", 0.85))
    max_sat = float(plan.get("exposure_max_saturated", 0.005))
    bits = (scanner.sensor_identity().bit_depth if isinstance(scanner, SensorIdentity) else None) or 10
    full = float(2 ** int(bits) - 1)
    e = base
    steps: list[dict[str, Any]] = []
    for attempt in range(5):
        try:
            imgs = [np.asarray(im, np.float64) for im in scanner.capture_flood()]
        except ScannerError as exc:  # the scan itself will report what is wrong
            if exc.code == "unsupported" and attempt == 0:
                return None  # the backend has no flood frame: nothing changed
            log.warning("%s: no flood frame for the exposure (%s); keeping %d us", where, exc.message, e)
            break
        vals = np.concatenate([im[im > 0.1 * full] for im in imgs])
        if vals.size == 0:
            break
        sat = float((vals >= full).mean())
        p99 = float(np.percentile(vals, 99))
        steps.append({"exposure_us": e, "saturated_fraction": sat, "p99_dn": p99})
        if sat > max_sat and e > 20 and attempt < 4:
            e = max(10, e // 2)
            scanner.exposure_us = e
            continue
        if sat > max_sat:
            break
        if e != base or sat > 0:
            e = int(min(base, max(10, round(e * target * full / max(p99, 1.0)))))
            scanner.exposure_us = e
        break
    ctx.artifacts.setdefault("exposures", []).append({"where": where, "exposure_us": e, "steps": steps})
    if e != base:
        log.info("%s: exposure %d us (the unit's setting %d us saturates)", where, e, base)
    return e


# ----------------------------------------------------------------------------------------------
# orchestration
# ----------------------------------------------------------------------------------------------
def chosen_set(scanner: Any, base_exposure: Any) -> bool:
    """True when ``scanner``'s exposure differs from ``base_exposure`` and must be put back."""
    return (base_exposure is not None and isinstance(scanner, ExposureControl)
            and scanner.exposure_us != base_exposure)


def _scan(ctx: RunContext, probe: DeviceProbe) -> Any:
    scan = probe.scan()
    ctx.count_frames(probe, scan)
    return scan


def _scan_with_exposure(ctx: RunContext, sc: Any, probe: DeviceProbe, where: str) -> tuple[Any, int | None]:
    """Scan with the exposure :func:`choose_exposure` picks for ``where``, then put the unit's
    own exposure back; returns (scan, exposure chosen in us or None)."""
    base_exposure = sc.exposure_us if isinstance(sc, ExposureControl) else None
    try:
        chosen = choose_exposure(ctx, sc, where)
        scan = _scan(ctx, probe)
    finally:
        if chosen_set(sc, base_exposure):
            sc.exposure_us = base_exposure
    return scan, chosen


def run_phase(ctx: RunContext, phase: str) -> None:
    """Run every check registered for ``phase`` (registration order)."""
    for check in checks_in_phase(phase):
        check.run(ctx)


@dataclass
class _Run:
    """What the steps of one :func:`run_checks` share."""

    ctx: RunContext
    scanner: Any
    stage: ArtefactStage
    probe_factory: Callable[[Any], DeviceProbe]
    total: int
    step: int = 0
    unit_cannot_scan: str | None = None
    plane_results: dict[float, met.PositionResult] = field(default_factory=dict)
    plane_errors: list[str] = field(default_factory=list)

    def say(self, msg: str) -> None:
        self.ctx.say(msg, self.step / self.total)
        self.step += 1

    def probe_for(self, sc: Any) -> DeviceProbe:
        """The probe of the unit the stage put in front of the artefact."""
        return self.ctx.device if sc is self.scanner else self.probe_factory(sc)

    def release(self, sc: Any) -> None:
        if sc is not None and sc is not self.scanner:
            self.stage.release(sc)


def _status_step(ctx: RunContext, probe: DeviceProbe) -> None:
    """Read the unit's status once (right after the laser worked) and run the status checks."""
    t0 = time.perf_counter()
    try:
        st = probe.status()
    except ScannerError as exc:
        ctx.status = StatusReading(None, exc.message, t0)
    else:
        ctx.status = StatusReading(st, None, t0)
        ctx.artifacts["status"] = {k: v for k, v in st.items() if k != "raw"}
    run_phase(ctx, "status")


def _health_step(run: _Run, z: float, also_flatness: bool) -> None:
    """The health scan of the plane at ``z`` mm: the health checks, the plane's flatness
    position when ``also_flatness``, then the status checks."""
    ctx = run.ctx
    run.say(f"health scan: plane at {z:g} mm")
    t0 = time.perf_counter()
    sc = None
    try:
        sc, art = run.stage.place(run.scanner, "plane", z)
        probe = run.probe_for(sc)
        scan, chosen = _scan_with_exposure(ctx, sc, probe, f"health plane at {z:g} mm")
        ctx.artifacts["health_exposure_us"] = chosen
        ctx.artifacts["health_capture"] = scan.capture
        ctx.health = HealthScan(sc, probe, scan, art, t0)
        run_phase(ctx, "health")
        if also_flatness:
            try:
                run.plane_results[z] = measure_plane(ctx, scan, art)
            except ScannerError as exc:
                run.plane_errors.append(exc.message)
        # laser current and temperature are read right after the laser has worked
        _status_step(ctx, probe)
    except ScannerError as exc:
        run.unit_cannot_scan = exc.message
        _health_failed(ctx, exc, t0)
    finally:
        run.release(sc)


def _health_failed(ctx: RunContext, exc: ScannerError, t0: float) -> None:
    """The health scan failed: trigger sync fails when that was why, every other health check
    not yet judged is an error, and the status is read (unless already)."""
    done = {c.id for c in ctx.results}
    if exc.code == "trigger_sync" and "trigger_sync" not in done:
        details: dict[str, Any] = {"error": exc.to_dict()}
        headers = getattr(exc, "pattern_indices", None)
        if isinstance(headers, dict):
            # what the frame headers said in the driver's last attempt (trigger order)
            details["pattern_indices"] = headers
            details["projected_indices"] = list(getattr(exc, "projected_indices", []))
            details["header_mismatched"] = header_disagreement(headers)
        ctx.add("trigger_sync", "fail", None, f"the unit cannot deliver a synchronised scan: {exc.message}",
                details=details, t0=t0)
        done.add("trigger_sync")
    for check in checks_in_phase("health"):
        if check.id not in done:
            ctx.error(check.id, f"not measured, the health scan failed: {exc.message}", t0)
    if not any(check.id in done for check in checks_in_phase("status")):
        _status_step(ctx, ctx.device)


def _measure_position(run: _Run, kind: str, z: float, ps: PositionSet) -> None:
    """Place ``kind`` at ``z`` mm, scan it and add its figures (or why not) to ``ps``; sphere
    and ball-bar scans also give an epipolar measurement."""
    ctx = run.ctx
    run.say(f"{kind.replace('_', ' ')} at {z:g} mm")
    sc = None
    try:
        sc, art = run.stage.place(run.scanner, kind, z)
        scan, chosen = _scan_with_exposure(ctx, sc, run.probe_for(sc), f"{kind} at {z:g} mm")
        result = _MEASURE[kind](ctx, scan, art)
        ps.results.append(result)
        if chosen is not None:
            result.position["exposure_us"] = int(chosen)
        if kind in ("sphere", "ball_bar"):
            try:
                e = epipolar_measure(scan, scan_calibration(scan, sc))
                e["distance_mm"] = z
                ctx.epipolar.append(e)
            except (ScannerError, ValueError) as exc:
                log.warning("epipolar measurement failed at %s mm: %s", z, exc)
    except ScannerError as exc:
        ps.errors.append(f"{kind} at {z:g} mm: {exc.message}")
    finally:
        run.release(sc)


_MEASURE: dict[str, Callable[[RunContext, Any, Artefact], met.PositionResult]] = {
    "sphere": measure_sphere, "ball_bar": measure_ball_bar, "plane": measure_plane}


def _metrology_step(run: _Run, kind: str, distances: list[float]) -> None:
    """Every position of ``kind`` (mm), then the checks of that phase."""
    ctx = run.ctx
    ps = PositionSet(time.perf_counter(), errors=list(run.plane_errors) if kind == "plane" else [])
    for z in distances:
        if kind == "plane" and z in run.plane_results:
            ps.results.append(run.plane_results[z])
            continue
        if run.unit_cannot_scan is not None:
            ps.errors.append(f"not scanned, the health scan already failed ({run.unit_cannot_scan})")
            break
        _measure_position(run, kind, z, ps)
    ctx.positions[kind] = ps
    if ps.results and not ps.errors:
        ctx.artifacts.setdefault("metrology", {})[kind] = ps.results
    run_phase(ctx, kind)


def _finish(ctx: RunContext) -> None:
    """A registered check that recorded nothing is an error; results in report order."""
    done = {c.id for c in ctx.results}
    for check in registered_checks():
        if check.id not in done:
            ctx.error(check.id, "the check recorded no result, so it did not run")
    order = {cid: i for i, cid in enumerate(check_ids())}
    ctx.results.sort(key=lambda c: order.get(c.id, len(order)))


def run_checks(scanner: Any, limits: Limits, *, stage: ArtefactStage | None = None,
               progress: Progress | None = None, probe_factory: Callable[[Any], DeviceProbe] = DeviceProbe,
               ) -> RunContext:
    """Run every registered check against ``scanner``, phase by phase (registry.PHASES);
    returns the context with results (report order) and artifacts."""
    ctx = RunContext(limits, progress)
    plan = limits.plan
    stage = stage or default_stage(scanner, limits.artefacts)
    ctx.probe = probe_factory(scanner)
    positions = {kind: [float(v) for v in plan.get(f"{kind}_positions_mm", [])] for kind in METROLOGY_KINDS}
    health_z = float(plan.get("health_plane_mm", 400.0))
    run = _Run(ctx, scanner, stage, probe_factory, total=4 + sum(len(v) for v in positions.values()))
    run.say("identity")
    run_phase(ctx, "identity")
    _health_step(run, health_z, health_z in positions["plane"])
    run.say("interlock test")
    run_phase(ctx, "interlock")
    for kind in METROLOGY_KINDS:
        _metrology_step(run, kind, positions[kind])
    run_phase(ctx, "end")
    stage.close()
    ctx.say("done", 1.0)
    _finish(ctx)
    return ctx


def run_selftest(scanner: Any, limits: Limits | str | None = None, db_url: str | None = None,
                 report_dir: str | None = None, progress: Progress | None = None, *,
                 stage: ArtefactStage | None = None, station: str | None = None, operator: str = "",
                 probe_factory: Callable[[Any], DeviceProbe] = DeviceProbe) -> SelftestResult:
    """Run the factory self-test on an open scanner; the daemon's ``selftest`` command calls this.

    ``limits``: a :class:`Limits`, a path, or None for the shipped ``limits-v1.toml``;
    ``db_url``: SQLAlchemy URL of the results database (None: not recorded); ``report_dir``:
    where the HTML report goes (None: no report); ``progress(message, fraction)``.
    Returns the :class:`SelftestResult` (``passed``, ``to_dict()``).
    """
    from scanner import __version__

    lim = limits if isinstance(limits, Limits) else load_limits(limits)
    started = _now()
    ctx = run_checks(scanner, lim, stage=stage, progress=progress, probe_factory=probe_factory)
    ident = ctx.artifacts.get("identity") or {}
    result = SelftestResult(
        run_id=str(uuid.uuid4()), started_at=started, finished_at=_now(),
        device_url=str(scanner.url),
        unit={k: ident.get(k, "") for k in ("serial", "model", "firmware", "hardware_revision")},
        limits=lim.to_dict(), checks=ctx.results, station=station or platform.node(), operator=operator,
        software={"version": __version__, "python": platform.python_version()}, artifacts=ctx.artifacts)
    if report_dir is not None:
        from scanner.selftest.report import write_report

        result.report_path = str(write_report(result, report_dir))
    if db_url is not None:
        from scanner.selftest.db import ResultsDB

        with ResultsDB(db_url) as db:
            db.record_run(result)
    log.info("selftest %s: %s", result.run_id, result.summary())
    return result
