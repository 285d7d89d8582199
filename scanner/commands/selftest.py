"""``scanner selftest --device URL [--db URL] [--limits FILE] [--report DIR] [--json]``.

Runs the factory self-test (scanner.selftest) on the unit at URL; exits 0 when every check
passed, 1 when the unit failed, and a ScannerError's status when the test could not run.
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
    p.add_argument("--device", required=True, help="device URL (sim://..., usb://..., oak://...)")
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
