"""``scanner selftest --device URL [--db URL] [--limits FILE] [--report DIR] [--json]``.

Runs the factory self-test (scanner.selftest) on the unit at URL; exits 0 when every check
passed, 1 when the unit failed, and a ScannerError's status when the test could not run.

``scanner selftest history --db URL [--serial SN] [--since DATE] [--json]`` summarises the
results database per unit and check (pass rates, last value and trend of PS, F and every
other numeric check; scanner.selftest.history).
"""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["register", "run"]


def _progress_printer(enabled: bool):  # type: ignore[no-untyped-def]
    def show(msg: str, frac: float) -> None:
        if enabled:
            print(f"[{100 * frac:5.1f}%] {msg}", file=sys.stderr, flush=True)
    return show


def run(args: argparse.Namespace) -> int:
    import scanner
    from scanner.errors import ParameterError

    if not args.device:
        raise ParameterError("scanner selftest needs --device URL (or the sub-command: history)")
    from scanner.selftest import load_limits, run_selftest

    limits = load_limits(args.limits)
    with scanner.open(args.device) as dev:
        result = run_selftest(dev, limits, db_url=args.db, report_dir=args.report,
                              progress=_progress_printer(not args.json and not args.quiet),
                              station=args.station, operator=args.operator or "")
    d = result.to_dict()
    if args.json:
        print(json.dumps({"ok": True, **d}))
    else:
        width = max(len(c.name) for c in result.checks) if result.checks else 10
        for c in result.checks:
            if c.value is None:
                val = "-"
            else:
                val = f"{c.value:.4g}" if isinstance(c.value, float) else str(c.value)
            lim = (c.limit or {}).get("text", "")
            print(f"{c.status.upper():6} {c.name:<{width}}  {val:>10} {c.unit:<8} {lim:<18} {c.reason}")
        print(result.summary())
        if result.report_path:
            print(f"report: {result.report_path}")
        if args.db:
            print(f"recorded in {args.db} as run {result.run_id}")
    return 0 if result.passed else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("selftest", help="factory self-test: metrology, device health, results database")
    p.add_argument("--device", default=None, help="device URL (sim://..., usb://..., oak://...); required "
                   "unless a sub-command is given")
    p.add_argument("--db", default=None,
                   help="results database, any SQLAlchemy URL (e.g. sqlite:///results.sqlite); "
                        "default: not stored")
    p.add_argument("--limits", default=None, help="limits TOML file (default: the shipped limits-v1.toml)")
    p.add_argument("--report", default=None, help="folder for the HTML report (one sub-folder per run)")
    p.add_argument("--station", default=None, help="test station name recorded with the run (default: host)")
    p.add_argument("--operator", default=None, help="operator name recorded with the run")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=run)
    hsub = p.add_subparsers(dest="selftest_command", metavar="SUBCOMMAND")
    h = hsub.add_parser("history", help="summary per unit and check from the results database")
    h.add_argument("--db", required=True, help="results database URL (sqlite:///..., postgresql+psycopg://...)")
    h.add_argument("--serial", default=None, help="only this unit serial")
    h.add_argument("--since", default=None, help="only runs started at or after DATE (YYYY-MM-DD or ISO "
                   "time, UTC unless an offset is given)")
    h.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    h.set_defaults(func=run_history)


def _fmt(v: float | None, spec: str = ".4g") -> str:
    return "-" if v is None else format(v, spec)


def _refuse_missing_sqlite(url: str) -> None:
    """A read-only command must not create an empty SQLite file where the user mistyped a path."""
    import sqlalchemy as sa

    from scanner.selftest.db import ResultsDBError

    try:
        u = sa.engine.make_url(url)
    except sa.exc.ArgumentError as exc:
        raise ResultsDBError(f"results database URL {url!r} is not usable: {exc}") from exc
    if u.get_backend_name() == "sqlite" and u.database and u.database != ":memory:":
        from pathlib import Path

        if not Path(u.database).expanduser().exists():
            raise ResultsDBError(f"no results database at {u.database} (from {url})")


def run_history(args: argparse.Namespace) -> int:
    from scanner.selftest.db import ResultsDB
    from scanner.selftest.history import TREND_CHECKS, history, parse_since

    since = parse_since(args.since) if args.since else None
    _refuse_missing_sqlite(args.db)
    with ResultsDB(args.db, migrate=False) as db:
        if db.schema_version() == 0:
            from scanner.selftest.db import ResultsDBError

            raise ResultsDBError(f"{args.db} holds no self-test results (no schema_migrations table)")
        h = history(db, serial=args.serial, since=since)
    if args.json:
        print(json.dumps({"ok": True, **h}))
        return 0
    if not h["units"]:
        who = f" of {args.serial}" if args.serial else ""
        print(f"no runs{who}" + (f" since {h['since']}" if since else ""))
        return 0
    for u in h["units"]:
        print(f"{u['serial']} ({u['model']}): {u['runs']} runs, {u['passed_runs']} passed "
              f"({100 * u['pass_rate']:.0f} %), {u['first_run']} .. {u['last_run']}, last "
              f"{'PASS' if u['last_passed'] else 'FAIL'}")
        order = sorted(u["checks"], key=lambda c: (c["id"] not in TREND_CHECKS, TREND_CHECKS.index(c["id"])
                                                   if c["id"] in TREND_CHECKS else 0))
        width = max((len(c["name"]) for c in order), default=10)
        for c in order:
            rate = "-" if c["pass_rate"] is None else f"{100 * c['pass_rate']:.0f} %"
            line = f"  {c['name']:<{width}}  pass {rate:>5} of {c['runs']:<4}"
            if c["values"]:
                line += (f" last {_fmt(c['last_value'])} {c['unit']}"
                         f"  range {_fmt(c['min'])}..{_fmt(c['max'])}"
                         f"  trend {_fmt(c['slope_per_30d'], '+.3g')} {c['unit']}/30 d"
                         f" over {c['trend_span_days']:.1f} d")
            print(line.rstrip())
    return 0
