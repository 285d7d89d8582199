"""VDI/VDE 2634 Part 2 style acceptance figures from point clouds (all lengths in mm).

The guideline fixes the method; the maker states the limits (``limits-v1.toml``).  Figures:

``PF`` probing error form
    Range of the radial residuals ``|p_i - c| - r`` of the points on a sphere artefact to the
    least-squares (Gaussian) sphere fitted with free radius: ``PF = max(res) - min(res)``.
``PS`` probing error size
    Fitted minus calibrated diameter: ``PS = 2 r - D_cal`` (signed).
``SD`` sphere-spacing error
    Ball bar: distance of the two least-squares sphere centres (free radius each) minus the
    calibrated centre distance: ``SD = |c_1 - c_2| - L_cal`` (signed).
``F`` flatness measurement error
    Range of the signed distances of the points on a plane artefact to the least-squares plane
    (orthogonal distances): ``F = max(d) - min(d)``.

As the guideline allows, up to 0.3 % of the points may be left out: the fit is made on all
points, the ``floor(0.003 n)`` points with the largest absolute residual are removed, the fit
is repeated on the rest and the figure is computed from the rest (one pass, see
:func:`fit_sphere` / :func:`fit_plane`).  Each figure is evaluated at several artefact
positions in the working volume; the characteristic value of the unit is the worst one.

Pure numpy; points are ``(n, 3)`` arrays in any Cartesian frame in mm (the left camera's).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.errors import ParameterError

__all__ = [
    "DEFAULT_EXCLUDE_FRACTION",
    "BallBarResult",
    "PlaneFit",
    "PositionResult",
    "SphereFit",
    "evaluate_ball_bar",
    "evaluate_plane",
    "evaluate_sphere",
    "fit_plane",
    "fit_sphere",
    "fit_sphere_algebraic",
    "flatness_error",
    "probing_error_form",
    "probing_error_size",
    "segment_plane",
    "segment_sphere",
    "sphere_spacing_error",
    "worst",
]

log = logging.getLogger("scanner.selftest.metrology")

#: fraction of points the guideline allows to exclude as outliers (0.3 %)
DEFAULT_EXCLUDE_FRACTION = 0.003


def _as_points(points: Any, min_points: int, what: str) -> np.ndarray:
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{what}: points are not numeric") from exc
    if p.ndim != 2 or p.shape[1] != 3:
        raise ParameterError(f"{what}: points must be an (n, 3) array in mm, got shape {p.shape}")
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < min_points:
        raise ParameterError(f"{what}: {len(p)} finite points, at least {min_points} needed")
    return p


def _n_excluded(n: int, fraction: float) -> int:
    if not (0.0 <= fraction <= 0.003 + 1e-12):
        raise ParameterError(
            f"outlier fraction {fraction:g} is outside [0, 0.003] (VDI/VDE 2634-2 allows 0.3 %)"
        )
    return math.floor(fraction * n + 1e-9)


# ----------------------------------------------------------------------------------------------
# sphere
# ----------------------------------------------------------------------------------------------
@dataclass
class SphereFit:
    """A least-squares sphere: centre (mm), radius (mm) and the residuals of the kept points.

    ``residuals``: radial residual ``|p - c| - r`` (mm) of each kept point; ``kept``: boolean mask
    over the input points (False for the excluded outliers); ``n_excluded`` points were dropped.
    """

    center: np.ndarray
    radius: float
    residuals: np.ndarray
    kept: np.ndarray
    n_points: int
    n_excluded: int
    iterations: int

    @property
    def diameter(self) -> float:
        return 2.0 * self.radius

    @property
    def form_error(self) -> float:
        """Range of the radial residuals (mm): the probing error form PF."""
        return float(self.residuals.max() - self.residuals.min())

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals ** 2)))

    def to_dict(self) -> dict[str, Any]:
        return {"center_mm": [float(v) for v in self.center], "radius_mm": float(self.radius),
                "diameter_mm": self.diameter, "rms_mm": self.rms, "form_mm": self.form_error,
                "n_points": int(self.n_points), "n_excluded": int(self.n_excluded)}


def fit_sphere_algebraic(points: Any) -> tuple[np.ndarray, float]:
    """Linear (algebraic) sphere fit: a starting value for :func:`fit_sphere`.

    Solves ``|p|^2 = 2 c.p + (r^2 - |c|^2)`` in the least-squares sense on centred data.
    """
    p = _as_points(points, 4, "sphere fit")
    mu = p.mean(axis=0)
    q = p - mu
    A = np.column_stack([2.0 * q, np.ones(len(q))])
    b = np.sum(q * q, axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:3]
    r2 = sol[3] + float(c @ c)
    if not np.isfinite(r2) or r2 <= 0:
        raise ParameterError("sphere fit: points do not determine a sphere (degenerate set)")
    return c + mu, float(math.sqrt(r2))


def _gauss_sphere(p: np.ndarray, c0: np.ndarray, r0: float, max_iter: int = 50,
                  tol: float = 1e-10) -> tuple[np.ndarray, float, int]:
    """Geometric least-squares sphere (minimises sum (|p - c| - r)^2) by Gauss-Newton."""
    c = c0.astype(np.float64).copy()
    r = float(r0)
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - reported
        d = p - c
        dist = np.sqrt(np.sum(d * d, axis=1))
        dist = np.maximum(dist, 1e-12)
        res = dist - r
        J = np.column_stack([-d / dist[:, None], -np.ones(len(p))])
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        c += step[:3]
        r += float(step[3])
        if float(np.max(np.abs(step))) < tol * max(1.0, abs(r)):
            break
    if not (np.all(np.isfinite(c)) and math.isfinite(r) and r > 0):
        raise ParameterError("sphere fit did not converge (degenerate point set)")
    return c, r, it


def fit_sphere(points: Any, *, exclude_fraction: float = DEFAULT_EXCLUDE_FRACTION) -> SphereFit:
    """Least-squares (Gaussian) sphere with free radius, after VDI/VDE 2634-2.

    Fit all points; drop the ``floor(exclude_fraction * n)`` points with the largest absolute
    radial residual (at most 0.3 %); fit again on the rest.  The residuals returned are those of
    the kept points to the second fit.
    """
    p = _as_points(points, 10, "sphere fit")
    c0, r0 = fit_sphere_algebraic(p)
    c, r, it1 = _gauss_sphere(p, c0, r0)
    kept = np.ones(len(p), bool)
    n_ex = _n_excluded(len(p), exclude_fraction)
    if n_ex:
        res = np.sqrt(np.sum((p - c) ** 2, axis=1)) - r
        worst_idx = np.argpartition(-np.abs(res), n_ex - 1)[:n_ex]
        kept[worst_idx] = False
        c, r, it2 = _gauss_sphere(p[kept], c, r)
        it1 += it2
    res = np.sqrt(np.sum((p[kept] - c) ** 2, axis=1)) - r
    return SphereFit(c, r, res, kept, len(p), n_ex, it1)


def probing_error_form(points: Any, *, exclude_fraction: float = DEFAULT_EXCLUDE_FRACTION) -> float:
    """PF (mm): range of the radial residuals to the least-squares sphere."""
    return fit_sphere(points, exclude_fraction=exclude_fraction).form_error


def probing_error_size(points: Any, calibrated_diameter_mm: float, *,
                       exclude_fraction: float = DEFAULT_EXCLUDE_FRACTION) -> float:
    """PS (mm): fitted minus calibrated diameter (signed)."""
    return fit_sphere(points, exclude_fraction=exclude_fraction).diameter - float(calibrated_diameter_mm)


def segment_sphere(points: Any, approx_center: Any, radius_mm: float, *, band_mm: float = 2.0,
                   search_mm: float | None = None, exclude_axis: Any = None,
                   exclude_half_angle_deg: float = 0.0, iterations: int = 3) -> np.ndarray:
    """Indices of the points that lie on a sphere near ``approx_center``.

    Points within ``search_mm`` (default ``radius + 4 band``) of the approximate centre are fitted;
    then, ``iterations`` times, the points within ``band_mm`` of the fitted sphere surface are
    kept and refitted.  The band is deliberately wide compared with the limits (a defect up to
    ``band_mm`` stays in the data and fails PF instead of being trimmed away).
    ``exclude_axis`` (unit vector from the centre, e.g. towards a ball bar's rod) removes the
    cone of half angle ``exclude_half_angle_deg`` around it (the rod joint is not sphere).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.all(np.isfinite(p), axis=1)
    c = np.asarray(approx_center, dtype=np.float64).reshape(3)
    r = float(radius_mm)
    if r <= 0:
        raise ParameterError(f"sphere radius {radius_mm} mm must be positive")
    search = r + 4.0 * band_mm if search_mm is None else float(search_mm)
    d = np.linalg.norm(p - c, axis=1)
    sel = finite & (d <= search)
    axis = None
    if exclude_axis is not None and exclude_half_angle_deg > 0:
        axis = np.asarray(exclude_axis, np.float64).reshape(3)
        axis = axis / np.linalg.norm(axis)

    def outside_cone(centre: np.ndarray) -> np.ndarray:
        if axis is None:
            return np.ones(len(p), bool)
        v = p - centre
        cosang = (v @ axis) / np.maximum(np.linalg.norm(v, axis=1), 1e-9)
        return cosang < math.cos(math.radians(exclude_half_angle_deg))

    sel &= outside_cone(c)
    for _ in range(max(1, iterations)):
        if sel.sum() < 10:
            break
        fit = fit_sphere(p[sel], exclude_fraction=0.0)
        c, r = fit.center, fit.radius
        d = np.linalg.norm(p - c, axis=1)
        sel = finite & (np.abs(d - r) <= band_mm) & outside_cone(c)
    return np.flatnonzero(sel)


# ----------------------------------------------------------------------------------------------
# plane
# ----------------------------------------------------------------------------------------------
@dataclass
class PlaneFit:
    """A least-squares plane ``n . p = d`` (unit normal ``normal``, offset ``offset`` in mm).

    ``residuals``: signed orthogonal distances (mm) of the kept points; ``kept``: mask over input.
    """

    normal: np.ndarray
    offset: float
    centroid: np.ndarray
    residuals: np.ndarray
    kept: np.ndarray
    n_points: int
    n_excluded: int

    @property
    def flatness(self) -> float:
        """Range of the signed distances (mm): the flatness measurement error F."""
        return float(self.residuals.max() - self.residuals.min())

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals ** 2)))

    def to_dict(self) -> dict[str, Any]:
        return {"normal": [float(v) for v in self.normal], "offset_mm": float(self.offset),
                "centroid_mm": [float(v) for v in self.centroid], "rms_mm": self.rms,
                "flatness_mm": self.flatness, "n_points": int(self.n_points),
                "n_excluded": int(self.n_excluded)}


