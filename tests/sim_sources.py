"""Placeholder frame sources for device tests (not the renderer): cheap and exact.

``StripeSource`` maps projector columns straight onto camera columns (a fronto-parallel
"wall" with a per-camera shift), scales to 10-bit DN and optionally adds seeded noise.  With
``noise=0`` a capture is a pure function of the projected patterns, so a capture taken through
faults can be compared bit for bit with a clean one.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from hil_sim.rig import default_rig
from scanner.calib import StereoCalibration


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


def open_test_sim(query: str = "", *, noise: float = 0.0, scale: int = 4, **kw):
    """scanner.open('sim://?...') with the placeholder source and a small rig."""
    import scanner

    rig = small_rig(scale)
    src = StripeSource(rig.image_width, rig.image_height, noise=noise)
    return scanner.open(
        f"sim://?scene=testcard{'&' + query if query else ''}", frame_source=src, rig=rig, **kw
    )


# -- a fake OAK module: depthai-like output queues fed by the simulated projector's triggers --
class FakeImgFrame:
    """The three ImgFrame getters the OAK host code uses."""

    def __init__(self, seq: int, t_us: int, img: np.ndarray) -> None:
        import datetime

        self._seq, self._img = seq, img
        self._ts = datetime.timedelta(microseconds=t_us)

    def getSequenceNum(self) -> int:
        return self._seq

    def getTimestampDevice(self):
        return self._ts

    def getFrame(self) -> np.ndarray:
        return self._img


class FakeQueue:
    def __init__(self) -> None:
        import collections

        self.q = collections.deque()

    def tryGet(self):
        return self.q.popleft() if self.q else None


class FakeOakSink:
    """Trigger sink standing in for two OV9282 in FSIN INPUT mode (GRAY8 frames)."""

    def __init__(self, source: StripeSource, projector_size: tuple[int, int]) -> None:
        self.source = source
        self.queues = (FakeQueue(), FakeQueue())
        self.psize = projector_size
        self.seq = [0, 0]
        self.blind = False

    def trigger(self, tag, profile, exposure_us, current_ma, t_us, mask) -> None:
        if self.blind:
            return
        pw, ph = self.psize
        prof = profile if profile is not None else np.zeros(pw, np.uint8)
        left, right = self.source.render(np.broadcast_to(prof, (ph, pw)), self.seq[0])
        for cam, img in enumerate((left, right)):
            jitter = 25 if cam else -10  # the two sensors' timestamps differ by a few us
            self.queues[cam].q.append(FakeImgFrame(self.seq[cam], t_us + jitter, (img >> 2).astype(np.uint8)))
            self.seq[cam] += 1

    def sequence_end(self, t_us) -> None:
        pass


def open_fake_oak(query: str = ""):
    """scanner.open('oak://...') on the fake module + the simulated projector firmware on a pty.

    Returns (scanner, sink, pty_firmware); close the pty after the scanner."""
    import scanner
    from hil_sim.firmware import ProjectorFirmware, PtyFirmware

    rig = small_rig()
    sink = FakeOakSink(StripeSource(rig.image_width, rig.image_height), (1280, 800))
    fw = ProjectorFirmware(serial="OAKPROJ1", sink=sink)
    pf = PtyFirmware(fw)
    s = scanner.open(
        f"oak://?mxid=FAKE01&projector={pf.path}{'&' + query if query else ''}",
        queues=sink.queues,
        calibration=rig,
    )
    return s, sink, pf


def open_usb_on_sim(query: str = ""):
    """The real ``usb://`` opener (find by serial, projector port from the URL) driving a
    simulated unit: returns (scanner, unit); close the unit after the scanner."""
    import scanner
    from hil_sim.device import SimUnit

    rig = small_rig(serial="USBSIM01")
    unit = SimUnit(source=StripeSource(rig.image_width, rig.image_height), rig=rig, serial="USBSIM01",
                   image_size=(rig.image_width, rig.image_height))
    url = f"usb://?serial=USBSIM01&projector={unit.pty.path}{'&' + query if query else ''}"
    return scanner.open(url, usb_backend=unit.backend), unit
