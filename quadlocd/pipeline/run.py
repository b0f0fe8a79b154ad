"""The one pipeline every composition root runs: decoded events -> fusion horizon -> estimator.

recorded or live MAVLink traffic and device bytes -> :class:`~quadlocd.pipeline.decode.RecordingDecoder`
(the real codecs, the FC clock mapping) -> ``on_event`` tap (the daemon's output predictor sees
every event the moment it is decoded) -> :class:`~quadlocd.pipeline.merge.ReorderBuffer` (the
fusion horizon, driven by arrival times) -> optional outage injection -> the
:class:`~quadlocd.estimation.filter.Estimator` -> ``on_solution`` / ``on_status``.

Replay feeds it the records of a tlog; the daemon feeds it exactly what it records, in the same
order, so a replay of a live run's recording reproduces its estimates.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

from quadlocd.core.events import HedgePositionEvent, RangesEvent, SensorEvent
from quadlocd.core.outputs import AidStatus, NavSolution
from quadlocd.estimation.filter import Estimator
from quadlocd.evaluation.outages import OutageSchedule
from quadlocd.pipeline.decode import RecordingDecoder
from quadlocd.pipeline.merge import ReorderBuffer


class Pipeline:
    """Decoder, reorder buffer, outage gate and estimator wired together (module docstring).

    ``on_solution(solution, in_outage)`` gets every navigation solution, ``on_status`` every
    aiding record, ``on_event`` every decoded event before it is buffered. ``outages``
    withholds ultrasonic events inside its windows. :func:`quadlocd.app.pipeline` builds one from a config.
    """

    def __init__(
        self,
        decoder: RecordingDecoder,
        buffer: ReorderBuffer,
        estimator: Estimator,
        outages: OutageSchedule | None = None,
        *,
        on_solution: Callable[[NavSolution, bool], None] | None = None,
        on_status: Callable[[AidStatus], None] | None = None,
        on_event: Callable[[SensorEvent], None] | None = None,
    ) -> None:
        self.decoder = decoder
        self.buffer = buffer
        self.estimator = estimator
        self.outages = outages
        self.t0: float | None = None
        """Time of the first solution (s), the reference of the outage schedule."""
        self.withheld = 0
        self.aid: Counter[str] = Counter()
        """Aiding records by kind."""
        self._on_solution = on_solution
        self._on_status = on_status
        self._on_event = on_event

    def feed(self, arrival_s: float, msg: object) -> None:
        """One MAVLink message (pymavlink object) received or sent at ``arrival_s`` (UNIX s)."""
        self._push(arrival_s, self.decoder.feed(arrival_s, msg))

    def feed_packet(self, arrival_s: float, packet: bytes) -> bool:
        """One packet left undecoded by the tlog reader (TUNNEL, or another of the decoder's
        :data:`~quadlocd.pipeline.decode.PACKET_IDS`) recorded at ``arrival_s``; False for a type the
        decoder does not read."""
        events = self.decoder.feed_packet(arrival_s, packet)
        if events is None:
            return False
        if events:
            self._push(arrival_s, events)
        return True

    def feed_device(self, arrival_s: float, kind: int, data: bytes) -> None:
        """Device bytes read at ``arrival_s``; ``kind`` is the TUNNEL payload type they are recorded as."""
        self._push(arrival_s, self.decoder.feed_device(arrival_s, kind, data))

    def _push(self, arrival_s: float, events: list[SensorEvent]) -> None:
        tap, push, process = self._on_event, self.buffer.push, self._process
        for event in events:
            if tap is not None:
                tap(event)
            for due in push(event, arrival_s):
                process(due)

    def finish(self) -> None:
        """End of input: fuse what the reorder buffer still holds."""
        for due in self.buffer.flush():
            self._process(due)

    def in_outage(self, t: float) -> bool:
        """Whether ``t`` (s) lies inside an injected outage."""
        return self.outages is not None and self.t0 is not None and self.outages.contains(t, self.t0)

    def _process(self, event: SensorEvent) -> None:
        if self.outages is not None and isinstance(event, RangesEvent | HedgePositionEvent) and self.in_outage(event.t):
            self.withheld += 1
            return
        for out in self.estimator.handle(event):
            if isinstance(out, NavSolution):
                if self.t0 is None:
                    self.t0 = out.t
                if self._on_solution is not None:
                    self._on_solution(out, self.in_outage(out.t))
            elif isinstance(out, AidStatus):
                self.aid[out.kind] += 1
                if self._on_status is not None:
                    self._on_status(out)
