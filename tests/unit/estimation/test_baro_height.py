"""The barometric height update and the consider variance of its common offset error in the reported height."""

from __future__ import annotations

import math

import numpy as np

from quadlocd.core.events import BaroEvent
from quadlocd.core.frames import quat_from_euler
from quadlocd.core.outputs import Mode
from quadlocd.core.units import pressure_at_height_pa
from quadlocd.estimation.filter import Estimator
from quadlocd.estimation.params import EstimatorParams
from quadlocd.estimation.state import NominalState
from quadlocd.estimation.strapdown import InsParams

G = 9.80665
ALT_M = 300.0


def _hovering(mode: Mode, sigma_down_m: float, **params: float) -> Estimator:
    """An estimator hovering at 1.5 m above the origin (NED down -1.5 m), its baro offset learned at t = 0."""
    est = Estimator(EstimatorParams(ins=InsParams(math.radians(50.0), ALT_M), **params))
    est.mode = mode
    est.t = 0.0
    est.state = NominalState(np.array([0.0, 0.0, -1.5]), np.zeros(3), quat_from_euler(0.0, 0.0, 0.0),
                             np.zeros(3), np.zeros(3))
    est.P = np.diag(np.full(15, 0.01**2))
    est.P[2, 2] = sigma_down_m**2
    est._last_imu = (np.zeros(3), np.array([0.0, 0.0, -G]))
    est._last_imu_t = 0.0
    est._baro_offset = 0.0
    est._baro_offset_t = 0.0
    # The offset maps barometric height to NED: baro height + down = offset, so a pressure giving 1.5 m fits.
    est._last_position_t = -1e9 if mode is not Mode.AIDED else 0.0
    return est


def _feed_baro(est: Estimator, t_from: float, t_to: float) -> float:
    """Baro samples at 10 Hz consistent with the state's height, each at the IMU time (no propagation);
    the time of the last one fused (the update runs at ``baro_update_hz``)."""
    p_pa = pressure_at_height_pa(1.5)
    fused = math.nan
    for t in np.arange(t_from, t_to, 0.1):
        est.t = float(t)
        est._last_imu_t = float(t)
        if est._baro(BaroEvent(float(t), p_pa)):
            fused = float(t)
    return fused


def _consider(est: Estimator, minutes: float) -> float:
    p = est.p
    return p.baro_offset_sigma_m**2 + p.baro_drift_m_per_min**2 * minutes


def test_without_ultrasonic_height_the_reported_height_variance_carries_the_offset_error() -> None:
    est = _hovering(Mode.DEAD_RECKONING, sigma_down_m=0.01)
    last = _feed_baro(est, 0.0, 20.0)
    assert est.counters.fused["baro"] > 50 and last > 19.0  # the updates ran and narrowed the filter's height...
    assert est.P[2, 2] < 0.05**2
    sol = est._solution()
    # ...while the reported variance adds the offset's error, grown over the time since it was learned.
    assert math.isclose(sol.P[2, 2], est.P[2, 2] + _consider(est, est.t / 60.0), rel_tol=1e-12)
    expected = est.P.copy()
    expected[2, 2] = sol.P[2, 2]
    np.testing.assert_array_equal(sol.P, expected)  # nothing else changes


def test_the_term_changes_no_estimate_and_no_gain() -> None:
    with_term = _hovering(Mode.DEAD_RECKONING, sigma_down_m=0.01)
    without = _hovering(Mode.DEAD_RECKONING, sigma_down_m=0.01, baro_offset_sigma_m=0.0, baro_drift_m_per_min=0.0)
    p_pa = pressure_at_height_pa(1.62)  # 12 cm above the state's height: the updates move the estimate
    for est in (with_term, without):
        for t in np.arange(0.0, 10.0, 0.1):
            est.t = est._last_imu_t = float(t)
            est._baro(BaroEvent(float(t), p_pa))
            est._solution()
    assert with_term.state.p_n[2] < -1.51  # pulled up towards the barometer
    np.testing.assert_array_equal(with_term.state.p_n, without.state.p_n)
    np.testing.assert_array_equal(with_term.P, without.P)
    assert with_term._solution().P[2, 2] > without._solution().P[2, 2] + 0.19**2


def test_the_term_grows_with_the_time_since_the_offset_was_learned() -> None:
    est = _hovering(Mode.DEAD_RECKONING, sigma_down_m=0.01)
    _feed_baro(est, 0.0, 1.0)
    t_early = est.t
    early = est._solution().P[2, 2] - est.P[2, 2]
    _feed_baro(est, 239.0, 240.0)  # four minutes later: the random walk has grown by 4 x drift^2
    late = est._solution().P[2, 2] - est.P[2, 2]
    assert math.isclose(early, _consider(est, t_early / 60.0), rel_tol=1e-9)
    assert math.isclose(late, _consider(est, est.t / 60.0), rel_tol=1e-9)
    assert late - early > 3.9 * est.p.baro_drift_m_per_min**2


def test_while_ultrasonic_aided_the_reported_height_is_the_filters_own() -> None:
    est = _hovering(Mode.AIDED, sigma_down_m=0.05)
    _feed_baro(est, 0.0, 2.0)
    assert est.counters.fused["baro"] > 5
    np.testing.assert_array_equal(est._solution().P, est.P)
