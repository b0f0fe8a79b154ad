"""The SFM3000 mass-flow session: I2C worker + :mod:`quadlocd.protocols.sfm3000` + reconnect.

Sequence (protocols.md section 2): on every (re)connect a soft reset (0x2000, then 80 ms), the
serial number (both variants of the conflict register, item 2: one 6-byte read after 0x31AE,
else 3-byte reads after 0x31AE and 0x31AF; a failure only leaves it unknown), the start
command 0x1000, and one read that is discarded (the first measurement after a start is
invalid). Then bursts of ``average_n`` 3-byte reads, 0.5 ms apart (the sensor updates at
2 kHz), at ``rate_hz``. Reads are only ever 3 or 6 bytes: a 1-byte read can lock the sensor.

A NACK (OSError errno 121, 6 or 5) means "no new result yet": the read is retried after 0.5 ms,
at most :data:`NACK_RETRIES` times. Reads whose CRC fails (and FF FF reads) are counted and
skipped. After :data:`MAX_CONSECUTIVE_BAD` bad reads in a row, or when no read has been
acknowledged for :data:`NACK_TIMEOUT_S` (a brown-out: the sensor reset itself and stopped
measuring), the sensor is soft-reset and restarted. A NACKed start command (only a power cycle
helps), repeated restarts without a valid read, or any other bus error close the bus and
reopen it with the backoff of :mod:`quadlocd.devices.reconnect`.

Every completed read, discarded or not, goes to ``on_read(t, raw3)`` as read (the recorder
wraps it in TUNNEL 0xA002); ``t`` is :func:`quadlocd.io.clock.now` (s) when the read returned. Valid reads
become :class:`~quadlocd.core.events.FlowEvent` through :class:`FlowAverager`, whose output is
a function of the reads and their times only, so a replay of the recorded reads through the
same averager gives the same events.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import structlog

from quadlocd.core.errors import DecodeError, DeviceGoneError
from quadlocd.core.events import FlowEvent
from quadlocd.devices.reconnect import Backoff, Health, Reconnect
from quadlocd.io import clock
from quadlocd.io.i2c import Bus, I2cWorker, i2c_read, i2c_write, is_nack
from quadlocd.protocols.sfm3000 import (
    CMD_SERIAL_NUMBER,
    CMD_SERIAL_NUMBER_LOW,
    CMD_SOFT_RESET,
    CMD_START_CONTINUOUS,
    WORD_LEN,
    Sfm3000Decoder,
    decode_serial_number,
)

SAMPLE_PERIOD_S: Final = 0.0005
"""The sensor's update period (2 kHz), s: spacing of reads in a burst and of NACK retries."""
NACK_RETRIES: Final = 10
"""Attempts per sample before the sample counts as missed (10 x 0.5 ms)."""
FIRST_READ_RETRIES: Final = 200
"""Attempts for the (discarded) first read after a start (up to 100 ms)."""
SOFT_RESET_S: Final = 0.08
"""Time the sensor needs after a soft reset, s."""
NACK_TIMEOUT_S: Final = 0.1
"""No read acknowledged for this long (or 3 output periods, if longer) = brown-out, s."""
MAX_CONSECUTIVE_BAD: Final = 10
"""Bad reads (CRC, FF FF) in a row that trigger a soft reset and restart."""
MAX_RESTARTS_WITHOUT_DATA: Final = 3
"""Restarts without a valid read in between after which the bus is reopened."""

_log = structlog.get_logger(__name__)


class FlowAverager:
    """Mean of ``n`` consecutive valid samples as one event (``n == 1``: samples pass unchanged).

    The output ``t`` is the mean of the samples' ``t``, ``flow_slm`` their mean, ``raw`` None
    (no single raw value). A partial group is dropped (counted in ``dropped``) when a sample
    comes more than ``max_span_s`` after the group's first one, so groups never straddle a gap
    and the output depends only on the sample stream.
    """

    def __init__(self, n: int, max_span_s: float) -> None:
        if n < 1:
            raise ValueError(f"averaging needs n >= 1, got {n}")
        self.n = n
        self.max_span_s = max_span_s
        self.dropped = 0
        self._group: list[FlowEvent] = []

    def push(self, sample: FlowEvent) -> FlowEvent | None:
        """Add one sample; return the averaged event when a group is complete."""
        if self.n == 1:
            return sample
        group = self._group
        if group and sample.t - group[0].t > self.max_span_s:
            self.dropped += len(group)
            group.clear()
        group.append(sample)
        if len(group) < self.n:
            return None
        t = sum(s.t for s in group) / self.n
        flow = sum(s.flow_slm for s in group) / self.n
        group.clear()
        return FlowEvent(t=t, flow_slm=flow, raw=None)


@dataclass(frozen=True, slots=True)
class _Read:
    """One completed read: :func:`~quadlocd.io.clock.now` and ``time.monotonic()`` (s) when it returned, the bytes."""

    t: float
    t_monotonic: float
    data: bytes


@dataclass(frozen=True, slots=True)
class _Burst:
    reads: list[_Read]
    nacks: int
    missed: bool


