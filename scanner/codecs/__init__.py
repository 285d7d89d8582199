"""Pattern codecs, keyed by the sequence's ``coding.type``, imported lazily.

A codec (:class:`Codec`, see :mod:`scanner.codecs.base`) owns one coding's sequence schema
checks, its projector images and its decode plan.  :func:`codec_for` finds it: first the
built-in and run-time registered codecs in :data:`CODECS` (``coding.type`` -> codec class, or a
``"module:Class"`` string imported on first use), then the ``sl_scanner.codecs`` entry-point
group (``coding_type = "module:Class"`` in a package's metadata), like the backend registry
(:mod:`scanner.registry`).  Add a codec with :func:`register_codec` (usable as a class
decorator) or an entry point; nothing else in the scanner has to change.

Shipped: ``phase-shift+gray`` (:mod:`scanner.codecs.phase_gray`, the default), ``heterodyne``
(:mod:`scanner.codecs.heterodyne`, 3-frequency temporal unwrapping) and ``stereo-phase``
(:mod:`scanner.codecs.stereo_phase`, N phase frames, order from the stereo geometry).
"""

from __future__ import annotations

import importlib
import json
import logging
import threading
from collections import OrderedDict
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:  # pragma: no cover
    from scanner.patterns import Sequence

from scanner.codecs.base import (
    FLAG_ORDER,
    Codec,
    DecodePlanLike,
    Fail,
    check_frame,
    check_frame_list,
    reference_timestamp,
)
from scanner.errors import CaptureFormatError, ParameterError

__all__ = [
    "CODECS",
    "DEFAULT_CODING_TYPE",
    "ENTRY_POINT_GROUP",
    "FLAG_ORDER",
    "PLAN_CACHE_SIZE",
    "Codec",
    "DecodePlanLike",
    "Fail",
    "cached_plan",
    "check_frame",
    "check_frame_list",
    "clear_plan_cache",
    "codec_for",
    "codec_types",
    "reference_timestamp",
    "register_codec",
]

log = logging.getLogger("scanner.codecs")

#: the entry-point group third-party packages register their codecs in
ENTRY_POINT_GROUP = "sl_scanner.codecs"

#: the coding a sequence without ``coding.type`` uses
DEFAULT_CODING_TYPE = "phase-shift+gray"

#: built-in and run-time registered codecs: ``coding.type`` -> class or ``"module:Class"``
CODECS: dict[str, type[Codec] | str] = {
    DEFAULT_CODING_TYPE: "scanner.codecs.phase_gray:PhaseGrayCodec",
    "heterodyne": "scanner.codecs.heterodyne:HeterodyneCodec",
    "stereo-phase": "scanner.codecs.stereo_phase:StereoPhaseCodec",
}

_INSTANCES: dict[type[Codec], Codec] = {}

C = TypeVar("C", bound=type[Codec])


def register_codec(cls: C) -> C:
    """Register (or replace) the codec class ``cls`` under ``cls.type``; returns ``cls``."""
    if not (isinstance(cls, type) and issubclass(cls, Codec)):
        raise ParameterError(f"{cls!r} is not a scanner.codecs.Codec subclass")
    if not isinstance(cls.type, str) or not cls.type:
        raise ParameterError(f"codec {cls.__name__} has no coding type (set the class attribute 'type')")
    CODECS[cls.type] = cls
    log.debug("registered codec %s for coding.type %r", cls.__name__, cls.type)
    return cls


def _targets() -> dict[str, type[Codec] | str]:
    """Every known codec: entry points, then :data:`CODECS` (which wins on a clash)."""
    out: dict[str, type[Codec] | str] = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    out.update(CODECS)
    return out


def codec_types() -> list[str]:
    """The ``coding.type`` values a codec is known for (sorted)."""
    return sorted(_targets())


def _load(coding_type: str, target: str) -> type[Codec]:
    mod_name, _, attr = target.partition(":")
    try:
        cls = getattr(importlib.import_module(mod_name), attr)
    except (ImportError, AttributeError) as exc:
        raise CaptureFormatError(f"the codec for coding.type {coding_type!r} ({target}) cannot be "
                                 f"imported: {exc}") from exc
    if not (isinstance(cls, type) and issubclass(cls, Codec)):
        raise CaptureFormatError(f"{target} (coding.type {coding_type!r}) is not a Codec subclass")
    return cls


def codec_for(coding_type: str) -> Codec:
    """The codec for ``coding_type``; :class:`~scanner.errors.CaptureFormatError` naming the
    known types when there is none (or its module cannot be imported)."""
    cls: type[Codec] | str | None = CODECS.get(coding_type) if isinstance(coding_type, str) else None
    if cls is None:
        targets = _targets()  # entry points are read only for a type not registered here
        cls = targets.get(coding_type) if isinstance(coding_type, str) else None
        if cls is None:
            raise CaptureFormatError(f"coding.type {coding_type!r} is not supported "
                                     f"(known: {', '.join(sorted(targets))})")
    if isinstance(cls, str):
        cls = _load(coding_type, cls)
    inst = _INSTANCES.get(cls)
    if inst is None:
        inst = _INSTANCES[cls] = cls()
    return inst


_plan_cache: OrderedDict[str, Any] = OrderedDict()
_plan_lock = threading.Lock()
#: decode plans kept (one per sequence document)
PLAN_CACHE_SIZE = 16


def cached_plan(seq: Sequence) -> Any:
    """``seq.codec.plan(seq)`` once per sequence document (keyed by its coding type and canonical
    JSON), then the same plan; the :data:`PLAN_CACHE_SIZE` most recent are kept.  Thread-safe;
    plans are immutable, so every reconstructor of that sequence shares one."""
    key = json.dumps(seq.doc, sort_keys=True, separators=(",", ":"))
    with _plan_lock:
        hit = _plan_cache.get(key)
        if hit is not None:
            _plan_cache.move_to_end(key)
            return hit
    plan = seq.codec.plan(seq)
    with _plan_lock:
        _plan_cache[key] = plan
        while len(_plan_cache) > PLAN_CACHE_SIZE:
            _plan_cache.popitem(last=False)
    return plan


def clear_plan_cache() -> None:
    """Forget every cached decode plan (tests; a codec re-registered under the same type)."""
    with _plan_lock:
        _plan_cache.clear()
