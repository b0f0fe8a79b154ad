"""Rotor-drag aiding: the learner recovers a known drag and draft, refuses data that cannot separate them, and
the measurement's Jacobian matches finite differences."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given

from quadlocd.core.frames import dcm_from_euler, dcm_from_quat
from quadlocd.estimation.drag import EPOCH_S, DragLearner, drag_velocity
from tests.unit.estimation.test_measurements import EXAMPLES, assert_jacobian_matches_finite_differences, states

K_TRUE = 0.3
WIND_TRUE = np.array([0.2, -0.1])


def _fly(learner: DragLearner, rng: np.random.Generator, n: int, *, headings: bool = True, speeds: bool = True,
         k: float = K_TRUE, noise: float = 0.05) -> None:
    """``n`` epochs of level flight: the body-frame specific force is exactly -k v_air (plus white noise)."""
    for i in range(n):
        yaw = rng.uniform(-math.pi, math.pi) if headings else 0.4
        c_nb = dcm_from_euler(rng.normal(0, 0.05), rng.normal(0, 0.05), yaw)
        v_n = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), 0.0]) if speeds else c_nb @ np.array([1.2, 0, 0])
        v_b = c_nb.T @ v_n
        v_air_b = c_nb.T @ (v_n - np.array([*WIND_TRUE, 0.0]))
        f = -k * v_air_b[:2] + rng.normal(0.0, noise, 2)
        learner.add(i * EPOCH_S, f, v_b[:2], c_nb)


def test_learner_recovers_drag_and_draft_within_its_own_uncertainty():
    learner = DragLearner()
    _fly(learner, np.random.default_rng(1), 400)
    assert learner.ready()
    assert learner.theta is not None
    err = learner.theta - np.array([K_TRUE, K_TRUE * WIND_TRUE[0], K_TRUE * WIND_TRUE[1]])
    nees = float(err @ np.linalg.solve(learner.covariance(), err))
    assert nees < 16.3  # chi2(3) 99.9 %
    np.testing.assert_allclose(learner.wind_n(), WIND_TRUE, atol=0.03)
    assert abs(learner.residual_std - 0.05) < 0.01


def test_no_drag_in_the_force_is_not_used():
    learner = DragLearner()
    _fly(learner, np.random.default_rng(2), 400, k=0.0)
    assert not learner.ready()


def test_one_heading_at_one_speed_cannot_separate_drag_from_draft():
    learner = DragLearner()
    _fly(learner, np.random.default_rng(3), 400, headings=False, speeds=False)
    assert not learner.ready()


def test_too_little_flight_is_not_used():
    learner = DragLearner()
    _fly(learner, np.random.default_rng(4), 10)
    assert not learner.ready()


def test_measurement_is_the_true_velocity_for_noise_free_force():
    learner = DragLearner()
    _fly(learner, np.random.default_rng(5), 400, noise=1e-4)
    c_nb = dcm_from_euler(0.05, -0.08, 2.0)
    v_n = np.array([1.1, -0.7, 0.1])
    b_a = np.array([0.02, -0.03, 0.01])
    f = -K_TRUE * (c_nb.T @ (v_n - np.array([*WIND_TRUE, 0.0])))[:2] + b_a[:2]
    m = drag_velocity(learner, np.array([*f, -9.8]), b_a, (c_nb.T @ v_n)[:2], c_nb, v_n)
    np.testing.assert_allclose(m.z, 0.0, atol=2e-3)
    assert np.all(np.sqrt(np.diag(m.R)) >= 0.05)  # the draft's wander floor


@EXAMPLES
@given(states)
def test_drag_jacobian(state):
    learner = DragLearner()
    _fly(learner, np.random.default_rng(6), 200)
    f_b = np.array([0.3, -0.2, -9.8])

    def model(s):
        c_nb = dcm_from_quat(s.q_nb)
        return drag_velocity(learner, f_b, s.b_a, (c_nb.T @ s.v_n)[:2], c_nb, s.v_n)

    assert_jacobian_matches_finite_differences(model, state)
