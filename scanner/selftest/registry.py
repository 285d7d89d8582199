"""The one registry of self-test checks: id, display name, group, run phase, shipped limit.

A check is a function ``fn(ctx)`` (``ctx``: :class:`scanner.selftest.checks.RunContext`)
registered with :func:`register_check`; the orchestrator calls it once in its *phase* (after
that phase's scans, see :data:`PHASES`) and it records its verdict with ``ctx.judge`` /
``ctx.add`` / ``ctx.error``.  The limits loader (:mod:`scanner.selftest.limits`) reads the
same registry: the ids a limits file may name, and the shipped default ``[limits.<id>]`` table
a file that lacks one gets (with a logged warning).  Adding a check::

    @register_check("my_check", name="My check", group="optics", phase="health",
                    default_limit={"max": 3.0, "unit": "px"})
    def check_my_check(ctx):
        ctx.judge("my_check", measure(ctx.health.scan), "fine", "too large: fix the optics")

Registration order is the report order (new checks come last); within a phase it is also the
run order.  The built-in checks live in :mod:`scanner.selftest.checks` (listed in
:data:`BUILTIN_MODULES`, imported on first use of the registry).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

from scanner.errors import ParameterError

__all__ = [
    "BUILTIN_MODULES",
    "CHECK_NAMES",
    "PHASES",
    "Check",
    "check_ids",
    "checks_in_phase",
    "get_check",
    "register_check",
    "registered_checks",
    "unregister_check",
]

#: the run's steps, in order; a check runs at the end of its phase:
#: ``identity`` (the unit's identity), ``health`` (the health scan of a plane: ``ctx.health``),
#: ``status`` (the unit's status read right after the laser worked: ``ctx.status``),
#: ``interlock``, ``sphere`` / ``ball_bar`` / ``plane`` (after every position of that artefact
#: was scanned: ``ctx.positions[kind]``), ``end`` (after the whole run: frame counters)
PHASES = ("identity", "health", "status", "interlock", "sphere", "ball_bar", "plane", "end")

#: modules whose import registers the built-in checks
BUILTIN_MODULES = ("scanner.selftest.checks",)

#: keys a ``[limits.<id>]`` table (and so a default limit) may have
LIMIT_KEYS = frozenset({"min", "max", "unit", "description"})

CheckFn = Callable[[Any], None]
F = TypeVar("F", bound=CheckFn)


@dataclass(frozen=True)
class Check:
    """A registered check: ``id`` (limits-file and report key), ``name`` (shown to the
    technician), ``group`` (device, safety, optics, calibration, metrology ...), ``phase``
    (one of :data:`PHASES`), ``run`` (``fn(ctx)``) and ``default_limit`` (the shipped
    ``[limits.<id>]`` table: ``min`` / ``max`` in ``unit``, ``description``)."""

    id: str
    name: str
    group: str
    phase: str
    run: CheckFn
    default_limit: Mapping[str, Any] = field(default_factory=dict)


_REGISTRY: dict[str, Check] = {}
_builtins_loaded = False


def _load_builtins() -> None:
    global _builtins_loaded
    if not _builtins_loaded:
        _builtins_loaded = True
        for name in BUILTIN_MODULES:
            importlib.import_module(name)


def register_check(check_id: str, *, name: str, group: str, phase: str,
                   default_limit: Mapping[str, Any] | None = None) -> Callable[[F], F]:
    """Decorator: register ``fn(ctx)`` as check ``check_id`` (see the module docstring).

    ``default_limit``: the shipped limit table (``min``/``max`` inclusive, in ``unit``;
    ``description``), used when a limits file has no ``[limits.<check_id>]``.  A second
    registration of the same id is a :class:`~scanner.errors.ParameterError`."""
    if phase not in PHASES:
        raise ParameterError(f"check {check_id!r}: unknown phase {phase!r} (known: {', '.join(PHASES)})")
    table = dict(default_limit or {})
    bad = sorted(set(table) - LIMIT_KEYS)
    if bad:
        raise ParameterError(f"check {check_id!r}: default limit has unknown key(s) {', '.join(bad)}")

    def deco(fn: F) -> F:
        if check_id in _REGISTRY:
            raise ParameterError(f"check {check_id!r} is registered twice")
        _REGISTRY[check_id] = Check(check_id, name, group, phase, fn, table)
        return fn

    return deco


def unregister_check(check_id: str) -> None:
    """Remove a registered check (tests, plug-ins); unknown ids are ignored."""
    _REGISTRY.pop(check_id, None)


def registered_checks() -> tuple[Check, ...]:
    """Every registered check, in report order."""
    _load_builtins()
    return tuple(_REGISTRY.values())


def check_ids() -> tuple[str, ...]:
    """Ids of every registered check, in report order."""
    return tuple(c.id for c in registered_checks())


def checks_in_phase(phase: str) -> tuple[Check, ...]:
    """The checks that run in ``phase``, in run order."""
    return tuple(c for c in registered_checks() if c.phase == phase)


def get_check(check_id: str) -> Check:
    """The registered check ``check_id`` (KeyError when none is)."""
    _load_builtins()
    try:
        return _REGISTRY[check_id]
    except KeyError:
        raise KeyError(f"no self-test check {check_id!r} is registered") from None


class _CheckNames(Mapping[str, tuple[str, str]]):
    """Live view: check id -> (display name, group), in report order."""

    def __getitem__(self, check_id: str) -> tuple[str, str]:
        c = get_check(check_id)
        return c.name, c.group

    def __iter__(self) -> Iterator[str]:
        return iter(check_ids())

    def __len__(self) -> int:
        return len(registered_checks())

    def __repr__(self) -> str:
        return f"CHECK_NAMES({dict(self)!r})"


#: check id -> (display name, group), in report order (a live view of the registry)
CHECK_NAMES: Mapping[str, tuple[str, str]] = _CheckNames()
