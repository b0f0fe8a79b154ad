"""Degraded modes as users see them: transitions, once each, and a periodic summary.

:class:`HealthMonitor` watches the estimator's outputs, the decoded events and the sender's
decisions, all on the estimation time base (s), and returns a :class:`Notice` for each
transition, exactly once: the filter's mode (aligning / aided / dead reckoning, with how long
dead reckoning lasted), filter restarts and position jumps (``reset_counter``), each source
lost and back (no event for :data:`SOURCE_TIMEOUT_S`), the magnetometer disturbed (most
recent heading updates refused), and whether the flight controller is being fed. While dead
reckoning it adds, every :data:`TRUST_REPORT_S`, the elapsed time, the expected horizontal
error (1 sigma from the covariance) and the *trust horizon*: the time until that sigma
reaches the sender's limit at its current growth rate. The daemon logs each notice and
sends it as STATUSTEXT (texts are kept within one 50-character STATUSTEXT). :meth:`HealthMonitor.graph_values`
gives the mode, horizontal sigma and trust horizon the daemon sends as NAMED_VALUE_FLOAT for the ground
station's graphs.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass

from quadlocd.core.events import (
    BaroEvent,
    FlowEvent,
    HedgePositionEvent,
    ImuEvent,
    MagEvent,
    RangesEvent,
    SensorEvent,
    Source,
)
from quadlocd.core.outputs import AidStatus, Mode, NavSolution

SOURCE_TIMEOUT_S: dict[str, float] = {
    Source.IMU: 0.5, Source.BARO: 2.0, Source.MAG: 2.0, Source.FLOW: 1.0, Source.MARVELMIND: 2.0,
}
"""No event from a source for this long (s) = the source is lost."""
TRUST_REPORT_S = 5.0
"""Period of the dead-reckoning report, s."""
MAG_WINDOW = 10
"""Heading updates considered for the 'magnetometer disturbed' decision."""

# MAV_SEVERITY
CRITICAL, ERROR, WARNING, NOTICE, INFO = 2, 3, 4, 5, 6

MODE_CODES: dict[Mode, int] = {Mode.ALIGNING: 0, Mode.AIDED: 1, Mode.DEAD_RECKONING: 2}
"""``QL_MODE`` of each mode (docs/daemon.md); :data:`NO_SOLUTION` when there is no current solution."""
NO_SOLUTION = -1
"""``QL_MODE`` with no solution, or none newer than the caller's age limit (IMU lost, pipeline stalled)."""
NOT_LIMITED = -1.0
"""``QL_TRUST`` when the trust horizon does not apply: not dead reckoning, or the sigma not growing."""


@dataclass(frozen=True, slots=True)
class Notice:
    """One transition: MAV_SEVERITY ``severity``, a short ``text``, and the structured ``fields`` for the log."""

    severity: int
    text: str
    event: str
    fields: dict[str, object]


_SOURCE_OF: dict[type, str] = {
    ImuEvent: Source.IMU, BaroEvent: Source.BARO, MagEvent: Source.MAG, FlowEvent: Source.FLOW,
    RangesEvent: Source.MARVELMIND, HedgePositionEvent: Source.MARVELMIND,
}
"""Events that show a source alive (beacon positions say nothing about measurements: not counted)."""
_SOURCE_NAMES: dict[str, tuple[str, str]] = {
    Source.IMU: ("IMU", "no solution, not sending"), Source.BARO: ("baro", "height unaided"),
    Source.MAG: ("mag", "heading from gyro only"), Source.FLOW: ("flow", "drag/INS only"),
    Source.MARVELMIND: ("beacons", "dead reckoning"),
}


