"""GIVEN flights unlike the paper's nose-first laps -- a PosHold pilot strafing a box with the nose held at one
heading (``strafe``), and nose-first laps alternating with strafed boxes (``mixed``), each with three 10 s
ultrasonic outages -- WHEN replayed with the full strategy THEN the non-holonomic zeros, which the flight
violates, cost nothing while aided, no outage ends further off than without any zero, and the reported
horizontal sigma stays honest (issue #15)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from quadlocd.config import Config
from tests.scenario.conftest import Replayed, replay_flight

SETTLE_S = 5.0
"""Seconds after an outage left out of the aided figures (the re-acquisition)."""


def _without_zeros(cfg: Config) -> Config:
    est = cfg.estimator.model_copy(update={"lateral_sigma_mps": 100.0, "vertical_sigma_mps": 100.0})
    return cfg.model_copy(update={"estimator": est})


def _figures(r: Replayed, outages: list[tuple[float, float]]) -> dict[str, object]:
    t = r.flight_time()
    e = r.horizontal_error()
    out = np.zeros(len(t), dtype=bool)
    settle = np.zeros(len(t), dtype=bool)
    for a, b in outages:
        out |= (t >= a) & (t < b)
        settle |= (t >= a) & (t < b + SETTLE_S)
    aided = (t > 25.0) & ~settle
    est = r.est
    nees = ((est["north"] - r.truth_at("north")) / est["std_north"]) ** 2 \
        + ((est["east"] - r.truth_at("east")) / est["std_east"]) ** 2
    return {
        "aided_rms": math.sqrt(float(np.mean(e[aided] ** 2))),
        "ends": [float(e[np.searchsorted(t, b) - 1]) for _, b in outages],
        "nees": float(np.mean(nees[out])),
        "within_3_sigma": float(np.mean(nees[out] <= chi2.ppf(0.989, 2))),
    }


@pytest.mark.parametrize("name", ["strafe", "mixed"])
def test_zeros_the_flight_violates_cost_nothing(name: str, simulate) -> None:
    flight, cfg = simulate(name, 1)  # (the strafe flight is test_drag_aiding's too)
    outages = [(float(a), float(b)) for a, b in flight.scenario.faults.ultrasonic_outages]
    replayed = replay_flight(flight, cfg)
    ours = _figures(replayed, outages)
    plain = _figures(replay_flight(flight, _without_zeros(cfg)), outages)
    # the lateral zero was found not to hold (the truth's sideways speed is 0.4-0.5 m/s RMS) and left out
    assert replayed.run.estimator.counters.nhc_skipped["lateral"] > 500
    # while aided: as good as without the zeros (+3 %: the first strafed leg, before the strafing is learned)
    assert ours["aided_rms"] <= 1.05 * plain["aided_rms"] and ours["aided_rms"] < 0.03, (ours, plain)
    # no outage ends much further off than without any zero (before, the zeros made them 1.5-2.2 m)
    for mine, theirs in zip(ours["ends"], plain["ends"], strict=True):  # type: ignore[call-overload]
        assert mine <= 1.1 * theirs + 0.1, (ours, plain)
    # honest sigma in the outages: never overconfident (2 dof), the error within 3 sigma nearly always
    assert 0.3 <= ours["nees"] <= 2.0 and ours["within_3_sigma"] >= 0.97, ours  # type: ignore[operator]