def _lsq_plane(p: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    mu = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - mu, full_matrices=False)
    if s[1] <= 1e-9 * max(1.0, s[0]):
        raise ParameterError("plane fit: points are collinear (degenerate set)")
    n = vt[2]
    if n[2] > 0:  # normal towards the camera (-z) for a readable sign convention
        n = -n
    return n, float(n @ mu), mu


def fit_plane(points: Any, *, exclude_fraction: float = DEFAULT_EXCLUDE_FRACTION) -> PlaneFit:
    """Least-squares plane (orthogonal distances, via SVD), after VDI/VDE 2634-2.

    Same one-pass outlier rule as :func:`fit_sphere`: fit, drop at most 0.3 % of the points with
    the largest absolute distance, fit again.
    """
    p = _as_points(points, 3, "plane fit")
    n, d, mu = _lsq_plane(p)
    kept = np.ones(len(p), bool)
    n_ex = _n_excluded(len(p), exclude_fraction)
    if n_ex:
        res = p @ n - d
        kept[np.argpartition(-np.abs(res), n_ex - 1)[:n_ex]] = False
        n, d, mu = _lsq_plane(p[kept])
    return PlaneFit(n, d, mu, p[kept] @ n - d, kept, len(p), n_ex)


def flatness_error(points: Any, *, exclude_fraction: float = DEFAULT_EXCLUDE_FRACTION) -> float:
    """F (mm): range of the signed distances to the least-squares plane."""
    return fit_plane(points, exclude_fraction=exclude_fraction).flatness


