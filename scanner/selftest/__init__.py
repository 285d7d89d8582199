"""Factory self-test: VDI/VDE 2634-2 style metrology, device health checks, results, report.

``run_selftest(scanner, limits=None, db_url=None, report_dir=None, progress=None)`` runs every
check on an open :class:`~scanner.device.Scanner` and returns a :class:`SelftestResult`
(``.passed``, ``.to_dict()``); ``scanner selftest`` and the daemon's ``selftest`` control
command call it; :func:`register_check` adds a check (:mod:`scanner.selftest.registry`).
See docs/selftest.md for how each figure is computed and what it catches.
"""

from __future__ import annotations

from scanner.selftest.checks import CHECK_NAMES, DeviceProbe, run_selftest
from scanner.selftest.limits import DEFAULT_LIMITS_PATH, Limit, Limits, load_limits
from scanner.selftest.registry import Check, register_check
from scanner.selftest.result import CheckResult, SelftestResult

__all__ = [
    "CHECK_NAMES",
    "DEFAULT_LIMITS_PATH",
    "Check",
    "CheckResult",
    "DeviceProbe",
    "Limit",
    "Limits",
    "SelftestResult",
    "load_limits",
    "register_check",
    "run_selftest",
]
