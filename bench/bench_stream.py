"""Stream throughput: cloud messages through the daemon's publisher to a decoding subscriber.

    PYTHONPATH=. .venv/bin/python bench/bench_stream.py [--points 1000000] [--count 200]
        [--transport ipc|tcp|both] [--curve]

The subscriber runs in its own process (as a consumer would) and decodes every message with
scanner.stream.decode_cloud (zero-copy).  "lossless": the publisher keeps at most SNDHWM
messages in flight (the subscriber acknowledges each on a side channel); "flood": it publishes
as fast as it can and the high-water mark drops what the subscriber cannot take.  Prints MB/s
of cloud payload received.  Acceptance: >= 500 MB/s over ipc.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import tempfile
import time

import numpy as np
import zmq

from daemon.publisher import Publisher
from scanner.pointcloud import PointCloud
from scanner.stream import decode_cloud, encode_cloud


def _reader(endpoint: str, ack_ep: str, keys: tuple | None, sndhwm: int, count: int, out) -> None:
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.rcvhwm = sndhwm
    if keys:
        csec, cpub, spub = keys
        sub.curve_secretkey, sub.curve_publickey, sub.curve_serverkey = csec, cpub, spub
    sub.subscribe(b"cloud")
    sub.subscribe(b"event")
    sub.connect(endpoint)
    ack = ctx.socket(zmq.PUSH)
    ack.connect(ack_ep)
    got, first, last = 0, 0.0, 0.0
    ids = []
    while True:
        if not sub.poll(3000):
            break
        frames = sub.recv_multipart(copy=False)
        if bytes(frames[0].buffer) == b"event":
            ack.send(b"hello")
            continue
        msg = decode_cloud(frames)
        float(msg.cloud.points[-1, 2])  # touch the data
        last = time.perf_counter()
        if not got:
            first = last
        got += 1
        ids.append(msg.scan_id)
        ack.send(b"a")
        if msg.scan_id >= count:
            break
    out.put((got, first, last, ids))
    ctx.destroy(linger=0)


def run(endpoint: str, points: int, count: int, sndhwm: int, curve: bool, window: int) -> dict:
    ctx = zmq.Context()
    secure = keys = auth = None
    if curve:
        from zmq.auth.thread import ThreadAuthenticator

        spub, ssec = zmq.curve_keypair()
        cpub, csec = zmq.curve_keypair()
        auth = ThreadAuthenticator(ctx)
        auth.start()
        auth.configure_curve(domain="*", location=zmq.auth.CURVE_ALLOW_ANY)
        keys = (csec, cpub, spub)

        def secure(s: zmq.Socket) -> None:
            s.curve_secretkey, s.curve_publickey, s.curve_server = ssec, spub, True
    pub = Publisher(ctx, endpoint, sndhwm=sndhwm, secure=secure)
    pub.start()
    ack = ctx.socket(zmq.PULL)
    ack_port = ack.bind_to_random_port("tcp://127.0.0.1")
    out: mp.Queue = mp.Queue()
    proc = mp.Process(target=_reader, args=(pub.bound_endpoint, f"tcp://127.0.0.1:{ack_port}", keys,
                                            sndhwm, count, out))
    proc.start()
    assert ack.poll(20000), "subscriber did not come up"
    ack.recv()
    rng = np.random.default_rng(0)
    clouds = [PointCloud(rng.normal(0, 100, (points, 3)).astype(np.float32)) for _ in range(2)]
    nbytes = clouds[0].points.nbytes
    acked = 0
    for i in range(count):
        while window and i - acked >= window:
            if ack.poll(2000):
                ack.recv()
                acked += 1
            else:
                break
        pub.send(encode_cloud(clouds[i % 2], {"scan_id": i + 1}))
    got, first, last, _ids = out.get(timeout=120)
    proc.join(10)
    pub.close()
    ack.close(linger=0)
    if auth:
        auth.stop()
    ctx.term()
    dt = max(last - first, 1e-9)
    return {"endpoint": endpoint.split(":")[0], "curve": curve, "msg_MB": nbytes / 1e6, "sent": count,
            "received": got, "lost": count - got, "MB_s": (got - 1) * nbytes / 1e6 / dt if got > 1 else 0.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--points", type=int, default=1_000_000, help="points per cloud (12 B each)")
    ap.add_argument("--count", type=int, default=200)
    ap.add_argument("--sndhwm", type=int, default=4)
    ap.add_argument("--transport", choices=("ipc", "tcp", "both"), default="both")
    ap.add_argument("--curve", action="store_true", help="also measure with CURVE encryption")
    a = ap.parse_args()
    tmp = tempfile.mkdtemp()
    eps = {"ipc": [f"ipc://{tmp}/bench"], "tcp": ["tcp://127.0.0.1:*"],
           "both": [f"ipc://{tmp}/bench", "tcp://127.0.0.1:*"]}[a.transport]
    for ep in eps:
        for curve in ([False, True] if a.curve else [False]):
            for window, mode in ((a.sndhwm, "lossless"), (0, "flood")):
                n = a.count if not curve else max(20, a.count // 5)
                r = run(ep, a.points, n, a.sndhwm, curve, window)
                print(f"{r['endpoint']:4s} curve={'on ' if r['curve'] else 'off'} {mode:8s} "
                      f"{r['msg_MB']:.1f} MB/msg: {r['MB_s']:8.0f} MB/s received+decoded, "
                      f"{r['received']}/{r['sent']} messages ({r['lost']} lost at the HWM)", flush=True)


if __name__ == "__main__":
    main()
