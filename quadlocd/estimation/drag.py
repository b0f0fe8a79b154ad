"""Rotor-drag velocity aiding: a multirotor's horizontal specific force measures its air velocity.

The thrust of a multirotor acts along body -z. What the accelerometer measures in the rotor plane
(body x and y) is then, to first order, the rotor (momentum) drag, which opposes the air velocity
in that plane: ``f_bj = -k (C_bn (v_n - w_n))_j + b_aj``, ``j`` in {x, y}, with ``k`` (1/s) the
drag coefficient and ``w_n`` the air's velocity (NED m/s, a draft). This is what ArduPilot's
EKF3 fuses with ``EK3_DRAG_MCOEF`` and PX4's EKF2 with its drag fusion. Unlike a non-holonomic zero
it is a measurement: it sees a sideways velocity the vehicle really has, whichever way its nose
points, and it cannot be satisfied by an estimate that merely agrees with itself.

**Learned while position-aided** (:class:`DragLearner`), never configured: per epoch of
:data:`EPOCH_S`, the mean body-frame specific force less the estimated accelerometer bias is
regressed on the epoch's mean ground velocity in body axes and on the body axes' north and
east components. Linear least squares in ``theta = [k, k w_N, k w_E]``:

    f_bj - b_aj = -k v_bj + (k w_N) C_nb[0, j] + (k w_E) C_nb[1, j],

with exponential forgetting (:data:`MEMORY_S`), so a slowly changing draft is followed. The residual
variance is learned with it and sets the aiding's noise. The vehicle must fly several headings or
speeds for ``k`` and the wind to separate; until the fit is :meth:`DragLearner.ready` (``k``
clearly positive, its relative uncertainty small), the aiding is not used.

**Fused in dead reckoning** (:func:`drag_velocity`): the two body-axis ground velocities
``v_bj = -(f_bj - b_aj) / k + (C_bn w_n)_j`` as a measurement, with the residual noise, the
uncertainty of ``theta`` and a floor for the draft changing during the outage
(:data:`WIND_WANDER_MPS`). The accelerometer bias enters with its own Jacobian.

Units SI; frames NED and FRD (:mod:`quadlocd.core.frames`).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from quadlocd.core.frames import skew
from quadlocd.estimation.measurements import Measurement
from quadlocd.estimation.state import BA, DV, N_STATES, PSI, Array

EPOCH_S: Final = 0.5
"""Length of one drag epoch (specific force and velocity averaged over it), s."""
MEMORY_S: Final = 180.0
"""Time constant of the learner's exponential forgetting, s."""
LEARN_MIN_S: Final = 10.0
"""Aided, airborne flight needed before the fit may be used, s."""
K_MIN_PER_S: Final = 0.05
"""Smallest drag coefficient the aiding is used with, 1/s (below it the force says little of the speed)."""
K_REL_STD_MAX: Final = 0.1
"""Largest relative standard deviation of the learned coefficient the aiding is used with."""
WIND_WANDER_MPS: Final = 0.05
"""Noise floor of a drag velocity for the draft changing in an outage, m/s (per axis)."""
_RESIDUAL_PRIOR: Final = 0.05**2
"""Residual variance assumed before any is seen, (m/s^2)^2."""


