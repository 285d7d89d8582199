"""The phase matchers (scanner.stereo.matching) against a plain-Python transcription of the walk.

The kernel writes the walk out in one loop for speed; the reference below is the algorithm as
the module docstring states it (walk from the neighbour's disparity, then from the row's phase
index, edge extrapolation), pixel by pixel, on small synthetic maps with noise (non-monotonic
steps), NaN holes, a phase jump and rows between and exactly on the rectified grid."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from scanner.stereo import match_left, match_rows
from scanner.stereo.matching import phase_index


def _rowval(Rm, j0, t, x):
    a = Rm[j0, x]
    if t == 0.0:
        return float(a)
    return float(a) + float(Rm[j0 + 1, x] - a) * float(t)  # the difference in float32


def _edge(Rm, j0, t, p, i, a, b, lo, hi, gmax, edge):
    if not math.isnan(a) and math.isnan(b) and p > a and i - 1 >= lo:
        g = a - _rowval(Rm, j0, t, i - 1)
        if 0.0 < g <= gmax and (p - a) / g <= edge:
            return i + (p - a) / g
    elif math.isnan(a) and not math.isnan(b) and p < b and i + 2 <= hi:
        g = _rowval(Rm, j0, t, i + 2) - b
        if 0.0 < g <= gmax and (b - p) / g <= edge:
            return i + 1 - (b - p) / g
    return -1.0


def _walk(Rm, j0, t, p, i, lo, hi, gmax, steps, edge):
    i = min(max(i, lo), hi - 1)
    a, b = _rowval(Rm, j0, t, i), _rowval(Rm, j0, t, i + 1)
    for _ in range(steps):
        if math.isnan(a) or math.isnan(b):
            return _edge(Rm, j0, t, p, i, a, b, lo, hi, gmax, edge)
        if a <= p <= b:
            return i + (p - a) / (b - a) if 0.0 < b - a <= gmax else -1.0
        if p < a:
            if i <= lo:
                return -1.0
            i -= 1
            a, b = _rowval(Rm, j0, t, i), a
        else:
            if i + 1 >= hi:
                return -1.0
            i += 1
            a, b = b, _rowval(Rm, j0, t, i + 1)
    return -1.0


def _crossing(Rm, T, p0, binw, j0, t, p, xg, xlo, xhi, gmax, max_walk, edge):
    lo, hi = max(xlo, 0), min(xhi, Rm.shape[1] - 1)
    if hi <= lo:
        return -1.0
    if max_walk > 0:
        xs = _walk(Rm, j0, t, p, math.floor(xg), lo, hi, gmax, max_walk, edge)
        if xs >= 0.0:
            return xs
    kb = int((p - p0) / binw)
    if kb < 0 or kb >= T.shape[1]:
        return -1.0
    start = T[j0, kb]
    if start < 0 and kb + 1 < T.shape[1]:
        start = T[j0, kb + 1]
    if start < 0 or start < lo or start >= hi:
        return -1.0
    return _walk(Rm, j0, t, p, int(start), lo, hi, gmax, 12, edge)


def _ref_match_left(phase, lu, lv, Rm, dmin, dmax, cxo, gmax, max_walk=6, edge=1.0):
    T, p0 = phase_index(Rm, gmax, 0.5 * gmax)
    out = np.full(phase.shape, np.nan)
    for y in range(phase.shape[0]):
        have, dprev = False, 0.5 * (dmin + dmax)
        for x in range(phase.shape[1]):
            p = float(phase[y, x])
            j0 = math.floor(lv[y, x])
            t = lv[y, x] - j0
            if math.isnan(p) or j0 < 0 or j0 + 1 >= Rm.shape[0]:
                continue
            base = lu[y, x] - cxo
            xs = _crossing(Rm, T, p0, 0.5 * gmax, j0, t, p, base - dprev, math.floor(base - dmax),
                           math.ceil(base - dmin) + 1, gmax, max_walk if have else 0, edge)
            have = xs >= 0.0
            if have:
                out[y, x] = xs
                dprev = base - xs
    return out


def _ref_match_rows(Rm, Lm, dmin, dmax, cxo, gmax, max_walk=6, edge=1.0):
    T, p0 = phase_index(Lm, gmax, 0.5 * gmax)
    out = np.full(Rm.shape, np.nan)
    for y in range(Rm.shape[0]):
        have, dprev = False, 0.0
        for x in range(Rm.shape[1]):
            p = float(Rm[y, x])
            if math.isnan(p):
                continue
            base = x + cxo
            xs = _crossing(Lm, T, p0, 0.5 * gmax, y, 0.0, p, base + dprev, math.floor(base + dmin),
                           math.ceil(base + dmax) + 1, gmax, max_walk if have else 0, edge)
            have = xs >= 0.0
            if have:
                out[y, x] = xs - base
                dprev = xs - base
    return out


def _scene(seed: int):
    """Right and left rectified phase maps (rad, float32) of a ramp with noise, NaN holes, a jump
    and a short backwards stretch, and the left original grid's phase and rectified positions."""
    rng = np.random.default_rng(seed)
    Hr, Wr, H, W = 26, 180, 20, 150
    cxo = 12.0

    def clean(u, v):
        return 0.3 * u + 0.01 * v + 0.2 * np.sin(u / 17.0) + np.where(u > 120, 6.0, 0.0)

    def holes(a):
        a[rng.random(a.shape) < 0.03] = np.nan
        a[5:9, 60:66] = np.nan
        return a

    ur, vr = np.meshgrid(np.arange(Wr, dtype=np.float64), np.arange(Hr, dtype=np.float64))
    d_r = 20.0 + 4.0 * np.sin(vr / 5.0) + 3.0 * np.cos(ur / 40.0)
    Rm = holes((clean(ur, vr) + rng.normal(0, 0.03, ur.shape)).astype(np.float32))
    Rm[10, 80:84] = Rm[10, 80:84][::-1]  # a backwards stretch: some brackets fail
    Lm = holes((clean(ur - cxo - d_r, vr) + rng.normal(0, 0.03, ur.shape)).astype(np.float32))
    x, y = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    lu = x + 35.0 + 0.5 * np.sin(y / 3.0)
    lv = y + 1.5 + 0.4 * np.sin(x / 11.0)
    lv[3] = 4.0  # a row exactly on the rectified grid (no interpolation between rows)
    d = 20.0 + 4.0 * np.sin(lv / 5.0) + 3.0 * np.cos(lu / 40.0)
    phase = holes((clean(lu - cxo - d, lv) + rng.normal(0, 0.03, lu.shape)).astype(np.float32))
    return SimpleNamespace(Rm=Rm, Lm=Lm, phase=phase, lu=lu, lv=lv, cxo=cxo)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_match_left_equals_the_walk_pixel_by_pixel(seed) -> None:
    s = _scene(seed)
    rect = SimpleNamespace(left_u=s.lu, left_v=s.lv, cx1=s.cxo + 100.0, cx2=100.0)
    got = match_left(s.phase, rect, s.Rm, 5.0, 45.0, 1.0)
    ref = _ref_match_left(s.phase, s.lu, s.lv, s.Rm, 5.0, 45.0, s.cxo, 1.0)
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    assert np.isfinite(ref).mean() > 0.8 and np.isnan(ref[np.isfinite(s.phase)]).any()
    np.testing.assert_allclose(got[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=0, atol=2e-5)
    # the spans only skip columns that hold no phase
    spans = np.zeros((s.phase.shape[0], 2), np.int32)
    spans[:, 1] = s.phase.shape[1]
    spans[3] = (40, 90)
    ph = s.phase.copy()
    ph[3, :40] = np.nan
    ph[3, 90:] = np.nan
    a = match_left(ph, rect, s.Rm, 5.0, 45.0, 1.0, spans=spans)
    b = match_left(ph, rect, s.Rm, 5.0, 45.0, 1.0)
    assert np.array_equal(a, b, equal_nan=True)


@pytest.mark.parametrize("seed", [0, 3])
def test_match_rows_equals_the_walk_pixel_by_pixel(seed) -> None:
    s = _scene(seed)
    rect = SimpleNamespace(cx1=s.cxo + 100.0, cx2=100.0)
    got = match_rows(s.Rm, s.Lm, rect, 5.0, 45.0, 1.0)
    ref = _ref_match_rows(s.Rm, s.Lm, 5.0, 45.0, s.cxo, 1.0)
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    assert np.isfinite(ref).mean() > 0.7
    np.testing.assert_allclose(got[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=0, atol=2e-5)


def _ramp(h: int = 40, w: int = 60, slope: float = 0.9, seed: int = 0) -> np.ndarray:
    """An unwrapped phase ramp (rad) along x with a gentle term along y and sensor-like noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    return (slope * x + 0.05 * y + 0.03 * rng.standard_normal((h, w))).astype(np.float32)


@pytest.mark.parametrize("slope", [0.3, 2.2])  # nominal and near the matcher's step limit
def test_repair_orders_gives_isolated_wrong_orders_their_neighbours_order(slope) -> None:
    from scanner.stereo import repair_orders

    ph = _ramp(slope=slope)
    truth = ph.copy()
    bad = [(5, 7, 13), (20, 30, -13), (33, 44, 1), (34, 45, -2), (12, 1, 3)]  # (y, x, periods)
    for y, x, k in bad:
        ph[y, x] += np.float32(2 * math.pi * k)
    out, n = repair_orders(ph, 2.356)
    assert n == len(bad)
    np.testing.assert_allclose(out, truth, atol=1e-4)
    assert ph[5, 7] != truth[5, 7]  # the input is not modified


def test_repair_orders_leaves_clean_phase_steps_and_odd_outliers_alone() -> None:
    from scanner.stereo import repair_orders

    ph = _ramp()
    same, n = repair_orders(ph, 2.356)
    assert n == 0 and same is ph  # nothing to correct: the input itself, no copy
    # a silhouette / occlusion: a jump of exactly two periods between two half-planes, holes,
    # and a spike that is no whole number of periods (a mixed pixel) are not order errors
    ph[:, 30:] += np.float32(4 * math.pi)
    ph[10:14, 10:14] = np.nan
    ph[25, 15] += np.float32(math.pi * 1.3)
    out, n = repair_orders(ph, 2.356)
    assert n == 0 and out is ph
    # a lone pixel inside a hole has no three neighbour pairs: undecidable, kept as it is
    ph[10:13, 40:43] = np.nan
    ph[11, 41] = ph[11, 39] + np.float32(2 * math.pi)
    assert repair_orders(ph, 2.356)[1] == 0
