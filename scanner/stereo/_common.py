"""Shared by the stereo kernels: the row-band count and the phase-map argument check.

Units: none of its own; phase maps are float32 (H, W) arrays of rad on any pixel grid.
"""

from __future__ import annotations

import numpy as np

from scanner.errors import ParameterError

__all__ = ["NCHUNKS"]

#: kernels run serial, vectorisable loops over row bands; the bands are spread over numba's
#: threads (coarse grain keeps scheduling overhead low on small shared machines)
NCHUNKS = 8


def _check_map(name: str, a: np.ndarray) -> None:
    """Raise :class:`ParameterError` unless ``a`` is a C-contiguous float32 (H, W) array."""
    if not isinstance(a, np.ndarray) or a.ndim != 2 or a.dtype != np.float32:
        raise ParameterError(f"{name} must be a float32 (H, W) array")
    if not a.flags.c_contiguous:
        raise ParameterError(f"{name} must be C-contiguous")
