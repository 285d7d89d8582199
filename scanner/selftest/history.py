"""Self-test history: a summary per unit and per check from the results database.

For each unit (serial): runs, passed runs, pass rate, first and last run.  For each check of
that unit: counts per status, the pass rate (passed / judged, where *judged* leaves out
``skipped`` checks; ``error`` counts as not passed), and for numeric values (e.g. the probing
error size PS and the flatness F, in mm) the last value, min / max / mean and the trend: the
least-squares slope of value against run start time, expressed per 30 days (same unit as the
value per 30 days), with the span of days it was fitted over.  A slope needs at least two
values at two different times; otherwise it is ``None``.

Works on any database :class:`scanner.selftest.db.ResultsDB` opens (SQLite, PostgreSQL).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa

from scanner.errors import ParameterError
from scanner.selftest.db import ResultsDB, checks, runs, units

__all__ = ["TREND_CHECKS", "history", "parse_since"]

#: checks whose trend the text output shows first (probing error size PS, flatness F)
TREND_CHECKS = ("probing_size", "flatness")

_SECONDS_PER_DAY = 86400.0


def parse_since(text: str) -> datetime:
    """``YYYY-MM-DD`` or an ISO 8601 time (a time without offset is UTC) -> aware datetime."""
    try:
        t = datetime.fromisoformat(text.strip())
    except ValueError as exc:
        raise ParameterError(f"--since {text!r} is not a date (YYYY-MM-DD) or ISO 8601 time") from exc
    return t if t.tzinfo is not None else t.replace(tzinfo=UTC)


def _parse_time(text: str) -> datetime:
    t = datetime.fromisoformat(text)
    return t if t.tzinfo is not None else t.replace(tzinfo=UTC)


def _slope_per_30d(ts: list[float], vs: list[float]) -> float | None:
    """Least-squares slope of ``vs`` against ``ts`` (seconds), per 30 days; None if undefined."""
    n = len(ts)
    if n < 2:
        return None
    mt = sum(ts) / n
    mv = sum(vs) / n
    sxx = sum((t - mt) ** 2 for t in ts)
    if sxx <= 0.0:
        return None
    sxy = sum((t - mt) * (v - mv) for t, v in zip(ts, vs, strict=True))
    return sxy / sxx * 30.0 * _SECONDS_PER_DAY


@dataclass
class _CheckAcc:
    id: str
    name: str
    unit: str = ""
    statuses: dict[str, int] = field(default_factory=dict)
    values: list[tuple[float, float, str]] = field(default_factory=list)  # (t s, value, started_at)

    def summary(self) -> dict[str, Any]:
        judged = sum(n for s, n in self.statuses.items() if s != "skipped")
        passed = self.statuses.get("pass", 0)
        out: dict[str, Any] = {
            "id": self.id, "name": self.name, "unit": self.unit,
            "runs": sum(self.statuses.values()), "statuses": dict(sorted(self.statuses.items())),
            "pass_rate": passed / judged if judged else None,
            "values": len(self.values), "last_value": None, "last_at": None, "min": None, "max": None,
            "mean": None, "slope_per_30d": None, "trend_span_days": None,
        }
        if self.values:
            vals = sorted(self.values)
            ts = [v[0] for v in vals]
            vs = [v[1] for v in vals]
            out.update(last_value=vs[-1], last_at=vals[-1][2], min=min(vs), max=max(vs),
                       mean=sum(vs) / len(vs),
                       slope_per_30d=_slope_per_30d(ts, vs),
                       trend_span_days=(ts[-1] - ts[0]) / _SECONDS_PER_DAY)
        return out


def history(db: ResultsDB, *, serial: str | None = None, since: datetime | None = None) -> dict[str, Any]:
    """Summary per unit and check of the runs in ``db`` (optionally one ``serial``, runs started
    at or after ``since``); JSON-able, units sorted by serial, checks in first-seen order."""
    q = (sa.select(units.c.serial, units.c.model, runs.c.id.label("run_pk"), runs.c.started_at,
                   runs.c.passed.label("run_passed"), checks.c.check_id, checks.c.name, checks.c.status,
                   checks.c.value_num, checks.c.unit)
         .select_from(runs.join(units, runs.c.unit_id == units.c.id)
                      .outerjoin(checks, checks.c.run_pk == runs.c.id))
         .order_by(units.c.serial, runs.c.started_at, runs.c.id, checks.c.seq))
    if serial is not None:
        q = q.where(units.c.serial == serial)
    rows = db._tx(lambda conn: conn.execute(q).mappings().all(), "reading the self-test history")

    per_unit: dict[str, dict[str, Any]] = {}
    for r in rows:
        t = _parse_time(r["started_at"])
        if since is not None and t < since:
            continue
        u = per_unit.setdefault(r["serial"], {"serial": r["serial"], "model": r["model"], "_runs": {},
                                              "_checks": {}})
        u["_runs"][r["run_pk"]] = (r["started_at"], bool(r["run_passed"]))
        if r["check_id"] is None:
            continue
        acc = u["_checks"].setdefault(r["check_id"], _CheckAcc(r["check_id"], r["name"]))
        acc.statuses[r["status"]] = acc.statuses.get(r["status"], 0) + 1
        v = r["value_num"]
        if v is not None and math.isfinite(v):
            acc.unit = r["unit"] or acc.unit
            acc.values.append((t.timestamp(), float(v), r["started_at"]))

    out_units = []
    for sn in sorted(per_unit):
        u = per_unit[sn]
        rs = sorted(u["_runs"].values())
        n_pass = sum(1 for _, ok in rs if ok)
        out_units.append({
            "serial": sn, "model": u["model"], "runs": len(rs), "passed_runs": n_pass,
            "pass_rate": n_pass / len(rs) if rs else None,
            "first_run": rs[0][0] if rs else None, "last_run": rs[-1][0] if rs else None,
            "last_passed": rs[-1][1] if rs else None,
            "checks": [a.summary() for a in u["_checks"].values()],
        })
    return {"format": "sl-selftest-history", "version": 1, "serial": serial,
            "since": since.isoformat() if since is not None else None, "units": out_units}
