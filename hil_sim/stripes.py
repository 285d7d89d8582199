"""Cheap, exact frame sources for driver work (not the renderer): the ``stripes`` test artefact.

``StripeSource`` maps projector columns straight onto camera columns (a fronto-parallel
"wall" with a per-camera shift), scales to 10-bit DN and optionally adds seeded noise.  With
``noise=0`` a capture is a pure function of the projected patterns, so a capture taken through
faults can be compared bit for bit with a clean one.  The device tests and ``bench/bench_scan.py``
use it to measure the driver, protocols and links without rendering.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from hil_sim.rig import default_rig
from scanner.calib import StereoCalibration

__all__ = ["StripeSource", "open_test_sim", "small_rig"]


def small_rig(scale: int = 4, serial: str = "SIM00001") -> StereoCalibration:
    """The default rig with cameras shrunk by ``scale`` (projector unchanged)."""
    r = default_rig(serial=serial)
    S = np.diag([1 / scale, 1 / scale, 1.0])
    return replace(
        r, image_width=r.image_width // scale, image_height=r.image_height // scale, K1=S @ r.K1, K2=S @ r.K2
    )


class StripeSource:
    def __init__(
        self,
        width: int,
        height: int,
        *,
        shift_px: tuple[int, int] = (3, -5),
        noise: float = 0.0,
        seed: int = 1,
    ) -> None:
        self.width, self.height = width, height
        self.shift = shift_px
        self.noise = noise
        self.seed = seed
        self.calls = 0

    def render(self, img8: np.ndarray, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        self.calls += 1
        _ph, pw = img8.shape
        prof = img8[0].astype(np.float64)
        out = []
        for cam, sh in enumerate(self.shift):
            cols = np.clip((np.arange(self.width) * pw // self.width + sh), 0, pw - 1)
            row = 40.0 + prof[cols] / 255.0 * 800.0
            img = np.broadcast_to(row, (self.height, self.width)).copy()
            if self.noise > 0:
                rng = np.random.default_rng([self.seed, frame_index, cam])
                img += rng.normal(0, 3.0 * self.noise, img.shape)
            out.append(np.clip(np.rint(img), 0, 1023).astype(np.uint16))
        return out[0], out[1]


def open_test_sim(query: str = "", *, noise: float = 0.0, scale: int = 4, **kw: Any) -> Any:
    """scanner.open('sim://?...') with the placeholder source and a small rig."""
    import scanner

    rig = small_rig(scale)
    src = StripeSource(rig.image_width, rig.image_height, noise=noise)
    return scanner.open(
        f"sim://?scene=testcard{'&' + query if query else ''}", frame_source=src, rig=rig, **kw
    )


# -- a fake OAK module: depthai-like output queues fed by the simulated projector's triggers --
