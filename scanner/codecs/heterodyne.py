"""The ``heterodyne`` codec: three N-step phase sets, fringe order by 3-frequency heterodyne.

Three fringe periods ``p1 < p2 < p3`` (projector px, ``coding.periods_px``), each shown as an
N-step phase set (``coding.steps``; SLMaster's "multi-frequency heterodyne" temporal
unwrapping).  The wrapped phases ``phi_i = 2 pi x / p_i (mod 2 pi)`` beat to longer synthetic
periods:

* ``phi12 = phi1 - phi2`` (mod 2 pi) has period ``L12 = p1 p2 / (p2 - p1)``;
* ``phi23 = phi2 - phi3`` has period ``L23 = p2 p3 / (p3 - p2)``;
* ``phi123 = phi12 - phi23`` has period ``L123 = L12 L23 / |L23 - L12|``, which must cover the
  whole projector (``x`` in ``[0, L123)``), so ``phi123`` is absolute.

Unwrapping is hierarchical: ``Phi12 = phi12 + 2 pi round((phi123 L123 / L12 - phi12) / 2 pi)``,
``Phi1 = phi1 + 2 pi round((Phi12 L12 / p1 - phi1) / 2 pi)``; likewise ``Phi23`` from
``phi123`` and ``Phi2``, ``Phi3`` from ``Phi23``.  **Consistency check:** the three unwrapped
positions ``x_i = Phi_i p_i / 2 pi`` must agree within ``coding.order_tolerance`` x ``p1``; a
pixel where any order was wrong (noise amplified through the beats, motion between the sets, a
blur edge) disagrees by about a period.  Such a pixel gets a second chance: each set's phase is
unwrapped to the period nearest the mean position of its consistent neighbours (3 x 3), and the
three positions must agree within the same tolerance with one another and with that mean (a
set's own order needs its phase within half its period, not the beats' amplified noise within
half theirs); the rest are flagged :data:`~scanner.codecs.base.FLAG_ORDER`.
The output position is the inverse-variance mean of the three ``x_i`` (weights ``(B_i /
p_i)^2``), so all 3 N frames carry precision, as ``Phi = 2 pi x / p1`` (the plan's
``period_px`` is ``p1``).

Default (:func:`heterodyne_sequence`): periods 16 / 17.4545 / 18.93 px (``L12`` 192, ``L23``
224, ``L123`` 1347 px: beat ratios 12 and 7, balanced so that the noise amplified through either
beat stays a third of the half-period it must not reach), 4 steps, 8-bit **sine** fringes: 12
frames.  Sine, not the projector's binary stripes, because the periods are not whole columns: a
binary stripe's edges then fall on whole columns, and at 4 steps its aliased 3rd harmonic broke
the orders of a tenth of the pixels on the half-size simulated head (55 % completeness; sine:
93 %); ``fringe: "binary"`` is accepted (5 steps alias no odd harmonic below the 9th).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from scanner.codecs import register_codec
from scanner.codecs._phase import FRINGES, frame_image, phase_fit, phase_lsq, step_shifts
from scanner.codecs.base import FLAG_ORDER, Codec, Fail, check_frame_list
from scanner.decode import FLAG_LOW_MODULATION, FLAG_SATURATED, FLAG_SHADOW, DecodeResult
from scanner.errors import CaptureFormatError
from scanner.motion import PhaseGroup
from scanner.patterns import Sequence

__all__ = [
    "CODING_TYPE",
    "DEFAULT_PERIODS_PX",
    "DEFAULT_STEPS",
    "HeterodyneCodec",
    "HeterodyneCoding",
    "HeterodynePlan",
    "beat_periods",
    "heterodyne_sequence",
]

log = logging.getLogger("scanner.codecs.heterodyne")

TWO_PI = 2.0 * math.pi
CODING_TYPE = "heterodyne"
DEFAULT_PERIODS_PX = (16.0, 17.4545, 18.93)
DEFAULT_STEPS = 4
FRAME_KINDS = ("phase", "white", "black")


def beat_periods(p1: float, p2: float, p3: float) -> tuple[float, float, float]:
    """``(L12, L23, L123)`` (projector px) of periods ``p1 < p2 < p3``; ``inf`` where two
    beats are equal."""
    l12 = p1 * p2 / (p2 - p1)
    l23 = p2 * p3 / (p3 - p2)
    l123 = l12 * l23 / abs(l23 - l12) if l23 != l12 else math.inf
    return l12, l23, l123


@dataclass(frozen=True)
class HeterodyneCoding:
    """The parsed ``coding`` block (periods px, steps, origin px, fringe, order tolerance)."""

    periods_px: tuple[float, float, float]
    steps: int
    phase_origin_px: float
    fringe: str
    order_tolerance: float


def _check_coding(doc: dict[str, Any], fail: Fail) -> HeterodyneCoding:
    c = doc["coding"]
    if c.get("axis", "x") != "x":
        raise fail("coding.axis must be 'x' (vertical stripes along the baseline)")
    per = c.get("periods_px")
    if (
        not isinstance(per, list)
        or len(per) != 3
        or not all(isinstance(p, (int, float)) and not isinstance(p, bool) and math.isfinite(p) for p in per)
    ):
        raise fail("coding.periods_px must be a list of three numbers (projector px)")
    p1, p2, p3 = (float(p) for p in per)
    if not (2 < p1 < p2 < p3):
        raise fail(f"coding.periods_px={per} must be increasing and > 2")
    steps = c.get("steps")
    if not isinstance(steps, int) or isinstance(steps, bool) or not (3 <= steps <= 64):
        raise fail(f"coding.steps={steps!r} must be an integer in [3, 64]")
    origin = c.get("phase_origin_px", 0.0)
    if isinstance(origin, bool) or not isinstance(origin, (int, float)) or not math.isfinite(origin):
        raise fail("coding.phase_origin_px must be a finite number")
    fringe = c.get("fringe", "binary")
    if fringe not in FRINGES:
        raise fail(f"coding.fringe {fringe!r} is unknown (known: {', '.join(FRINGES)})")
    tol = c.get("order_tolerance", 0.25)
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (0 < tol < 0.5):
        raise fail(f"coding.order_tolerance={tol!r} must be in (0, 0.5) periods")
    width = int(doc["projector"]["width"])
    _, _, l123 = beat_periods(p1, p2, p3)
    lo, hi = 0.5 - float(origin), width - 0.5 - float(origin)
    if lo < 0 or hi >= l123:
        raise fail(
            f"coding.periods_px={per} beat to L123={l123:.1f} px, which must hold the projector "
            f"coordinates x = column + 0.5 - phase_origin_px in [{lo:g}, {hi:g}] "
            "(choose periods whose beat of beats covers the projector width)"
        )
    return HeterodyneCoding((p1, p2, p3), steps, float(origin), str(fringe), float(tol))


@dataclass(frozen=True)
class HeterodynePlan:
    """Decode plan: frame indices ``(3, N)`` and least-squares rows ``(3, 3, N)`` per set, the
    periods and beats (px), white / black frame index (-1: none)."""

    n_frames: int
    period_px: float
    phase_origin_px: float
    periods_px: tuple[float, float, float]
    beats_px: tuple[float, float, float]
    idx: np.ndarray
    lsq: np.ndarray
    white_idx: int
    black_idx: int
    order_tolerance: float


def heterodyne_sequence(
    width: int = 1280,
    height: int = 800,
    *,
    periods_px: tuple[float, float, float] = DEFAULT_PERIODS_PX,
    steps: int = DEFAULT_STEPS,
    fringe: str = "sine",
    white_black: bool = False,
    phase_origin_px: float = 0.0,
) -> Sequence:
    """A validated ``heterodyne`` sequence: (white, black,) then set 0, 1, 2, each ``steps`` frames
    with shifts ``2 pi n / steps``; images ``NNN.png`` in projection order."""
    frames: list[dict[str, Any]] = []
    if white_black:
        frames += [{"kind": "white"}, {"kind": "black"}]
    for s in range(3):
        frames += [
            {"kind": "phase", "set": s, "step": n, "shift_rad": TWO_PI * n / steps} for n in range(steps)
        ]
    for i, f in enumerate(frames):
        f["image"] = f"{i:03d}.png"
    return Sequence.from_dict(
        {
            "format": "sl-sequence",
            "version": 1,
            "projector": {"width": width, "height": height},
            "coding": {
                "type": CODING_TYPE,
                "axis": "x",
                "periods_px": [float(p) for p in periods_px],
                "steps": steps,
                "phase_origin_px": float(phase_origin_px),
                "fringe": fringe,
            },
            "frames": frames,
        }
    )


def _plan_fail(msg: str) -> CaptureFormatError:
    return CaptureFormatError(f"sequence: {msg}")


#: second chance for a pixel whose beat orders disagree (noise amplified through the beats, a
#: blur edge): the orders nearest its consistent neighbours' position (:func:`_neighbour_orders`);
#: passes (0: off; a pixel fixed in one pass is a neighbour in the next)
NEIGHBOUR_PASSES = 1
#: neighbourhood of that position (px, square side) and the least consistent neighbours in it.
#: Head at 350 mm, full rig: order flags 548 -> 104 of the valid left pixels, completeness 96.15
#: -> 97.01 %, RMS 0.046 -> 0.051 mm; a 5 px square left 111 flagged (96.92 %: at a silhouette
#: the wider mean is further from the pixel's position), 7 and 9 px more
NEIGHBOUR_BOX_PX = 3
NEIGHBOUR_MIN = 2


def _neighbour_orders(
    x: np.ndarray,
    phis: tuple[np.ndarray, np.ndarray, np.ndarray],
    p: np.ndarray,
    good: np.ndarray,
    bad: np.ndarray,
    tol: float,
    wts: list[np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of ``bad`` whose three wrapped phases, each unwrapped to the period nearest
    the mean position ``X`` of the ``good`` pixels of their ``NEIGHBOUR_BOX_PX`` square (at
    least ``NEIGHBOUR_MIN`` of them), agree within ``tol`` px with one another and lie within
    ``tol`` of ``X``: ``(x with their weighted mean position, the mask of those pixels)``.  The
    beats' orders fail where the noise of a difference of phases, amplified by the beat ratios
    (12 and 7 for the default), passes half a period; each set's own order needs only its phase
    within half its period of the neighbours'."""
    k = (NEIGHBOUR_BOX_PX, NEIGHBOUR_BOX_PX)
    g = good.astype(np.float32)
    num = cv2.boxFilter(np.where(good, x, 0.0).astype(np.float32), -1, k, normalize=False,
                        borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(g, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    cand = bad & (den >= NEIGHBOUR_MIN)
    if not cand.any():
        return x, cand
    X = num[cand].astype(np.float64) / den[cand]
    ys = []
    for phi, pi in zip(phis, p):
        ph = phi[cand]
        ys.append((ph + TWO_PI * np.round((X * TWO_PI / pi - ph) / TWO_PI)) * pi / TWO_PI)
    y1, y2, y3 = ys
    ok = (np.abs(y1 - y2) < tol) & (np.abs(y1 - y3) < tol) & (np.abs(y2 - y3) < tol) & (np.abs(y1 - X) < tol)
    w = [wi[cand] for wi in wts]
    ws = w[0] + w[1] + w[2]
    xm = (w[0] * y1 + w[1] * y2 + w[2] * y3) / np.where(ws > 0, ws, 1.0)
    fixed = np.zeros_like(bad)
    idx = np.flatnonzero(cand.ravel())[ok]
    fixed.ravel()[idx] = True
    x = x.copy()
    x.ravel()[idx] = xm[ok]
    return x, fixed


@register_codec
class HeterodyneCodec(Codec):
    """Three-frequency heterodyne phase shifting (see the module docstring)."""

    type = CODING_TYPE
    frame_kinds = FRAME_KINDS

    def validate(self, doc: dict[str, Any], fail: Fail) -> HeterodyneCoding:
        coding = _check_coding(doc, fail)
        frames = check_frame_list(doc, self.frame_kinds, fail)
        for i, f in enumerate(frames):
            if f["kind"] == "phase" and f.get("set") not in (0, 1, 2):
                raise fail(
                    f"frames[{i}].set {f.get('set')!r} must be 0, 1 or 2 (index into coding.periods_px)"
                )
            if f["kind"] == "phase" and int(f.get("steps", coding.steps)) != coding.steps:
                raise fail(f"frames[{i}].steps disagrees with coding.steps")
        for s in range(3):
            step_shifts(frames, coding.steps, fail, set=s)
        return coding

    def render_frame(self, seq: Sequence, index: int) -> np.ndarray:
        f = seq.frames[index]
        period = seq.coding["periods_px"][int(f["set"])] if f["kind"] == "phase" else 1.0
        return frame_image(seq, index, float(period), "binary")

    def plan(self, seq: Sequence) -> HeterodynePlan:
        c = seq.coding
        steps = int(c["steps"])
        idx = np.zeros((3, steps), np.int64)
        lsq = np.zeros((3, 3, steps))
        for s in range(3):
            st = step_shifts(seq.frames, steps, _plan_fail, set=s)
            idx[s] = [st[n][0] for n in range(steps)]
            lsq[s] = phase_lsq(np.array([st[n][1] for n in range(steps)]))
        white = next((i for i, f in enumerate(seq.frames) if f["kind"] == "white"), -1)
        black = next((i for i, f in enumerate(seq.frames) if f["kind"] == "black"), -1)
        per = tuple(float(p) for p in c["periods_px"])
        return HeterodynePlan(
            len(seq),
            per[0],
            float(c.get("phase_origin_px", 0.0)),
            per,  # type: ignore[arg-type]
            beat_periods(*per),
            idx,
            lsq,
            white,
            black,
            float(c.get("order_tolerance", 0.25)),
        )

    def phase_groups(self, seq: Sequence) -> list[PhaseGroup]:
        plan = self.plan(seq)
        steps = int(seq.coding["steps"])
        out = []
        for s in range(3):
            shifts = tuple(
                float(seq.frames[int(i)].get("shift_rad", TWO_PI * n / steps))
                for n, i in enumerate(plan.idx[s])
            )
            # every set is part of the output (the weighted mean of the three positions), so
            # every set is an output group: the output refers to their mean time
            out.append(PhaseGroup(tuple(int(i) for i in plan.idx[s]), shifts, plan.periods_px[s], True))
        return out

    def decode(
        self,
        frames: np.ndarray,
        plan: Any,
        *,
        bit_depth: int = 10,
        min_contrast_dn: float = 8.0,
        min_modulation_dn: float = 4.0,
        min_modulation_ratio: float = 0.05,
        reject_saturated: bool = True,
    ) -> DecodeResult:
        full = float((1 << bit_depth) - 1)
        fits = [phase_fit(frames, plan.idx[s], plan.lsq[s]) for s in range(3)]
        p = np.array(plan.periods_px)
        l12, l23, l123 = plan.beats_px

        def wrap(a: np.ndarray) -> np.ndarray:
            return np.mod(a, TWO_PI)

        def unwrap(phi: np.ndarray, ref: np.ndarray, ratio: float) -> np.ndarray:
            """``phi`` + the 2 pi multiple that brings it nearest ``ref * ratio``."""
            return phi + TWO_PI * np.round((ref * ratio - phi) / TWO_PI)

        f1, f2, f3 = (f.phi.astype(np.float64) for f in fits)
        phi12 = wrap(f1 - f2)
        phi23 = wrap(f2 - f3)
        phi123 = wrap(phi12 - phi23)  # absolute: x in [0, L123)
        Phi12 = unwrap(phi12, phi123, l123 / l12)
        Phi23 = unwrap(phi23, phi123, l123 / l23)
        x1 = unwrap(f1, Phi12, l12 / p[0]) * p[0] / TWO_PI
        x2 = unwrap(f2, Phi12, l12 / p[1]) * p[1] / TWO_PI
        x3 = unwrap(f3, Phi23, l23 / p[2]) * p[2] / TWO_PI
        x2b = unwrap(f2, Phi23, l23 / p[1]) * p[1] / TWO_PI  # order of set 2 by the other beat path
        tol = plan.order_tolerance * p[0]
        consistent = (np.abs(x1 - x2) < tol) & (np.abs(x1 - x3) < tol) & (np.abs(x2 - x2b) < tol)
        wts = [(f.B.astype(np.float64) / pi) ** 2 for f, pi in zip(fits, p)]
        wsum = wts[0] + wts[1] + wts[2]
        x = (wts[0] * x1 + wts[1] * x2 + wts[2] * x3) / np.where(wsum > 0, wsum, 1.0)

        B = np.minimum(np.minimum(fits[0].B, fits[1].B), fits[2].B)
        A = (fits[0].A + fits[1].A + fits[2].A) / 3.0
        flags = np.zeros(frames.shape[1:], np.uint8)
        if plan.white_idx >= 0 and plan.black_idx >= 0:
            contrast = frames[plan.white_idx].astype(np.float32) - frames[plan.black_idx].astype(np.float32)
            intensity = frames[plan.white_idx].astype(np.float32) / full
        else:
            contrast = 2.0 * B
            intensity = (A + B) / full
        flags[contrast < min_contrast_dn] |= FLAG_SHADOW
        flags[(min_modulation_dn > B) | (min_modulation_ratio * A > B)] |= FLAG_LOW_MODULATION
        if reject_saturated:
            vmax = np.maximum(np.maximum(fits[0].vmax, fits[1].vmax), fits[2].vmax)
            flags[vmax >= full] |= FLAG_SATURATED
        bad = ~consistent & (flags == 0)
        good = consistent & (flags == 0)
        for _ in range(NEIGHBOUR_PASSES if bad.any() else 0):
            x, fixed = _neighbour_orders(x, (f1, f2, f3), p, good, bad, tol, wts)
            if not fixed.any():
                break
            bad &= ~fixed
            good |= fixed
        flags[bad] |= FLAG_ORDER
        phase = np.where(flags == 0, TWO_PI * x / p[0], np.nan).astype(np.float32)
        return DecodeResult(
            phase, B.astype(np.float32), np.clip(intensity, 0, None).astype(np.float32), flags
        )
