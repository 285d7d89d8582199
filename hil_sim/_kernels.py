"""Numba kernels of the renderer: blurred-pattern sampling and the sensor's noise.

Inputs are validated by the callers in :mod:`hil_sim.render` and :mod:`hil_sim.sensor`.
Random numbers come from a counter-based generator (splitmix64 of ``key + index``), so every
pixel's noise depends only on (key, pixel) and results are bit-identical whatever the thread
count or order.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

__all__ = ["expose_kernel", "ndtr", "project_points", "sample_pattern_1d", "sample_pattern_2d"]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_INV53 = 1.0 / 9007199254740992.0  # 2**-53


@njit(cache=True, nogil=True, inline="always")
def _mix(z):
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


@njit(cache=True, nogil=True, inline="always")
def _uniform(key, counter):
    """A float64 uniform in (0, 1) from (key, counter)."""
    z = _mix(key + counter * _GOLDEN)
    return ((z >> np.uint64(11)) + 0.5) * _INV53


@njit(cache=True, nogil=True, inline="always")
def _keys(t, w):
    """Keys (a = -0.5) cubic convolution weights for fractional offset t in [0, 1)."""
    a = -0.5
    x = 1.0 + t
    w[0] = ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
    x = t
    w[1] = ((a + 2) * x - (a + 3)) * x * x + 1
    x = 1.0 - t
    w[2] = ((a + 2) * x - (a + 3)) * x * x + 1
    w[3] = 1.0 - w[0] - w[1] - w[2]


@njit(cache=True, nogil=True, parallel=True)
def sample_pattern_2d(levels, px, py, kd, fd, ks, fs, g1, g2, pix, base, out):
    """out[pix[i]] = base + g1 * B(sigma_d) + g2 * B(sigma_s) for each surface point i.

    ``levels``: (K, Hp, Wp) float32 blurred projector images (padded; pixel centres at integer
    coordinates); ``px``, ``py``: float64 padded projector coordinates; ``kd``/``fd``: level index
    and blend weight of the direct (defocus) blur, ``ks``/``fs`` those of the defocus+subsurface
    blur; ``g1``, ``g2``: photon gains; ``base``/``out``: flat (H*W,) float32 images.
    """
    n = px.shape[0]
    _K, Hp, Wp = levels.shape
    out[:] = base
    for i in prange(n):
        wx = np.empty(4)
        wy = np.empty(4)
        fx = px[i]
        fy = py[i]
        ix = math.floor(fx)
        iy = math.floor(fy)
        _keys(fx - ix, wx)
        _keys(fy - iy, wy)
        x0 = ix - 1
        y0 = iy - 1
        if x0 < 0 or y0 < 0 or x0 + 3 >= Wp or y0 + 3 >= Hp:
            continue  # outside the padded field: no light
        acc = 0.0
        for rep in range(2):
            if rep == 0:
                k = kd[i]
                f = fd[i]
                g = g1[i]
            else:
                k = ks[i]
                f = fs[i]
                g = g2[i]
            if g == 0.0:
                continue
            s0 = 0.0
            s1 = 0.0
            for a in range(4):
                r0 = 0.0
                r1 = 0.0
                for b in range(4):
                    r0 += wx[b] * levels[k, y0 + a, x0 + b]
                    r1 += wx[b] * levels[k + 1, y0 + a, x0 + b]
                s0 += wy[a] * r0
                s1 += wy[a] * r1
            acc += g * ((1.0 - f) * s0 + f * s1)
        out[pix[i]] = base[pix[i]] + acc


@njit(cache=True, nogil=True, parallel=True)
def sample_pattern_1d(levels, px, yfd, yfs, kd, fd, ks, fs, g1, g2, pix, base, out):
    """The row-constant (vertical stripes) case of :func:`sample_pattern_2d`: ``levels`` is
    (K, Wp); the projector field's top/bottom edge fall-off comes in as ``yfd``/``yfs``."""
    n = px.shape[0]
    _K, Wp = levels.shape
    out[:] = base
    for i in prange(n):
        wx = np.empty(4)
        fx = px[i]
        ix = math.floor(fx)
        _keys(fx - ix, wx)
        x0 = ix - 1
        if x0 < 0 or x0 + 3 >= Wp:
            continue
        acc = 0.0
        for rep in range(2):
            if rep == 0:
                k = kd[i]
                f = fd[i]
                g = g1[i] * yfd[i]
            else:
                k = ks[i]
                f = fs[i]
                g = g2[i] * yfs[i]
            if g == 0.0:
                continue
            s0 = 0.0
            s1 = 0.0
            for b in range(4):
                s0 += wx[b] * levels[k, x0 + b]
                s1 += wx[b] * levels[k + 1, x0 + b]
            acc += g * ((1.0 - f) * s0 + f * s1)
        out[pix[i]] = base[pix[i]] + acc


