"""Optional device capabilities, declared by the backends that have them.

A :class:`~scanner.device.Scanner` offers the common role (capture, scan, calibration,
status).  Features that only some units have are small abstract classes that a backend
*inherits* to declare them; callers test with ``isinstance`` (nominal, so no property is
evaluated and no device I/O happens by asking), never with ``getattr`` probing::

    from scanner.capabilities import ExposureControl
    if isinstance(dev, ExposureControl):
        dev.exposure_us = 2500

=======================  ==========================================  =========================
capability               what it offers                              backends
=======================  ==========================================  =========================
:class:`ExposureControl` ``exposure_us`` (get/set, us)               usb, oak, sim
:class:`LaserControl`    ``laser_current_ma`` (get/set), limits      usb, oak, sim
:class:`SensorIdentity`  ``sensor_identity()``: bit depth, model ...  usb, sim
:class:`SceneControl`    ``set_scene()``, ``scene_geometry()``        sim (factory stage)
:class:`InterlockTest`   ``interlock_test(timeout_s)``               sim (or a fixture)
:class:`GuidedOperator`  ``calibration_operator()``: who follows     sim (a simulated person)
                         the guided-capture hints
:class:`GroundTruth`     ``true_points()``: the true surface point     sim (renderer scenes)
                         behind each left pixel (mm)
=======================  ==========================================  =========================

:func:`capabilities` lists the names a unit declares (``scanner devices``, the daemon's
``status``, the viewer).
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

__all__ = [
    "CAPABILITIES",
    "ExposureControl",
    "GroundTruth",
    "GuidedOperator",
    "InterlockTest",
    "LaserControl",
    "SceneControl",
    "SceneRestore",
    "SensorIdentity",
    "SensorInfo",
    "capabilities",
]


class ExposureControl(abc.ABC):
    """Camera exposure (and projector on-time per frame) of the next scans."""

    @property
    @abc.abstractmethod
    def exposure_us(self) -> int:
        """Exposure of the next scans (us); the setter validates (ParameterError)."""

    @exposure_us.setter
    @abc.abstractmethod
    def exposure_us(self, us: int) -> None: ...


class LaserControl(abc.ABC):
    """Laser drive current of the next scans; the projector firmware enforces its limits."""

    @property
    @abc.abstractmethod
    def laser_current_ma(self) -> int:
        """Laser current (mA); the setter validates (ParameterError)."""

    @laser_current_ma.setter
    @abc.abstractmethod
    def laser_current_ma(self, ma: int) -> None: ...


@dataclass(frozen=True)
class SensorInfo:
    """What the sensor electronics say about themselves (raw identity, not the calibration)."""

    bit_depth: int
    width: int
    height: int
    model: str = ""
    serial: str = ""
    firmware: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class SensorIdentity(abc.ABC):
    """The raw sensor identity (bit depth of the pixel values, size, model)."""

    @abc.abstractmethod
    def sensor_identity(self) -> SensorInfo: ...


class SceneControl(abc.ABC):
    """A unit whose scene can be changed between scans (the simulator's factory stage)."""

    @abc.abstractmethod
    def set_scene(self, scene: str, distance_mm: float | None = None, **params: Any) -> None:
        """Put ``scene`` at ``distance_mm`` (mm) in front of the unit; call between scans."""

    @abc.abstractmethod
    def scene_geometry(self) -> dict[str, Any]:
        """Exact geometry of the scene in view (mm, left camera frame)."""


class SceneRestore(abc.ABC):
    """A unit whose current scene can be saved and put back (so a self-test leaves it as found)."""

    @abc.abstractmethod
    def scene_snapshot(self) -> object:
        """An opaque token for the scene in view now."""

    @abc.abstractmethod
    def restore_scene(self, snapshot: object) -> None:
        """Put back the scene of ``snapshot`` (from :meth:`scene_snapshot` of this unit)."""


class InterlockTest(abc.ABC):
    """The factory interlock / laser cut-off test."""

    @abc.abstractmethod
    def interlock_test(self, timeout_s: float = 0.5) -> dict[str, Any]:
        """Open the interlock with the laser on and time the cut-off.

        Returns at least ``cutoff_ms`` (float or None when it never tripped),
        ``interlock_seen_open`` (bool) and ``method`` (str)."""


class GuidedOperator(abc.ABC):
    """A unit that comes with someone who follows the guided calibration's hints.

    On hardware a person reads the printed hints; the simulator's hand-held board scene has a
    simulated person instead (``calibration_operator()`` returns its ``follow(guidance)``)."""

    @abc.abstractmethod
    def calibration_operator(self) -> Callable[[object], None] | None:
        """The callable the guided capture hands its hints to, or None when nobody follows them."""


class GroundTruth(abc.ABC):
    """A unit that knows the true scene (the simulator): what an error colouring compares with."""

    @abc.abstractmethod
    def true_points(self, reference_frame: float | None = None) -> Any:
        """The true surface point behind each left-camera pixel of the scene in view now:
        float32 (H, W, 3), mm, left camera optical frame, NaN where no surface is hit; None
        when the scene in view has no ground truth (e.g. an image-based frame source).  Call
        it between captures (the scene may move).  A moving subject's truth is at fractional
        frame index ``reference_frame`` of the last sequence (the instant a cloud states,
        docs/reconstruction.md "Which instant a cloud represents"; None: the sequence's middle)."""


#: capability name -> class (the names ``capabilities()`` reports)
CAPABILITIES: dict[str, type] = {
    "exposure": ExposureControl,
    "laser": LaserControl,
    "sensor_identity": SensorIdentity,
    "scene_control": SceneControl,
    "scene_restore": SceneRestore,
    "interlock_test": InterlockTest,
    "guided_operator": GuidedOperator,
    "ground_truth": GroundTruth,
}


def capabilities(device: object) -> list[str]:
    """Names of the optional capabilities ``device`` declares (sorted)."""
    return sorted(name for name, cls in CAPABILITIES.items() if isinstance(device, cls))
