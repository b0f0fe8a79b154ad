"""The EKF's algebra against the same steps written the straightforward way in dense numpy, timed.

    python bench/ekf_compare.py [--steps 4000] [--repeat 5]

One chain of filter steps on identical inputs, run twice: an IMU-rate covariance propagation
with the 15x15 F and Q at every step, a 3-component velocity update every 10th step and a scalar
range update every 4th. "Straightforward" is the textbook way with full matrices: F built block
by block, ``Q = G Qc G^T``, ``Phi = I + F dt + (F dt)^2 / 2`` (the filter's discretisation),
``Q_d = (Phi Q Phi^T + Q) dt / 2``, ``P = Phi P Phi^T + Q_d``, ``S = H P H^T + R``,
``K = P H^T inv(S)``, the Joseph form ``(I - K H) P (I - K H)^T + K R K^T``. "Ours" is what the
estimator runs: :class:`~quadlocd.estimation.process.CovariancePropagator` and
:func:`~quadlocd.estimation.kalman.update_sequential` (scalar updates, here with open gates).
Prints the time per step of each kind for both (best of ``--repeat``), the ratios, and the
largest differences of P and dx between the two chains (relative to the largest entry of P).
Exits non-zero if ours is not faster or the results differ beyond round-off.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from quadlocd.core.frames import dcm_from_quat, quat_from_euler, skew
from quadlocd.estimation import kalman
from quadlocd.estimation.measurements import Measurement
from quadlocd.estimation.measurements.body_velocity import body_velocity, sensor_axes
from quadlocd.estimation.measurements.ranges import beacon_range
from quadlocd.estimation.params import EstimatorParams
from quadlocd.estimation.process import CovariancePropagator, ProcessNoise, noise_input, noise_psd
from quadlocd.estimation.state import BA, BG, DP, DV, N_STATES, PSI, NominalState
from quadlocd.estimation.strapdown import InsParams

Array = NDArray[np.float64]

INS = InsParams(math.radians(51.08), 1100.0)
NOISE = ProcessNoise()


def _estimator_default(name: str) -> float:
    value = next(f.default for f in dataclasses.fields(EstimatorParams) if f.name == name)
    assert isinstance(value, float)
    return value


GYRO_SCALE_UNCERTAINTY = _estimator_default("gyro_scale_uncertainty")  # the rate-proportional attitude noise
RATE_ERROR_TAU_S = _estimator_default("rate_error_tau_s")
VELOCITY_EVERY = 10
RANGE_EVERY = 4
GATES_OPEN = [math.inf] * 3


@dataclass(frozen=True)
class Step:
    """One IMU step's inputs: state at its start, raw sample (rad/s, m/s^2, FRD), dt (s), and the
    measurement due after it (velocity or range), if any."""

    state: NominalState
    omega_b: Array
    f_b: Array
    dt: float
    measurement: Measurement | None


def make_steps(n: int, seed: int) -> list[Step]:
    """A flight-like sequence of states and IMU samples (a smooth random walk) with its measurements."""
    rng = np.random.default_rng(seed)
    axes = sensor_axes(np.array([1.0, 0.0, 0.0]))
    beacons = np.array([[0.0, 0.0, -3.0], [20.0, 0.0, -3.0], [20.0, 20.0, -3.0], [0.0, 20.0, -3.0]])
    p, v, euler = np.array([5.0, 5.0, -1.5]), np.array([1.0, 0.5, 0.0]), np.array([0.02, -0.03, 1.0])
    steps = []
    for k in range(n):
        v = v + rng.normal(0.0, 0.02, 3)
        euler = euler + rng.normal(0.0, 0.003, 3)
        p = p + v * 0.005
        state = NominalState(p.copy(), v.copy(), quat_from_euler(*euler), rng.normal(0.0, 1e-4, 3),
                             rng.normal(0.0, 1e-2, 3))
        omega = rng.normal(0.0, 0.3, 3)
        f = np.array([0.0, 0.0, -9.81]) + rng.normal(0.0, 0.5, 3)
        m = None
        if k % VELOCITY_EVERY == VELOCITY_EVERY - 1:
            m = body_velocity(state, np.array([1.1, 0.0, 0.0]), omega, np.zeros(3), axes=axes,
                              sigmas=np.array([0.3, 0.2, 0.1]))
        elif k % RANGE_EVERY == RANGE_EVERY - 1:
            b = beacons[k % 4]
            m = beacon_range(state, float(np.linalg.norm(p - b)) + rng.normal(0.0, 0.05), b, np.zeros(3), 0.05)
        steps.append(Step(state, omega, f, float(rng.uniform(0.0049, 0.0051)), m))
    return steps


def initial_P() -> Array:
    """A full, well-conditioned covariance with the filter's magnitudes."""
    rng = np.random.default_rng(7)
    sig = np.concatenate([[0.05] * 3, [0.05] * 3, [0.01] * 3, [1e-4] * 3, [0.01] * 3])
    Q, _ = np.linalg.qr(rng.standard_normal((N_STATES, N_STATES)))
    C = Q @ np.diag(rng.uniform(0.5, 1.0, N_STATES)) @ Q.T  # a correlation-like SPD matrix
    P: Array = C * np.outer(sig, sig)
    return 0.5 * (P + P.T)


