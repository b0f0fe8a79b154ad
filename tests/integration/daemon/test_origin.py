"""GIVEN the daemon on the simulated vehicle, WHEN the flight controller's one announcement of the origin is
lost, or the FC already holds another origin, THEN the daemon still learns what the FC holds: it asks for
GPS_GLOBAL_ORIGIN (MAV_CMD_REQUEST_MESSAGE) with every retry, confirms ours, and flags a different one.

And the fake FC streams at its own pace from the first message: no burst of everything that fell due while
it was packing its stream (the burst overflowed the daemon's UDP receive buffer and took the one
announcement with it, issue #13)."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from quadlocd.daemon import ORIGIN_RETRY_S
from quadlocd.devices.autopilot import UDP_RCVBUF_BYTES, AutopilotLink
from quadlocd.devices.reconnect import LinkState
from quadlocd.io.clock import ScaledClock
from quadlocd.protocols.mavlink import MavMessage, build_raw_imu, new_mav
from quadlocd.sim.fake_fc import FakeFlightController
from quadlocd.sim.harness import Harness, free_udp_port
from quadlocd.sim.scenario import Scenario
from quadlocd.sim.simulate import Flight
from tests.integration.devices.waiting import wait_until

from .conftest import run_with_daemon

SPEEDUP = 4.0
DURATION_S = 3.0 * SPEEDUP * ORIGIN_RETRY_S
"""Three retry periods of wall time (6 s; four before): the first attempt comes with the FC's first heartbeats, well
inside the first period, so the second (which the lost-announcement test needs) has a period and more of room, and
a daemon that asked again after an answer would have asked at least twice more (what the other test rules out)."""


def _harness(tmp_path: Path, scenario: Scenario, flight: Flight, **kw: object) -> Harness:
    return Harness(scenario, 2, tmp_path, speedup=SPEEDUP, duration_s=DURATION_S, flight=flight,
                   flow=False, **kw)  # type: ignore[arg-type]


def test_a_lost_origin_announcement_is_recovered_by_asking(tmp_path: Path, demo_scenario: Scenario,
                                                           demo_flight: Flight) -> None:
    # The announcement and the answer to the request in the same datagram are both lost: the next attempt's
    # request is answered (the old daemon re-sent SET_GPS_GLOBAL_ORIGIN, which the FC ignores, as ArduPilot does).
    h = _harness(tmp_path, demo_scenario, demo_flight, drop_origin_replies=2)
    daemon, _ = run_with_daemon(h)
    assert h.fc is not None and h.fc.origin is not None  # the FC took the first SET_GPS_GLOBAL_ORIGIN
    assert daemon.stats.origin_sent >= 2
    assert daemon.stats.origin_confirmed == 1
    assert daemon.stats.origin_mismatch == 0
    asked = [r for r in h.fc_log.commands if r.msg.command == 512 and int(r.msg.param1) == 49]  # type: ignore[union-attr]
    assert len(asked) == daemon.stats.origin_sent


def test_an_origin_that_is_not_ours_is_flagged_once_and_not_overwritten(tmp_path: Path, demo_scenario: Scenario,
                                                                        demo_flight: Flight) -> None:
    h = _harness(tmp_path, demo_scenario, demo_flight)
    cfg = h.config()
    other = (round((cfg.origin.lat_deg + 1e-3) * 1e7), round(cfg.origin.lon_deg * 1e7), round(cfg.origin.alt_m * 1e3))

    original_run = FakeFlightController.run

    async def run_with_origin(self: FakeFlightController, clock: ScaledClock) -> None:
        self.origin = other  # set by someone else earlier this boot
        await original_run(self, clock)

    FakeFlightController.run = run_with_origin  # type: ignore[method-assign]
    try:
        daemon, _ = run_with_daemon(h, cfg)
    finally:
        FakeFlightController.run = original_run  # type: ignore[method-assign]
    assert h.fc is not None and h.fc.origin == other
    assert daemon.stats.origin_confirmed == 0
    assert daemon.stats.origin_mismatch == 1
    assert daemon.stats.notices["flight controller origin differs"] == 1
    assert daemon.stats.origin_sent == 1  # asked once: the FC answered, and keeps its origin until it reboots
    texts = [r.msg.text for r in h.fc_log.statustext]  # type: ignore[union-attr]
    assert any("origin" in t for t in texts)
    assert not [r for r in h.fc_log.commands if r.msg.command == 179]  # type: ignore[union-attr] # no DO_SET_HOME


def test_the_fake_fc_streams_at_its_pace_from_the_first_message(demo_flight: Flight) -> None:
    """A plain UDP socket on 127.0.0.1 counts what arrives per 50 ms of wall time: never more than twice the
    stream's own rate (the old fake FC sent ~0.5 s of messages at once when it started)."""
    flight = dataclasses.replace(demo_flight)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        sink.setblocking(False)
        fc = FakeFlightController(flight, sink.getsockname()[1], t_end_s=6.0)
        arrivals: list[float] = []

        async def main() -> None:
            loop = asyncio.get_running_loop()
            loop.add_reader(sink.fileno(), lambda: (sink.recv(65535), arrivals.append(time.monotonic())))
            try:
                await fc.run(ScaledClock(flight.scenario.timing.start_unix_s, SPEEDUP))
                await wait_until(lambda: len(arrivals) >= sum(fc.log.sent.values()), what="the last datagrams")
            finally:
                loop.remove_reader(sink.fileno())

        asyncio.run(main())
    t = np.array(arrivals)
    assert len(t) == sum(fc.log.sent.values()) > 0
    rate = len(t) / (t[-1] - t[0])
    window = 0.05
    most = max(int(np.count_nonzero((t >= a) & (t < a + window))) for a in t)
    assert most <= max(2.0 * rate * window, 10), (most, rate)


def test_the_link_keeps_what_arrives_while_the_event_loop_is_busy() -> None:
    """600 RAW_IMU datagrams (3 s of a 200 Hz stream) sent while the event loop is blocked are all dispatched
    once it runs again; with the default receive buffer (~208 KiB) the link dropped all but ~200."""
    limit = Path("/proc/sys/net/core/rmem_max")
    rmem_max = int(limit.read_text()) if limit.exists() else 0
    if rmem_max < UDP_RCVBUF_BYTES:
        pytest.skip(f"net.core.rmem_max is {rmem_max} < {UDP_RCVBUF_BYTES}: the kernel caps the buffer")
    n = 600
    port = free_udp_port()
    got: list[int] = []

    def on_message(t: float, msg: MavMessage, raw: bytes) -> None:
        if msg.get_type() == "RAW_IMU":
            got.append(int(msg.time_usec))

    link = AutopilotLink(f"udpin:127.0.0.1:{port}", 57600, 1, 197, on_message, rates_hz={})

    async def main() -> None:
        task = asyncio.create_task(link.run())
        await wait_until(lambda: link.health.state is LinkState.CONNECTED, what="the link open")
        mav = new_mav(1, 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for i in range(n):  # the loop runs none of its callbacks meanwhile
                tx.sendto(bytes(build_raw_imu(5000 * i, (0.0, 0.0, 0.0), (0.0, 0.0, -9.8), (20.0, 0.0, 40.0),
                                              25.0).pack(mav)), ("127.0.0.1", port))
                mav.seq = (mav.seq + 1) % 256
        await wait_until(lambda: len(got) >= n, what=f"{n} messages")
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task

    asyncio.run(main())
    assert got == [5000 * i for i in range(n)]
    assert link.health.counters["rcvbuf_bytes"] >= UDP_RCVBUF_BYTES
