"""The output predictor against an oracle: plain strapdown over the same IMU samples."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from quadlocd.core.events import ImuEvent
from quadlocd.core.frames import quat_from_euler, quat_from_rotvec, quat_mul
from quadlocd.core.outputs import Mode, NavSolution
from quadlocd.estimation.predictor import OutputPredictor
from quadlocd.estimation.state import N_STATES, NominalState
from quadlocd.estimation.strapdown import InsParams, propagate

INS = InsParams(lat_rad=math.radians(51.0), alt_m=1100.0)
DT = 0.02
DELAY = 7  # samples between the newest IMU sample and the filter solution (0.14 s at 50 Hz)


def imu_stream(n: int, seed: int = 0) -> list[ImuEvent]:
    """A manoeuvring vehicle: varying rates and forces around hover."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = 1000.0 + k * DT
        omega = np.array([0.3 * math.sin(0.7 * t), 0.2 * math.cos(0.5 * t), 0.4]) + rng.normal(0, 0.01, 3)
        f = np.array([0.8 * math.sin(0.3 * t), 0.5, -9.81]) + rng.normal(0, 0.05, 3)
        out.append(ImuEvent(t=t, omega_b=omega, f_b=f))
    return out


def oracle(events: list[ImuEvent], start: NominalState) -> list[NominalState]:
    """The strapdown state after each sample, from ``start`` at ``events[0].t``."""
    s = start.copy()
    states = [s.copy()]
    prev = (events[0].omega_b, events[0].f_b)
    for a, b in itertools.pairwise(events):
        propagate(s, b.omega_b, b.f_b, b.t - a.t, INS, prev=prev)
        prev = (b.omega_b, b.f_b)
        states.append(s.copy())
    return states


def solution(t: float, s: NominalState, reset_counter: int = 0) -> NavSolution:
    return NavSolution(t=t, p_n=s.p_n.copy(), v_n=s.v_n.copy(), q_nb=s.q_nb.copy(), euler=(0.0, 0.0, 0.0),
                       P=np.eye(N_STATES), mode=Mode.AIDED, since_position_s=0.0, reset_counter=reset_counter)


START = NominalState(np.array([1.0, 2.0, -1.5]), np.array([0.5, -0.2, 0.0]),
                     np.array(quat_from_euler(0.05, -0.03, 1.2)), np.zeros(3), np.zeros(3))


def run(events: list[ImuEvent], solutions: list[NominalState], reset_at: int | None = None) -> list[np.ndarray]:
    """Feed samples; after sample k, the filter solution for sample k - DELAY. Returns predicted positions."""
    pred = OutputPredictor(INS)
    out = []
    for k, ev in enumerate(events):
        p = pred.imu(ev)
        j = k - DELAY
        if j >= 0:
            rc = 1 if reset_at is not None and j >= reset_at else 0
            pred.correct(solution(events[j].t, solutions[j], rc), solutions[j].b_g, solutions[j].b_a)
            p = pred.prediction()
        out.append(np.full(3, np.nan) if p is None else p.p_n)
    return out


def test_uncorrected_prediction_is_the_strapdown_state_now() -> None:
    events = imu_stream(400)
    truth = oracle(events, START)
    predicted = run(events, truth)
    err = [np.linalg.norm(predicted[k] - truth[k].p_n) for k in range(DELAY, len(events))]
    assert max(err) < 1e-9


def test_a_correction_moves_the_prediction_by_the_filter_change() -> None:
    """The filter's state differs from the strapdown by dp + dv (t - t0) from sample 100 on."""
    events = imu_stream(400, seed=1)
    free = oracle(events, START)
    k0 = 100
    corrected_start = free[k0].copy()
    corrected_start.p_n += np.array([0.10, -0.05, 0.02])
    corrected_start.v_n += np.array([0.0, 0.03, 0.0])
    after = oracle(events[k0:], corrected_start)
    filt = free[:k0] + after
    predicted = run(events, filt)
    for k in range(k0 + DELAY, len(events)):
        # the filter's change reaches the prediction once the corrected solution is out
        assert np.linalg.norm(predicted[k] - filt[k].p_n) < 1e-6, k
    # and before, the prediction followed the uncorrected strapdown
    assert np.linalg.norm(predicted[k0 + DELAY - 1] - free[k0 + DELAY - 1].p_n) < 1e-9


def test_attitude_and_bias_corrections_are_followed() -> None:
    events = imu_stream(300, seed=2)
    free = oracle(events, START)
    k0 = 80
    st = free[k0].copy()
    st.q_nb = np.array(quat_mul(quat_from_rotvec(np.array([0.01, -0.005, 0.05])), st.q_nb))  # 3 deg yaw, 0.6 deg tilt
    st.b_g = np.array([0.001, -0.002, 0.003])
    after = oracle(events[k0:], st)
    filt = free[:k0] + after
    predicted = run(events, filt)
    err = [np.linalg.norm(predicted[k] - filt[k].p_n) for k in range(k0 + DELAY, len(events))]
    # the increments since the correction are rotated onto the new attitude: only earth-rate and bias
    # effects over the 0.14 s horizon remain (a first-order-only shift of dp, dv would leave ~1 mm)
    assert max(err) < 2e-5


def test_reset_reinitialises_from_the_solution() -> None:
    events = imu_stream(300, seed=3)
    free = oracle(events, START)
    k0 = 120
    jumped = free[k0].copy()
    jumped.p_n += np.array([1.5, -2.0, 0.0])  # a re-acquisition jump
    filt = free[:k0] + oracle(events[k0:], jumped)
    predicted = run(events, filt, reset_at=k0)
    for k in range(k0 + DELAY, len(events)):
        assert np.linalg.norm(predicted[k] - filt[k].p_n) < 1e-9


def test_imu_gap_stops_the_prediction_until_a_solution() -> None:
    events = imu_stream(100)
    truth = oracle(events, START)
    pred = OutputPredictor(INS, max_gap_s=0.5)
    assert pred.imu(events[0]) is None  # no solution yet
    pred.correct(solution(events[0].t, truth[0]), np.zeros(3), np.zeros(3))
    assert pred.imu(events[1]) is not None
    late = ImuEvent(t=events[1].t + 0.8, omega_b=events[2].omega_b, f_b=events[2].f_b)
    assert pred.imu(late) is None
    assert not pred.active
    assert pred.imu(events[1]) is None  # older than the newest sample: ignored


@pytest.mark.parametrize("capacity", [16])
def test_history_is_bounded_when_solutions_stop(capacity: int) -> None:
    events = imu_stream(200)
    truth = oracle(events, START)
    pred = OutputPredictor(INS, capacity=capacity)
    pred.imu(events[0])
    pred.correct(solution(events[0].t, truth[0]), np.zeros(3), np.zeros(3))
    for ev in events[1:]:
        p = pred.imu(ev)
    assert p is not None and np.linalg.norm(p.p_n - truth[-1].p_n) < 1e-9
