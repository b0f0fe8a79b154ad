"""Body-frame velocity at a sensor point: mass-flow forward speed plus non-holonomic zeros (paper eqs. 7-9).

Predicted velocity of the point at lever arm ``l_b`` (m, FRD, from the IMU), resolved on the
sensor axes ``A`` (rows: unit forward axis, then two axes completing a right-handed basis):

    h = A (C_bn v_n + omega_b x l_b),   omega_b = omega_measured - b_g.

Jacobian (state.py conventions; ``C_bn_computed = C_bn (I + [psi x])``):
``H_DV = A C_bn``, ``H_PSI = -A C_bn [v_n x]`` (paper eq. 9), ``H_BG = -A [l_b x]`` (the rate
is corrected with the estimated bias; zero for a sensor at the IMU).
"""

from __future__ import annotations

import math

import numpy as np

from quadlocd.core.frames import dcm_from_quat, skew
from quadlocd.estimation.measurements import Measurement
from quadlocd.estimation.state import BG, DV, N_STATES, PSI, Array, NominalState

_DOWN = np.array([0.0, 0.0, 1.0])
_FORWARD = np.array([1.0, 0.0, 0.0])


def sensor_axes(axis_b: Array) -> Array:
    """Right-handed orthonormal basis (3, 3), rows ``[a, a2, a3]``, with ``a = axis_b / |axis_b|``.

    ``a2 = down x a`` normalised (``axis_b = [1, 0, 0]`` gives FRD itself), or ``a x forward``
    when the axis is within 26 deg of vertical; ``a3 = a x a2``.
    """
    a = np.asarray(axis_b, dtype=float)
    a = a / np.linalg.norm(a)
    a2 = np.cross(_DOWN, a) if abs(float(a[2])) < 0.9 else np.cross(a, _FORWARD)
    a2 /= np.linalg.norm(a2)
    return np.vstack((a, a2, np.cross(a, a2)))


def body_velocity(state: NominalState, v_meas: Array, omega_meas_b: Array, lever_b: Array, *, axes: Array,
                  sigmas: Array) -> Measurement:
    """3-row model: ``v_meas`` (m/s) on ``axes`` (from :func:`sensor_axes`), e.g. ``[v_f, 0, 0]``.

    ``omega_meas_b``: raw gyro rate (rad/s, FRD; ``state.b_g`` is removed here, the rate is
    otherwise treated as known). ``sigmas`` (3,): noise std per axis (m/s); ``R`` is diagonal.
    Use ``.select([0])`` for the forward component alone.
    """
    C_bn = dcm_from_quat(state.q_nb).T
    AC = axes @ C_bn
    lever = np.asarray(lever_b, dtype=float)
    wx, wy, wz = (omega_meas_b - state.b_g).tolist()
    lx, ly, lz = lever.tolist()
    rot = np.array([wy * lz - wz * ly, wz * lx - wx * lz, wx * ly - wy * lx])  # omega_b x l_b
    h = AC @ state.v_n + axes @ rot
    H = np.zeros((3, N_STATES))
    H[:, DV] = AC
    H[:, PSI] = AC @ skew(-state.v_n)  # -AC [v x], the sign moved into the skew matrix (exact)
    H[:, BG] = axes @ skew(-lever)
    return Measurement(h - v_meas, H, np.diag(np.square(sigmas)))


def level_velocity(state: NominalState, omega_meas_b: Array, lever_b: Array, *, axis_b: Array,
                   sigmas: Array) -> Measurement:
    """The non-holonomic zeros of a multirotor, in the level frame of the sensor axis: 2 rows, the horizontal
    velocity across the axis' azimuth ``beta`` and the down velocity, both measured 0 (m/s) at the sensor point.

    A multirotor tilts to accelerate and against drag, while its velocity stays horizontal: in the body
    frame a vehicle pitched 20 deg at 3 m/s moves 1 m/s along its own vertical axis, and a zero there pulls
    the pitch (ArduCopter SITL in the loop, issue #14). In the level frame only the heading couples:

        h = [-sin(beta), cos(beta), 0; 0, 0, 1] (v_n + C_nb (omega_b x l_b)),   beta = azimuth of C_nb a,

    ``H_PSI`` from the azimuth's dependence on the attitude (as for the heading, tilt terms included) and
    from the lever arm; ``H_BG`` from the lever arm. ``sigmas`` (2,): noise std per row (m/s).
    """
    C_nb = dcm_from_quat(state.q_nb)
    a = np.asarray(axis_b, dtype=float)
    f, cb, sb = _azimuth(C_nb, a / np.linalg.norm(a))
    rho2 = f[0] * f[0] + f[1] * f[1]
    L = np.array([[-sb, cb, 0.0], [0.0, 0.0, 1.0]])
    lever = np.asarray(lever_b, dtype=float)
    r_n = C_nb @ np.cross(omega_meas_b - state.b_g, lever)
    v = state.v_n + r_n
    H = np.zeros((2, N_STATES))
    H[:, DV] = L
    dbeta = np.array([-f[2] * f[0] / rho2, -f[2] * f[1] / rho2, 1.0])
    H[:, PSI] = L @ skew(r_n)
    H[0, PSI] += (cb * v[0] + sb * v[1]) * dbeta
    H[:, BG] = L @ C_nb @ skew(-lever)
    return Measurement(L @ v, H, np.diag(np.square(sigmas)))


def level_axes_velocity(C_nb: Array, v_n: Array, axis_b: Array) -> Array:
    """The velocity ``v_n`` (NED m/s) along, across and down the level frame of the sensor axis ``axis_b``
    (body FRD) at attitude ``C_nb`` (see :func:`level_velocity`)."""
    _, cb, sb = _azimuth(C_nb, np.asarray(axis_b, dtype=float))
    return np.array([cb * v_n[0] + sb * v_n[1], -sb * v_n[0] + cb * v_n[1], v_n[2]])


def _azimuth(C_nb: Array, axis_b: Array) -> tuple[Array, float, float]:
    """The axis in the navigation frame and the cosine and sine of its azimuth (from north, clockwise)."""
    f = C_nb @ axis_b
    beta = math.atan2(f[1], f[0])
    return f, math.cos(beta), math.sin(beta)
