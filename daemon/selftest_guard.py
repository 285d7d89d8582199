"""Run the self-test hook so that it leaves the unit as it found it.

A factory self-test moves artefacts in front of the unit (``SceneControl``), changes exposure
and laser current; through the daemon it runs between the scans of the daemon's clients, so
everything it may change is saved before and put back after, whatever the outcome.  While it
runs the daemon's state is ``selftest``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from daemon.runtime import Runtime, State
from scanner.capabilities import ExposureControl, LaserControl, SceneRestore

__all__ = ["run_selftest_guarded"]

log = logging.getLogger("scanner.daemon")


def run_selftest_guarded(runtime: Runtime, hook: Callable[[Any, dict[str, Any]], Any], scanner: Any,
                         args: dict[str, Any]) -> Any:
    """``hook(scanner, args)`` with the unit's scene, exposure (us) and laser current (mA) restored."""
    saved: list[tuple[str, Callable[[], None]]] = []
    if isinstance(scanner, SceneRestore):
        snap = scanner.scene_snapshot()
        saved.append(("scene", lambda: scanner.restore_scene(snap)))
    if isinstance(scanner, ExposureControl):
        exposure = scanner.exposure_us

        def put_exposure() -> None:
            if scanner.exposure_us != exposure:
                scanner.exposure_us = exposure
        saved.append(("exposure", put_exposure))
    if isinstance(scanner, LaserControl):
        current = scanner.laser_current_ma

        def put_laser() -> None:
            if scanner.laser_current_ma != current:
                scanner.laser_current_ma = current
        saved.append(("laser current", put_laser))
    runtime.set_state(State.SELFTEST, "factory self-test")
    try:
        return hook(scanner, args)
    finally:
        for what, put_back in saved:
            try:
                put_back()
            except Exception as exc:  # the unit may have gone: the next open starts afresh anyway
                log.error("self-test: cannot restore the unit's %s: %s", what, exc)
        runtime.set_state(State.IDLE, "self-test done")
