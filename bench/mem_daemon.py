"""Where the ``sim://`` daemon's memory goes, and whether it grows: a leak hunt for issue 15.

    python bench/mem_daemon.py --scans 80                                    # no faults
    python bench/mem_daemon.py --scans 80 --faults serial_corrupt:0.01,usb_drop:0.05,unplug:300,replug:2

Runs the daemon in this process (continuous scanning of ``sim://?seed=1``, the soak's device),
with :mod:`tracemalloc` on, and prints: RSS after the imports, after the first cloud and every
``--every`` clouds (with the Python heap tracemalloc sees, the live objects by type and the
unit reconnects), what holds the memory after warm-up (the largest allocation sites), and the
allocation sites and object types that grew from the warm-up snapshot to the last one.
"""

from __future__ import annotations

import argparse
import collections
import gc
import os
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _rss() -> float:
    return psutil.Process().memory_info().rss / 2**20


def _where(tb: tracemalloc.Traceback) -> str:
    """The innermost frames of our own code (hil_sim, scanner, daemon) of an allocation."""
    ours = [f for f in reversed(tb) if any(p in f.filename for p in ("/hil_sim/", "/scanner/", "/daemon/"))]
    frames = ours[:3] or list(reversed(tb))[:2]
    return " <- ".join(f"{Path(f.filename).parent.name}/{Path(f.filename).name}:{f.lineno}" for f in frames)


def _types() -> collections.Counter[str]:
    return collections.Counter(type(o).__name__ for o in gc.get_objects())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=80, help="clouds to receive")
    ap.add_argument("--warm", type=int, default=10, help="clouds before the baseline snapshot")
    ap.add_argument("--every", type=int, default=10, help="clouds between reports")
    ap.add_argument("--faults", default="", help="sim:// faults (empty: none)")
    ap.add_argument("--frames", type=int, default=8, help="tracemalloc traceback depth (0: RSS only)")
    a = ap.parse_args()
    if a.frames:
        tracemalloc.start(a.frames)
    t0 = time.monotonic()
    from daemon.config import DaemonConfig
    from daemon.core import Daemon
    from scanner.client import ScannerClient
    from scanner.stream import CloudMessage
    env = {k: v for k, v in os.environ.items() if k.startswith("MALLOC_")}
    print(f"mem_daemon: {env or 'default glibc malloc'}; sim://?seed=1 faults={a.faults or 'none'}, "
          f"{a.scans} clouds, tracemalloc depth "
          f"{a.frames} (slows the run), on this loaded 2-core machine (a 30-min soak runs beside it)")
    print(f"  after imports: RSS {_rss():.0f} MB, traced {tracemalloc.get_traced_memory()[0] / 2**20:.0f} MB")
    tmp = tempfile.mkdtemp(prefix="memd-")
    url = "sim://?seed=1" + (f"&faults={a.faults}" if a.faults else "")
    cfg = DaemonConfig(device=url, control=f"ipc://{tmp}/c", stream=f"ipc://{tmp}/s",
                       backoff_initial_s=0.1, backoff_max_s=1.0)
    d = Daemon(cfg)
    d.start(timeout_s=120)
    base = None
    n = 0
    with ScannerClient(d.control_endpoint, timeout_s=60) as c, c.subscribe(events=True) as sub:
        c.start_continuous(0.0, lease_s=600.0)  # the snapshots take longer than a 10 s lease
        while n < a.scans:
            msg = sub.poll(300.0)
            if msg is None:
                print("  no cloud for 300 s: stopping")
                break
            if not isinstance(msg, CloudMessage):
                continue
            n += 1
            if n == 1:
                print(f"  first cloud after {time.monotonic() - t0:.0f} s: RSS {_rss():.0f} MB, traced "
                      f"{tracemalloc.get_traced_memory()[0] / 2**20:.0f} MB")
            if n == a.warm or (n > a.warm and n % a.every == 0) or n == a.scans:
                gc.collect()
                if not a.frames:
                    print(f"  cloud {n:4d} ({time.monotonic() - t0:5.0f} s): RSS {_rss():6.0f} MB, "
                          f"recoveries {d.counters.recoveries}, faults {d.counters.faults}")
                    continue
                snap = tracemalloc.take_snapshot()
                types = _types()
                cnt = d.counters
                print(f"  cloud {n:4d} ({time.monotonic() - t0:5.0f} s): RSS {_rss():6.0f} MB, traced "
                      f"{tracemalloc.get_traced_memory()[0] / 2**20:6.1f} MB, objects {sum(types.values())}, "
                      f"recoveries {cnt.recoveries}, faults {cnt.faults}")
                if base is None:
                    base = (snap, types)
                    print("  what holds the traced memory after warm-up (largest sites):")
                    for st in snap.statistics("traceback")[:14]:
                        print(f"    {st.size / 2**20:7.1f} MB  {st.count:7d} blocks  {_where(st.traceback)}")
        c.stop()
    if base is not None:
        snap0, types0 = base
        print(f"  growth from cloud {a.warm} to cloud {n} (allocation sites, by size):")
        for st in snap.compare_to(snap0, "traceback")[:10]:
            if st.size_diff <= 0:
                continue
            print(f"    {st.size_diff / 2**10:+9.1f} KB {st.count_diff:+6d} blocks  {_where(st.traceback)}")
        grown = [(k, types[k] - types0.get(k, 0)) for k in types if types[k] - types0.get(k, 0) > 20]
        print(f"  object types grown by > 20: {sorted(grown, key=lambda kv: -kv[1])[:12]}")
    d.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
