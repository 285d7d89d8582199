"""Print the self-test's figures for a simulated unit over the full default plan.

    PYTHONPATH=. .venv/bin/python bench/selftest_figures.py ["sim://?seed=3"] [--no-auto-exposure]

One full run (every artefact at every position of limits-v1.toml): each check's value, limit
and verdict, then PF / PS / SD / F per position with the exposure chosen there.  With
``--no-auto-exposure`` every position is scanned at the unit's own exposure setting.  Figures,
not assertions (see docs/selftest.md).
"""

from __future__ import annotations

import sys
import time

import scanner
from scanner.selftest import load_limits, run_selftest


def main() -> int:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    auto = "--no-auto-exposure" not in sys.argv[1:]
    url = args[0] if args else "sim://?scene=plane&distance=400&seed=3"
    limits = load_limits().with_overrides(plan={"auto_exposure": auto})
    t0 = time.perf_counter()
    with scanner.open(url) as s:
        res = run_selftest(s, limits,
                           progress=lambda m, f: print(f"  [{100 * f:3.0f}%] {m}", file=sys.stderr))
    print(f"{url} (auto exposure {'on' if auto else 'off'}): {res.summary()} "
          f"({time.perf_counter() - t0:.0f} s)")
    for c in res.checks:
        v = "-" if c.value is None else (f"{c.value:.4g}" if isinstance(c.value, float) else c.value)
        print(f"  {c.status:5} {c.id:22} {v!s:>10} {c.unit:9} {(c.limit or {}).get('text', ''):18}")
    figures = (("probing_form", "PF"), ("probing_size", "PS"), ("sphere_spacing", "SD"), ("flatness", "F"))
    for cid, key in figures:
        pos = res.check(cid).details.get("positions", [])
        row = ", ".join(f"{p['position']['distance_mm']:g} mm: {p['figures'][key]:+.3f}"
                        + (f" ({p['position']['exposure_us']} us)" if "exposure_us" in p["position"] else "")
                        for p in pos)
        print(f"  {key:2} per position (mm): {row}")
    return 0 if res.passed else 1


if __name__ == "__main__":
    sys.exit(main())
