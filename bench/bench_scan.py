"""Device-layer figures on the simulator: scan wall time vs device time, fault recovery cost,
unplug-to-error latency.  Prints figures; asserts nothing.

    PYTHONPATH=. .venv/bin/python bench/bench_scan.py [--renderer]

Without ``--renderer`` the cheap placeholder frame source of the tests is used (measures the
driver, protocols and links, not rendering); with it, hil_sim.render's Renderer (scene head).
"""

from __future__ import annotations

import argparse
import statistics
import time

import scanner
from scanner.errors import DeviceDisconnectedError


def _open(query: str, renderer: bool):
    if renderer:
        return scanner.open(f"sim://?scene=head&distance=350{'&' + query if query else ''}")
    from hil_sim.stripes import open_test_sim

    return open_test_sim(query, scale=1)


def bench(query: str, renderer: bool, runs: int) -> None:
    with _open(query, renderer) as s:
        s.scan(reconstruct=False)  # warm-up: uploads patterns, caches geometry
        walls, devs, attempts = [], [], []
        totals: dict[str, int] = {}
        for _ in range(runs):
            t0 = time.perf_counter()
            r = s.scan(reconstruct=False)
            walls.append((time.perf_counter() - t0) * 1e3)
            devs.append(r.timings_ms["device_total"])
            attempts.append(r.counters.get("attempts", 1))
            for k, v in r.counters.items():
                totals[k] = totals.get(k, 0) + v
    rec = ", ".join(f"{k}={v / runs:.1f}" for k, v in sorted(totals.items()) if k != "attempts")
    print(
        f"{query or 'clean':45s} wall {statistics.median(walls):7.1f} ms"
        f"  device {statistics.median(devs):6.1f} ms"
        f"  attempts {statistics.mean(attempts):.2f}  per scan: {rec or '-'}"
    )


def unplug_latency(renderer: bool) -> None:
    lat = []
    for n in (5, 17, 30):
        with _open("", renderer) as s:
            s.scan(reconstruct=False)
            s.sim.faults.set("unplug", n)
            try:
                s.scan(reconstruct=False)
            except DeviceDisconnectedError:
                lat.append((time.monotonic() - s.sim.unplugged_at) * 1e3)
    print(f"unplug mid-scan -> DeviceDisconnectedError raised {max(lat):.1f} ms after the unplug "
          f"(worst of {len(lat)}: after 5, 17, 30 frames)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--renderer", action="store_true")
    ap.add_argument("--runs", type=int, default=5)
    a = ap.parse_args()
    print(f"frame source: {'hil_sim.render' if a.renderer else 'placeholder (1280x800, noise-free)'}")
    for q in (
        "",
        "faults=serial_corrupt:0.01",
        "faults=usb_drop:0.05",
        "faults=serial_corrupt:0.01,usb_drop:0.05",
        "faults=usb_crc:0.05,usb_stall:0.01",
    ):
        bench(q, a.renderer, a.runs)
    unplug_latency(a.renderer)


if __name__ == "__main__":
    main()
