"""The projector MCU's firmware, simulated, behind a real pseudo-terminal.

:class:`ProjectorFirmware` is the firmware logic (protocol v1, docs/protocol.md): pattern
memory, sequencer, camera trigger outputs, eye-safety enforcement and the host watchdog.  It is
transport-free (bytes in, bytes out) so tests can drive it directly; :class:`PtyFirmware` runs
it on a thread behind ``pty.openpty()`` in raw mode, so unchanged ``serial.Serial(path)`` code
talks to it exactly as to ``/dev/ttyACM0``.

Safety, enforced here whatever the host sends: drive current <= ``max_current_ma``; per frame
off-time >= max(``min_off_us``, pulse); summed on-time per sequence <= ``max_on_time_us``;
between sequences an off-time of ``cooldown_ratio_pct`` % of the last on-time; the laser is
disabled (and a fault latched and reported by a FAULT event) when the interlock opens, the
temperature passes ``OVER_TEMP_C`` or no valid host message arrived for the watchdog period.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pty
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil_sim.faults import FaultConfig, FaultInjector
from scanner.errors import ProtocolError
from scanner.framing import FrameSplitter, cobs_decode, crc32
from scanner.projector import protocol as P  # noqa: N812

__all__ = ["OVER_TEMP_C", "ProjectorFirmware", "PtyFirmware", "SimClock", "TriggerSink"]

log = logging.getLogger("hil_sim.firmware")

OVER_TEMP_C = 60.0
AMBIENT_C = 30.0
FIRMWARE_VERSION = "sim-1.0.0"


class SimClock:
    """The unit's device clock: microseconds since power-up (monotonic)."""

    def __init__(self) -> None:
        self._t0 = time.monotonic_ns()

    def now_us(self) -> int:
        return (time.monotonic_ns() - self._t0) // 1000


class TriggerSink:
    """Where the projector's trigger and pattern-index lines go (the sensor board)."""

    def trigger(
        self, tag: int, profile: np.ndarray | None, exposure_us: int, current_ma: int, t_us: int, mask: int
    ) -> None: ...

    def sequence_end(self, t_us: int) -> None: ...


@dataclass
class _Slot:
    fmt: int
    width: int
    data: bytes
    crc: int
    profile: np.ndarray


@dataclass
class _Upload:
    fmt: int
    width: int
    length: int
    crc: int
    buf: bytearray


