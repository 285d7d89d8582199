"""The worked example of docs/extending.md: a whole backend in one module.

``mem://?name=NAME`` serves captures that a program put in memory (``MEMORY[NAME]``), like
librealsense's ``software_device``: frames injected from outside run through the normal stack
(registry, ``Scanner`` lifecycle, reconstruction).  It declares one optional capability
(exposure) to show how capabilities are declared.  Registered by the tests with
``register_backend("mem", "tests.example_backend:open_mem_scanner")``; a package would add
``mem = "mypkg.mem:open_mem_scanner"`` under ``[project.entry-points."sl_scanner.backends"]``.
"""

from __future__ import annotations

from typing import Any

from scanner.calib import StereoCalibration
from scanner.capabilities import ExposureControl
from scanner.capture import Capture
from scanner.device import DeviceInfo, Scanner
from scanner.errors import DeviceNotFoundError, ParameterError
from scanner.patterns import Sequence

#: name -> capture that mem://?name=NAME serves
MEMORY: dict[str, Capture] = {}


class MemScanner(Scanner, ExposureControl):
    """Serves ``MEMORY[name]`` on every capture."""

    backend = "mem"

    def __init__(self, url: str, name: str, *, timeout_s: float = 5.0) -> None:
        super().__init__(url, timeout_s=timeout_s)
        if name not in MEMORY:
            raise DeviceNotFoundError(f"{url}: no capture named {name!r} in memory")
        self.name = name
        self._exposure_us = 4000

    @property
    def exposure_us(self) -> int:
        return self._exposure_us

    @exposure_us.setter
    def exposure_us(self, us: int) -> None:
        if not 10 <= int(us) <= 100_000:
            raise ParameterError(f"exposure {us} us is outside 10..100000 us")
        self._exposure_us = int(us)

    def _info(self) -> DeviceInfo:
        return DeviceInfo(self.url, self.backend, serial=f"MEM-{self.name}")

    def _calibration(self) -> StereoCalibration:
        calib = MEMORY[self.name].calibration
        assert calib is not None
        return calib

    def _sequence(self) -> Sequence:
        return MEMORY[self.name].sequence

    def _capture(self, *, timeout_s: float) -> Capture:
        return MEMORY[self.name]


def open_mem_scanner(url: str, parsed: Any, **kwargs: Any) -> MemScanner:
    """Registry opener: ``mem://?name=NAME``."""
    parsed.check_keys({"name"})
    return MemScanner(url, parsed.params.get("name", "default"), **kwargs)


def list_units() -> list[dict[str, Any]]:
    """What ``scanner devices`` lists: one unit per capture in memory."""
    return [{"url": f"mem://?name={n}", "serial": f"MEM-{n}"} for n in sorted(MEMORY)]
