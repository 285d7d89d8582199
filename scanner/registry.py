"""Device URL registry: scheme -> backend opener, imported lazily.

Like pyserial's ``serial_for_url`` and python-can's interface registry.  Each backend is a
``"module:function"`` string; the function is called as ``opener(url, parsed, **kwargs)`` with
the original URL string and its :class:`DeviceURL` and returns a :class:`scanner.device.Scanner`.
Third-party backends can be added with :func:`register_backend` or the ``sl_scanner.backends``
entry-point group.
"""

from __future__ import annotations

import importlib
import logging
import urllib.parse
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any

from scanner.errors import BackendUnavailableError, ParameterError, ScannerError, UnknownSchemeError

__all__ = ["BACKENDS", "DeviceURL", "open_url", "parse_url", "register_backend"]

log = logging.getLogger("scanner.registry")

#: built-in backends (scheme -> "module:function")
BACKENDS: dict[str, str] = {
    "sim": "hil_sim.device:open_sim_scanner",
    "usb": "scanner.usb.driver:open_usb_scanner",
    "oak": "scanner.oak:open_oak_scanner",
    "replay": "scanner.replay:open_replay_scanner",
}


@dataclass(frozen=True)
class DeviceURL:
    """A parsed device URL: ``scheme://location?key=value&...``.

    ``location`` is everything between ``://`` and ``?`` (e.g. the capture folders of
    ``replay://``); ``params`` holds the query, last value wins for repeated keys.
    """

    scheme: str
    location: str
    params: dict[str, str] = field(default_factory=dict)

    def get_float(self, key: str, default: float, lo: float, hi: float, unit: str = "") -> float:
        if key not in self.params:
            return default
        try:
            v = float(self.params[key])
        except ValueError as exc:
            raise ParameterError(f"URL parameter {key}={self.params[key]!r} is not a number") from exc
        if not (lo <= v <= hi):
            raise ParameterError(f"URL parameter {key}={v:g}{unit} is outside [{lo:g}, {hi:g}]{unit}")
        return v

    def get_int(self, key: str, default: int, lo: int, hi: int) -> int:
        if key not in self.params:
            return default
        try:
            v = int(self.params[key])
        except ValueError as exc:
            raise ParameterError(f"URL parameter {key}={self.params[key]!r} is not an integer") from exc
        if not (lo <= v <= hi):
            raise ParameterError(f"URL parameter {key}={v} is outside [{lo}, {hi}]")
        return v

    def get_bool(self, key: str, default: bool) -> bool:
        if key not in self.params:
            return default
        v = self.params[key].lower()
        if v in ("1", "true", "yes", "on"):
            return True
        if v in ("0", "false", "no", "off"):
            return False
        raise ParameterError(f"URL parameter {key}={self.params[key]!r} is not a boolean")

    def check_keys(self, allowed: set[str]) -> None:
        unknown = sorted(set(self.params) - allowed)
        if unknown:
            raise ParameterError(
                f"{self.scheme}:// does not take parameter(s) {', '.join(unknown)} "
                f"(known: {', '.join(sorted(allowed))})"
            )


def parse_url(url: str) -> DeviceURL:
    if not isinstance(url, str) or "://" not in url:
        raise ParameterError(f"device URL {url!r} must look like scheme://...")
    scheme, rest = url.split("://", 1)
    scheme = scheme.lower()
    location, _, query = rest.partition("?")
    try:
        pairs = urllib.parse.parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError as exc:
        raise ParameterError(f"device URL {url!r} has a malformed query ({exc})") from exc
    return DeviceURL(scheme, urllib.parse.unquote(location), dict(pairs))


def register_backend(scheme: str, target: str) -> None:
    """Register (or replace) a backend: ``target`` is ``"module:function"``."""
    if ":" not in target:
        raise ParameterError(f"backend target {target!r} must be 'module:function'")
    BACKENDS[scheme.lower()] = target


def _lookup(scheme: str) -> str:
    if scheme in BACKENDS:
        return BACKENDS[scheme]
    for ep in entry_points(group="sl_scanner.backends"):
        if ep.name == scheme:
            return ep.value
    raise UnknownSchemeError(
        f"no backend for scheme {scheme!r}:// (known: {', '.join(sorted(BACKENDS))})"
    )


def open_url(url: str, **kwargs: Any) -> Any:
    """Open the device named by ``url``; see :func:`scanner.open`."""
    parsed = parse_url(url)
    target = _lookup(parsed.scheme)
    mod_name, func_name = target.split(":", 1)
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise BackendUnavailableError(
            f"backend {parsed.scheme}:// needs {exc.name or mod_name!r}, which cannot be imported: {exc}"
        ) from exc
    opener = getattr(mod, func_name, None)
    if opener is None:
        raise BackendUnavailableError(f"backend module {mod_name} has no {func_name}()")
    log.debug("opening %s with %s", url, target)
    try:
        return opener(url, parsed, **kwargs)
    except ScannerError:
        raise
    except OSError as exc:
        from scanner.errors import DeviceDisconnectedError

        raise DeviceDisconnectedError(f"{url}: {exc}") from exc
