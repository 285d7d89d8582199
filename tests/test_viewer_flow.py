"""The viewer's per-browser flow control (scanner.viewer.server.Channel), without a browser."""

from __future__ import annotations

import asyncio

from scanner.viewer.server import MAX_UNACKED, Channel


class _FakeSocket:
    closed = False

    def __init__(self) -> None:
        self.sent: list[bytes | str] = []

    async def send_bytes(self, b: bytes) -> None:
        self.sent.append(b)

    async def send_str(self, s: str) -> None:
        self.sent.append(s)


def test_binary_packets_wait_for_the_pages_ack_text_does_not() -> None:
    async def run() -> list[bytes | str]:
        ws = _FakeSocket()
        ch = Channel(ws)  # type: ignore[arg-type]
        pump = asyncio.create_task(ch.pump())
        for i in range(5):
            ch.put("cloud", b"cloud%d" % i)
            ch.put("preview", b"preview%d" % i)
            ch.put("event", f"event{i}")
            await asyncio.sleep(0.01)
        sent_before_ack = list(ws.sent)
        ch.ack()
        await asyncio.sleep(0.01)
        ch.ack()
        await asyncio.sleep(0.01)
        pump.cancel()
        return sent_before_ack, list(ws.sent)

    before, after = asyncio.run(run())
    assert [m for m in before if isinstance(m, str)] == [f"event{i}" for i in range(5)]
    binary = [m for m in before if isinstance(m, bytes)]
    assert len(binary) == MAX_UNACKED == 2
    # after two acks: the newest cloud and preview, the ones in between never sent
    assert [m for m in after if isinstance(m, bytes)][2:] == [b"cloud4", b"preview4"] or \
        [m for m in after if isinstance(m, bytes)][2:] == [b"preview4", b"cloud4"]


def test_one_ack_message_can_acknowledge_a_frames_packets() -> None:
    async def run() -> tuple[int, list[bytes | str]]:
        ws = _FakeSocket()
        ch = Channel(ws)  # type: ignore[arg-type]
        pump = asyncio.create_task(ch.pump())
        ch.put("cloud", b"c0")
        ch.put("preview", b"p0")
        await asyncio.sleep(0.01)
        ch.put("cloud", b"c1")
        ch.put("preview", b"p1")
        await asyncio.sleep(0.01)
        held = len(ws.sent)
        ch.ack(2)  # the page drew both in one frame
        await asyncio.sleep(0.01)
        pump.cancel()
        return held, list(ws.sent)

    held, sent = asyncio.run(run())
    assert held == 2 and sorted(sent[2:]) == [b"c1", b"p1"]
