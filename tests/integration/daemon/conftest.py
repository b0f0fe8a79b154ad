"""Shared pieces of the daemon tests: the installer's flow calibration, simulated flights, a runner."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path

import pytest

from quadlocd.config import Config
from quadlocd.core.outputs import NavSolution
from quadlocd.daemon import Daemon
from quadlocd.demo import training_calibration
from quadlocd.io.i2c import Bus
from quadlocd.io.sdnotify import Notifier
from quadlocd.sim.harness import Harness
from quadlocd.sim.scenario import Scenario, load_scenario
from quadlocd.sim.simulate import Flight, simulate_flight


@pytest.fixture(scope="session")
def calibration(tmp_path_factory: pytest.TempPathFactory) -> tuple[float, float]:
    """The flow calibration an installer gets from a training flight (quadlocd calibrate flow)."""
    return training_calibration(7, tmp_path_factory.mktemp("training"))


@pytest.fixture(scope="session")
def demo_scenario() -> Scenario:
    return load_scenario("demo")


@pytest.fixture(scope="session")
def demo_flight(demo_scenario: Scenario) -> Flight:
    return simulate_flight(demo_scenario, 2)


def run_with_daemon(h: Harness, cfg: Config | None = None) -> tuple[Daemon, list[NavSolution]]:
    """Run the harness around an in-process daemon; the daemon and every solution it produced."""
    holder: list[Daemon] = []
    solutions: list[NavSolution] = []

    async def daemon(c: Config, bus: Callable[[], Bus], stop: asyncio.Event) -> None:
        d = Daemon(c, bus_factory=bus, notifier=Notifier({}), observer=solutions.append)
        holder.append(d)
        await d.run(stop)

    asyncio.run(h.run(daemon, cfg))
    return holder[0], solutions


def recordings(directory: Path) -> list[Path]:
    return sorted(directory.glob("*.tlog"))
