"""An asyncio serial port by pyserial URL, read on the event loop or by one dedicated thread.

URLs are pyserial's (``serial.serial_for_url``): a device or pty path (``/dev/ttyACM0``,
``/dev/pts/3``, a symlink to either), ``socket://127.0.0.1:PORT``, ``loop://``. A path is read
by the event loop itself (``loop.add_reader`` on its file descriptor, non-blocking reads of
what is there), so a read costs one wake-up of the loop and no thread hand-over; a
``scheme://`` URL (``loop://`` has no file descriptor) is read by a thread, which hands each
read to the loop.

Every read is delivered as a :class:`Chunk`: the bytes and the time the read returned, both
as :func:`quadlocd.io.clock.now` (s, UNIX: the estimation time base) and ``time.monotonic()`` (s, for
health and ages); on the event loop that is when the loop woke up for the readable port, as
the flight-controller link stamps its datagrams. Chunks come either one by one from
:meth:`SerialPort.read` or, cheaper, each straight to a callback while :meth:`SerialPort.deliver`
runs. The port counts as gone (:class:`~quadlocd.core.errors.DeviceGoneError`) on a read
error, on end of file (a closed socket, a hung-up pty, an unplugged USB device) and, for a
path, when the path no longer leads to the device that was opened (deleted, or now a symlink
to another device), checked whenever the port has been silent for ``poll_s``.

A consumer that knows its next bytes are of no use before the ``n``-th of them (the rest of a
frame whose length is in its header) says so with :meth:`SerialPort.wake_after`: a tty read by
the event loop then sets its termios VMIN to ``n`` (VTIME 0), and the kernel's line discipline
reports the port readable only once ``n`` bytes are waiting (reads stay non-blocking). One
wake-up when the frame's last byte arrives replaces one per piece of it, and the chunk is
stamped then, so a frame's stamp is still the arrival of the read that completed it. Some
USB-serial drivers (``ftdi_sio``) talk to the adapter on every termios change, a blocking
request of a millisecond or more: a change slower than ``MAX_HINT_COST_S`` switches the hint
off for that port (logged once, ``serial_wake_hint_off``), back to a wake-up per read.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import termios
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import serial
import structlog

from quadlocd.core.errors import DeviceGoneError
from quadlocd.io import clock

POLL_S = 0.05
"""Read timeout of the reader thread, s: how often a silent port checks its path and stop flag."""
MAX_CHUNK = 4096
"""Most bytes delivered in one :class:`Chunk`."""
MAX_WAKE_AFTER = 255
"""Largest byte count :meth:`SerialPort.wake_after` can wait for (VMIN is one byte)."""
MAX_HINT_COST_S = 0.0005
"""A termios change slower than this (s) turns :meth:`SerialPort.wake_after` off for the port."""

_log = structlog.get_logger(__name__)


@dataclass(frozen=True, slots=True)
class Chunk:
    """Bytes from one read, stamped when it returned: ``t`` by :func:`~quadlocd.io.clock.now`, ``t_monotonic``."""

    t: float
    t_monotonic: float
    data: bytes


def _is_path(url: str) -> bool:
    """True for a filesystem path (a device, a pty or a symlink), False for ``scheme://`` URLs."""
    return "://" not in url


