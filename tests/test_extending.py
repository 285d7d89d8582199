"""docs/extending.md's worked examples, run: a backend in one module (tests/example_backend.py),
registered like a third party's, serves a capture through the normal stack."""

from __future__ import annotations

import numpy as np
import pytest

import scanner
from hil_sim.stripes import small_rig
from scanner.capabilities import ExposureControl, capabilities
from scanner.errors import DeviceNotFoundError, ParameterError
from scanner.registry import BACKENDS, register_backend
from tests import example_backend
from tests.synth import render_sphere_scene


@pytest.fixture
def mem_backend():
    register_backend("mem", "tests.example_backend:open_mem_scanner")
    yield example_backend.MEMORY
    BACKENDS.pop("mem", None)
    example_backend.MEMORY.clear()


def test_example_backend_scans_through_the_normal_stack(mem_backend) -> None:
    from scanner.capture import Capture
    from scanner.commands.devices import list_devices
    from scanner.patterns import PatternSet

    rig = small_rig()
    seq = PatternSet().sequence()
    sr = render_sphere_scene(rig, seq, seed=3)
    mem_backend["sphere"] = Capture(seq, sr.left, sr.right, rig, 10, {})
    with scanner.open("mem://?name=sphere") as dev:
        assert capabilities(dev) == ["exposure"] and isinstance(dev, ExposureControl)
        with pytest.raises(ParameterError, match="exposure"):
            dev.exposure_us = 5
        r = dev.scan()
        assert r.scan_id == 1 and r.cloud is not None and len(r.cloud) > 1000
        assert np.all(np.isfinite(r.cloud.points))
    assert {"backend": "mem", "url": "mem://?name=sphere", "serial": "MEM-sphere"} in list_devices()["units"]
    with pytest.raises(DeviceNotFoundError, match="no capture named 'other'"):
        scanner.open("mem://?name=other")
