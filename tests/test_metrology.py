"""VDI/VDE 2634-2 figures on exact synthetic point sets with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from scanner.errors import ParameterError
from scanner.selftest import metrology as m


def sphere_cap(center, radius, n, rng, max_polar_deg=80.0, noise=0.0):
    """Points on the camera-facing cap of a sphere (the scanner looks along +z)."""
    u = rng.uniform(np.cos(np.radians(max_polar_deg)), 1.0, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    s = np.sqrt(1 - u * u)
    d = np.column_stack([s * np.cos(phi), s * np.sin(phi), -u])  # towards the camera
    r = radius + (rng.normal(0, noise, n) if noise else 0.0)
    return np.asarray(center) + d * np.asarray(r)[..., None] if noise else np.asarray(center) + d * radius


def plane_patch(normal, offset, n, rng, half=60.0, noise=0.0):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(normal, [0, 1, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    uv = rng.uniform(-half, half, (n, 2))
    p = offset * normal + uv[:, :1] * a + uv[:, 1:] * b
    if noise:
        p += rng.normal(0, noise, (n, 1)) * normal
    return p


def test_sphere_fit_exact_recovers_centre_and_radius():
    rng = np.random.default_rng(1)
    c = np.array([12.0, -7.5, 420.0])
    p = sphere_cap(c, 12.7, 5000, rng)
    fit = m.fit_sphere(p)
    assert np.allclose(fit.center, c, atol=1e-8)
    assert fit.radius == pytest.approx(12.7, abs=1e-9)
    assert fit.form_error < 1e-8  # PF of a perfect sphere ~ 0
    assert m.probing_error_size(p, 25.4) == pytest.approx(0.0, abs=1e-8)


def test_sphere_fit_with_noise_is_unbiased_and_pf_matches_range():
    rng = np.random.default_rng(2)
    c = np.array([0.0, 0.0, 350.0])
    p = sphere_cap(c, 15.0, 20000, rng, noise=0.02)
    fit = m.fit_sphere(p)
    assert np.linalg.norm(fit.center - c) < 0.005
    assert abs(fit.radius - 15.0) < 0.002
    # range of 20000 Gaussian samples with 0.3 % trimmed: roughly 2 * 2.97 sigma
    assert 0.10 < fit.form_error < 0.16
    assert fit.n_excluded == 60
    assert fit.rms == pytest.approx(0.02, rel=0.05)


def test_sphere_scale_error_shows_in_ps_not_pf():
    rng = np.random.default_rng(3)
    c = np.array([5.0, 2.0, 400.0])
    p = sphere_cap(c, 12.5, 4000, rng) * 1.003  # whole scene scaled, like a 0.3 % baseline error
    pe = m.evaluate_sphere(p, 25.0)
    assert pe.figures["PS"] == pytest.approx(25.0 * 0.003, abs=1e-6)
    assert pe.figures["PF"] < 1e-6


def test_outlier_exclusion_limited_to_0p3_percent():
    rng = np.random.default_rng(4)
    c = np.array([0.0, 0.0, 300.0])
    p = sphere_cap(c, 10.0, 10000, rng)
    # 30 spikes (0.3 %) are excluded, PF stays ~0; 31 are not all excluded
    spikes = p[:31].copy()
    direction = (spikes - c) / 10.0
    p[:30] = c + direction[:30] * 10.5
    assert m.fit_sphere(p).form_error < 1e-6
    p[30] = c + direction[30] * 10.5
    assert m.fit_sphere(p).form_error > 0.4
    with pytest.raises(ParameterError):
        m.fit_sphere(p, exclude_fraction=0.01)


def test_form_defect_raises_pf():
    rng = np.random.default_rng(5)
    c = np.array([0.0, 0.0, 500.0])
    p = sphere_cap(c, 12.5, 8000, rng)
    # a 0.2 mm bump on part of the cap (not an outlier: 5 % of the points)
    d = (p - c) / 12.5
    bump = d[:, 0] > 0.6
    p[bump] = c + d[bump] * 12.7
    assert m.fit_sphere(p).form_error > 0.15


def test_plane_fit_exact_and_noisy():
    rng = np.random.default_rng(6)
    n = np.array([0.1, -0.2, -1.0])
    p = plane_patch(n, -400.0, 5000, rng)
    fit = m.fit_plane(p)
    assert np.allclose(fit.normal, n / np.linalg.norm(n), atol=1e-10)
    assert fit.offset == pytest.approx(-400.0, abs=1e-8)
    assert fit.flatness < 1e-9
    pn = plane_patch(n, -400.0, 20000, rng, noise=0.01)
    assert 0.05 < m.flatness_error(pn) < 0.08


def test_plane_curvature_shows_in_flatness():
    rng = np.random.default_rng(7)
    p = plane_patch([0, 0, -1], -450.0, 10000, rng, half=50)
    r2 = p[:, 0] ** 2 + p[:, 1] ** 2
    p[:, 2] += 0.3 * r2 / r2.max()  # 0.3 mm bowl
    assert m.flatness_error(p) == pytest.approx(0.3, abs=0.03)


def test_ball_bar_spacing_error():
    rng = np.random.default_rng(8)
    ca = np.array([-60.0, 0.0, 400.0])
    cb = np.array([60.0, 5.0, 410.0])
    L = float(np.linalg.norm(ca - cb))
    pa, pb = sphere_cap(ca, 10.0, 3000, rng), sphere_cap(cb, 10.0, 3000, rng)
    res = m.evaluate_ball_bar(pa, pb, L)
    assert res.figures["SD"] == pytest.approx(0.0, abs=1e-8)
    res = m.evaluate_ball_bar(pa * 1.003, pb * 1.003, L)
    assert res.figures["SD"] == pytest.approx(0.003 * L, abs=1e-6)


def test_segment_sphere_rejects_background_and_rod():
    rng = np.random.default_rng(9)
    c = np.array([0.0, 0.0, 400.0])
    sph = sphere_cap(c, 12.0, 3000, rng)
    bg = plane_patch([0, 0, -1], -480.0, 3000, rng, half=100)
    # a rod along +x from the sphere surface
    t = rng.uniform(10.0, 60.0, 500)
    ang = rng.uniform(0, 2 * np.pi, 500)
    rod = np.column_stack([t, 3 * np.cos(ang), 400 + 3 * np.sin(ang)])
    allp = np.vstack([sph, bg, rod])
    idx = m.segment_sphere(allp, c + np.array([1.0, -1.0, 2.0]), 12.0, band_mm=1.0,
                           exclude_axis=[1, 0, 0], exclude_half_angle_deg=25)
    assert set(range(3000)) - set(idx.tolist()) == {i for i in range(3000)
                                                      if (sph[i, 0] / 12.0) > np.cos(np.radians(25))}
    assert idx.max() < 3000  # nothing from the background or the rod


def test_segment_plane_region():
    rng = np.random.default_rng(10)
    p = plane_patch([0, 0, -1], -400.0, 4000, rng, half=80)
    junk = rng.uniform(-60, 60, (300, 3)) + np.array([0, 0, 300])
    allp = np.vstack([p, junk])
    idx = m.segment_plane(allp, [0, 0, -1], -401.0, band_mm=2.0, center=[0, 0, 400], half_size_mm=70)
    inside = np.all(np.abs(p[:, :2]) <= 70, axis=1)  # square region contains the 70 mm disc
    assert idx.max() < 4000
    assert 0.7 * inside.sum() < len(idx) <= inside.sum()


def test_bad_inputs_raise_parameter_error():
    with pytest.raises(ParameterError, match=r"\(n, 3\)"):
        m.fit_sphere(np.zeros((10, 2)))
    with pytest.raises(ParameterError, match="at least"):
        m.fit_sphere(np.zeros((3, 3)))
    with pytest.raises(ParameterError, match="collinear"):
        m.fit_plane(np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)]))
    assert m.worst([0.01, -0.04, 0.03], signed=True) == -0.04
    assert m.worst([0.01, 0.04, 0.03]) == 0.04