def segment_plane(points: Any, normal: Any, offset_mm: float, *, band_mm: float = 3.0,
                  center: Any = None, half_size_mm: Any = None, iterations: int = 3) -> np.ndarray:
    """Indices of the points on a plane artefact near the nominal plane ``normal . p = offset``.

    ``center``/``half_size_mm`` (a radius, or (a, b) half sizes along the plane's in-plane axes)
    restrict the points to the artefact's face; ``band_mm`` is the distance band kept around the
    (re)fitted plane.  As for spheres, the band is wide compared with the limits.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.all(np.isfinite(p), axis=1)
    n = np.asarray(normal, np.float64).reshape(3)
    n = n / np.linalg.norm(n)
    d = float(offset_mm)
    region = finite.copy()
    if center is not None and half_size_mm is not None:
        c = np.asarray(center, np.float64).reshape(3)
        v = p - c
        v_in = v - np.outer(v @ n, n)
        hs = np.atleast_1d(np.asarray(half_size_mm, np.float64))
        if hs.size == 1:
            region &= np.linalg.norm(v_in, axis=1) <= hs[0]
        else:
            a = np.cross(n, [0.0, 1.0, 0.0])
            if np.linalg.norm(a) < 1e-6:
                a = np.cross(n, [1.0, 0.0, 0.0])
            a /= np.linalg.norm(a)
            b = np.cross(n, a)
            region &= (np.abs(v_in @ a) <= hs[0]) & (np.abs(v_in @ b) <= hs[1])
    sel = region & (np.abs(p @ n - d) <= 4.0 * band_mm)
    for _ in range(max(1, iterations)):
        if sel.sum() < 3:
            break
        fit = fit_plane(p[sel], exclude_fraction=0.0)
        n, d = fit.normal, fit.offset
        sel = region & (np.abs(p @ n - d) <= band_mm)
    return np.flatnonzero(sel)


# ----------------------------------------------------------------------------------------------
# per-position evaluations
# ----------------------------------------------------------------------------------------------
@dataclass
class BallBarResult:
    """Two sphere fits of a ball bar and the sphere-spacing error SD (mm)."""

    fits: tuple[SphereFit, SphereFit]
    distance_mm: float
    calibrated_distance_mm: float

    @property
    def spacing_error(self) -> float:
        return self.distance_mm - self.calibrated_distance_mm

    def to_dict(self) -> dict[str, Any]:
        return {"measured_distance_mm": float(self.distance_mm),
                "calibrated_distance_mm": float(self.calibrated_distance_mm),
                "SD_mm": float(self.spacing_error),
                "spheres": [f.to_dict() for f in self.fits]}


def sphere_spacing_error(points_a: Any, points_b: Any, calibrated_distance_mm: float, *,
                         exclude_fraction: float = DEFAULT_EXCLUDE_FRACTION) -> BallBarResult:
    """SD: measured minus calibrated centre distance of a ball bar's two spheres (mm)."""
    fa = fit_sphere(points_a, exclude_fraction=exclude_fraction)
    fb = fit_sphere(points_b, exclude_fraction=exclude_fraction)
    dist = float(np.linalg.norm(fa.center - fb.center))
    return BallBarResult((fa, fb), dist, float(calibrated_distance_mm))


