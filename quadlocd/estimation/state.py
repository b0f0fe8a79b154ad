"""The 15-state error vector, the nominal (full) state it corrects, and the correction itself.

Error state (paper eq. 2), in this order, each a slice of length 3:

``DP``  position error      dp = p_computed - p_true                 (m, NED)
``DV``  velocity error      dv = v_computed - v_true                 (m/s, NED)
``PSI`` attitude error psi: C_nb_computed = (I - [psi x]) C_nb_true  (rad, NED)
``BG``  gyro bias residual  db_g = b_g_true - b_g_estimated          (rad/s, FRD)
``BA``  accel bias residual db_a = b_a_true - b_a_estimated          (m/s^2, FRD)

With these signs the error dynamics are the paper's eq. 3 as printed (with its tau_bg typo
fixed to tau_ba in the last block): ``d(dv)/dt = [f_n x] psi + C_nb db_a``,
``d(psi)/dt = -[omega_in x] psi - C_nb db_g``.

Measurements use ``z = h(x_computed) - z_measured`` (the paper's "INS minus measured"), so
``z ~ H dx + noise`` and the update estimates ``dx = K z``. :func:`correct` then applies
``p -= dp``, ``v -= dv``, ``C_nb <- exp([psi x]) C_nb`` (``q_nb <- q(psi) * q_nb``),
``b_g += db_g``, ``b_a += db_a``, after which the error state is zero again.

A pure heading error appears as ``yaw_computed = yaw_true - psi_D``: the heading Jacobian
is ``-1`` on ``PSI[2]`` (paper eq. 6 prints ``+1``; paper-notes.md explains why).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from quadlocd.core.frames import quat_from_rotvec, quat_mul, quat_normalize

Array = NDArray[np.float64]

N_STATES = 15
DP = slice(0, 3)
DV = slice(3, 6)
PSI = slice(6, 9)
BG = slice(9, 12)
BA = slice(12, 15)


@dataclass
class NominalState:
    """The navigation solution the error state corrects (frames and units in the module docstring)."""

    p_n: Array = field(default_factory=lambda: np.zeros(3))
    v_n: Array = field(default_factory=lambda: np.zeros(3))
    q_nb: Array = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    b_g: Array = field(default_factory=lambda: np.zeros(3))
    b_a: Array = field(default_factory=lambda: np.zeros(3))

    def copy(self) -> NominalState:
        return NominalState(self.p_n.copy(), self.v_n.copy(), self.q_nb.copy(), self.b_g.copy(), self.b_a.copy())


def correct(state: NominalState, dx: Array) -> None:
    """Apply an estimated error state ``dx`` (N_STATES,) to ``state`` in place (see module docstring).

    ``q_nb`` is replaced by a new array: ``normalize(q(psi) * q_nb)`` (core.frames' quat_from_rotvec,
    quat_mul and quat_normalize written out in floats).
    """
    state.p_n -= dx[DP]
    state.v_n -= dx[DV]
    x, y, z = dx[PSI].tolist()
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-8:
        # Second-order series, normalised; exact to double precision for such small angles.
        aw, ax, ay, az = 1.0 - angle * angle / 8.0, 0.5 * x, 0.5 * y, 0.5 * z
        n = math.sqrt(aw * aw + ax * ax + ay * ay + az * az)
        aw, ax, ay, az = aw / n, ax / n, ay / n, az / n
    else:
        sin_half = math.sin(0.5 * angle)
        aw, ax, ay, az = math.cos(0.5 * angle), x / angle * sin_half, y / angle * sin_half, z / angle * sin_half
    bw, bx, by, bz = state.q_nb.tolist()
    qw = aw * bw - ax * bx - ay * by - az * bz
    qx = aw * bx + ax * bw + ay * bz - az * by
    qy = aw * by - ax * bz + ay * bw + az * bx
    qz = aw * bz + ax * by - ay * bx + az * bw
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if qw < 0.0:
        n = -n
    state.q_nb = np.array([qw / n, qx / n, qy / n, qz / n])
    state.b_g += dx[BG]
    state.b_a += dx[BA]


def inject_error(true_state: NominalState, dx: Array) -> NominalState:
    """The computed state whose error relative to ``true_state`` is ``dx`` (inverse of :func:`correct`).

    Used by tests to build states with a known error, e.g. for finite-difference Jacobians.
    """
    s = true_state.copy()
    s.p_n += dx[DP]
    s.v_n += dx[DV]
    s.q_nb = quat_normalize(quat_mul(quat_from_rotvec(-dx[PSI]), s.q_nb))
    s.b_g -= dx[BG]
    s.b_a -= dx[BA]
    return s
