"""GIVEN the simulated vehicle (fake FC on UDP 127.0.0.1, hedgehog on a pty, SFM3000 bus) and the real
daemon, WHEN the demo flight is flown sped up with a 10 s ultrasonic outage, THEN the FC receives a
timely, accurate, honest external-navigation stream, and the recording replays to the same estimates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadlocd.core.outputs import Mode, NavSolution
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
    # bounded: since the non-holonomic zeros left dead reckoning (docs/accuracy.md: the price on open-loop,
    # nose-first flight) this 10 s outage ends 0.9-1.02 m off, against 0.8 m before
    assert report.horizontal_error_m[in_outage].max() < 1.5


def test_covariance_grows_in_the_outage_and_shrinks_after_and_no_reset(flown) -> None:
    _, _, _, report = flown
    std, t = report.std_h_m, report.t
    before = std[(t > OUTAGE[0] - 5) & (t < OUTAGE[0])].mean()
    at_end = std[(t > OUTAGE[1] - 1) & (t < OUTAGE[1])].mean()
    after = std[(t > OUTAGE[1] + 5) & (t < OUTAGE[1] + 10)].mean()
    assert at_end > 4 * before
    assert after < at_end / 4
    # unchanged through the 10 s outage; once more when the first fix after it is fused (docs/daemon.md: EKF3
    # then resets to the new position instead of gating the step out), within a second of the beacons' return
    rc = report.reset_counter
    assert len(set(rc[t < OUTAGE[1]].tolist())) == 1
    steps = t[1:][np.diff(rc) != 0]
    assert len(steps) == 1 and OUTAGE[1] <= steps[0] < OUTAGE[1] + 1.0, steps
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


def test_a_vehicle_set_up_for_quadlocd_passes_the_running_checks_without_a_word(flown) -> None:
    """The fake FC has configs/ardupilot-externalnav.parm, streams what is asked and fuses our estimates: the
    daemon's checks run (parameters, every stream, external navigation) and say nothing, 100 s long."""
    h, daemon, _, _ = flown
    checks = daemon.checks
    assert checks.parameter_checks == 1 and checks.values["VISO_TYPE"].value == 1
    # (VISO_DELAY_MS is judged on the measured round trip: a host loaded by more than this test makes it long)
    assert set(checks.problems.reported) <= {"param VISO_DELAY_MS"}
    assert daemon.stats.notices["flight controller stream short"] == 0
    assert daemon.stats.notices["flight controller ignores our estimate"] == 0
    assert {name: r.status for name, r in checks.streams.latest.items()} == dict.fromkeys(
        ("RAW_IMU", "SCALED_PRESSURE", "ATTITUDE", "SYSTEM_TIME", "EXTENDED_SYS_STATE"), "ok")
    assert checks.extnav.last is not None and checks.extnav.last.status == "ok"
    assert "LOCAL_POSITION_NED within" in checks.extnav.last.found
    assert h.fc.params.sets == 0  # the daemon reads, never sets


def test_mode_sigma_and_trust_horizon_reach_the_fc_as_named_values_at_1_hz(flown) -> None:
    """NAMED_VALUE_FLOAT QL_MODE, QL_HSIG, QL_TRUST once a second (flight time), on the FC's boot clock, with the
    horizontal sigma of the daemon's own solutions and the trust horizon of its dead reckoning in the outage."""
    h, _, solutions, _ = flown
    got: dict[str, list[tuple[float, float, int]]] = {}
    for r in h.fc_log.named_values:
        got.setdefault(r.msg.name, []).append((r.t - h.start_unix_s, r.msg.value, r.msg.time_boot_ms))
    assert set(got) == {"QL_MODE", "QL_HSIG", "QL_TRUST"}
    t_mode = np.array([t for t, _, _ in got["QL_MODE"]])
    rate = (len(t_mode) - 1) / (t_mode[-1] - t_mode[0])
    assert 0.9 <= rate <= 1.1 and 0.75 <= np.median(np.diff(t_mode)) <= 1.25, rate  # (a loaded host stalls some)
    # time_boot_ms: the FC's boot clock at the send, as the daemon estimates it: the FC's clock at the arrival less
    # the transport, give or take the estimate's error (ms of flight time: the sped-up run on a loaded host delivers
    # late, up to a second, and its estimate is a few ms off; another time base would be off by the boot's 42 s)
    late_ms = np.array([h.fc.boot_s(t) * 1e3 for t in t_mode]) - [ms for _, _, ms in got["QL_MODE"]]
    assert np.all(late_ms > -20.0) and abs(np.median(late_ms)) < 50.0 and np.all(late_ms < 2000.0), late_ms
    # QL_HSIG is the horizontal sigma of a solution the daemon had just then (its fusion horizon and at most
    # max_solution_age_s behind; the transport on top), to float32 precision
    sol_t = np.array([s.t - h.start_unix_s for s in solutions])
    sol_std = np.array([math.sqrt(s.P[0, 0] + s.P[1, 1]) for s in solutions])
    for t, value, _ in got["QL_HSIG"]:
        recent = (sol_t <= t) & (sol_t >= t - 2.0)
        assert np.any(np.isclose(sol_std[recent], value, rtol=1e-6, atol=0.0)), (t, value)
    # QL_MODE is the mode of such a solution, or -1 (no solution: before the first, or the IMU stalled); QL_TRUST
    # applies in dead reckoning only
    codes = {Mode.ALIGNING: 0, Mode.AIDED: 1, Mode.DEAD_RECKONING: 2}
    sol_mode = np.array([codes[s.mode] for s in solutions])
    for t, value, _ in got["QL_MODE"]:
        recent = (sol_t <= t) & (sol_t >= t - 2.0)
        assert value == -1.0 or value in sol_mode[recent], (t, value)
    assert got["QL_MODE"][0][1] == -1.0 and sum(v == -1.0 for _, v, _ in got["QL_MODE"]) <= 0.1 * len(t_mode)
    # the values of one tick are sent together: pair each QL_TRUST with the QL_MODE received closest to it (not by
    # rounded seconds, which a tick at x.5 s on a loaded host can skip or repeat)
    mode_v = np.array([v for _, v, _ in got["QL_MODE"]])
    trust = [(t, v, float(mode_v[np.argmin(np.abs(t_mode - t))])) for t, v, _ in got["QL_TRUST"]]
    assert all(abs(t - t_mode[np.argmin(np.abs(t_mode - t))]) < 0.2 for t, _, _ in trust)
    assert all(v == -1.0 for _, v, m in trust if m != 2.0)
    # in the outage: dead reckoning, and the trust horizon running out
    horizon = np.array([v for t, v, m in trust if OUTAGE[0] + 2.0 <= t < OUTAGE[1] and m == 2.0])
    assert len(horizon) >= 5 and np.all(horizon >= 0.0) and horizon[-1] < horizon[0], horizon
