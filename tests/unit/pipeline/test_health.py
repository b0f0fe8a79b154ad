"""Health transitions: each said once, on the estimation time base, with the numbers users act on."""

from __future__ import annotations

import math

import numpy as np

from quadlocd.core.events import BaroEvent, ImuEvent, Source
from quadlocd.core.outputs import AidStatus, Mode, NavSolution
from quadlocd.estimation.state import N_STATES
from quadlocd.pipeline.health import HealthMonitor


def sol(t: float, mode: Mode, std_h: float = 0.02, reset: int = 0, since: float = 0.0) -> NavSolution:
    P = np.eye(N_STATES) * 1e-4
    P[0, 0] = P[1, 1] = std_h**2 / 2
    return NavSolution(t=t, p_n=np.zeros(3), v_n=np.zeros(3), q_nb=np.array([1.0, 0, 0, 0]), euler=(0, 0, 0), P=P,
                       mode=mode, since_position_s=since, reset_counter=reset)


def heading(t: float, rejected: bool) -> AidStatus:
    return AidStatus("mag", "heading", t, (0.1,), (0.01,), 2.0 if rejected else 0.5, not rejected, rejected)


def test_dead_reckoning_is_announced_once_reported_with_a_trust_horizon_and_ended() -> None:
    h = HealthMonitor({Source.IMU}, max_position_std_m=2.0)
    notices = []
    for k in range(100):
        notices += h.solution_out(sol(float(k), Mode.AIDED))
    # the beacons go: sigma grows 0.1 m/s for 20 s
    for k in range(21):
        t = 100.0 + k
        notices += h.solution_out(sol(t, Mode.DEAD_RECKONING, std_h=0.1 + 0.1 * k, since=1.0 + k))
    notices += h.solution_out(sol(121.6, Mode.AIDED))
    events = [n.event for n in notices]
    assert events.count("position aided") == 2 and events.count("dead reckoning") == 1
    reports = [n for n in notices if n.event == "dead reckoning report"]
    assert len(reports) == 4  # every 5 s of 20
    last = reports[-1]
    # at t = 120 the sigma is 2.1 m... at t = 115 it was 1.6 m growing 0.1 m/s: 4 s to the 2 m limit
    third = reports[2].fields
    assert third["std_h_m"] == 1.6 and third["trust_horizon_s"] == 4.0
    assert last.fields["trust_horizon_s"] == 0.0
    assert third["dead_reckoning_s"] == 16.0  # dead reckoning began when the last fix was fused (99 s)
    end = notices[-1]
    assert end.text == "QL: aided again after 23s DR" and len(end.text) <= 50


def test_sources_lost_and_back_once_each() -> None:
    h = HealthMonitor({Source.IMU, Source.BARO}, 2.0)
    h.event(ImuEvent(t=10.0, omega_b=np.zeros(3), f_b=np.zeros(3)))
    h.event(BaroEvent(t=10.0, pressure_pa=1e5, temperature_c=20.0))
    assert h.tick(10.4) == []
    lost = h.tick(10.6)
    assert [n.event for n in lost] == ["imu lost"]
    assert h.tick(10.7) == []  # said once
    assert [n.event for n in h.tick(12.5)] == ["baro lost"]
    h.event(ImuEvent(t=13.0, omega_b=np.zeros(3), f_b=np.zeros(3)))
    assert [n.event for n in h.tick(13.1)] == ["imu back"]


def test_a_sensor_whose_reading_does_not_change_is_not_lost() -> None:
    """SITL's barometer at rest repeats its reading; the decoder drops repeats (no event) but hears them."""
    h = HealthMonitor({Source.BARO}, 2.0)
    h.event(BaroEvent(t=10.0, pressure_pa=1e5, temperature_c=20.0))
    assert h.tick(13.0, {Source.BARO: 12.9}) == []
    assert [n.event for n in h.tick(15.5, {Source.BARO: 12.9})] == ["baro lost"]  # then the messages stop
    assert [n.event for n in h.tick(16.0, {Source.BARO: 15.9})] == ["baro back"]


