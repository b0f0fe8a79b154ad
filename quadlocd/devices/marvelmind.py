"""The Marvelmind hedgehog session: serial port + :mod:`quadlocd.protocols.marvelmind` + reconnect.

Every chunk read from the port goes, as read, to ``on_bytes(t, data)`` (the recorder wraps it
in TUNNEL 0xA001) and into one :class:`~quadlocd.protocols.marvelmind.MarvelmindDecoder` that
lives as long as the session, across reconnects, exactly as replay feeds the recorded chunks
to one decoder; so the daemon and a replay of its recording see the same frames. A frame's
event time is the arrival time (:func:`quadlocd.io.clock.now`, s) of the read that completed it minus the
configured latency.

When the device disappears (read error, end of file, the path vanishing: a USB unplug) the
port is closed and reopened with the backoff of :mod:`quadlocd.devices.reconnect`;
:attr:`MarvelmindSession.health` says where the link is.
"""

from __future__ import annotations

from collections.abc import Callable

import structlog

from quadlocd.core.errors import DeviceGoneError
from quadlocd.core.events import SensorEvent
from quadlocd.devices.reconnect import Backoff, Health, Reconnect
from quadlocd.io.serial import Chunk, SerialPort
from quadlocd.protocols.marvelmind import MarvelmindDecoder, frame_to_event

_log = structlog.get_logger(__name__)


class MarvelmindSession:
    """Reads a hedgehog (or modem) at pyserial ``url`` and emits its sensor events.

    ``latency_s``: known delay of the data behind the measurement instant, s (config
    ``latency_ms`` / 1000). ``decode`` False: bytes only (the owner decodes them itself, as the
    daemon does through its pipeline); ``on_event`` is then never called. Callbacks run on the
    event loop; an exception from one is treated like a lost link (logged with its traceback,
    then reconnect).
    """

    def __init__(
        self,
        url: str,
        baud: int,
        on_bytes: Callable[[float, bytes], None],
        on_event: Callable[[SensorEvent], None],
        latency_s: float,
        *,
        backoff: Backoff | None = None,
        decode: bool = True,
    ) -> None:
        self.url = url
        self.baud = baud
        self.latency_s = latency_s
        self._on_bytes = on_bytes
        self._on_event = on_event
        self._decode = decode
        self.decoder = MarvelmindDecoder()
        """The session's decoder; its ``stats`` count frames and decode errors."""
        self._reconnect = Reconnect(f"marvelmind {url}", backoff)
        self._counters = self._reconnect.health.counters
        for key in ("bytes", "reads", "frames", "events", "decode_errors"):
            self._counters[key] = 0

    @property
    def health(self) -> Health:
        """Link state, last data time, reconnects and counters (bytes, reads, frames, events, decode_errors)."""
        return self._reconnect.health

    async def run(self) -> None:
        """Read until cancelled, reopening the port whenever it goes; raises only CancelledError."""
        await self._reconnect.supervise(lambda: SerialPort.open(self.url, self.baud), self._serve,
                                        SerialPort.close, (DeviceGoneError,), "marvelmind", url=self.url)

    async def _serve(self, port: SerialPort) -> None:
        """Feed chunks until the port goes (raises DeviceGoneError)."""
        await port.deliver(self._chunk)

    def _chunk(self, chunk: Chunk) -> None:
        """One read: health, ``on_bytes``, and the decoder's events."""
        self._reconnect.data(chunk.t, chunk.t_monotonic)
        counters = self._counters
        counters["bytes"] += len(chunk.data)
        counters["reads"] += 1
        self._on_bytes(chunk.t, chunk.data)
        if not self._decode:
            return
        t = chunk.t - self.latency_s
        for frame in self.decoder.feed(chunk.data):
            event = frame_to_event(frame, t)
            if event is not None:
                counters["events"] += 1
                self._on_event(event)
        stats = self.decoder.stats
        counters["frames"] = stats.frames
        counters["decode_errors"] = stats.decode_errors
