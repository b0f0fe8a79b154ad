"""Mapping a source clock (e.g. the flight controller's boot clock) onto the estimation time base.

The receiving computer stamps each message when it arrives: ``arrival = source + offset +
latency``, with ``latency >= latency_min``. The minimum-latency filter keeps the smallest
``arrival - source`` seen in a sliding window, which converges on ``offset + latency_min``;
subtracting the configured (or TIMESYNC-measured) minimum latency gives the offset. A source
clock that jumps backwards (a reboot) resets the estimate.

**A source clock that steps or drifts behind ours.** ArduPilot SITL on a loaded computer pauses
(its clock stands still for 0.1-0.3 s and does not catch up) and runs slow (90 % of real time). Then
``arrival - source`` grows, and a window's minimum holds the old, smaller value for the whole
window: the mapped times lagged by 0.3-0.8 s, every FC message looked older than the fusion horizon,
and the reorder buffer dropped up to 6.5 s of IMU samples as late (the daemon stopped sending, the
FC's EKF failsafe landed the vehicle). So when the minimum of the last :data:`STEP_WINDOW_S` exceeds
the window's by more than :data:`STEP_TOLERANCE_S`, the clock has stepped (or drifted that far):
the window restarts from those recent samples (:attr:`MinLatencyClock.steps` counts it). A latency
that rises by more than the tolerance for a whole :data:`STEP_WINDOW_S` is taken for a step too;
the mapped times are then late by that latency until it falls again (the minimum follows a fall at
once). A crystal's 20-50 ppm never comes near the tolerance.
"""

from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass
from typing import Final, Literal

STEP_WINDOW_S: Final = 1.0
"""Span of the recent minimum compared with the window's, s."""
STEP_TOLERANCE_S: Final = 0.05
"""A recent minimum this much above the window's is a step of the source clock, s (module docstring)."""


class MinLatencyClock:
    """Offset estimate between a source clock and the local clock (both in seconds).

    ``window_s``: how much history (local time) the minimum is taken over; long enough to see
    a low-latency sample, short enough to follow clock drift (20 ppm drifts 0.2 ms in 10 s).
    """

    def __init__(self, window_s: float = 10.0, latency_min_s: float = 0.0) -> None:
        self.window_s = window_s
        self.latency_min_s = latency_min_s
        self._samples: deque[tuple[float, float]] = deque()  # (arrival, arrival - source)
        self._recent: deque[tuple[float, float]] = deque()  # the same over the last STEP_WINDOW_S
        self._last_source: float | None = None
        self.resets = 0
        self.steps = 0
        """Steps of the source clock followed (module docstring)."""
        self.step_s: float | None = None
        """Arrival time (s) from which the window was restarted at the latest step."""

    def update(self, source_s: float, arrival_s: float) -> float:
        """Feed one (source time, arrival time) pair; return the source time mapped locally."""
        if self._last_source is not None and source_s < self._last_source - 1.0:
            self._samples.clear()
            self._recent.clear()
            self.resets += 1
        self._last_source = source_s
        d = arrival_s - source_s
        for samples, span in ((self._samples, self.window_s), (self._recent, STEP_WINDOW_S)):
            # Monotonic deque: keep only candidates that can still be the window minimum.
            while samples and samples[-1][1] >= d:
                samples.pop()
            samples.append((arrival_s, d))
            while samples[0][0] < arrival_s - span:
                samples.popleft()
        recent = self._recent
        if recent[0][1] - self._samples[0][1] > STEP_TOLERANCE_S:
            # Every sample of the last STEP_WINDOW_S is that much later than the window's minimum: a step.
            self._samples = deque(recent)
            self.steps += 1
            self.step_s = arrival_s - STEP_WINDOW_S
        return self.to_local(source_s)

    @property
    def offset_s(self) -> float | None:
        """Current estimate of ``local - source`` (s), or None before the first sample."""
        if not self._samples:
            return None
        return self._samples[0][1] - self.latency_min_s

    def to_local(self, source_s: float) -> float:
        """Source time (s) -> local time base (s). Requires at least one update."""
        offset = self.offset_s
        if offset is None:
            raise ValueError("no clock samples yet")
        return source_s + offset


@dataclass(frozen=True, slots=True)
class ClockQuality:
    """How good :attr:`FcClock.offset_s` is (all in seconds).

    ``source``: "timesync" (TIMESYNC round trips, bounded by the arrival times), "arrival"
    (minimum-latency filter only, with the last latency TIMESYNC measured, else 0), "none".
    ``rtt_s``: smallest TIMESYNC round trip in the window; ``spread_s``: max - min offset of the
    TIMESYNC samples used; ``samples``: TIMESYNC samples in the window; ``latency_min_s``: the
    smallest FC-to-us latency implied (arrival bound - offset).
    """

    source: Literal["timesync", "arrival", "none"]
    rtt_s: float | None
    spread_s: float | None
    samples: int
    latency_min_s: float | None


