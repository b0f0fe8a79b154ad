"""A grossly wrong heading caught from the course over ground while ultrasonic-aided.

An alignment next to steel can start the heading tens of degrees off. The EKF then linearises
about the wrong heading, its yaw variance collapses within seconds of take-off and the error
takes minutes to decay (the aided position stays good meanwhile, hiding it), while ArduPilot is
sent that yaw and a beacon outage would dead-reckon along it. The lateral non-holonomic zero
cannot correct it either: at 1.5 m/s a 60 deg error is a 1.3 m/s lateral innovation, far outside
its gate.

The evidence used instead: while aided, the filter's velocity comes from the ranges and its
course ``chi = atan2(v_E, v_N)`` is right whatever the heading. When the vehicle flies along its
flow tube, the tube sees the whole speed (``v_f ~ |v_h|``); had the vehicle instead been
sideslipping by the apparent error ``delta = chi - (yaw + tube azimuth)``, the tube would see
``|v_h| cos(delta)``. Over the last ``window_s`` of samples at ``min_speed_mps`` or more, a
heading reset by the median ``delta`` is called for when at least ``agree`` of them lie within
``spread_rad`` of it, it exceeds both ``min_error_rad`` and ``n_sigma`` yaw sigmas, and the
tube saw clearly more of the speed than a sideslip would give: ``sum v_f / sum |v_h|`` above
``(1 + cos(delta)) / 2 + margin`` (drafts and turbulence average out over the window; a vehicle
strafing sideways never qualifies). Units: rad, m/s, s.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class HeadingCheckParams:
    """Thresholds of :class:`CourseHeadingCheck`."""

    min_speed_mps: float = 0.3
    """Horizontal speed below which a sample says nothing, m/s."""
    min_error_rad: float = math.radians(45.0)
    """Smallest heading error acted on, rad (smaller ones the EKF corrects itself)."""
    n_sigma: float = 5.0
    """The error must also exceed this many yaw sigmas."""
    margin: float = 0.1
    """The tube's share of the speed must exceed ``(1 + cos(delta)) / 2`` by this."""
    window_s: float = 3.0
    """Span of the evidence, s."""
    min_samples: int = 20
    """Fewest samples in the window."""
    agree: float = 0.8
    """Share of the samples that must lie within ``spread_rad`` of the median."""
    spread_rad: float = math.radians(20.0)
    """Agreement half-width, rad."""


class CourseHeadingCheck:
    """Feeds on aided velocity updates; :meth:`update` returns a heading correction when due."""

    def __init__(self, params: HeadingCheckParams | None = None) -> None:
        self.p = params or HeadingCheckParams()
        self._samples: deque[tuple[float, float, float, float, bool]] = deque()  # (t, delta, speed, v_tube, far)
        self._far = 0
        """Samples with |delta| > min_error - spread: a reset needs ``agree`` of them (a cheap necessary test)."""

    def clear(self) -> None:
        """Forget the evidence (not aided, or after a reset)."""
        self._samples.clear()
        self._far = 0

    def update(self, t: float, v_n: float, v_e: float, tube_heading_rad: float, sigma_yaw_rad: float,
               v_tube_mps: float) -> float | None:
        """One sample: NED velocity (m/s), heading of the tube axis (rad), yaw sigma (rad), tube speed
        (m/s, calibrated). Returns the correction to add to the yaw (rad), or None."""
        p = self.p
        samples = self._samples
        while samples and samples[0][0] < t - p.window_s:
            self._far -= samples.popleft()[4]
        speed = math.hypot(v_n, v_e)
        if speed < p.min_speed_mps or not math.isfinite(v_tube_mps):
            return None
        d = math.remainder(math.atan2(v_e, v_n) - tube_heading_rad, math.tau)
        far = abs(d) > p.min_error_rad - p.spread_rad
        samples.append((t, d, speed, v_tube_mps, far))
        self._far += far
        if len(samples) < p.min_samples or t - samples[0][0] < 0.8 * p.window_s:
            return None
        # Samples within spread of a median beyond min_error are beyond min_error - spread themselves.
        if self._far < p.agree * len(samples):
            return None
        ref = samples[0][1]
        rel = [math.remainder(x - ref, math.tau) for _, x, _, _, _ in samples]
        med = statistics.median(rel)
        delta = math.remainder(ref + med, math.tau)
        if abs(delta) <= max(p.min_error_rad, p.n_sigma * sigma_yaw_rad):
            return None
        if sum(abs(r - med) < p.spread_rad for r in rel) < p.agree * len(rel):
            return None
        share = sum(s[3] for s in samples) / sum(s[2] for s in samples)
        if not (1.0 + math.cos(delta)) / 2.0 + p.margin < share < 1.5:
            return None
        self.clear()
        return delta
