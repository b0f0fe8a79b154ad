"""The course-over-ground heading check on synthetic aided flight: what resets, what never does."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadlocd.estimation.heading_check import CourseHeadingCheck

RATE_HZ = 20.0


def fly(true_heading_deg: float, heading_error_deg: float, sideslip_deg: float, speed: float, seconds: float,
        *, sigma_yaw_deg: float = 2.0, noise: float = 0.0, seed: int = 0) -> list[tuple[float, float]]:
    """Feed a check with a vehicle flying ``speed`` m/s at ``sideslip_deg`` off its nose; the filter's
    heading is ``heading_error_deg`` off. Returns (t, correction) for each reset called."""
    rng = np.random.default_rng(seed)
    check = CourseHeadingCheck()
    resets = []
    for k in range(int(seconds * RATE_HZ)):
        t = k / RATE_HZ
        course = math.radians(true_heading_deg + sideslip_deg) + noise * 0.2 * rng.standard_normal()
        v_n, v_e = speed * math.cos(course), speed * math.sin(course)
        v_tube = speed * math.cos(math.radians(sideslip_deg)) + noise * rng.standard_normal()
        est = math.radians(true_heading_deg + heading_error_deg)
        c = check.update(t, v_n, v_e, est, math.radians(sigma_yaw_deg), v_tube)
        if c is not None:
            resets.append((t, c))
    return resets


@pytest.mark.parametrize("error_deg", [-120.0, -60.0, 50.0, 90.0, 170.0])
def test_a_gross_heading_error_is_reset_once_by_the_error(error_deg: float) -> None:
    resets = fly(30.0, error_deg, 0.0, 1.0, 10.0)
    assert len(resets) >= 1
    t, c = resets[0]
    assert 2.3 <= t <= 3.1  # the window filled
    assert math.degrees(c) == pytest.approx(-error_deg, abs=0.01)


def test_noisy_slow_flight_still_resets_close_to_the_error() -> None:
    resets = fly(200.0, 60.0, 0.0, 0.4, 10.0, noise=0.08, seed=3)
    assert resets
    assert math.degrees(resets[0][1]) == pytest.approx(-60.0, abs=6.0)


@pytest.mark.parametrize("sideslip_deg", [45.0, -60.0, 90.0, 180.0])
def test_a_vehicle_flying_sideways_with_the_right_heading_never_resets(sideslip_deg: float) -> None:
    assert fly(10.0, 0.0, sideslip_deg, 1.0, 20.0, noise=0.05) == []


def test_small_errors_slow_flight_and_confident_filters_never_reset() -> None:
    assert fly(0.0, 40.0, 0.0, 1.0, 20.0) == []  # below 45 deg: the EKF's own business
    assert fly(0.0, 60.0, 0.0, 0.2, 20.0) == []  # too slow for the course to mean anything
    assert fly(0.0, 60.0, 0.0, 1.0, 20.0, sigma_yaw_deg=13.0) == []  # within 5 sigma


def test_disagreeing_evidence_is_not_enough() -> None:
    # A vehicle weaving +-50 deg around its course (the evidence does not agree within 20 deg).
    check = CourseHeadingCheck()
    for k in range(400):
        t = k / RATE_HZ
        slip = math.radians(50.0 if (k // 10) % 2 else -50.0)
        assert check.update(t, math.cos(slip), math.sin(slip), 0.0, 0.02, 1.0) is None


def test_diagonal_flight_with_an_overreading_flow_sensor_does_not_reset() -> None:
    # 50 deg of true sideslip (beyond the 45 deg threshold) with an uncalibrated tube reading 30 % high.
    check = CourseHeadingCheck()
    slip = math.radians(50.0)
    for k in range(400):
        c = check.update(k / RATE_HZ, math.cos(slip), math.sin(slip), 0.0, 0.02, 1.3 * math.cos(slip))
        assert c is None