class HealthMonitor:
    """Transition detector and counters (module docstring). ``expected`` lists the sources configured."""

    def __init__(self, expected: set[str], max_position_std_m: float) -> None:
        self.expected = expected
        self.max_position_std_m = max_position_std_m
        self.last_event_t: dict[str, float] = {}
        self.events: Counter[str] = Counter()
        self.fused: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.lost: set[str] = set()
        self.mode: Mode | None = None
        self.sending: bool | None = None
        self.solution: NavSolution | None = None
        self._reset_counter: int | None = None
        self._dr_since: float | None = None
        self._next_trust_t = math.inf
        self._sigma_hist: deque[tuple[float, float]] = deque(maxlen=64)
        self._headings: deque[bool] = deque(maxlen=MAG_WINDOW)
        self._mag_disturbed = False

    # -- inputs -----------------------------------------------------------------------------

    def event(self, ev: SensorEvent) -> None:
        """A decoded event (its source is alive)."""
        src = _SOURCE_OF.get(type(ev))
        if src is None:
            return
        self.events[src] += 1
        self.last_event_t[src] = ev.t

    def status(self, aid: AidStatus) -> list[Notice]:
        """An aiding record: counts, and the magnetometer-disturbed decision."""
        if aid.fused:
            self.fused[aid.source] += 1
        if aid.rejected:
            self.rejected[aid.source] += 1
        if aid.kind != "heading":
            return []
        self._headings.append(aid.rejected)
        disturbed = len(self._headings) == MAG_WINDOW and sum(self._headings) > MAG_WINDOW // 2
        calm = sum(self._headings) <= MAG_WINDOW // 5
        if disturbed and not self._mag_disturbed:
            self._mag_disturbed = True
            return [Notice(WARNING, "QL: mag disturbed, heading gated", "magnetometer disturbed",
                           {"rejected": sum(self._headings), "of": len(self._headings)})]
        if calm and self._mag_disturbed:
            self._mag_disturbed = False
            return [Notice(INFO, "QL: mag heading ok again", "magnetometer usable again", {})]
        return []

    def solution_out(self, sol: NavSolution) -> list[Notice]:
        """A filter solution: mode, restarts, jumps and the dead-reckoning report."""
        self.solution = sol
        out: list[Notice] = []
        std_h = math.sqrt(max(float(sol.P[0, 0] + sol.P[1, 1]), 0.0))
        if self._reset_counter is not None and sol.reset_counter != self._reset_counter:
            out.append(Notice(WARNING, "QL: position reset (re-acquired)", "position jump",
                              {"reset_counter": sol.reset_counter}))
        self._reset_counter = sol.reset_counter
        if sol.mode is not self.mode:
            out += self._mode_change(sol, std_h)
        if sol.mode is Mode.DEAD_RECKONING:
            self._sigma_hist.append((sol.t, std_h))
            if sol.t >= self._next_trust_t:
                self._next_trust_t = sol.t + TRUST_REPORT_S
                out.append(self._trust(sol.t, std_h))
        return out

    def _mode_change(self, sol: NavSolution, std_h: float) -> list[Notice]:
        previous, self.mode = self.mode, sol.mode
        if sol.mode is Mode.DEAD_RECKONING:
            self._dr_since = sol.t - (sol.since_position_s if math.isfinite(sol.since_position_s) else 0.0)
            self._next_trust_t = sol.t + TRUST_REPORT_S
            self._sigma_hist.clear()
            return [Notice(WARNING, "QL: no position fix, dead reckoning", "dead reckoning",
                           {"previous": str(previous), "std_h_m": round(std_h, 3)})]
        if sol.mode is Mode.AIDED:
            dr = None if self._dr_since is None else sol.t - self._dr_since
            self._dr_since = None
            self._next_trust_t = math.inf
            if dr is None:
                return [Notice(INFO, "QL: position aided", "position aided", {"previous": str(previous)})]
            return [Notice(INFO, f"QL: aided again after {dr:.0f}s DR", "position aided",
                           {"dead_reckoning_s": round(dr, 1)})]
        self._dr_since = None
        self._next_trust_t = math.inf
        if previous is None:
            return [Notice(INFO, "QL: aligning", "aligning", {})]
        return [Notice(ERROR, "QL: filter restarted, aligning", "filter restarted", {"previous": str(previous)})]

    def trust_horizon_s(self, std_h: float) -> float:
        """Seconds until the horizontal sigma reaches the limit at its recent growth rate (inf: not growing)."""
        hist = self._sigma_hist
        if len(hist) < 2:
            return math.inf
        (t0, s0), (t1, s1) = hist[0], hist[-1]
        rate = (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0
        if rate <= 0.0:
            return math.inf
        return max(0.0, (self.max_position_std_m - std_h) / rate)

    def graph_values(self, now: float, max_age_s: float) -> list[tuple[str, float]]:
        """NAMED_VALUE_FLOAT name -> value at estimation time ``now`` (s): ``QL_MODE`` (:data:`MODE_CODES`),
        ``QL_HSIG`` the horizontal sigma (m) and ``QL_TRUST`` the trust horizon (s, :data:`NOT_LIMITED` when it
        does not apply) of the latest solution; ``QL_MODE`` alone when there is none within ``max_age_s``."""
        sol = self.solution
        if sol is None or now - sol.t > max_age_s:
            return [("QL_MODE", NO_SOLUTION)]
        std_h = math.sqrt(max(float(sol.P[0, 0] + sol.P[1, 1]), 0.0))
        horizon = self.trust_horizon_s(std_h) if sol.mode is Mode.DEAD_RECKONING else math.inf
        return [("QL_MODE", MODE_CODES[sol.mode]), ("QL_HSIG", std_h),
                ("QL_TRUST", horizon if math.isfinite(horizon) else NOT_LIMITED)]

    def _trust(self, t: float, std_h: float) -> Notice:
        dr = t - (self._dr_since if self._dr_since is not None else t)
        horizon = self.trust_horizon_s(std_h)
        left = "?" if not math.isfinite(horizon) else f"{horizon:.0f}s"
        return Notice(NOTICE, f"QL: DR {dr:.0f}s err~{std_h:.2f}m trust {left}", "dead reckoning report",
                      {"dead_reckoning_s": round(dr, 1), "std_h_m": round(std_h, 3),
                       "trust_horizon_s": None if not math.isfinite(horizon) else round(horizon, 1)})

    def output(self, withheld_reason: str | None) -> list[Notice]:
        """The sender's decision after a due message: a notice when it starts or stops feeding the FC."""
        sending = withheld_reason is None
        if sending == self.sending:
            return []
        first = self.sending is None
        self.sending = sending
        if sending:
            return [Notice(INFO, "QL: sending ext nav", "sending to flight controller", {})]
        if first and withheld_reason == "filter aligning":
            return []
        return [Notice(WARNING, f"QL: not sending: {withheld_reason}"[:50], "not sending to flight controller",
                       {"reason": withheld_reason})]

    def tick(self, now: float, heard: Mapping[str, float] | None = None) -> list[Notice]:
        """Time passes (estimation time base, s): sources lost and back. ``heard``: source -> time (s) its
        latest message arrived, repeats of an unchanged reading included (they give no event)."""
        out = []
        for src in sorted(self.expected):
            last = self.last_event_t.get(src)
            if heard is not None and (h := heard.get(src)) is not None and (last is None or h > last):
                last = h
            silent = last is None or now - last > SOURCE_TIMEOUT_S[src]
            name, effect = _SOURCE_NAMES[src]
            if silent and src not in self.lost and last is not None:
                self.lost.add(src)
                out.append(Notice(ERROR if src == Source.IMU else WARNING, f"QL: {name} lost, {effect}",
                                  f"{src} lost", {"silent_s": round(now - last, 2)}))
            elif not silent and src in self.lost:
                self.lost.discard(src)
                out.append(Notice(INFO, f"QL: {name} back", f"{src} back", {}))
        return out
