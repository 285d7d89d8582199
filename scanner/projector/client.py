"""Projector client over pyserial (protocol v1, docs/protocol.md).

:class:`SerialProjector` opens the projector's CDC-ACM port (or the simulator's pty) with
pyserial, negotiates the protocol version, reads the unit's identity and safety limits, and
offers one method per command.  Every request is retried a bounded number of times (resend on
a corrupt or missing response; the firmware answers a repeated sequence number from its cache
without executing twice).  Unsafe settings raise :class:`SafetyError` *before* anything is
sent; the firmware enforces the same limits again.

A background reader thread routes responses and collects asynchronous events; a heartbeat
thread keeps the firmware's watchdog fed only while the owning :class:`SerialProjector` is
alive (it holds a weak reference and stops when the owner is closed or collected), so a
crashed or vanished host leaves the laser off.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import logging
import threading
import time
import weakref
from collections.abc import Callable
from typing import Any

import numpy as np

from scanner.errors import (
    DeviceDisconnectedError,
    DeviceTimeoutError,
    ParameterError,
    ProtocolError,
    SafetyError,
    ScannerError,
)
from scanner.framing import FrameSplitter, crc32
from scanner.projector import protocol as P  # noqa: N812
from scanner.roles import Projector, translate_errors

__all__ = ["ProjectorEvent", "SerialProjector", "pack_profile"]

log = logging.getLogger("scanner.projector")


def pack_profile(profile: np.ndarray) -> tuple[P.PatternFormat, bytes]:
    """Choose the storage format of a column profile (uint8, one value per projector column)."""
    prof = np.asarray(profile)
    if prof.ndim != 1 or prof.dtype != np.uint8:
        raise ParameterError(f"a projector profile must be a 1-D uint8 array, got {prof.dtype} {prof.shape}")
    if np.all((prof == 0) | (prof == 255)):
        return P.PatternFormat.PROFILE_1BIT, np.packbits(prof == 255, bitorder="little").tobytes()
    return P.PatternFormat.PROFILE_8BIT, prof.tobytes()


class ProjectorEvent:
    """An asynchronous event: ``kind`` ('fault' or 'sequence_done') and its fields."""

    def __init__(self, kind: str, **fields: Any) -> None:
        self.kind = kind
        self.fields = fields

    def __repr__(self) -> str:
        return f"ProjectorEvent({self.kind!r}, {self.fields})"


class _Link:
    """The serial link: framing, one outstanding request, a reader thread, counters."""

    def __init__(self, port: str, *, baudrate: int, read_timeout_s: float = 0.02) -> None:
        import serial

        self.port = port
        with translate_errors(f"projector port {port}"):
            try:
                self.ser = serial.Serial(
                    port, baudrate=baudrate, timeout=read_timeout_s, write_timeout=1.0, exclusive=True
                )
            except serial.SerialException as exc:
                raise DeviceDisconnectedError(f"cannot open projector port {port}: {exc}") from exc
        self._splitter = FrameSplitter(P.MAX_ENCODED)
        self._cond = threading.Condition()
        self._tx_lock = threading.Lock()
        self._pending: int | None = None
        self._reply: P.Message | None = None
        self._resend = False
        self._seq = itertools.cycle(range(1, 256))
        self.error: ScannerError | None = None
        self.events: collections.deque[ProjectorEvent] = collections.deque(maxlen=256)
        self.on_event: Callable[[ProjectorEvent], None] | None = None
        self.counters: collections.Counter[str] = collections.Counter()
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name=f"projector-rx {port}", daemon=True)
        self._reader.start()

    # -- reader thread -----------------------------------------------------------------------
    def _read_loop(self) -> None:
        import serial

        while not self._stop.is_set():
            try:
                data = self.ser.read(max(1, self.ser.in_waiting))
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                if not self._stop.is_set():
                    self._fail(
                        DeviceDisconnectedError(f"projector port {self.port} vanished (unplugged?): {exc}")
                    )
                return
            if not data:
                continue
            for frame in self._splitter.feed(data):
                self._handle_frame(frame)

    def _fail(self, err: ScannerError) -> None:
        log.warning("%s", err)
        with self._cond:
            self.error = err
            self._cond.notify_all()

    def _handle_frame(self, frame: bytes) -> None:
        try:
            msg = P.decode_message(frame)
        except ProtocolError as exc:
            self.counters["serial_bad_frames"] += 1
            log.debug("dropped a bad frame from the projector: %s", exc)
            with self._cond:
                if self._pending is not None:
                    self._resend = True
                    self._cond.notify_all()
            return
        if msg.type == P.MsgType.EVENT:
            self._handle_event(msg)
            return
        if msg.type == P.MsgType.NAK and msg.seq == 0:
            self.counters["serial_link_naks"] += 1
            with self._cond:
                if self._pending is not None:
                    self._resend = True
                    self._cond.notify_all()
            return
        with self._cond:
            if msg.seq == self._pending and msg.type in (P.MsgType.RESPONSE, P.MsgType.NAK):
                self._reply = msg
                self._cond.notify_all()
            else:
                self.counters["serial_stale_replies"] += 1

    def _handle_event(self, msg: P.Message) -> None:
        try:
            if msg.cmd == P.Event.FAULT:
                new, latched, t = P.FAULT_EVENT.unpack(msg.payload)
                ev = ProjectorEvent(
                    "fault",
                    new=int(new),
                    latched=int(latched),
                    device_time_us=int(t),
                    names=[f.name.lower() for f in P.Fault if f and new & f],
                )
            elif msg.cmd == P.Event.SEQUENCE_DONE:
                n, t0, t1 = P.SEQ_DONE_EVENT.unpack(msg.payload)
                ev = ProjectorEvent("sequence_done", frames=int(n), first_us=int(t0), last_us=int(t1))
            else:
                ev = ProjectorEvent("unknown", cmd=msg.cmd, payload=msg.payload.hex())
        except Exception as exc:  # a malformed event must not kill the reader
            self.counters["serial_bad_frames"] += 1
            log.debug("malformed event: %s", exc)
            return
        if ev.kind == "fault":
            log.warning("projector fault: %s", ", ".join(ev.fields["names"]) or "cleared")
        self.events.append(ev)
        cb = self.on_event
        if cb is not None:
            try:
                cb(ev)
            except Exception:
                log.exception("projector event callback failed")

    # -- requests ----------------------------------------------------------------------------
    def transact(
        self,
        cmd: int,
        payload: bytes = b"",
        *,
        timeout_s: float = 0.1,
        retries: int = 16,
        version: int = P.PROTOCOL_VERSION,
    ) -> P.Message:
        """Send a request, wait for its response (resending up to ``retries`` times)."""
        with self._tx_lock:
            if self.error is not None:
                raise self.error
            seq = next(self._seq)
            frame = P.encode_message(P.Message(P.MsgType.REQUEST, seq, cmd, payload, version))
            with self._cond:
                self._pending, self._reply, self._resend = seq, None, False
            try:
                for attempt in range(retries + 1):
                    if attempt:
                        self.counters["serial_retries"] += 1
                    try:
                        self.ser.write(frame)
                    except Exception as exc:
                        raise DeviceDisconnectedError(
                            f"projector port {self.port}: write failed (unplugged?): {exc}"
                        ) from exc
                    deadline = time.monotonic() + timeout_s
                    with self._cond:
                        while self._reply is None and not self._resend and self.error is None:
                            left = deadline - time.monotonic()
                            if left <= 0:
                                break
                            self._cond.wait(left)
                        if self.error is not None:
                            raise self.error
                        if self._reply is not None:
                            return self._reply
                        if not self._resend:
                            self.counters["serial_timeouts"] += 1
                        self._resend = False
                try:
                    name = P.Cmd(cmd).name
                except ValueError:
                    name = f"0x{cmd:02x}"
                raise DeviceTimeoutError(
                    f"projector on {self.port} did not answer {name} after {retries + 1} tries "
                    f"({timeout_s * 1e3:.0f} ms each)"
                )
            finally:
                with self._cond:
                    self._pending = None

    def close(self) -> None:
        self._stop.set()
        if self._reader.is_alive() and self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        with contextlib.suppress(Exception):
            self.ser.close()


def _heartbeat_loop(
    owner: weakref.ref[SerialProjector], link: _Link, period_s: float, stop: threading.Event,
    timeout_s: float, watchdog_s: float,
) -> None:
    """Feed the firmware watchdog while the owner lives; never dies silently."""
    # resends of one heartbeat must fit well inside the watchdog period
    retries = max(1, int(watchdog_s / 2 / timeout_s))
    while not stop.wait(period_s):
        proj = owner()
        if proj is None or proj.closed:
            log.debug("projector owner gone: heartbeat stops")
            return
        del proj
        if link.error is not None:
            return
        try:
            link.transact(P.Cmd.HEARTBEAT, timeout_s=timeout_s, retries=retries)
        except DeviceDisconnectedError:
            return
        except ScannerError as exc:
            link.counters["heartbeat_failures"] += 1
            log.warning("projector heartbeat failed: %s", exc)


_NAK_ERRORS: dict[int, type[ScannerError]] = {
    P.ErrorCode.SAFETY: SafetyError,
    P.ErrorCode.FAULT_ACTIVE: SafetyError,
    P.ErrorCode.BAD_PARAMETER: ParameterError,
}


class SerialProjector(Projector):
    """The projector on a serial port (CDC-ACM on hardware, a pty in the simulator).

    ``timeout_s``: per-try response timeout; ``retries``: resends per request;
    ``heartbeat_s``: heartbeat period (the watchdog is set to ``watchdog_ms``).
    """

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = 1_000_000,
        timeout_s: float = 0.25,
        retries: int = 16,
        heartbeat_s: float = 0.1,
        watchdog_ms: int = 1000,
        chunk_size: int = 32,
    ) -> None:
        super().__init__(f"projector@{port}", timeout_s=timeout_s)
        self.port = port
        self.retries = int(retries)
        if not (8 <= chunk_size <= P.MAX_PAYLOAD - P.UPLOAD_CHUNK_HEAD.size):
            raise ParameterError(f"upload chunk size {chunk_size} bytes is out of range")
        self.chunk_size = int(chunk_size)
        self.frames_per_message = max(1, self.chunk_size // 7)
        self._link = _Link(port, baudrate=baudrate)
        self._finalizer = weakref.finalize(self, _Link.close, self._link)
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self._lit: dict[int, bool] = {}
        try:
            self.version = self._hello()
            self.identity: P.Identity = self._identify()
            self.limits = self.identity.limits
            if not (self.limits.watchdog_min_ms <= watchdog_ms <= self.limits.watchdog_max_ms):
                raise ParameterError(
                    f"watchdog {watchdog_ms} ms is outside the unit's "
                    f"{self.limits.watchdog_min_ms}..{self.limits.watchdog_max_ms} ms"
                )
            self.set_watchdog(watchdog_ms)
            self.watchdog_ms = watchdog_ms
            if heartbeat_s * 1e3 * 2 > watchdog_ms:
                raise ParameterError(
                    f"heartbeat every {heartbeat_s * 1e3:.0f} ms cannot keep a "
                    f"{watchdog_ms} ms watchdog fed (need at most half)"
                )
            self._hb_thread = threading.Thread(
                target=_heartbeat_loop,
                args=(weakref.ref(self), self._link, heartbeat_s, self._hb_stop,
                      min(self.timeout_s, watchdog_ms / 4e3), watchdog_ms / 1e3),
                name=f"projector-heartbeat {port}",
                daemon=True,
            )
            self._hb_thread.start()
        except BaseException:
            self._close()
            raise

    # -- plumbing ----------------------------------------------------------------------------
    @property
    def counters(self) -> collections.Counter[str]:
        """Recovered link faults: serial_retries, serial_bad_frames, serial_timeouts, ..."""
        return self._link.counters

    @property
    def on_event(self) -> Callable[[ProjectorEvent], None] | None:
        return self._link.on_event

    @on_event.setter
    def on_event(self, cb: Callable[[ProjectorEvent], None] | None) -> None:
        self._link.on_event = cb

    def events(self) -> list[ProjectorEvent]:
        """Asynchronous events received since the last call (oldest first)."""
        out = []
        while self._link.events:
            out.append(self._link.events.popleft())
        return out

    def request(
        self,
        cmd: int,
        payload: bytes = b"",
        *,
        timeout_s: float | None = None,
        version: int = P.PROTOCOL_VERSION,
    ) -> bytes:
        """Send one raw request and return the response payload; a NAK raises.

        This bypasses the driver's own safety checks (the firmware's still apply): for tests
        and bring-up only.
        """
        self._check_open()
        msg = self._link.transact(
            cmd, payload, timeout_s=timeout_s or self.timeout_s, retries=self.retries, version=version
        )
        if msg.type == P.MsgType.NAK:
            code, detail, text = P.parse_nak(msg.payload)
            try:
                cname = P.Cmd(cmd).name
            except ValueError:
                cname = f"0x{cmd:02x}"
            ename = code.name.lower() if isinstance(code, P.ErrorCode) else str(code)
            err = _NAK_ERRORS.get(int(code), ProtocolError)
            e = err(
                f"projector refused {cname}: {text or ename} (error {ename}, detail {detail})",
                code=ename if err is ProtocolError else None,
            )
            e.nak_code = int(code)  # type: ignore[attr-defined]
            e.nak_detail = int(detail)  # type: ignore[attr-defined]
            raise e
        return msg.payload

    def _hello(self) -> int:
        reply = self.request(P.Cmd.HELLO, P.HELLO.pack(min(P.SUPPORTED_VERSIONS), max(P.SUPPORTED_VERSIONS)))
        try:
            version, max_payload, _caps = P.HELLO_REPLY.unpack(reply)
        except Exception as exc:
            raise ProtocolError(f"malformed HELLO reply ({len(reply)} bytes)") from exc
        if version not in P.SUPPORTED_VERSIONS:
            raise ProtocolError(
                f"projector chose protocol version {version}, the driver speaks {P.SUPPORTED_VERSIONS}",
                code="version",
            )
        self.max_payload = min(int(max_payload), P.MAX_PAYLOAD)
        return int(version)

    # -- role API ----------------------------------------------------------------------------
    def _identify(self) -> P.Identity:
        return P.Identity.unpack(self.request(P.Cmd.IDENTIFY))

    def _status(self) -> P.Status:
        return P.Status.unpack(self.request(P.Cmd.STATUS))

    def _upload_profile(self, slot: int, profile: np.ndarray) -> int:
        if not (0 <= slot < self.identity.slots):
            raise ParameterError(f"pattern slot {slot} is outside 0..{self.identity.slots - 1}")
        prof = np.asarray(profile)
        if prof.shape != (self.identity.width,):
            raise ParameterError(f"profile has {prof.shape} columns, the projector has {self.identity.width}")
        fmt, data = pack_profile(prof)
        crc = crc32(data)
        self.request(P.Cmd.UPLOAD_BEGIN, P.UPLOAD_BEGIN.pack(slot, fmt, prof.size, len(data), crc))
        step = min(self.chunk_size, self.max_payload - P.UPLOAD_CHUNK_HEAD.size)
        for off in range(0, len(data), step):
            self.request(P.Cmd.UPLOAD_CHUNK, P.UPLOAD_CHUNK_HEAD.pack(slot, off) + data[off : off + step])
        (back,) = P.UPLOAD_END_REPLY.unpack(self.request(P.Cmd.UPLOAD_END, P.SLOT.pack(slot)))
        if back != crc:
            raise ProtocolError(
                f"pattern slot {slot}: CRC read back 0x{back:08x}, sent 0x{crc:08x}", code="crc"
            )
        self._lit[slot] = bool(np.any(prof))
        return crc

    def pattern_crc(self, slot: int) -> int | None:
        """CRC32 of the pattern stored in ``slot`` (None when empty)."""
        self._check_open()
        _s, fmt, _w, _n, crc = P.PATTERN_INFO_REPLY.unpack(
            self.request(P.Cmd.PATTERN_INFO, P.SLOT.pack(slot))
        )
        return None if fmt == 0 else int(crc)

    def note_slot(self, slot: int, profile: np.ndarray) -> None:
        """Record what a slot holds (already on the device) for the driver's safety checks."""
        self._lit[slot] = bool(np.any(profile))

    def check_sequence(self, period_us: int, frames: list[P.SeqFrame]) -> int:
        """Refuse (SafetyError) a sequence breaking the limits; returns its on-time (us)."""
        lim = self.limits
        if not frames:
            raise ParameterError("a sequence needs at least one frame")
        if len(frames) > self.identity.max_frames:
            raise ParameterError(f"{len(frames)} frames exceed the projector's {self.identity.max_frames}")
        on = 0
        for i, f in enumerate(frames):
            if not (0 <= f.slot < self.identity.slots):
                raise ParameterError(f"sequence frame {i}: slot {f.slot} does not exist")
            if f.exposure_us <= 0:
                raise ParameterError(f"sequence frame {i}: exposure {f.exposure_us} us must be > 0")
            if not self._lit.get(f.slot, True):
                continue
            off = period_us - f.exposure_us
            need = max(lim.min_off_us, f.exposure_us)
            if off < need:
                raise SafetyError(
                    f"sequence frame {i}: {f.exposure_us} us on in a {period_us} us period leaves "
                    f"{off} us off, the eye-safety minimum is {need} us"
                )
            on += f.exposure_us
        if on > lim.max_on_time_us:
            raise SafetyError(
                f"sequence on-time {on} us exceeds the eye-safety limit {lim.max_on_time_us} us"
            )
        return on

    def configure_sequence(self, period_us: int, frames: list[P.SeqFrame]) -> int:
        """Load a sequence (checked against the limits first); returns its on-time in us."""
        self._check_open()
        on = self.check_sequence(period_us, frames)
        # short messages survive a noisy line far better than one long one
        for first in range(0, len(frames), self.frames_per_message):
            part = frames[first:first + self.frames_per_message]
            self.request(P.Cmd.CONFIGURE_SEQUENCE,
                         P.pack_sequence(period_us, part, first=first, total=len(frames)))
        return on

    def set_laser_current(self, milliamps: int) -> None:
        """Set the laser drive current (mA); above the unit's limit raises SafetyError."""
        self._check_open()
        if not isinstance(milliamps, (int, np.integer)) or milliamps < 0:
            raise ParameterError(f"laser current {milliamps!r} mA must be a non-negative integer")
        if milliamps > self.limits.max_current_ma:
            raise SafetyError(
                f"laser current {milliamps} mA exceeds the eye-safety limit {self.limits.max_current_ma} mA"
            )
        self.request(P.Cmd.SET_LASER_CURRENT, P.U16.pack(int(milliamps)))

    def set_watchdog(self, ms: int) -> None:
        self._check_open()
        self.request(P.Cmd.SET_WATCHDOG, P.U16.pack(int(ms)))

    def arm(self) -> None:
        self._check_open()
        self.request(P.Cmd.ARM)

    def disarm(self) -> None:
        self._check_open()
        self.request(P.Cmd.DISARM)

    def start(self, *, cooldown_wait_s: float = 2.0) -> None:
        """Start the armed sequence, waiting out a duty-cycle cooldown up to ``cooldown_wait_s``."""
        self._check_open()
        deadline = time.monotonic() + cooldown_wait_s
        while True:
            try:
                self.request(P.Cmd.START)
                return
            except ProtocolError as exc:
                if getattr(exc, "nak_code", None) != P.ErrorCode.COOLDOWN:
                    raise
                wait = getattr(exc, "nak_detail", 10_000) / 1e6 + 0.002
                if time.monotonic() + wait > deadline:
                    raise
                time.sleep(wait)

    def stop(self) -> None:
        self._check_open()
        self.request(P.Cmd.STOP)

    def clear_faults(self, mask: int = 0xFFFFFFFF) -> P.Status:
        """Clear latched faults whose cause is gone; returns the status afterwards."""
        self._check_open()
        self.request(P.Cmd.CLEAR_FAULTS, P.U32.pack(mask))
        return self._status()

    def heartbeat(self) -> None:
        self._check_open()
        self.request(P.Cmd.HEARTBEAT)

    def stop_heartbeat(self) -> None:
        """Stop feeding the watchdog (tests / deliberate host-loss drills)."""
        self._hb_stop.set()
        if self._hb_thread is not None and self._hb_thread is not threading.current_thread():
            self._hb_thread.join(timeout=2.0)

    def _close(self) -> None:
        self._hb_stop.set()
        try:
            if self._link.error is None:
                self._link.transact(P.Cmd.DISARM, timeout_s=0.05, retries=1)
        except Exception:
            pass
        if self._hb_thread is not None and self._hb_thread is not threading.current_thread():
            self._hb_thread.join(timeout=2.0)
        self._finalizer()