@dataclass
class PositionResult:
    """One artefact at one position: figures (mm) plus what the report draws."""

    artefact: str
    position: dict[str, Any]
    figures: dict[str, float]
    fit: dict[str, Any]
    n_points: int
    #: (m, 3) evaluated points and their residuals (mm), for error maps - not serialised
    points: np.ndarray | None = field(default=None, repr=False)
    residuals: np.ndarray | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {"artefact": self.artefact, "position": dict(self.position),
                "figures": {k: float(v) for k, v in self.figures.items()},
                "fit": self.fit, "n_points": int(self.n_points)}


def evaluate_sphere(points: Any, calibrated_diameter_mm: float, *,
                    exclude_fraction: float = DEFAULT_EXCLUDE_FRACTION,
                    position: dict[str, Any] | None = None) -> PositionResult:
    """PF and PS of one sphere measurement (points already segmented)."""
    p = _as_points(points, 10, "sphere")
    fit = fit_sphere(p, exclude_fraction=exclude_fraction)
    return PositionResult("sphere", dict(position or {}),
                          {"PF": fit.form_error, "PS": fit.diameter - float(calibrated_diameter_mm)},
                          {**fit.to_dict(), "calibrated_diameter_mm": float(calibrated_diameter_mm)},
                          fit.n_points, p[fit.kept], fit.residuals)


def evaluate_ball_bar(points_a: Any, points_b: Any, calibrated_distance_mm: float, *,
                      exclude_fraction: float = DEFAULT_EXCLUDE_FRACTION,
                      position: dict[str, Any] | None = None) -> PositionResult:
    """SD of one ball-bar measurement (each sphere's points already segmented)."""
    pa = _as_points(points_a, 10, "ball bar sphere A")
    pb = _as_points(points_b, 10, "ball bar sphere B")
    bb = sphere_spacing_error(pa, pb, calibrated_distance_mm, exclude_fraction=exclude_fraction)
    pts = np.vstack([pa[bb.fits[0].kept], pb[bb.fits[1].kept]])
    res = np.concatenate([bb.fits[0].residuals, bb.fits[1].residuals])
    return PositionResult("ball_bar", dict(position or {}), {"SD": bb.spacing_error}, bb.to_dict(),
                          len(pa) + len(pb), pts, res)


def evaluate_plane(points: Any, *, exclude_fraction: float = DEFAULT_EXCLUDE_FRACTION,
                   position: dict[str, Any] | None = None) -> PositionResult:
    """F of one plane measurement (points already segmented)."""
    p = _as_points(points, 3, "plane")
    fit = fit_plane(p, exclude_fraction=exclude_fraction)
    return PositionResult("plane", dict(position or {}), {"F": fit.flatness}, fit.to_dict(),
                          fit.n_points, p[fit.kept], fit.residuals)


def worst(values: list[float], *, signed: bool = False) -> float:
    """The characteristic value over positions: the largest (or, ``signed``, largest |v|)."""
    if not values:
        raise ParameterError("no values to take the worst of")
    arr = np.asarray(values, np.float64)
    return float(arr[np.argmax(np.abs(arr))] if signed else arr.max())
