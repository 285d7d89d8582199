"""Versioned self-test limits (TOML, read with :mod:`tomllib`).

The default set ships as ``scanner/selftest/limits-v1.toml``; a factory passes its own with
``scanner selftest --limits FILE``.  Every run records the file's ``revision`` and SHA-256 so a
result is traceable to the limits it was judged against.  Units are named in the file (mm, mA,
degrees C, ms, px, fractions).

The checks a file may name come from :mod:`scanner.selftest.registry`; a file that has no
``[limits.<id>]`` for a registered check gets that check's shipped default (with a logged
warning), a file naming an unregistered check is rejected.
"""

from __future__ import annotations

import copy
import hashlib
import logging
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scanner.errors import ParameterError
from scanner.selftest.registry import check_ids, registered_checks

__all__ = [
    "DEFAULT_LIMITS_PATH",
    "LIMITS_FORMAT",
    "LIMITS_VERSION",
    "Limit",
    "Limits",
    "load_limits",
]

LIMITS_FORMAT = "sl-selftest-limits"
LIMITS_VERSION = 1
DEFAULT_LIMITS_PATH = Path(__file__).with_name("limits-v1.toml")

log = logging.getLogger("scanner.selftest.limits")


@dataclass(frozen=True)
class Limit:
    """An inclusive acceptance interval ``[min, max]`` (either side may be open) in ``unit``."""

    check: str
    min: float | None = None
    max: float | None = None
    unit: str = ""
    description: str = ""

    def passes(self, value: float | None) -> bool:
        """True when ``value`` is finite and inside the interval."""
        if value is None:
            return False
        v = float(value)
        if not math.isfinite(v):
            return False
        if self.min is not None and v < self.min:
            return False
        return not (self.max is not None and v > self.max)

    def text(self) -> str:
        """Human-readable limit, e.g. ``<= 0.1 mm``, ``-0.05 .. 0.05 mm``, ``>= 0.97``."""
        u = f" {self.unit}" if self.unit and self.unit not in ("fraction", "ratio") else ""
        if self.min is not None and self.max is not None:
            if self.min == -self.max:
                return f"within +-{self.max:g}{u}"
            return f"{self.min:g} .. {self.max:g}{u}"
        if self.max is not None:
            return f"<= {self.max:g}{u}"
        if self.min is not None:
            return f">= {self.min:g}{u}"
        return "no numeric limit"

    def to_dict(self) -> dict[str, Any]:
        return {"min": self.min, "max": self.max, "unit": self.unit, "text": self.text()}


@dataclass(frozen=True)
class Limits:
    """A validated limits document."""

    doc: dict[str, Any]
    source: str
    sha256: str

    @property
    def revision(self) -> str:
        return str(self.doc["revision"])

    @property
    def version(self) -> int:
        return int(self.doc["version"])

    def limit(self, check: str) -> Limit:
        try:
            d = self.doc["limits"][check]
        except KeyError as exc:
            raise ParameterError(f"{self.source}: no [limits.{check}] section") from exc
        return Limit(check, d.get("min"), d.get("max"), str(d.get("unit", "")),
                     str(d.get("description", "")))

    def section(self, name: str) -> dict[str, Any]:
        return copy.deepcopy(self.doc.get(name, {}))

    @property
    def plan(self) -> dict[str, Any]:
        return self.section("plan")

    @property
    def metrology(self) -> dict[str, Any]:
        return self.section("metrology")

    @property
    def artefacts(self) -> dict[str, Any]:
        return self.section("artefacts")

    def with_overrides(self, **sections: dict[str, Any]) -> Limits:
        """A copy with some sections' keys replaced (tests, quick runs); revision gets a suffix."""
        doc = copy.deepcopy(self.doc)
        for name, values in sections.items():
            doc.setdefault(name, {})
            for k, v in values.items():
                if isinstance(v, dict) and isinstance(doc[name].get(k), dict):
                    doc[name][k].update(v)
                else:
                    doc[name][k] = v
        doc["revision"] = f"{self.revision}+override"
        return from_dict(doc, source=f"{self.source} (overridden)")

    def to_dict(self) -> dict[str, Any]:
        return {"revision": self.revision, "version": self.version, "source": self.source,
                "sha256": self.sha256}