def test_the_decoder_hears_repeated_readings() -> None:
    from quadlocd.pipeline.decode import DecoderSettings, RecordingDecoder
    from quadlocd.protocols.mavlink import build_scaled_pressure, new_mav

    decoder = RecordingDecoder(DecoderSettings())
    mav = new_mav(1, 1)
    for k in range(3):
        msg = build_scaled_pressure(1000 + 20 * k, 95000.0, 25.0)
        msg.pack(mav)
        events = decoder.feed(100.0 + 0.02 * k, msg)
        assert len(events) == (1 if k == 0 else 0)
    assert decoder.heard[Source.BARO] == 100.04
    assert decoder.counters.duplicates[Source.BARO] == 2


def test_a_compass_that_reads_nothing_is_not_heard() -> None:
    """ArduPilot sends a zero field in RAW_IMU without a compass: the IMU goes on, the magnetometer is not
    heard, so a compass that drops out is still reported lost."""
    from quadlocd.pipeline.decode import DecoderSettings, RecordingDecoder
    from quadlocd.protocols.mavlink import build_raw_imu, new_mav

    decoder = RecordingDecoder(DecoderSettings())
    mav = new_mav(1, 1)
    for k, field in enumerate(((20.0, 1.0, 40.0), (20.0, 1.0, 40.0), (0.0, 0.0, 0.0))):
        msg = build_raw_imu(1_000_000 + 10_000 * k, (0.0, 0.0, 0.0), (0.0, 0.0, -9.8), field, 25.0)
        msg.pack(mav)
        decoder.feed(100.0 + 0.01 * k, msg)
    assert decoder.heard[Source.MAG] == 100.01  # the repeat was heard, the zero field not


def test_magnetometer_disturbed_when_most_headings_are_refused_and_usable_again() -> None:
    h = HealthMonitor({Source.MAG}, 2.0)
    out = []
    for k in range(10):
        out += h.status(heading(k, rejected=k % 3 != 0))  # 6 of 10 refused
    assert [n.event for n in out] == ["magnetometer disturbed"]
    out = []
    for k in range(10):
        out += h.status(heading(10 + k, rejected=False))
    assert [n.event for n in out] == ["magnetometer usable again"]


def test_output_stop_and_start_are_said_once_with_the_reason() -> None:
    h = HealthMonitor(set(), 2.0)
    assert h.output("filter aligning") == []  # not sending before the first solution is no news
    assert [n.text for n in h.output(None)] == ["QL: sending ext nav"]
    assert h.output(None) == []
    stop = h.output("position uncertain (2.3 m)")
    assert stop[0].text == "QL: not sending: position uncertain (2.3 m)"
    assert h.output("position uncertain (2.4 m)") == []
    assert math.isinf(h.trust_horizon_s(0.5))


def test_graph_values_mode_codes_sigma_and_the_trust_horizon_where_it_applies() -> None:
    h = HealthMonitor({Source.IMU}, max_position_std_m=2.0)
    assert h.graph_values(0.0, 0.65) == [("QL_MODE", -1)]  # no solution yet
    h.solution_out(sol(1.0, Mode.ALIGNING))
    assert h.graph_values(1.1, 0.65)[0] == ("QL_MODE", 0)
    h.solution_out(sol(2.0, Mode.AIDED, std_h=0.03))
    (_, mode), (_, hsig), (_, trust) = h.graph_values(2.1, 0.65)
    assert (mode, trust) == (1, -1.0) and math.isclose(hsig, 0.03)
    for k in range(6):  # the sigma grows 0.1 m/s from 1.0 m: at 1.5 m, 5 s to the 2 m limit
        h.solution_out(sol(3.0 + k, Mode.DEAD_RECKONING, std_h=1.0 + 0.1 * k, since=1.0 + k))
    (_, mode), (_, hsig), (_, trust) = h.graph_values(8.1, 0.65)
    assert mode == 2 and math.isclose(hsig, 1.5) and math.isclose(trust, 5.0)
    assert h.graph_values(9.0, 0.65) == [("QL_MODE", -1)]  # the solution is older than the limit: IMU lost
