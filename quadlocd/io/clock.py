"""The estimation time base of a live run: UNIX time in seconds, replaceable as a whole.

By default it is the UNIX time read once when the process starts, advanced by
``time.monotonic()``: a step of the wall clock during a run (NTP or the RTC setting the
time after boot, an operator's ``date -s``) never steps the estimation time base, which would
freeze or reorder every input; recordings carry UNIX-like timestamps that stay consistent
within a run. NTP's slewing of the monotonic rate keeps it close to UNIX time.

Every device session stamps what it reads with :func:`now` (s) and never calls ``time.time()``
itself, so a composition root can run the whole daemon on another clock: the simulated
vehicle harness installs a clock that runs ``speedup`` times faster than the wall clock
(:class:`ScaledClock`), and the daemon, its devices and the fake devices then agree on one
time base however fast the flight is replayed. Ages and timeouts that protect the link
(backoff, heartbeat loss) stay on ``time.monotonic()``.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class MonotonicUnix:
    """UNIX time at construction, advanced by ``time.monotonic()`` (immune to wall-clock steps)."""

    def __init__(self) -> None:
        self._unix0 = time.time()
        self._mono0 = time.monotonic()

    def __call__(self) -> float:
        return self._unix0 + (time.monotonic() - self._mono0)


_DEFAULT = MonotonicUnix()
_sources: list[Callable[[], float]] = [_DEFAULT]
"""The installed clock (one element: a module-level cell without a global statement)."""


def now() -> float:
    """The current time on the estimation time base, UNIX s."""
    return _sources[0]()


def install(source: Callable[[], float] | None) -> Callable[[], float]:
    """Make ``source`` (None: the default :class:`MonotonicUnix`) the clock of :func:`now`; returns the previous one."""
    previous = _sources[0]
    _sources[0] = _DEFAULT if source is None else source
    return previous


class ScaledClock:
    """UNIX time that is ``start_unix_s`` at wall time ``wall_t0`` and runs ``speedup`` times as fast.

    ``wall_t0`` None: now, counted on ``time.monotonic()``; a ``time.time()`` value: counted on
    ``time.time()``, so that two processes given the same values share the clock.
    """

    def __init__(self, start_unix_s: float, speedup: float, wall_t0: float | None = None) -> None:
        if not speedup > 0.0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self.start_unix_s = start_unix_s
        self.speedup = speedup
        self._source = time.monotonic if wall_t0 is None else time.time
        self._t0 = time.monotonic() if wall_t0 is None else wall_t0

    def __call__(self) -> float:
        return self.start_unix_s + self.speedup * (self._source() - self._t0)

    def wall_delay(self, sim_s: float) -> float:
        """Wall-clock seconds that ``sim_s`` seconds on this clock take."""
        return sim_s / self.speedup
