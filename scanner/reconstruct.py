"""Reconstruction: a stereo capture -> a point cloud in the left camera frame (mm).

:class:`Reconstructor` caches everything that depends only on the calibration, the sequence and
the image size (decode plan, rectification maps, each left pixel's rectified position), so
``reconstruct(left, right)`` does only per-capture work: decode both cameras (through the
sequence's codec, :mod:`scanner.codecs`; numba kernels for the default one), smooth the
unwrapped phase, rectify the right (and left) phase, match, check left-right consistency,
triangulate and remove outliers.  See scanner.codecs, scanner.decode and scanner.stereo for the
steps.

Output: a :class:`Reconstruction` with ``.cloud`` (:class:`scanner.pointcloud.PointCloud`,
points float32 mm in the left camera's optical frame, one per valid left pixel, fields
``confidence`` float32 [0, 1], ``intensity`` float32 [0, 1], ``pixel`` uint16 (M, 2) left (u, v)),
``.timings_ms`` (ms per step: ``decode``, ``motion``, ``filter``, ``rectify``, ``match``,
``triangulate``, ``outliers``; with the motion analysis on (default cleanup), the estimate and
compensation as ``motion_fit`` and the compaction as ``compact``) and ``.stats`` (pixel counts
per stage).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from scanner import decode as _decode
from scanner import motion as _motion
from scanner import stereo as _stereo
from scanner import surface as _surface
from scanner.calib import StereoCalibration
from scanner.capture import Capture
from scanner.codecs import cached_plan
from scanner.errors import CalibrationError, DecodeError, ParameterError
from scanner.patterns import Sequence
from scanner.pointcloud import PointCloud
from scanner.stereo import fused as _fused

__all__ = ["ReconstructParams", "Reconstruction", "Reconstructor", "metrology_params", "reconstruct_capture"]

log = logging.getLogger("scanner.reconstruct")


@dataclass(frozen=True)
class ReconstructParams:
    """Tuning of decode and stereo (defaults measured on the simulator, docs/reconstruction.md).

    Decode thresholds are fractions of full scale (``2**bit_depth - 1``) so they hold at any
    bit depth:

    ``min_contrast``: white - black (or 2 x modulation) below this is shadow (default 0.01);
    ``min_modulation``: fringe modulation B below this is unusable (0.006);
    ``min_modulation_ratio``: B / mean level below this is unusable (0.04);
    ``reject_saturated``: drop pixels where a phase frame hit full scale (True);
    ``smooth_filter``: ``"sg"`` (default): separable quadratic Savitzky-Golay fit over the
    largest clean symmetric window of at most ``2 smooth_radius + 1`` taps, exact on curved
    (locally cubic) phase, so spheres are not pulled inward; ``"box"``: the former box mean
    (biased by ``Phi_xx r (r + 1) / 6`` on curved phase; kept for comparison);
    ``smooth_radius``: half-width (px) of the phase filter window, 0 = off (8: up to 17 x 17 for
    ``sg``; use 2 for ``box``);
    ``smooth_max_bias``: kink gate, projector px: ``sg`` falls back to the 3-mean where its value
    differs from the 3-mean by more than this (a crease or a mixed silhouette strip, not a smooth
    curve); ``box`` uses its (2r+1) mean only where it is this close to the 3-mean (0.04);
    ``edge_extrapolation_px``: how far (px) the matcher extrapolates the right phase past the
    last valid sample at a silhouette (1.0: +0.5 % completeness on heads; 0 for metrology on
    spheres: the extrapolated rim points read up to 0.1 mm outward, docs/reconstruction.md);
    ``z_min_mm`` / ``z_max_mm``: working range searched (rectified depth, mm; 150 / 1500);
    ``max_step_proj_px``: largest change of projector coordinate between neighbouring camera
    pixels accepted as one surface, in projector px (2.5, about three times the nominal slope of
    the default rig; larger jumps are silhouettes or occlusions and are never interpolated);
    ``lr_tolerance_px``: left-right disparity disagreement above this drops the point (0.3;
    0 disables the check);
    ``projector_tolerance_px``: with a calibrated projector block, a point whose projector
    coordinate disagrees with its decoded phase by more than this (projector px) is a false
    match from an occlusion and is dropped (3; 0 disables);
    ``min_view_cos``: a point whose surface normal makes a cosine below this with the left or
    the right viewing ray (grazing view: huge footprint, blurred phase) is dropped (0.1, about
    84 degrees; 0 disables);
    ``outlier_radius`` / ``outlier_max_dz_mm`` / ``outlier_min_support``: a point needs at least
    ``min_support`` neighbours within ``radius`` px whose depth differs by at most ``max_dz`` mm
    per px of distance (1 / 1.5 / 3; ``min_support`` 0 disables);
    ``edge_tolerance_mm``: flying-pixel rejection at depth and shadow edges
    (:func:`scanner.stereo.reject_edge_pixels`): a point next to a hole or a depth jump must
    continue the surface on its other side within this (mm, plus a quarter of the local depth
    step); 0.4: 0.091 % -> 0.048 % of points > 1 mm off on a sphere before a plane, 0.1 % of the
    head's pixels lost (0 disables);
    ``repair_orders``: give a pixel whose phase is a whole number of periods off its 3 x 3
    neighbours' consensus their fringe order, in both cameras before matching
    (:func:`scanner.stereo.repair_orders`: wrong orders the codec did not flag; heterodyne's
    208 px alias, none on the default code) (True);
    ``surface_tolerance_mm``: > 0 fits the surface in 3D after triangulation
    (:func:`scanner.surface.fit_surface`, curvature-adaptive local quadrics, windows up to
    ``surface_max_px`` px; each point moves along its own ray): unbiased on small curved
    objects where the pixel-domain phase filter is not, and quieter on flat ones, but 6-15
    us per point (metrology: :func:`metrology_params`; 0 = off, the default).
    """

    min_contrast: float = 0.01
    min_modulation: float = 0.006
    min_modulation_ratio: float = 0.04
    reject_saturated: bool = True
    smooth_radius: int = 8
    smooth_max_bias: float = 0.04
    smooth_filter: str = "sg"
    edge_extrapolation_px: float = 1.0
    z_min_mm: float = 150.0
    z_max_mm: float = 1500.0
    max_step_proj_px: float = 6.0
    lr_tolerance_px: float = 0.3
    projector_tolerance_px: float = 3.0
    min_view_cos: float = 0.1
    outlier_radius: int = 1
    outlier_max_dz_mm: float = 2.5
    outlier_min_support: int = 3
    edge_tolerance_mm: float = 0.4
    repair_orders: bool = True
    surface_tolerance_mm: float = 0.0
    surface_max_px: int = 16
    #: live subjects (scanner.motion, docs/reconstruction.md "Live subjects"): frame rate of the
    #: sequence (Hz); drop pixels whose phase-fit residual / modulation exceeds
    #: ``motion_max_residual`` (0 = keep); remove the phase drift bias of the still fit
    #: (``motion_correct_phase``, off: no measurable gain on the bench); move the points to the
    #: reference instant when the estimate exceeds ``motion_min_mm_s`` (below it is the
    #: estimate's noise on a still head, 0.3-0.4 mm/s); flag scans above ``motion_limit_mm_s``;
    #: ``motion`` False skips it all
    motion: bool = True
    frame_rate_hz: float = 120.0
    motion_max_residual: float = 0.0
    motion_correct_phase: bool = False
    motion_compensate: bool = True
    motion_min_mm_s: float = 0.6
    motion_limit_mm_s: float = 5.0
    #: drop pixels that moved unlike their surroundings (a blink; scanner.motion.
    #: inconsistent_pixels): phase-rate anomaly (rad/frame), inner/outer phase anomaly (rad),
    #: grown by px; 0 switches a measure off
    motion_blink_rate_rad: float = 0.02
    motion_blink_phase_rad: float = 0.06
    motion_blink_grow_px: int = 2
    #: the instant the cloud represents (docs/reconstruction.md "Which instant a cloud
    #: represents"): ``"phase"`` (default) the mean exposure of the codec's output phase frames
    #: (:meth:`scanner.codecs.base.Codec.reference_frames`), where the geometry was measured;
    #: ``"middle"`` the middle of the sequence, the points moved there by the velocity fit
    #: (``motion_compensate``; an extrapolation that misses any non-linear motion, e.g. tremor)
    motion_reference: str = "phase"

    def __post_init__(self) -> None:
        def need(cond: bool, what: str) -> None:
            if not cond:
                raise ParameterError(f"ReconstructParams: {what}")

        for name in ("min_contrast", "min_modulation", "min_modulation_ratio"):
            v = getattr(self, name)
            need(isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v < 1,
                 f"{name}={v!r} must be in [0, 1)")
        need(isinstance(self.smooth_radius, int) and 0 <= self.smooth_radius <= 12,
             f"smooth_radius={self.smooth_radius!r} must be an integer in [0, 12] px")
        need(0 <= self.edge_extrapolation_px <= 2,
             f"edge_extrapolation_px={self.edge_extrapolation_px} must be in [0, 2] px")
        need(self.smooth_filter in ("sg", "box"),
             f"smooth_filter={self.smooth_filter!r} must be 'sg' or 'box'")
        need(self.smooth_max_bias > 0, f"smooth_max_bias={self.smooth_max_bias} must be > 0 projector px")
        need(0 < self.z_min_mm < self.z_max_mm <= 1e5,
             f"z range [{self.z_min_mm}, {self.z_max_mm}] mm must satisfy 0 < z_min < z_max")
        need(0 < self.max_step_proj_px <= 64,
             f"max_step_proj_px={self.max_step_proj_px} must be in (0, 64] projector px")
        need(0 <= self.lr_tolerance_px <= 10, f"lr_tolerance_px={self.lr_tolerance_px} must be in [0, 10]")
        need(0 <= self.min_view_cos < 1, f"min_view_cos={self.min_view_cos} must be in [0, 1)")
        need(isinstance(self.edge_tolerance_mm, (int, float)) and 0 <= self.edge_tolerance_mm <= 10,
             f"edge_tolerance_mm={self.edge_tolerance_mm!r} must be in [0, 10] mm (0 = off)")
        need(isinstance(self.surface_tolerance_mm, (int, float)) and 0 <= self.surface_tolerance_mm <= 1,
             f"surface_tolerance_mm={self.surface_tolerance_mm!r} must be in [0, 1] mm (0 = off)")
        need(isinstance(self.surface_max_px, int) and 3 <= self.surface_max_px <= 32,
             f"surface_max_px={self.surface_max_px!r} must be an integer in [3, 32] px")
        need(isinstance(self.outlier_radius, int) and 1 <= self.outlier_radius <= 5,
             f"outlier_radius={self.outlier_radius!r} must be an integer in [1, 5] px")
        need(self.outlier_max_dz_mm > 0, f"outlier_max_dz_mm={self.outlier_max_dz_mm} must be > 0")
        need(1 <= self.frame_rate_hz <= 1e5, f"frame_rate_hz={self.frame_rate_hz} must be in [1, 1e5] Hz")
        need(0 <= self.motion_max_residual <= 10,
             f"motion_max_residual={self.motion_max_residual} must be in [0, 10] (0 = off)")
        need(self.motion_limit_mm_s > 0, f"motion_limit_mm_s={self.motion_limit_mm_s} must be > 0 mm/s")
        need(self.motion_min_mm_s >= 0, f"motion_min_mm_s={self.motion_min_mm_s} must be >= 0 mm/s")
        need(0 <= self.motion_blink_rate_rad <= 1,
             f"motion_blink_rate_rad={self.motion_blink_rate_rad} must be in [0, 1] rad/frame (0 = off)")
        need(0 <= self.motion_blink_phase_rad <= math.pi,
             f"motion_blink_phase_rad={self.motion_blink_phase_rad} must be in [0, pi] rad (0 = off)")
        need(self.motion_reference in ("phase", "middle"),
             f"motion_reference={self.motion_reference!r} must be 'phase' or 'middle'")
        need(isinstance(self.motion_blink_grow_px, int) and 0 <= self.motion_blink_grow_px <= 20,
             f"motion_blink_grow_px={self.motion_blink_grow_px} must be an integer in [0, 20]")
        nmax = (2 * self.outlier_radius + 1) ** 2 - 1
        need(isinstance(self.outlier_min_support, int) and 0 <= self.outlier_min_support <= nmax,
             f"outlier_min_support={self.outlier_min_support!r} must be in [0, {nmax}]")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ReconstructParams:
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise ParameterError(f"unknown reconstruction parameter(s): {', '.join(bad)}")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Reconstruction:
    """Result of one reconstruction (see module docstring)."""

    cloud: PointCloud
    timings_ms: dict[str, float] = field(default_factory=dict)
    stats: dict[str, int] = field(default_factory=dict)
    #: (H, W, 3) float32 per left pixel, NaN where no point (mm, left frame)
    point_map: np.ndarray | None = None
    #: decode of each camera (scanner.decode.DecodeResult)
    left_decode: Any = None
    right_decode: Any = None
    #: per-stage (H, W) bool masks of the left pixels: "matched", "triangulated", "kept"
    masks: dict[str, np.ndarray] = field(default_factory=dict)
    #: CPU time per step (ms, all threads of the process: ``time.process_time``; less distorted
    #: by a loaded machine than the wall times), same keys as ``timings_ms``
    cpu_ms: dict[str, float] = field(default_factory=dict)
    #: the frames whose mean exposure instant the cloud represents (stats ``reference_frame``)
    reference_frames: tuple[int, ...] = ()


class Reconstructor:
    """Reconstruct captures of one calibration + sequence + image size (see module docstring)."""

    def __init__(self, calibration: StereoCalibration, sequence: Sequence, bit_depth: int = 10,
                 params: ReconstructParams | None = None) -> None:
        if not isinstance(calibration, StereoCalibration):
            raise CalibrationError("Reconstructor needs a StereoCalibration")
        if not isinstance(sequence, Sequence):
            raise ParameterError("Reconstructor needs a scanner.patterns.Sequence")
        if not isinstance(bit_depth, int) or not (1 <= bit_depth <= 16):
            raise ParameterError(f"bit_depth={bit_depth!r} must be an integer in [1, 16]")
        self.calibration = calibration
        self.sequence = sequence
        self.bit_depth = bit_depth
        self.params = params or ReconstructParams()
        t0 = time.perf_counter()
        #: the sequence's codec (scanner.codecs); plan and rectification are cached per sequence
        #: and per rig, so a second reconstructor of the same unit does no set-up work
        self.codec = sequence.codec
        self.plan = cached_plan(sequence)
        self.rect = _stereo.Rectification.cached(calibration)
        self.setup_ms = (time.perf_counter() - t0) * 1e3
        period = self.plan.period_px
        #: largest phase step (rad) between neighbouring pixels of one surface
        self.gmax = 2.0 * math.pi * self.params.max_step_proj_px / period
        self.tau = self.gmax
        self.projector_check = _stereo.ProjectorCheck.from_calibration(
            calibration, period, float(self.plan.phase_origin_px),
            self.params.projector_tolerance_px)
        #: right camera centre in the left frame (mm)
        self.right_centre = -calibration.R.T @ calibration.T
        p = self.params
        #: the frames whose mean exposure instant the cloud represents, and that instant as a
        #: fractional frame index from the first frame (ReconstructParams.motion_reference:
        #: the output phase frames, or every frame for the sequence's middle; docs/reconstruction.md)
        self.reference_frames = (self.codec.reference_frames(sequence) if p.motion_reference == "phase"
                                 else tuple(range(self.plan.n_frames)))
        self.reference_frame = float(np.mean(self.reference_frames))
        groups = self.codec.phase_groups(sequence) if self.params.motion else []
        #: motion analysis (scanner.motion), None when off or the codec has no phase groups
        self.motion = (_motion.MotionAnalyser(groups, self.plan.n_frames, p.frame_rate_hz,
                                              p.motion_max_residual, p.motion_correct_phase,
                                              blink_rate_rad=p.motion_blink_rate_rad,
                                              blink_phase_rad=p.motion_blink_phase_rad,
                                              blink_grow_px=p.motion_blink_grow_px,
                                              reference_frame=self.reference_frame)
                       if groups else None)
        self.dmin, self.dmax = self.rect.disparity_range(self.params.z_min_mm, self.params.z_max_mm)
        #: work buffers of the per-call temporaries that are not returned (filtered and
        #: rectified phase, matches, back-matches, residuals, masks), allocated on the first
        #: call and reused; a buffer whose content is dead serves a later stage (the filter's
        #: work buffer holds the matches, the filtered phases the residuals and view cosines).
        #: A call that finds them in use (another thread) allocates its own
        self._work: dict[str, np.ndarray] = {}
        self._work_lock = threading.Lock()
        log.debug("reconstructor ready in %.0f ms (period %.3g px, %d frames, rectified %s/%s)",
                  self.setup_ms, period, self.plan.n_frames, self.rect.rect_size_left,
                  self.rect.rect_size_right)

    @property
    def image_size(self) -> tuple[int, int]:
        return self.calibration.image_size

    def _check_frames(self, name: str, frames: Any) -> np.ndarray:
        if not isinstance(frames, np.ndarray) or frames.ndim != 3:
            raise DecodeError(f"{name} frames must be a (frames, height, width) array")
        if frames.dtype != np.uint16:
            raise DecodeError(f"{name} frames must be uint16, got {frames.dtype}")
        W, H = self.image_size
        if frames.shape[1:] != (H, W):
            raise DecodeError(f"{name} frames are {frames.shape[2]}x{frames.shape[1]} px, the calibration "
                              f"is for {W}x{H}")
        if frames.shape[0] != self.plan.n_frames:
            raise DecodeError(f"{name}: {frames.shape[0]} frames but the sequence has {self.plan.n_frames}")
        return np.ascontiguousarray(frames)

    def decode(self, frames: np.ndarray) -> _decode.DecodeResult:
        p = self.params
        full = float((1 << self.bit_depth) - 1)
        return self.codec.decode(
            frames, self.plan, bit_depth=self.bit_depth, min_contrast_dn=p.min_contrast * full,
            min_modulation_dn=p.min_modulation * full, min_modulation_ratio=p.min_modulation_ratio,
            reject_saturated=p.reject_saturated)

    def _repair_orders(self, d: _decode.DecodeResult) -> tuple[_decode.DecodeResult, int]:
        ph, n = _stereo.repair_orders(d.phase, self.gmax)
        return (d if n == 0 else _decode.DecodeResult(ph, d.modulation, d.intensity, d.flags)), n

    def reconstruct(self, left: np.ndarray, right: np.ndarray) -> Reconstruction:
        """Reconstruct one capture: ``left``/``right`` uint16 (frames, H, W) raw values."""
        left = self._check_frames("left", left)
        right = self._check_frames("right", right)
        if self._work_lock.acquire(blocking=False):
            try:
                return self._reconstruct(left, right, self._work)
            finally:
                self._work_lock.release()
        return self._reconstruct(left, right, {})

    def _reconstruct(self, left: np.ndarray, right: np.ndarray,
                     work: dict[str, np.ndarray]) -> Reconstruction:
        p = self.params
        timings: dict[str, float] = {}
        cpu: dict[str, float] = {}
        t = time.perf_counter()
        tc = time.process_time()

        def lap(name: str) -> None:
            nonlocal t, tc
            now = time.perf_counter()
            nowc = time.process_time()
            timings[name] = (now - t) * 1e3
            cpu[name] = (nowc - tc) * 1e3
            t = now
            tc = nowc

        def buf(name: str, shape: tuple[int, ...]) -> np.ndarray:
            a = work.get(name)
            if a is None or a.shape != shape:
                a = work[name] = np.empty(shape, np.float32)
            return a

        dl = self.decode(left)
        dr = self.decode(right)
        both = self.codec.stereo_unwrap(dl, dr, self.rect, self.calibration, self.plan)
        if both is not None:  # the codec resolves the order from both views (scanner.codecs.base)
            dl, dr = both
        n_orders = 0
        if p.repair_orders:  # isolated wrong fringe orders the codec did not flag
            dl, nl = self._repair_orders(dl)
            dr, nr = self._repair_orders(dr)
            n_orders = nl + nr
        #: columns of each left row that can hold a point (the filter keeps the NaN pattern)
        spans, _n = _fused.row_spans(dl.phase)
        lap("decode")
        om_left = om_right = None
        n_motion = 0
        inconsistent = None
        if self.motion is not None and self.motion.available:
            if self.motion.regress:  # the velocity fit takes the right camera's rate too
                om_right = self.motion.regression_rate(right, dr.phase)
            ph0 = dl.phase
            ph, om_left, _ = self.motion.per_pixel(left, dl.phase, inconsistency=True, residual=False)
            inconsistent = self.motion.last_inconsistent
            dl = _decode.DecodeResult(ph, dl.modulation, dl.intensity, dl.flags)
            if p.motion_correct_phase or p.motion_max_residual > 0:
                # only then does the analysis change the right phase (the right camera's phase
                # rate and residuals are not used otherwise: the default skips half the cost)
                ph, _, _ = self.motion.per_pixel(right, dr.phase)
                dr = _decode.DecodeResult(ph, dr.modulation, dr.intensity, dr.flags)
            # the analysis returns its input when it drops nothing (the defaults): no recount
            n_motion = (0 if dl.phase is ph0 else int(np.count_nonzero(np.isfinite(ph0)))
                        - int(np.count_nonzero(np.isfinite(dl.phase))))
            lap("motion")
        phl, phr = dl.phase, dr.phase
        if self._phase_decreasing(phr):
            phl, phr = -phl, -phr
        if p.smooth_radius > 0 and p.smooth_filter == "sg":
            kappa = 2.0 * math.pi * p.smooth_max_bias * self.codec.smooth_gate_scale / self.plan.period_px
            hw = buf("filter_work", phl.shape)
            phl = _stereo.smooth_phase_sg(phl, p.smooth_radius, self.tau, kappa,
                                          out=buf("left_filtered", phl.shape), work=hw)
            phr = _stereo.smooth_phase_sg(phr, p.smooth_radius, self.tau, kappa,
                                          out=buf("right_filtered", phr.shape), work=hw)
        elif p.smooth_radius > 0:
            kappa = 2.0 * math.pi * p.smooth_max_bias / self.plan.period_px
            phl = _stereo.smooth_phase(phl, p.smooth_radius, self.tau, kappa)
            phr = _stereo.smooth_phase(phr, p.smooth_radius, self.tau, kappa)
        lap("filter")
        r = self.rect
        right_rect = _stereo.remap_phase(phr, r.right_map_x, r.right_map_y, 1.5 * self.gmax,
                                         out=buf("right_rect", r.right_map_x.shape),
                                         rows=r.source_rows("right"))
        left_rect = None
        if p.lr_tolerance_px > 0:
            left_rect = _stereo.remap_phase(phl, r.left_map_x, r.left_map_y, 1.5 * self.gmax,
                                            out=buf("left_rect", r.left_map_x.shape),
                                            rows=r.source_rows("left"))
        lap("rectify")
        xr = _stereo.match_left(phl, r, right_rect, self.dmin, self.dmax, self.gmax,
                                edge_px=p.edge_extrapolation_px, out=buf("filter_work", phl.shape),
                                spans=spans)  # the filter's work buffer is free again
        if left_rect is not None:
            dR = _stereo.match_rows(right_rect, left_rect, r, self.dmin, self.dmax, self.gmax,
                                    edge_px=p.edge_extrapolation_px, out=buf("dR", right_rect.shape))
        else:
            dR = np.zeros((1, 1), np.float32)
        matched, n_matched = _fused.finite_mask(xr)
        lap("match")
        pts, resid = _stereo.triangulate(xr, r, dR, p.lr_tolerance_px, p.z_min_mm, p.z_max_mm,
                                         phase=dl.phase, projector=self.projector_check,
                                         resid_out=buf("right_filtered", xr.shape),  # phr is dead
                                         spans=spans)
        lap("triangulate")
        if p.outlier_radius == 1 and p.surface_tolerance_mm <= 0:
            return self._finish_fused(pts, resid, spans, dl, dr, matched, n_matched, work, timings, cpu, lap,
                                      om_left=om_left, n_motion=n_motion, inconsistent=inconsistent,
                                      om_right=om_right, n_orders=n_orders)
        have = ~np.isnan(pts[..., 0])
        if p.outlier_min_support > 0:
            keep = _stereo.remove_outliers(pts, p.outlier_radius, p.outlier_max_dz_mm, p.outlier_min_support)
        else:
            keep = have.copy()
        n_inconsistent = 0
        if inconsistent is not None:  # moved unlike its surroundings (a blink): scanner.motion
            n_inconsistent = int(np.count_nonzero(keep & inconsistent))
            keep &= ~inconsistent
        n_support = int(np.count_nonzero(keep))
        keep = _stereo.reject_edge_pixels(pts, keep, p.edge_tolerance_mm)
        n_kept = int(np.count_nonzero(keep))
        if p.surface_tolerance_mm > 0:
            lap("outliers")
            pts, _win = _surface.fit_surface(pts, keep, float(self.calibration.K1[0, 0]),
                                             tolerance_mm=p.surface_tolerance_mm, h_max=p.surface_max_px)
            keep &= ~np.isnan(pts[..., 2])
            lap("surface")
        n_fitted = int(np.count_nonzero(keep))
        motion = None
        if om_left is not None and self.motion is not None:
            motion, _ = _motion.estimate_velocity(pts, keep, om_left, self.calibration, self.plan.period_px,
                                                  p.frame_rate_hz, self.motion.dt_s, omega_right=om_right)
            if (motion is not None and p.motion_compensate and self.motion.dt_s != 0
                    and motion.speed_mm_s > p.motion_min_mm_s):
                _motion.compensate(pts, keep, motion.velocity_mm_s, self.motion.dt_s)
        vcos = _stereo.reject_grazing(pts, keep, self.right_centre, p.min_view_cos)
        full = float((1 << self.bit_depth) - 1)
        points, conf, inten, pix = _stereo.compact(pts, keep, dl.modulation, 0.05 * full, resid,
                                                   p.lr_tolerance_px, dl.intensity, vcos)
        cloud = PointCloud(points, {"confidence": conf, "intensity": inten, "pixel": pix},
                           {"units": "mm", "frame": "left_camera_optical",
                            "calibration_id": self.calibration.calibration_id})
        point_map = pts
        lap("grazing" if p.surface_tolerance_mm > 0 else "outliers")
        n_valid_l = int(np.count_nonzero(dl.flags == 0))
        stats = {
            "pixels": int(left.shape[1] * left.shape[2]),
            "valid_left": n_valid_l,
            "valid_right": int(np.count_nonzero(dr.flags == 0)),
            "matched": n_matched,
            "triangulated": int(np.count_nonzero(have)),
            "rejected_outliers": int(np.count_nonzero(have)) - n_support,
            "rejected_edges": n_support - n_kept,
            "rejected_surface": n_kept - n_fitted,
            "rejected_grazing": n_fitted - len(cloud),
            "points": len(cloud),
        }
        stats["rejected_lr"] = stats["matched"] - stats["triangulated"]
        stats["repaired_orders"] = n_orders
        self._motion_stats(stats, n_motion, motion, n_inconsistent)
        masks = {"matched": matched, "triangulated": have, "kept": keep}
        return Reconstruction(cloud, timings, stats, point_map, dl, dr, masks, cpu_ms=cpu,
                              reference_frames=self.reference_frames)

    def _finish_fused(self, pts: np.ndarray, resid: np.ndarray, spans: np.ndarray, dl: Any, dr: Any,
                      matched: np.ndarray,
                      n_matched: int, work: dict[str, np.ndarray], timings: dict[str, float],
                      cpu: dict[str, float], lap: Any, om_left: np.ndarray | None = None,
                      n_motion: int = 0, inconsistent: np.ndarray | None = None,
                      om_right: np.ndarray | None = None, n_orders: int = 0) -> Reconstruction:
        """Outliers (3 x 3), flying pixels, grazing views and compaction in two fused passes
        over the rows' valid spans (:func:`scanner.stereo.fused.fused_cleanup`); same result
        as the stage-by-stage path, except that a moving subject's compensation (motion
        analysis on) comes after the grazing test here (the view cosines of the uncompensated
        points; the compensation is a fraction of a millimetre) and pixels that moved unlike their
        surroundings (a blink) are dropped after the fused passes (counted as outliers)."""
        p = self.params
        H, W = pts.shape[:2]
        sup = work.get("support")
        if sup is None or sup.shape != (H, W):
            sup = work["support"] = np.empty((H, W), np.bool_)
        vc = work.get("left_filtered")  # the filtered left phase is dead once matched
        if vc is None or vc.shape != (H, W):
            vc = work["left_filtered"] = np.empty((H, W), np.float32)
        have, keep, vcos, n = _fused.fused_cleanup(
            pts, spans, p.outlier_max_dz_mm, p.outlier_min_support, p.edge_tolerance_mm,
            self.right_centre, p.min_view_cos, support=sup, view_cos=vc)
        n_inconsistent = 0
        band_counts = n["kept_per_band"]
        if inconsistent is not None:  # moved unlike its surroundings (a blink): scanner.motion
            n_inconsistent = int(np.count_nonzero(keep & inconsistent))
            if n_inconsistent:
                keep &= ~inconsistent
                band_counts = None  # the fused pass's per-band counts no longer hold
        motion = None
        if om_left is not None and self.motion is not None:
            lap("outliers")
            motion, _ = _motion.estimate_velocity(pts, keep, om_left, self.calibration, self.plan.period_px,
                                                  p.frame_rate_hz, self.motion.dt_s, omega_right=om_right)
            if (motion is not None and p.motion_compensate and self.motion.dt_s != 0
                    and motion.speed_mm_s > p.motion_min_mm_s):
                # scanner.motion.compensate as one kernel over the row spans (its fancy-indexed
                # float64 copies cost ~0.45 s of CPU at a million points); the shifts go to the
                # filter's work buffer (it held the matches, dead since the triangulation)
                _fused.compensate_along_rays(pts, keep, spans, motion.velocity_mm_s, self.motion.dt_s,
                                             work=work.get("filter_work"))
            lap("motion_fit")
        full = float((1 << self.bit_depth) - 1)
        points, conf, inten, pix = _stereo.compact(pts, keep, dl.modulation, 0.05 * full, resid,
                                                   p.lr_tolerance_px, dl.intensity, vcos, spans=spans,
                                                   band_counts=band_counts)
        cloud = PointCloud(points, {"confidence": conf, "intensity": inten, "pixel": pix},
                           {"units": "mm", "frame": "left_camera_optical",
                            "calibration_id": self.calibration.calibration_id})
        lap("compact" if "outliers" in timings else "outliers")
        stats = {
            "pixels": int(H * W),
            "valid_left": _fused.count_zero(dl.flags),
            "valid_right": _fused.count_zero(dr.flags),
            "matched": n_matched,
            "triangulated": n["triangulated"],
            "rejected_outliers": n["triangulated"] - n["supported"] + n_inconsistent,
            "rejected_edges": n["supported"] - n["edge_kept"],
            "rejected_surface": 0,
            "rejected_grazing": n["edge_kept"] - n_inconsistent - len(cloud),
            "points": len(cloud),
        }
        stats["rejected_lr"] = stats["matched"] - stats["triangulated"]
        stats["repaired_orders"] = n_orders
        self._motion_stats(stats, n_motion, motion, n_inconsistent)
        masks = {"matched": matched, "triangulated": have, "kept": keep}
        return Reconstruction(cloud, timings, stats, pts, dl, dr, masks, cpu_ms=cpu,
                              reference_frames=self.reference_frames)

    def _motion_stats(self, stats: dict[str, Any], n_motion: int, motion: Any,
                      n_inconsistent: int = 0) -> None:
        """The motion analysis' figures in the stats (docs/reconstruction.md "Live subjects"),
        with the instant the cloud represents (``reference_frame``: fractional frame index from
        the first frame; ``reference_s``: the same, s after frame 0's exposure at the frame rate)."""
        stats["reference_frame"] = round(float(self.reference_frame), 4)
        stats["reference_s"] = round(float(self.reference_frame) / self.params.frame_rate_hz, 6)
        if self.motion is not None:
            stats["rejected_motion"] = n_motion
            stats["rejected_inconsistent"] = n_inconsistent  # points, counted in rejected_outliers
        if motion is not None:  # floats / bools: the motion estimate
            stats["motion_mm_s"] = round(motion.speed_mm_s, 3)
            stats["motion_flag"] = bool(motion.speed_mm_s > self.params.motion_limit_mm_s)
            stats["motion_velocity_mm_s"] = [round(float(v), 3) for v in motion.velocity_mm_s]

    @staticmethod
    def _phase_decreasing(phase: np.ndarray) -> bool:
        """True when the projector coordinate decreases along image rows (mirrored set-ups)."""
        step = max(1, phase.shape[0] // 32)
        d = np.diff(phase[::step], axis=1)
        d = d[np.isfinite(d)]
        return bool(d.size > 0 and np.median(d) < 0)


def metrology_params(**overrides: Any) -> ReconstructParams:
    """The parameter set for measuring artefacts (factory self-test, calibration check).

    * the surface is fitted in 3D (:mod:`scanner.surface`: curvature-adaptive local quadrics,
      model tolerance 0.005 mm, windows up to 16 px, each point kept on its own ray) on the
      unfiltered phase, instead of the pixel-domain phase filter, which reads the 40 mm sphere
      0.06-0.09 mm too large at 450-600 mm (its phase is far from polynomial across a small
      convex object) and is noisier on planes;
    * points seen more than 60 degrees off their surface normal by either camera are dropped
      (``min_view_cos`` 0.5): there the camera blur averages the phase over a steep footprint
      and the silhouette, and they read 0.02-0.06 mm outward (docs/selftest.md);
    * no extrapolation of the phase past silhouettes (it reads the rim outward).

    Slower than the streaming defaults (seconds per scan: 1.9 s for a plate of 89,000 points).
    """
    base = {"edge_extrapolation_px": 0.0, "smooth_radius": 0, "surface_tolerance_mm": 0.005,
            "surface_max_px": 16, "min_view_cos": 0.5}
    return ReconstructParams(**{**base, **overrides})


def reconstruct_capture(capture: Capture, params: ReconstructParams | None = None) -> Reconstruction:
    """Reconstruct a :class:`scanner.capture.Capture` with its own calibration and sequence."""
    if capture.calibration is None:
        raise CalibrationError("the capture has no calibration (pass one to read_capture)")
    fps = capture.metadata.get("fps")
    if params is None and isinstance(fps, (int, float)) and not isinstance(fps, bool) and 1 <= fps <= 1e5:
        params = ReconstructParams(frame_rate_hz=float(fps))  # the motion analysis needs the real rate
    rec = Reconstructor(capture.calibration, capture.sequence, bit_depth=int(capture.bit_depth),
                        params=params)
    t0 = time.perf_counter()
    out = rec.reconstruct(capture.left, capture.right)
    out.timings_ms.setdefault("setup", rec.setup_ms)
    log.debug("reconstructed %d points in %.1f ms", len(out.cloud), (time.perf_counter() - t0) * 1e3)
    return out
