"""``import scanner`` makes waiting OpenMP threads sleep (``OMP_WAIT_POLICY=PASSIVE``) unless the
environment names a policy, and the OpenMP runtime that numba's kernels load sees it
(docs/reconstruction.md "Speed")."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# the policy as the loaded GNU OpenMP runtime reports it (OMP_DISPLAY_ENV=VERBOSE prints the
# internal control variables on stderr when the runtime starts; its OMP_WAIT_POLICY line reads
# PASSIVE for the default too, so the spin count is what tells them apart: 300000 by default,
# 0 for PASSIVE)
PROBE = """
import scanner
import numpy as np
from numba import njit, prange

@njit(parallel=True)
def total(a):
    s = 0.0
    for i in prange(a.size):
        s += a[i]
    return s

total(np.ones(64))
import numba
print(numba.threading_layer())
"""


def _run(env_policy: str | None) -> tuple[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env["OMP_DISPLAY_ENV"] = "VERBOSE"
    env["PYTHONPATH"] = str(ROOT)
    if env_policy is not None:
        env["OMP_WAIT_POLICY"] = env_policy
    r = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                       timeout=300, check=True)
    return r.stdout.strip(), r.stderr


def test_scanner_makes_waiting_openmp_threads_sleep() -> None:
    layer, err = _run(None)
    if layer != "omp":
        pytest.skip(f"numba runs the {layer} threading layer here: no OpenMP runtime to configure")
    assert "GOMP_SPINCOUNT = '0'" in err, err[-2000:]


def test_an_explicit_policy_wins() -> None:
    layer, err = _run("ACTIVE")
    if layer != "omp":
        pytest.skip(f"numba runs the {layer} threading layer here: no OpenMP runtime to configure")
    assert "OMP_WAIT_POLICY = 'ACTIVE'" in err and "GOMP_SPINCOUNT = '0'" not in err, err[-2000:]
