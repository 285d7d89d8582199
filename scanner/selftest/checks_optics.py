"""Optics and calibration checks of the health scan: fringe modulation, projector uniformity,
decode coverage, epipolar error (registered in report order)."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from scanner.errors import ScannerError
from scanner.selftest import analysis as an
from scanner.selftest import metrology as met
from scanner.selftest.checks_device import check_trigger_sync  # noqa: F401
from scanner.selftest.context import (
    RunContext,
    _health,
)
from scanner.selftest.registry import (
    register_check,
)
from scanner.selftest.stage import Artefact

__all__ = [
    "check_coverage",
    "check_epipolar",
    "check_modulation",
    "check_uniformity",
    "epipolar_measure",
    "scan_calibration",
]

log = logging.getLogger("scanner.selftest")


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