class ProjectorFirmware:
    """Firmware state machine; ``receive(bytes) -> bytes`` and ``tick() -> bytes``."""

    def __init__(
        self,
        *,
        serial: str,
        width: int = 1280,
        height: int = 800,
        clock: SimClock | None = None,
        faults: FaultInjector | None = None,
        sink: TriggerSink | None = None,
        slots: int = 64,
        max_frames: int = 64,
        limits: P.Limits | None = None,
    ) -> None:
        self.clock = clock or SimClock()
        self.faults = faults or FaultInjector(FaultConfig(), 0)
        self.sink = sink
        self.limits = limits or P.Limits()
        self.identity = P.Identity(
            serial, FIRMWARE_VERSION, "sim-b", width, height, slots, max_frames, self.limits
        )
        self._split = FrameSplitter(P.MAX_ENCODED)
        self._lock = threading.RLock()
        self.slots: dict[int, _Slot] = {}
        self._uploads: dict[int, _Upload] = {}
        self.period_us = 0
        self.frames: list[P.SeqFrame] = []
        self._pending_seq: tuple[int, int, list[P.SeqFrame]] | None = None
        self.state = P.State.IDLE
        self.current_ma = 500
        self.watchdog_ms = 400
        self.fault_flags = 0
        self.temperature_c = AMBIENT_C
        self.last_host_us = self.clock.now_us()
        self._run_start = 0
        self._run_next = 0
        self._run_first = 0
        self._run_last = 0
        self._last_end_us = -(10**12)
        self._last_on_us = 0
        self.frames_done = 0
        self._last_req: tuple[int, int, bytes] | None = None
        self._last_reply = b""
        self._outbox = bytearray()
        self.watchdog_trips: list[dict[str, int]] = []
        self._last_tick_us = 0
        #: longest gap between two firmware ticks (us): the sim's timing resolution (host scheduling)
        self.max_tick_gap_us = 0
        self.safety_refusals: list[str] = []
        self.stats: dict[str, int] = {"requests": 0, "bad_frames": 0, "replays": 0}

    # -- properties --------------------------------------------------------------------------
    @property
    def laser_enabled(self) -> bool:
        return self.state in (P.State.ARMED, P.State.RUNNING)

    def laser_on(self, now: int | None = None) -> bool:
        if self.state != P.State.RUNNING or self._run_next == 0:
            return False
        now = self.clock.now_us() if now is None else now
        i = self._run_next - 1
        t = self._run_start + i * self.period_us
        return t <= now < t + self.frames[i].exposure_us and self._lit(self.frames[i].slot)

    @property
    def interlock_open(self) -> bool:
        """What the firmware's interlock input reads (a stuck switch always reads closed)."""
        cfg = self.faults.config
        return bool(cfg.interlock_open and not cfg.interlock_stuck)

    def _lit(self, slot: int) -> bool:
        s = self.slots.get(slot)
        return s is not None and bool(np.any(s.profile))

    # -- bytes in / out ----------------------------------------------------------------------
    def receive(self, data: bytes) -> bytes:
        with self._lock:
            for frame in self._split.feed(data):
                self._frame(frame)
            out = bytes(self._outbox)
            self._outbox.clear()
            return out

    def tick(self) -> bytes:
        with self._lock:
            self._tick(self.clock.now_us())
            out = bytes(self._outbox)
            self._outbox.clear()
            return out

    def _send(self, mtype: P.MsgType, seq: int, cmd: int, payload: bytes = b"") -> bytes:
        wire = P.encode_message(P.Message(mtype, seq, cmd, payload))
        self._outbox += wire
        return wire

    def _event(self, ev: P.Event, payload: bytes) -> None:
        self._send(P.MsgType.EVENT, 0, ev, payload)

    def _frame(self, frame: bytes) -> None:
        try:
            msg = P.decode_message(frame)
        except ProtocolError as exc:
            self.stats["bad_frames"] += 1
            if exc.code == "version":
                body = cobs_decode(frame)
                self._send(
                    P.MsgType.NAK,
                    body[2],
                    body[3],
                    P.nak_payload(
                        P.ErrorCode.VERSION,
                        max(P.SUPPORTED_VERSIONS),
                        f"protocol version {body[0]} not supported",
                    ),
                )
            else:
                self._send(P.MsgType.NAK, 0, 0, P.nak_payload(P.ErrorCode.FRAMING, 0, str(exc)))
            return
        if msg.type != P.MsgType.REQUEST:
            self._send(
                P.MsgType.NAK,
                msg.seq,
                msg.cmd,
                P.nak_payload(P.ErrorCode.BAD_PARAMETER, 0, "only requests go to the projector"),
            )
            return
        self.stats["requests"] += 1
        self.last_host_us = self.clock.now_us()
        key = (msg.seq, msg.cmd, msg.payload)
        if key == self._last_req:  # a resend: answer from the cache, do not execute twice
            self.stats["replays"] += 1
            self._outbox += self._last_reply
            return
        try:
            payload = self._execute(msg)
            wire = self._send(P.MsgType.RESPONSE, msg.seq, msg.cmd, payload)
        except _Nak as nak:
            if nak.code == P.ErrorCode.SAFETY:
                self.safety_refusals.append(nak.text)
            wire = self._send(P.MsgType.NAK, msg.seq, msg.cmd, P.nak_payload(nak.code, nak.detail, nak.text))
        self._last_req, self._last_reply = key, wire

    # -- commands ----------------------------------------------------------------------------
    def _execute(self, msg: P.Message) -> bytes:
        """Run one request through :data:`_COMMANDS`; returns the RESPONSE payload or raises a NAK."""
        handler = _COMMANDS.get(msg.cmd)
        if handler is None:
            raise _Nak(P.ErrorCode.UNKNOWN_COMMAND, msg.cmd, f"unknown command 0x{msg.cmd:02x}")
        return handler(self, msg.payload)

    def _cmd_hello(self, p: bytes) -> bytes:
        lo, hi = _unpack(P.HELLO, p)
        common = [v for v in P.SUPPORTED_VERSIONS if lo <= v <= hi]
        if not common:
            raise _Nak(
                P.ErrorCode.VERSION,
                max(P.SUPPORTED_VERSIONS),
                f"no common protocol version in {lo}..{hi}",
            )
        return P.HELLO_REPLY.pack(max(common), P.MAX_PAYLOAD, 0)

    def _cmd_identify(self, p: bytes) -> bytes:
        _empty(p)
        return self.identity.pack()

    def _cmd_status(self, p: bytes) -> bytes:
        _empty(p)
        return self.status().pack()

    def _cmd_heartbeat(self, p: bytes) -> bytes:
        _empty(p)
        return b""

    def _cmd_set_watchdog(self, p: bytes) -> bytes:
        (ms,) = _unpack(P.U16, p)
        if not (self.limits.watchdog_min_ms <= ms <= self.limits.watchdog_max_ms):
            raise _Nak(
                P.ErrorCode.BAD_PARAMETER,
                ms,
                f"watchdog {ms} ms outside {self.limits.watchdog_min_ms}..{self.limits.watchdog_max_ms}",
            )
        self.watchdog_ms = ms
        return b""

    def _cmd_set_laser_current(self, p: bytes) -> bytes:
        (ma,) = _unpack(P.U16, p)
        if ma > self.limits.max_current_ma:
            raise _Nak(
                P.ErrorCode.SAFETY,
                self.limits.max_current_ma,
                f"current {ma} mA above limit {self.limits.max_current_ma} mA",
            )
        self.current_ma = ma
        return b""

    def _cmd_upload_begin(self, p: bytes) -> bytes:
        slot, fmt, width, length, crc = _unpack(P.UPLOAD_BEGIN, p)
        self._check_slot(slot)
        if self.state == P.State.RUNNING:
            raise _Nak(P.ErrorCode.STATE, 0, "cannot upload while a sequence runs")
        if width != self.identity.width:
            raise _Nak(P.ErrorCode.BAD_PARAMETER, width, f"width {width} != {self.identity.width}")
        need = {P.PatternFormat.PROFILE_1BIT: (width + 7) // 8, P.PatternFormat.PROFILE_8BIT: width}
        if fmt not in need or length != need[fmt]:
            raise _Nak(P.ErrorCode.BAD_PARAMETER, length, f"format {fmt} / length {length} invalid")
        self._uploads[slot] = _Upload(fmt, width, length, crc, bytearray(length))
        return b""

    def _cmd_upload_chunk(self, p: bytes) -> bytes:
        if len(p) < P.UPLOAD_CHUNK_HEAD.size:
            raise _Nak(P.ErrorCode.BAD_LENGTH, len(p), "chunk too short")
        slot, off = P.UPLOAD_CHUNK_HEAD.unpack_from(p, 0)
        data = p[P.UPLOAD_CHUNK_HEAD.size :]
        up = self._uploads.get(slot)
        if up is None:
            raise _Nak(P.ErrorCode.STATE, slot, f"no upload open on slot {slot}")
        if off + len(data) > up.length:
            raise _Nak(P.ErrorCode.BAD_PARAMETER, off, "chunk beyond the announced length")
        up.buf[off : off + len(data)] = data
        return b""

    def _cmd_upload_end(self, p: bytes) -> bytes:
        (slot,) = _unpack(P.SLOT, p)
        up = self._uploads.pop(slot, None)
        if up is None:
            raise _Nak(P.ErrorCode.STATE, slot, f"no upload open on slot {slot}")
        data = bytes(up.buf)
        back = crc32(data)
        if back != up.crc:
            raise _Nak(P.ErrorCode.CRC_MISMATCH, back, f"slot {slot} CRC 0x{back:08x} != 0x{up.crc:08x}")
        if up.fmt == P.PatternFormat.PROFILE_1BIT:
            bits = np.unpackbits(np.frombuffer(data, np.uint8), bitorder="little")[: up.width]
            prof = (bits * 255).astype(np.uint8)
        else:
            prof = np.frombuffer(data, np.uint8).copy()
        self.slots[slot] = _Slot(up.fmt, up.width, data, back, prof)
        return P.UPLOAD_END_REPLY.pack(back)

    def _cmd_pattern_info(self, p: bytes) -> bytes:
        (slot,) = _unpack(P.SLOT, p)
        self._check_slot(slot)
        s = self.slots.get(slot)
        if s is None:
            return P.PATTERN_INFO_REPLY.pack(slot, 0, 0, 0, 0)
        return P.PATTERN_INFO_REPLY.pack(slot, s.fmt, s.width, len(s.data), s.crc)

    def _cmd_configure_sequence(self, p: bytes) -> bytes:
        """One part of a (possibly multi-part) sequence; checked whole once the last part is in."""
        try:
            total, first, period, frames = P.unpack_sequence(p)
        except ProtocolError as exc:
            self._pending_seq = None
            raise _Nak(P.ErrorCode.BAD_LENGTH, len(p), str(exc)) from None
        if self.state == P.State.RUNNING:
            raise _Nak(P.ErrorCode.STATE, 0, "cannot configure while a sequence runs")
        if first == 0:
            self._pending_seq = (total, period, [])
        pend = self._pending_seq
        if pend is None or pend[0] != total or pend[1] != period or len(pend[2]) != first:
            self._pending_seq = None
            raise _Nak(
                P.ErrorCode.BAD_PARAMETER,
                first,
                f"sequence part at frame {first} does not continue the one being configured",
            )
        pend[2].extend(frames)
        if len(pend[2]) < total:
            return b""
        self._pending_seq = None
        self._check_sequence(period, pend[2])  # the whole sequence, once complete
        self.period_us, self.frames = period, pend[2]
        if self.state == P.State.ARMED:
            self.state = P.State.IDLE
        return b""

    def _cmd_arm(self, p: bytes) -> bytes:
        _empty(p)
        self._check_faults()
        if not self.frames:
            raise _Nak(P.ErrorCode.STATE, 0, "no sequence configured")
        if self.state == P.State.RUNNING:
            raise _Nak(P.ErrorCode.STATE, 0, "a sequence is running")
        self.state = P.State.ARMED
        return b""

    def _cmd_start(self, p: bytes) -> bytes:
        _empty(p)
        self._check_faults()
        if self.state != P.State.ARMED:
            raise _Nak(P.ErrorCode.STATE, int(self.state), "START needs the ARMED state")
        now = self.clock.now_us()
        left = self._cooldown_left(now)
        if left > 0:
            raise _Nak(P.ErrorCode.COOLDOWN, left, f"duty-cycle off-time: {left} us to wait")
        self.state = P.State.RUNNING
        self._run_start = now + 1000
        self._run_next = 0
        self.frames_done = 0
        return b""

    def _cmd_stop(self, p: bytes) -> bytes:
        _empty(p)
        if self.state == P.State.RUNNING:
            self._end_run(self.clock.now_us(), done=False)
        return b""

    def _cmd_disarm(self, p: bytes) -> bytes:
        self._cmd_stop(p)
        if self.state == P.State.ARMED:
            self.state = P.State.IDLE
        return b""

    def _cmd_clear_faults(self, p: bytes) -> bytes:
        """Clear the faults in the mask whose cause has gone (an open interlock or heat stays)."""
        (mask,) = _unpack(P.U32, p)
        keep = 0
        if self.interlock_open:
            keep |= P.Fault.INTERLOCK_OPEN
        if self.temperature_c > OVER_TEMP_C - 5 or self.faults.config.overtemp:
            keep |= P.Fault.OVER_TEMPERATURE
        self.fault_flags &= ~(mask & ~keep) & 0xFFFFFFFF
        if self.state == P.State.FAULT and not self.fault_flags:
            self.state = P.State.IDLE
        return b""

    def _check_slot(self, slot: int) -> None:
        if not (0 <= slot < self.identity.slots):
            raise _Nak(P.ErrorCode.BAD_PARAMETER, slot, f"slot {slot} outside 0..{self.identity.slots - 1}")

    def _check_faults(self) -> None:
        if self.fault_flags:
            names = ", ".join(f.name.lower() for f in P.Fault if f and self.fault_flags & f)
            raise _Nak(P.ErrorCode.FAULT_ACTIVE, self.fault_flags, f"latched fault(s): {names}")

    def _check_sequence(self, period: int, frames: list[P.SeqFrame]) -> None:
        lim = self.limits
        if not frames or len(frames) > self.identity.max_frames:
            raise _Nak(
                P.ErrorCode.BAD_PARAMETER,
                len(frames),
                f"{len(frames)} frames (1..{self.identity.max_frames})",
            )
        on = 0
        for i, f in enumerate(frames):
            if f.slot not in self.slots:
                raise _Nak(P.ErrorCode.BAD_PARAMETER, f.slot, f"frame {i}: slot {f.slot} is empty")
            if f.exposure_us <= 0:
                raise _Nak(P.ErrorCode.BAD_PARAMETER, i, f"frame {i}: zero exposure")
            if not self._lit(f.slot):
                continue
            need = max(lim.min_off_us, f.exposure_us)
            if period - f.exposure_us < need:
                raise _Nak(
                    P.ErrorCode.SAFETY, need, f"frame {i}: off-time {period - f.exposure_us} us < {need} us"
                )
            on += f.exposure_us
        if on > lim.max_on_time_us:
            raise _Nak(P.ErrorCode.SAFETY, lim.max_on_time_us, f"on-time {on} us > {lim.max_on_time_us} us")

    def _cooldown_left(self, now: int) -> int:
        need = self._last_on_us * self.limits.cooldown_ratio_pct // 100
        return max(0, self._last_end_us + need - now)

    def status(self) -> P.Status:
        now = self.clock.now_us()
        # the current the driver measures (a faulty driver delivers more or less than set)
        measured = round(self.current_ma * (1.0 + self.faults.config.current_error / 100.0))
        return P.Status(
            int(self.state),
            self.laser_enabled,
            self.laser_on(now),
            max(0, min(measured, 65535)),
            round(self.temperature_c * 100),
            not self.interlock_open,
            self.fault_flags,
            self.frames_done,
            now,
            self._cooldown_left(now),
        )

    # -- time --------------------------------------------------------------------------------
    def _latch(self, flag: P.Fault, now: int) -> None:
        new = flag & ~self.fault_flags
        if not new:
            return
        self.fault_flags |= int(flag)
        was_enabled = self.laser_enabled
        if self.state == P.State.RUNNING:
            self._end_run(now, done=False)
        self.state = P.State.FAULT
        log.warning("projector fault %s (laser %s)", flag.name, "cut" if was_enabled else "was off")
        self._event(P.Event.FAULT, P.FAULT_EVENT.pack(int(new), self.fault_flags, now))

    def _tick(self, now: int) -> None:
        if self._last_tick_us:
            self.max_tick_gap_us = max(self.max_tick_gap_us, now - self._last_tick_us)
        self._last_tick_us = now
        cfg = self.faults.config
        if self.interlock_open:
            self._latch(P.Fault.INTERLOCK_OPEN, now)
        if cfg.overtemp:
            self.temperature_c = min(self.temperature_c + 2.0, 75.0)
        else:
            target = AMBIENT_C + (8.0 if self.state == P.State.RUNNING else 0.0)
            self.temperature_c += (target - self.temperature_c) * 0.05
        if self.temperature_c > OVER_TEMP_C:
            self._latch(P.Fault.OVER_TEMPERATURE, now)
        if self.laser_enabled and now - self.last_host_us > self.watchdog_ms * 1000:
            self.watchdog_trips.append(
                {
                    "trip_us": now,
                    "last_host_us": self.last_host_us,
                    "latency_us": now - self.last_host_us,
                    "watchdog_us": self.watchdog_ms * 1000,
                }
            )
            self._latch(P.Fault.WATCHDOG, now)
        if self.state != P.State.RUNNING:
            return
        n = len(self.frames)
        while self._run_next < n and self._run_start + self._run_next * self.period_us <= now:
            i = self._run_next
            f = self.frames[i]
            t = self._run_start + i * self.period_us
            if i == 0:
                self._run_first = t
            self._run_last = t
            slot = self.slots.get(f.slot)
            if self.sink is not None:
                try:
                    self.sink.trigger(
                        f.tag,
                        None if slot is None else slot.profile,
                        f.exposure_us,
                        self.current_ma,
                        t,
                        f.trigger_mask,
                    )
                except Exception:
                    log.exception("trigger sink failed")
            self._run_next += 1
            self.frames_done = self._run_next
        if self._run_next >= n:
            end = self._run_start + (n - 1) * self.period_us + self.frames[-1].exposure_us
            if now >= end:
                self._end_run(end, done=True)

    def _end_run(self, t: int, *, done: bool) -> None:
        on = sum(f.exposure_us for f in self.frames[: self._run_next] if self._lit(f.slot))
        self._last_on_us = on
        self._last_end_us = t
        self.state = P.State.ARMED
        if self.sink is not None:
            try:
                self.sink.sequence_end(t)
            except Exception:
                log.exception("trigger sink failed")
        if done:
            self._event(
                P.Event.SEQUENCE_DONE, P.SEQ_DONE_EVENT.pack(self._run_next, self._run_first, self._run_last)
            )


#: request command -> handler(firmware, payload) -> RESPONSE payload (raises :class:`_Nak`)
_COMMANDS: dict[int, Callable[[ProjectorFirmware, bytes], bytes]] = {
    P.Cmd.HELLO: ProjectorFirmware._cmd_hello,
    P.Cmd.IDENTIFY: ProjectorFirmware._cmd_identify,
    P.Cmd.STATUS: ProjectorFirmware._cmd_status,
    P.Cmd.HEARTBEAT: ProjectorFirmware._cmd_heartbeat,
    P.Cmd.SET_WATCHDOG: ProjectorFirmware._cmd_set_watchdog,
    P.Cmd.SET_LASER_CURRENT: ProjectorFirmware._cmd_set_laser_current,
    P.Cmd.UPLOAD_BEGIN: ProjectorFirmware._cmd_upload_begin,
    P.Cmd.UPLOAD_CHUNK: ProjectorFirmware._cmd_upload_chunk,
    P.Cmd.UPLOAD_END: ProjectorFirmware._cmd_upload_end,
    P.Cmd.PATTERN_INFO: ProjectorFirmware._cmd_pattern_info,
    P.Cmd.CONFIGURE_SEQUENCE: ProjectorFirmware._cmd_configure_sequence,
    P.Cmd.ARM: ProjectorFirmware._cmd_arm,
    P.Cmd.START: ProjectorFirmware._cmd_start,
    P.Cmd.STOP: ProjectorFirmware._cmd_stop,
    P.Cmd.DISARM: ProjectorFirmware._cmd_disarm,
    P.Cmd.CLEAR_FAULTS: ProjectorFirmware._cmd_clear_faults,
}


class _Nak(Exception):  # noqa: N818 - a NAK, not an error of ours
    def __init__(self, code: P.ErrorCode, detail: int, text: str) -> None:
        super().__init__(text)
        self.code, self.detail, self.text = code, int(detail), text


def _unpack(st: Any, p: bytes) -> tuple[Any, ...]:
    if len(p) != st.size:
        raise _Nak(P.ErrorCode.BAD_LENGTH, len(p), f"payload is {len(p)} bytes, expected {st.size}")
    return st.unpack(p)


def _empty(p: bytes) -> None:
    if p:
        raise _Nak(P.ErrorCode.BAD_LENGTH, len(p), "this command takes no payload")


class PtyFirmware:
    """Runs a :class:`ProjectorFirmware` behind a pseudo-terminal on a daemon thread.

    ``path`` is the slave side (what ``serial.Serial`` opens). ``unplug()`` closes the pty
    (the host sees the port vanish); ``plug()`` opens a fresh one (a new path, as a
    re-enumerated CDC-ACM device may get).
    """

    def __init__(self, firmware: ProjectorFirmware, *, tick_s: float = 0.001) -> None:
        self.firmware = firmware
        self.tick_s = tick_s
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._master = -1
        self._slave = -1
        self.path = ""
        self.error: BaseException | None = None
        self.lost_bytes = 0
        self.plug()

    @property
    def plugged(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def plug(self) -> None:
        if self.plugged:
            return
        self._master, self._slave = pty.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        self.path = os.ttyname(self._slave)
        os.set_blocking(self._master, False)
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(self._master, self._stop), name=f"sim-firmware {self.path}", daemon=True
        )
        self._thread.start()

    def unplug(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    close = unplug

    def _run(self, fd: int, stop: threading.Event) -> None:
        fw = self.firmware
        inj = fw.faults
        try:
            while not stop.is_set():
                r, _, _ = select.select([fd], [], [], self.tick_s)
                out = b""
                if r:
                    try:
                        data = os.read(fd, 4096)
                    except OSError:
                        data = b""
                    if data:
                        out += fw.receive(inj.mangle_serial(data))
                out += fw.tick()
                if out:
                    out = inj.mangle_serial(out)
                    try:
                        os.write(fd, out)
                    except (BlockingIOError, OSError):
                        self.lost_bytes += len(out)  # nobody reading: the line drops it
        except Exception as exc:  # keep the failure visible: tests check .error
            self.error = exc
            log.exception("simulated firmware crashed")
