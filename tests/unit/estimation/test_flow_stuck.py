"""A flow reading that repeats to the bit while the vehicle moves is a stuck sensor: refused, and refused until the
reading changes, also after the estimate has slowed down (where a repeat alone would be plausible)."""

from __future__ import annotations

import math

import numpy as np

from quadlocd.core.events import FlowEvent
from quadlocd.core.frames import quat_from_euler
from quadlocd.core.outputs import Mode
from quadlocd.estimation.filter import Estimator
from quadlocd.estimation.params import EstimatorParams
from quadlocd.estimation.state import NominalState
from quadlocd.estimation.strapdown import InsParams


def _flying(speed_mps: float) -> Estimator:
    est = Estimator(EstimatorParams(ins=InsParams(math.radians(50.0), 300.0)))
    est.mode = Mode.DEAD_RECKONING
    est.t = 0.0
    est.state = NominalState(np.array([0.0, 0.0, -1.5]), np.array([speed_mps, 0.0, 0.0]),
                             quat_from_euler(0.0, 0.0, 0.0), np.zeros(3), np.zeros(3))
    return est


def _stuck(est: Estimator, t0: float, n: int, slm: float) -> int:
    before = est.counters.rejected["flow_stuck"]
    for i in range(n):
        est.handle(FlowEvent(t0 + 0.01 * i, slm))
    return est.counters.rejected["flow_stuck"] - before


def test_a_repeating_reading_while_moving_is_refused_until_it_changes() -> None:
    est = _flying(1.5)
    assert _stuck(est, 0.0, 20, 28.3) == 0  # the reading and 19 repeats (0.19 s): still plausible
    assert _stuck(est, 0.20, 30, 28.3) == 30
    # The estimate slows (the vehicle stopped, or the stuck reading has fooled it): the sensor stays refused.
    est.state.v_n[:] = 0.0
    assert _stuck(est, 0.50, 50, 28.3) == 50
    # A new reading is a working sensor again.
    assert _stuck(est, 0.99, 1, 28.4) == 0
    assert _stuck(est, 1.0, 5, 28.4) == 0


def test_a_repeating_reading_at_rest_is_not_a_stuck_sensor() -> None:
    est = _flying(0.0)
    assert _stuck(est, 0.0, 100, 0.0) == 0
