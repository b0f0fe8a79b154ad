"""The estimator's fast paths against the plain formulas they replace: the buffered covariance step,
the gated sequential update (scalar steps and its batch shortcut), the batch range model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadlocd.core.errors import EstimatorDivergenceError
from quadlocd.core.frames import quat_from_euler
from quadlocd.estimation import kalman
from quadlocd.estimation.measurements.ranges import beacon_range, beacon_ranges
from quadlocd.estimation.process import (
    CovariancePropagator,
    ProcessNoise,
    continuous_F,
    noise_diag,
    propagate_covariance,
)
from quadlocd.estimation.state import N_STATES, PSI, NominalState
from quadlocd.estimation.strapdown import InsParams

PARAMS = InsParams(math.radians(50.0), 300.0)
NOISE = ProcessNoise()
seeds = st.integers(0, 2**32 - 1)


def _spd(rng: np.random.Generator, n: int = N_STATES) -> np.ndarray:
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    P = (Q * 10.0 ** rng.uniform(-3.0, 1.0, n)) @ Q.T
    return 0.5 * (P + P.T)  # exactly symmetric, as the filter's P always is


def _state(rng: np.random.Generator) -> NominalState:
    return NominalState(rng.normal(0.0, 10.0, 3), rng.normal(0.0, 2.0, 3), quat_from_euler(*rng.uniform(-1.0, 1.0, 3)),
                        rng.normal(0.0, 1e-3, 3), rng.normal(0.0, 0.05, 3))


@settings(max_examples=50, deadline=None)
@given(seeds, st.floats(1e-3, 0.05), st.sampled_from([0.0, 3e-7]))
def test_covariance_propagator_step_equals_continuous_F_then_propagate_covariance(seed: int, dt: float,
                                                                                 extra: float) -> None:
    rng = np.random.default_rng(seed)
    state, f_b, P = _state(rng), np.array([0.3, -0.2, -9.8]) + rng.normal(0.0, 1.0, 3), _spd(rng)
    q = noise_diag(NOISE)
    q[PSI] += extra
    expected = propagate_covariance(P, continuous_F(state, f_b, PARAMS, NOISE), dt, q)
    P_before = P.copy()
    cov = CovariancePropagator(PARAMS, NOISE)
    for _ in range(2):  # the buffers are reused: the second call must not see the first's leftovers
        out = cov.step(P, state, f_b, dt, extra)
        assert np.array_equal(out, expected)
    assert np.array_equal(out, out.T)
    assert np.array_equal(P, P_before)


def _chained_scalar(P: np.ndarray, z: np.ndarray, H: np.ndarray, r: np.ndarray,
                    gates: list[float]) -> tuple[np.ndarray, np.ndarray, list[bool]]:
    """The gated sequential update written with update_scalar (the reference)."""
    dx = np.zeros(N_STATES)
    accepted = []
    for i in range(len(z)):
        s = float(H[i] @ P @ H[i]) + r[i]
        ok = abs(z[i] - float(H[i] @ dx)) / math.sqrt(s) <= gates[i]
        accepted.append(ok)
        if ok:
            res = kalman.update_scalar(P, float(z[i]), H[i], float(r[i]), dx)
            dx, P = res.dx, res.P
    return dx, P, accepted


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(1, 6), st.floats(0.3, 50.0))
def test_update_sequential_equals_chained_scalar_updates_with_gates(seed: int, m: int, gate: float) -> None:
    """Both paths (scalar steps below 3 components, the batch shortcut from 3) and rejections in between."""
    rng = np.random.default_rng(seed)
    P = _spd(rng)
    H = rng.standard_normal((m, N_STATES))
    z = rng.standard_normal(m) * rng.uniform(0.1, 3.0)
    r = rng.uniform(0.01, 2.0, m)
    gates = [gate * rng.uniform(0.5, 1.5) for _ in range(m)]
    res = kalman.update_sequential(P, z, H, r, gates)
    dx, P_ref, accepted = _chained_scalar(P, z, H, r, gates)
    assert res.fused == sum(accepted)
    assert [ratio <= 1.0 for ratio in res.ratio] == accepted
    np.testing.assert_allclose(res.dx, dx, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(dx).max())))
    np.testing.assert_allclose(res.P, P_ref, rtol=1e-9, atol=1e-12 * float(np.abs(P).max()))
    assert np.array_equal(res.P, res.P.T)
    s0 = float(H[0] @ P @ H[0]) + r[0]
    assert res.variance[0] == pytest.approx(s0, rel=1e-12)
    assert res.innovation[0] == pytest.approx(z[0], rel=1e-12)


def test_update_sequential_without_accepted_components_returns_the_input() -> None:
    rng = np.random.default_rng(2)
    P = _spd(rng)
    H = rng.standard_normal((4, N_STATES))
    res = kalman.update_sequential(P, np.full(4, 1e6), H, np.full(4, 0.1), [3.0] * 4)
    assert res.fused == 0 and res.P is P and not res.dx.any()
    assert all(ratio > 1.0 for ratio in res.ratio)


@pytest.mark.parametrize("m", [1, 4])
def test_update_sequential_raises_on_nan_innovation_and_non_positive_variance(m: int) -> None:
    rng = np.random.default_rng(3)
    P, H = _spd(rng), rng.standard_normal((m, N_STATES))
    z = np.zeros(m)
    z[-1] = math.nan
    with pytest.raises(EstimatorDivergenceError):
        kalman.update_sequential(P, z, H, np.full(m, 0.1), [3.0] * m)
    with pytest.raises(EstimatorDivergenceError):
        kalman.update_sequential(-P, np.zeros(m), H, np.full(m, 1e-9), [3.0] * m)


def test_beacon_ranges_rows_equal_beacon_range() -> None:
    rng = np.random.default_rng(4)
    state, lever = _state(rng), np.array([0.05, -0.02, -0.1])
    beacons = rng.uniform(-20.0, 20.0, (4, 3))
    ranges = rng.uniform(1.0, 30.0, 4)
    m = beacon_ranges(state, list(ranges), beacons, lever, 0.05)
    for i in range(4):
        one = beacon_range(state, float(ranges[i]), beacons[i], lever, 0.05)
        np.testing.assert_allclose(m.z[i], one.z[0], rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(m.H[i], one.H[0], rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(m.R, np.eye(4) * 0.05**2)


@settings(max_examples=30, deadline=None)
@given(seeds, st.integers(1, 5), st.sampled_from([0.0, 3e-7]))
def test_gathered_covariance_steps_are_one_step_over_the_interval(seed: int, n: int, extra: float) -> None:
    """n gathered steps = the plain step over their total time, from the first step's state, with the
    dt-weighted mean force and extra noise; one gathered step is bit-identical to ``step``."""
    rng = np.random.default_rng(seed)
    P, start = _spd(rng), _state(rng)
    dts = rng.uniform(2e-3, 6e-3, n)
    forces = [np.array([0.3, -0.2, -9.8]) + rng.normal(0.0, 1.0, 3) for _ in range(n)]
    extras = extra * rng.uniform(0.0, 2.0, n)
    cov = CovariancePropagator(PARAMS, NOISE)
    state = start.copy()
    for dt, f_b, e in zip(dts, forces, extras, strict=True):
        cov.accumulate(state, f_b, float(dt), float(e))
        state.p_n += 1.0  # the state moves on between steps: the first step's state is the one used
        state.q_nb = quat_from_euler(*rng.uniform(-1.0, 1.0, 3))
    T = float(dts.sum())
    assert cov.pending_s == pytest.approx(T, rel=1e-15)
    out = cov.flush(P)
    assert cov.pending_s == 0.0 and cov.flush(P) is P
    if n == 1:
        assert np.array_equal(out, CovariancePropagator(PARAMS, NOISE).step(P, start, forces[0], T, float(extras[0])))
        return
    f_mean = np.average(forces, axis=0, weights=dts)
    q = noise_diag(NOISE)
    q[PSI] += float(np.average(extras, weights=dts))
    expected = propagate_covariance(P, continuous_F(start, f_mean, PARAMS, NOISE), T, q)
    np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-18)
    assert np.array_equal(out, out.T)


def test_gathered_steps_agree_with_the_steps_taken_one_by_one_to_third_order() -> None:
    """Four 5 ms steps at one state as one 20 ms step: Phi(4 dt) and Phi(dt)^4 differ from the third order on."""
    rng = np.random.default_rng(7)
    P, state, f_b = _spd(rng), _state(rng), np.array([2.0, -1.0, -9.0])
    one_by_one, gathered = CovariancePropagator(PARAMS, NOISE), CovariancePropagator(PARAMS, NOISE)
    chained = P
    for _ in range(4):
        chained = one_by_one.step(chained, state, f_b, 0.005)
        gathered.accumulate(state, f_b, 0.005)
    out = gathered.flush(P)
    # The change of P over the 20 ms is reproduced to 1e-3 of itself (here 8e-5): what is left are the
    # third-order terms, where a mistake in the interval or the noise would be of the order of the change.
    assert 0.0 < np.abs(out - chained).max() <= 1e-3 * np.abs(chained - P).max()
    gathered.accumulate(state, f_b, 0.005)
    gathered.discard()
    assert gathered.pending_s == 0.0 and gathered.flush(P) is P
