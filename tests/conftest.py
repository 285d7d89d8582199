"""Shared pytest fixtures: everything runs without hardware."""

from __future__ import annotations

import os

# numba's on-disk cache lives beside the sources; keep threading predictable on CI's 2 cores
os.environ.setdefault("NUMBA_NUM_THREADS", str(min(2, os.cpu_count() or 1)))
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp tbb workqueue")  # as scanner sets it

import sys
from pathlib import Path

# test helper modules (sim_sources, selftest_fakes, synth) import by bare name and as tests.X
_here = str(Path(__file__).resolve().parent)
if _here not in sys.path:
    sys.path.insert(0, _here)
