"""``scanner hub --upstream [SERIAL=]EP... --stream EP``: one stream endpoint for several daemons.

Re-publishes the clouds and events of every upstream daemon under ``KIND/SERIAL/`` topics
(daemon.hub, docs/stream.md "Hub"), so consumers on other hosts subscribe to one endpoint and
each scanner board serves one subscriber.  CURVE on the hub's stream (``--curve-secret``,
``--allowed-clients``) and toward daemons that run it (``--key``, ``--server-key``).  Runs in
the foreground until SIGINT / SIGTERM, logging its counters every ``--stats-interval`` s.
"""

from __future__ import annotations

import argparse
import json
import logging
import time

__all__ = ["register", "run"]


def run(args: argparse.Namespace) -> int:
    from daemon.auth import CurveServer
    from daemon.hub import StreamHub, parse_upstream
    from scanner.client import ClientKeys
    from scanner.errors import ParameterError

    log = logging.getLogger("scanner.hub")
    if not logging.getLogger().handlers or args.verbose == 0:
        logging.getLogger("scanner").setLevel(logging.INFO)
    if bool(args.curve_secret) != bool(args.allowed_clients):
        raise ParameterError("CURVE on the hub's stream needs both --curve-secret and --allowed-clients")
    if bool(args.key) != bool(args.server_key):
        raise ParameterError("CURVE toward the daemons needs both --key and --server-key")
    if not args.curve_secret and not _loopback(args.stream):
        raise ParameterError(f"--stream {args.stream} is not loopback: give --curve-secret and "
                             "--allowed-clients (CURVE) to publish beyond this host")
    ups = [parse_upstream(spec, i) for i, spec in enumerate(args.upstream)]
    hub = StreamHub(ups, args.stream, sndhwm=args.sndhwm, rcvhwm=args.rcvhwm, forward_frames=args.frames,
                    curve_server=CurveServer(args.curve_secret, args.allowed_clients) if args.curve_secret
                    else None,
                    upstream_keys=ClientKeys(args.key, args.server_key) if args.key else None)
    hub.start()
    print(f"hub on {hub.bound_endpoint}: {len(ups)} upstream(s)", flush=True)
    try:
        next_log = time.monotonic() + args.stats_interval
        while True:
            time.sleep(0.2)
            if args.stats_interval > 0 and time.monotonic() >= next_log:
                next_log += args.stats_interval
                log.info("hub: %s", json.dumps(hub.stats()))
    finally:
        hub.stop()
        print(json.dumps({"ok": True, **hub.stats()}) if args.json else _summary(hub.stats()), flush=True)


def _loopback(endpoint: str) -> bool:
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    host = endpoint.split("://", 1)[-1].rsplit(":", 1)[0]
    return host in ("127.0.0.1", "localhost", "[::1]", "::1")


def _summary(st: dict) -> str:
    lines = [f"hub {st['stream_endpoint']}: {st['forwarded']} messages forwarded, "
             f"{st['subscriptions']} subscriptions, {st['errors']} errors"]
    for u in st["upstreams"]:
        r = u["received"]
        lines.append(f"  {u['serial'] or '?'} {u['endpoint']}: {r['cloud']} clouds, {r['event']} events, "
                     f"{r['frames']} frames, {u['missed_clouds']} clouds missed, {u['bad']} bad")
    return "\n".join(lines)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hub", help="one stream endpoint for several daemons (serial in the topic)")
    p.add_argument("--upstream", nargs="+", required=True, metavar="[SERIAL=]EP",
                   help="daemon stream endpoints, e.g. SN0042=tcp://board1:5561 (serial optional: "
                        "else taken from the clouds)")
    p.add_argument("--stream", default="tcp://127.0.0.1:5571", help="the hub's stream endpoint "
                   "(default tcp://127.0.0.1:5571; beyond loopback CURVE is required)")
    p.add_argument("--sndhwm", type=int, default=8, help="messages queued per consumer before it loses "
                   "messages (default 8)")
    p.add_argument("--rcvhwm", type=int, default=32, help="messages queued per upstream (default 32)")
    p.add_argument("--frames", action="store_true", help="also forward raw frames (topic frames/SERIAL/)")
    p.add_argument("--curve-secret", default=None, help="the hub's server .key_secret file "
                   "(CURVE on --stream)")
    p.add_argument("--allowed-clients", default=None, help="folder of consumer .key files "
                   "allowed on --stream")
    p.add_argument("--key", default=None, help="the hub's client .key_secret file for CURVE daemons")
    p.add_argument("--server-key", default=None, help="the daemons' server public .key file")
    p.add_argument("--stats-interval", type=float, default=10.0, help="log the counters every S s (0: never)")
    p.add_argument("--json", action="store_true", help="print the final counters as one JSON object")
    p.set_defaults(func=run)
