"""Stream hub throughput and loss: 3 daemons -> ``scanner hub`` (its own process) -> 20 subscribers.

The 3 daemons run in this process on fake units (tests.daemon_fakes: marker clouds of
``--points`` points, xyz + confidence + pixel = 22 bytes a point) scanning continuously as fast
as they can (``--rate 0``) or at ``--rate`` Hz each; the hub runs as ``scanner hub`` in a child
process (tcp loopback both sides, no CURVE unless ``--curve``); the subscribers run in
``--procs`` child processes (``--subs`` sockets in all, one poll loop per process).  Printed:
clouds published per daemon, clouds and MB/s the hub forwarded, and per subscriber the clouds
received and lost (gaps in each unit's scan_id, plus the clouds published after it subscribed
that never came).  Loopback only: no network in the figures.

    python bench/bench_hub.py [--duration 10] [--points 20000] [--subs 20] [--procs 4] [--rate 0]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _subscriber_proc(endpoint: str, n: int, duration: float) -> None:
    import zmq

    from scanner.stream import decode_hub_message, hub_topic

    ctx = zmq.Context()
    socks = []
    for _ in range(n):
        s = ctx.socket(zmq.SUB)
        s.rcvhwm = 64
        s.setsockopt(zmq.SUBSCRIBE, b"cloud/")
        s.setsockopt(zmq.SUBSCRIBE, hub_topic(b"event", "hub"))
        s.connect(endpoint)
        socks.append(s)
    poller = zmq.Poller()
    for s in socks:
        poller.register(s, zmq.POLLIN)
    stats = [{"clouds": 0, "bytes": 0, "first": {}, "last": {}, "gaps": 0} for _ in socks]
    print("ready", flush=True)
    end = time.monotonic() + duration
    while time.monotonic() < end:
        for s, _ in poller.poll(100):
            st = stats[socks.index(s)]
            frames = s.recv_multipart(copy=False)
            kind, serial, msg = decode_hub_message(frames)
            if kind != "cloud":
                continue
            sid = int(msg.header["scan_id"])
            last = st["last"].get(serial)
            if last is not None and sid > last + 1:
                st["gaps"] += sid - last - 1
            st["first"].setdefault(serial, sid)
            st["last"][serial] = sid
            st["clouds"] += 1
            st["bytes"] += sum(len(f.buffer) for f in frames)
    print(json.dumps(stats), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of streaming")
    ap.add_argument("--points", type=int, default=20000, help="points per cloud")
    ap.add_argument("--subs", type=int, default=20)
    ap.add_argument("--procs", type=int, default=4)
    ap.add_argument("--rate", type=float, default=0.0, help="scan rate per daemon, Hz (0: max)")
    ap.add_argument("--sndhwm", type=int, default=8, help="hub high-water mark per subscriber")
    ap.add_argument("--sub-proc", nargs=3, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.sub_proc:
        _subscriber_proc(a.sub_proc[0], int(a.sub_proc[1]), float(a.sub_proc[2]))
        return

    import tempfile

    from daemon.core import Daemon
    from scanner.client import ScannerClient
    from tests.daemon_fakes import FakeDevice, ipc_config, marker_processor

    tmp = Path(tempfile.mkdtemp(prefix="bench-hub-"))
    serials = ["SN-B0", "SN-B1", "SN-B2"]
    daemons = []
    for i, sn in enumerate(serials):
        d = Daemon(ipc_config(tmp, control=f"ipc://{tmp}/c{i}", stream="tcp://127.0.0.1:*"),
                   opener=FakeDevice(serial=sn, size=(64, 40)).opener, processor=marker_processor(a.points))
        d.start()
        daemons.append(d)
    hub_ep = "tcp://127.0.0.1:5591"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    hub = subprocess.Popen([sys.executable, "-m", "scanner.cli", "hub", "--upstream",
                            *[f"{sn}={d.stream_endpoint}" for sn, d in zip(serials, daemons, strict=True)],
                            "--stream", hub_ep, "--sndhwm", str(a.sndhwm), "--json", "--stats-interval", "0"],
                           cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert hub.stdout is not None
    hub.stdout.readline()  # "hub on ..."
    per = [a.subs // a.procs + (1 if k < a.subs % a.procs else 0) for k in range(a.procs)]
    subs = [subprocess.Popen([sys.executable, __file__, "--sub-proc", hub_ep, str(n), str(a.duration + 2.0)],
                             cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True) for n in per]
    for s in subs:
        assert s.stdout is not None and s.stdout.readline().strip() == "ready"
    time.sleep(1.0)  # subscriptions reach the hub, the hub's reach the daemons
    t0 = time.monotonic()
    clients = [ScannerClient(d.control_endpoint) for d in daemons]
    for c in clients:
        c.start_continuous(rate_hz=a.rate)  # 0: as fast as the unit goes
    time.sleep(a.duration)
    for c in clients:
        c.stop()
        c.close()
    elapsed = time.monotonic() - t0
    results = [st for s in subs for st in json.loads(s.communicate(timeout=60)[0].strip().splitlines()[-1])]
    hub.terminate()
    hub_stats = json.loads(hub.communicate(timeout=30)[0].strip().splitlines()[-1])
    for d in daemons:
        d.stop()
    published = {u["serial"]: u["received"]["cloud"] + u["missed_clouds"] for u in hub_stats["upstreams"]}
    hub_clouds = sum(u["received"]["cloud"] for u in hub_stats["upstreams"])
    cloud_bytes = 22 * a.points + 600
    print(f"bench_hub: 3 daemons (fake units, {a.points} points = {cloud_bytes / 1e6:.2f} MB a cloud, "
          f"rate {'max' if not a.rate else a.rate} Hz) -> scanner hub (own process, sndhwm {a.sndhwm}) -> "
          f"{a.subs} subscribers in {a.procs} processes, tcp loopback, {elapsed:.1f} s, "
          f"{os.cpu_count()} cores shared with other work (loaded machine)")
    print(f"  daemon -> hub: {sum(published.values())} clouds published, {hub_clouds} reached the hub "
          f"({sum(u['missed_clouds'] for u in hub_stats['upstreams'])} missed at the daemons' queues), "
          f"{hub_clouds / elapsed:.1f} clouds/s in")
    got = [r["clouds"] for r in results]
    lost = []
    for r in results:
        # clouds the hub received after this subscriber's first cloud of each unit that it lacks
        expect = sum(r["last"][sn] - r["first"][sn] + 1 for sn in r["first"])
        lost.append(expect - r["clouds"])
    total_bytes = sum(r["bytes"] for r in results)
    print(f"  hub -> subscribers: {sum(got)} clouds delivered ({total_bytes / elapsed / 1e6:.0f} MB/s out, "
          f"{sum(got) / elapsed:.0f} clouds/s), per subscriber min {min(got)} / max {max(got)} clouds")
    print(f"  loss per subscriber (scan_id gaps): min {min(lost)} max {max(lost)} total {sum(lost)} "
          f"({100 * sum(lost) / max(1, sum(lost) + sum(got)):.2f} % of the clouds they should have had)")


if __name__ == "__main__":
    main()
