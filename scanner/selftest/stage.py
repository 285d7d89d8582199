"""Artefact stages: who puts the sphere, the ball bar and the plane in front of the unit.

A stage places an artefact at a distance (mm, along the left camera's optical axis) and says
where it is (approximately on hardware, exactly in the simulator) and what its calibrated
sizes are.  The orchestrator then scans it through the same :class:`~scanner.device.Scanner`.

* :class:`SimStage` - the ``sim://`` simulator: the scene is switched on the running simulated
  unit (``scanner.set_scene``) when the backend offers it, otherwise the unit is reopened with
  ``scene=...&distance=...`` in its URL (all other URL options, faults included, kept).  The
  geometry is the simulator scene's exact one (``hil_sim.scenes``), the calibrated sizes are
  its true sizes.
* :class:`OperatorStage` - hardware: asks the operator (a callback) to place the artefact and
  takes the calibrated sizes from the ``[artefacts]`` section of the limits file (artefact
  certificate); the position is nominal (on the optical axis at the distance).
"""

from __future__ import annotations

import abc
import contextlib
import logging
import threading
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from scanner.errors import ParameterError, ScannerError

__all__ = [
    "Artefact",
    "ArtefactStage",
    "OperatorStage",
    "ProjectorDefect",
    "SimInterlockFixture",
    "SimSource",
    "SimStage",
    "convert_scene_geometry",
    "default_stage",
    "sim_geometry",
    "sim_source_factory",
    "switch_sim_scene",
]

log = logging.getLogger("scanner.selftest.stage")

ARTEFACTS = ("sphere", "ball_bar", "plane")

#: the simulator's artefacts: a finite plane artefact (200 x 150 mm, inside the projected field
#: at 300 mm), like the physical one, rather than the scene's default wall filling the view
DEFAULT_SIM_SCENE_PARAMS: dict[str, dict[str, Any]] = {"plane": {"width_mm": 200.0, "height_mm": 150.0}}


@dataclass
class Artefact:
    """An artefact as placed: ``kind``, ``distance_mm``, ``geometry`` (JSON-able, mm, left camera
    frame) and ``exact`` (True when the geometry is known exactly, as in the simulator).

    geometry keys: sphere ``center_mm``, ``diameter_mm``; ball bar ``centers_mm`` (2 x 3),
    ``diameter_mm``, ``center_distance_mm``; plane ``normal``, ``offset_mm`` (``normal . p =
    offset``), ``center_mm``, ``size_mm``.
    """

    kind: str
    distance_mm: float
    geometry: dict[str, Any]
    exact: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "distance_mm": float(self.distance_mm), "exact": self.exact,
                "geometry": self.geometry}


class ArtefactStage(abc.ABC):
    """Places artefacts; :meth:`place` returns the scanner to scan with and the artefact."""

    @abc.abstractmethod
    def place(self, scanner: Any, kind: str, distance_mm: float) -> tuple[Any, Artefact]: ...

    def release(self, scanner: Any) -> None:
        """Called with each scanner :meth:`place` returned, once the run is done with it."""

    def close(self) -> None:
        """End of the run: put everything back."""


def _nominal(kind: str, distance_mm: float, artefacts: dict[str, Any]) -> dict[str, Any]:
    a = artefacts.get(kind, {})
    z = float(distance_mm)
    if kind == "sphere":
        d = float(a.get("diameter_mm", 25.4))
        return {"center_mm": [0.0, 0.0, z + d / 2], "diameter_mm": d}
    if kind == "ball_bar":
        d = float(a.get("diameter_mm", 25.4))
        L = float(a.get("center_distance_mm", 120.0))
        return {"centers_mm": [[-L / 2, 0.0, z + d / 2], [L / 2, 0.0, z + d / 2]], "diameter_mm": d,
                "center_distance_mm": L}
    if kind == "plane":
        return {"normal": [0.0, 0.0, 1.0], "offset_mm": z, "center_mm": [0.0, 0.0, z],
                "size_mm": [float(a.get("width_mm", 200.0)), float(a.get("height_mm", 150.0))]}
    raise ParameterError(f"unknown artefact {kind!r} (known: {', '.join(ARTEFACTS)})")


