"""GIVEN an alignment next to the hall's steel (the heading starts tens of degrees off) WHEN the
vehicle flies its first leg with the ultrasonic aiding THEN the course over ground resets the
heading once (reset_counter + 1) and the yaw error is small from then on; GIVEN ordinary laps
THEN no reset is ever called for."""

from __future__ import annotations

import math

import numpy as np

from tests.scenario.conftest import laps, replay_flight

NEAR_STEEL = {
    "name": "near-steel",
    "route": {
        "start_map_m": [3.0, 10.0], "start_yaw_deg": 113.0, "ground_before_s": 10.0, "ground_after_s": 2.0,
        "items": [{"goto": [17.0, 10.0], "height_m": 1.5, "speed_mps": 0.8}, {"hover_s": 2.0},
                  {"goto": [3.0, 10.0], "height_m": 1.5, "speed_mps": 1.2}, {"hover_s": 2.0}],
    },
}


def _yaw_error_deg(r) -> np.ndarray:
    return np.degrees(np.abs(np.angle(np.exp(1j * (r.est["yaw"] - r.truth_at("yaw"))))))


def test_a_heading_aligned_next_to_steel_is_reset_from_the_course(simulate):
    flight, cfg = simulate(NEAR_STEEL, 3)
    r = replay_flight(flight, cfg)
    t = r.flight_time()
    err = _yaw_error_deg(r)
    assert np.median(err[t < 10.0]) > 30.0  # the premise: aligned far off
    assert r.run.estimator.counters.resets["heading"] == 1
    k = int(np.argmax(np.diff(r.est["reset_counter"]) > 0)) + 1  # the first row after the reset
    assert err[k] < 15.0  # (the window median lags the last second of convergence)
    later = t > t[k] + 5.0
    assert math.sqrt(float(np.mean(err[later] ** 2))) < 5.0
    assert set(np.diff(r.est["reset_counter"][t > 10.0]).tolist()) <= {0, 1}


def test_ordinary_laps_call_for_no_heading_reset(simulate):
    flight, cfg = simulate(laps(repeat=2), 11)
    r = replay_flight(flight, cfg)
    assert r.run.estimator.counters.resets["heading"] == 0
