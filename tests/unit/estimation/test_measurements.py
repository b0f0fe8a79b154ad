"""Measurement models: every Jacobian against finite differences through inject_error, at random tilted states."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadlocd.core.frames import (
    dcm_from_euler,
    dcm_from_quat,
    earth_rate_n,
    euler_from_quat,
    quat_from_dcm,
    quat_from_euler,
)
from quadlocd.estimation.measurements import Measurement
from quadlocd.estimation.measurements.body_velocity import body_velocity, sensor_axes
from quadlocd.estimation.measurements.heading import heading
from quadlocd.estimation.measurements.height import baro_height
from quadlocd.estimation.measurements.position import position
from quadlocd.estimation.measurements.ranges import beacon_range
from quadlocd.estimation.measurements.zero_velocity import zaru, zupt
from quadlocd.estimation.state import BG, DP, DV, N_STATES, PSI, NominalState, inject_error

vec3 = st.tuples(*(st.floats(-1.0, 1.0),) * 3).map(np.array)
euler = st.tuples(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-math.pi, math.pi))
states = st.builds(
    lambda e, p, v, bg, ba: NominalState(20.0 * p, 5.0 * v, quat_from_euler(*e), 0.05 * bg, 0.3 * ba),
    euler, vec3, vec3, vec3, vec3,
)
levers = vec3.map(lambda v: 0.3 * v)
EPS = 1e-6
EXAMPLES = settings(max_examples=40, deadline=None)


def assert_jacobian_matches_finite_differences(model, state: NominalState, angle: bool = False) -> None:
    """H of ``model(state)`` against central differences of ``model(inject_error(state, +-eps e_j)).z``.

    ``angle``: the innovation is an angle, its differences are wrapped to (-pi, pi].
    """
    H = model(state).H
    fd = np.zeros_like(H)
    for j in range(N_STATES):
        dx = np.zeros(N_STATES)
        dx[j] = EPS
        z_plus, z_minus = model(inject_error(state, dx)).z, model(inject_error(state, -dx)).z
        diff = z_plus - z_minus
        if angle:
            diff = np.remainder(diff + math.pi, 2.0 * math.pi) - math.pi
        fd[:, j] = diff / (2.0 * EPS)
    scale = max(1.0, float(np.abs(H).max()))
    np.testing.assert_allclose(H, fd, rtol=1e-6, atol=1e-6 * scale)


@EXAMPLES
@given(states, st.floats(-math.pi, math.pi))
def test_heading_jacobian(state, yaw_meas):
    def yaw(s):
        return heading(s, yaw_meas, 0.05)

    assert_jacobian_matches_finite_differences(yaw, state, angle=True)


def test_heading_innovation_is_wrapped_and_level_jacobian_is_minus_one_on_psi_down():
    state = NominalState(q_nb=quat_from_euler(0.0, 0.0, math.radians(179.0)))
    m = heading(state, math.radians(-179.0), 0.1)
    assert m.z[0] == pytest.approx(math.radians(-2.0))
    np.testing.assert_allclose(m.H[0, PSI], [0.0, 0.0, -1.0], atol=1e-15)
    assert m.R[0, 0] == pytest.approx(0.01)
    # Tilted: [-tan(pitch) cos(yaw), -tan(pitch) sin(yaw), -1].
    pitch, yaw = 0.4, 1.0
    m = heading(NominalState(q_nb=quat_from_euler(0.3, pitch, yaw)), 0.0, 0.1)
    np.testing.assert_allclose(m.H[0, PSI], [-math.tan(pitch) * math.cos(yaw), -math.tan(pitch) * math.sin(yaw), -1.0])


@EXAMPLES
@given(states, vec3, levers, vec3)
def test_body_velocity_jacobian(state, omega, lever, axis):
    axes = sensor_axes(axis + np.array([1.5, 0.0, 0.0]))

    def flow(s):
        return body_velocity(s, np.array([2.0, 0.0, 0.0]), omega, lever, axes=axes, sigmas=np.array([0.3, 0.1, 0.2]))

    assert_jacobian_matches_finite_differences(flow, state)


def test_body_velocity_predicts_the_sensor_point_velocity_and_selects_rows():
    """Independent construction: velocity of a point on a rigid body is C_bn v + omega x l (omega body rate)."""
    C = dcm_from_euler(0.1, -0.2, 0.8)
    state = NominalState(v_n=np.array([3.0, -1.0, 0.5]), q_nb=quat_from_dcm(C), b_g=np.array([0.01, 0.0, -0.02]))
    omega_raw, lever = np.array([0.2, -0.3, 0.5]), np.array([0.2, 0.0, -0.1])
    m = body_velocity(state, np.zeros(3), omega_raw, lever, axes=sensor_axes(np.array([1.0, 0.0, 0.0])),
                      sigmas=np.array([0.3, 0.1, 0.2]))
    expected = C.T @ state.v_n + np.cross(omega_raw - state.b_g, lever)
    np.testing.assert_allclose(m.z, expected)  # FRD axes, measured zero
    np.testing.assert_allclose(m.R, np.diag([0.09, 0.01, 0.04]))
    fwd = m.select([0])
    assert fwd.z.shape == (1,) and fwd.H.shape == (1, N_STATES) and fwd.R.shape == (1, 1)
    assert fwd.R[0, 0] == pytest.approx(0.09)
    lateral_vertical = m.select([1, 2])
    np.testing.assert_allclose(lateral_vertical.R, np.diag([0.01, 0.04]))


@pytest.mark.parametrize("axis", [[1, 0, 0], [-1, 0, 0], [0, 0, 1], [0.3, -0.2, 0.9], [2.0, 1.0, 0.0]])
def test_sensor_axes_are_a_right_handed_orthonormal_basis_led_by_the_tube_axis(axis):
    A = sensor_axes(np.array(axis, dtype=float))
    np.testing.assert_allclose(A @ A.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(A) == pytest.approx(1.0)
    np.testing.assert_allclose(A[0], np.array(axis) / np.linalg.norm(axis))


def test_sensor_axes_of_a_forward_tube_are_the_body_axes():
    np.testing.assert_allclose(sensor_axes(np.array([1.0, 0.0, 0.0])), np.eye(3), atol=1e-15)


@EXAMPLES
@given(states, levers, vec3)
def test_position_jacobian(state, lever, p_meas):
    def pos(s):
        return position(s, 10.0 * p_meas, lever, np.eye(3) * 0.01)

    assert_jacobian_matches_finite_differences(pos, state)


def test_position_of_the_antenna_point():
    C = dcm_from_euler(0.0, 0.0, math.pi / 2.0)  # facing east
    state = NominalState(p_n=np.array([1.0, 2.0, -3.0]), q_nb=quat_from_dcm(C))
    m = position(state, np.array([1.0, 2.5, -3.2]), np.array([0.5, 0.0, -0.2]), np.eye(3))
    # Antenna 0.5 m forward (east) and 0.2 m up: predicted [1, 2.5, -3.2], innovation zero.
    np.testing.assert_allclose(m.z, np.zeros(3), atol=1e-12)
    np.testing.assert_allclose(m.H[:, DP], np.eye(3))


@EXAMPLES
@given(states, levers, vec3)
def test_range_jacobian(state, lever, beacon):
    beacon_n = np.array([30.0, 30.0, -40.0]) * beacon + np.array([0.0, 0.0, -45.0])  # never at the antenna

    def rng(s):
        return beacon_range(s, 12.0, beacon_n, lever, 0.05)

    assert_jacobian_matches_finite_differences(rng, state)


def test_range_value():
    state = NominalState(p_n=np.array([3.0, 4.0, 0.0]))
    m = beacon_range(state, 5.5, np.zeros(3), np.zeros(3), 0.1)
    assert m.z[0] == pytest.approx(-0.5)
    np.testing.assert_allclose(m.H[0, DP], [0.6, 0.8, 0.0])



@EXAMPLES
@given(states)
def test_height_jacobian(state):
    def baro(s):
        return baro_height(s, 3.0, 1.5, 0.2)

    assert_jacobian_matches_finite_differences(baro, state)


def test_height_value():
    m = baro_height(NominalState(p_n=np.array([0.0, 0.0, -2.0])), 3.0, 0.5, 0.2)
    assert m.z[0] == pytest.approx(-0.5)  # predicted 2.0 + 0.5, measured 3.0
    assert m.R[0, 0] == pytest.approx(0.04)


@EXAMPLES
@given(states)
def test_zupt_jacobian(state):
    def still(s):
        return zupt(s, 0.02)

    assert_jacobian_matches_finite_differences(still, state)


@EXAMPLES
@given(states, vec3)
def test_zaru_jacobian(state, omega):
    w_ie = earth_rate_n(0.8)

    def no_turn(s):
        return zaru(s, 1e-3 * omega, w_ie, 1e-3)

    assert_jacobian_matches_finite_differences(no_turn, state)


def test_zaru_of_a_still_imu_with_a_bias_estimate_that_is_right_is_zero():
    q = quat_from_euler(0.2, -0.1, 2.0)
    w_ie = earth_rate_n(0.8)
    bias = np.array([0.01, -0.02, 0.003])
    state = NominalState(q_nb=q, b_g=bias)
    m = zaru(state, dcm_from_quat(q).T @ w_ie + bias, w_ie, 1e-3)
    np.testing.assert_allclose(m.z, np.zeros(3), atol=1e-15)
    np.testing.assert_allclose(m.H[:, BG], np.eye(3))
    np.testing.assert_allclose(zupt(NominalState(v_n=np.array([0.1, 0.0, 0.0])), 0.05).H[:, DV], np.eye(3))


def test_measurement_select_keeps_rows_and_their_noise():
    m = Measurement(np.array([1.0, 2.0, 3.0]), np.arange(45.0).reshape(3, 15), np.diag([1.0, 4.0, 9.0]))
    sub = m.select([2, 0])
    np.testing.assert_array_equal(sub.z, [3.0, 1.0])
    np.testing.assert_array_equal(sub.H, m.H[[2, 0]])
    np.testing.assert_array_equal(sub.R, np.diag([9.0, 1.0]))


def test_models_see_the_state_as_euler_angles_say():
    """Sanity of the yaw convention the heading model uses: yaw from quat_from_euler round-trips."""
    state = NominalState(q_nb=quat_from_euler(0.1, 0.2, -2.5))
    assert heading(state, euler_from_quat(state.q_nb)[2], 0.1).z[0] == pytest.approx(0.0, abs=1e-12)


@EXAMPLES
@given(states, vec3, levers, vec3)
def test_level_velocity_jacobian(state, omega, lever, axis):
    from quadlocd.estimation.measurements.body_velocity import level_velocity

    a = axis + np.array([1.5, 0.0, 0.0])

    def zeros(s):
        return level_velocity(s, omega, lever, axis_b=a, sigmas=np.array([0.1, 0.2]))

    assert_jacobian_matches_finite_differences(zeros, state)


def test_level_velocity_ignores_the_tilt_that_the_body_frame_sees():
    """Pitched 20 deg nose down, flying 3 m/s level along the nose: the body's own vertical axis moves at
    3 sin(20 deg) ~ 1 m/s, the level frame's down axis not at all."""
    from quadlocd.estimation.measurements.body_velocity import level_velocity

    yaw = 0.7
    state = NominalState(v_n=3.0 * np.array([math.cos(yaw), math.sin(yaw), 0.0]),
                         q_nb=quat_from_euler(0.1, math.radians(-20.0), yaw))
    body = body_velocity(state, np.zeros(3), np.zeros(3), np.zeros(3), axes=sensor_axes(np.array([1.0, 0.0, 0.0])),
                         sigmas=np.ones(3))
    assert abs(body.z[2]) == pytest.approx(3.0 * math.sin(math.radians(20.0)), rel=0.05)
    level = level_velocity(state, np.zeros(3), np.zeros(3), axis_b=np.array([1.0, 0.0, 0.0]), sigmas=np.ones(2))
    np.testing.assert_allclose(level.z, [0.0, 0.0], atol=1e-12)
