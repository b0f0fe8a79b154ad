"""The doctor's checks inside the daemon (issue #17, docs/daemon.md "Checks while running").

The same pure functions as ``quadlocd doctor`` (:mod:`quadlocd.doctor.rules`, :mod:`quadlocd.doctor.checks`), on
what the daemon sees on its own link:

- **each episode** (a connection to the FC, and every FC reboot): the parameters, read by name over the daemon's
  :class:`~quadlocd.devices.autopilot.AutopilotLink` in an asyncio task
  (:func:`~quadlocd.doctor.session.read_parameters`: PARAM_REQUEST_READ with timeouts and retries; nothing is ever
  set), judged by
  :func:`~quadlocd.doctor.rules.parameter_checks`; VISO_DELAY_MS once a few TIMESYNC round trips are measured;
- **continuously**: the rates of the streams the daemon requested (:class:`StreamWatch`, judged by
  :func:`~quadlocd.doctor.checks.stream_checks`), and, while the daemon is sending, whether ArduPilot uses its
  estimates (:class:`ExtnavWatch`, judged by :func:`~quadlocd.doctor.checks.extnav_check`).

Every problem goes through :class:`ProblemLog`: said once (a log line with the fix, and a STATUSTEXT of at most
50 characters) and not again while it lasts; found again in a new episode, it is said again, once; a problem that
clears is logged as cleared (info, no STATUSTEXT). Times are on the daemon's estimation clock (s).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import Counter, deque
from collections.abc import Callable, Mapping
from typing import Final

import structlog
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.config import Config
from quadlocd.core.errors import DeviceGoneError
from quadlocd.devices.autopilot import AutopilotLink
from quadlocd.doctor.checks import extnav_check, stream_checks
from quadlocd.doctor.observation import Observation, StreamStats
from quadlocd.doctor.param_client import Param, ParamClient
from quadlocd.doctor.results import Result
from quadlocd.doctor.rules import parameter_checks, viso_delay
from quadlocd.doctor.session import read_parameters
from quadlocd.io import clock
from quadlocd.pipeline.health import ERROR, WARNING, Notice
from quadlocd.protocols.mavlink import STATUSTEXT_CHUNK, MavMessage

STREAM_WINDOW_S: Final = 8.0
"""Achieved rates are counted over this sliding window, s."""
STREAM_SETTLE_S: Final = 2.0
"""Counting starts this long after the rate requests were acknowledged (the FC's scheduler takes them up), s."""
RATE_ACK_WAIT_S: Final = 10.0
"""Counting starts at the latest this long after an episode began, acknowledged or not, s."""
STREAM_HOLD_S: Final = 10.0
"""A shortfall is said once it has lasted this long: longer than the window, so that a short gap in the link
(which every window over it sees) is never taken for a rate problem, s."""
STREAM_CLEAR_RATIO: Final = 0.95
"""A stream said to fall short clears once it reaches this fraction of the requested rate (above the check's
0.9: no flapping around it) ..."""
STREAM_CLEAR_S: Final = 3.0
"""... for this long, s."""
EXTNAV_GRACE_S: Final = 5.0
"""Whether ArduPilot uses our estimates is judged once we have been sending this long (the EKF takes them up), s."""
EXTNAV_HOLD_S: Final = 3.0
"""A verdict on the external navigation (failed or passed) must last this long to be said or to clear, s."""
EKF_FRESH_S: Final = 2.0
"""An EKF_STATUS_REPORT or LOCAL_POSITION_NED older than this says nothing about now, s."""
SENT_KEPT_S: Final = 3.0
"""Our estimates are kept this long, for the one matching LOCAL_POSITION_NED's time, s."""
EVALUATE_S: Final = 1.0
"""Streams and external navigation are judged this often, s."""
CLOCK_SAMPLES: Final = 8
"""VISO_DELAY_MS is judged on at least this many TIMESYNC round trips (their smallest: a few taken while the
companion starts up run long) ..."""
CLOCK_WAIT_S: Final = 15.0
"""... waited for at most this long after the parameters were read (wall s; then it is not judged this episode)."""
PARAM_RETRY_S: Final = 30.0
"""When the FC answered no parameter at all, ask again after this long (wall s)."""

PROBLEM_EVENTS: Final = {
    "param": "flight controller misconfigured",
    "stream": "flight controller stream short",
    "extnav": "flight controller ignores our estimate",
}
"""Log event of a problem, by the check's first word."""
CLEARED_EVENT: Final = "flight controller check cleared"

_log = structlog.get_logger("quadlocd.doctor.live")


def statustext(result: Result) -> str:
    """The STATUSTEXT of a problem: ``QL:`` and the result's brief form, at most 50 characters."""
    return f"QL: {result.brief or result.check}"[:STATUSTEXT_CHUNK]


class ProblemLog:
    """Problems, each said once per episode (module docstring); ``say`` logs a notice and sends its STATUSTEXT."""

    def __init__(self, say: Callable[[Notice], None]) -> None:
        self._say = say
        self.active: dict[str, Result] = {}
        """Check -> the result that made it a problem (said, not cleared yet)."""
        self._stale: set[str] = set()
        """Active problems from an earlier episode: said again if found again."""
        self.reported: Counter[str] = Counter()
        """Check -> times said."""
        self.cleared: Counter[str] = Counter()
        """Check -> times cleared."""

    def new_episode(self) -> None:
        """The FC (re)connected or rebooted: a problem found again is a new one."""
        self._stale = set(self.active)

    def judge(self, result: Result) -> None:
        """One check's verdict: a failure or warning is said unless already said this episode; a pass clears it."""
        key = result.check
        if result.status in ("FAIL", "warn"):
            if key in self.active and key not in self._stale:
                return
            self._stale.discard(key)
            self.active[key] = result
            self.reported[key] += 1
            fields: dict[str, object] = {
                "check": key,
                "status": result.status,
                "found": result.found,
                "expected": result.expected,
                "fix": result.fix,
            }
            event = PROBLEM_EVENTS.get(key.split(" ", 1)[0], "flight controller check failed")
            self._say(Notice(ERROR if result.status == "FAIL" else WARNING, statustext(result), event, fields))
        elif result.status == "ok" and key in self.active:
            del self.active[key]
            self._stale.discard(key)
            self.cleared[key] += 1
            _log.info(CLEARED_EVENT, check=key, found=result.found)


class _Hold:
    """Per key: how long a condition has held without a break (s, on the caller's clock)."""

    def __init__(self, hold_s: float) -> None:
        self.hold_s = hold_s
        self._since: dict[object, float] = {}

    def held(self, key: object, now: float, condition: bool) -> bool:
        """Record ``condition`` at ``now``; whether it has held for ``hold_s``."""
        if not condition:
            self._since.pop(key, None)
            return False
        return now - self._since.setdefault(key, now) >= self.hold_s

    def reset(self) -> None:
        self._since.clear()


class StreamWatch:
    """Achieved against requested rates of ``requested`` (message id -> Hz) over a sliding window.

    Feed every FC message's arrival with :meth:`arrival`; :meth:`start` counting once the rates are asked for and
    taken up, :meth:`stop` on an FC reboot or lost heartbeats. :meth:`evaluate` gives the verdicts to pass on:
    a shortfall after :data:`STREAM_HOLD_S`, a recovery after :data:`STREAM_CLEAR_S` at :data:`STREAM_CLEAR_RATIO`.
    """

    def __init__(self, requested: Mapping[int, float]) -> None:
        self.requested = dict(requested)
        self._arrivals: dict[int, deque[float]] = {msg_id: deque() for msg_id in self.requested}
        self._since: float | None = None
        self.latest: dict[str, Result] = {}
        """Stream name -> its latest verdict (whether passed on or not)."""
        self._short = _Hold(STREAM_HOLD_S)
        self._recovered = _Hold(STREAM_CLEAR_S)

    @property
    def counting(self) -> bool:
        return self._since is not None

    def arrival(self, msg_id: int, t: float) -> None:
        """An FC message arrived at ``t``."""
        if self._since is not None and (arrivals := self._arrivals.get(msg_id)) is not None:
            arrivals.append(t)

    def start(self, now: float) -> None:
        """Count from ``now`` on (a fresh window)."""
        self.stop()
        self._since = now

    def stop(self) -> None:
        """Stop counting and forget the window and the verdicts being held."""
        self._since = None
        for arrivals in self._arrivals.values():
            arrivals.clear()
        self._short.reset()
        self._recovered.reset()

    def evaluate(
        self, now: float, rate_results: Mapping[int, int | None], params: dict[str, Param | None]
    ) -> list[Result]:
        """The verdicts to pass on at ``now`` (none before a whole window was counted); ``rate_results``: the
        MAV_RESULT of each rate request; ``params``: the FC's parameters (they explain a shortfall)."""
        if self._since is None or now - self._since < STREAM_WINDOW_S:
            return []
        begin = now - STREAM_WINDOW_S
        streams = []
        for msg_id, hz in self.requested.items():
            arrivals = self._arrivals[msg_id]
            while arrivals and arrivals[0] < begin:
                arrivals.popleft()
            first, last = (arrivals[0], arrivals[-1]) if arrivals else (None, None)
            streams.append(
                StreamStats(
                    mavlink2.mavlink_map[msg_id].msgname,
                    msg_id,
                    hz,
                    len(arrivals),
                    first,
                    last,
                    rate_results.get(msg_id),
                )
            )
        obs = Observation(params=params, streams=streams, window_s=STREAM_WINDOW_S)
        out = []
        for stream, result in zip(streams, stream_checks(obs, self.requested), strict=True):
            self.latest[stream.name] = result
            ratio = stream.achieved_hz(STREAM_WINDOW_S) / stream.requested_hz
            short = self._short.held(stream.msg_id, now, result.status != "ok")
            recovered = self._recovered.held(stream.msg_id, now, ratio >= STREAM_CLEAR_RATIO)
            if short or recovered:
                out.append(result)
        return out


class ExtnavWatch:
    """Whether ArduPilot uses our estimates: its EKF_STATUS_REPORT flags, and its LOCAL_POSITION_NED against the
    estimate we sent for the same instant; judged only while we are sending (after :data:`EXTNAV_GRACE_S`)."""

    def __init__(self) -> None:
        self._sent: deque[tuple[float, tuple[float, float, float]]] = deque()
        self._flags: tuple[float, int] | None = None
        self._local: tuple[float, tuple[float, float, float]] | None = None
        self.last: Result | None = None
        """The latest verdict passed on."""
        self._failed = _Hold(EXTNAV_HOLD_S)
        self._passed = _Hold(EXTNAV_HOLD_S)

    def reset(self) -> None:
        """An FC reboot: forget its EKF's reports and the verdicts being held."""
        self._flags = None
        self._local = None
        self._failed.reset()
        self._passed.reset()

    def sent(self, t: float, position: tuple[float, float, float]) -> None:
        """We sent an estimate of ``position`` (NED m) for instant ``t``."""
        self._sent.append((t, position))
        while self._sent and self._sent[0][0] < t - SENT_KEPT_S:
            self._sent.popleft()

    def ekf_status(self, t: float, flags: int) -> None:
        """EKF_STATUS_REPORT ``flags`` arrived at ``t``."""
        self._flags = (t, flags)

    def local_position(self, t: float, position: tuple[float, float, float]) -> None:
        """LOCAL_POSITION_NED of instant ``t`` (its time_boot_ms on our clock)."""
        self._local = (t, position)

    def evaluate(self, now: float, sending_since: float | None) -> Result | None:
        """The verdict to pass on at ``now`` (one that has held :data:`EXTNAV_HOLD_S`), None: nothing to say;
        ``sending_since``: since when we have been sending without a break, None while we are not."""
        flags = self._flags
        if (
            sending_since is None
            or now - sending_since < EXTNAV_GRACE_S
            or flags is None
            or now - flags[0] > EKF_FRESH_S
            or not self._sent
        ):
            self._failed.reset()
            self._passed.reset()
            return None
        obs = Observation(ekf_flags=flags[1], vision_received=len(self._sent), vision_position=self._sent[-1][1])
        local = self._local
        if local is not None and now - local[0] <= EKF_FRESH_S:
            t_local, obs.local_position = local
            obs.vision_position = min(self._sent, key=lambda s: abs(s[0] - t_local))[1]
        result = extnav_check(obs)
        failed = self._failed.held("extnav", now, result.status == "FAIL")
        passed = self._passed.held("extnav", now, result.status == "ok")
        if not (failed or passed):
            return None
        self.last = result
        return result


class FcChecks:
    """The checks of one daemon on its FC link (module docstring).

    Wire it up: :meth:`on_message` with every FC message, :meth:`new_episode` on link-up and FC reboot,
    :meth:`sent_estimate` with every VISION_POSITION_ESTIMATE sent, :meth:`tick` from the housekeeping loop, and
    :meth:`run` as a task. ``requested``: the stream rates (Hz by message id) to watch; ``say``: logs a notice and
    sends its STATUSTEXT.
    """

    def __init__(
        self, cfg: Config, link: AutopilotLink, requested: Mapping[int, float], say: Callable[[Notice], None]
    ) -> None:
        self.cfg = cfg
        self.link = link
        self.requested = dict(requested)
        self.params = ParamClient(link)
        self.problems = ProblemLog(say)
        self.streams = StreamWatch(requested)
        self.extnav = ExtnavWatch()
        self.values: dict[str, Param | None] = {}
        """The FC's parameters as last read (None: absent on its firmware)."""
        self.parameter_checks = 0
        """Episodes whose parameters were checked."""
        self._episode = asyncio.Event()
        self._episode_at: float | None = None
        self._acked_at: float | None = None
        self._sending_since: float | None = None
        self._next_evaluation = -math.inf

    # -- inputs (on the event loop) -----------------------------------------------------------

    def on_message(self, t: float, msg: MavMessage) -> None:
        """A message from the FC, arrived at ``t``."""
        msg_id = msg.get_msgId()
        self.streams.arrival(msg_id, t)
        if msg_id == mavlink2.MAVLINK_MSG_ID_PARAM_VALUE:
            self.params.on_message(msg)
        elif msg_id == mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            self.extnav.ekf_status(t, int(msg.flags))
        elif msg_id == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            try:
                t_local = self.link.fc_time_to_local(msg.time_boot_ms * 1e-3)
            except ValueError:
                t_local = t
            self.extnav.local_position(t_local, (msg.x, msg.y, msg.z))

    def sent_estimate(self, t: float, position: tuple[float, float, float]) -> None:
        """We sent a VISION_POSITION_ESTIMATE of ``position`` (NED m) for instant ``t``."""
        self.extnav.sent(t, position)

    def new_episode(self) -> None:
        """The link found the FC, or the FC rebooted: check the parameters again, count the streams afresh."""
        self.problems.new_episode()
        self.streams.stop()
        self.extnav.reset()
        self._episode_at = clock.now()
        self._acked_at = None
        self._episode.set()

    def tick(self, now: float, sending: bool) -> None:
        """Time passes (the housekeeping loop); ``sending``: the daemon is feeding the FC its estimates."""
        if not sending:
            self._sending_since = None
        elif self._sending_since is None:
            self._sending_since = now
        if not self.link.fc_alive:
            self.streams.stop()
            return
        if not self.streams.counting:
            self._maybe_start_counting(now)
        if now < self._next_evaluation:
            return
        self._next_evaluation = now + EVALUATE_S
        for result in self.streams.evaluate(now, self.link.rate_results, self.values):
            self.problems.judge(result)
        verdict = self.extnav.evaluate(now, self._sending_since)
        if verdict is not None:
            self.problems.judge(verdict)

    def _maybe_start_counting(self, now: float) -> None:
        """Start the stream window once the rate requests were acknowledged and taken up (or waited for long enough)."""
        if self._episode_at is None:
            return
        if self._acked_at is None and all(r is not None for r in self.link.rate_results.values()):
            self._acked_at = now
        start = self._episode_at + RATE_ACK_WAIT_S
        if self._acked_at is not None:
            start = min(start, self._acked_at + STREAM_SETTLE_S)
        if now >= start:
            self.streams.start(now)

    # -- the parameter task -------------------------------------------------------------------

    async def run(self) -> None:
        """Check the parameters once per episode, until cancelled; a failing check never ends the daemon."""
        while True:
            await self._episode.wait()
            self._episode.clear()
            try:
                await self._check_parameters()
            except DeviceGoneError:
                pass  # the link is down: the next episode (its link-up) reads them
            except Exception:  # a bug here must not stop the estimates
                _log.exception("flight controller parameter check failed")

    async def _superseded(self, seconds: float) -> bool:
        """Wait ``seconds`` (wall); whether a new episode began meanwhile."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._episode.wait(), seconds)
        return self._episode.is_set()

    async def _check_parameters(self) -> None:
        warned = False
        while True:
            values = await read_parameters(self.params, None)
            if self._episode.is_set():
                return  # the FC rebooted while we read: read again for the new boot
            if any(v is not None for v in values.values()):
                break
            if not warned:
                warned = True
                _log.warning("flight controller parameters unanswered", names=len(values), retry_s=PARAM_RETRY_S)
            if await self._superseded(PARAM_RETRY_S):
                return
        self.values = values
        results = parameter_checks(Observation(params=values), self.requested, self.cfg.mavlink.baud)
        absent = [
            r.check.removeprefix("param ")
            for r in results
            if r.status == "n/a" and r.set_param is None and r.found == "absent on this firmware"
        ]
        if absent:
            _log.info("flight controller parameters absent", names=absent)
        for result in results:
            if result.check != "param VISO_DELAY_MS":  # judged below, on measured round trips
                self.problems.judge(result)
        self.parameter_checks += 1
        _log.info(
            "flight controller parameters checked",
            read=len(values),
            absent=len(absent),
            problems=sorted(k for k in self.problems.active if k.startswith("param ")),
        )
        if values.get("VISO_DELAY_MS") is None:
            return
        loop = asyncio.get_running_loop()
        deadline = loop.time() + CLOCK_WAIT_S
        while self.link.clock_quality.samples < CLOCK_SAMPLES and loop.time() < deadline:
            if await self._superseded(0.2):
                return
        quality = self.link.clock_quality
        if quality.samples >= CLOCK_SAMPLES:
            self.problems.judge(viso_delay(Observation(params=values, clock=quality)))
