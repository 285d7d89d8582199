"""Decode kernels: frames of one camera -> unwrapped phase, modulation, intensity, validity.

Everything the kernels need is read from the :class:`scanner.patterns.Sequence` by the
``phase-shift+gray`` codec (:mod:`scanner.codecs.phase_gray`, which builds the
:class:`DecodePlan`; see the module docstring of :mod:`scanner.patterns` for what each frame
encodes):

* **Phase.**  For phase frames ``I_n = A + B cos(phi - d_n)`` with the shifts ``d_n`` taken
  from the sequence (any N >= 3, any shifts that are not degenerate), ``(A, B cos phi,
  B sin phi)`` is the least-squares solution of the N equations; for equally spaced shifts
  over a full cycle it is the classical ``phi = atan2(sum I_n sin d_n, sum I_n cos d_n)``.
  ``B`` is the modulation (DN), ``A`` the mean level (DN).
* **Thresholds** for the Gray bits: the bit's inverted frame if the sequence has one, else
  ``(white + black) / 2`` if both exist, else the phase frames' mean ``A``.
* **Fringe order** from the first ``gray_bits`` Gray bits: ``k1 = floor(x / P)``; with the
  complementary bit ``k2 = floor(x / P + 1/2)`` and the tripartite unwrapping
  ``phi <= pi/2 -> Phi = phi + 2 pi k2``, ``pi/2 < phi < 3 pi/2 -> Phi = phi + 2 pi k1``,
  ``phi >= 3 pi/2 -> Phi = phi + 2 pi (k2 - 1)``.  The Gray edges are never used where the
  phase is near its wrap, so blur cannot cause order jumps.  Without the complementary bit
  ``Phi = phi + 2 pi k1`` and the order is then checked against the neighbours
  (:func:`fix_order_jumps`).  With no Gray bits at all ``Phi = phi`` (one period).
* **Validity** (``flags``, a bit set, 0 = valid): ``SHADOW`` (white - black contrast, or
  ``2 B`` without white/black, below ``min_contrast_dn``), ``LOW_MODULATION`` (``B`` below
  ``min_modulation_dn`` or below ``min_modulation_ratio * A``), ``SATURATED`` (a phase frame
  at full scale).

The unwrapped phase ``Phi`` (radians, float32, NaN where invalid) is ``2 pi (x - origin) / P``
of the projector coordinate ``x`` seen by the pixel.  Kernels run in parallel over image rows,
release the GIL and are cached on disk (numba ``cache=True``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit, prange

from scanner.errors import DecodeError, ParameterError

if TYPE_CHECKING:  # pragma: no cover - typing only (scanner.codecs.phase_gray builds the plan)
    from scanner.patterns import Sequence

__all__ = [
    "FLAG_LOW_MODULATION",
    "FLAG_SATURATED",
    "FLAG_SHADOW",
    "DecodePlan",
    "DecodeResult",
    "decode_frames",
    "fix_order_jumps",
]

log = logging.getLogger("scanner.decode")

FLAG_SHADOW = 1
FLAG_LOW_MODULATION = 2
FLAG_SATURATED = 4

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class DecodePlan:
    """What the kernels need from a sequence, as flat arrays (computed once per sequence).

    ``phase_idx``: frame index of each phase step; ``phase_lsq``: (3, N) least-squares rows
    giving ``A``, ``B cos phi``, ``B sin phi`` from the N phase intensities; ``gray_idx`` /
    ``gray_inv_idx``: frame index of Gray bit b (0 = MSB) and of its inverted frame (-1: none);
    ``white_idx`` / ``black_idx``: -1 when absent.
    """

    n_frames: int
    period_px: float
    gray_bits: int
    complementary: bool
    phase_idx: np.ndarray
    phase_lsq: np.ndarray
    gray_idx: np.ndarray
    gray_inv_idx: np.ndarray
    white_idx: int
    black_idx: int

    #: projector coordinate (px) where the phase is 0 (``coding.phase_origin_px``)
    phase_origin_px: float = 0.0

    @classmethod
    def from_sequence(cls, seq: Sequence) -> DecodePlan:
        """The plan of a ``phase-shift+gray`` sequence (built by :mod:`scanner.codecs.phase_gray`,
        which owns that coding; other codings: ``seq.codec.plan(seq)``)."""
        from scanner.codecs.phase_gray import build_plan

        return build_plan(seq)




@dataclass
class DecodeResult:
    """Per-pixel decode of one camera (all (H, W)).

    ``phase``: unwrapped phase Phi (rad, float32, NaN where invalid); ``modulation``: B (DN);
    ``intensity``: white level (or A + B without a white frame) in [0, 1] of full scale;
    ``flags``: uint8 bit set (``FLAG_*``), 0 = valid.
    """

    phase: np.ndarray
    modulation: np.ndarray
    intensity: np.ndarray
    flags: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.flags == 0


#: fast-math flags for the decode kernel: re-association and contraction for vectorised sums,
#: but NaN/Inf semantics kept (the kernel writes NaN for invalid pixels)
_FASTMATH = {"contract", "arcp", "reassoc", "afn", "nsz"}

#: odd minimax-style polynomial for atan(t), t in [0, 1]: |error| < 1.3e-7 rad
_ATAN_C = (0.9999997423161261, -0.33331024269168547, 0.1995550477939878, -0.1393532770915827,
           0.09675385563603231, -0.05600875118249712, 0.021745582452384678, -0.003983798996138444)


@njit(cache=True, nogil=True, inline="always")
def atan2_pos(y, x):  # pragma: no cover - numba
    """atan2(y, x) mapped to [0, 2 pi) (float64 math, error < 2e-7 rad, branch-light)."""
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    mn = min(ax, ay)
    t = mn / mx if mx > 0.0 else 0.0
    t2 = t * t
    r = ((((((( _ATAN_C[7] * t2 + _ATAN_C[6]) * t2 + _ATAN_C[5]) * t2 + _ATAN_C[4]) * t2
             + _ATAN_C[3]) * t2 + _ATAN_C[2]) * t2 + _ATAN_C[1]) * t2 + _ATAN_C[0]) * t
    if ay > ax:
        r = 0.5 * math.pi - r
    if x < 0.0:
        r = math.pi - r
    if y < 0.0:
        r = 2.0 * math.pi - r
    return r


NCHUNKS = 8


@njit(cache=True, nogil=True, parallel=True)
def _decode_kernel(frames, phase_idx, lsq, gray_idx, gray_inv_idx, white_idx, black_idx,
                   gray_bits, complementary, min_contrast, min_mod, min_mod_ratio, sat_level,
                   full_scale, phase_out, mod_out, inten_out, flags_out):  # pragma: no cover - numba
    H = frames.shape[1]
    for c in prange(NCHUNKS):
        _decode_rows(frames, phase_idx, lsq, gray_idx, gray_inv_idx, white_idx, black_idx,
                     gray_bits, complementary, min_contrast, min_mod, min_mod_ratio, sat_level,
                     full_scale, phase_out, mod_out, inten_out, flags_out,
                     c * H // NCHUNKS, (c + 1) * H // NCHUNKS)


@njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _decode_rows(frames, phase_idx, lsq, gray_idx, gray_inv_idx, white_idx, black_idx,
                 gray_bits, complementary, min_contrast, min_mod, min_mod_ratio, sat_level,
                 full_scale, phase_out, mod_out, inten_out, flags_out, y0, y1):  # pragma: no cover - numba
    """Decode rows ``y0``..``y1`` of ``frames`` into the phase, modulation, intensity and flag outputs.

    Kept as one long function on purpose: it is a fused single-pass numba kernel (phase sums,
    Gray code, flags and unwrapping in one pass over the rows, into scratch vectors allocated once
    per call), and splitting it would add calls and intermediate arrays in the hot loop."""
    W = frames.shape[2]
    N = phase_idx.shape[0]
    nbits = gray_bits + (1 if complementary else 0)
    have_wb = white_idx >= 0 and black_idx >= 0
    inv_scale = np.float32(1.0 / full_scale)
    two_pi = 2.0 * math.pi
    a = np.empty(W, np.float32)
    cc = np.empty(W, np.float32)
    ss = np.empty(W, np.float32)
    vmax = np.empty(W, np.uint16)
    thr = np.empty(W, np.float32)
    code = np.empty(W, np.int32)
    tsum = np.empty(W, np.int32)
    k1 = np.zeros(W, np.int32)
    phis = np.empty(W, np.float64)
    fl = np.empty(W, np.int32)
    nan32 = np.float32(np.nan)
    for y in range(y0, y1):
        a[:] = 0.0
        cc[:] = 0.0
        ss[:] = 0.0
        vmax[:] = 0
        code[:] = 0
        for n in range(N):
            row = frames[phase_idx[n], y]
            l0 = np.float32(lsq[0, n])
            l1 = np.float32(lsq[1, n])
            l2 = np.float32(lsq[2, n])
            for x in range(W):
                v = row[x]
                fv = np.float32(v)
                a[x] += l0 * fv
                cc[x] += l1 * fv
                ss[x] += l2 * fv
                vmax[x] = v if v > vmax[x] else vmax[x]  # a select: the builtin max is a call
        # the Gray bits accumulate as the Gray code itself (one load and store per bit), turned
        # into the binary order once at the end; with white and black frames the threshold test
        # row > (white + black) / 2 in float32 is exactly the integer test 2 row > white + black
        if have_wb:
            wr = frames[white_idx, y]
            br = frames[black_idx, y]
            for x in range(W):
                tsum[x] = np.int32(wr[x]) + np.int32(br[x])
        else:
            for x in range(W):
                thr[x] = a[x]
        for b in range(nbits):
            row = frames[gray_idx[b], y]
            inv = gray_inv_idx[b]
            if inv >= 0:
                irow = frames[inv, y]
                for x in range(W):
                    code[x] = code[x] * 2 + np.int32(row[x] > irow[x])
            elif have_wb:
                for x in range(W):
                    code[x] = code[x] * 2 + np.int32(np.int32(row[x]) * 2 > tsum[x])
            else:
                for x in range(W):
                    code[x] = code[x] * 2 + np.int32(np.float32(row[x]) > thr[x])
        for x in range(W):  # Gray -> binary (nbits <= 17: prefix XOR over 32 bits)
            g = code[x]
            g ^= g >> 1
            g ^= g >> 2
            g ^= g >> 4
            g ^= g >> 8
            g ^= g >> 16
            code[x] = g
        if nbits > gray_bits:  # the complementary bit: the order of the first gray_bits bits
            for x in range(W):
                k1[x] = code[x] >> 1
        else:
            for x in range(W):
                k1[x] = code[x]
        for x in range(W):  # the wrapped phase in its own branch-free loop (it vectorises)
            phis[x] = atan2_pos(np.float64(ss[x]), np.float64(cc[x]))
        # modulation, intensity and flags: one branch-free loop per variant, over row views, so
        # that it vectorises (the per-pixel `if have_wb` and short-circuit `or` kept it scalar;
        # the noisy shadow pixels of a head scene then mispredicted)
        mrow = mod_out[y]
        irow = inten_out[y]
        frow = flags_out[y]
        prow = phase_out[y]
        if have_wb:
            wr = frames[white_idx, y]
            br = frames[black_idx, y]
            for x in range(W):
                c = np.float64(cc[x])
                s = np.float64(ss[x])
                B = math.sqrt(c * c + s * s)
                A = np.float64(a[x])
                contrast = np.float64(wr[x]) - np.float64(br[x])
                irow[x] = np.float32(wr[x]) * inv_scale
                f = (np.int32(contrast < min_contrast)
                     | ((np.int32(min_mod > B) | np.int32(min_mod_ratio * A > B)) << 1)
                     | (np.int32(vmax[x] >= sat_level) << 2))
                mrow[x] = np.float32(B)
                fl[x] = f
                frow[x] = np.uint8(f)
        else:
            for x in range(W):
                c = np.float64(cc[x])
                s = np.float64(ss[x])
                B = math.sqrt(c * c + s * s)
                A = np.float64(a[x])
                contrast = 2.0 * B
                irow[x] = np.float32(A + B) * inv_scale
                f = (np.int32(contrast < min_contrast)
                     | ((np.int32(min_mod > B) | np.int32(min_mod_ratio * A > B)) << 1)
                     | (np.int32(vmax[x] >= sat_level) << 2))
                mrow[x] = np.float32(B)
                fl[x] = f
                frow[x] = np.uint8(f)
        # the unwrapped phase (the order as integer arithmetic, not selects of branches)
        if nbits == 0:
            for x in range(W):
                prow[x] = np.float32(phis[x]) if fl[x] == 0 else nan32
        elif complementary:
            for x in range(W):
                phi = phis[x]
                # the order in float64 (exact small integers; the int64 form did not vectorise)
                k2 = np.float64((code[x] + 1) >> 1)
                mid = (phi > 0.5 * math.pi) & (phi < 1.5 * math.pi)
                hi = phi >= 1.5 * math.pi
                k = np.float64(k1[x]) if mid else (k2 - 1.0 if hi else k2)
                Phi = phi + two_pi * k
                prow[x] = np.float32(Phi) if fl[x] == 0 else nan32
        else:
            for x in range(W):
                Phi = phis[x] + two_pi * k1[x]
                prow[x] = np.float32(Phi) if fl[x] == 0 else nan32


@njit(cache=True, nogil=True, parallel=True)
def _fix_order_kernel(phase, out):  # pragma: no cover - numba
    """Snap each pixel's order by whole 2 pi steps to the median of its 3x3 valid neighbours."""
    H, W = phase.shape
    for y in prange(H):
        buf = np.empty(9, np.float64)
        for x in range(W):
            p = phase[y, x]
            out[y, x] = p
            if math.isnan(p):
                continue
            n = 0
            for dy in range(-1, 2):
                yy = y + dy
                if yy < 0 or yy >= H:
                    continue
                for dx in range(-1, 2):
                    xx = x + dx
                    if xx < 0 or xx >= W or (dx == 0 and dy == 0):
                        continue
                    q = phase[yy, xx]
                    if not math.isnan(q):
                        buf[n] = q
                        n += 1
            if n < 3:
                continue
            med = np.median(buf[:n])
            k = round((p - med) / (2.0 * math.pi))
            if k != 0:
                out[y, x] = p - 2.0 * math.pi * k


