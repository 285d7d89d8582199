"""``scanner keys generate --out DIR --name NAME``: a CurveZMQ key pair for the daemon or a client.

Writes ``NAME.key`` (public: copy it into the daemon's allowed-clients folder, or give the
server's to clients) and ``NAME.key_secret`` (secret, mode 0600: keep it where it is).
"""

from __future__ import annotations

import argparse
import json

__all__ = ["register", "run_generate"]


def run_generate(args: argparse.Namespace) -> int:
    from daemon.auth import generate_keypair, load_public_key

    pub, sec = generate_keypair(args.out, args.name)
    key = load_public_key(pub).decode("ascii")
    if args.json:
        print(json.dumps({"ok": True, "public": str(pub), "secret": str(sec), "public_key": key}))
    else:
        print(f"public key  {pub}\nsecret key  {sec} (mode 0600)\nZ85 public  {key}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="CurveZMQ keys for the daemon and its clients")
    ks = p.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    g = ks.add_parser("generate", help="write NAME.key and NAME.key_secret")
    g.add_argument("--out", required=True, help="folder to write the key files into")
    g.add_argument("--name", default="client", help="key file base name (default: client)")
    g.add_argument("--json", action="store_true", help="print a JSON summary")
    g.set_defaults(func=run_generate)
