"""Soak with faults: continuous ``sim://`` with serial/USB faults and unplugs, two subscribers
(one slow), one ``scanner record``; prints lost / duplicated scan ids, recoveries, RSS growth.

    python bench/soak_faults.py --duration 1800      # the 30-min soak of issue 15
    python bench/soak_faults.py --duration 180       # a short run

The daemon runs as its own process (``scanner daemon`` on ipc endpoints).  Faults:
``serial_corrupt:0.01,usb_drop:0.05,unplug:N,replug:S`` (the unit vanishes after N more
frames and comes back S seconds later).  Scan ids lost are counted per subscriber from gaps in
the ids it received, excluding ids the daemon reported as ``scan_failed`` (a capture cut by a
fault: never published, by design); duplicated ids are ids received twice.  RSS is the daemon's,
sampled every 2 s: growth is the median of the ``--window`` s after the ``--warmup`` against the
median of the last ``--window`` s, with the least-squares trend after the warm-up (one sample
swings with the scan in flight); every 10 s in ``rss.csv``.  The simulator
logs its laser per unplugged span (``sim://?laser_log=``, :mod:`hil_sim.laserwatch`): the soak
reports the laser-on time inside every span (must be 0).
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scanner.client import ScannerClient  # noqa: E402
from scanner.stream import CloudMessage  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=1800.0, help="soak length (s)")
    ap.add_argument("--warmup", type=float, default=120.0, help="RSS baseline window from (s)")
    ap.add_argument("--window", type=float, default=180.0,
                    help="RSS is compared as the median over a window this long (s) after the warm-up "
                         "and at the end: one sample swings by +-150 MB with the scan in flight")
    ap.add_argument("--unplug-frames", type=int, default=600, help="frames until the unit vanishes")
    ap.add_argument("--replug-s", type=float, default=5.0, help="seconds until it comes back")
    ap.add_argument("--slow-s", type=float, default=1.0, help="the slow subscriber's time per message")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="soak-"))
    faults = f"serial_corrupt:0.01,usb_drop:0.05,unplug:{a.unplug_frames},replug:{a.replug_s:g}"
    laser_log = tmp / "laser.jsonl"
    url = f"sim://?seed=1&faults={faults}&laser_log={laser_log}"
    ctl, stream = f"ipc://{tmp}/c", f"ipc://{tmp}/s"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    log_file = open(tmp / "daemon.log", "w")  # noqa: SIM115 (open for the daemon's lifetime)
    daemon = subprocess.Popen([sys.executable, "-m", "scanner.cli", "daemon", "--device", url,
                               "--control", ctl, "--stream", stream, "--log-format", "json"],
                              env=env, cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=log_file)
    stop = threading.Event()
    got: dict[str, list[int]] = {"fast": [], "slow": []}
    events: list[dict] = []

    t_got: dict[int, float] = {}  # scan id -> when the fast subscriber received it (monotonic s)

    def reader(name: str, delay: float) -> None:
        # one subscription for the whole run: a quiet spell (an unplug) must not lose a cloud
        with ScannerClient(ctl, timeout_s=30) as c, c.subscribe(events=name == "fast") as sub:
            while not stop.is_set():
                msg = sub.poll(1.0)
                if msg is None:
                    continue
                if isinstance(msg, CloudMessage):
                    got[name].append(msg.scan_id)
                    if name == "fast":
                        t_got.setdefault(msg.scan_id, time.monotonic())
                    if delay:
                        time.sleep(delay)
                else:
                    events.append(msg)

    rec = None
    try:
        with ScannerClient(ctl, timeout_s=120) as c:
            c.ping()
            threads = [threading.Thread(target=reader, args=("fast", 0.0)),
                       threading.Thread(target=reader, args=("slow", a.slow_s))]
            for t in threads:
                t.start()
            time.sleep(2.0)
            rec = subprocess.Popen([sys.executable, "-m", "scanner.cli", "record", "--endpoint", ctl,
                                    "--out", str(tmp / "rec"), "--continuous", "--rate", "0", "--json"],
                                   env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                   text=True)
            proc = psutil.Process(daemon.pid)
            t0 = time.monotonic()
            samples: list[tuple[float, float]] = []  # (s since start, RSS MB) every 2 s
            rss_log = open(tmp / "rss.csv", "w")  # noqa: SIM115 (open for the run)
            rss_log.write("t_s,rss_mb,published,fast_clouds\n")
            next_rss = 0.0
            while time.monotonic() - t0 < a.duration:
                time.sleep(1.0)
                el = time.monotonic() - t0
                rss_mb = proc.memory_info().rss / 2**20
                if not samples or el - samples[-1][0] >= 2.0:
                    samples.append((el, rss_mb))
                if el >= next_rss:
                    next_rss += 10.0
                    rss_log.write(f"{el:.0f},{rss_mb:.1f},"
                                  f"{c.status()['counters']['scans_published']},{len(got['fast'])}\n")
                    rss_log.flush()
            rss_log.close()
            rec.send_signal(signal.SIGTERM)
            rec_out = rec.communicate(timeout=60)[0]
            time.sleep(1.0)
            status = c.status()
            stop.set()
            for t in threads:
                t.join(45)
    finally:
        stop.set()
        if rec is not None and rec.poll() is None:
            rec.kill()
        daemon.send_signal(signal.SIGTERM)
        try:
            daemon.wait(60)
        except subprocess.TimeoutExpired:
            daemon.kill()
    failed = {e.get("scan_id") for e in events if e.get("type") == "scan_failed"}
    kinds = collections.Counter(e.get("type") for e in events)
    spans, units = [], []
    if laser_log.exists():
        for line in laser_log.read_text().splitlines():
            r = json.loads(line)
            (spans if r["kind"] == "span" else units).append(r)
    # a span lasts until the unit is back: its own replug, or the next unit the daemon opened
    # (the closed unit stays away until its replug time; no unit exists in between)
    for sp in spans:
        later = [u["t_open"] for u in units if u["t_open"] > sp["t_cut"]]
        sp["t_back"] = sp["t_end"] if sp["end"] == "replug" or not later else min(later)
    windows = [(sp["t_cut"], sp["t_back"]) for sp in spans]
    print(f"soak_faults: {a.duration:.0f} s of continuous {url} on this loaded 2-core machine")
    print(f"  continuous after record's SIGTERM: {status['continuous']}")
    cnt = status["counters"]
    print(f"  daemon: published {cnt['scans_published']}, failed {cnt['scans_failed']}, "
          f"faults {cnt['faults']}, recoveries {cnt['recoveries']}; events seen: {dict(kinds)}")
    # unplugged spans, widened to the daemon's recovery: the time a loss there is excused
    def excused(i: int, ids: list[int]) -> bool:
        """A missing id whose neighbours' arrival brackets an unplugged span."""
        lo = max((j for j in ids if j < i), default=None)
        hi = min((j for j in ids if j > i), default=None)
        if lo is None or hi is None or lo not in t_got or hi not in t_got:
            return False
        return any(t_got[lo] <= w1 and w0 <= t_got[hi] for w0, w1 in windows)

    for name, ids in got.items():
        dup = len(ids) - len(set(ids))
        s = sorted(set(ids))
        gaps = [i for lo, hi in itertools.pairwise(s) for i in range(lo + 1, hi) if i not in failed]
        inside = [i for i in gaps if excused(i, s)] if name == "fast" else []
        print(f"  {name} subscriber: {len(ids)} clouds, ids {s[:1]}..{s[-1:]}, duplicated {dup}, "
              f"missing (not reported failed) {len(gaps)}"
              + (f" ({len(inside)} across an unplugged span, {len(gaps) - len(inside)} outside)"
                 if name == "fast" else " (a slow reader loses clouds at the stream's SNDHWM, by design)")
              + (f": {gaps[:20]}" if gaps else ""))
    try:
        summ = json.loads(rec_out.strip().splitlines()[-1])
        print(f"  record: saved {summ.get('saved')}, missing {summ.get('missing')} "
              f"{summ.get('missing_ids')}, "
              f"reconnects {summ.get('reconnects')}, rejected {summ.get('rejected')}")
    except (ValueError, IndexError):
        print(f"  record: no summary ({rec_out[-200:]!r})")
    lit = [sp for sp in spans if sp["laser_on_us"] or sp["pulses"]]
    durs = [sp["t_back"] - sp["t_cut"] for sp in spans]
    print(f"  unplugged spans (simulator's laser log): {len(spans)}, {sum(durs):.1f} s in all "
          f"({min(durs, default=0):.2f}..{max(durs, default=0):.2f} s each); laser on in {len(lit)} of them "
          f"({sum(sp['laser_on_us'] for sp in spans)} us); laser enabled at the cut in "
          f"{sum(sp['laser_enabled_at_cut'] for sp in spans)}; pulses while plugged "
          f"{sum(u['pulses'] for u in units)} over {len(units)} unit lives")
    n_rec = kinds.get("recovered", 0)
    print(f"  recoveries: {n_rec} 'recovered' events for {cnt['faults']} faults / {len(spans)} unplugs "
          f"(daemon counter {cnt['recoveries']}); downtimes (s) "
          f"{[e.get('downtime_s') for e in events if e.get('type') == 'recovered'][:40]}")
    _report_rss(samples, a.warmup, a.window, tmp / "rss.csv")
    log_file.close()
    print(f"  logs and recording in {tmp}")
    return 0