def _num(source: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ParameterError(f"{source}: {key} = {v!r} is not a finite number")
    return float(v)


def from_dict(doc: dict[str, Any], *, source: str = "limits") -> Limits:
    """Validate a parsed limits document (see limits-v1.toml for the layout)."""
    if doc.get("format") != LIMITS_FORMAT:
        raise ParameterError(f"{source}: format is {doc.get('format')!r}, expected {LIMITS_FORMAT!r}")
    if doc.get("version") != LIMITS_VERSION:
        raise ParameterError(f"{source}: unsupported limits file version {doc.get('version')!r}")
    if not isinstance(doc.get("revision"), str) or not doc["revision"]:
        raise ParameterError(f"{source}: 'revision' must be a non-empty string")
    lim = doc.get("limits")
    if not isinstance(lim, dict):
        raise ParameterError(f"{source}: missing [limits] sections")
    known = check_ids()
    unknown = sorted(set(lim) - set(known))
    if unknown:
        raise ParameterError(f"{source}: unknown check(s) {', '.join(unknown)} "
                             f"(known: {', '.join(known)})")
    doc = _with_default_limits(doc, source)
    for check, d in doc["limits"].items():
        if not isinstance(d, dict):
            raise ParameterError(f"{source}: [limits.{check}] is not a table")
        bad = sorted(set(d) - {"min", "max", "unit", "description"})
        if bad:
            raise ParameterError(f"{source}: [limits.{check}] has unknown key(s) {', '.join(bad)}")
        lo = _num(source, f"limits.{check}.min", d["min"]) if "min" in d else None
        hi = _num(source, f"limits.{check}.max", d["max"]) if "max" in d else None
        if lo is not None and hi is not None and lo > hi:
            raise ParameterError(f"{source}: limits.{check}: min {lo:g} > max {hi:g}")
    met = doc.get("metrology", {})
    frac = _num(source, "metrology.exclude_fraction", met.get("exclude_fraction", 0.003))
    if not (0.0 <= frac <= 0.003):
        raise ParameterError(f"{source}: metrology.exclude_fraction = {frac:g} is outside [0, 0.003] "
                             "(VDI/VDE 2634-2 allows at most 0.3 %)")
    plan = doc.get("plan", {})
    for key in ("sphere_positions_mm", "ball_bar_positions_mm", "plane_positions_mm"):
        vals = plan.get(key, [])
        if not isinstance(vals, list):
            raise ParameterError(f"{source}: plan.{key} must be a list of distances in mm")
        for v in vals:
            if not (100.0 <= _num(source, f"plan.{key}", v) <= 2000.0):
                raise ParameterError(f"{source}: plan.{key} holds {v} mm, outside 100..2000 mm")
    canon = repr(sorted(_flatten(doc))).encode()
    return Limits(copy.deepcopy(doc), source, hashlib.sha256(canon).hexdigest())


def _with_default_limits(doc: dict[str, Any], source: str) -> dict[str, Any]:
    """``doc`` (a copy, when anything is added) with the shipped default ``[limits.<id>]`` of
    every registered check it lacks; each one added is logged as a warning."""
    lim = doc["limits"]
    missing = [c for c in registered_checks() if c.id not in lim]
    if not missing:
        return doc
    doc = copy.deepcopy(doc)
    for c in missing:
        doc["limits"][c.id] = copy.deepcopy(dict(c.default_limit))
        log.warning("%s: no [limits.%s] section; using the shipped default %s for %r", source, c.id,
                    _table_text(c.default_limit), c.name)
    return doc


def _table_text(d: Any) -> str:
    parts = [f"{k} = {d[k]!r}" for k in ("min", "max", "unit") if k in d]
    return "{" + ", ".join(parts) + "}" if parts else "(no numeric limit)"


def _flatten(d: dict[str, Any], prefix: str = "") -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            out.extend(_flatten(v, f"{prefix}{k}."))
        else:
            out.append((f"{prefix}{k}", repr(v)))
    return out


def load_limits(path: str | os.PathLike[str] | None = None) -> Limits:
    """Read and validate a limits file (default: the shipped ``limits-v1.toml``).

    ``sha256`` is the hash of the file's bytes, so the exact file is traceable.
    """
    p = Path(path) if path is not None else DEFAULT_LIMITS_PATH
    try:
        raw = p.read_bytes()
    except FileNotFoundError as exc:
        raise ParameterError(f"{p}: limits file not found") from exc
    except OSError as exc:
        raise ParameterError(f"{p}: cannot read limits file ({exc})") from exc
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError(f"{p}: not valid TOML ({exc})") from exc
    lim = from_dict(doc, source=str(p))
    return Limits(lim.doc, str(p), hashlib.sha256(raw).hexdigest())
