"""Initialisation takes its position from the recent ultrasonic fixes, robust to the one that is far off."""

from __future__ import annotations

import math

import numpy as np

from quadlocd.core.frames import dcm_from_quat
from quadlocd.core.outputs import Mode
from quadlocd.estimation.filter import Estimator
from quadlocd.estimation.params import EstimatorParams
from quadlocd.estimation.strapdown import InsParams

G = 9.80665
P0 = np.array([-3.7, -9.2, -0.2])  # the antenna, NED m
OUTLIER = P0 + np.array([0.8, -0.8, 0.4])  # one fix through a reflection: 1.2 m off


def _estimator_with_fixes(velocity: np.ndarray, t_align: float, *, still: bool) -> Estimator:
    """An aligning estimator that saw 1.5 s of fixes along ``P0 + velocity (t - t_align)`` (1 cm noise, 20 Hz),
    the latest of them an outlier; 3 s of IMU samples before ``t_align``, quiet if ``still``, else shaking."""
    est = Estimator(EstimatorParams(ins=InsParams(math.radians(50.0), 300.0)))
    rng = np.random.default_rng(5)
    shake = 1e-4 if still else 0.2
    for t in np.arange(t_align - 3.0, t_align + 1e-9, 0.01):
        f_b = np.array([0.0, 0.0, -G]) + rng.normal(0.0, 10 * shake, 3)
        est._still.update(float(t), rng.normal(0.0, shake, 3), f_b)
    est._aligning_since = t_align - 3.5
    times = np.arange(t_align - 1.5, t_align - 0.01, 0.05)
    for tf in times[:-1]:
        fix = P0 + velocity * (tf - t_align) + rng.normal(0.0, 0.01, 3)
        est._note_fix(float(tf), fix)
    est._note_fix(float(times[-1]), OUTLIER + velocity * (times[-1] - t_align))
    return est


def _antenna(est: Estimator) -> np.ndarray:
    return est.state.p_n + dcm_from_quat(est.state.q_nb) @ est.p.antenna_body_m


def test_standing_still_the_filter_starts_at_the_median_fix_not_at_the_outlier() -> None:
    est = _estimator_with_fixes(np.zeros(3), 10.0, still=True)
    assert est._try_align(10.0) and est.mode is Mode.AIDED
    np.testing.assert_allclose(_antenna(est), P0, atol=0.01)
    assert np.linalg.norm(_antenna(est) - OUTLIER) > 1.0


def test_restarting_in_flight_the_fixes_are_carried_to_the_alignment_time_with_the_track() -> None:
    v = np.array([1.2, -0.6, 0.0])
    est = _estimator_with_fixes(v, 10.0, still=False)
    assert est._try_align(10.0)
    # The track (Theil-Sen slope over the last 0.5 s) carries each fix to t; the outlier moves neither.
    np.testing.assert_allclose(_antenna(est), P0, atol=0.05)
    np.testing.assert_allclose(est.state.v_n, v, atol=0.1)


def test_with_fewer_than_three_fixes_the_latest_is_used() -> None:
    est = Estimator(EstimatorParams(ins=InsParams(math.radians(50.0), 300.0)))
    est._note_fix(9.5, P0)
    np.testing.assert_array_equal(est._initial_fix(10.0, np.zeros(3)), P0)
    est._note_fix(9.9, OUTLIER)
    np.testing.assert_allclose(est._initial_fix(10.0, np.array([1.0, 0.0, 0.0])), OUTLIER + np.array([0.1, 0.0, 0.0]))