class DragLearner:
    """Exponentially weighted least squares of the module docstring; times in the estimation time base, s."""

    def __init__(self) -> None:
        self._A = np.zeros((3, 3))
        self._b = np.zeros(3)
        self._res_var = _RESIDUAL_PRIOR
        self._weight = 0.0
        self._learned_s = 0.0
        self._last_t: float | None = None
        self.theta: Array | None = None
        """``[k, k w_N, k w_E]`` (1/s, m/s^2, m/s^2), None before a fit."""

    def add(self, t: float, f_b: Array, v_b: Array, c_nb: Array) -> None:
        """One aided epoch at ``t``: mean specific force less bias ``f_b`` (m/s^2, FRD x and y), mean ground
        velocity on the body axes ``v_b`` (m/s, x and y) and the mean body-to-NED DCM ``c_nb`` (3, 3)."""
        dt = EPOCH_S if self._last_t is None else min(max(t - self._last_t, 0.0), 5.0 * EPOCH_S)
        self._last_t = t
        lam = math.exp(-dt / MEMORY_S)
        for j in (0, 1):
            phi = np.array([-v_b[j], c_nb[0, j], c_nb[1, j]])
            y = float(f_b[j])
            if self.theta is not None:
                r = y - float(phi @ self.theta)
                self._res_var += (1.0 - lam) * (r * r - self._res_var)
            self._A = lam * self._A + np.outer(phi, phi)
            self._b = lam * self._b + phi * y
        self._weight = lam * self._weight + 2.0
        self._learned_s += dt
        if self._weight >= 20.0 and np.linalg.cond(self._A) < 1e8:
            self.theta = np.asarray(np.linalg.solve(self._A, self._b), dtype=np.float64)

    def covariance(self) -> Array:
        """Covariance of :attr:`theta` (3, 3), from the residual variance and the information seen."""
        return self._res_var * np.linalg.inv(self._A)

    @property
    def residual_std(self) -> float:
        """RMS of the specific-force residual of the fit, m/s^2."""
        return math.sqrt(self._res_var)

    def ready(self) -> bool:
        """Whether the fit is good enough to aid with (module docstring)."""
        if self.theta is None or self._learned_s < LEARN_MIN_S:
            return False
        k = float(self.theta[0])
        return k >= K_MIN_PER_S and math.sqrt(max(float(self.covariance()[0, 0]), 0.0)) <= K_REL_STD_MAX * k

    def wind_n(self) -> Array:
        """The learned horizontal air velocity [N, E], m/s (zero before a fit)."""
        if self.theta is None or self.theta[0] <= 0.0:
            return np.zeros(2)
        return np.asarray(self.theta[1:] / self.theta[0], dtype=float)


def drag_velocity(learner: DragLearner, f_b: Array, b_a: Array, v_b_pred: Array, c_nb: Array,
                  v_n: Array) -> Measurement:
    """Measurement of the body x and y ground velocity from the drag (module docstring), for a ready ``learner``.

    ``f_b``: mean specific force over the epoch (m/s^2, FRD); ``b_a``: the estimated accelerometer bias;
    ``v_b_pred``: the predicted mean body-axis ground velocity over the epoch (m/s, x and y); ``c_nb`` and
    ``v_n``: the current body-to-NED DCM and NED velocity, for the draft's body components and the Jacobian
    (state.py conventions, as in :func:`~quadlocd.estimation.measurements.body_velocity.body_velocity`).

    With ``f = -k (v_b - w_b) + b_a + noise``, the measured ``y = -(f - b_a_est) / k + w_b_est`` is
    ``v_b - db_a / k`` plus noise, so ``z = h - y`` has ``+1 / k`` on the bias residual of its axis.
    """
    assert learner.theta is not None
    k, kw_n, kw_e = (float(x) for x in learner.theta)
    u = np.asarray(f_b[:2], dtype=float) - np.asarray(b_a[:2], dtype=float)
    cov = learner.covariance()
    z = np.empty(2)
    var = np.empty(2)
    for j in (0, 1):
        y = (-float(u[j]) + kw_n * c_nb[0, j] + kw_e * c_nb[1, j]) / k
        g = np.array([-y / k, c_nb[0, j] / k, c_nb[1, j] / k])
        var[j] = learner.residual_std**2 / k**2 + float(g @ cov @ g) + WIND_WANDER_MPS**2
        z[j] = float(v_b_pred[j]) - y
    c_bn = c_nb.T
    H = np.zeros((2, N_STATES))
    H[:, DV] = c_bn[:2]
    w_n = np.array([*learner.wind_n(), 0.0])
    H[:, PSI] = c_bn[:2] @ skew(w_n - np.asarray(v_n, dtype=float))  # -C_bn [v_air x] (body_velocity's form)
    H[0, BA.start] = 1.0 / k
    H[1, BA.start + 1] = 1.0 / k
    return Measurement(z, H, np.diag(var))
