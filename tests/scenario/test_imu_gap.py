"""GIVEN a flight that loses 1.5 s of every input while ultrasonic-aided (a stalled host or a USB
hub reset: what arrives after the fusion horizon is late and dropped) WHEN replayed THEN the
filter bridges the gap instead of restarting: output resumes with the first IMU sample after it,
the grown covariance covers the error, and the ranges pull the estimate back."""

from __future__ import annotations

import dataclasses

import numpy as np

from tests.scenario.conftest import laps, replay_flight

GAP = (50.0, 51.5)  # s from the start of the recording, in the first lap


def test_an_imu_gap_in_flight_is_bridged(simulate):
    flight, cfg = simulate(laps(repeat=2), 11)
    start_usec = flight.scenario.timing.start_unix_s * 1e6
    kept = [(t, p) for t, p in flight.records if not GAP[0] <= (t - start_usec) * 1e-6 < GAP[1]]
    gapped = dataclasses.replace(flight, records=kept)
    r = replay_flight(gapped, cfg)

    resets = r.run.estimator.counters.resets
    assert resets["imu_gap_bridged"] == 1 and resets["imu_gap"] == 0
    t = r.flight_time()
    after = t >= GAP[1] - 0.05
    first = int(np.argmax(after))
    assert t[first] - GAP[1] < 0.1  # the solution goes on with the first IMU sample after the gap
    assert not np.any((t > GAP[0] + 0.1) & (t < GAP[1] - 0.05))  # nothing invented inside it
    err = r.horizontal_error()
    sigma = np.hypot(r.est["std_north"], r.est["std_east"])
    assert err[first] < 3.0 * sigma[first]  # the grown covariance covers the unseen motion
    assert sigma[first] > 5.0 * sigma[first - 1]
    settled = (t > GAP[1] + 5.0) & (t < GAP[1] + 15.0)
    assert np.sqrt(np.mean(err[settled] ** 2)) < 0.05  # back to the aided accuracy
    assert len(set(r.est["reset_counter"][t > 12.0].tolist())) == 1  # no restart, no jump
