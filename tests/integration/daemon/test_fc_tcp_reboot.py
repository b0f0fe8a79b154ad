"""GIVEN the daemon on a TCP link to the simulated FC (as to ArduCopter SITL), WHEN the FC reboots on the
ground -- it closes the connection, stops listening, and listens again on the same port once booted --
THEN the daemon reconnects, asks the new boot for its streams and for the origin (which the new boot takes
and reports), and ArduPilot gets VISION_POSITION_ESTIMATE again (issue #19: the old daemon spun on the
dead socket for ever)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from quadlocd.sim.harness import Harness, vision_report
from quadlocd.sim.scenario import Faults, Reboot, Scenario
from quadlocd.sim.simulate import Flight

from .conftest import run_with_daemon

REBOOT = Reboot(at_s=6.0, gap_s=4.0)  # on the ground, before take-off
DURATION_S = 30.0
SPEEDUP = 4.0


def test_the_daemon_comes_back_on_a_tcp_link_after_an_fc_reboot(tmp_path: Path, demo_scenario: Scenario,
                                                                 demo_flight: Flight) -> None:
    scenario = demo_scenario.model_copy(update={"faults": Faults(fc_reboots=[REBOOT])})
    h = Harness(scenario, 2, tmp_path, speedup=SPEEDUP, duration_s=DURATION_S, flow=False,
                flight=dataclasses.replace(demo_flight, scenario=scenario), fc_tcp=True)
    daemon, _ = run_with_daemon(h)
    log = h.fc_log
    assert log is not None and log.reboots == 1
    link = daemon.link.health
    assert link.reconnects >= 1  # the connection the reboot closed was opened again
    assert daemon.stats.origin_confirmed >= 2 and daemon.stats.origin_mismatch == 0  # each boot reported ours
    back = REBOOT.at_s + REBOOT.gap_s
    after = [r for r in log.origins if r.t - h.start_unix_s >= back]
    assert after and h.fc is not None and h.fc.origin is not None  # the new boot took the origin
    wall_to_back = (after[0].t - h.start_unix_s - back) / SPEEDUP
    assert wall_to_back < 5.0  # within 5 s of the FC listening again (wall clock)
    intervals = {int(r.msg.param1) for r in log.commands if r.msg.command == 511 and r.t - h.start_unix_s >= back}
    assert intervals >= {27, 29, 30}
    report = vision_report(h, 30.0)
    resumed = report.t[report.t > back]
    assert len(resumed) > 0.5 * 30.0 * (DURATION_S - back - 3.0)  # the output flows again
    assert float(np.max(np.diff(resumed))) < 2.0  # and keeps flowing
    assert daemon.stats.notices["flight controller reboot"] >= 1
