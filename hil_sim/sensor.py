"""EMVA 1288-style linear camera model of the simulated IR sensors.

Signal chain per pixel (EMVA 1288 release 4, linear model):

    mu_e   = eta * mu_p + mu_dark           mean electrons (quantum efficiency eta, dark signal)
    n_e    ~ Poisson(mu_e)                   photon + dark-current shot noise
    n_e   += Normal(0, sigma_read)           read noise (electrons)
    n_e    = min(n_e, full_well)             saturation of the pixel
    DN     = round(K * n_e) + black_level    system gain K = (2**bits - 1 - black_level) / full_well
    DN     = clip(DN, 0, 2**bits - 1)        ADC range

The renderer produces ``mu_p`` directly in photons per pixel per exposure.  The defaults are
the issue's floor: 10,000 e- full well over 10 bits, 4 e- read noise - never cleaner.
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

    def expose(self, photons: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One noisy exposure: mean photons per pixel -> raw uint16 DN."""
        mu_e = self.electrons(photons)
        if np.any(~np.isfinite(mu_e)) or np.any(mu_e < 0):
            raise ParameterError("photon counts must be finite and non-negative")
        # Poisson of a huge mean would overflow; everything above 4x full well saturates anyway.
        n = rng.poisson(np.minimum(mu_e, 4 * self.full_well_e)).astype(np.float64)
        if self.read_noise_e > 0:
            n += rng.normal(0.0, self.read_noise_e, size=n.shape)
        n = np.clip(n, 0.0, self.full_well_e)
        dn = np.rint(n * self.gain_dn_per_e) + self.black_level_dn
        return np.clip(dn, 0, self.max_dn).astype(np.uint16)
