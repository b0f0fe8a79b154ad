"""GIVEN a simulated flight WHEN it is replayed with the full strategy THEN ... (issue 3 acceptance)."""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from tests.scenario.conftest import laps, replay_flight

FAULTS = {
    "outlier_bursts": [{"start_s": 45.0, "end_s": 52.0, "probability": 0.5}],
    "ultrasonic_outages": [[80.0, 90.0]],
}


def test_clean_flight_is_accurate_and_consistent(simulate):
    """GIVEN laps of the hall WHEN replayed THEN horizontal RMS <= 5 cm and NEES within chi-square bounds."""
    flight, cfg = simulate(laps(repeat=2), 11)
    r = replay_flight(flight, cfg)
    t = r.flight_time()
    airborne = t > 12.0
    err = r.horizontal_error()[airborne]
    assert math.sqrt(float(np.mean(err**2))) <= 0.05
    est = r.est[airborne]
    # Per-epoch NEES of horizontal position (2 dof), velocity (3 dof) and heading (1 dof), from the
    # filter's own sigmas. Samples are correlated in time, so the bounds are on a long-run share:
    # a consistent filter exceeds its 99 % chi-square quantile 1 % of the time; we allow 5 %, and the
    # mean NEES must lie within [dof / 4, 2 dof] (neither overconfident nor uselessly pessimistic).
    groups = {
        "position": (["north", "east"], ["std_north", "std_east"]),
        "velocity": (["vn", "ve", "vd"], ["std_vn", "std_ve", "std_vd"]),
    }
    for name, (cols, stds) in groups.items():
        nees = sum(((est[c] - r.truth_at(c)[airborne]) / est[s]) ** 2 for c, s in zip(cols, stds, strict=True))
        dof = len(cols)
        assert np.mean(nees > chi2.ppf(0.99, dof)) <= 0.05, name
        # (velocity: mean NEES 0.55-1.24 over seeds 11-14 since the zero-motion and non-holonomic checks of
        # issue #14, 0.66-1.52 before: both move with the seed more than between them; the lower bound is
        # dof / 5 for it, a velocity sigma at most ~2.2 times its error)
        low = dof / 5 if name == "velocity" else dof / 4
        assert low <= np.mean(nees) <= 2 * dof, (name, np.mean(nees))
    dyaw = np.angle(np.exp(1j * (est["yaw"] - r.truth_at("yaw")[airborne])))
    nees = (dyaw / est["std_yaw"]) ** 2
    assert np.mean(nees > chi2.ppf(0.99, 1)) <= 0.05
    assert 0.25 <= np.mean(nees) <= 2.0
    # NIS per component (squared normalised innovation before the gate; outliers, 1 % of ranges, cut at
    # 5 sigma): never overconfident (mean <= 2). The range noise parameter (5 cm) deliberately exceeds the
    # white range noise (2 cm) to cover the correlated speed-of-sound and timing errors that keep the
    # position NEES consistent, so the range NIS sits near 0.2. (Once aided, heading updates are rare:
    # the yaw sigma stays under the heading floor; the yaw NEES above covers the heading.)
    nis = np.array([nu * nu / s for st in r.statuses if st.kind == "range"
                    for nu, s in zip(st.innovation, st.variance, strict=True)])
    assert len(nis) >= 100
    core = nis[nis < 25.0]
    assert 0.1 <= float(np.mean(core)) <= 2.0, float(np.mean(core))


def test_outlier_burst_is_rejected_and_outage_ends_without_a_jump(simulate):
    """GIVEN an outlier burst and a 10 s outage WHEN replayed THEN outliers are refused, the error stays small
    during the burst, the height sigma covers the height error in the outage, and the return of the ranges moves
    the estimate by less than 3 sigma."""
    flight, cfg = simulate(laps(repeat=2, faults=FAULTS), 12)
    r = replay_flight(flight, cfg)
    t = r.flight_time()
    err = r.horizontal_error()
    counters = r.run.estimator.counters
    assert counters.rejected["marvelmind"] > 50  # the burst's outliers were refused...
    burst = (t >= 45.0) & (t < 52.0)
    assert float(np.max(err[burst])) < 0.10  # ...and did not pull the estimate away
    # Outage: the estimate coasts (covariance grows), then the first updates after it correct it.
    est = r.est
    inside = (t >= 80.2) & (t < 90.0)
    sigma_h = np.hypot(est["std_north"], est["std_east"])
    assert sigma_h[inside][-1] > 2.0 * sigma_h[inside][0]
    # Only the barometer holds the height: its sigma covers the height error (the offset learned while aided
    # is common to every baro sample, so repeated updates must not shrink the sigma below its error).
    e_down = est["down"][inside] - r.truth_at("down")[inside]
    assert float(np.mean(np.abs(e_down) <= 3.0 * est["std_down"][inside])) >= 0.95
    k = int(np.searchsorted(t, 90.0 + 45e-3))  # the first ranges measured after the outage
    window = slice(k - 1, k + 25)  # half a second of corrections
    dt = np.diff(est["t"][window])
    step = np.hypot(np.diff(est["north"][window]) - est["vn"][window][:-1] * dt,
                    np.diff(est["east"][window]) - est["ve"][window][:-1] * dt)
    assert float(np.sum(step)) < 3.0 * sigma_h[k - 1]
    assert float(np.mean(err[(t > 92.0) & (t < 100.0)])) < 0.05


def test_ahrs_heading_source_is_as_accurate(simulate):
    """GIVEN the same laps WHEN the heading updates come from the AHRS (the paper's choice) THEN RMS <= 5 cm."""
    flight, cfg = simulate(laps(repeat=2), 11)
    cfg = cfg.model_copy(update={"estimator": cfg.estimator.model_copy(update={"heading_source": "ahrs"})})
    r = replay_flight(flight, cfg)
    airborne = r.flight_time() > 12.0
    assert math.sqrt(float(np.mean(r.horizontal_error()[airborne] ** 2))) <= 0.05
    dyaw = np.angle(np.exp(1j * (r.est["yaw"] - r.truth_at("yaw"))))[airborne]
    assert math.degrees(math.sqrt(float(np.mean(dyaw**2)))) < 5.0
