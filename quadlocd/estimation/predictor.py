"""The output predictor: the navigation state *now*, ahead of the filter's fusion horizon.

The filter runs a fusion horizon behind the newest arrival (events are fused in measurement
order, :mod:`quadlocd.pipeline.merge`), so its solutions are ~0.15 s old when they appear. A
flight controller needs the state at the latest IMU sample. :class:`OutputPredictor` keeps a
strapdown state of its own, advanced by every IMU sample as soon as it is decoded (same
mechanization as the filter, :func:`~quadlocd.estimation.strapdown.propagate`, with the
filter's latest bias estimates), and a short history of that state. When a filter solution
for time ``t_d`` appears, the predictor's states after ``t_d`` are moved onto it: with
``dq = q_filter q_pred(t_d)^-1`` (rotation ``R``) and ``tau = t - t_d``, the specific-force
increments since ``t_d`` are rotated by ``R`` and re-based on the filter's velocity and
position, ``v' = v_f + R (v - v_d - g tau) + g tau``, ``p' = p_f + v_f tau + R (p - p_d - v_d tau
- g tau^2/2) + g tau^2/2``, ``q' = dq q`` (``g = [0, 0, g0]``; exact but for the earth-rate and
transport terms over the horizon). PX4's output predictor works the same way, with smoothing.
The prediction is thus the filter solution propagated over the horizon by the IMU alone, at a
cost of a few small array operations per solution.

A filter reset (``reset_counter`` changed), a first solution, or a solution the history does
not hold re-initialises the predictor from the solution and re-propagates the recent IMU
samples. An IMU gap longer than ``max_gap_s`` stops the prediction until the next solution.
Frames and units as in :mod:`quadlocd.core`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from quadlocd.core.events import ImuEvent
from quadlocd.core.frames import dcm_from_quat, quat_conj, quat_mul
from quadlocd.core.outputs import NavSolution
from quadlocd.estimation.state import Array, NominalState
from quadlocd.estimation.strapdown import InsParams, propagate

_MATCH_S = 1e-6
"""Largest difference between a solution's time and a history time still taken as the same instant, s."""


def _left_product(p: Array) -> Array:
    """The 4x4 matrix ``L`` with ``p * q = L @ q`` (Hamilton, scalar first)."""
    w, x, y, z = (float(v) for v in p)
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


@dataclass(frozen=True, slots=True)
class Prediction:
    """The predicted state at the newest IMU sample ``t`` (s): ``p_n`` (m), ``v_n`` (m/s), ``q_nb``,
    and ``lead_s``, how far ``t`` is ahead of the filter solution it was corrected with (s)."""

    t: float
    p_n: Array
    v_n: Array
    q_nb: Array
    lead_s: float


