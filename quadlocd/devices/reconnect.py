"""The reconnect state machine and health record shared by every device session.

A session's link moves through :class:`LinkState`::

    IDLE -> CONNECTING -> CONNECTED -> WAITING -> CONNECTING -> ...
                  \\________________/
    (any state) -> STOPPED

``CONNECTING`` opens the transport (and runs the device's start sequence); ``CONNECTED``
means open and reading; a failed open or a lost link goes to ``WAITING`` for a backoff delay,
then tries again. ``STOPPED`` is final (the session's ``run()`` ended).

Backoff (aioesphomeapi ``reconnect_logic.py`` shape): the delay after the k-th consecutive
failure is ``min(MAX_DELAY_S, INITIAL_DELAY_S * BACKOFF_FACTOR**(k-1))`` times a random factor
in ``[1 - JITTER, 1 + JITTER]``, so 0.2, 0.4, 0.8, 1.6, 3.2, 5, 5, ... s. The streak of
failures ends (the next delay is the initial one again) when a connection delivers data,
not merely when it opens, so a device that opens and fails at once does not retry at 5 Hz.

Logging: a lost device or a failed first open is one warning; the retries after it are debug
lines, with one ``device still unavailable`` summary (attempts, seconds down, last error) every
:data:`SUMMARY_S`; ``device connected`` says how long it was down. A link down for hours writes
a line a minute.
"""

from __future__ import annotations

import asyncio
import enum
import random
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Final, TypeVar

import structlog

INITIAL_DELAY_S: Final = 0.2
"""Delay before the first retry, seconds."""
BACKOFF_FACTOR: Final = 2.0
"""Growth of the delay per consecutive failure."""
MAX_DELAY_S: Final = 5.0
"""Longest delay between attempts, seconds (before jitter)."""
JITTER: Final = 0.1
"""Relative jitter of each delay (+-10 %): sessions that failed together do not retry in lockstep."""
SUMMARY_S: Final = 60.0
"""While a device stays unavailable: one warning when it goes, then one summary line this often, s."""

_log = structlog.get_logger(__name__)
L = TypeVar("L")


class LinkState(enum.Enum):
    """Where a session's link is (see the module docstring for the transitions)."""

    IDLE = "idle"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    WAITING = "waiting"
    STOPPED = "stopped"


_ALLOWED: Final[dict[LinkState, frozenset[LinkState]]] = {
    LinkState.IDLE: frozenset({LinkState.CONNECTING, LinkState.STOPPED}),
    LinkState.CONNECTING: frozenset({LinkState.CONNECTED, LinkState.WAITING, LinkState.STOPPED}),
    LinkState.CONNECTED: frozenset({LinkState.WAITING, LinkState.STOPPED}),
    LinkState.WAITING: frozenset({LinkState.CONNECTING, LinkState.STOPPED}),
    LinkState.STOPPED: frozenset(),
}


@dataclass(slots=True)
class Health:
    """What a session reports about its device (read it; only the session writes it).

    Times: ``last_data_time`` is UNIX time (s, the estimation time base); ``*_monotonic`` are
    ``time.monotonic()`` (s), for ages. ``connects`` counts successful opens, ``reconnects``
    those after the first, ``failures`` failed opens plus lost links. ``counters`` holds the
    device's own counts (bytes, frames, CRC errors, ...), named by the session.
    """

    name: str
    state: LinkState = LinkState.IDLE
    state_since_monotonic: float = field(default_factory=time.monotonic)
    last_data_time: float | None = None
    last_data_monotonic: float | None = None
    connects: int = 0
    reconnects: int = 0
    failures: int = 0
    last_error: str | None = None
    retry_delay_s: float | None = None
    counters: dict[str, int] = field(default_factory=dict)

    def data_age_s(self, now_monotonic: float | None = None) -> float | None:
        """Seconds since the last data (None before any), on the monotonic clock."""
        if self.last_data_monotonic is None:
            return None
        now = time.monotonic() if now_monotonic is None else now_monotonic
        return now - self.last_data_monotonic


class Backoff:
    """Exponential backoff with jitter (constants in the module docstring)."""

    def __init__(
        self,
        initial_s: float = INITIAL_DELAY_S,
        factor: float = BACKOFF_FACTOR,
        max_s: float = MAX_DELAY_S,
        jitter: float = JITTER,
        rng: random.Random | None = None,
    ) -> None:
        if not (initial_s > 0.0 and factor >= 1.0 and max_s >= initial_s and 0.0 <= jitter < 1.0):
            raise ValueError(
                f"backoff needs initial_s > 0, factor >= 1, max_s >= initial_s, 0 <= jitter < 1; "
                f"got {initial_s}, {factor}, {max_s}, {jitter}"
            )
        self.initial_s = initial_s
        self.factor = factor
        self.max_s = max_s
        self.jitter = jitter
        self._rng = rng if rng is not None else random.Random()
        self.failures = 0
        """Consecutive failures so far."""

    def next_delay(self) -> float:
        """Count one more failure and return the delay (s) to wait before the next attempt."""
        self.failures += 1
        # (the exponent capped: 2.0 ** 1024 overflows, which after ~1000 failures, 85 min of a device
        # unplugged, ended the session with an OverflowError)
        base = min(self.max_s, self.initial_s * self.factor ** min(self.failures - 1, 64))
        return base * (1.0 + self._rng.uniform(-self.jitter, self.jitter))

    def reset(self) -> None:
        """End the failure streak: the next delay is the initial one."""
        self.failures = 0