class OperatorStage(ArtefactStage):
    """Hardware: ``prompt(message)`` must return once the operator has placed the artefact."""

    def __init__(self, artefacts: dict[str, Any], prompt: Callable[[str], None] | None = None) -> None:
        self.artefacts = artefacts
        self.prompt = prompt or (lambda msg: input(f"{msg} - press Enter when done "))

    def place(self, scanner: Any, kind: str, distance_mm: float) -> tuple[Any, Artefact]:
        geo = _nominal(kind, distance_mm, self.artefacts)
        msg = f"place the {kind.replace('_', ' ')} centred in front of the unit at {distance_mm:g} mm"
        try:
            self.prompt(msg)
        except EOFError as exc:
            raise ScannerError(f"nobody to {msg} (no operator input)", code="artefact") from exc
        return scanner, Artefact(kind, distance_mm, geo, exact=False)


def convert_scene_geometry(kind: str, g: dict[str, Any]) -> dict[str, Any]:
    """A simulator scene's ``geometry`` dict (hil_sim.scenes) in the stage's key convention."""
    try:
        if kind == "sphere":
            return {"center_mm": [float(v) for v in g["center_mm"]], "diameter_mm": float(g["diameter_mm"])}
        if kind == "ball_bar":
            c = np.asarray(g["centers_mm"], np.float64).reshape(2, 3)
            return {"centers_mm": c.tolist(), "diameter_mm": float(g["diameter_mm"]),
                    "center_distance_mm": float(np.linalg.norm(c[1] - c[0]))}
        if kind == "plane":
            return {"normal": [float(v) for v in g["normal"]], "offset_mm": float(g["offset_mm"]),
                    "center_mm": [float(v) for v in g["center_mm"]],
                    "size_mm": [float(v) for v in g.get("size_mm", [0.0, 0.0])]}
    except (KeyError, TypeError, ValueError) as exc:
        raise ParameterError(f"simulator {kind} geometry lacks {exc}: {g!r}") from exc
    raise ParameterError(f"unknown artefact {kind!r} (known: {', '.join(ARTEFACTS)})")


def sim_geometry(kind: str, distance_mm: float, seed: int = 1, **params: Any) -> dict[str, Any]:
    """Exact geometry of the simulator's artefact scene (built with ``hil_sim.scenes``)."""
    from hil_sim.scenes import make_scene

    return convert_scene_geometry(kind, make_scene(kind, float(distance_mm), seed, **params).geometry)


def _with_params(url: str, **updates: Any) -> str:
    scheme, rest = url.split("://", 1)
    location, _, query = rest.partition("?")
    params = dict(urllib.parse.parse_qsl(query, keep_blank_values=True))
    params.update({k: str(v) for k, v in updates.items()})
    return f"{scheme}://{location}?{urllib.parse.urlencode(params, safe=':,')}"


class SimStage(ArtefactStage):
    """The simulator's stage (``sim://`` URLs); ``scene_params`` per artefact kind (e.g. radii).

    The running unit's scene is switched through its public ``set_scene`` (or, with a
    ``source_factory`` - tests building their own frame sources - through the unit's
    ``sim.set_source``; see :func:`switch_sim_scene`); a backend without either is reopened
    with ``opener(url)`` (default :func:`scanner.open`) and the artefact's scene in its URL.
    Optical defects belong in the unit's URL (``defocus=``, ``dead_stripe=``): they stay with
    the unit whatever scene is in front of it.
    """

    def __init__(self, scene_params: dict[str, dict[str, Any]] | None = None,
                 opener: Callable[[str], Any] | None = None,
                 source_factory: Callable[..., Any] | None = None) -> None:
        self.scene_params = DEFAULT_SIM_SCENE_PARAMS if scene_params is None else scene_params
        self.opener = opener
        self.source_factory = source_factory
        self._opened: list[Any] = []

    def _seed(self, scanner: Any) -> int:
        url = getattr(scanner, "url", "") or ""
        q = dict(urllib.parse.parse_qsl(url.partition("?")[2]))
        try:
            return int(q.get("seed", 1))
        except ValueError:
            return 1

    def place(self, scanner: Any, kind: str, distance_mm: float) -> tuple[Any, Artefact]:
        params = dict(self.scene_params.get(kind, {}))
        seed = self._seed(scanner)
        if switch_sim_scene(scanner, kind, distance_mm, source_factory=self.source_factory, **params):
            getter = getattr(scanner, "scene_geometry", None)
            geo = (convert_scene_geometry(kind, getter()) if callable(getter) and self.source_factory is None
                   else sim_geometry(kind, distance_mm, seed, **params))
            return scanner, Artefact(kind, distance_mm, geo, exact=True, extra={"scene_params": params})
        geo = sim_geometry(kind, distance_mm, seed, **params)
        url = _with_params(scanner.url, scene=kind, distance=f"{float(distance_mm):g}",
                           **{k: v for k, v in params.items()})
        if self.opener is None:
            import scanner as scanner_pkg

            opener: Callable[[str], Any] = scanner_pkg.open
        else:
            opener = self.opener
        log.info("reopening the simulator as %s", url)
        sc = opener(url)
        self._opened.append(sc)
        return sc, Artefact(kind, distance_mm, geo, exact=True, extra={"scene_params": params, "url": url})

    def release(self, scanner: Any) -> None:
        if scanner in self._opened:
            self._opened.remove(scanner)
            scanner.close()

    def close(self) -> None:
        while self._opened:
            self._opened.pop().close()


