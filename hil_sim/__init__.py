"""Hardware-in-the-loop simulator: scenes, renderer, sensor model and the simulated unit.

Import the parts you need (``hil_sim.render``, ``hil_sim.scenes``, ``hil_sim.sensor``,
``hil_sim.rig``); they are not imported here so that ``import hil_sim`` stays cheap.
"""

from __future__ import annotations

__all__ = ["render", "rig", "scenes", "sensor"]
