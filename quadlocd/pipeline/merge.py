"""Putting events back into measurement-time order before the estimator sees them.

Events arrive in arrival order, but carry their measurement time ``t`` (arrival minus known
latency, or a mapped source timestamp): a Marvelmind fix measured 45 ms ago arrives after
IMU samples measured since. :class:`ReorderBuffer` holds every event for a fixed *fusion
horizon* behind the newest arrival and releases them in ``t`` order, so the estimator always
runs forward in time (the delayed-fusion-horizon design of PX4's ECL). An event older than
what was already released is *late*: it is counted and dropped, never fused out of order.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Sequence
from dataclasses import dataclass

from quadlocd.core.events import SensorEvent


@dataclass
class ReorderStats:
    """Counters of the reorder buffer."""

    released: int = 0
    late: int = 0


class ReorderBuffer:
    """A min-heap of events by measurement time, released ``horizon_s`` behind the newest arrival."""

    def __init__(self, horizon_s: float) -> None:
        if horizon_s < 0.0:
            raise ValueError("horizon_s must be >= 0")
        self.horizon_s = horizon_s
        self._heap: list[tuple[float, int, SensorEvent]] = []
        self._order = itertools.count()
        self._released_t = float("-inf")
        self.stats = ReorderStats()

    def push(self, event: SensorEvent, arrival_s: float) -> Sequence[SensorEvent]:
        """Add an event that arrived at ``arrival_s``; return the events now due, in time order."""
        t = event.t
        heap = self._heap
        if t < self._released_t:
            self.stats.late += 1
        else:
            heapq.heappush(heap, (t, next(self._order), event))
        until = arrival_s - self.horizon_s
        if not heap or heap[0][0] > until:
            return ()
        return self.release_until(until)

    def release_until(self, t_s: float) -> list[SensorEvent]:
        """Pop every event with ``t <= t_s`` in time order (arrival order among equal times)."""
        out: list[SensorEvent] = []
        heap = self._heap
        while heap and heap[0][0] <= t_s:
            t, _, event = heapq.heappop(heap)
            self._released_t = t
            out.append(event)
        self.stats.released += len(out)
        return out

    def flush(self) -> list[SensorEvent]:
        """Release everything still held (end of a recording, shutdown)."""
        return self.release_until(float("inf"))

    def __len__(self) -> int:
        return len(self._heap)
