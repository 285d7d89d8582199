"""The fused cleanup (scanner.stereo.fused) against the stage-by-stage chain it replaces.

The chain: remove_outliers (3 x 3) -> reject_edge_pixels -> reject_grazing.  The fused passes
must keep exactly the same points with exactly the same view cosines, also with spikes,
holes, strips and points on the image border, with each test switched off, and with row spans
narrower than the frame.
"""

from __future__ import annotations

import numpy as np
import pytest

from scanner.errors import ParameterError
from scanner.stereo import reject_edge_pixels, reject_grazing, remove_outliers
from scanner.stereo.fused import count_zero, finite_mask, fused_cleanup, row_spans

CR = np.array([-100.0, 0.5, 2.0])  # right camera centre (mm, left frame)


def _scene(seed: int = 3, H: int = 120, W: int = 160) -> np.ndarray:
    """A tilted plane with a sphere cap in front (depth step), noise, spikes, holes, a 1-px strip."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x, y = (u - W / 2) * 0.4, (v - H / 2) * 0.4
    z = 400.0 + 0.3 * x + 0.1 * y
    r2 = (u - 70) ** 2 + (v - 60) ** 2
    cap = r2 < 30 ** 2
    z[cap] = 350.0 - np.sqrt(np.maximum(30.0 ** 2 - r2[cap], 0)) * 0.4
    z += rng.normal(0, 0.05, z.shape)
    spikes = rng.random(z.shape) < 0.01
    z[spikes] += rng.normal(0, 20, spikes.sum())
    z[rng.random(z.shape) < 0.02] = np.nan
    z[10:14, 20:60] = np.nan
    z[40, :] = np.nan
    z[:, 100] = np.nan
    z[:, 102] = np.nan  # column 101 is a 1-px strip
    z[:, :3] = np.nan  # rows start late: spans narrower than the frame
    z[100:, :] = np.nan  # empty rows
    pts = np.stack([x * z / 400.0, y * z / 400.0, z], -1).astype(np.float32)
    pts[np.isnan(z)] = np.nan
    return np.ascontiguousarray(pts)


def _chain(pts, max_dz, min_support, tol, min_cos):
    have = ~np.isnan(pts[..., 0])
    keep = remove_outliers(pts, 1, max_dz, min_support) if min_support > 0 else have.copy()
    n_sup = int(keep.sum())
    keep = reject_edge_pixels(pts, keep, tol)
    n_edge = int(keep.sum())
    keep = keep.copy()
    vcos = reject_grazing(pts, keep, CR, min_cos)
    return have, keep, vcos, n_sup, n_edge


@pytest.mark.parametrize("max_dz,min_support,tol,min_cos", [
    (2.5, 3, 0.4, 0.1), (1.0, 5, 0.4, 0.5), (2.5, 3, 0.0, 0.1), (2.5, 0, 0.4, 0.1), (2.5, 3, 0.4, 0.0)])
def test_fused_cleanup_equals_the_chain(max_dz, min_support, tol, min_cos) -> None:
    pts = _scene()
    have, keep, vcos, n_sup, n_edge = _chain(pts, max_dz, min_support, tol, min_cos)
    spans, n_valid = row_spans(np.ascontiguousarray(pts[..., 2]))
    assert n_valid == int(have.sum())
    h2, k2, v2, n = fused_cleanup(pts, spans, max_dz, min_support, tol, CR, min_cos)
    np.testing.assert_array_equal(h2, have)
    np.testing.assert_array_equal(k2, keep)
    np.testing.assert_array_equal(v2[keep], vcos[keep])
    assert int(n.pop("kept_per_band").sum()) == int(keep.sum())
    assert n == {"triangulated": int(have.sum()), "supported": n_sup, "edge_kept": n_edge,
                 "kept": int(keep.sum())}
    # the scene exercises every rule
    assert int(have.sum()) > n_sup > n_edge > int(keep.sum()) or min_support == 0 or tol == 0 or min_cos == 0


def test_work_buffers_are_reused_and_results_fresh() -> None:
    pts = _scene(seed=5)
    spans, _ = row_spans(np.ascontiguousarray(pts[..., 2]))
    sup = np.ones(pts.shape[:2], np.bool_)  # stale contents must not leak into the result
    vc = np.full(pts.shape[:2], -7.0, np.float32)
    h1, k1, v1, _ = fused_cleanup(pts, spans, 2.5, 3, 0.4, CR, 0.1, support=sup, view_cos=vc)
    assert v1 is vc
    h2, k2, _v2, _ = fused_cleanup(pts, spans, 2.5, 3, 0.4, CR, 0.1)
    np.testing.assert_array_equal(k1, k2)
    np.testing.assert_array_equal(h1, h2)


def test_spans_counts_and_masks() -> None:
    a = np.full((4, 6), np.nan, np.float32)
    a[1, 2:5] = 1.0
    a[1, 3] = np.nan
    a[3, 0] = 2.0
    spans, n = row_spans(a)
    assert spans.tolist() == [[0, 0], [2, 5], [0, 0], [0, 1]] and n == 3
    m, k = finite_mask(a)
    np.testing.assert_array_equal(m, ~np.isnan(a))
    assert k == 3
    f = np.array([[0, 1, 0], [4, 0, 0]], np.uint8)
    assert count_zero(f) == 4
    with pytest.raises(ParameterError):
        row_spans(a.astype(np.float64))
    with pytest.raises(ParameterError):
        fused_cleanup(np.zeros((4, 6), np.float32), spans, 2.5, 3, 0.4, CR, 0.1)


@pytest.mark.parametrize("velocity", [(0.0, 0.0, 10.0), (3.0, -8.0, 1.5)])
def test_fused_compensation_equals_motion_compensate(velocity) -> None:
    """compensate_along_rays moves the same points as scanner.motion.compensate (normals from the
    unmoved map, grazing normals floored, undefined ones left alone), to float32 rounding, and
    nothing else."""
    from scanner.motion import compensate
    from scanner.stereo.fused import compensate_along_rays

    pts = _scene()
    _have, keep, _vc, _n = fused_cleanup(pts, row_spans(pts[..., 2].copy())[0], 2.5, 3, 0.4, CR, 0.1)
    spans = row_spans(np.where(keep, pts[..., 2], np.nan).astype(np.float32))[0]
    a, b = pts.copy(), pts.copy()
    v = np.array(velocity)
    n_ref = compensate(a, keep, v, 0.04)
    work = np.full(keep.shape, 7.0, np.float32)  # stale content must not leak
    n = compensate_along_rays(b, keep, spans, v, 0.04, work=work)
    assert n == n_ref > 0.5 * np.count_nonzero(keep)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    assert np.allclose(a, b, atol=1e-4, rtol=0, equal_nan=True)  # 2 ulp at 400 mm
    moved = np.any((b != pts) & ~np.isnan(pts), axis=-1)
    assert not np.any(moved & ~keep) and np.count_nonzero(moved) > 0.5 * n
    assert compensate_along_rays(b, keep, spans, np.zeros(3), 0.04) == 0
    with pytest.raises(ParameterError):
        compensate_along_rays(b[..., :2].copy(), keep, spans, v, 0.04)


def test_compact_confidence_matches_the_formula_with_libm_exp() -> None:
    """compact's confidences (a polynomial exp within the LR tolerance, libm's beyond it) equal
    min(1, mod / scale) * min(1, cos / 0.5) * exp(-(resid / tol)^2) in float64 rounded to
    float32, to at most 1 float32 ulp; the exp itself is within 1 float64 ulp of libm's."""
    import math

    from scanner.stereo import compact
    from scanner.stereo.cleanup import _EXP_XMIN, _exp_small

    xs = np.concatenate([np.linspace(_EXP_XMIN, 0.0, 20001), [-0.5 * math.log(2.0), -0.0]])
    ulp = np.array([abs(np.float64(_exp_small(float(x))).view(np.int64)
                        - np.float64(math.exp(x)).view(np.int64)) for x in xs])
    assert ulp.max() <= 1
    rng = np.random.default_rng(4)
    H, W = 64, 96
    pts = rng.normal(0, 1, (H, W, 3)).astype(np.float32)
    keep = rng.random((H, W)) < 0.9
    mod = rng.uniform(0, 80, (H, W)).astype(np.float32)
    resid = rng.uniform(0, 0.45, (H, W)).astype(np.float32)  # beyond tol 0.3 too: libm's path
    resid[rng.random((H, W)) < 0.01] = np.nan
    inten = rng.uniform(-0.1, 1.1, (H, W)).astype(np.float32)
    vcos = rng.uniform(0, 1, (H, W)).astype(np.float32)
    _P, C, I, X = compact(pts.copy(), keep, mod, 51.15, resid, 0.3, inten, vcos)
    u, v = X[:, 0].astype(int), X[:, 1].astype(int)
    q = np.minimum(mod[v, u].astype(np.float64) / 51.15, 1.0)  # float64, as the kernel
    g = np.minimum(vcos[v, u].astype(np.float64) / 0.5, 1.0)
    rr = resid[v, u].astype(np.float64) / 0.3
    ref = (q * g * np.exp(-rr * rr)).astype(np.float32)
    assert len(C) == int(keep.sum()) and np.array_equal(np.isnan(C), np.isnan(ref))
    fin = np.isfinite(ref)
    d = np.abs(C[fin].view(np.int32).astype(np.int64) - ref[fin].view(np.int32).astype(np.int64))
    assert d.max() <= 1
    np.testing.assert_array_equal(I, np.clip(inten[v, u], 0.0, 1.0))
