"""Result objects of a self-test run: :class:`CheckResult` and :class:`SelftestResult`.

Both serialise to plain JSON (``to_dict``) and back (``from_dict``); the database and the HTML
report hold exactly what ``to_dict`` gives, so each can be checked against the JSON.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["RESULT_FORMAT", "RESULT_VERSION", "STATUSES", "CheckResult", "SelftestResult"]

RESULT_FORMAT = "sl-selftest-result"
RESULT_VERSION = 1
#: ``pass`` / ``fail``: judged against the limit; ``error``: could not be measured (counts as a
#: failure: a unit is never passed on a check that did not run); ``skipped``: left out on purpose
STATUSES = ("pass", "fail", "error", "skipped")


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "tolist"):
        return _jsonable(v.tolist())
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    return str(v)


@dataclass
class CheckResult:
    """One check: measured ``value`` (in ``unit``) against ``limit``, verdict and a reason.

    ``reason`` is written for a technician: what was measured, against what, and what it means
    for the unit (e.g. "laser current 1020 mA is above 900 mA: the driver stage is faulty").
    ``details``: per-position figures and other JSON-able facts.
    """

    id: str
    name: str
    group: str
    status: str
    value: float | str | None
    unit: str
    limit: dict[str, Any] | None
    reason: str
    details: dict[str, Any] = field(default_factory=dict)
    duration_s: float = 0.0

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"check status {self.status!r} is not one of {STATUSES}")
        if isinstance(self.value, float) and not math.isfinite(self.value):
            self.value = None

    @property
    def passed(self) -> bool:
        return self.status == "pass"

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "name": self.name, "group": self.group, "status": self.status,
                "passed": self.passed, "value": _jsonable(self.value), "unit": self.unit,
                "limit": _jsonable(self.limit), "reason": self.reason,
                "details": _jsonable(self.details), "duration_s": round(float(self.duration_s), 4)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CheckResult:
        return cls(d["id"], d["name"], d["group"], d["status"], d.get("value"), d.get("unit", ""),
                   d.get("limit"), d.get("reason", ""), dict(d.get("details") or {}),
                   float(d.get("duration_s", 0.0)))


@dataclass
class SelftestResult:
    """A whole run: the unit, the limits used, every check, and the overall verdict.

    ``passed`` is True only when every check passed (an ``error`` or ``skipped`` check fails the
    run).  ``artifacts`` holds arrays for the report (maps, residuals); it is not serialised.
    """

    run_id: str
    started_at: str
    finished_at: str
    device_url: str
    unit: dict[str, Any]
    limits: dict[str, Any]
    checks: list[CheckResult]
    station: str = ""
    operator: str = ""
    software: dict[str, Any] = field(default_factory=dict)
    report_path: str | None = None
    artifacts: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def passed(self) -> bool:
        return bool(self.checks) and all(c.passed for c in self.checks)

    @property
    def failed_checks(self) -> list[CheckResult]:
        return [c for c in self.checks if not c.passed]

    def check(self, check_id: str) -> CheckResult:
        for c in self.checks:
            if c.id == check_id:
                return c
        raise KeyError(f"no check {check_id!r} in run {self.run_id}")

    def summary(self) -> str:
        if self.passed:
            return f"PASS: all {len(self.checks)} checks passed"
        bad = ", ".join(f"{c.id} ({c.status})" for c in self.failed_checks)
        return f"FAIL: {len(self.failed_checks)} of {len(self.checks)} checks did not pass: {bad}"

    def to_dict(self) -> dict[str, Any]:
        return {"format": RESULT_FORMAT, "version": RESULT_VERSION, "run_id": self.run_id,
                "passed": self.passed, "summary": self.summary(), "started_at": self.started_at,
                "finished_at": self.finished_at, "device_url": self.device_url,
                "unit": _jsonable(self.unit), "limits": _jsonable(self.limits),
                "station": self.station, "operator": self.operator,
                "software": _jsonable(self.software), "report_path": self.report_path,
                "checks": [c.to_dict() for c in self.checks]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SelftestResult:
        if d.get("format") != RESULT_FORMAT:
            raise ValueError(f"not a self-test result (format {d.get('format')!r})")
        return cls(d["run_id"], d["started_at"], d["finished_at"], d.get("device_url", ""),
                   dict(d.get("unit") or {}), dict(d.get("limits") or {}),
                   [CheckResult.from_dict(c) for c in d.get("checks", [])], d.get("station", ""),
                   d.get("operator", ""), dict(d.get("software") or {}), d.get("report_path"))
