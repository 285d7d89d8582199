"""Helpers shared by the self-test tests: synthetic results (no device, no renderer)."""

from __future__ import annotations

import uuid

from scanner.selftest.result import CheckResult, SelftestResult


def make_result(serial: str = "SN-TEST-1", *, passed: bool = True, station: str = "st1",
                n_checks: int = 4) -> SelftestResult:
    checks = []
    for i in range(n_checks):
        ok = passed or i != 1
        checks.append(CheckResult(
            id=f"check_{i}", name=f"Check {i}", group="metrology" if i % 2 else "device",
            status="pass" if ok else "fail", value=0.01 * (i + 1) if i != 3 else "1.2.3",
            unit="mm" if i != 3 else "",
            limit={"min": None, "max": 0.05, "unit": "mm", "text": "<= 0.05 mm"} if i != 3 else None,
            reason=f"reason {i} ({'ok' if ok else 'too large'})",
            details={"positions": [{"distance_mm": 300.0 + 100 * i, "value": 0.01 * i}]},
            duration_s=0.25 * i))
    return SelftestResult(
        run_id=str(uuid.uuid4()), started_at="2026-12-13T01:00:00.000+00:00",
        finished_at="2026-12-13T01:02:00.000+00:00", device_url="sim://?scene=plane",
        unit={"serial": serial, "model": "sl-face-scanner", "firmware": "1.2.0", "hardware_revision": "B"},
        limits={"revision": "v1", "sha256": "ab" * 32, "version": 1, "source": "limits-v1.toml"},
        checks=checks, station=station, operator="tester", software={"version": "0.1.0"})
