"""Fault injection of the simulated scanner, selectable from the ``sim://`` URL and from tests.

``faults=name:value,name:value`` (URL) or ``FaultConfig.parse("...")``; tests may also change
the live :class:`FaultConfig` of a running simulator (``scanner.sim.faults``).

=================  =========  ===============================================================
name               value      effect
=================  =========  ===============================================================
serial_corrupt     p (0..1)   each serial byte (both directions) has one random bit flipped
serial_drop        p (0..1)   each serial byte is lost
usb_drop           p (0..1)   each camera frame is lost whole (never sent)
usb_chunk_drop     p (0..1)   each bulk transfer (part of a frame) is lost
usb_crc            p (0..1)   each frame's payload gets one corrupted byte (CRC32 fails)
usb_dup            p (0..1)   each frame is sent twice
usb_stall          p (0..1)   each bulk read fails with a pipe stall (EPIPE) once
usb_slow           ms         each bulk transfer is delayed by this many milliseconds
unplug             N frames   the whole unit vanishes after sending N more frames
replug             seconds    ... and comes back this long after unplugging (0 = never)
overtemp           0/1        the laser heats past its limit (over-temperature fault)
interlock_open     0/1        the cover interlock is open (laser cannot turn on)
interlock_stuck    0/1        the interlock switch is stuck closed: the firmware never sees it open
current_error      percent    the laser driver delivers (and STATUS reports) this much more current
late_trigger       camera     that camera (``left``/``right`` or 0/1) exposes one frame late
eeprom_corrupt     0/1        the calibration EEPROM holds a corrupt blob
=================  =========  ===============================================================

All randomness comes from a generator seeded by the URL's ``seed``, so a run is reproducible.
"""

from __future__ import annotations

import threading
import zlib
from dataclasses import dataclass, fields

import numpy as np

from scanner.errors import ParameterError

__all__ = ["FAULT_NAMES", "FaultConfig", "FaultInjector"]

_PROB = ("serial_corrupt", "serial_drop", "usb_drop", "usb_chunk_drop", "usb_crc", "usb_dup", "usb_stall")
_FLAGS = ("overtemp", "interlock_open", "interlock_stuck", "eeprom_corrupt")


@dataclass
class FaultConfig:
    serial_corrupt: float = 0.0
    serial_drop: float = 0.0
    usb_drop: float = 0.0
    usb_chunk_drop: float = 0.0
    usb_crc: float = 0.0
    usb_dup: float = 0.0
    usb_stall: float = 0.0
    usb_slow: float = 0.0
    unplug: int = -1
    replug: float = 0.0
    overtemp: bool = False
    interlock_open: bool = False
    interlock_stuck: bool = False
    current_error: float = 0.0
    late_trigger: int = -1
    eeprom_corrupt: bool = False

    @classmethod
    def parse(cls, text: str) -> FaultConfig:
        """Parse ``name:value,...``; unknown names and bad values raise ParameterError."""
        cfg = cls()
        if not text:
            return cfg
        for item in text.split(","):
            item = item.strip()
            if not item:
                continue
            name, sep, value = item.partition(":")
            name = name.strip()
            if not sep:
                value = "1"
            cfg.set(name, value.strip())
        return cfg

    def set(self, name: str, value: object) -> None:
        """Set one fault (same names and value rules as the URL)."""
        if name not in FAULT_NAMES:
            raise ParameterError(f"unknown fault {name!r} (known: {', '.join(FAULT_NAMES)})")
        text = str(value).strip().lower()
        try:
            if name in _PROB:
                v: object = float(text)
                if not (0.0 <= float(v) <= 1.0):  # type: ignore[arg-type]
                    raise ParameterError(f"fault {name}={text} must be a probability in [0, 1]")
            elif name == "usb_slow":
                v = float(text)
                if not (0.0 <= float(v) <= 2000.0):  # type: ignore[arg-type]
                    raise ParameterError(f"fault usb_slow={text} ms must be in [0, 2000]")
            elif name == "current_error":
                v = float(text)
                if not (-100.0 <= float(v) <= 100.0):  # type: ignore[arg-type]
                    raise ParameterError(f"fault current_error={text} % must be in [-100, 100]")
            elif name == "replug":
                v = float(text)
                if not (0.0 <= float(v) <= 60.0):  # type: ignore[arg-type]
                    raise ParameterError(f"fault replug={text} s must be in [0, 60]")
            elif name == "unplug":
                v = int(text)
                if not (0 <= int(v) <= 10**7):  # type: ignore[call-overload]
                    raise ParameterError(f"fault unplug={text} must be a frame count >= 0")
            elif name == "late_trigger":
                v = {"left": 0, "right": 1, "0": 0, "1": 1, "-1": -1, "none": -1}.get(text)
                if v is None:
                    raise ParameterError(f"fault late_trigger={text} must be left or right")
            else:
                if text not in ("0", "1", "true", "false", "on", "off"):
                    raise ParameterError(f"fault {name}={text} must be 0 or 1")
                v = text in ("1", "true", "on")
        except ParameterError:
            raise  # a range error (ParameterError is a ValueError too): keep its message
        except ValueError as exc:
            raise ParameterError(f"fault {name}={value!r} is not a number") from exc
        setattr(self, name, v)

    def active(self) -> dict[str, object]:
        default = FaultConfig()
        return {
            f.name: getattr(self, f.name)
            for f in fields(self)
            if getattr(self, f.name) != getattr(default, f.name)
        }


