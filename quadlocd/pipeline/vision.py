"""What the daemon sends ArduPilot's external navigation, and when (protocols.md sections 4.1, 4.2).

Every IMU sample advances the output predictor (:mod:`quadlocd.estimation.predictor`);
:meth:`VisionOutput.prediction` then decides whether a VISION_POSITION_ESTIMATE (and a
VISION_SPEED_ESTIMATE) is due and builds it from the prediction and the latest filter
solution:

- ``usec`` is the IMU sample's measurement time on the daemon's time base (UNIX µs), the same
  base for every timestamped message we send (ArduPilot's jitter correction is per link);
- position: the IMU's NED position from ``[origin]`` (so ``VISO_POS_*`` = 0), attitude as ZYX
  Euler angles, both predicted to the sample; covariance: the filter's, over (north, east,
  down, roll, pitch, yaw), the attitude error ``psi`` mapped to Euler-angle errors by
  :func:`pose_covariance`; ``reset_counter`` the filter's (changes only when the estimate
  jumps);
- messages go out at ``rate_hz`` on the sample times, never closer than :data:`MIN_INTERVAL_S`
  (ArduPilot drops samples less than 20 ms apart): an IMU at 50 Hz gives 25 Hz.

Nothing is sent while the filter is aligning or re-initialising, while the horizontal position
sigma exceeds ``max_position_std_m``, or when the solution that corrected the prediction is
older than ``max_solution_age_s`` (a stalled pipeline); with no IMU data nothing is predicted,
so nothing is sent. :attr:`VisionOutput.withheld_reason` says why (None while sending).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from quadlocd.core.frames import euler_from_quat
from quadlocd.core.outputs import Mode, NavSolution
from quadlocd.estimation.predictor import Prediction
from quadlocd.estimation.state import DP, DV, PSI
from quadlocd.protocols.mavlink import MavMessage, build_vision_position_estimate, build_vision_speed_estimate

MIN_INTERVAL_S = 0.025
"""Smallest spacing of two messages, s (ArduPilot's limit is 20 ms; a margin for link jitter)."""


def euler_error_map(roll: float, pitch: float, yaw: float) -> NDArray[np.float64]:
    """``A^-1`` with ``psi = A d(roll, pitch, yaw)``: n-frame small rotation -> ZYX Euler-angle errors.

    ``A = [[cos y cos p, -sin y, 0], [sin y cos p, cos y, 0], [-sin p, 0, 1]]`` (the Euler-rate
    kinematics in the navigation frame), inverted in closed form: ``A^-1 = [[cos y / cos p,
    sin y / cos p, 0], [-sin y, cos y, 0], [tan p cos y, tan p sin y, 1]]``; singular at pitch
    +-90 deg. ``roll`` does not enter.
    """
    del roll
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    return np.array([[cy / cp, sy / cp, 0.0], [-sy, cy, 0.0], [sp * cy / cp, sp * sy / cp, 1.0]])


def pose_covariance(P: NDArray[np.float64], roll: float, pitch: float, yaw: float) -> NDArray[np.float64]:
    """6x6 covariance of (north, east, down, roll, pitch, yaw) errors (m^2, rad^2) from the filter's ``P``.

    The error state holds ``dp = p_computed - p_true`` and ``psi`` with ``C_computed = (I - [psi x])
    C_true`` (:mod:`quadlocd.estimation.state`): the true-minus-computed errors are ``-dp`` and
    ``A^-1 psi`` (:func:`euler_error_map`).
    """
    m = euler_error_map(roll, pitch, yaw)
    out = np.empty((6, 6))
    out[0:3, 0:3] = P[DP, DP]
    out[0:3, 3:6] = -P[DP, PSI] @ m.T
    out[3:6, 0:3] = out[0:3, 3:6].T
    out[3:6, 3:6] = m @ P[PSI, PSI] @ m.T
    return out


@dataclass(frozen=True, slots=True)
class VisionSettings:
    """The ``[output]`` choices the sender needs (rates Hz, sigma m, ages s)."""

    rate_hz: float = 30.0
    speed_estimate: bool = True
    max_position_std_m: float = 2.0
    max_solution_age_s: float = 0.5


class VisionOutput:
    """Decides what to send for each prediction (module docstring); counts what it sent and withheld."""

    def __init__(self, settings: VisionSettings) -> None:
        self.settings = settings
        self.period_s = 1.0 / settings.rate_hz
        self.solution: NavSolution | None = None
        self.withheld_reason: str | None = "no solution yet"
        self.sent = 0
        self.withheld: Counter[str] = Counter()
        self._next_t = -math.inf
        self._last_t = -math.inf

    def update(self, sol: NavSolution) -> None:
        """A new filter solution (covariance, mode, reset counter)."""
        self.solution = sol

    def _reason(self, pred: Prediction) -> str | None:
        sol = self.solution
        if sol is None or sol.mode is Mode.ALIGNING:
            return "filter aligning"
        std_h = math.sqrt(max(float(sol.P[0, 0] + sol.P[1, 1]), 0.0))
        if std_h > self.settings.max_position_std_m:
            return f"position uncertain ({std_h:.1f} m)"
        if pred.lead_s > self.settings.max_solution_age_s:
            return f"filter stalled ({pred.lead_s:.1f} s)"
        return None

    def due(self, t: float) -> bool:
        """Whether a prediction for the IMU sample at ``t`` (s) would be considered for sending."""
        return t >= self._next_t and t - self._last_t >= MIN_INTERVAL_S - 1e-6

    def prediction(self, pred: Prediction) -> list[MavMessage]:
        """The messages to send for the prediction at the newest IMU sample (often none)."""
        if not self.due(pred.t):
            return []
        reason = self._reason(pred)
        self.withheld_reason = reason
        if reason is not None:
            self.withheld[reason.split(" (")[0]] += 1
            self._next_t = pred.t + self.period_s
            return []
        sol = self.solution
        assert sol is not None
        self._next_t = self._next_t + self.period_s if pred.t - self._next_t < self.period_s else pred.t + self.period_s
        self._last_t = pred.t
        usec = round(pred.t * 1e6)
        roll, pitch, yaw = euler_from_quat(pred.q_nb)
        out = [build_vision_position_estimate(usec, pred.p_n, roll, pitch, yaw,
                                              pose_covariance(sol.P, roll, pitch, yaw), sol.reset_counter)]
        if self.settings.speed_estimate:
            out.append(build_vision_speed_estimate(usec, pred.v_n, sol.P[DV, DV], sol.reset_counter))
        self.sent += 1
        return out
