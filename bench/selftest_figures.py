"""Print the self-test's figures for a simulated unit over the full default plan.

    PYTHONPATH=. .venv/bin/python bench/selftest_figures.py ["sim://?seed=3"]

One full run (every artefact at every position of limits-v1.toml): each check's value, limit
and verdict, then PF / PS / SD / F per position.  Figures, not assertions (see docs/selftest.md).
"""

from __future__ import annotations

import sys
import time

import scanner
from scanner.selftest import run_selftest


def main() -> int:
    url = sys.argv[1] if len(sys.argv) > 1 else "sim://?scene=plane&distance=400&seed=3"
    t0 = time.perf_counter()
    with scanner.open(url) as s:
        res = run_selftest(s, progress=lambda m, f: print(f"  [{100 * f:3.0f}%] {m}", file=sys.stderr))
    print(f"{url}: {res.summary()} ({time.perf_counter() - t0:.0f} s)")
    for c in res.checks:
        v = "-" if c.value is None else (f"{c.value:.4g}" if isinstance(c.value, float) else c.value)
        print(f"  {c.status:5} {c.id:22} {v!s:>10} {c.unit:9} {(c.limit or {}).get('text', ''):18}")
    figures = (("probing_form", "PF"), ("probing_size", "PS"), ("sphere_spacing", "SD"), ("flatness", "F"))
    for cid, key in figures:
        pos = res.check(cid).details.get("positions", [])
        row = ", ".join(f"{p['position']['distance_mm']:g} mm: {p['figures'][key]:+.3f}" for p in pos)
        print(f"  {key:2} per position (mm): {row}")
    return 0 if res.passed else 1


if __name__ == "__main__":
    sys.exit(main())
