"""OAK backend, host side only (no device): calibration conversion and frame pairing."""

from __future__ import annotations

import numpy as np
import pytest

from hil_sim.rig import default_rig
from scanner.backends.oak import FramePairer, OakFrame, calibration_from_handler, handler_from_calibration
from scanner.errors import CalibrationError

dai = pytest.importorskip("depthai")


def test_calibration_round_trip_through_handler_json() -> None:
    rig = default_rig()
    h = handler_from_calibration(rig)
    h2 = dai.CalibrationHandler.fromJson(h.eepromToJson())  # what the device EEPROM holds
    # depthai keeps translations in centimetres
    E = np.array(h2.getCameraExtrinsics(dai.CameraBoardSocket.CAM_B, dai.CameraBoardSocket.CAM_C))
    assert np.allclose(E[:3, 3] * 10.0, rig.T, atol=1e-4)
    c = calibration_from_handler(h2, size=(1280, 800), serial="MX1")
    assert np.allclose(c.K1, rig.K1, rtol=1e-6) and np.allclose(c.K2, rig.K2, rtol=1e-6)
    assert c.D1.size == 14 and np.allclose(c.D1[:5], rig.D1, atol=1e-7) and not c.D1[5:].any()
    assert np.allclose(c.R, rig.R, atol=1e-6) and np.allclose(c.T, rig.T, atol=1e-4)
    assert abs(c.baseline_mm - rig.baseline_mm) < 1e-3 and c.metadata["device_serial"] == "MX1"


def test_intrinsics_scale_with_requested_size() -> None:
    c = calibration_from_handler(handler_from_calibration(default_rig()), size=(640, 400))
    assert c.image_width == 640 and np.isclose(c.K1[0, 0], default_rig().K1[0, 0] / 2, rtol=1e-6)


def test_handler_without_stereo_pair_is_a_calibration_error() -> None:
    with pytest.raises(CalibrationError):
        calibration_from_handler(dai.CalibrationHandler())


def _f(cam: int, t: int) -> OakFrame:
    return OakFrame(cam, 0, t, np.zeros((2, 2), np.uint8))


def test_pairer_matches_by_timestamp_and_drops_orphans() -> None:
    p = FramePairer(tolerance_us=4000)
    out = []
    # right frame of trigger 2 lost; small jitter between sensors
    for f in [_f(0, 0), _f(1, 30), _f(0, 8333), _f(1, 8350), _f(0, 16666), _f(0, 25000), _f(1, 25010)]:
        pair = p.feed(f)
        if pair:
            out.append(pair)
    assert [(a.timestamp_us, b.timestamp_us) for a, b in out] == [(0, 30), (8333, 8350), (25000, 25010)]
    assert all(a.camera == 0 and b.camera == 1 for a, b in out)
    assert p.unpaired == 1
