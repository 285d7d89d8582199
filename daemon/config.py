"""Daemon configuration: a TOML file (``--config``) with command-line flags overriding it.

Example (every key optional)::

    device = "sim://"
    [endpoints]
    control = "tcp://127.0.0.1:5560"
    stream = "tcp://127.0.0.1:5561"
    [auth]
    curve = true                                    # CurveZMQ on control and stream
    server_secret_key = "/etc/scanner/keys/server.key_secret"
    allowed_clients = "/etc/scanner/keys/clients"   # folder of allowed client *.key files
    [scan]
    rate_hz = 8.0            # continuous rate (0 = as fast as the device delivers)
    continuous = false       # start scanning continuously at start-up
    publish_raw = false      # also publish raw frames (topic "frames")
    capture_timeout_s = 5.0
    [stream]
    sndhwm = 8               # messages queued per subscriber before its messages are dropped
    [recovery]
    backoff_initial_s = 0.2
    backoff_max_s = 5.0
    [control]
    max_request_bytes = 65536

Nothing binds beyond loopback unless asked; binding a TCP endpoint to any other address
requires ``auth.curve = true`` (checked by :meth:`DaemonConfig.validate`).
"""

from __future__ import annotations

import ipaddress
import tomllib
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from scanner.errors import ParameterError

__all__ = ["DEFAULT_CONTROL", "DEFAULT_STREAM", "DaemonConfig", "is_loopback_endpoint", "load_config"]

DEFAULT_CONTROL = "tcp://127.0.0.1:5560"
DEFAULT_STREAM = "tcp://127.0.0.1:5561"

# TOML section -> keys of DaemonConfig it may hold
_SECTIONS: dict[str, dict[str, str]] = {
    "endpoints": {"control": "control", "stream": "stream"},
    "auth": {"curve": "curve", "server_secret_key": "server_secret_key",
             "allowed_clients": "allowed_clients"},
    "scan": {"rate_hz": "rate_hz", "continuous": "continuous", "publish_raw": "publish_raw",
             "capture_timeout_s": "capture_timeout_s"},
    "stream": {"sndhwm": "sndhwm"},
    "recovery": {"backoff_initial_s": "backoff_initial_s", "backoff_max_s": "backoff_max_s"},
    "control": {"max_request_bytes": "max_request_bytes"},
}


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for ``ipc://``, ``inproc://`` and TCP endpoints on 127.0.0.0/8, ::1 or localhost."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    if not endpoint.startswith("tcp://"):
        return False
    host = endpoint[len("tcp://"):].rsplit(":", 1)[0]
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # "*", an interface name or a host name: treat as reachable from outside


