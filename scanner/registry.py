"""Device URL registry: scheme -> backend opener, imported lazily.

Like pyserial's ``serial_for_url`` and python-can's interface registry.  Each backend is a
``"module:function"`` string; the function is called as ``opener(url, parsed, **kwargs)`` with
the original URL string and its :class:`DeviceURL` and returns a :class:`scanner.device.Scanner`.
The backends shipped in ``scanner/backends/`` are listed in :data:`BACKENDS`; every other one -
the simulator (``sim://``, in ``hil_sim``) included - registers through the ``sl_scanner.backends``
entry-point group (``scheme = "module:opener"`` in its package metadata) or at run time with
:func:`register_backend`.  A backend module may also define ``list_units() -> list[dict]``
(attached units, for ``scanner devices``; each dict has at least ``backend`` and, when it can
be opened, ``url``; a problem is reported as an ``error`` entry, never raised).
"""

from __future__ import annotations

import importlib
import logging
import urllib.parse
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any

from scanner.errors import BackendUnavailableError, ParameterError, ScannerError, UnknownSchemeError

__all__ = ["BACKENDS", "ENTRY_POINT_GROUP", "DeviceURL", "backend_targets", "list_units", "open_url",
           "parse_url", "register_backend"]

log = logging.getLogger("scanner.registry")

#: the entry-point group other packages (and the simulator) register their backends in
ENTRY_POINT_GROUP = "sl_scanner.backends"

#: backends shipped in scanner/backends/ and those added by register_backend (scheme -> "module:function")
BACKENDS: dict[str, str] = {
    "usb": "scanner.backends.usb:open_usb_scanner",
    "oak": "scanner.backends.oak:open_oak_scanner",
    "replay": "scanner.backends.replay:open_replay_scanner",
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


def backend_targets() -> dict[str, str]:
    """Every registered backend, scheme -> ``"module:function"`` (entry points, then the built-in
    and run-time registered ones, which win on a clash)."""
    out: dict[str, str] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        out[ep.name.lower()] = ep.value
    out.update(BACKENDS)
    return out


def _lookup(scheme: str) -> str:
    targets = backend_targets()
    if scheme in targets:
        return targets[scheme]
    raise UnknownSchemeError(
        f"no backend for scheme {scheme!r}:// (known: {', '.join(sorted(targets))})"
    )


def _backend_module(scheme: str, target: str) -> Any:
    mod_name = target.split(":", 1)[0]
    try:
        return importlib.import_module(mod_name)
    except ImportError as exc:
        raise BackendUnavailableError(
            f"backend {scheme}:// needs {exc.name or mod_name!r}, which cannot be imported: {exc}"
        ) from exc


def list_units(schemes: list[str] | None = None) -> list[dict[str, Any]]:
    """Attached units of every registered backend (or of ``schemes``), in scheme order.

    Calls each backend module's ``list_units()``; a backend that cannot be imported or whose
    enumeration fails contributes one ``{"backend": scheme, "error": ...}`` entry instead, so a
    broken backend never hides the others."""
    targets = backend_targets()
    out: list[dict[str, Any]] = []
    for scheme in sorted(targets) if schemes is None else schemes:
        if scheme not in targets:
            _lookup(scheme)  # raises UnknownSchemeError naming the known schemes
        try:
            fn = getattr(_backend_module(scheme, targets[scheme]), "list_units", None)
            found = [] if fn is None else list(fn())
        except Exception as exc:  # a broken backend must not hide the others
            msg = exc.message if isinstance(exc, ScannerError) else f"{type(exc).__name__}: {exc}"
            found = [{"backend": scheme, "error": msg}]
        for u in found:
            out.append({"backend": scheme, **u})
    return out


def open_url(url: str, **kwargs: Any) -> Any:
    """Open the device named by ``url``; see :func:`scanner.open`."""
    parsed = parse_url(url)
    target = _lookup(parsed.scheme)
    mod_name, _, func_name = target.partition(":")
    mod = _backend_module(parsed.scheme, target)
    opener = getattr(mod, func_name or "open_scanner", None)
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
