"""The companion's simulated devices: a Marvelmind hedgehog on a pseudo-terminal, an SFM3000 bus.

:class:`FakeHedgehog` writes the simulated hedgehog's serial stream
(:func:`quadlocd.sim.recording.marvelmind_stream`: the encoded frames, chunked as a port
delivers them, the scenario's garbage included, nothing inside its ultrasonic outages) into
the master side of a pty at their simulated times; the daemon opens ``path``, a symlink to the
slave side, as it would ``/dev/marvelmind``. Unplugging closes the master (the daemon's reads
fail) and removes the link; plugging in again makes a new pty and a new link.

:class:`FakeSfm3000Bus` is the I2C bus with the sensor on it, at the level of
``smbus2.SMBus.i2c_rdwr`` (:class:`quadlocd.io.i2c.Bus`): it answers the soft reset, the
serial-number and start commands, gives the invalid first read after a start, and then the
simulated flow word of the current harness time; inside ``error_windows`` every transfer
fails with EIO, as a disturbed bus does.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import errno
import os
import threading
import tty
from pathlib import Path

import numpy as np
from smbus2 import i2c_msg

from quadlocd.io.clock import ScaledClock
from quadlocd.protocols.sfm3000 import encode_measurement

_I2C_M_RD = 0x0001
SERIAL_NUMBER = 0x1234ABCD
"""The fake sensor's serial number."""


class FakeHedgehog:
    """Writes ``reads`` ((time s from the flight start, bytes), sorted) to a pty linked at ``path``."""

    def __init__(self, reads: list[tuple[float, bytes]], clock: ScaledClock, start_unix_s: float, path: Path, *,
                 unplugged: list[tuple[float, float]] | None = None, t_end_s: float | None = None) -> None:
        self.reads = reads
        self.clock = clock
        self.start_unix_s = start_unix_s
        self.path = path
        self.unplugged = unplugged or []
        self.t_end_s = t_end_s
        self.bytes_written = 0
        self.bytes_dropped = 0
        self.plugs = 0
        self._master: int | None = None
        self._slave: int | None = None

    def plug(self) -> None:
        """A new pty, linked at :attr:`path`."""
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes pass as they are
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.path.with_name(self.path.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.path)
        self.plugs += 1

    def unplug(self) -> None:
        """Close the pty and remove the link, as a USB unplug does."""
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None

    def _is_unplugged(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.unplugged)

    async def run(self) -> None:
        """Write the stream until its end (or ``t_end_s``, or cancelled); unplug and replug on schedule."""
        if self._master is None:
            self.plug()
        try:
            for t, chunk in self.reads:
                if self.t_end_s is not None and t >= self.t_end_s:
                    break
                delay = self.clock.wall_delay(t - (self.clock() - self.start_unix_s))
                if delay > 0.0:
                    await asyncio.sleep(delay)
                out = self._is_unplugged(t)
                if out and self._master is not None:
                    self.unplug()
                elif not out and self._master is None:
                    self.plug()
                if self._master is not None:
                    self._write(chunk)
        finally:
            self.unplug()

    def _write(self, chunk: bytes) -> None:
        assert self._master is not None
        try:
            n = os.write(self._master, chunk)
        except BlockingIOError:  # nobody reads the port and its buffer is full: the bytes are lost
            n = 0
        except OSError:
            n = 0
        self.bytes_written += n
        self.bytes_dropped += len(chunk) - n


class Sfm3000Emulator:
    """The SFM3000's side of I2C transfers at ``address``, thread-safe: the start-measurement (0x1000) and
    read-serial-number (0x31AE) commands, the invalid first read after a start, NACKs for anything else.

    Subclasses say where each measurement comes from (:meth:`_measurement`, raw 16-bit; raise OSError for a
    NACK) and when the bus fails (:meth:`_bus_error`: every transfer then raises EIO, counted in ``errors``).
    """

    def __init__(self, address: int) -> None:
        self.address = address
        self.reads = 0
        self.errors = 0
        self._lock = threading.Lock()
        self._pointer = "none"
        self._first_pending = False

    def i2c_rdwr(self, *msgs: i2c_msg) -> None:
        with self._lock:
            for m in msgs:
                self._transfer(m)

    def close(self) -> None:
        """Nothing to release."""

    def _bus_error(self) -> bool:
        return False

    def _measurement(self) -> int:
        raise NotImplementedError

    def _transfer(self, m: i2c_msg) -> None:
        if self._bus_error():
            self.errors += 1
            raise OSError(errno.EIO, "Input/output error")
        if m.addr != self.address:
            raise OSError(errno.EREMOTEIO, "Remote I/O error")
        if not m.flags & _I2C_M_RD:
            command = int.from_bytes(bytes(m), "big")
            if command == 0x1000:
                self._pointer, self._first_pending = "flow", True
            elif command == 0x31AE:
                self._pointer = "serial"
            else:
                self._pointer = "none"
            return
        if self._pointer == "serial" and m.len == 6:
            data = encode_measurement(SERIAL_NUMBER >> 16) + encode_measurement(SERIAL_NUMBER & 0xFFFF)
        elif self._pointer == "flow" and m.len == 3:
            if self._first_pending:
                self._first_pending = False
                data = b"\xff\xff\xff"  # the first read after a start is invalid
            else:
                data = encode_measurement(self._measurement())
                self.reads += 1
        else:
            raise OSError(errno.EREMOTEIO, "Remote I/O error")
        ctypes.memmove(m.buf, data, m.len)


class FakeSfm3000Bus(Sfm3000Emulator):
    """An I2C bus with a simulated SFM3000 at ``address`` (module docstring), playing the simulated flight's
    readings on ``clock``; fails inside ``error_windows`` (s from the flight start)."""

    def __init__(self, flow_t: np.ndarray, flow_raw: np.ndarray, clock: ScaledClock, start_unix_s: float, *,
                 address: int = 0x40, error_windows: list[tuple[float, float]] | None = None) -> None:
        super().__init__(address)
        self.flow_t = flow_t
        self.flow_raw = flow_raw
        self.clock = clock
        self.start_unix_s = start_unix_s
        self.error_windows = error_windows or []
        self.opens = 0

    def open(self) -> FakeSfm3000Bus:
        """The bus factory: counts opens; fails like a missing adapter inside an error window."""
        if self._bus_error():
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", "/dev/i2c-1")
        self.opens += 1
        return self

    def _bus_error(self) -> bool:
        t = self.clock() - self.start_unix_s
        return any(a <= t < b for a, b in self.error_windows)

    def _measurement(self) -> int:
        t = self.clock() - self.start_unix_s
        k = max(int(np.searchsorted(self.flow_t, t, side="right")) - 1, 0)
        return int(self.flow_raw[k])