FAULT_NAMES = tuple(f.name for f in fields(FaultConfig))


class FaultInjector:
    """Seeded random decisions for the simulator's fault points (thread-safe)."""

    def __init__(self, config: FaultConfig, seed: int) -> None:
        self.config = config
        self._seed = int(seed)
        self._rngs: dict[str, np.random.Generator] = {}
        self._lock = threading.Lock()
        self.injected: dict[str, int] = {}

    def _rng(self, stream: str) -> np.random.Generator:
        """One generator per fault point, so e.g. the amount of serial traffic (heartbeats depend
        on wall time) never shifts which USB frames are dropped.  Call with the lock held."""
        rng = self._rngs.get(stream)
        if rng is None:
            rng = np.random.default_rng([self._seed, 0xFA017, zlib.crc32(stream.encode())])
            self._rngs[stream] = rng
        return rng

    def chance(self, name: str) -> bool:
        p = float(getattr(self.config, name))
        if p <= 0.0:
            return False
        with self._lock:
            hit = bool(self._rng(name).random() < p)
        if hit:
            self.injected[name] = self.injected.get(name, 0) + 1
        return hit

    def mangle_serial(self, data: bytes) -> bytes:
        """Apply serial corruption and loss to bytes on the wire."""
        pc, pd = self.config.serial_corrupt, self.config.serial_drop
        if (pc <= 0 and pd <= 0) or not data:
            return data
        arr = np.frombuffer(data, np.uint8).copy()
        with self._lock:
            if pc > 0:
                rng = self._rng("serial_corrupt")
                hit = rng.random(arr.size) < pc
                if hit.any():
                    bits = rng.integers(0, 8, int(hit.sum()))
                    arr[hit] ^= (1 << bits).astype(np.uint8)
                    self.injected["serial_corrupt"] = self.injected.get("serial_corrupt", 0) + int(hit.sum())
            keep = np.ones(arr.size, bool)
            if pd > 0:
                keep = self._rng("serial_drop").random(arr.size) >= pd
                self.injected["serial_drop"] = self.injected.get("serial_drop", 0) + int((~keep).sum())
        return arr[keep].tobytes()

    def integers(self, lo: int, hi: int) -> int:
        with self._lock:
            return int(self._rng("integers").integers(lo, hi))