def _report_rss(samples: list[tuple[float, float]], warmup: float, window: float, csv: Path) -> None:
    """RSS growth from the window after the warm-up to the last window (medians), and the trend.

    A single RSS sample depends on what is in flight (frames, a reconstruction's temporaries:
    +-150 MB on the full-size rig), so growth is judged on window medians and on the slope of a
    least-squares line through every sample after the warm-up, not on two samples.
    """
    import numpy as np

    t = np.array([s[0] for s in samples])
    m = np.array([s[1] for s in samples])
    first = m[(t >= warmup) & (t < warmup + window)]
    last = m[t >= t[-1] - window] if len(t) else m
    if len(first) < 3 or len(last) < 3 or t[-1] - window < warmup + window:
        print(f"  daemon RSS: run too short for the {warmup:.0f} s warm-up and two {window:.0f} s windows")
        return
    b0, b1 = float(np.median(first)), float(np.median(last))
    after = t >= warmup
    slope = float(np.polyfit(t[after], m[after], 1)[0]) * 3600.0
    print(f"  daemon RSS (median of {window:.0f} s windows): {b0:.0f} MB after the {warmup:.0f} s warm-up "
          f"-> {b1:.0f} MB at the end ({100 * (b1 - b0) / b0:+.1f} %); trend {slope:+.0f} MB/h "
          f"({100 * slope / b0:+.1f} %/h) over {t[-1] - warmup:.0f} s; samples {m[after].min():.0f}.."
          f"{m[after].max():.0f} MB; every 10 s in {csv}")


if __name__ == "__main__":
    sys.exit(main())
