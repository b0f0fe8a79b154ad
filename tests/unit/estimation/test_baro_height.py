"""The barometric height update and the floor its common offset error puts under the down variance."""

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


def _hovering(mode: Mode, sigma_down_m: float) -> Estimator:
    """An estimator hovering at 1.5 m above the origin (NED down -1.5 m), its baro offset learned at t = 0."""
    est = Estimator(EstimatorParams(ins=InsParams(math.radians(50.0), ALT_M)))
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


def _expected_floor(est: Estimator, t: float) -> float:
    p = est.p
    return p.baro_offset_sigma_m**2 + p.baro_drift_m_per_min**2 * t / 60.0


def test_without_ultrasonic_height_baro_updates_never_shrink_the_height_variance_below_the_offset_error() -> None:
    est = _hovering(Mode.DEAD_RECKONING, sigma_down_m=0.01)
    last = _feed_baro(est, 0.0, 20.0)
    assert est.counters.fused["baro"] > 50 and last > 19.0  # the updates ran...
    # ...and the down variance sits at the offset's error grown over the time since it was learned.
    assert math.isclose(est.P[2, 2], _expected_floor(est, last), rel_tol=1e-9)
    np.testing.assert_array_equal(est.P, est.P.T)
    assert np.all(np.linalg.eigvalsh(est.P) > 0.0)


def test_the_floor_grows_with_the_time_since_the_offset_was_learned() -> None:
    est = _hovering(Mode.DEAD_RECKONING, sigma_down_m=0.01)
    first = _feed_baro(est, 0.0, 1.0)
    early = est.P[2, 2]
    last = _feed_baro(est, 239.0, 240.0)  # four minutes later: the random walk has grown by 4 x drift^2
    assert math.isclose(early, _expected_floor(est, first), rel_tol=1e-9)
    assert math.isclose(est.P[2, 2], _expected_floor(est, last), rel_tol=1e-9)
    assert est.P[2, 2] - early > 3.9 * est.p.baro_drift_m_per_min**2


def test_while_ultrasonic_aided_the_baro_update_narrows_the_height_as_usual() -> None:
    est = _hovering(Mode.AIDED, sigma_down_m=0.05)
    before = est.P[2, 2]
    _feed_baro(est, 0.0, 2.0)
    assert est.counters.fused["baro"] > 5
    assert est.P[2, 2] < before < est.p.baro_offset_sigma_m**2  # no floor: the ranges keep the offset learned
