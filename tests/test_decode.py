"""Decode kernels against a slow pure-numpy reference, and against the true projector phase."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scanner.decode import (
    FLAG_LOW_MODULATION,
    FLAG_SATURATED,
    FLAG_SHADOW,
    DecodePlan,
    decode_frames,
)
from scanner.errors import CaptureFormatError, DecodeError
from scanner.patterns import PatternSet, Sequence

# ----------------------------------------------------------------------------------------------
# reference implementation (straight from the definitions in scanner/patterns.py)


def reference_decode(frames: np.ndarray, seq: Sequence, *, bit_depth: int, min_contrast: float,
                     min_mod: float, min_ratio: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unwrapped phase with NaN, modulation, flags) computed per definition in float64."""
    c = seq.coding
    N = int(c["steps"])
    gbits = int(c["gray_bits"])
    comp = bool(c.get("complementary")) and gbits > 0
    I = frames.astype(np.float64)
    ph = {f["step"]: (i, f.get("shift_rad", 2 * math.pi * f["step"] / N))
          for i, f in enumerate(seq.frames) if f["kind"] == "phase"}
    idx = [ph[n][0] for n in range(N)]
    d = np.array([ph[n][1] for n in range(N)])
    # least squares I_n = A + C cos d_n + S sin d_n
    M = np.stack([np.ones(N), np.cos(d), np.sin(d)], 1)
    sol = np.linalg.lstsq(M, I[idx].reshape(N, -1), rcond=None)[0].reshape(3, *I.shape[1:])
    A, C, S = sol
    B = np.hypot(C, S)
    phi = np.mod(np.arctan2(S, C), 2 * math.pi)
    white = [i for i, f in enumerate(seq.frames) if f["kind"] == "white"]
    black = [i for i, f in enumerate(seq.frames) if f["kind"] == "black"]
    if white and black:
        thr = (I[white[0]] + I[black[0]]) / 2
        contrast = I[white[0]] - I[black[0]]
    else:
        thr = A
        contrast = 2 * B
    nbits = gbits + (1 if comp else 0)
    bits = []
    for b in range(nbits):
        i = seq.indices("gray", bit=b, inverted=False)[0]
        inv = seq.indices("gray", bit=b, inverted=True)
        bits.append((I[i] > I[inv[0]]) if inv else (I[i] > thr))
    gray = np.zeros(I.shape[1:], np.int64)
    for b in bits:
        gray = gray * 2 + b
    binv = gray.copy()
    s = gray >> 1
    while s.any():
        binv ^= s
        s >>= 1
    if nbits == 0:
        Phi = phi
    elif comp:
        k1 = binv >> 1
        k2 = (binv + 1) // 2
        Phi = np.where(phi <= math.pi / 2, phi + 2 * math.pi * k2,
                       np.where(phi < 3 * math.pi / 2, phi + 2 * math.pi * k1,
                                phi + 2 * math.pi * (k2 - 1)))
    else:
        Phi = phi + 2 * math.pi * binv
    flags = np.zeros(I.shape[1:], np.uint8)
    flags[contrast < min_contrast] |= FLAG_SHADOW
    flags[(min_mod > B) | (min_ratio * A > B)] |= FLAG_LOW_MODULATION
    flags[I[idx].max(0) >= (1 << bit_depth) - 1] |= FLAG_SATURATED
    return np.where(flags == 0, Phi, np.nan), B, flags


# ----------------------------------------------------------------------------------------------
# synthetic frames: a smooth projector-coordinate field seen through blur + noise


