"""Device fakes for the tests: the OAK sink, the USB driver on the simulator.

The cheap ``StripeSource`` / ``open_test_sim`` / ``small_rig`` live in :mod:`hil_sim.stripes`
(the benches use them too) and are re-exported here for the tests.
"""

from __future__ import annotations

import numpy as np

from hil_sim.stripes import StripeSource, small_rig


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
    """Trigger sink standing in for two OV9282 exposed by the projector's FSIN pulse (GRAY8).

    Like the hardware can, and unlike a perfect fake: ``stray_after`` (pulse numbers, counted
    from 0 over the sink's life) makes both sensors emit one extra frame ``stray_delay_us``
    after that pulse without a pulse of its own (a sensor in a streaming sync mode, a glitch
    on FSIN); ``drop_pulses`` makes both sensors miss those pulses.  ``blind``: no frames."""

    def __init__(self, source: StripeSource, projector_size: tuple[int, int]) -> None:
        self.source = source
        self.queues = (FakeQueue(), FakeQueue())
        self.psize = projector_size
        self.seq = [0, 0]
        self.blind = False
        self.pulses = 0
        self.stray_after: set[int] = set()
        self.drop_pulses: set[int] = set()
        self.stray_delay_us = 4000

    def _emit(self, profile, t_us) -> None:
        pw, ph = self.psize
        prof = profile if profile is not None else np.zeros(pw, np.uint8)
        left, right = self.source.render(np.broadcast_to(prof, (ph, pw)), self.seq[0])
        for cam, img in enumerate((left, right)):
            jitter = 25 if cam else -10  # the two sensors' timestamps differ by a few us
            self.queues[cam].q.append(FakeImgFrame(self.seq[cam], t_us + jitter, (img >> 2).astype(np.uint8)))
            self.seq[cam] += 1

    def trigger(self, tag, profile, exposure_us, current_ma, t_us, mask) -> None:
        k = self.pulses
        self.pulses += 1
        if self.blind or k in self.drop_pulses:
            return
        self._emit(profile, t_us)
        if k in self.stray_after:
            self._emit(None, t_us + self.stray_delay_us)  # no pulse: the projector is dark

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


def make_usb_unit(serial: str = "USBSIM01", *, link=None, chunk_size: int | None = None,
                  image_size: tuple[int, int] | None = None):
    """A simulated unit on a pyusb backend; ``link``: a :class:`hil_sim.usblink.UsbLink` (the
    packetizing fake: max packet, ZLP, partial reads, speed, open errors); ``chunk_size``: the
    board's payload bytes per bulk transfer."""
    from hil_sim.device import SimUnit

    rig = small_rig(serial=serial)
    size = image_size or (rig.image_width, rig.image_height)
    unit = SimUnit(source=StripeSource(rig.image_width, rig.image_height), rig=rig, serial=serial,
                   image_size=size)
    if link is not None:
        unit.backend.attach(unit.board, link=link)
    if chunk_size is not None:
        unit.board.chunk_size = chunk_size
    return unit


def open_usb_on_sim(query: str = "", *, projector: str | None = "", unit=None, **unit_kw):
    """The real ``usb://`` opener (find by serial, projector port from the URL) driving a
    simulated unit: returns (scanner, unit); close the unit after the scanner.  ``projector``:
    the port to put in the URL ("" = the unit's own pty, None = leave it out)."""
    import scanner

    unit = unit or make_usb_unit(**unit_kw)
    port = unit.pty.path if projector == "" else projector
    parts = [f"serial={unit.serial}"] + ([f"projector={port}"] if port else []) + ([query] if query else [])
    try:
        return scanner.open("usb://?" + "&".join(parts), usb_backend=unit.backend), unit
    except BaseException:
        unit.close()
        raise
