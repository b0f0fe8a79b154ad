"""Marvelmind session against real pseudo-terminals and a real TCP socket (pyserial socket://).

The fake hedgehog writes frames built with the codec's encoders (whose layouts the codec's
unit tests check against hand-worked vectors) plus garbage into a pty master; the session
reads the slave through a symlink, as it would read /dev/ttyACM0 or a udev alias.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import random
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from quadlocd.core.errors import DeviceGoneError
from quadlocd.core.events import HedgePositionEvent, RangesEvent, SensorEvent
from quadlocd.devices.marvelmind import MarvelmindSession
from quadlocd.devices.reconnect import LinkState
from quadlocd.io.serial import SerialPort
from quadlocd.protocols.marvelmind import (
    FLAG_TIMESTAMP_MS,
    POSITION_CODES,
    MarvelmindDecoder,
    encode_hedge_position_mm,
    encode_raw_distances,
)
from tests.integration.devices.waiting import wait_until

LATENCY_S = 0.05
HEDGE = 7


def position(k: int) -> tuple[int, int, int]:
    """Map-frame position in mm of frame k (distinct per k)."""
    return 1000 + k, -2000 - 3 * k, 500 + 7 * k


def distances(k: int) -> list[tuple[int, int]]:
    return [(1, 2000 + k), (2, 3500 + 2 * k), (4, 1234)]


class FakeHedge:
    """A pty pair behind a symlink; writes frames numbered k (timestamp = 1000 * k ms)."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.written = bytearray()
        self.t_write: dict[int, float] = {}
        self._rng = random.Random(1)
        self._open()

    def _open(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        os.symlink(os.ttyname(self.slave), self.link)

    def send(self, k: int) -> None:
        garbage = bytes(self._rng.randrange(256) for _ in range(self._rng.randrange(12)))
        data = (garbage + encode_hedge_position_mm(1000 * k, *position(k), FLAG_TIMESTAMP_MS, HEDGE)
                + encode_raw_distances(HEDGE, distances(k), 1000 * k))
        t = time.time()
        try:
            n = os.write(self.master, data)
        except BlockingIOError:
            return
        assert n == len(data)
        self.t_write[k] = t
        self.written += data

    def unplug(self) -> None:
        """The device vanishes: the pty hangs up and the path disappears."""
        os.unlink(self.link)
        os.close(self.master)
        os.close(self.slave)

    def swap(self) -> None:
        """The path silently leads to a new device; the old one stays open but says nothing."""
        os.unlink(self.link)
        self.old = (self.master, self.slave)
        self._open()

    def plug(self) -> None:
        self._open()

    def close(self) -> None:
        for fd in (self.master, self.slave, *getattr(self, "old", ())):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self.link.is_symlink():
            os.unlink(self.link)


def check_events(events: list[SensorEvent], hedge: FakeHedge, ks: range) -> None:
    """Each frame k in ks produced exactly its position and ranges, stamped plausibly."""
    pos = {round(e.t_source): e for e in events if isinstance(e, HedgePositionEvent)}
    rng = {round(e.t_source): e for e in events if isinstance(e, RangesEvent)}
    for k in ks:
        p, r = pos[k], rng[k]
        np.testing.assert_allclose(p.p_m, np.array(position(k)) / 1000.0, rtol=1e-12)
        assert p.hedge_address == HEDGE and p.flags == FLAG_TIMESTAMP_MS and p.t_source == k
        assert [a for a, _ in r.ranges] == [a for a, _ in distances(k)] and r.hedge_address == HEDGE
        np.testing.assert_allclose([d for _, d in r.ranges], [d / 1000.0 for _, d in distances(k)], rtol=1e-12)
        for e in (p, r):
            arrival = e.t + LATENCY_S
            assert hedge.t_write[k] <= arrival < hedge.t_write[k] + 1.0, (k, arrival - hedge.t_write[k])


Reads = list[tuple[float, bytes]]


def recording_session(tmp_path: Path) -> tuple[FakeHedge, list[SensorEvent], Reads, MarvelmindSession]:
    """A fake hedgehog at ``tmp_path/ttyHEDGE`` and a session on it that keeps every event and every read."""
    hedge = FakeHedge(tmp_path / "ttyHEDGE")
    events: list[SensorEvent] = []
    chunks: Reads = []
    session = MarvelmindSession(str(hedge.link), 115200, lambda t, b: chunks.append((t, b)), events.append,
                                LATENCY_S)
    return hedge, events, chunks, session


def test_pty_data_unplug_replug_and_path_swap(tmp_path: Path) -> None:
    async def main() -> None:
        hedge, events, chunks, session = recording_session(tmp_path)
        task = asyncio.create_task(session.run())
        try:
            await wait_until(lambda: session.health.state is LinkState.CONNECTED, what="first connect")
            # 1. data flows; every byte reaches on_bytes exactly as written, in order
            for k in range(1, 16):
                hedge.send(k)
                await asyncio.sleep(0.01)
            await wait_until(lambda: sum(len(b) for _, b in chunks) == len(hedge.written), what="all bytes")
            assert b"".join(b for _, b in chunks) == bytes(hedge.written)
            assert all(t1 <= t2 for (t1, _), (t2, _) in itertools.pairwise(chunks))
            check_events(events, hedge, range(1, 16))
            assert session.health.counters["events"] == 30
            assert session.health.connects == 1 and session.health.reconnects == 0
            age = session.health.data_age_s()
            assert age is not None and 0.0 <= age < 1.0

            # 2. unplugged: the session notices, says so, and comes back by itself on replug
            hedge.unplug()
            await wait_until(lambda: session.health.failures >= 1, what="loss detected")
            assert session.health.state is not LinkState.CONNECTED
            assert session.health.last_error is not None
            hedge.plug()
            k = 100
            while session.health.reconnects < 1 or not any(e.t_source == k - 1 for e in events):
                hedge.send(k)
                k += 1
                await asyncio.sleep(0.02)
                assert k < 400, "no data after replug"
            assert session.health.state is LinkState.CONNECTED
            new = [j for j in range(100, k) if any(e.t_source == j for e in events)]
            check_events(events, hedge, range(new[0], k - 1))

            # 3. the path now leads to another device while the old one stays silent and open
            failures = session.health.failures
            hedge.swap()
            k = 500
            while session.health.reconnects < 2 or not any(e.t_source == k - 1 for e in events):
                hedge.send(k)
                k += 1
                await asyncio.sleep(0.02)
                assert k < 800, "no data after the path swap"
            assert session.health.failures == failures + 1
            assert "another device" in (session.health.last_error or "")
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            hedge.close()
        assert session.health.state is LinkState.STOPPED

    asyncio.run(asyncio.wait_for(main(), 20))


def test_missing_device_backs_off(tmp_path: Path) -> None:
    async def main() -> None:
        session = MarvelmindSession(str(tmp_path / "nothing"), 115200, lambda t, b: None, lambda e: None, 0.0)
        task = asyncio.create_task(session.run())
        await wait_until(lambda: session.health.failures >= 3, timeout=5.0, what="three failed opens")
        delay = session.health.retry_delay_s
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        assert session.health.connects == 0
        # the third delay is 0.2 s * 2**2 within the +-10 % jitter
        assert delay is not None and 0.72 <= delay <= 0.88
        assert "cannot open" in (session.health.last_error or "")

    asyncio.run(asyncio.wait_for(main(), 10))


def test_socket_url_eof_reconnects() -> None:
    async def main() -> None:
        connections = 0

        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            nonlocal connections
            connections += 1
            base = 1000 * connections
            for k in range(base, base + 15):  # pyserial discards what arrives while it opens: keep streaming
                writer.write(encode_hedge_position_mm(1000 * k, *position(k), FLAG_TIMESTAMP_MS, HEDGE))
                await writer.drain()
                await asyncio.sleep(0.02)
            writer.close()  # end of file for the session

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        events: list[SensorEvent] = []
        session = MarvelmindSession(f"socket://127.0.0.1:{port}", 115200, lambda t, b: None, events.append, 0.0)
        task = asyncio.create_task(session.run())
        try:
            await wait_until(lambda: any(2000 <= (e.t_source or 0) < 3000 for e in events), what="2nd connection")
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            server.close()
        assert any(1000 <= (e.t_source or 0) < 1015 for e in events)
        for e in events:
            assert isinstance(e, HedgePositionEvent)
            k = round(e.t_source or 0)
            np.testing.assert_allclose(e.p_m, np.array(position(k)) / 1000.0, rtol=1e-12)
        assert session.health.reconnects >= 1 and session.health.failures >= 1
        assert "socket disconnected" in (session.health.last_error or "")

    asyncio.run(asyncio.wait_for(main(), 10))


def test_serial_port_loop_url_round_trip() -> None:
    async def main() -> None:
        port = await SerialPort.open("loop://", 115200)
        before = time.time()
        port.write(b"hello, hedgehog")
        got = b""
        while len(got) < 15:
            chunk = await port.read()
            assert before <= chunk.t <= time.time()
            assert abs((time.time() - chunk.t) - (time.monotonic() - chunk.t_monotonic)) < 0.01
            got += chunk.data
        assert got == b"hello, hedgehog"
        await port.close()
        with pytest.raises(DeviceGoneError, match="closed"):
            await port.read()

    asyncio.run(asyncio.wait_for(main(), 5))


def test_one_wakeup_when_a_frame_can_be_complete_not_one_per_piece(tmp_path: Path) -> None:
    """The port wakes up once 7 bytes (a header and a CRC) can be there, then once the frame's rest is."""
    async def main() -> None:
        hedge, events, chunks, session = recording_session(tmp_path)
        task = asyncio.create_task(session.run())
        try:
            await wait_until(lambda: session.health.state is LinkState.CONNECTED, what="connect")
            frame = encode_raw_distances(HEDGE, distances(3), 3000)
            assert len(frame) == 39  # 5 header + 32 payload + 2 CRC (protocols.md 1.4, code 0x0004)
            os.write(hedge.master, frame[:3])
            await asyncio.sleep(0.05)
            assert chunks == []  # fewer bytes than any frame
            os.write(hedge.master, frame[3:23])
            await wait_until(lambda: len(chunks) == 1, what="the header read")
            assert chunks[0][1] == frame[:23] and events == []
            os.write(hedge.master, frame[23:30])
            await asyncio.sleep(0.05)
            assert len(chunks) == 1  # 9 of the frame's 16 missing bytes: no wake-up
            t_last = time.time()
            os.write(hedge.master, frame[30:])
            await wait_until(lambda: len(events) == 1, what="the frame")
            assert [b for _, b in chunks] == [frame[:23], frame[23:]]
            assert isinstance(events[0], RangesEvent) and events[0].t_source == 3
            assert t_last <= events[0].t + LATENCY_S < t_last + 0.5  # stamped when its last byte came
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            hedge.close()

    asyncio.run(asyncio.wait_for(main(), 10))


def test_a_frame_that_gives_no_event_waits_for_the_next_frame(tmp_path: Path) -> None:
    """With the owner decoding (the daemon), a skipped code's frame is read with the next frame's first bytes."""
    async def main() -> None:
        link = tmp_path / "ttyHEDGE"
        hedge = FakeHedge(link)
        decoder = MarvelmindDecoder()
        decoder.skip_events = POSITION_CODES
        events: list[SensorEvent] = []
        chunks: list[tuple[float, bytes]] = []

        def on_bytes(t: float, data: bytes) -> None:
            chunks.append((t, data))
            events.extend(decoder.feed_events(data, t))

        session = MarvelmindSession(str(link), 115200, on_bytes, events.append, 0.0, decode=False, decoder=decoder)
        task = asyncio.create_task(session.run())
        try:
            await wait_until(lambda: session.health.state is LinkState.CONNECTED, what="connect")
            fix = encode_hedge_position_mm(4000, *position(4), FLAG_TIMESTAMP_MS, HEDGE)
            ranges = encode_raw_distances(HEDGE, distances(4), 4000)
            os.write(hedge.master, fix[:10])
            await wait_until(lambda: len(chunks) == 1, what="the header read")
            os.write(hedge.master, fix[10:])
            await asyncio.sleep(0.05)
            assert len(chunks) == 1 and decoder.stats.frames == 0  # the fix is complete, but gives nothing
            t_ranges = time.time()
            os.write(hedge.master, ranges)
            await wait_until(lambda: bool(events), what="the ranges")
            assert [b for _, b in chunks] == [fix[:10], fix[10:] + ranges] and decoder.stats.frames == 2
            assert len(events) == 1 and isinstance(events[0], RangesEvent) and events[0].t >= t_ranges
            assert session.health.counters["frames"] == 2 and session.health.counters["events"] == 0
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            hedge.close()

    asyncio.run(asyncio.wait_for(main(), 10))
