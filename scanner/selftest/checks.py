"""The self-test run orchestration (:func:`run_selftest`) and the built-in checks' home.

The checks live in :mod:`~scanner.selftest.checks_device`, :mod:`~scanner.selftest.checks_optics`
and :mod:`~scanner.selftest.checks_metrology` (imported here in report order, which registers
them); the run state in :mod:`~scanner.selftest.context`.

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
import platform
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.capabilities import ExposureControl, SensorIdentity
from scanner.errors import ScannerError
from scanner.selftest import metrology as met

# isort: off
# the built-in checks, registered in report order by importing their modules in this order
from scanner.selftest import checks_device, checks_optics, checks_metrology  # noqa: F401
# isort: on
from scanner.selftest.checks_device import check_trigger_sync, header_disagreement
from scanner.selftest.checks_metrology import measure_ball_bar, measure_plane, measure_sphere
from scanner.selftest.checks_optics import epipolar_measure, scan_calibration
from scanner.selftest.context import (
    METROLOGY_KINDS,
    DeviceProbe,
    HealthScan,
    PositionSet,
    Progress,
    RunContext,
    StatusReading,
    _now,
)
from scanner.selftest.limits import Limits, load_limits
from scanner.selftest.registry import (
    CHECK_NAMES,
    check_ids,
    checks_in_phase,
    registered_checks,
)
from scanner.selftest.result import SelftestResult
from scanner.selftest.stage import Artefact, ArtefactStage, default_stage

__all__ = [
    "CHECK_NAMES",
    "DeviceProbe",
    "HealthScan",
    "PositionSet",
    "Progress",
    "RunContext",
    "StatusReading",
    "check_trigger_sync",
    "choose_exposure",
    "epipolar_measure",
    "header_disagreement",
    "measure_ball_bar",
    "measure_plane",
    "measure_sphere",
    "run_checks",
    "run_selftest",
    "scan_calibration",
]


log = logging.getLogger("scanner.selftest")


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
