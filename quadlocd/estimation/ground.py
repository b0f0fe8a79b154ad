"""Whether the vehicle stands on the ground: the only time zero-motion updates (ZUPT/ZARU) are made.

A quiet IMU and a small estimated speed do not tell standing from flying: a multirotor in steady
flight, or in SITL's noiseless simulation, is as quiet as one on the floor, and once a zero-velocity
update has stopped the estimate, the estimated speed stays small too. In the loop with ArduPilot
that held a stopped estimate while the vehicle flew away at 4-5 m/s (issue #14). So the evidence
comes from outside the filter, the newest first; each piece is valid for :data:`STATE_VALID_S`
after the message that gave it:

1. the flight controller's land detector (EXTENDED_SYS_STATE ``landed_state``): on the ground
   exactly while it says ON_GROUND;
2. disarmed (HEARTBEAT): on the ground (a disarmed multirotor does not fly);
3. neither (a recording without them, an armed FC without a land detector stream): on the ground
   only before the first take-off, which is latched once the barometric height has changed by
   :data:`TAKEOFF_HEIGHT_M` from its first reading, the estimated speed exceeded
   :data:`TAKEOFF_SPEED_MPS`, or the land detector once said the vehicle was airborne.

The latch survives filter restarts: a restart in flight must not count as "before take-off".
"""

from __future__ import annotations

import math
from typing import Final

from quadlocd.core.events import LandedState, VehicleStateEvent

STATE_VALID_S: Final = 3.0
"""An armed or landed state is believed this long after its message, s."""
TAKEOFF_HEIGHT_M: Final = 0.5
"""Barometric height change from the first reading that counts as a take-off, m (indoor baro noise ~0.1 m)."""
TAKEOFF_SPEED_MPS: Final = 0.5
"""Estimated speed that counts as a take-off, m/s."""


class GroundState:
    """The evidence above and :meth:`on_ground`. Times are the estimation time base, s."""

    def __init__(self) -> None:
        self._landed: LandedState | None = None
        self._landed_t = -math.inf
        self._armed: bool | None = None
        self._armed_t = -math.inf
        self._first_height_m: float | None = None
        self.flown = False
        """A take-off was seen (latched)."""

    def vehicle_state(self, ev: VehicleStateEvent) -> None:
        """The FC's armed or landed state."""
        if ev.armed is not None:
            self._armed, self._armed_t = ev.armed, ev.t
        if ev.landed is not None and ev.landed is not LandedState.UNDEFINED:
            self._landed, self._landed_t = ev.landed, ev.t
            if ev.landed is not LandedState.ON_GROUND:
                self.flown = True

    def baro_height(self, h_m: float) -> None:
        """A barometric height (m, any datum): a climb from the first one latches the take-off."""
        if self._first_height_m is None:
            self._first_height_m = h_m
        elif abs(h_m - self._first_height_m) > TAKEOFF_HEIGHT_M:
            self.flown = True

    def speed(self, speed_mps: float) -> None:
        """The estimated speed: a fast one latches the take-off."""
        if speed_mps > TAKEOFF_SPEED_MPS:
            self.flown = True

    def on_ground(self, t: float) -> bool:
        """Whether the vehicle is known to stand on the ground at ``t`` (module docstring)."""
        if self._landed is not None and t - self._landed_t <= STATE_VALID_S:
            return self._landed is LandedState.ON_GROUND
        if self._armed is False and t - self._armed_t <= STATE_VALID_S:
            return True
        return not self.flown
