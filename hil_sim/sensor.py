"""EMVA 1288-style linear camera model of the simulated IR sensors.

Signal chain per pixel (EMVA 1288 release 4, linear model):

    mu_e   = eta * mu_p + mu_dark           mean electrons (quantum efficiency eta, dark signal)
    n_e    ~ Poisson(mu_e)                   photon + dark-current shot noise
    n_e    = min(n_e, full_well)             saturation of the pixel (the well's charge)
    n_e   += Normal(0, sigma_read)           read noise (electrons; may go below zero)
    DN     = round(K * n_e) + black_level    system gain K = (2**bits - 1 - black_level) / full_well
    DN     = clip(DN, 0, 2**bits - 1)        ADC range

The renderer produces ``mu_p`` directly in photons per pixel per exposure.  The defaults are
the issue's floor: 10,000 e- full well over 10 bits, 4 e- read noise - never cleaner.

Noise generation (:meth:`SensorModel.expose`) runs in a numba kernel with a counter-based
generator keyed by an integer (or drawn from a ``numpy.random.Generator``), so a frame is
bit-identical for the same key.  Shot noise is exact Poisson below 12 e- and Gaussian with the
Poisson variance above (indistinguishable there, and 10x faster).  ``noise`` scales the
temporal noise's standard deviation (shot and read) by that factor: the EMVA prediction is then

    mean DN     = K * mu_e + black_level                          (below saturation)
    variance DN = K**2 * noise**2 * (sigma_read**2 + mu_e) + 1/12  (quantisation)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanner.errors import ParameterError

__all__ = ["SensorModel"]


@dataclass(frozen=True)
class SensorModel:
    """Linear EMVA 1288 sensor; electrons (e-), digital numbers (DN), photons per pixel."""

    full_well_e: float = 10_000.0
    read_noise_e: float = 4.0
    quantum_efficiency: float = 0.35
    dark_current_e: float = 2.0
    bit_depth: int = 10
    black_level_dn: int = 8

    def __post_init__(self) -> None:
        if not (100 <= self.full_well_e <= 1e7):
            raise ParameterError(f"full well {self.full_well_e} e- is out of range")
        if not (0 <= self.read_noise_e <= 1000):
            raise ParameterError(f"read noise {self.read_noise_e} e- is out of range")
        if not (0 < self.quantum_efficiency <= 1):
            raise ParameterError(f"quantum efficiency {self.quantum_efficiency} must be in (0, 1]")
        if not (8 <= self.bit_depth <= 16):
            raise ParameterError(f"bit depth {self.bit_depth} must be in [8, 16]")

    @property
    def max_dn(self) -> int:
        return (1 << self.bit_depth) - 1

    @property
    def gain_dn_per_e(self) -> float:
        """System gain K in DN per electron."""
        return (self.max_dn - self.black_level_dn) / self.full_well_e

    def electrons(self, photons: np.ndarray) -> np.ndarray:
        """Mean electrons for a mean photon count (no noise)."""
        return self.quantum_efficiency * np.asarray(photons, np.float64) + self.dark_current_e

    def mean_dn(self, photons: np.ndarray) -> np.ndarray:
        """EMVA prediction of the mean raw value (DN) for mean photons, ignoring saturation."""
        return self.gain_dn_per_e * self.electrons(photons) + self.black_level_dn

    def variance_dn(self, photons: np.ndarray, noise: float = 1.0) -> np.ndarray:
        """EMVA prediction of the temporal variance (DN^2) below saturation."""
        mu_e = self.electrons(photons)
        return self.gain_dn_per_e**2 * noise**2 * (self.read_noise_e**2 + mu_e) + 1.0 / 12.0

    def photons_for_fraction(self, fraction: float) -> float:
        """Mean photons per pixel that fill ``fraction`` of the full well."""
        return (fraction * self.full_well_e - self.dark_current_e) / self.quantum_efficiency

    def expose(self, photons: np.ndarray, key: int | np.random.Generator, noise: float = 1.0) -> np.ndarray:
        """One noisy exposure: mean photons per pixel (any shape) -> raw uint16 DN, same shape.

        ``key``: integer noise key (bit-identical output for the same key) or a Generator to draw
        one from; ``noise``: multiplier of the temporal noise's standard deviation (>= 0).
        """
        from hil_sim._kernels import expose_kernel

        if isinstance(key, np.random.Generator):
            key = int(key.integers(0, 2**63))
        if not (0.0 <= float(noise) <= 100.0):
            raise ParameterError(f"noise multiplier {noise} must be in [0, 100]")
        photons = np.asarray(photons)
        flat = np.ascontiguousarray(photons.ravel())
        if flat.dtype not in (np.float32, np.float64):
            flat = flat.astype(np.float64)
        if flat.size and not (np.isfinite(flat.min()) and np.isfinite(flat.max()) and float(flat.min()) >= 0):
            raise ParameterError("photon counts must be finite and non-negative")
        out = np.empty(flat.shape, np.uint16)
        expose_kernel(flat, float(self.quantum_efficiency), float(self.dark_current_e),
                      int(key) & 0x7FFFFFFFFFFFFFFF, float(noise), float(self.read_noise_e),
                      float(self.full_well_e), float(self.gain_dn_per_e), int(self.black_level_dn),
                      int(self.max_dn), out)
        return out.reshape(photons.shape)
