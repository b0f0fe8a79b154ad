"""Shared helpers of the scenario tests: simulate a flight, replay it, compare with truth."""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from quadlocd.config import Config
from quadlocd.core.events import SensorEvent
from quadlocd.core.outputs import AidStatus
from quadlocd.evaluation.outages import OutageSchedule
from quadlocd.protocols.mavlink import new_mav
from quadlocd.replay import ReplayRun
from quadlocd.sim.scenario import load_scenario, scenario_from_dict
from quadlocd.sim.simulate import Flight, installation_config, simulate_flight


@dataclass
class Replayed:
    """A simulated flight and its replay: estimate rows and truth interpolated at their times."""

    flight: Flight
    run: ReplayRun
    est: np.ndarray
    t0: float
    statuses: list[AidStatus]

    def truth_at(self, column: str) -> np.ndarray:
        tr = self.flight.truth
        t = self.est["t"] - self.flight.scenario.timing.start_unix_s
        cols = {"north": tr.p_n[:, 0], "east": tr.p_n[:, 1], "down": tr.p_n[:, 2],
                "vn": tr.v_n[:, 0], "ve": tr.v_n[:, 1], "vd": tr.v_n[:, 2], "yaw": np.unwrap(tr.euler[:, 2])}
        return np.interp(t, tr.t, cols[column])

    def horizontal_error(self) -> np.ndarray:
        return np.hypot(self.est["north"] - self.truth_at("north"), self.est["east"] - self.truth_at("east"))

    def flight_time(self) -> np.ndarray:
        """Estimate row times in seconds from the start of the simulated recording."""
        return self.est["t"] - self.flight.scenario.timing.start_unix_s


def replay_flight(flight: Flight, cfg: Config, strategy: str | None = None,
                  outages: OutageSchedule | None = None) -> Replayed:
    """Replay a simulated flight's records through the real pipeline as ``quadlocd replay`` does: the messages the
    decoder reads go to it undecoded (:meth:`ReplayRun.feed_packet`, what the tlog reader leaves raw for it), any
    other through pymavlink. (Each packet through pymavlink's parser, as before, cost a third of the replay and gave
    the same estimates; unlike a recording's, the timestamps keep their low 2 bits.)"""
    out = io.StringIO()
    run = ReplayRun(cfg, out, strategy, outages)
    statuses: list[AidStatus] = []
    handle = run.estimator.handle

    def observed(event: SensorEvent) -> list[Any]:
        outputs = handle(event)
        statuses.extend(o for o in outputs if isinstance(o, AidStatus))
        return outputs

    run.estimator.handle = observed  # type: ignore[method-assign]
    mav = new_mav(255, 0)
    for t_usec, packet in flight.records:
        if not run.feed_packet(t_usec * 1e-6, packet):
            for msg in mav.parse_buffer(packet) or []:
                run.feed(t_usec * 1e-6, msg)
    run.finish()
    out.seek(0)
    est = np.genfromtxt(out, delimiter=",", names=True, dtype=None, encoding=None)
    return Replayed(flight, run, est, float(est["t"][0]), statuses)


def laps(repeat: int = 2, faults: dict[str, Any] | None = None, **extra: Any) -> dict[str, Any]:
    """A short flight: 10 s on the floor, laps of the hall at 1.0-1.6 m/s with a climb, a hover."""
    data: dict[str, Any] = {
        "name": "laps",
        "route": {
            "start_map_m": [4.0, 4.0], "start_yaw_deg": 113.0, "ground_before_s": 10.0, "ground_after_s": 3.0,
            "repeat": repeat,
            "items": [
                {"goto": [16.0, 4.0], "height_m": 1.5, "speed_mps": 1.6},
                {"goto": [16.0, 16.0], "height_m": 2.0, "speed_mps": 1.2},
                {"goto": [4.0, 16.0], "height_m": 2.0, "speed_mps": 1.6},
                {"goto": [4.0, 4.0], "height_m": 1.5, "speed_mps": 1.0},
                {"hover_s": 2.0},
            ],
        },
    }
    if faults:
        data["faults"] = faults
    data.update(extra)
    return data


@pytest.fixture(scope="session")
def simulate():
    """Simulate a scenario (a dict, or the name of a built-in one) with a seed, memoised for the session."""
    cache: dict[tuple[str, int], tuple[Flight, Config]] = {}

    def run(data: dict[str, Any] | str, seed: int) -> tuple[Flight, Config]:
        key = (repr(data), seed)
        if key not in cache:
            sc = load_scenario(data) if isinstance(data, str) else scenario_from_dict(data)
            cache[key] = (simulate_flight(sc, seed), installation_config(sc))
        return cache[key]

    return run