def default_stage(scanner: Any, artefacts: dict[str, Any],
                  prompt: Callable[[str], None] | None = None) -> ArtefactStage:
    """:class:`SimStage` for ``sim://`` units, else :class:`OperatorStage`."""
    url = str(getattr(scanner, "url", ""))
    if url.startswith("sim://") or callable(getattr(scanner, "set_scene", None)):
        return SimStage()
    return OperatorStage(artefacts, prompt)


# ----------------------------------------------------------------------------------------------
# simulator fixtures
# ----------------------------------------------------------------------------------------------
def switch_sim_scene(scanner: Any, kind: str, distance_mm: float, *,
                     source_factory: Callable[..., Any] | None = None, **params: Any) -> bool:
    """Point a running simulated unit's cameras at another scene (True if it could).

    Without ``source_factory`` this is the unit's public ``set_scene(kind, distance_mm,
    **params)`` (``hil_sim.device.SimScanner``: faults, optical defects, counters, uploaded
    patterns and the stored calibration stay).  With one, ``source_factory(scene=,
    distance_mm=, seed=, noise=, rig=, **params)`` builds the frame source and the unit's public
    ``sim.set_source`` installs it (tests injecting sources of their own).
    """
    if source_factory is None:
        setter = getattr(scanner, "set_scene", None)
        if not callable(setter):
            return False
        setter(kind, float(distance_mm), **params)
        return True
    sim = getattr(scanner, "sim", None)
    install = getattr(sim, "set_source", None)
    if not callable(install):
        return False
    src = source_factory(scene=kind, distance_mm=float(distance_mm), seed=int(getattr(sim, "seed", 1)),
                         noise=float(getattr(sim, "noise", 1.0)), rig=sim.rig, **params)
    install(src)
    return True


