"""GIVEN the strafing flight (the nose held at one heading while the vehicle flies a box forwards, sideways and
backwards) with the flow sensor off and three 10 s ultrasonic outages WHEN replayed with the rotor-drag aiding and
without it THEN the drag, learned while aided, keeps every outage well inside what the INS alone reaches, and the
reported sigma stays honest (issue #14, item 4).

The simulator's attitude follows thrust plus rotor drag (``Dynamics.drag_per_s``) in a drifting draft
(``Dynamics.wind_mps``), the accelerometer measures the drag as a real one does; nothing of it is told to the
estimator, which learns the coefficient and the draft itself."""

from __future__ import annotations

import numpy as np
import pytest

from quadlocd.config import Config
from tests.scenario.conftest import replay_flight
from tests.scenario.test_flights_unlike_the_papers import _figures


def _variant(cfg: Config, *, drag: bool) -> Config:
    est = cfg.estimator.model_copy(update={"drag_aiding": drag})
    flow = cfg.flow.model_copy(update={"enabled": False})
    return cfg.model_copy(update={"estimator": est, "flow": flow})


Figures = dict[str, object]


@pytest.fixture(scope="module")
def strafe(simulate) -> tuple[Figures, Figures, int]:
    flight, cfg = simulate("strafe", 1)  # (test_flights_unlike_the_papers flies it too)
    outages = [(float(a), float(b)) for a, b in flight.scenario.faults.ultrasonic_outages]
    with_drag = replay_flight(flight, _variant(cfg, drag=True))
    without = replay_flight(flight, _variant(cfg, drag=False))
    return _figures(with_drag, outages), _figures(without, outages), with_drag.run.estimator.counters.fused["drag"]


def test_drag_aiding_bounds_the_outages_without_flow(strafe: tuple[Figures, Figures, int]) -> None:
    ours, plain, fused = strafe
    assert fused > 30  # two 0.5 s epochs a second through the outages it was ready for
    ends, plain_ends = np.array(ours["ends"], dtype=float), np.array(plain["ends"], dtype=float)
    assert ends.mean() <= 0.6 * plain_ends.mean(), (ours, plain)
    assert ends.max() < 1.0, ours
    # while aided nothing changes: the drag is only learned there
    assert float(ours["aided_rms"]) <= 1.02 * float(plain["aided_rms"]), (ours, plain)  # type: ignore[arg-type]


def test_drag_aiding_keeps_the_sigma_honest(strafe: tuple[Figures, Figures, int]) -> None:
    ours, _, _ = strafe
    assert 0.2 <= ours["nees"] <= 2.0 and ours["within_3_sigma"] >= 0.97, ours  # type: ignore[operator]
