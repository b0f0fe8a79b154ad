"""GIVEN the daemon on the simulated vehicle, WHEN devices misbehave (garbage on the serial line, the
hedgehog unplugged and replugged, I2C errors, a flight-controller reboot, the FC link lost), THEN the
daemon stays up, says what happened, recovers, and its recording is complete and replayable."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from quadlocd.daemon import Daemon
from quadlocd.protocols.tlog import TlogReader
from quadlocd.sim.harness import Harness, HarnessFaults, VisionReport, vision_report
from quadlocd.sim.scenario import Faults, Garbage, Reboot, Scenario
from quadlocd.sim.simulate import Flight

from .conftest import recordings, run_with_daemon

REBOOT = Reboot(at_s=3.0, gap_s=3.0)  # on the ground, before take-off
GARBAGE_S = 25.0
UNPLUGGED = (30.0, 33.0)
I2C_ERRORS = (45.0, 47.0)
LINK_LOST = (60.0, 61.0)
DURATION_S = 105.0


@pytest.fixture(scope="module")
def faulty(tmp_path_factory: pytest.TempPathFactory, demo_scenario: Scenario, demo_flight: Flight,
           calibration: tuple[float, float]) -> tuple[Harness, Daemon, VisionReport]:
    faults = Faults(serial_garbage=[Garbage(at_s=GARBAGE_S, n_bytes=300)], fc_reboots=[REBOOT])
    scenario = demo_scenario.model_copy(update={"faults": faults})
    flight = dataclasses.replace(demo_flight, scenario=scenario)
    h = Harness(scenario, 2, tmp_path_factory.mktemp("faults"), speedup=4.0, duration_s=DURATION_S,
                flow_calibration=calibration, flight=flight,
                faults=HarnessFaults(marvelmind_unplugged=[UNPLUGGED], i2c_errors=[I2C_ERRORS],
                                     fc_link_loss=[LINK_LOST]))
    daemon, _ = run_with_daemon(h)
    return h, daemon, vision_report(h, 30.0)


def sent_between(report: VisionReport, a: float, b: float) -> int:
    return int(np.count_nonzero((report.t >= a) & (report.t < b)))


def test_fc_reboot_origin_and_rates_are_sent_again(faulty) -> None:
    h, daemon, _ = faulty
    log = h.fc_log
    assert log.reboots == 1
    assert daemon.stats.notices["flight controller reboot"] == 1
    after = REBOOT.at_s + REBOOT.gap_s
    assert any(r.t - h.start_unix_s >= after for r in log.origins)  # the origin again, for the new boot
    assert h.fc is not None and h.fc.origin is not None  # the rebooted FC has its origin again
    # ours, confirmed on each boot (a loaded machine can stall the sped-up harness into one more detected reboot)
    assert daemon.stats.origin_confirmed == daemon.link.health.counters["fc_reboots"] + 1 >= 2
    assert daemon.stats.origin_mismatch == 0
    intervals = [r for r in log.commands if r.msg.command == 511 and r.t - h.start_unix_s >= after]
    assert {int(r.msg.param1) for r in intervals} >= {27, 29, 30}


def test_garbage_on_the_serial_line_is_counted_and_skipped(faulty) -> None:
    _h, daemon, report = faulty
    assert daemon.pipeline.decoder.decode_errors()["marvelmind"] > 0
    assert daemon.pipeline.decoder.marvelmind.stats.skipped_bytes >= 0.95 * 300  # (a byte may start a candidate)
    after = (report.t > GARBAGE_S) & (report.t < GARBAGE_S + 5)
    assert np.count_nonzero(after) >= 0.9 * 30 * 5  # the stream goes on
    around = (report.t > GARBAGE_S - 1) & (report.t < GARBAGE_S + 5)
    assert len(set(report.reset_counter[around].tolist())) == 1  # no jump: the garbage was not taken for a fix
    assert report.rms(after) < 0.25  # (just after take-off; the aided accuracy is tested in the end-to-end test)


def test_hedgehog_unplugged_and_replugged(faulty) -> None:
    _, daemon, report = faulty
    assert daemon.marvelmind is not None and daemon.marvelmind.health.reconnects >= 1
    assert daemon.stats.notices["marvelmind lost"] >= 1 and daemon.stats.notices["marvelmind back"] >= 1
    assert sent_between(report, *UNPLUGGED) >= 0.9 * 30 * (UNPLUGGED[1] - UNPLUGGED[0])  # dead reckoning on
    back = (report.t > UNPLUGGED[1] + 5) & (report.t < UNPLUGGED[1] + 10)
    assert report.rms(back) < 0.15


def test_i2c_errors_restart_the_flow_sensor(faulty) -> None:
    h, daemon, report = faulty
    assert daemon.flow is not None
    assert daemon.flow.health.failures + daemon.flow.health.counters["restarts"] >= 1
    assert daemon.stats.notices["flow lost"] >= 1
    assert daemon.stats.notices["flow back"] == daemon.stats.notices["flow lost"]  # and back in the end
    assert h.bus is not None and h.bus.opens >= 2
    assert sent_between(report, I2C_ERRORS[0], I2C_ERRORS[1] + 5) >= 0.9 * 30 * (I2C_ERRORS[1] - I2C_ERRORS[0] + 5)


def test_fc_link_loss_stops_the_output_and_it_comes_back(faulty) -> None:
    h, daemon, report = faulty
    # the reboot and the link loss (a loaded test machine can stall the sped-up harness into one more)
    assert daemon.stats.notices["imu lost"] >= 2
    assert daemon.stats.notices["imu back"] == daemon.stats.notices["imu lost"]
    a, b = LINK_LOST
    assert sent_between(report, a + 0.1, b) == 0  # nothing stale is sent while the IMU is silent
    assert sent_between(report, b, b + 5) > 0.5 * 30 * 5  # back within a few seconds
    texts = [r.msg.text for r in h.fc_log.statustext]
    assert any("IMU back" in x for x in texts)  # (the loss itself could not reach the FC over a lost link)


def test_the_recording_is_complete_and_readable(faulty) -> None:
    h, daemon, _ = faulty
    assert daemon.recorder is not None
    n = 0
    for path in recordings(h.workdir / "recordings"):
        reader = TlogReader(path)
        n += sum(1 for _ in reader)
        assert reader.stats.bad_crc == 0
    assert n == daemon.recorder.stats.records > 0
    assert daemon.recorder.stats.dropped == 0
