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
import logging
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.errors import ParameterError, ScannerError

__all__ = ["Artefact", "ArtefactStage", "OperatorStage", "SimStage", "default_stage"]

log = logging.getLogger("scanner.selftest.stage")

ARTEFACTS = ("sphere", "ball_bar", "plane")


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

    ``opener(url)`` opens a scanner (default :func:`scanner.open`); used only when the running
    simulator cannot switch scenes itself.
    """

    def __init__(self, scene_params: dict[str, dict[str, Any]] | None = None,
                 opener: Callable[[str], Any] | None = None) -> None:
        self.scene_params = scene_params or {}
        self.opener = opener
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
        setter = getattr(scanner, "set_scene", None)
        if callable(setter):
            setter(kind, distance_mm=float(distance_mm), **params)
            getter = getattr(scanner, "scene_geometry", None)
            geo = (convert_scene_geometry(kind, getter()) if callable(getter)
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