class OutputPredictor:
    """Strapdown prediction from the delayed filter solution to the newest IMU sample (module docstring)."""

    def __init__(self, ins: InsParams, capacity: int = 1024, max_gap_s: float = 0.5) -> None:
        self.ins = ins
        self._g_n = np.array([0.0, 0.0, ins.g0])
        self.max_gap_s = max_gap_s
        self._cap = capacity
        self._t = np.zeros(capacity)
        self._p = np.zeros((capacity, 3))
        self._v = np.zeros((capacity, 3))
        self._q = np.zeros((capacity, 4))
        self._n = 0
        self._recent: deque[ImuEvent] = deque(maxlen=capacity)
        self._state: NominalState | None = None
        self._time = 0.0
        self._prev: tuple[Array, Array] | None = None
        self._reset_counter: int | None = None
        self._solution_t = 0.0
        self.reinitialisations = 0

    @property
    def active(self) -> bool:
        """Whether a prediction exists (a solution has been seen and the IMU has not stopped since)."""
        return self._state is not None

    def imu(self, ev: ImuEvent) -> Prediction | None:
        """Advance with one IMU sample as decoded; the prediction at ``ev.t``, or None (not active, stale sample)."""
        if self._recent and ev.t <= self._recent[-1].t:
            return None
        self._recent.append(ev)
        state = self._state
        if state is None:
            return None
        dt = ev.t - self._time
        if dt > self.max_gap_s:
            self._state = None
            return None
        propagate(state, ev.omega_b, ev.f_b, dt, self.ins, prev=self._prev)
        self._prev = (ev.omega_b, ev.f_b)
        self._time = ev.t
        self._store()
        return self.prediction()

    def prediction(self) -> Prediction | None:
        """The current prediction, or None when not active."""
        s = self._state
        if s is None:
            return None
        return Prediction(self._time, s.p_n.copy(), s.v_n.copy(), s.q_nb.copy(), self._time - self._solution_t)

    def correct(self, sol: NavSolution, b_g: Array, b_a: Array) -> None:
        """A filter solution for ``sol.t`` with the filter's gyro/accelerometer biases (rad/s, m/s^2)."""
        self._solution_t = sol.t
        i = self._find(sol.t)
        if self._state is None or i < 0 or sol.reset_counter != self._reset_counter:
            self._reinitialise(sol, b_g, b_a)
            return
        s = self._state
        dq = quat_mul(sol.q_nb, quat_conj(self._q[i]))
        rot = dcm_from_quat(dq)
        n = self._n
        later = slice(i + 1, n)
        tau = (self._t[later] - self._t[i])[:, None]
        g_tau = tau * self._g_n
        dv_f = self._v[later] - self._v[i] - g_tau
        dp_f = self._p[later] - self._p[i] - self._v[i] * tau - 0.5 * tau * g_tau
        self._v[later] = sol.v_n + dv_f @ rot.T + g_tau
        self._p[later] = sol.p_n + sol.v_n * tau + dp_f @ rot.T + 0.5 * tau * g_tau
        q = self._q[later] @ _left_product(dq).T
        self._q[later] = q / np.linalg.norm(q, axis=1)[:, None]
        last = n - 1
        s.p_n[:] = self._p[last]
        s.v_n[:] = self._v[last]
        s.q_nb = self._q[last].copy()
        s.b_g = np.array(b_g, dtype=float)
        s.b_a = np.array(b_a, dtype=float)
        self._drop_through(i)

    # -- history ------------------------------------------------------------------------------

    def _store(self) -> None:
        s = self._state
        assert s is not None
        if self._n == self._cap:
            self._drop_through(self._cap // 2 - 1)
        k = self._n
        self._t[k] = self._time
        self._p[k] = s.p_n
        self._v[k] = s.v_n
        self._q[k] = s.q_nb
        self._n = k + 1

    def _find(self, t: float) -> int:
        """Index of the history entry at ``t``, or -1."""
        n = self._n
        if n == 0:
            return -1
        i = int(np.searchsorted(self._t[:n], t - _MATCH_S))
        return i if i < n and abs(self._t[i] - t) <= _MATCH_S else -1

    def _drop_through(self, i: int) -> None:
        """Forget history entries ``0..i``."""
        keep = self._n - (i + 1)
        for arr in (self._t, self._p, self._v, self._q):
            arr[:keep] = arr[i + 1 : self._n]
        self._n = keep

    def _reinitialise(self, sol: NavSolution, b_g: Array, b_a: Array) -> None:
        """Start from ``sol`` and re-propagate the IMU samples decoded since ``sol.t``."""
        self.reinitialisations += 1
        self._reset_counter = sol.reset_counter
        s = NominalState(sol.p_n.copy(), sol.v_n.copy(), sol.q_nb.copy(),
                         np.array(b_g, dtype=float), np.array(b_a, dtype=float))
        self._state, self._time, self._n = s, sol.t, 0
        self._prev = None
        for ev in self._recent:
            if ev.t < sol.t - _MATCH_S:
                continue
            if ev.t <= sol.t + _MATCH_S:
                self._prev = (ev.omega_b, ev.f_b)
                continue
            if ev.t - self._time > self.max_gap_s:
                self._state = None
                return
            propagate(s, ev.omega_b, ev.f_b, ev.t - self._time, self.ins, prev=self._prev)
            self._prev = (ev.omega_b, ev.f_b)
            self._time = ev.t
            self._store()
        while self._recent and self._recent[0].t < sol.t - 1.0:
            self._recent.popleft()