def extra_attitude_psd(step: Step) -> float:
    """The estimator's rate-proportional attitude noise ((rad/s)^2/Hz), 0 below 0.05 rad/s."""
    rate = float(np.linalg.norm(step.omega_b - step.state.b_g))
    return (GYRO_SCALE_UNCERTAINTY * rate) ** 2 * RATE_ERROR_TAU_S if rate > 0.05 else 0.0


# ---------------------------------------------------------------------------------------------- straightforward


def dense_F(state: NominalState, f_b: Array) -> Array:
    """The error-state F (process.py's module docstring) built block by block."""
    C = dcm_from_quat(state.q_nb)
    f_n = C @ (f_b - state.b_a)
    vn, ve, _ = state.v_n
    h = INS.alt_m - state.p_n[2]
    w_en = np.array([ve / (INS.r_n + h), -vn / (INS.r_m + h), -ve * INS.tan_lat / (INS.r_n + h)])
    w_ie = np.array([INS.we_north, 0.0, INS.we_down])
    F = np.zeros((N_STATES, N_STATES))
    F[DP, DP] = -skew(w_en)
    F[DP, DV] = np.eye(3)
    F[5, 2] = INS.gravity_gradient()
    F[DV, DV] = -skew(2.0 * w_ie + w_en)
    F[DV, PSI] = skew(f_n)
    F[DV, BA] = C
    F[PSI, PSI] = -skew(w_ie + w_en)
    F[PSI, BG] = -C
    F[BG, BG] = -np.eye(3) / NOISE.gyro_bias_tau_s
    F[BA, BA] = -np.eye(3) / NOISE.accel_bias_tau_s
    return F


def dense_Q(state: NominalState, extra_psd: float) -> Array:
    """``G Qc G^T`` with full matrices, plus the rate-proportional attitude noise."""
    G = noise_input(dcm_from_quat(state.q_nb))
    Q = G @ np.diag(noise_psd(NOISE)) @ G.T
    Q[PSI, PSI] += np.eye(3) * extra_psd
    return Q


def dense_propagate(P: Array, step: Step) -> Array:
    F = dense_F(step.state, step.f_b)
    Q = dense_Q(step.state, extra_attitude_psd(step))
    A = F * step.dt
    Phi = np.eye(N_STATES) + A + A @ A / 2.0
    Qd = (Phi @ Q @ Phi.T + Q) * step.dt / 2.0
    P = Phi @ P @ Phi.T + Qd
    return (P + P.T) / 2.0


def dense_update(P: Array, m: Measurement) -> tuple[Array, Array]:
    S = m.H @ P @ m.H.T + m.R
    K = P @ m.H.T @ np.linalg.inv(S)
    IKH = np.eye(N_STATES) - K @ m.H
    P = IKH @ P @ IKH.T + K @ m.R @ K.T
    return K @ m.z, (P + P.T) / 2.0


# ---------------------------------------------------------------------------------------------- runs