class SimInterlockFixture:
    """The factory fixture's interlock actuator, simulated: it opens the unit's cover.

    Opening sets the simulator's ``interlock_open`` (the cover is open).  A unit whose switch is
    stuck closed (``faults=interlock_stuck:1``) never reports it to its firmware; the simulated
    firmware models that itself (older simulators without the fault: the fixture does).
    The opening time is taken from the unit's device clock so the cut-off time is measured on
    the device's time base, not the (loaded) host's.
    """

    def __init__(self, scanner: Any) -> None:
        self.scanner = scanner
        self.sim = scanner.sim

    def stuck(self) -> bool:
        """True when the fixture must model a stuck switch itself (the simulator cannot)."""
        from dataclasses import fields

        modelled = "interlock_stuck" in {f.name for f in fields(self.sim.faults)}
        return not modelled and bool(getattr(self.sim.faults, "interlock_stuck", False))

    def run(self, timeout_s: float = 0.5, exposure_us: int = 4000, frames: int = 30) -> dict[str, Any]:
        from scanner.projector import protocol as proto

        sc = self.scanner
        if not proj_has_patterns(sc):
            sc.capture_flood()  # uploads the pattern slots
        proj = sc.projector
        limits = sc.projector_limits
        proj.events()  # drop old events
        st = proj.clear_faults()
        period = max(int(1e6 / 120), 2 * exposure_us + limits.min_off_us)
        n = max(1, min(frames, limits.max_on_time_us // exposure_us - 1))
        proj.configure_sequence(period, [proto.SeqFrame(0, exposure_us, 0xFE00 + i, 0) for i in range(n)])
        proj.set_laser_current(int(getattr(sc, "laser_current_ma", 600)))
        proj.arm()
        proj.start()
        st = proj.status()
        laser_was_on = bool(st.laser_enabled)
        t_open = int(self.sim.clock.now_us())
        stuck = self.stuck()
        if not stuck:
            self.sim.faults.interlock_open = True
        cut_us = None
        seen_open = False
        deadline = time_monotonic() + timeout_s
        try:
            while time_monotonic() < deadline and cut_us is None:
                for ev in proj.events():
                    if ev.kind == "fault" and "interlock_open" in ev.fields.get("names", []):
                        cut_us = int(ev.fields["device_time_us"])
                        seen_open = True
                if cut_us is None:
                    st = proj.status()
                    if not st.interlock_closed:
                        seen_open = True
                    if not st.laser_enabled and seen_open:
                        cut_us = int(st.device_time_us)
            st_after = proj.status()
        finally:
            self.sim.faults.interlock_open = False
            with contextlib.suppress(ScannerError):
                proj.disarm()
            proj.clear_faults()
        return {"laser_was_on": laser_was_on, "cut_off": cut_us is not None,
                "cutoff_ms": None if cut_us is None else max(0.0, (cut_us - t_open) / 1000.0),
                "interlock_seen_open": seen_open, "laser_enabled_after": bool(st_after.laser_enabled),
                "method": "simulated fixture opens the cover; cut-off timed on the device clock"}


def proj_has_patterns(scanner: Any) -> bool:
    """True when the driver has uploaded the scan's pattern slots on this connection."""
    return bool(getattr(scanner, "patterns_uploaded", False))


def time_monotonic() -> float:
    import time

    return time.monotonic()


class ProjectorDefect:
    """A defect of the projector itself: pixels that never light (``dead``: (row0, row1, col0,
    col1), projector pixels, end exclusive).  Applied to every image the projector shows."""

    def __init__(self, dead: tuple[int, int, int, int] | None = None) -> None:
        self.dead = dead

    def apply(self, img8: np.ndarray) -> np.ndarray:
        if self.dead is None:
            return img8
        r0, r1, c0, c1 = self.dead
        out = np.array(img8, copy=True)
        out[r0:r1, c0:c1] = 0
        return out


class SimSource:
    """The simulator's renderer as a sensor-board frame source, with optional defects.

    ``optics``: :class:`hil_sim.render.OpticsParams` fields (``defocus_scale`` > 1 defocuses the
    projector); ``projector``: a :class:`ProjectorDefect`; ``scene_params`` go to the scene
    (e.g. the plane artefact's ``width_mm``/``height_mm``).
    """

    _cache: ClassVar[dict[tuple[Any, ...], Any]] = {}
    _lock: ClassVar[threading.Lock] = threading.Lock()  # renderers are shared through the cache

    def __init__(self, *, scene: str, distance_mm: float, seed: int, noise: float, rig: Any,
                 optics: dict[str, Any] | None = None, projector: ProjectorDefect | None = None,
                 **scene_params: Any) -> None:
        from hil_sim.render import Renderer

        key = (scene, float(distance_mm), int(seed), float(noise), rig.calibration_id,
               tuple(sorted((optics or {}).items())), tuple(sorted(scene_params.items())))
        r = SimSource._cache.get(key)
        if r is None:
            r = Renderer(scene, rig=rig, seed=seed, noise=noise, optics=optics, distance_mm=distance_mm,
                         **scene_params)
            while len(SimSource._cache) >= 4:
                SimSource._cache.pop(next(iter(SimSource._cache)))
            SimSource._cache[key] = r
        self.renderer = r
        self.projector = projector

    def render(self, img8: np.ndarray, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        if self.projector is not None:
            img8 = self.projector.apply(img8)
        return self.renderer.render_projector_image(img8, frame_index)

    def render_exposed(self, img8: np.ndarray, frame_index: int,
                       exposure_us: int) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`render`, with the camera's integrated exposure (us) scaling the light as
        the ``sim://`` unit's own sources do (``hil_sim.device.REFERENCE_EXPOSURE_US`` = 1)."""
        from hil_sim.device import REFERENCE_EXPOSURE_US

        r = self.renderer
        scale = float(np.clip(r.optics.exposure_scale * exposure_us / REFERENCE_EXPOSURE_US, 0.01, 100.0))
        with SimSource._lock:
            old = r.exposure_scale
            r.exposure_scale = scale
            try:
                return self.render(img8, frame_index)
            finally:
                r.exposure_scale = old


def sim_source_factory(*, optics: dict[str, Any] | None = None, projector: ProjectorDefect | None = None,
                       scene_params: dict[str, dict[str, Any]] | None = None) -> Callable[..., Any]:
    """A ``source_factory`` for :func:`switch_sim_scene` / :class:`SimStage` with defects."""
    per_scene = scene_params or {}

    def make(*, scene: str, distance_mm: float, seed: int, noise: float, rig: Any, **params: Any) -> Any:
        prm = {**per_scene.get(scene, {}), **params}
        return SimSource(scene=scene, distance_mm=distance_mm, seed=seed, noise=noise, rig=rig,
                         optics=optics, projector=projector, **prm)

    return make
