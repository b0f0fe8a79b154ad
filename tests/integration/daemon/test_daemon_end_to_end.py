"""GIVEN the simulated vehicle (fake FC on UDP 127.0.0.1, hedgehog on a pty, SFM3000 bus) and the real
daemon, WHEN the demo flight is flown sped up with a 10 s ultrasonic outage, THEN the FC receives a
timely, accurate, honest external-navigation stream, and the recording replays to the same estimates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadlocd.core.outputs import NavSolution
from quadlocd.daemon import Daemon
from quadlocd.protocols.mavlink_wire import TUNNEL_ID, packet_header
from quadlocd.protocols.tlog import TlogReader
from quadlocd.replay import ReplayRun
from quadlocd.sim.harness import Harness, VisionReport, vision_report
from quadlocd.sim.scenario import Scenario
from quadlocd.sim.simulate import Flight

from .conftest import recordings, run_with_daemon

DURATION_S = 100.0
OUTAGE = (70.0, 80.0)  # the demo scenario's


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory, demo_scenario: Scenario, demo_flight: Flight,
          calibration: tuple[float, float]) -> tuple[Harness, Daemon, list[NavSolution], VisionReport]:
    assert list(demo_scenario.faults.ultrasonic_outages) == [OUTAGE]
    h = Harness(demo_scenario, 2, tmp_path_factory.mktemp("e2e"), speedup=4.0, duration_s=DURATION_S,
                flow_calibration=calibration, flight=demo_flight)
    daemon, solutions = run_with_daemon(h)
    return h, daemon, solutions, vision_report(h, 30.0)


def test_the_fc_receives_at_least_95_percent_of_the_messages_at_a_legal_spacing(flown) -> None:
    h, _, _, report = flown
    assert report.received >= 0.95 * report.expected, (report.received, report.expected)
    assert report.too_close == 0
    usec = np.array([r.msg.usec for r in h.fc_log.vision])
    assert np.all(np.diff(usec) >= 25_000 - 1)
    assert len(h.fc_log.speed) == report.received  # a VISION_SPEED_ESTIMATE with each


def test_accurate_while_the_beacons_are_heard_and_bounded_in_the_outage(flown) -> None:
    _, _, _, report = flown
    assert report.rms(~report.in_outage) <= 0.10
    in_outage = (report.t >= OUTAGE[0]) & (report.t < OUTAGE[1])
    assert in_outage.sum() >= 0.95 * 30 * (OUTAGE[1] - OUTAGE[0])  # still fed while dead reckoning
    assert report.horizontal_error_m[in_outage].max() < 1.0


def test_covariance_grows_in_the_outage_and_shrinks_after_and_no_reset(flown) -> None:
    _, _, _, report = flown
    std, t = report.std_h_m, report.t
    before = std[(t > OUTAGE[0] - 5) & (t < OUTAGE[0])].mean()
    at_end = std[(t > OUTAGE[1] - 1) & (t < OUTAGE[1])].mean()
    after = std[(t > OUTAGE[1] + 5) & (t < OUTAGE[1] + 10)].mean()
    assert at_end > 4 * before
    assert after < at_end / 4
    assert len(set(report.reset_counter.tolist())) == 1  # unchanged through the 10 s outage
    # honest: the outage errors are within 3 sigma of the covariance the FC was given
    in_outage = (t >= OUTAGE[0]) & (t < OUTAGE[1])
    assert np.quantile(report.horizontal_error_m[in_outage] / std[in_outage], 0.95) < 3.0


def test_covariance_layout_frame_and_origin_are_what_ardupilot_expects(flown) -> None:
    h, daemon, _, _ = flown
    log = h.fc_log
    first = log.vision[len(log.vision) // 2].msg
    cov = np.array(first.covariance)
    assert np.all(np.isfinite(cov))
    assert all(cov[i] > 0 for i in (0, 6, 11, 15, 18, 20))  # protocols.md 4.1 diagonal
    assert cov[20] < math.radians(10) ** 2  # yaw sigma below 10 deg
    o = h.config().origin
    assert h.fc_log.origins and h.fc_log.origins[0].msg.latitude == round(o.lat_deg * 1e7)
    assert h.fc_log.origins[0].msg.altitude == round(o.alt_m * 1000)
    # the origin came before the first vision message, and the FC confirmed it
    assert h.fc_log.origins[0].t <= log.vision[0].t
    assert daemon.stats.origin_confirmed == 1
    requested = {int(c.msg.param1) for c in log.commands if c.msg.command == 511}
    assert {27, 29, 30} <= requested  # RAW_IMU, SCALED_PRESSURE, ATTITUDE intervals


def test_transitions_are_said_once_each_on_statustext(flown) -> None:
    h, daemon, _, _ = flown
    texts = [r.msg.text for r in h.fc_log.statustext]
    assert sum("no position fix" in x for x in texts) == 1
    assert sum("beacons lost" in x for x in texts) == 1
    assert sum("aided again" in x for x in texts) == 1
    assert any(x.startswith("QL: DR ") and "trust" in x for x in texts)  # the trust-horizon report
    assert daemon.stats.notices["marvelmind lost"] == 1 and daemon.stats.notices["marvelmind back"] == 1


def test_latency_from_imu_arrival_to_message(flown) -> None:
    _, daemon, _, _ = flown
    _, p99 = daemon.stats.latency_percentiles_ms()
    assert p99 < 20.0  # bench/daemon_latency.py measures it on an idle machine (target 5 ms)


def test_the_recording_replays_to_the_same_estimates(flown) -> None:
    h, daemon, live, _ = flown
    files = recordings(h.workdir / "recordings")
    assert files and daemon.recorder is not None
    total = 0
    with open(h.workdir / "replayed.csv", "w", encoding="utf-8") as out:
        run = ReplayRun(h.config(), out)
        replayed: list[NavSolution] = []
        run._on_solution = lambda sol, _: replayed.append(sol)
        for path in files:
            reader = TlogReader(path, raw_ids=frozenset({TUNNEL_ID}))
            for rec in reader:
                total += 1
                if rec.msg is not None:
                    run.feed(rec.t_usec * 1e-6, rec.msg)
                elif packet_header(rec.packet)[0] == TUNNEL_ID:
                    run.feed_packet(rec.t_usec * 1e-6, rec.packet)
            assert reader.stats.bad_crc == 0 and reader.stats.skipped_bytes == 0
        run.finish()
    assert total == daemon.recorder.stats.records
    live_t = np.array([s.t for s in live])
    rep_t = np.array([s.t for s in replayed])
    assert len(replayed) >= 0.99 * len(live)
    idx = np.clip(np.searchsorted(rep_t, live_t), 0, len(rep_t) - 1)
    close = np.abs(rep_t[idx] - live_t) < 1e-4
    assert close.mean() > 0.99
    pairs = zip(np.flatnonzero(close), idx[close], strict=True)
    diff = np.array([np.linalg.norm(live[i].p_n - replayed[j].p_n) for i, j in pairs])
    assert np.max(diff) < 1e-9  # the same inputs at the same times: the same estimates
