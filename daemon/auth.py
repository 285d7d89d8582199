"""CurveZMQ security: key files, the server's ZAP authenticator and client key loading.

CURVE on its own admits any peer that knows the server's public key, so the daemon always
runs a ZAP handler (:class:`zmq.auth.thread.ThreadAuthenticator`) configured with an
allow-list: a folder of client public key files (``*.key``, made by ``scanner keys
generate``).  Peers whose key is not in the folder fail the handshake
(``HANDSHAKE_FAILED_AUTH``) and never receive a message nor get a request through.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zmq
import zmq.auth
import zmq.utils.z85
from zmq.auth.thread import ThreadAuthenticator

from scanner.errors import ParameterError

__all__ = ["CurveServer", "generate_keypair", "load_keypair", "load_public_key"]

log = logging.getLogger("scanner.daemon.auth")

#: the ZAP domain of the daemon's sockets (the allow-list is configured for it)
ZAP_DOMAIN = "scanner"


def generate_keypair(out_dir: str | Path, name: str) -> tuple[Path, Path]:
    """Write ``NAME.key`` (public) and ``NAME.key_secret`` (secret, mode 0600) into ``out_dir``."""
    if not name or "/" in name or name.startswith("."):
        raise ParameterError(f"key name {name!r} must be a plain file name")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for suffix in (".key", ".key_secret"):
        if (out / f"{name}{suffix}").exists():
            raise ParameterError(f"{out / (name + suffix)} exists; refusing to overwrite a key")
    pub, sec = zmq.auth.create_certificates(str(out), name)
    Path(sec).chmod(0o600)
    return Path(pub), Path(sec)


def load_keypair(path: str | Path) -> tuple[bytes, bytes]:
    """(public, secret) Z85 keys from a ``*.key_secret`` file."""
    try:
        pub, sec = zmq.auth.load_certificate(str(path))
    except (OSError, ValueError) as exc:
        raise ParameterError(f"cannot read key file {path}: {exc}") from exc
    if not sec:
        raise ParameterError(f"{path} holds no secret key (pass the .key_secret file)")
    return pub, sec


def load_public_key(path: str | Path) -> bytes:
    """The Z85 public key from a ``*.key`` or ``*.key_secret`` file."""
    try:
        pub, _ = zmq.auth.load_certificate(str(path))
    except (OSError, ValueError) as exc:
        raise ParameterError(f"cannot read key file {path}: {exc}") from exc
    return pub


@dataclass
class CurveServer:
    """The server side: its key pair, the allow-list folder and the running authenticator."""

    secret_key_file: str
    allowed_clients: str
    _auth: ThreadAuthenticator | None = None
    _keys: dict[bytes, str] = field(default_factory=dict)
    allowed: list[str] = field(default_factory=list)

    def start(self, ctx: zmq.Context[Any]) -> None:
        self.public, self.secret = load_keypair(self.secret_key_file)
        self._load_allow_list()
        self._auth = ThreadAuthenticator(ctx, log=logging.getLogger("scanner.daemon.zap"))
        self._auth.start()
        self._auth.configure_curve_callback(domain=ZAP_DOMAIN, credentials_provider=self)
        log.info("CURVE enabled: %d allowed client key(s) in %s", len(self.allowed), self.allowed_clients)

    def _load_allow_list(self) -> None:
        """Read every ``*.key`` of the allow-list folder; a file holding no valid key is refused.

        Each is parsed on its own (pyzmq's folder loader gives up on the whole folder at the
        first bad file), so a junk file admits nobody and is not counted.
        """
        keys: dict[bytes, str] = {}
        for f in sorted(Path(self.allowed_clients).glob("*.key")):
            try:
                pub, _ = zmq.auth.load_certificate(str(f))
                if not pub or len(pub) != 40:
                    raise ValueError("no 40-character Z85 public key")
                zmq.utils.z85.decode(pub)
            except (OSError, ValueError) as exc:
                log.warning("CURVE allow-list: %s refused, not a client public key file (%s)", f, exc)
                continue
            keys[pub] = f.stem
        if not keys:
            log.warning("CURVE allow-list %s holds no valid *.key files: no client can connect",
                        self.allowed_clients)
        self._keys = keys
        #: names (file stems) of the allowed client keys
        self.allowed = sorted(keys.values())

    def callback(self, domain: str, key: bytes) -> bool:
        """ZAP credentials check (pyzmq calls it with the client's Z85 public key)."""
        return domain == ZAP_DOMAIN and key in self._keys

    def reload(self) -> None:
        """Re-read the allow-list folder (after adding or revoking a client key)."""
        self._load_allow_list()

    def apply(self, sock: zmq.Socket[Any]) -> None:
        """Make ``sock`` a CURVE server (call before bind)."""
        sock.curve_secretkey = self.secret
        sock.curve_publickey = self.public
        sock.curve_server = True
        sock.zap_domain = ZAP_DOMAIN.encode()

    def stop(self) -> None:
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
