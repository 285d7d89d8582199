"""A hostile projector: the client must answer any reply bytes with a ScannerError (timeout or
protocol), never another exception or a hang."""

from __future__ import annotations

import os
import pty
import select
import threading
import tty

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scanner.errors import ScannerError
from scanner.projector import SerialProjector
from scanner.projector import protocol as P  # noqa: N812

pytestmark = pytest.mark.timeout(300)


class Hostile:
    """Answers every chunk the host writes with ``reply`` (then valid frames if ``then_valid``)."""

    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.reply = b""
        self.stop = threading.Event()
        self.t = threading.Thread(target=self.run, daemon=True)
        self.t.start()

    def run(self) -> None:
        while not self.stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.01)
            if r:
                try:
                    os.read(self.master, 4096)
                    os.write(self.master, self.reply)
                except OSError:
                    return

    def close(self) -> None:
        self.stop.set()
        self.t.join(timeout=2)
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture(scope="module")
def hostile():
    h = Hostile()
    yield h
    h.close()


def _frames(seq: int) -> st.SearchStrategy[bytes]:
    """Well-framed responses with the right sequence number and arbitrary payloads."""
    return st.builds(lambda t, cmd, p: P.encode_message(P.Message(P.MsgType(t), seq, cmd, p)),
                     st.sampled_from([2, 3, 4]), st.integers(0, 255), st.binary(max_size=80))


@settings(max_examples=40, deadline=None)
@given(st.one_of(st.binary(max_size=300), _frames(1), st.lists(_frames(1), max_size=3).map(b"".join)))
def test_client_survives_any_reply(hostile: Hostile, reply: bytes) -> None:
    hostile.reply = reply
    try:
        proj = SerialProjector(hostile.path, timeout_s=0.02, retries=1)
    except ScannerError:
        return  # refused cleanly (timeout, protocol, version, bad parameter ...)
    proj.close()
