"""Artefact stages: who puts the sphere, the ball bar and the plane in front of the unit.

A stage places an artefact at a distance (mm, along the left camera's optical axis) and says
where it is (approximately on hardware, exactly in the simulator) and what its calibrated
sizes are.  The orchestrator then scans it through the same :class:`~scanner.device.Scanner`.

* :class:`SceneStage` - a unit that switches scenes itself (the ``sim://`` simulator's
  ``set_scene`` / ``scene_geometry``): the geometry is the scene's exact one, the calibrated
  sizes are its true sizes.  Nothing here imports the simulator.
* :class:`OperatorStage` - hardware: asks the operator (a callback) to place the artefact and
  takes the calibrated sizes from the ``[artefacts]`` section of the limits file (artefact
  certificate); the position is nominal (on the optical axis at the distance).
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.capabilities import SceneControl
from scanner.errors import ParameterError, ScannerError

__all__ = [
    "Artefact",
    "ArtefactStage",
    "OperatorStage",
    "SceneStage",
    "convert_scene_geometry",
    "default_stage",
]

log = logging.getLogger("scanner.selftest.stage")

ARTEFACTS = ("sphere", "ball_bar", "plane")

#: the simulator's artefacts: a finite plane artefact (200 x 150 mm, inside the projected field
#: at 300 mm), like the physical one, rather than the scene's default wall filling the view
DEFAULT_SCENE_PARAMS: dict[str, dict[str, Any]] = {"plane": {"width_mm": 200.0, "height_mm": 150.0}}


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


class SceneStage(ArtefactStage):
    """A unit that can put any artefact in front of itself: a simulator (``sim://``).

    The backend declares :class:`~scanner.capabilities.SceneControl`:
    ``set_scene(kind, distance_mm, **params)`` (called between scans; the
    unit keeps its faults, optical defects, counters and calibration) and ``scene_geometry()``
    (the exact geometry of the scene now in front of it, in the key convention of
    ``hil_sim.scenes``), so the calibrated sizes are the scene's true ones.  ``scene_params``:
    per artefact kind, the scene's own parameters (default: a finite 200 x 150 mm plane).
    """

    def __init__(self, scene_params: dict[str, dict[str, Any]] | None = None) -> None:
        self.scene_params = DEFAULT_SCENE_PARAMS if scene_params is None else scene_params

    @staticmethod
    def supports(scanner: Any) -> bool:
        """True when ``scanner`` can switch scenes and report their geometry (it declares
        :class:`~scanner.capabilities.SceneControl`)."""
        return isinstance(scanner, SceneControl)

    def place(self, scanner: Any, kind: str, distance_mm: float) -> tuple[Any, Artefact]:
        if not self.supports(scanner):
            raise ScannerError(f"{scanner.url}: the unit cannot switch scenes "
                               "(needs set_scene() and scene_geometry())", code="unsupported")
        params = dict(self.scene_params.get(kind, {}))
        scanner.set_scene(kind, float(distance_mm), **params)
        geo = convert_scene_geometry(kind, scanner.scene_geometry())
        return scanner, Artefact(kind, distance_mm, geo, exact=True, extra={"scene_params": params})


def default_stage(scanner: Any, artefacts: dict[str, Any],
                  prompt: Callable[[str], None] | None = None) -> ArtefactStage:
    """:class:`SceneStage` for units that switch scenes themselves (the simulator), else
    :class:`OperatorStage`."""
    if SceneStage.supports(scanner):
        return SceneStage()
    return OperatorStage(artefacts, prompt)
