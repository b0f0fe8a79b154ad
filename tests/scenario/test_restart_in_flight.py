"""GIVEN a recording that begins in flight (the daemon restarted mid-air) WHEN replayed THEN the
filter initialises from the ultrasonic fixes within a few seconds, without waiting for a
stillness that never comes, and is at the aided accuracy soon after."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from tests.scenario.conftest import laps, replay_flight

START_S = 40.0  # in the first lap, at speed


def test_a_restart_in_flight_initialises_within_seconds(simulate):
    flight, cfg = simulate(laps(repeat=2), 11)
    start_usec = (flight.scenario.timing.start_unix_s + START_S) * 1e6
    mid_air = dataclasses.replace(flight, records=[(t, p) for t, p in flight.records if t >= start_usec])
    r = replay_flight(mid_air, cfg)
    t = r.flight_time()
    speed = np.hypot(r.truth_at("vn"), r.truth_at("ve"))
    assert speed[0] > 0.8  # the premise: moving when the recording starts
    assert t[0] - START_S < 5.0  # no 30 s wait for stillness
    err = r.horizontal_error()
    settled = t > t[0] + 10.0
    assert math.sqrt(float(np.mean(err[settled] ** 2))) < 0.05
    dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (r.est["yaw"] - r.truth_at("yaw"))))))
    assert np.median(dyaw[settled]) < 5.0
    assert sum(r.run.estimator.counters.resets.values()) == 0  # no restart after it
