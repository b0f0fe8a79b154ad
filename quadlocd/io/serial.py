"""An asyncio serial transport by pyserial URL, read by one dedicated thread.

URLs are pyserial's (``serial.serial_for_url``): a device or pty path (``/dev/ttyACM0``,
``/dev/pts/3``, a symlink to either), ``socket://127.0.0.1:PORT``, ``loop://``. A thread, not
the event loop's reader, does the reads because ``loop://`` has no file descriptor and
because the thread stamps each read the moment it returns, however busy the loop is.

Every read is delivered as a :class:`Chunk`: the bytes and the time the read returned, both
as :func:`quadlocd.io.clock.now` (s, UNIX: the estimation time base) and ``time.monotonic()`` (s, for
health and ages). The port counts as gone (:class:`~quadlocd.core.errors.DeviceGoneError`
from :meth:`SerialPort.read`) on a read error, on end of file (a closed socket, a hung-up
pty, an unplugged USB device) and, for a path, when the path no longer leads to the device
that was opened (deleted, or now a symlink to another device), checked whenever the port has
been silent for ``poll_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from dataclasses import dataclass

import serial

from quadlocd.core.errors import DeviceGoneError
from quadlocd.io import clock

POLL_S = 0.05
"""Read timeout of the reader thread, s: how often a silent port checks its path and stop flag."""
MAX_CHUNK = 4096
"""Most bytes delivered in one :class:`Chunk`."""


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
    """An open serial port; create with :meth:`open`, read with :meth:`read`, end with :meth:`close`."""

    def __init__(self, url: str, port: serial.Serial) -> None:
        """Start reading an opened ``port`` (use :meth:`open`)."""
        self.url = url
        self._port = port
        self._loop = asyncio.get_running_loop()
        self._queue: asyncio.Queue[Chunk | DeviceGoneError] = asyncio.Queue()
        self._stop = threading.Event()
        self._done = asyncio.Event()
        self._error: DeviceGoneError | None = None
        self._identity: tuple[int, int] | None = None
        if _is_path(url):
            st = os.fstat(port.fileno())
            self._identity = (st.st_dev, st.st_ino)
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
        return cls(url, port)

    async def read(self) -> Chunk:
        """The next chunk of bytes, in order; raises :class:`DeviceGoneError` once the port is gone."""
        if self._error is not None:
            raise DeviceGoneError(str(self._error))
        item = await self._queue.get()
        if isinstance(item, DeviceGoneError):
            self._error = item
            raise item
        return item

    def write(self, data: bytes) -> None:
        """Write ``data`` (a small synchronous write); raises :class:`DeviceGoneError` on failure."""
        try:
            self._port.write(data)
        except (OSError, ValueError) as e:  # ValueError: the reader thread already closed the port
            raise DeviceGoneError(f"{self.url}: write failed: {e}") from e

    async def close(self) -> None:
        """Stop the reader thread (within ``poll_s``) and close the port; idempotent.

        Later reads raise :class:`DeviceGoneError`.
        """
        self._stop.set()
        if self._error is None:
            self._error = DeviceGoneError(f"{self.url}: closed")
        await self._done.wait()

    # -- reader thread ------------------------------------------------------------------------

    def _post(self, item: Chunk | DeviceGoneError) -> bool:
        """Hand ``item`` to the event loop; False if the loop is gone."""
        try:
            self._loop.call_soon_threadsafe(self._queue.put_nowait, item)
        except RuntimeError:  # the event loop is closed
            return False
        return True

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

    def _reader(self) -> None:
        """The thread: read, stamp, hand over; on any failure post DeviceGoneError and end."""
        port = self._port
        try:
            while not self._stop.is_set():
                try:
                    first = port.read(1)
                    if not first:
                        lost = self._path_lost()
                        if lost is not None:
                            self._post(DeviceGoneError(f"{self.url}: {lost}"))
                            return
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
