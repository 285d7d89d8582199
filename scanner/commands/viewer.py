"""``scanner viewer (--daemon CONTROL_EP[,STREAM_EP] | --device URL) [--port 8080]``: the web page.

Serves the bring-up viewer (docs/viewer.md) on ``http://127.0.0.1:PORT``.  With ``--device``
the daemon is started in this process on private ``ipc://`` endpoints, and the viewer still
talks to it only through its control API and stream.  Runs until Ctrl-C / SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import tempfile
import threading

__all__ = ["register", "run"]


def run(args: argparse.Namespace) -> int:
    from scanner.client import ClientKeys
    from scanner.errors import ParameterError
    from scanner.viewer.server import ViewerServer

    if bool(args.daemon) == bool(args.device):
        raise ParameterError("give exactly one of --daemon CONTROL_EP[,STREAM_EP] and --device URL")
    keys = None
    if args.key or args.server_key:
        if not (args.key and args.server_key):
            raise ParameterError("CURVE needs both --key CLIENT.key_secret and --server-key SERVER.key")
        keys = ClientKeys(args.key, args.server_key)
    daemon = None
    tmp = None
    if args.device:
        from daemon.config import load_config
        from daemon.core import Daemon, factory_selftest

        tmp = tempfile.TemporaryDirectory(prefix="scanner-viewer-")
        cfg = load_config(None, device=args.device, control=f"ipc://{tmp.name}/control",
                          stream=f"ipc://{tmp.name}/stream")
        daemon = Daemon(cfg, selftest=factory_selftest).start()
        control, stream = daemon.control_endpoint, daemon.stream_endpoint
    else:
        control, _, stream_ep = args.daemon.partition(",")
        stream = stream_ep or None
    server = ViewerServer(control, stream, host=args.host, port=args.port, keys=keys, token=args.token,
                          daemon_is_local=daemon is not None)
    try:
        server.start()
        print(f"scanner viewer: open {server.url}", file=sys.stderr, flush=True)
        done = threading.Event()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, lambda *_: done.set())
        with contextlib.suppress(KeyboardInterrupt):
            done.wait()
    finally:
        server.stop()
        if daemon is not None:
            daemon.stop()
        if tmp is not None:
            tmp.cleanup()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("viewer", help="live web page: cameras, decode maps, 3-D cloud, device, controls")
    p.add_argument("--daemon", default=None, metavar="CONTROL_EP[,STREAM_EP]",
                   help="a running daemon's control (and stream) endpoint")
    p.add_argument("--device", default=None, metavar="URL", help="start the daemon in-process on URL")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default loopback)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; 0 = any free port)")
    p.add_argument("--token", default=None, help="page token (default: generated beyond loopback)")
    p.add_argument("--key", default=None, help="client .key_secret file (CURVE towards the daemon)")
    p.add_argument("--server-key", default=None, help="the daemon's public .key file")
    p.set_defaults(func=run)