@dataclass
class DaemonConfig:
    """Everything the daemon needs to start (units in the key names)."""

    device: str = "sim://"
    control: str = DEFAULT_CONTROL
    stream: str = DEFAULT_STREAM
    curve: bool = False
    server_secret_key: str | None = None
    allowed_clients: str | None = None
    rate_hz: float = 8.0
    continuous: bool = False
    publish_raw: bool = False
    capture_timeout_s: float = 5.0
    sndhwm: int = 8
    backoff_initial_s: float = 0.2
    backoff_max_s: float = 5.0
    max_request_bytes: int = 65536

    @classmethod
    def from_mapping(cls, doc: dict[str, Any], *, source: str = "config") -> DaemonConfig:
        """Build from a parsed TOML document (sections as above); unknown keys are errors."""
        flat: dict[str, Any] = {}
        for key, value in doc.items():
            if key == "device":
                flat["device"] = value
            elif key in _SECTIONS:
                if not isinstance(value, dict):
                    raise ParameterError(f"{source}: [{key}] must be a table")
                for k, v in value.items():
                    if k not in _SECTIONS[key]:
                        raise ParameterError(
                            f"{source}: unknown key {key}.{k} (known: {', '.join(sorted(_SECTIONS[key]))})"
                        )
                    flat[_SECTIONS[key][k]] = v
            else:
                raise ParameterError(f"{source}: unknown key {key!r}")
        cfg = cls()
        cfg.update(flat, source=source)
        return cfg

    def update(self, values: dict[str, Any], *, source: str = "flags") -> None:
        """Override keys (``None`` values are ignored), with type checks."""
        types = {f.name: f.type for f in fields(self)}
        for k, v in values.items():
            if v is None:
                continue
            if k not in types:
                raise ParameterError(f"{source}: unknown setting {k!r}")
            cur = getattr(type(self)(), k)
            t = types[k]
            if t in ("bool",) or isinstance(cur, bool):
                if not isinstance(v, bool):
                    raise ParameterError(f"{source}: {k} must be true or false, not {v!r}")
            elif isinstance(cur, float):
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ParameterError(f"{source}: {k} must be a number, not {v!r}")
                v = float(v)
            elif isinstance(cur, int):
                if isinstance(v, bool) or not isinstance(v, int):
                    raise ParameterError(f"{source}: {k} must be an integer, not {v!r}")
            elif not isinstance(v, str):
                raise ParameterError(f"{source}: {k} must be a string, not {v!r}")
            setattr(self, k, v)

    def validate(self) -> DaemonConfig:
        """Check limits and the loopback/CURVE rule; returns self."""
        if not (0.0 <= self.rate_hz <= 120.0):
            raise ParameterError(f"scan.rate_hz {self.rate_hz:g} Hz is outside [0, 120] Hz")
        if not (0.05 <= self.capture_timeout_s <= 120.0):
            raise ParameterError(
                f"scan.capture_timeout_s {self.capture_timeout_s:g} s is outside [0.05, 120] s")
        if not (1 <= self.sndhwm <= 1000):
            raise ParameterError(f"stream.sndhwm {self.sndhwm} is outside [1, 1000] messages")
        if not (0.001 <= self.backoff_initial_s <= self.backoff_max_s <= 600.0):
            raise ParameterError("recovery: need 0.001 s <= backoff_initial_s <= backoff_max_s <= 600 s")
        if not (256 <= self.max_request_bytes <= 16 << 20):
            raise ParameterError(
                f"control.max_request_bytes {self.max_request_bytes} is outside [256, 16 MiB]")
        for name in ("control", "stream"):
            ep = getattr(self, name)
            if not ep.startswith(("tcp://", "ipc://", "inproc://")):
                raise ParameterError(f"{name} endpoint {ep!r} must be tcp://, ipc:// or inproc://")
            if not is_loopback_endpoint(ep) and not self.curve:
                raise ParameterError(
                    f"{name} endpoint {ep} is not loopback: binding beyond loopback needs CURVE "
                    "encryption (auth.curve = true with server_secret_key and allowed_clients)"
                )
        if self.control == self.stream and not self.control.endswith(":*"):
            raise ParameterError(f"control and stream endpoints are both {self.control}")
        if self.curve:
            if not self.server_secret_key or not Path(self.server_secret_key).is_file():
                raise ParameterError(f"auth.server_secret_key {self.server_secret_key!r} is not a file "
                                     "(make one with `scanner keys generate`)")
            if not self.allowed_clients or not Path(self.allowed_clients).is_dir():
                raise ParameterError(f"auth.allowed_clients {self.allowed_clients!r} is not a folder "
                                     "of client public keys")
        return self

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def load_config(path: str | Path | None, **overrides: Any) -> DaemonConfig:
    """Read ``path`` (TOML; ``None`` = defaults), apply non-``None`` overrides, validate."""
    cfg = DaemonConfig()
    if path is not None:
        p = Path(path)
        try:
            doc = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise ParameterError(f"config file {p} not found") from exc
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ParameterError(f"config file {p} is not valid TOML: {exc}") from exc
        cfg = DaemonConfig.from_mapping(doc, source=str(p))
    cfg.update(overrides)
    return cfg.validate()