def fix_order_jumps(phase: np.ndarray) -> np.ndarray:
    """Correct whole-period order errors (2 pi jumps) against the 3x3 neighbourhood median.

    Used where no complementary bit exists; ``phase`` is float32 (H, W) with NaN invalid.
    """
    if phase.dtype != np.float32 or phase.ndim != 2:
        raise ParameterError("phase must be a float32 (H, W) array")
    out = np.empty_like(phase)
    _fix_order_kernel(np.ascontiguousarray(phase), out)
    return out


def decode_frames(frames: np.ndarray, plan: DecodePlan, *, bit_depth: int = 10,
                  min_contrast_dn: float = 8.0, min_modulation_dn: float = 4.0,
                  min_modulation_ratio: float = 0.05, reject_saturated: bool = True) -> DecodeResult:
    """Decode one camera's frames (uint16 (F, H, W) raw DN) under ``plan``.

    Thresholds are in DN of the ``bit_depth``-bit raw values.  Raises
    :class:`~scanner.errors.DecodeError` for frames that do not fit the plan.
    """
    if not isinstance(frames, np.ndarray) or frames.ndim != 3:
        raise DecodeError("frames must be a (frames, height, width) array")
    if frames.dtype != np.uint16:
        raise DecodeError(f"frames must be uint16 raw values, got {frames.dtype}")
    if frames.shape[0] != plan.n_frames:
        raise DecodeError(f"{frames.shape[0]} frames but the sequence has {plan.n_frames}")
    if not (1 <= bit_depth <= 16):
        raise ParameterError(f"bit_depth {bit_depth} must be in [1, 16]")
    frames = np.ascontiguousarray(frames)
    _, H, W = frames.shape
    full = float((1 << bit_depth) - 1)
    sat_level = (1 << bit_depth) - 1 if reject_saturated else (1 << 16)
    phase = np.empty((H, W), np.float32)
    mod = np.empty((H, W), np.float32)
    inten = np.empty((H, W), np.float32)
    flags = np.empty((H, W), np.uint8)
    _decode_kernel(frames, plan.phase_idx, plan.phase_lsq, plan.gray_idx, plan.gray_inv_idx,
                   int(plan.white_idx), int(plan.black_idx), int(plan.gray_bits), bool(plan.complementary),
                   float(min_contrast_dn), float(min_modulation_dn), float(min_modulation_ratio),
                   int(sat_level), full, phase, mod, inten, flags)
    if plan.gray_bits > 0 and not plan.complementary:
        phase = fix_order_jumps(phase)
    return DecodeResult(phase, mod, inten, flags)
