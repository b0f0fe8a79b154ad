"""The two checks that keep an assumption from removing motion the vehicle really has (issue #14):
zero-motion updates only on the ground (:mod:`quadlocd.estimation.ground`), and non-holonomic zeros only
where the flight shows that they hold (:mod:`quadlocd.estimation.nhc_check`).

The hover test flies the simulator's hover with a noiseless, vibration-free IMU (ArduCopter SITL's): a
quiet IMU and a small estimated speed, as on the floor, but airborne. The old estimator fused zero
velocity there; with the FC's land detector it must not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadlocd.core.events import LandedState, VehicleStateEvent
from quadlocd.estimation.ground import STATE_VALID_S, TAKEOFF_HEIGHT_M, GroundState
from quadlocd.estimation.nhc_check import (
    AGREE_SIGMA,
    LEARN_MIN_S,
    MAX_DEPARTURE_MPS,
    MEMORY_S,
    SETTLE_S,
    TURN_RATE_RADPS,
    WINDOW_S,
    NhcCheck,
)
from quadlocd.sim.scenario import load_scenario, scenario_from_dict
from quadlocd.sim.simulate import installation_config, simulate_flight
from tests.scenario.conftest import replay_flight


def test_the_land_detector_decides_and_goes_stale() -> None:
    g = GroundState()
    assert g.on_ground(0.0)  # nothing known, nothing flown yet
    g.vehicle_state(VehicleStateEvent(1.0, landed=LandedState.IN_AIR))
    assert not g.on_ground(1.5)
    g.vehicle_state(VehicleStateEvent(2.0, landed=LandedState.ON_GROUND))
    assert g.on_ground(2.0 + STATE_VALID_S)
    # stale: the armed state decides, then the take-off latch (the land detector said IN_AIR once)
    assert not g.on_ground(2.0 + STATE_VALID_S + 0.1)
    g.vehicle_state(VehicleStateEvent(6.0, armed=False))
    assert g.on_ground(6.5)
    assert not g.on_ground(6.0 + STATE_VALID_S + 0.1)


@pytest.mark.parametrize("takeoff", ["baro", "speed"])
def test_without_a_land_detector_an_armed_vehicle_is_on_the_ground_until_it_took_off(takeoff: str) -> None:
    g = GroundState()
    g.vehicle_state(VehicleStateEvent(0.0, armed=True))
    g.baro_height(100.0)
    g.baro_height(100.0 + 0.8 * TAKEOFF_HEIGHT_M)
    g.speed(0.3)
    assert g.on_ground(1.0)
    if takeoff == "baro":
        g.baro_height(100.0 + 1.2 * TAKEOFF_HEIGHT_M)
    else:
        g.speed(0.6)
    assert not g.on_ground(1.0)
    g.baro_height(100.0)  # back at the start height and slow: still flown (a hover near the floor)
    assert not g.on_ground(10.0)


def _learn(c: NhcCheck, v_s: tuple[float, float, float], seconds: float, t0: float = 0.0, hz: float = 10.0) -> float:
    t = t0
    for _ in range(round(seconds * hz)):
        c.learn(t, np.array(v_s), aided=True)
        t += 1.0 / hz
    return t


def test_zeros_before_any_aiding_are_the_papers() -> None:
    c = NhcCheck()
    assert c.sigma(1e4, 1, 0.1, 0.05, aided=True) == 0.1 and c.sigma(1e4, 2, 0.2, -0.1, aided=True) == 0.2


def test_a_strafing_flight_turns_both_zeros_off_until_it_is_long_forgotten() -> None:
    c = NhcCheck()
    t = _learn(c, (0.2, 0.6, 0.02), LEARN_MIN_S - 1.0)
    assert c.sigma(1e4, 1, 0.1, 0.0, aided=True) is None  # aided, but not learned long enough: no zero
    t = _learn(c, (0.2, 0.6, 0.02), 2.0, t)
    lateral = c.departure_mps(1)
    assert lateral is not None and lateral == pytest.approx(0.6, rel=1e-6)
    assert lateral > MAX_DEPARTURE_MPS and c.sigma(1e4, 1, 0.1, 0.0, aided=True) is None
    assert c.sigma(1e4, 2, 0.1, 0.0, aided=True) is None  # 0.02 m/s learned, but it goes with the lateral zero
    t = _learn(c, (0.2, 0.6, 0.02), 52.0, t)  # a minute of strafing in all
    c.learn(t, np.array([5.0, 5.0, 5.0]), aided=False)  # an outage: nothing is learned
    t = _learn(c, (1.0, 0.0, 0.2), 3 * WINDOW_S, t + 10.0)  # then nose first, climbing a little
    # the recent window has forgotten the strafe, the long memory has not
    assert c.sigma(1e4, 1, 0.1, 0.0, aided=True) is None
    assert c.sigma(1e4, 2, 0.1, 0.0, aided=True) is None
    _learn(c, (1.0, 0.0, 0.2), 3 * MEMORY_S, t)
    assert c.sigma(1e4, 1, 0.1, 0.0, aided=True) == pytest.approx(0.1)
    assert c.sigma(1e4, 2, 0.1, 0.0, aided=True) == pytest.approx(0.2, rel=0.05)  # the noise follows what was seen


def test_a_turn_of_the_nose_suspends_both_zeros_until_the_velocity_follows() -> None:
    c = NhcCheck()
    t = _learn(c, (1.0, 0.0, 0.0), 10.0)
    c.rate(t, 1.5 * TURN_RATE_RADPS)  # a GUIDED corner: the nose first
    assert c.sigma(t + SETTLE_S - 0.1, 1, 0.1, 0.0, aided=True) is None
    assert c.sigma(t + SETTLE_S - 0.1, 1, 0.1, 0.0, aided=False) == 0.1  # dead reckoning beside a flow speed
    c.rate(t + 0.5, 0.5 * TURN_RATE_RADPS)
    assert c.sigma(t + SETTLE_S, 1, 0.1, 0.0, aided=True) == 0.1
    before = c.departure_mps(1)
    c.learn(t + 1.0, np.array([0.0, 2.0, 0.0]), aided=True)  # the corner's sideways speed is not learned
    assert c.departure_mps(1) == before


def test_a_zero_the_state_disagrees_with_is_not_fused() -> None:
    """A GUIDED corner: the nose has turned, the velocity not yet; the lateral innovation is the whole
    sideways speed, far beyond the zero's own noise (the ordinary gate adds the state's variance)."""
    c = NhcCheck()
    _learn(c, (1.5, 0.05, 0.02), 20.0)
    assert c.sigma(1e4, 1, 0.2, -0.9 * AGREE_SIGMA * 0.2, aided=True) == 0.2
    assert c.sigma(1e4, 1, 0.2, -2.2, aided=True) is None
    assert c.sigma(1e4, 1, 0.2, 1.1 * AGREE_SIGMA * 0.2, aided=True) is None


def test_no_zero_velocity_update_in_a_quiet_hover() -> None:
    base = load_scenario("hover").model_dump()
    base["sensors"] = {"imu": {"gyro_noise_density_radps_rthz": 0.0, "accel_noise_density_mps2_rthz": 0.0,
                               "vibration_accel_mps2": 0.0, "vibration_gyro_radps": 0.0}}
    base["route"]["items"] = base["route"]["items"][:1]
    base["route"]["items"][0]["hover_s"] = 40.0
    sc = scenario_from_dict(base)
    flight = simulate_flight(sc, 3)
    r = replay_flight(flight, installation_config(sc))
    t0 = sc.timing.start_unix_s
    zupt_t = np.array([s.t - t0 for s in r.statuses if s.kind == "zupt"])
    landed = r.est  # (the estimate is only needed for its time span)
    airborne = _airborne_span(flight)
    assert len(zupt_t) > 0  # on the floor before take-off it does fuse them
    in_flight = zupt_t[(zupt_t > airborne[0]) & (zupt_t < airborne[1])]
    assert len(in_flight) == 0, f"{len(in_flight)} zero-velocity updates in flight"
    assert math.isfinite(float(landed["north"][-1]))


def _airborne_span(flight) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    tr = flight.truth
    up = np.flatnonzero(tr.p_n[:, 2] < tr.p_n[0, 2] - 0.05)
    return float(tr.t[up[0]]), float(tr.t[up[-1]])