# -- blocking steps, run in the I2C worker thread ----------------------------------------------


def _read_retrying(bus: Bus, address: int, length: int, attempts: int) -> tuple[_Read | None, int]:
    """A ``length``-byte read, retried after NACKs; (the read or None, NACKs seen)."""
    nacks = 0
    for _ in range(attempts):
        try:
            data = i2c_read(bus, address, length)
        except OSError as e:
            if not is_nack(e):
                raise
            nacks += 1
            time.sleep(SAMPLE_PERIOD_S)
            continue
        return _Read(clock.now(), time.monotonic(), data), nacks
    return None, nacks


def _burst(bus: Bus, address: int, n: int) -> _Burst:
    """Up to ``n`` 3-byte reads, one per sensor update; stops at the first missed sample."""
    reads: list[_Read] = []
    nacks = 0
    for i in range(n):
        if i:
            time.sleep(SAMPLE_PERIOD_S)
        read, k = _read_retrying(bus, address, WORD_LEN, NACK_RETRIES)
        nacks += k
        if read is None:
            return _Burst(reads, nacks, True)
        reads.append(read)
    return _Burst(reads, nacks, False)


def _soft_reset(bus: Bus, address: int) -> None:
    """Command 0x2000 and wait until the sensor is back; a NACK raises OSError."""
    i2c_write(bus, address, CMD_SOFT_RESET)
    time.sleep(SOFT_RESET_S)


def _command_then_read(bus: Bus, address: int, command: bytes, length: int) -> bytes | None:
    """Write ``command``, then read ``length`` bytes (NACKs retried); None if no read succeeded."""
    i2c_write(bus, address, command)
    read, _ = _read_retrying(bus, address, length, NACK_RETRIES)
    return None if read is None else read.data


def _serial_number(bus: Bus, address: int) -> int | None:
    """The 32-bit serial number by either read variant, or None if neither works."""
    try:
        six = _command_then_read(bus, address, CMD_SERIAL_NUMBER, 2 * WORD_LEN)
        if six is not None:
            return decode_serial_number(six)
    except DecodeError:
        pass
    except OSError as e:
        if not is_nack(e):
            raise
    try:
        high = _command_then_read(bus, address, CMD_SERIAL_NUMBER, WORD_LEN)
        low = _command_then_read(bus, address, CMD_SERIAL_NUMBER_LOW, WORD_LEN)
        if high is not None and low is not None:
            return decode_serial_number(high, low)
    except DecodeError:
        pass
    except OSError as e:
        if not is_nack(e):
            raise
    return None


def _start(bus: Bus, address: int) -> _Read | None:
    """Command 0x1000 and take the first (invalid) read; a NACKed command raises DeviceGoneError."""
    try:
        i2c_write(bus, address, CMD_START_CONTINUOUS)
    except OSError as e:
        if is_nack(e):
            raise DeviceGoneError(f"SFM3000 at 0x{address:02x}: start command NACKed (power cycle needed)") from e
        raise
    read, _ = _read_retrying(bus, address, WORD_LEN, FIRST_READ_RETRIES)
    return read


def _restart(bus: Bus, address: int) -> _Read | None:
    """Soft reset (a NACK is tolerated: the start command decides) and start."""
    try:
        _soft_reset(bus, address)
    except OSError as e:
        if not is_nack(e):
            raise
    return _start(bus, address)


# -- the session ---------------------------------------------------------------------------------