class Reconnect:
    """Drives one session's :class:`LinkState` and keeps its :class:`Health` record.

    The session calls :meth:`connecting`, :meth:`connected`, :meth:`data` for every piece of
    data, :meth:`failed` (which returns how long to wait) and :meth:`stopped`; an illegal
    transition raises RuntimeError (a bug in the session).
    """

    def __init__(self, name: str, backoff: Backoff | None = None) -> None:
        self.health = Health(name)
        self.backoff = backoff if backoff is not None else Backoff()
        self._fresh = False  # connected, but no data yet on this connection
        self._log = _log.bind(device=name)
        self._down_since: float | None = None  # monotonic s of the first failure since the last connection
        self._attempts = 0
        self._next_summary = 0.0

    def _go(self, state: LinkState) -> None:
        health = self.health
        if state not in _ALLOWED[health.state]:
            raise RuntimeError(f"{health.name}: illegal link transition {health.state.name} -> {state.name}")
        health.state = state
        health.state_since_monotonic = time.monotonic()

    def connecting(self) -> None:
        """An attempt to open the device starts."""
        self._go(LinkState.CONNECTING)
        self.health.retry_delay_s = None

    def connected(self) -> None:
        """The device is open (and started)."""
        self._go(LinkState.CONNECTED)
        health = self.health
        health.connects += 1
        if health.connects > 1:
            health.reconnects += 1
        self._fresh = True
        if self._down_since is None:
            self._log.info("device connected", connects=health.connects)
        else:
            self._log.info("device connected", connects=health.connects, attempts=self._attempts,
                           down_s=round(time.monotonic() - self._down_since, 1))
            self._down_since = None

    def data(self, t: float, t_monotonic: float) -> None:
        """Data arrived at UNIX time ``t`` / monotonic ``t_monotonic`` (s)."""
        health = self.health
        health.last_data_time = t
        health.last_data_monotonic = t_monotonic
        if self._fresh:
            self._fresh = False
            self.backoff.reset()

    def failed(self, error: BaseException | str) -> float:
        """Opening failed or the link was lost: go to WAITING; return the delay (s) before retrying."""
        health = self.health
        was_connected = health.state is LinkState.CONNECTED
        self._go(LinkState.WAITING)
        self._fresh = False
        health.failures += 1
        health.last_error = str(error)
        delay = self.backoff.next_delay()
        health.retry_delay_s = delay
        now = time.monotonic()
        if self._down_since is None:
            self._down_since, self._attempts, self._next_summary = now, 0, now + SUMMARY_S
        self._attempts += 1
        if was_connected:
            self._log.warning("device lost", error=health.last_error, retry_in_s=round(delay, 3))
        elif self.backoff.failures == 1:
            self._log.warning("cannot open device", error=health.last_error, retry_in_s=round(delay, 3))
        elif now >= self._next_summary:
            self._next_summary = now + SUMMARY_S
            self._log.warning("device still unavailable", attempts=self._attempts,
                              down_s=round(now - self._down_since, 1), error=health.last_error)
        else:
            self._log.debug("cannot open device", error=health.last_error, retry_in_s=round(delay, 3))
        return delay

    def stopped(self) -> None:
        """The session ended (idempotent)."""
        if self.health.state is not LinkState.STOPPED:
            self._go(LinkState.STOPPED)
            self.health.retry_delay_s = None

    async def supervise(self, open_link: Callable[[], Awaitable[L]], serve: Callable[[L], Awaitable[None]],
                        close: Callable[[L], Awaitable[None]] | None, expected: tuple[type[BaseException], ...],
                        what: str, **log_fields: Any) -> None:
        """Open, serve, and reopen with backoff after every loss, until cancelled (then STOPPED).

        ``expected`` errors (a vanished device, a refused open) only go to the health record; any
        other error is a bug (e.g. in a callback) and is also logged with its traceback, but the
        session carries on: one device failing never stops the daemon. ``open_link`` must clean up
        after itself when it fails; ``close`` runs after every served link.
        """
        try:
            while True:
                self.connecting()
                try:
                    link = await open_link()
                except expected as e:
                    await asyncio.sleep(self.failed(e))
                    continue
                except Exception as e:
                    _log.exception(f"{what} open error", **log_fields)
                    await asyncio.sleep(self.failed(e))
                    continue
                self.connected()
                try:
                    await serve(link)
                except expected as e:
                    delay = self.failed(e)
                except Exception as e:
                    _log.exception(f"{what} session error", **log_fields)
                    delay = self.failed(e)
                finally:
                    if close is not None:
                        await close(link)
                await asyncio.sleep(delay)
        finally:
            self.stopped()
