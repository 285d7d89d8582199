"""VDI/VDE 2634-2 metrology checks: probing error form PF and size PS (spheres), sphere-spacing
error SD (ball bar), flatness F (planes); positions measured in mm (registered in report order)."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from scanner.errors import ScannerError
from scanner.selftest import metrology as met
from scanner.selftest.context import (
    PositionSet,
    RunContext,
)
from scanner.selftest.registry import (
    register_check,
)
from scanner.selftest.stage import Artefact

__all__ = [
    "check_flatness",
    "check_probing_form",
    "check_probing_size",
    "check_sphere_spacing",
    "measure_ball_bar",
    "measure_plane",
    "measure_sphere",
]

log = logging.getLogger("scanner.selftest")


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
