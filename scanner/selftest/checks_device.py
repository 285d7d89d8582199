"""Device and safety checks: identity and firmware, laser current, temperature, interlock cut-off,
pattern/trigger synchronisation, frame drops (registered in report order)."""

from __future__ import annotations

import logging
import time
from typing import Any

from scanner.errors import ScannerError
from scanner.selftest import analysis as an
from scanner.selftest.context import (
    DeviceProbe,
    RunContext,
    StatusReading,
    _firmware_versions,
    _health,
    _pad,
    _version_tuple,
)
from scanner.selftest.limits import Limit
from scanner.selftest.registry import (
    register_check,
)

__all__ = [
    "check_frame_drops",
    "check_health_trigger_sync",
    "check_identity",
    "check_interlock",
    "check_laser_current",
    "check_temperature",
    "check_trigger_sync",
    "header_disagreement",
]

log = logging.getLogger("scanner.selftest")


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