class FcClock:
    """Offset of the FC boot clock on the companion clock (UNIX time): ``local = t_fc + offset``.

    Two kinds of evidence, both in seconds:

    - TIMESYNC round trips: sent at companion time ``t_send``, answered with ``tc1`` (FC time
      at which the FC received the request), back after ``rtt``: ``offset = t_send + rtt/2 -
      tc1``, exact when both legs take equally long. Of the samples of the last ``window_s``,
      the ``best_n`` with the smallest round trips are used (their median), since queueing
      delays only ever lengthen a trip.
    - Arrival times of FC-timestamped messages, through
      :class:`~quadlocd.core.timebase.MinLatencyClock`: ``min(arrival - t_fc) = offset +
      minimum latency`` is an upper bound on the offset (nothing arrives before it is stamped).

    The estimate is the TIMESYNC offset capped by that bound; without TIMESYNC samples in the
    window it is the bound minus the minimum latency last measured with TIMESYNC (0 if never).
    When the arrivals show the FC clock stepped (module docstring), the round trips from before the
    step are dropped.
    """

    def __init__(self, window_s: float = 10.0, best_n: int = 3) -> None:
        self.window_s = window_s
        self.best_n = best_n
        self.reset()

    def reset(self) -> None:
        """Forget everything (the FC rebooted: a new boot clock)."""
        self._samples: deque[tuple[float, float, float]] = deque()  # (t_mid, rtt, offset)
        self._best: list[tuple[float, float, float]] = []
        self._best_offset: float | None = None  # median offset of ``_best``
        self._arrivals = MinLatencyClock(self.window_s)
        self._latency_min_s = 0.0
        self._offset: float | None = None

    def add_timesync(self, t_send_s: float, rtt_s: float, tc1_s: float) -> None:
        """One round trip: sent at companion time ``t_send_s``, answered with FC time ``tc1_s``."""
        t_mid = t_send_s + 0.5 * rtt_s
        self._samples.append((t_mid, rtt_s, t_mid - tc1_s))
        self._prune(t_mid)
        self._choose_best()
        self._combine()

    def add_arrival(self, t_fc_s: float, arrival_s: float) -> None:
        """A message stamped ``t_fc_s`` on the FC clock arrived at companion time ``arrival_s``."""
        arrivals = self._arrivals
        before, steps = arrivals.offset_s, arrivals.steps
        arrivals.update(t_fc_s, arrival_s)
        samples = self._samples
        if arrivals.steps != steps and arrivals.step_s is not None:
            # The FC clock stepped (MinLatencyClock): round trips from before it measured the old offset.
            while samples and samples[0][0] < arrivals.step_s:
                samples.popleft()
            self._choose_best()
        elif samples and samples[0][0] < arrival_s - self.window_s:
            self._prune(arrival_s)
            self._choose_best()
        elif arrivals.offset_s == before and self._offset is not None:
            return  # neither the bound nor the TIMESYNC samples changed: so did not the estimate
        self._combine()

    def _choose_best(self) -> None:
        """The ``best_n`` shortest round trips of the window, and their median offset."""
        self._best = sorted(self._samples, key=lambda s: s[1])[: self.best_n]
        self._best_offset = statistics.median(s[2] for s in self._best) if self._best else None

    def _prune(self, now_s: float) -> bool:
        """Drop TIMESYNC samples older than the window; whether any went."""
        samples = self._samples
        n = len(samples)
        while samples and samples[0][0] < now_s - self.window_s:
            samples.popleft()
        return len(samples) != n

    def _combine(self) -> None:
        bound = self._arrivals.offset_s
        offset = self._best_offset
        if offset is not None:
            if bound is not None:
                offset = min(offset, bound)
                self._latency_min_s = bound - offset
            self._offset = offset
        elif bound is not None:
            self._offset = bound - self._latency_min_s

    @property
    def offset_s(self) -> float | None:
        """``local - t_fc`` (s), or None before any evidence."""
        return self._offset

    @property
    def quality(self) -> ClockQuality:
        """The evidence behind :attr:`offset_s`."""
        bound = self._arrivals.offset_s
        latency = None if self._offset is None or bound is None else bound - self._offset
        best = self._best
        if not best:
            return ClockQuality("arrival" if bound is not None else "none", None, None, 0, latency)
        offsets = [s[2] for s in best]
        return ClockQuality("timesync", best[0][1], max(offsets) - min(offsets), len(self._samples), latency)

    def to_local(self, t_fc_s: float) -> float:
        """FC boot-clock time (s) -> companion UNIX time (s); ValueError before any evidence."""
        if self._offset is None:
            raise ValueError("no flight-controller clock estimate yet")
        return t_fc_s + self._offset
