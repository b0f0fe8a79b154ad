"""Non-holonomic zeros that check themselves: the lateral and vertical body-velocity zeros are fused only
where the vehicle's own flight shows that they hold, and only while the state agrees with them.

The zeros say that the vehicle flies nose first and level. A multirotor often does not: at a
GUIDED corner ArduCopter turns the nose to the next waypoint before the velocity turns, and
a PosHold pilot strafes with a fixed heading. Fused at 10 Hz against such motion, a zero removes a
velocity the vehicle really has. In the loop with ArduPilot, with the beacons lost at a corner,
it took 2.2 m/s out of the estimate in 3 s and the vehicle flew away (issue #14); on a real strafing
flight it made the filter worse than plain multilateration (issue #15). The rule:

- **Learn while position-aided.** The ranges then observe the velocity. Per axis, take the mean
  square of the body velocity along it, over two exponential windows, :data:`WINDOW_S` and
  :data:`MEMORY_S`; the larger of the two counts. A pilot who strafed a few minutes ago may strafe
  again in the next outage.
- **Fuse a zero only when the flight allows it.** At least :data:`LEARN_MIN_S` of aided flight
  was seen, or the filter was never position-aided (the paper's dead-reckoning strategies
  start from one fix and rely on the zeros). The learned RMS is at most
  :data:`MAX_DEPARTURE_MPS`: a strafing or climbing flight turns that zero off.
- **While aided, fuse the lateral zero only in steady flight**: no turn of the nose faster than
  :data:`TURN_RATE_RADPS` within :data:`SETTLE_S`. At a GUIDED corner ArduCopter turns the nose
  to the next waypoint first, and its position controller turns the velocity after it within
  ~1-2 s; meanwhile the sideways velocity is real, and the zero (there to make a grossly wrong
  heading observable) pulled 0.2 m/s of it out against the ranges, which the outage starting
  there then carried: 1.5 m after 3 s instead of 0.4 m (ArduCopter SITL, replayed). In dead
  reckoning (with a forward speed: see the estimator) the zeros stay on in turns: the
  simulator's coordinated turns, nose and velocity turning together, satisfy them, and there
  suspending them cost 0.96 -> 1.62 m after a 10 s outage. The learned figures leave turns
  out.
- **The vertical zero only with the lateral one.** Both describe nose-first, level flight; a
  vehicle that strafes also rolls, climbs and stops sideways. On a simulated flight of nose-first
  laps and strafed boxes the vertical zero alone, fused through a strafe, ended a 10 s outage
  5.4 m off (1.9 m with neither, as without any zero). On a flight that only strafes it helped
  in one outage of three (0.07 against 3.2 m): a gain that cannot be relied on.
- **Fuse a zero only while the state agrees with it.** Its innovation must be within
  :data:`AGREE_SIGMA` of the zero's own noise, the state's uncertainty not counted. The INS
  drifts off a zero slowly, tenths of m/s over seconds, and the zero at 10 Hz keeps it there;
  a velocity far off the zero is motion the zero does not describe. Examples: the sideways
  velocity at a GUIDED corner, before the position controller turns it after the nose, or a
  strafe the learned figures did not foresee. The ordinary gate, which adds the state's
  variance, lets such innovations through once an outage has grown that variance.
- **Noise.** The configured sigma, or the learned RMS where that is larger.
- **Outages.** What was learned is carried into them unchanged: nothing updates it without aiding.

Axes are those of the flow sensor's level frame
(:func:`~quadlocd.estimation.measurements.body_velocity.level_axes_velocity`): 0 along the tube's azimuth,
1 across it, 2 down.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numpy.typing import NDArray

WINDOW_S: Final = 30.0
"""Time constant of the recent learned mean squares, s."""
MEMORY_S: Final = 300.0
"""Time constant of the long memory of the learned mean squares, s."""
LEARN_MIN_S: Final = 5.0
"""Steady aided flight needed before a learned figure is trusted, s."""
TURN_RATE_RADPS: Final = math.radians(15.0)
"""A nose turn faster than this (body yaw rate, rad/s) makes the flight unsteady."""
SETTLE_S: Final = 2.0
"""How long after a turn the velocity is taken to follow the nose again, s."""
MAX_DEPARTURE_MPS: Final = 0.3
"""Learned RMS speed along an axis (level frame of the sensor axis) above which its zero is not fused, m/s."""
AGREE_SIGMA: Final = 3.0
"""A zero whose innovation exceeds this many of its own sigmas is not fused."""


class NhcCheck:
    """The rule of the module docstring. Times are the estimation time base, s; speeds m/s."""

    def __init__(self) -> None:
        self._ms = np.zeros((2, 3))  # mean squares over WINDOW_S and MEMORY_S, per sensor axis, (m/s)^2
        self._learned_s = 0.0
        self._last_learn_t: float | None = None
        self._last_turn_t = -math.inf
        self.ever_aided = False

    def rate(self, t: float, yaw_rate_radps: float) -> None:
        """The body yaw rate (rad/s, bias removed) at an IMU sample."""
        if abs(yaw_rate_radps) > TURN_RATE_RADPS:
            self._last_turn_t = t

    def steady(self, t: float) -> bool:
        """No fast turn of the nose within :data:`SETTLE_S`."""
        return t - self._last_turn_t >= SETTLE_S

    def learn(self, t: float, v_s: NDArray[np.float64], aided: bool) -> None:
        """The estimated velocity (m/s) along, across and down the sensor axis' level frame at a velocity-update
        time; learns while ``aided``."""
        last, self._last_learn_t = self._last_learn_t, t if aided else None
        if not aided:
            return
        self.ever_aided = True
        if last is None or not self.steady(t):
            return
        dt = min(t - last, 1.0)
        # running mean until a window is full, exponential after
        w = np.array([[dt / min(tau, self._learned_s + dt)] for tau in (WINDOW_S, MEMORY_S)])
        self._ms += w * (v_s * v_s - self._ms)
        self._learned_s += dt

    def departure_mps(self, axis: int) -> float | None:
        """The learned RMS speed along ``axis`` (m/s), None before :data:`LEARN_MIN_S` of it."""
        return math.sqrt(float(self._ms[:, axis].max())) if self._learned_s >= LEARN_MIN_S else None

    def sigma(self, t: float, axis: int, configured_mps: float, innovation_mps: float, *,
              aided: bool) -> float | None:
        """The noise (m/s) to fuse the zero of ``axis`` with at ``t``, given its ``innovation_mps`` (the predicted
        speed along the axis) and whether fixes are being fused, or None: do not fuse it."""
        if aided and not self.steady(t):
            return None
        learned = self.departure_mps(axis)
        if learned is None:
            if self.ever_aided:
                return None
            sigma = configured_mps
        elif learned > MAX_DEPARTURE_MPS or (axis == 2 and (self.departure_mps(1) or 0.0) > MAX_DEPARTURE_MPS):
            return None
        else:
            sigma = max(configured_mps, learned)
        return sigma if abs(innovation_mps) <= AGREE_SIGMA * sigma else None
