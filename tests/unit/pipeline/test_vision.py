"""VISION_POSITION_ESTIMATE / VISION_SPEED_ESTIMATE: covariance mapping, layout, rate and withholding."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadlocd.core.frames import euler_from_quat, quat_from_euler, quat_from_rotvec, quat_mul
from quadlocd.core.outputs import Mode, NavSolution
from quadlocd.estimation.predictor import Prediction
from quadlocd.estimation.state import N_STATES
from quadlocd.pipeline.vision import VisionOutput, VisionSettings, pose_covariance

DIAGONAL = (0, 6, 11, 15, 18, 20)  # protocols.md section 4.1


def random_p(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(N_STATES, N_STATES)) * 0.1
    return a @ a.T + np.eye(N_STATES) * 1e-4


def solution(P: np.ndarray, mode: Mode = Mode.AIDED, t: float = 100.0) -> NavSolution:
    q = np.array(quat_from_euler(0.1, -0.2, 2.0))
    return NavSolution(t=t, p_n=np.zeros(3), v_n=np.zeros(3), q_nb=q, euler=euler_from_quat(q), P=P, mode=mode,
                       since_position_s=0.0, reset_counter=3)


def prediction(t: float, lead: float = 0.15) -> Prediction:
    q = np.array(quat_from_euler(0.1, -0.2, 2.0))
    return Prediction(t, np.array([1.0, 2.0, -1.0]), np.array([0.5, 0.0, 0.1]), q, lead)


@pytest.mark.parametrize(("roll", "pitch", "yaw"), [(0.1, -0.2, 2.0), (-0.5, 0.6, -2.5), (0.0, 0.0, 0.0)])
def test_attitude_covariance_matches_a_finite_difference_jacobian(roll: float, pitch: float, yaw: float) -> None:
    """d(euler)/d(psi) by central differences of the true attitude exp(psi) q_computed."""
    P = random_p(1)
    q = np.array(quat_from_euler(roll, pitch, yaw))
    h = 1e-6
    jac = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        plus = np.array(euler_from_quat(quat_mul(quat_from_rotvec(d), q)))
        minus = np.array(euler_from_quat(quat_mul(quat_from_rotvec(-d), q)))
        diff = plus - minus
        diff[2] = math.remainder(diff[2], 2 * math.pi)
        jac[:, k] = diff / (2 * h)
    cov = pose_covariance(P, roll, pitch, yaw)
    np.testing.assert_allclose(cov[3:6, 3:6], jac @ P[6:9, 6:9] @ jac.T, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(cov[0:3, 0:3], P[0:3, 0:3])
    np.testing.assert_allclose(cov[0:3, 3:6], -P[0:3, 6:9] @ jac.T, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(cov, cov.T)


def test_messages_carry_the_prediction_and_the_covariance_diagonal_in_place() -> None:
    P = random_p(2)
    out = VisionOutput(VisionSettings())
    out.update(solution(P))
    msgs = out.prediction(prediction(1_800_000_000.123456))
    assert [m.get_type() for m in msgs] == ["VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE"]
    vpe, vse = msgs
    assert vpe.usec == 1_800_000_000_123_456
    assert (vpe.x, vpe.y, vpe.z) == (1.0, 2.0, -1.0)
    assert vpe.reset_counter == 3 and vse.reset_counter == 3
    assert vpe.yaw == pytest.approx(2.0) and vpe.pitch == pytest.approx(-0.2)
    cov = pose_covariance(P, vpe.roll, vpe.pitch, vpe.yaw)
    assert [vpe.covariance[i] for i in DIAGONAL] == pytest.approx(list(np.diag(cov)), rel=1e-6)
    assert vpe.covariance[1] == pytest.approx(cov[0, 1], rel=1e-6)  # north-east
    assert list(vse.covariance) == pytest.approx(list(P[3:6, 3:6].reshape(9)), rel=1e-6)


@pytest.mark.parametrize(("imu_hz", "rate_hz", "expected_hz"),
                         [(100, 30, 30), (50, 30, 25), (200, 50, 40), (100, 5, 5)])
def test_rate_follows_the_setting_on_sample_times_never_closer_than_25_ms(imu_hz: int, rate_hz: float,
                                                                         expected_hz: float) -> None:
    out = VisionOutput(VisionSettings(rate_hz=rate_hz, speed_estimate=False))
    out.update(solution(np.eye(N_STATES) * 0.01))
    times = []
    for k in range(imu_hz * 20):
        t = 1000.0 + k / imu_hz
        if out.prediction(prediction(t)):
            times.append(t)
    assert len(times) / 20.0 == pytest.approx(expected_hz, rel=0.01)
    assert min(np.diff(times)) >= 0.025 - 1e-9


def test_nothing_is_sent_while_aligning_uncertain_or_stalled() -> None:
    out = VisionOutput(VisionSettings(max_position_std_m=1.0, max_solution_age_s=0.5))
    assert out.prediction(prediction(1.0)) == []
    assert out.withheld_reason == "filter aligning"
    out.update(solution(np.eye(N_STATES) * 0.01, Mode.ALIGNING))
    assert out.prediction(prediction(2.0)) == []
    P = np.eye(N_STATES) * 0.01
    P[0, 0] = P[1, 1] = 0.6  # horizontal sigma 1.1 m
    out.update(solution(P, Mode.DEAD_RECKONING))
    assert out.prediction(prediction(3.0)) == []
    assert out.withheld_reason == "position uncertain (1.1 m)"
    out.update(solution(np.eye(N_STATES) * 0.01))
    assert out.prediction(prediction(4.0, lead=0.8)) == []
    assert out.withheld_reason is not None and out.withheld_reason.startswith("filter stalled")
    assert out.prediction(prediction(5.0)) != []
    assert out.withheld_reason is None
    assert out.sent == 1 and sum(out.withheld.values()) == 4