class SerialPort:
    """An open serial port; create with :meth:`open`, read with :meth:`read` or :meth:`deliver`, end with
    :meth:`close`."""

    def __init__(self, url: str, port: serial.Serial, poll_s: float = POLL_S) -> None:
        """Start reading an opened ``port`` (use :meth:`open`); a silent path is checked every ``poll_s`` (s)."""
        self.url = url
        self._port = port
        self._poll_s = poll_s
        self._loop = asyncio.get_running_loop()
        self._queue: asyncio.Queue[Chunk | DeviceGoneError] = asyncio.Queue()
        self._on_chunk: Callable[[Chunk], None] | None = None
        self._lost: asyncio.Future[None] | None = None
        self._stop = threading.Event()
        self._done = asyncio.Event()
        self._error: DeviceGoneError | None = None
        self._identity: tuple[int, int] | None = None
        self._fd: int | None = None
        self._thread: threading.Thread | None = None
        self._check: asyncio.TimerHandle | None = None
        self._last_read = time.monotonic()
        self._termios: list[Any] | None = None  # the tty's attributes as opened
        self._wake_after = 1
        if _is_path(url):
            fd = port.fileno()
            st = os.fstat(fd)
            self._identity = (st.st_dev, st.st_ino)
            os.set_blocking(fd, False)  # pyserial opens it so; its reads only poll
            self._fd = fd
            try:
                self._termios = termios.tcgetattr(fd)
            except termios.error:  # not a tty: wake_after does nothing
                self._termios = None
            self._loop.add_reader(fd, self._readable)
            self._check = self._loop.call_later(poll_s, self._check_silent)
        else:
            self._thread = threading.Thread(target=self._reader, name=f"serial {url}", daemon=True)
            self._thread.start()

    @classmethod
    async def open(cls, url: str, baud: int, poll_s: float = POLL_S) -> SerialPort:
        """Open ``url`` at ``baud`` bit/s (ignored by ptys, sockets, USB CDC) and start reading.

        Raises :class:`DeviceGoneError` when the port cannot be opened.
        """
        try:
            port = await asyncio.to_thread(serial.serial_for_url, url, baudrate=baud, timeout=poll_s)
        except (OSError, ValueError) as e:  # serial.SerialException is an OSError
            raise DeviceGoneError(f"{url}: cannot open: {e}") from e
        return cls(url, port, poll_s)

    async def read(self) -> Chunk:
        """The next chunk of bytes, in order; raises :class:`DeviceGoneError` once the port is gone."""
        if self._error is not None:
            raise DeviceGoneError(str(self._error))
        item = await self._queue.get()
        if isinstance(item, DeviceGoneError):
            self._error = item
            raise item
        return item

    async def deliver(self, on_chunk: Callable[[Chunk], None]) -> None:
        """Call ``on_chunk`` on the event loop with every chunk, in order (those not yet read first), until the
        port is gone; then raise :class:`DeviceGoneError`, or what ``on_chunk`` raised."""
        if self._error is not None:
            raise DeviceGoneError(str(self._error))
        lost: asyncio.Future[None] = self._loop.create_future()
        self._lost, self._on_chunk = lost, on_chunk
        while not self._queue.empty() and not lost.done():
            self._sink(self._queue.get_nowait())
        try:
            await lost
        finally:
            self._on_chunk = None
            self._lost = None

    def wake_after(self, n: int) -> None:
        """Until called again, wake up for the port only once ``n`` bytes (1..255) are waiting; 1: for every byte.

        A hint (module docstring): it does nothing for a port read by a thread or one that is not a
        tty. The consumer must only ask for bytes it cannot use before the last of them arrives.
        """
        if not 1 <= n <= MAX_WAKE_AFTER:
            raise ValueError(f"wake_after needs 1..{MAX_WAKE_AFTER} bytes, got {n}")
        if n == self._wake_after or self._termios is None or self._fd is None:
            return
        self._wake_after = n
        attrs = self._termios
        cc = list(attrs[6])
        if n > 1:
            cc[termios.VMIN], cc[termios.VTIME] = n, 0  # VTIME 0: with a VTIME, poll ignores VMIN
        start = time.perf_counter()
        with contextlib.suppress(termios.error):  # a vanished device: the next read reports it
            termios.tcsetattr(self._fd, termios.TCSANOW, [*attrs[:6], cc])
        took = time.perf_counter() - start
        if took > MAX_HINT_COST_S:
            # Some USB-serial drivers (ftdi_sio) send a blocking control request for every termios change:
            # on the event loop that costs more than the wake-ups it spares. Back to a wake-up per read.
            with contextlib.suppress(termios.error):
                termios.tcsetattr(self._fd, termios.TCSANOW, attrs)
            self._termios = None
            self._wake_after = 1
            _log.info("serial_wake_hint_off", port=self.url, tcsetattr_ms=round(took * 1e3, 3))

    def write(self, data: bytes) -> None:
        """Write ``data`` (a small synchronous write); raises :class:`DeviceGoneError` on failure."""
        try:
            self._port.write(data)
        except (OSError, ValueError) as e:  # ValueError: the reader thread already closed the port
            raise DeviceGoneError(f"{self.url}: write failed: {e}") from e

    async def close(self) -> None:
        """Stop reading (the thread within ``poll_s``) and close the port; idempotent.

        Later reads raise :class:`DeviceGoneError`.
        """
        self._stop.set()
        if self._error is None:
            self._error = DeviceGoneError(f"{self.url}: closed")
        if self._lost is not None and not self._lost.done():
            self._lost.set_exception(self._error)
        if self._thread is None:
            self._stop_loop_reader()
        await self._done.wait()

    # -- both readers, on the event loop --------------------------------------------------------

    def _sink(self, item: Chunk | DeviceGoneError) -> None:
        """Hand ``item`` to :meth:`deliver`'s callback (a failure of which ends the delivery), or queue it."""
        on_chunk, lost = self._on_chunk, self._lost
        if lost is None:
            self._queue.put_nowait(item)
        elif isinstance(item, DeviceGoneError):
            self._error = item
            if not lost.done():
                lost.set_exception(item)
        elif on_chunk is not None:
            try:
                on_chunk(item)
            except Exception as e:  # a bug in the callback: the owner treats it like a lost port
                if not lost.done():
                    lost.set_exception(e)
                self._on_chunk = None

    # -- the event-loop reader (paths) ----------------------------------------------------------

    def _readable(self) -> None:
        """add_reader callback: read what the port holds (up to MAX_CHUNK), stamped with the wake-up time."""
        assert self._fd is not None
        t, t_monotonic = clock.now(), time.monotonic()
        try:
            data = os.read(self._fd, MAX_CHUNK)
        except BlockingIOError:
            return
        except OSError as e:
            self._gone(str(e))
            return
        if not data:
            self._gone("end of file")
            return
        self._last_read = t_monotonic
        self._sink(Chunk(t, t_monotonic, data))

    def _check_silent(self) -> None:
        """Every ``poll_s``: a port silent that long must still be the device that was opened."""
        if time.monotonic() - self._last_read >= self._poll_s and (lost := self._path_lost()) is not None:
            self._gone(lost)
            return
        self._check = self._loop.call_later(self._poll_s, self._check_silent)

    def _path_lost(self) -> str | None:
        """Why the path no longer leads to the opened device, or None if it still does."""
        if self._identity is None:
            return None
        try:
            st = os.stat(self.url)
        except OSError as e:
            return f"path vanished ({e.strerror})"
        if (st.st_dev, st.st_ino) != self._identity:
            return "path now leads to another device"
        return None

    def _gone(self, why: str) -> None:
        """The port is gone: stop reading it and tell the reader."""
        if not self._stop.is_set():
            self._sink(DeviceGoneError(f"{self.url}: {why}"))
        self._stop_loop_reader()

    def _stop_loop_reader(self) -> None:
        """Unwatch the file descriptor and close the port (idempotent)."""
        if self._fd is not None:
            self._loop.remove_reader(self._fd)
            self.wake_after(1)  # leave the tty as it was opened
            self._fd = None
            if self._check is not None:
                self._check.cancel()
            with contextlib.suppress(OSError):
                self._port.close()
        self._done.set()

    # -- the reader thread (scheme:// URLs) -----------------------------------------------------

    def _post(self, item: Chunk | DeviceGoneError) -> bool:
        """Hand ``item`` to the event loop; False if the loop is gone."""
        try:
            self._loop.call_soon_threadsafe(self._sink, item)
        except RuntimeError:  # the event loop is closed
            return False
        return True

    def _reader(self) -> None:
        """The thread: read, stamp, hand over; on any failure post DeviceGoneError and end."""
        port = self._port
        try:
            while not self._stop.is_set():
                try:
                    first = port.read(1)
                    if not first:
                        continue
                    t, t_monotonic = clock.now(), time.monotonic()
                    data = first
                    # take what is already there (pyserial's socket:// counts only 0 or 1 waiting)
                    while len(data) < MAX_CHUNK and (waiting := port.in_waiting):
                        data += port.read(min(waiting, MAX_CHUNK - len(data)))
                except (OSError, ValueError) as e:
                    if not self._stop.is_set():
                        self._post(DeviceGoneError(f"{self.url}: {e}"))
                    return
                if not self._post(Chunk(t, t_monotonic, data)):
                    return
        finally:
            with contextlib.suppress(OSError):
                port.close()
            with contextlib.suppress(RuntimeError):  # the event loop is closed
                self._loop.call_soon_threadsafe(self._done.set)
