"""SerialPort on a real pseudo-terminal: read by the event loop itself, chunks to a callback or by read()."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import termios
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from quadlocd.core.errors import DeviceGoneError
from quadlocd.io.serial import Chunk, SerialPort


@pytest.fixture
def pty(tmp_path: Path) -> Iterator[tuple[int, Path]]:
    """A raw pty: (master fd, symlink to the slave), as a udev alias leads to /dev/ttyACM0."""
    master, slave = os.openpty()
    tty.setraw(slave)
    link = tmp_path / "hedgehog"
    os.symlink(os.ttyname(slave), link)
    yield master, link
    for fd in (master, slave):
        with contextlib.suppress(OSError):
            os.close(fd)


async def until(cond: object, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():  # type: ignore[operator]
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.005)


def test_a_path_is_read_on_the_event_loop_in_order_and_stamped(pty: tuple[int, Path]) -> None:
    master, link = pty

    async def main() -> None:
        port = await SerialPort.open(str(link), 115200)
        assert not [t for t in threading.enumerate() if t.name.startswith("serial")]  # no reader thread
        got: list[Chunk] = []
        on_loop: list[bool] = []
        loop_thread = threading.get_ident()

        def on_chunk(chunk: Chunk) -> None:
            on_loop.append(threading.get_ident() == loop_thread)
            got.append(chunk)

        delivery = asyncio.create_task(port.deliver(on_chunk))
        sent = b""
        for k in range(20):
            before = time.time()
            data = bytes([k]) * (k + 1)
            os.write(master, data)
            sent += data
            n = len(sent)
            await until(lambda: sum(len(c.data) for c in got) == n)  # noqa: B023 (awaited here)
            assert before <= got[-1].t <= time.time()
            assert abs((time.time() - got[-1].t) - (time.monotonic() - got[-1].t_monotonic)) < 0.01
        assert b"".join(c.data for c in got) == sent and all(on_loop)
        assert all(a.t <= b.t for a, b in itertools.pairwise(got))
        delivery.cancel()
        await asyncio.gather(delivery, return_exceptions=True)
        await port.close()
        with pytest.raises(DeviceGoneError, match="closed"):
            await port.read()

    asyncio.run(asyncio.wait_for(main(), 10))


def test_chunks_read_before_delivery_starts_come_first_then_hang_up_ends_it(pty: tuple[int, Path]) -> None:
    master, link = pty

    async def main() -> None:
        port = await SerialPort.open(str(link), 115200)
        os.write(master, b"first")
        first = await port.read()
        assert first.data == b"first"
        os.write(master, b"queued")
        await asyncio.sleep(0.1)  # read by the loop, queued: nobody is delivering yet
        got: list[bytes] = []
        delivery = asyncio.create_task(port.deliver(lambda c: got.append(c.data)))
        await until(lambda: got == [b"queued"])
        os.write(master, b"live")
        await until(lambda: got == [b"queued", b"live"])
        os.close(master)  # the device hangs up
        with pytest.raises(DeviceGoneError):
            await asyncio.wait_for(delivery, 5)
        await port.close()

    asyncio.run(asyncio.wait_for(main(), 10))


def test_a_failing_callback_ends_the_delivery_with_its_error(pty: tuple[int, Path]) -> None:
    master, link = pty

    def broken(chunk: Chunk) -> None:
        raise ZeroDivisionError(chunk.data)

    async def main() -> None:
        port = await SerialPort.open(str(link), 115200)
        delivery = asyncio.create_task(port.deliver(broken))
        await asyncio.sleep(0.05)
        os.write(master, b"x")
        with pytest.raises(ZeroDivisionError):
            await asyncio.wait_for(delivery, 5)
        await port.close()

    asyncio.run(asyncio.wait_for(main(), 10))


def test_a_silent_port_whose_path_vanishes_is_gone(pty: tuple[int, Path]) -> None:
    _, link = pty

    async def main() -> None:
        port = await SerialPort.open(str(link), 115200, poll_s=0.02)
        delivery = asyncio.create_task(port.deliver(lambda c: None))
        await asyncio.sleep(0.05)
        assert not delivery.done()
        link.unlink()
        with pytest.raises(DeviceGoneError, match="path vanished"):
            await asyncio.wait_for(delivery, 5)
        await port.close()

    asyncio.run(asyncio.wait_for(main(), 10))


def test_wake_after_holds_the_wakeup_until_that_many_bytes_wait_then_restores_the_tty(
        pty: tuple[int, Path]) -> None:
    master, link = pty

    async def main() -> None:
        port = await SerialPort.open(str(link), 115200)
        got: list[Chunk] = []
        delivery = asyncio.create_task(port.deliver(got.append))
        port.wake_after(10)
        os.write(master, b"12345")
        os.write(master, b"6789")
        await asyncio.sleep(0.1)
        assert got == []  # 9 of 10 bytes: the kernel does not report the port readable
        before = time.time()
        os.write(master, b"0")
        await until(lambda: got)
        assert [c.data for c in got] == [b"1234567890"] and got[0].t >= before  # one read, stamped at the last byte
        port.wake_after(1)
        os.write(master, b"a")
        await until(lambda: len(got) == 2)
        assert got[1].data == b"a"
        port.wake_after(3)
        os.write(master, b"bc")
        await asyncio.sleep(0.05)
        assert len(got) == 2
        port.wake_after(2)  # lowering the count below what waits wakes the loop at once
        await until(lambda: len(got) == 3)
        assert got[2].data == b"bc"
        port.wake_after(200)
        await port.close()
        delivery.cancel()
        await asyncio.gather(delivery, return_exceptions=True)

    asyncio.run(asyncio.wait_for(main(), 10))
    # closing restored the tty as pyserial opened it (VMIN 0, VTIME 0: a read returns what is there)
    slave = os.open(link, os.O_RDWR | os.O_NOCTTY)
    try:
        cc = termios.tcgetattr(slave)[6]
        assert (cc[termios.VMIN], cc[termios.VTIME]) == (0, 0)
    finally:
        os.close(slave)


def test_wake_after_checks_its_count_and_is_a_no_op_without_a_tty() -> None:
    async def main() -> None:
        port = await SerialPort.open("loop://", 115200)
        with pytest.raises(ValueError):
            port.wake_after(0)
        with pytest.raises(ValueError):
            port.wake_after(256)
        port.wake_after(5)  # read by a thread: nothing to set
        port.write(b"x")
        assert (await asyncio.wait_for(port.read(), 2.0)).data == b"x"
        await port.close()

    asyncio.run(main())


def test_a_driver_whose_termios_changes_are_slow_gets_a_wakeup_per_read_instead(
        pty: tuple[int, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    """ftdi_sio sends a blocking USB request for every termios change: the hint must not block the loop each frame."""
    master, link = pty
    real = termios.tcsetattr
    calls: list[int] = []

    def slow_tcsetattr(fd: int, when: int, attrs: Any) -> None:
        calls.append(fd)
        time.sleep(0.002)  # what a USB control transfer costs
        real(fd, when, attrs)

    async def main() -> None:
        port = await SerialPort.open(str(link), 115200)
        got: list[Chunk] = []
        delivery = asyncio.create_task(port.deliver(got.append))
        monkeypatch.setattr(termios, "tcsetattr", slow_tcsetattr)
        port.wake_after(10)
        assert len(calls) == 2  # the change, then the attributes as opened put back
        port.wake_after(7)
        port.wake_after(30)
        assert len(calls) == 2  # off for this port from then on
        os.write(master, b"12345")
        await until(lambda: got)  # readable at the first byte again, not after 10
        assert got[0].data == b"12345"
        await port.close()
        delivery.cancel()
        await asyncio.gather(delivery, return_exceptions=True)

    asyncio.run(asyncio.wait_for(main(), 10))