def projector_field(H: int, W: int, width: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = np.arange(W)[None, :]
    v = np.arange(H)[:, None]
    a = rng.uniform(0.7, 1.1)
    x = (5.0 + a * u * (width - 12) / W + 3.0 * np.sin(v / 17.0 + rng.uniform(0, 6))
         + 0.002 * (u - W / 2) ** 2 / 10)
    return x.astype(np.float64)


def render(seq: Sequence, x: np.ndarray, *, bit_depth: int = 10, blur: float = 0.8, noise: float = 2.0,
           amp: float = 500.0, offset: float = 40.0, seed: int = 0,
           shadow: np.ndarray | None = None) -> np.ndarray:
    """Frames (uint16) of the sequence at projector coordinates ``x`` (blurred binary/sine)."""
    rng = np.random.default_rng(seed)
    c = seq.coding
    P = float(c["period_px"])
    gbits = int(c["gray_bits"])
    xo = x - float(c.get("phase_origin_px", 0.0))
    out = np.empty((len(seq), *x.shape), np.uint16)
    offs = np.linspace(-2.5 * blur, 2.5 * blur, 11)
    wts = np.exp(-0.5 * (offs / blur) ** 2)
    wts /= wts.sum()
    for i, f in enumerate(seq.frames):
        k = f["kind"]
        if k == "white":
            val = np.ones_like(x)
        elif k == "black":
            val = np.zeros_like(x)
        else:
            val = np.zeros_like(x)
            for o, w in zip(offs, wts):
                xx = np.maximum(xo + o, 0)
                if k == "phase":
                    sh = f.get("shift_rad", 2 * math.pi * f["step"] / c["steps"])
                    arg = 2 * math.pi * xx / P - sh
                    v = 0.5 + 0.5 * np.cos(arg) if c.get("fringe") == "sine" else (np.cos(arg) > 0)
                else:
                    b = f["bit"]
                    if b < gbits:
                        q = np.floor(xx / P).astype(np.int64)
                        v = ((q ^ (q >> 1)) >> (gbits - 1 - b)) & 1
                    else:
                        q = np.floor(2 * xx / P).astype(np.int64)
                        v = (q ^ (q >> 1)) & 1
                    if f.get("inverted"):
                        v = 1 - v
                val += w * v
        mu = offset + amp * val
        if shadow is not None:
            mu = np.where(shadow, offset, mu)
        mu = mu + rng.normal(0, noise, mu.shape)
        out[i] = np.clip(np.rint(mu), 0, (1 << bit_depth) - 1)
    return out


def shuffled(seq: Sequence, frames: np.ndarray, seed: int) -> tuple[Sequence, np.ndarray]:
    """The same capture with its frames in another order (the sequence says which is which)."""
    perm = np.random.default_rng(seed).permutation(len(seq))
    doc = seq.to_dict()
    doc["frames"] = [doc["frames"][i] for i in perm]
    return Sequence.from_dict(doc), frames[perm]


CASES = [
    dict(period_px=16.0, steps=8),
    dict(period_px=20.5, steps=3),
    dict(period_px=12.0, steps=4, inverse=True),
    dict(period_px=32.0, steps=12, white_black=False),
    dict(period_px=64.0, steps=12, fringe="sine", white_black=False, inverse=True),
    dict(period_px=18.0, steps=5, complementary=False),
    dict(period_px=600.0, steps=6, gray_bits=0, fringe="sine"),
]


@pytest.mark.parametrize("case", CASES, ids=[str(i) for i in range(len(CASES))])
def test_kernel_matches_reference(case: dict) -> None:
    width = 640
    seq = PatternSet(width=width, height=8, **case).sequence()
    H, W = 48, 96
    x = projector_field(H, W, width, seed=3)
    shadow = np.zeros((H, W), bool)
    shadow[5:12, 20:30] = True
    frames = render(seq, x, seed=1, shadow=shadow)
    frames[0, 40, 50] = 1023  # a saturated pixel (if frame 0 is a phase frame it is flagged)
    seq, frames = shuffled(seq, frames, seed=7)
    kw = dict(min_contrast=10.0, min_mod=5.0, min_ratio=0.05)
    ref_phase, ref_mod, ref_flags = reference_decode(frames, seq, bit_depth=10, **kw)
    res = decode_frames(frames, DecodePlan.from_sequence(seq), bit_depth=10, min_contrast_dn=10.0,
                        min_modulation_dn=5.0, min_modulation_ratio=0.05)
    np.testing.assert_allclose(res.modulation, ref_mod, rtol=1e-4, atol=1e-3)
    assert np.mean(res.flags == ref_flags) > 0.999
    assert np.all(res.flags[shadow] & FLAG_SHADOW)
    both = ~np.isnan(ref_phase) & ~np.isnan(res.phase)
    assert both.sum() > 0.8 * H * W
    diff = res.phase[both] - ref_phase[both]
    if case.get("complementary", True):
        # complementary decoding: kernel and reference agree everywhere (float32 rounding only)
        assert np.abs(diff).max() < 2e-3
    else:
        # plain Gray code: the kernel additionally repairs isolated order jumps the reference keeps
        assert np.mean(np.abs(diff) < 2e-3) > 0.99


@pytest.mark.parametrize("case", CASES[:5], ids=[str(i) for i in range(5)])
def test_phase_is_true_projector_coordinate(case: dict) -> None:
    """Unwrapped phase = 2 pi (x - origin) / P with no order errors, even with blurred edges."""
    width = 640
    seq = PatternSet(width=width, height=8, **case).sequence()
    x = projector_field(40, 200, width, seed=5)
    frames = render(seq, x, blur=1.6, noise=1.0, seed=2)
    res = decode_frames(frames, DecodePlan.from_sequence(seq), min_contrast_dn=10, min_modulation_dn=5)
    P = float(seq.coding["period_px"])
    ok = res.valid
    assert ok.mean() > 0.97
    err_px = res.phase[ok] * P / (2 * math.pi) - x[ok]
    # binary fringes carry harmonics: a small smooth error, never a period jump
    assert np.abs(err_px).max() < 0.25 * P
    assert np.sqrt(np.mean(err_px ** 2)) < (0.05 * P if case.get("fringe") == "sine" else 0.1 * P)


def test_order_never_rounded_at_gray_edges() -> None:
    """Heavy blur puts Gray edges far from the phase wrap; complementary decoding still has no jumps."""
    seq = PatternSet(width=640, height=8, period_px=16, steps=8).sequence()
    x = np.tile(np.linspace(3, 630, 4000), (2, 1))
    frames = render(seq, x, blur=2.5, noise=0.5, seed=4)
    res = decode_frames(frames, DecodePlan.from_sequence(seq), min_contrast_dn=10, min_modulation_dn=5)
    ph = res.phase[0]
    steps = np.diff(ph[~np.isnan(ph)])
    assert steps.min() > -0.05 and steps.max() < 0.5  # monotonic, no 2 pi jumps


def test_boundary_validation() -> None:
    seq = PatternSet(width=640, height=8).sequence()
    plan = DecodePlan.from_sequence(seq)
    good = np.zeros((len(seq), 4, 4), np.uint16)
    with pytest.raises(DecodeError, match="uint16"):
        decode_frames(good.astype(np.float32), plan)
    with pytest.raises(DecodeError, match="frames"):
        decode_frames(good[:-1], plan)
    with pytest.raises(DecodeError):
        decode_frames(good[0], plan)


def test_degenerate_shifts_rejected() -> None:
    doc = PatternSet(width=640, height=8, steps=3).sequence().to_dict()
    for f in doc["frames"]:
        if f["kind"] == "phase":
            f["shift_rad"] = 0.5
    with pytest.raises(CaptureFormatError, match="shifts"):
        DecodePlan.from_sequence(Sequence.from_dict(doc))


def test_dark_frames_are_invalid_not_garbage() -> None:
    seq = PatternSet(width=640, height=8).sequence()
    frames = np.full((len(seq), 6, 7), 12, np.uint16)
    res = decode_frames(frames, DecodePlan.from_sequence(seq))
    assert not res.valid.any()
    assert np.isnan(res.phase).all()
