"""The Marvelmind hedgehog session: serial port + :mod:`quadlocd.protocols.marvelmind` + reconnect.

Every chunk read from the port goes, as read, to ``on_bytes(t, data)`` (the recorder wraps it
in TUNNEL 0xA001) and into one :class:`~quadlocd.protocols.marvelmind.MarvelmindDecoder` that
lives as long as the session, across reconnects, exactly as replay feeds the recorded chunks
to one decoder; so the daemon and a replay of its recording see the same frames. A frame's
event time is the arrival time (:func:`quadlocd.io.clock.now`, s) of the read that completed it minus the
configured latency.

Wake-ups: while the decoder holds an incomplete frame, the port is asked to wake up only once
the rest of it can be there (:meth:`~quadlocd.io.serial.SerialPort.wake_after`: its length is
in its header; before a header is complete, the rest of the header and the CRC), and between
frames once a frame's header and CRC can be there (no frame is shorter). The decoder cannot
give anything before those bytes, so this changes no event and no stamp; it only spares the
wake-ups for the pieces in between. A frame whose code gives no event (the decoder's
``skip_events``, when the owner decodes with ``feed_events``) also waits for the shortest frame
after it (so in a damaged stream, where frames inside a candidate that fails its CRC come out
when that candidate ends, they may come out up to 7 bytes later still).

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
from quadlocd.io.serial import MAX_WAKE_AFTER, Chunk, SerialPort
from quadlocd.protocols.marvelmind import MarvelmindDecoder, frame_to_event

_log = structlog.get_logger(__name__)



class MarvelmindSession:
    """Reads a hedgehog (or modem) at pyserial ``url`` and emits its sensor events.

    ``latency_s``: known delay of the data behind the measurement instant, s (config
    ``latency_ms`` / 1000). ``decode`` False: bytes only (the owner decodes them itself, as the
    daemon does through its pipeline); ``on_event`` is then never called, and ``decoder``, if
    given, is the owner's decoder that ``on_bytes`` feeds every chunk with ``feed_events``: the
    session reads it only to know what the frame being received still lacks (without it the
    port wakes up for every piece). Callbacks run on the event loop; an exception from one is
    treated like a lost link (logged with its traceback, then reconnect).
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
        decoder: MarvelmindDecoder | None = None,
    ) -> None:
        self.url = url
        self.baud = baud
        self.latency_s = latency_s
        self._on_bytes = on_bytes
        self._on_event = on_event
        self._decode = decode
        self.decoder = decoder if decoder is not None else MarvelmindDecoder()
        """The session's decoder (or the owner's); its ``stats`` count frames and decode errors."""
        self._hint = decode or decoder is not None  # whether self.decoder sees every byte
        self._reconnect = Reconnect(f"marvelmind {url}", backoff)
        self._port: SerialPort | None = None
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
        self._port = port
        if self._hint:
            port.wake_after(self._wanted())
        try:
            await port.deliver(self._chunk)
        finally:
            self._port = None

    def _chunk(self, chunk: Chunk) -> None:
        """One read: health, ``on_bytes``, the decoder's events, and when to wake up next."""
        self._reconnect.data(chunk.t, chunk.t_monotonic)
        counters = self._counters
        data = chunk.data
        counters["bytes"] += len(data)
        counters["reads"] += 1
        self._on_bytes(chunk.t, data)
        if self._decode:
            t = chunk.t - self.latency_s
            for frame in self.decoder.feed(data):
                event = frame_to_event(frame, t)
                if event is not None:
                    counters["events"] += 1
                    self._on_event(event)
        stats = self.decoder.stats
        counters["frames"] = stats.frames
        counters["decode_errors"] = stats.decode_errors
        if self._hint and self._port is not None:
            self._port.wake_after(self._wanted())

    def _wanted(self) -> int:
        """Bytes the decoder needs before it can give anything (:meth:`MarvelmindDecoder.lacking`; the owner's
        decoder gives events, the session's own frames), at most what the port can wait for."""
        return min(self.decoder.lacking(events=not self._decode), MAX_WAKE_AFTER)