@njit(cache=True, nogil=True, inline="always")
def _normal(key, counter):
    """One standard normal from (key, counter) (Box-Muller, cosine branch)."""
    u1 = _uniform(key, counter * np.uint64(2))
    u2 = _uniform(key, counter * np.uint64(2) + np.uint64(1))
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@njit(cache=True, nogil=True, inline="always")
def _expose_one(mu, z, key2, key3, i, noise, read_e, full_well, gain, black, max_dn):
    if mu < 12.0:
        # exact Poisson by inversion of the CDF with one uniform; z is the read noise
        uu = _uniform(key2, np.uint64(i))
        p = math.exp(-mu)
        s = p
        x = 0
        while uu > s and x < 400:
            x += 1
            p *= mu / x
            s += p
        q = mu + noise * (x - mu)
        if q < 0.0:
            q = 0.0
        e = q + noise * read_e * z
    elif mu + 7.0 * math.sqrt(mu) < full_well:
        # far from saturation: shot + read noise are one Gaussian of variance mu + read^2
        e = mu + noise * math.sqrt(mu + read_e * read_e) * z
    else:
        # near saturation: the well clips the charge before the read noise is added
        q = mu + noise * math.sqrt(mu) * z
        if q > full_well:
            q = full_well
        e = q + noise * read_e * _normal(key3, np.uint64(i))
    dn = math.floor(e * gain + 0.5) + black
    if dn < 0:
        dn = 0
    if dn > max_dn:
        dn = max_dn
    return dn


@njit(cache=True, nogil=True, parallel=True)
def expose_kernel(photons, qe, dark_e, key, noise, read_e, full_well, gain, black, max_dn, out):
    """EMVA 1288 exposure of mean ``photons`` (flat float32/64) into DN ``out`` (uint16); the mean
    electrons are ``mu_e = min(qe * photons + dark_e, 4 * full_well)``.

    Charge: shot noise exact Poisson (inversion) below 12 e-, Gaussian with the Poisson variance
    above, its deviation scaled by ``noise``, clipped to [0, full_well] (saturation of the well).
    Read noise: Gaussian ``read_e`` (scaled by ``noise``) added to the charge, so dark pixels
    may read below the black level (far from saturation shot and read noise are drawn as one
    Gaussian of the summed variance).  ADC: ``DN = round(gain * e) + black`` clipped to
    [0, max_dn].  Pixels 2j and 2j+1 share one Box-Muller pair (cos and sin branches).
    """
    n = photons.shape[0]
    k = np.uint64(key)
    k2 = _mix(k ^ np.uint64(0xA5A5A5A5A5A5A5A5))
    k3 = _mix(k ^ np.uint64(0x5A5A5A5A5A5A5A5A))
    npairs = (n + 1) // 2
    for j in prange(npairs):
        c = np.uint64(j) * np.uint64(2)
        u1 = _uniform(k, c)
        u2 = _uniform(k, c + np.uint64(1))
        rad = math.sqrt(-2.0 * math.log(u1))
        ang = 2.0 * math.pi * u2
        i = 2 * j
        mu = min(qe * photons[i] + dark_e, 4.0 * full_well)
        out[i] = np.uint16(_expose_one(mu, rad * math.cos(ang), k2, k3, i, noise, read_e, full_well,
                                       gain, black, max_dn))
        if i + 1 < n:
            mu = min(qe * photons[i + 1] + dark_e, 4.0 * full_well)
            out[i + 1] = np.uint16(_expose_one(mu, rad * math.sin(ang), k2, k3, i + 1, noise, read_e,
                                               full_well, gain, black, max_dn))


@njit(cache=True, nogil=True, parallel=True)
def ndtr(x, out):
    """Standard normal CDF of float64 ``x`` into ``out`` (same shape, flat)."""
    for i in prange(x.shape[0]):
        out[i] = 0.5 * math.erfc(-x[i] / math.sqrt(2.0))


@njit(cache=True, nogil=True, parallel=True)
def project_points(X, R, T, K, D, uv, z):
    """OpenCV pinhole + distortion projection of left-frame points ``X`` (N, 3) into a camera
    with ``x_cam = R X + T``: pixel coordinates ``uv`` (N, 2) and depth ``z`` (N,).

    ``D``: 14 coefficients (k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4, tau_x = tau_y = 0; shorter
    OpenCV vectors zero-padded by the caller).  Same formulas as ``cv2.projectPoints``.
    """
    n = X.shape[0]
    k1, k2, p1, p2, k3, k4, k5, k6 = D[0], D[1], D[2], D[3], D[4], D[5], D[6], D[7]
    s1, s2, s3, s4 = D[8], D[9], D[10], D[11]
    for i in prange(n):
        xc = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2] + T[0]
        yc = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2] + T[1]
        zc = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + T[2]
        z[i] = zc
        iz = 1.0 / zc if zc != 0.0 else 1.0
        x = xc * iz
        y = yc * iz
        r2 = x * x + y * y
        r4 = r2 * r2
        r6 = r4 * r2
        cdist = (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6)
        xd = x * cdist + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) + s1 * r2 + s2 * r4
        yd = y * cdist + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y + s3 * r2 + s4 * r4
        uv[i, 0] = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        uv[i, 1] = K[1, 1] * yd + K[1, 2]