Timer = dict[str, float]


def run_dense(steps: list[Step], P: Array, timer: Timer) -> tuple[list[Array], list[Array]]:
    Ps, dxs = [], []
    clock = time.perf_counter
    for step in steps:
        t0 = clock()
        P = dense_propagate(P, step)
        timer["propagate"] += clock() - t0
        if step.measurement is not None:
            kind = "velocity" if len(step.measurement.z) == 3 else "range"
            t0 = clock()
            dx, P = dense_update(P, step.measurement)
            timer[kind] += clock() - t0
            dxs.append(dx)
        Ps.append(P)
    return Ps, dxs


def run_ours(steps: list[Step], P: Array, timer: Timer) -> tuple[list[Array], list[Array]]:
    cov = CovariancePropagator(INS, NOISE)
    Ps, dxs = [], []
    clock = time.perf_counter
    for step in steps:
        t0 = clock()
        P = cov.step(P, step.state, step.f_b, step.dt, extra_attitude_psd(step))
        timer["propagate"] += clock() - t0
        m = step.measurement
        if m is not None:
            kind = "velocity" if len(m.z) == 3 else "range"
            t0 = clock()
            res = kalman.update_sequential(P, m.z, m.H, m.R.diagonal(), GATES_OPEN[: len(m.z)])
            timer[kind] += clock() - t0
            P = res.P
            dxs.append(res.dx)
        Ps.append(P)
    return Ps, dxs


def best_of(run: Callable[[list[Step], Array, Timer], tuple[list[Array], list[Array]]], steps: list[Step],
            P0: Array, repeat: int) -> tuple[Timer, list[Array], list[Array]]:
    best: Timer = {}
    Ps: list[Array] = []
    dxs: list[Array] = []
    for _ in range(repeat):
        timer: Timer = {"propagate": 0.0, "velocity": 0.0, "range": 0.0}
        Ps, dxs = run(steps, P0.copy(), timer)
        best = {k: min(v, best.get(k, math.inf)) for k, v in timer.items()}
    return best, Ps, dxs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    steps = make_steps(args.steps, args.seed)
    P0 = initial_P()
    counts = {"propagate": len(steps),
              "velocity": sum(1 for s in steps if s.measurement is not None and len(s.measurement.z) == 3),
              "range": sum(1 for s in steps if s.measurement is not None and len(s.measurement.z) == 1)}
    dense_t, dense_P, dense_dx = best_of(run_dense, steps, P0, args.repeat)
    ours_t, ours_P, ours_dx = best_of(run_ours, steps, P0, args.repeat)

    scale = max(float(np.abs(P).max()) for P in dense_P)
    dP = max(float(np.abs(a - b).max()) for a, b in zip(dense_P, ours_P, strict=True)) / scale
    dx_scale = max(float(np.abs(d).max()) for d in dense_dx)
    ddx = max(float(np.abs(a - b).max()) for a, b in zip(dense_dx, ours_dx, strict=True)) / dx_scale
    symmetric = all(np.array_equal(P, P.T) for P in ours_P)

    print(f"{args.steps} IMU steps, best of {args.repeat}; per step, us (straightforward / ours / ratio):")
    for kind in ("propagate", "velocity", "range"):
        d, o = dense_t[kind] / counts[kind] * 1e6, ours_t[kind] / counts[kind] * 1e6
        print(f"  {kind:10s} x{counts[kind]:5d}  {d:8.2f}  {o:8.2f}  {d / o:5.2f}x")
    total_d, total_o = sum(dense_t.values()), sum(ours_t.values())
    print(f"  {'all':10s}         {total_d * 1e3:8.1f} ms {total_o * 1e3:7.1f} ms  {total_d / total_o:5.2f}x faster")
    print(f"max |P_straightforward - P_ours| / max|P| over all steps: {dP:.1e}; "
          f"max |dx difference| / max|dx|: {ddx:.1e}; ours exactly symmetric: {symmetric}")
    ok = total_o < total_d and dP < 1e-9 and ddx < 1e-7 and symmetric
    if not ok:
        print("FAILED: ours must be faster and equal to round-off", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
