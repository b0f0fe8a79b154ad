"""Aiding measurements between IMU samples meet the state at their own time (filter.Estimator._state_at)."""

from __future__ import annotations

import math

import numpy as np

from quadlocd.core.events import Source
from quadlocd.core.frames import dcm_from_quat, quat_from_euler
from quadlocd.core.outputs import AidStatus, Mode
from quadlocd.estimation.filter import Estimator
from quadlocd.estimation.params import EstimatorParams
from quadlocd.estimation.state import NominalState
from quadlocd.estimation.strapdown import InsParams

G = 9.80665


def _flying(t: float) -> Estimator:
    """An estimator in aided flight at ``t``: at (1, 2, -1.5) m NED moving (1.5, -0.5, 0.1) m/s, level."""
    est = Estimator(EstimatorParams(ins=InsParams(math.radians(50.0), 300.0)))
    est.mode = Mode.AIDED
    est.t = t
    est.state = NominalState(np.array([1.0, 2.0, -1.5]), np.array([1.5, -0.5, 0.1]), quat_from_euler(0.0, 0.0, 0.3),
                             np.zeros(3), np.zeros(3))
    est._last_imu = (np.zeros(3), np.array([0.0, 0.0, -G]))
    est._last_imu_t = t
    return est


def test_a_measurement_within_a_sample_interval_sees_the_position_carried_forward() -> None:
    est = _flying(100.0)
    p0, v0 = est.state.p_n.copy(), est.state.v_n.copy()
    at = est._state_at(100.012)
    assert at is not None and at is not est.state
    np.testing.assert_allclose(at.p_n, p0 + v0 * 0.012, rtol=0, atol=1e-15)  # forward in time, by v dt
    np.testing.assert_array_equal(at.v_n, v0)
    assert est.t == 100.0 and np.array_equal(est.state.p_n, p0)  # the filter's own state stays at the IMU time


def test_a_measurement_at_the_imu_time_sees_the_state_itself() -> None:
    est = _flying(100.0)
    assert est._state_at(100.0) is est.state


def test_further_off_the_state_is_propagated_to_the_measurement_and_a_stale_one_is_refused() -> None:
    est = _flying(100.0)
    at = est._state_at(100.2)  # a stalled IMU stream: propagated with the latest sample (level, unaccelerated)
    assert at is est.state and est.t == 100.2
    np.testing.assert_allclose(at.p_n[:2], np.array([1.0, 2.0]) + 0.2 * np.array([1.5, -0.5]), atol=1e-4)
    assert _flying(100.0)._state_at(101.0) is None  # beyond max_imu_gap_s: nothing to compare with


def test_a_reinitialisation_after_long_rejection_moves_the_fix_to_the_state_time() -> None:
    """After ``reinit_after_rejections_s`` of refused ranges the filter jumps to the latest fix, carried by v dt."""
    est = _flying(100.0)
    est._first_rejection_t = 94.0  # refusing since 6 s (> 5 s)
    fix_at, fix = 99.7, np.array([4.0, 5.0, -1.6])  # the antenna's position 0.3 s before the state's time
    est._last_fix = (fix_at, fix)
    refused = AidStatus(Source.MARVELMIND, "range", 100.0, (0.9, 0.8, 1.1), (0.003, 0.003, 0.003), 5.0, False, True)
    counter = est.reset_counter
    est._position_status(100.0, refused)
    antenna_n = dcm_from_quat(est.state.q_nb) @ est.p.antenna_body_m
    np.testing.assert_allclose(est.state.p_n, fix + 0.3 * np.array([1.5, -0.5, 0.1]) - antenna_n, atol=1e-12)
    assert est.reset_counter == counter + 1 and est.counters.resets["reposition"] == 1