class Sfm3000Session:
    """Polls an SFM3000 and emits flow events at ``rate_hz``, each the mean of ``average_n`` samples.

    ``bus_factory`` opens the bus (e.g. ``functools.partial(open_bus, 1)``); it runs in the
    worker thread. ``offset`` / ``scale``: the datasheet conversion ``slm = (raw - offset) /
    scale``. ``average_n`` reads take ``average_n`` x 0.5 ms, which must fit in half an output
    period (ValueError otherwise). Callbacks run on the event loop; an exception from one is
    treated like a lost device (logged with its traceback, then reconnect).
    """

    def __init__(
        self,
        bus_factory: Callable[[], Bus],
        address: int,
        rate_hz: float,
        average_n: int,
        offset: float,
        scale: float,
        on_read: Callable[[float, bytes], None],
        on_event: Callable[[FlowEvent], None],
        *,
        backoff: Backoff | None = None,
    ) -> None:
        if not rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.period_s = 1.0 / rate_hz
        if average_n < 1 or average_n * SAMPLE_PERIOD_S > 0.5 * self.period_s:
            raise ValueError(
                f"average_n must be in 1..{int(0.5 * self.period_s / SAMPLE_PERIOD_S)} at {rate_hz} Hz "
                f"(the sensor gives one sample per {SAMPLE_PERIOD_S * 1e3} ms), got {average_n}"
            )
        self._bus_factory = bus_factory
        self.address = address
        self.average_n = average_n
        self._on_read = on_read
        self._on_event = on_event
        self.decoder = Sfm3000Decoder(offset, scale)
        """Decodes the reads; its ``stats`` count reads, CRC errors and invalid reads."""
        self.averager = FlowAverager(average_n, 0.5 * self.period_s)
        self.serial_number: int | None = None
        """Read at each connect; None when neither variant worked."""
        self._reconnect = Reconnect(f"sfm3000 0x{address:02x}", backoff)
        self._counters = self._reconnect.health.counters
        for key in ("reads", "events", "nacks", "missed_samples", "crc_errors", "invalid_reads",
                    "discarded", "restarts", "dropped_samples"):
            self._counters[key] = 0
        self._nack_timeout_s = max(NACK_TIMEOUT_S, 3.0 * self.period_s)
        self._last_ack = 0.0  # time.monotonic() of the last acknowledged read
        self._bad_in_row = 0
        self._restarts_without_data = 0

    @property
    def health(self) -> Health:
        """Link state, last data time, reconnects and counters (reads, events, nacks, crc_errors, ...)."""
        return self._reconnect.health

    async def run(self) -> None:
        """Poll until cancelled, reopening the bus whenever the sensor is lost; raises only CancelledError."""
        await self._reconnect.supervise(self._open, self._poll, I2cWorker.close, (DeviceGoneError, OSError),
                                        "sfm3000", address=self.address)

    async def _open(self) -> I2cWorker:
        """A started sensor behind a fresh bus worker (closed again if the start fails)."""
        worker = I2cWorker(self._bus_factory)
        try:
            await self._connect(worker)
        except BaseException:
            await worker.close()
            raise
        return worker

    async def _connect(self, worker: I2cWorker) -> None:
        """Open the bus, soft-reset, read the serial number, start and discard the first read."""
        address = self.address
        self._restarts_without_data = 0
        await worker.open()
        try:
            await worker.call(lambda bus: _soft_reset(bus, address))
        except OSError as e:
            if is_nack(e):
                raise DeviceGoneError(f"SFM3000 at 0x{address:02x}: no answer to soft reset: {e}") from e
            raise
        self.serial_number = await worker.call(lambda bus: _serial_number(bus, address))
        _log.info("sfm3000 found", address=f"0x{address:02x}", serial_number=self.serial_number)
        self._started(await worker.call(lambda bus: _start(bus, address)))

    def _started(self, first: _Read | None) -> None:
        """Record the discarded first read after a start."""
        self._last_ack = time.monotonic()
        self._bad_in_row = 0
        if first is not None:
            self._counters["reads"] += 1
            self._counters["discarded"] += 1
            self._on_read(first.t, first.data)

    async def _restart(self, worker: I2cWorker, reason: str) -> None:
        """Soft reset and start again in place; too many restarts without data: the device is gone."""
        self._counters["restarts"] += 1
        self._restarts_without_data += 1
        if self._restarts_without_data > MAX_RESTARTS_WITHOUT_DATA:
            raise DeviceGoneError(f"SFM3000 at 0x{self.address:02x}: no valid read after "
                                  f"{MAX_RESTARTS_WITHOUT_DATA} restarts ({reason})")
        _log.warning("sfm3000 restart", address=f"0x{self.address:02x}", reason=reason)
        address = self.address
        self._started(await worker.call(lambda bus: _restart(bus, address)))

    async def _poll(self, worker: I2cWorker) -> None:
        """Bursts at the output rate until the sensor is lost (raises)."""
        address, n = self.address, self.average_n
        period = self.period_s
        deadline = time.monotonic()
        while True:
            burst = await worker.call(lambda bus: _burst(bus, address, n))
            self._counters["nacks"] += burst.nacks
            self._counters["missed_samples"] += burst.missed
            for read in burst.reads:
                self._handle(read)
            now = time.monotonic()
            if now - self._last_ack > self._nack_timeout_s:
                await self._restart(worker, f"no read acknowledged for {now - self._last_ack:.3f} s (brown-out)")
            elif self._bad_in_row >= MAX_CONSECUTIVE_BAD:
                await self._restart(worker, f"{self._bad_in_row} bad reads in a row")
            deadline += period
            now = time.monotonic()
            if deadline < now - period:  # fell behind by more than a period: do not catch up in a rush
                deadline = now
            await asyncio.sleep(max(0.0, deadline - now))

    def _handle(self, read: _Read) -> None:
        """One acknowledged 3-byte read: record it, decode it, average it."""
        counters = self._counters
        self._last_ack = read.t_monotonic
        self._reconnect.data(read.t, read.t_monotonic)
        counters["reads"] += 1
        self._on_read(read.t, read.data)
        sample = self.decoder.feed(read.data, read.t)
        stats = self.decoder.stats
        counters["crc_errors"] = stats.crc_errors
        counters["invalid_reads"] = stats.invalid_reads
        if sample is None:
            self._bad_in_row += 1
            return
        self._bad_in_row = 0
        self._restarts_without_data = 0
        event = self.averager.push(sample)
        counters["dropped_samples"] = self.averager.dropped
        if event is not None:
            counters["events"] += 1
            self._on_event(event)
