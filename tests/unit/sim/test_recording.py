"""The simulated recording against the truth, decoded with the real codecs.

With ideal (error-free) sensors every decoded measurement must equal the truth up to the wire
quantisation; with the default models every device frame must carry a valid CRC.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadlocd.core.frames import dcm_from_quat, map_to_ned
from quadlocd.core.units import EARTH_RATE_RADPS, baro_height_m
from quadlocd.protocols import mavlink
from quadlocd.protocols.marvelmind import BeaconPositions, HedgePosition, MarvelmindDecoder, RawDistances
from quadlocd.protocols.mavlink_wire import PAYLOAD_MARVELMIND, PAYLOAD_SFM3000, untunnel
from quadlocd.protocols.sfm3000 import Sfm3000Decoder, raw_to_slm
from quadlocd.sim import sensor_suite
from quadlocd.sim.recording import build_records
from quadlocd.sim.route import build_reference
from quadlocd.sim.scenario import scenario_from_dict
from quadlocd.sim.sensors import BaroModel, FlowModel, ImuModel, MagModel, UltrasonicModel
from quadlocd.sim.trajectory import Dynamics, simulate_truth

SHORT = {
    "name": "short",
    "route": {
        "start_map_m": [5.0, 5.0], "start_yaw_deg": 113.0, "ground_before_s": 3.0, "ground_after_s": 2.0,
        "items": [{"goto": [12.0, 6.0], "height_m": 1.5, "speed_mps": 1.5},
                  {"goto": [12.0, 12.0], "height_m": 2.0, "speed_mps": 1.0}, {"hover_s": 2.0}],
    },
}


def _decode(records):
    """Every record through the real codecs: FC messages, Marvelmind frames and SFM3000 reads."""
    mav = mavlink.new_mav(255, 0)
    out = {"RAW_IMU": [], "SCALED_PRESSURE": [], "mm": [], "sfm": [], "TIMESYNC": [], "HEARTBEAT": []}
    mm, sfm = MarvelmindDecoder(), Sfm3000Decoder()
    for t_usec, packet in records:
        msgs = mav.parse_buffer(packet)
        assert msgs is not None and len(msgs) == 1
        msg = msgs[0]
        name = msg.get_type()
        tunnel = untunnel(msg)
        if tunnel is not None and tunnel[0] == PAYLOAD_MARVELMIND:
            out["mm"].extend((t_usec, f) for f in mm.feed(tunnel[1]))
        elif tunnel is not None and tunnel[0] == PAYLOAD_SFM3000:
            try:
                ev = sfm.feed(tunnel[1], t_usec / 1e6)
            except Exception:  # the invalid first read is counted by the decoder
                ev = None
            if ev is not None:
                out["sfm"].append(ev)
        elif name in out:
            out[name].append((t_usec, msg))
    return out, mm.stats, sfm.stats


@pytest.fixture(scope="module")
def ideal_flight(monkeypatch_module):
    sc = scenario_from_dict(SHORT)
    monkeypatch_module.setattr(
        sensor_suite, "sensor_models",
        lambda scenario: (ImuModel.ideal(), MagModel.ideal(), BaroModel.ideal(), FlowModel.ideal(),
                          UltrasonicModel.ideal()),
    )
    truth = simulate_truth(build_reference(sc.build_route(), 1.0 / sc.rates.grid_hz), Dynamics(), 9.81,
                           np.random.default_rng(1))
    ss = np.random.SeedSequence(4)
    data = sensor_suite.simulate_sensors(sc, truth, ss.spawn(1)[0])
    records, stats = build_records(sc, truth, data, ss.spawn(1)[0])
    return sc, truth, data, records, stats


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


def _truth_index(truth, t):
    return np.rint(np.asarray(t) / truth.dt).astype(int)


def test_raw_imu_equals_truth_through_the_unit_conversions(ideal_flight):
    sc, truth, _, records, _ = ideal_flight
    dec, _, _ = _decode(records)
    timing = sc.timing
    drift = 1.0 + timing.fc_clock_drift_ppm * 1e-6
    g_n = np.array([0.0, 0.0, truth.gravity_mps2])
    lat = math.radians(sc.installation.lat_deg)
    w_ie = EARTH_RATE_RADPS * np.array([math.cos(lat), 0.0, -math.sin(lat)])
    assert len(dec["RAW_IMU"]) == pytest.approx(truth.t[-1] * sc.rates.imu_hz, abs=2)
    for _, msg in dec["RAW_IMU"][::7]:
        imu, mag = mavlink.raw_imu_to_events(msg, 0.0)
        t = msg.time_usec / 1e6 / drift - timing.fc_booted_before_s  # FC boot clock -> truth time
        k = _truth_index(truth, t)
        c_nb = dcm_from_quat(truth.q_nb[k])
        f_expected = c_nb.T @ (truth.a_n[k] - g_n)
        np.testing.assert_allclose(imu.f_b, f_expected, atol=0.5 * 9.80665e-3 + 1e-9)  # 1 mG quantisation
        # Gyro: body rate plus earth rate (transport rate is < 1e-6 rad/s here), 1 mrad/s quantisation.
        np.testing.assert_allclose(imu.omega_b, truth.omega_b[k] + c_nb.T @ w_ie, atol=0.5e-3 + 1e-6)
        b_n = MagModel.ideal().earth_field_n()
        assert mag is not None
        np.testing.assert_allclose(mag.m_b, c_nb.T @ b_n, atol=0.05 + 0.05)  # 0.1 uT steps, 10 ms hold


def test_baro_height_equals_truth_height(ideal_flight):
    sc, truth, _, records, _ = ideal_flight
    dec, _, _ = _decode(records)
    h0 = baro_height_m(mavlink.scaled_pressure_to_event(dec["SCALED_PRESSURE"][0][1], 0.0).pressure_pa)
    for _, msg in dec["SCALED_PRESSURE"][::11]:
        ev = mavlink.scaled_pressure_to_event(msg, 0.0)
        t = msg.time_boot_ms / 1e3 / (1 + sc.timing.fc_clock_drift_ppm * 1e-6) - sc.timing.fc_booted_before_s
        k = _truth_index(truth, t)
        # time_boot_ms truncates to 1 ms: allow the height change over 1 ms (< 3 mm at 2 m/s climb).
        assert baro_height_m(ev.pressure_pa) - h0 == pytest.approx(-truth.p_n[k, 2] - 0.10, abs=0.01)


def test_marvelmind_ranges_and_fixes_equal_truth(ideal_flight):
    sc, truth, _, _, _ = ideal_flight
    dec, mm_stats, _ = _decode(ideal_flight[3])
    inst = sc.installation
    addresses, beacons = sc.beacons_ned()
    lever = np.array(inst.antenna_body_m)
    mm_ms_per_s = 1000.0 * (1 + sc.timing.marvelmind_clock_drift_ppm * 1e-6)
    frames = [f for _, f in dec["mm"]]
    assert mm_stats.crc_errors == 0 and mm_stats.skipped_bytes == 0
    assert any(isinstance(f, BeaconPositions) for f in frames)
    checked = 0
    for f in frames:
        if isinstance(f, BeaconPositions):
            for addr, p_m in f.positions_m.items():
                p_n = map_to_ned(p_m, inst.map_yaw_deg, inst.origin_ned())
                np.testing.assert_allclose(p_n, beacons[addresses.index(addr)], atol=1e-3)
            continue
        t = f.timestamp / mm_ms_per_s - sc.timing.marvelmind_booted_before_s
        k = _truth_index(truth, t)
        antenna = truth.p_n[k] + dcm_from_quat(truth.q_nb[k]) @ lever
        if isinstance(f, RawDistances):
            for addr, dist in f.ranges:
                true = np.linalg.norm(antenna - beacons[addresses.index(addr)])
                assert dist == pytest.approx(true, abs=0.0006)
                checked += 1
        elif isinstance(f, HedgePosition):
            assert f.valid
            np.testing.assert_allclose(map_to_ned(f.p_m, inst.map_yaw_deg, inst.origin_ned()), antenna, atol=0.0011)
    assert checked > 1000


def test_flow_speed_equals_air_speed_along_the_tube(ideal_flight):
    sc, truth, data, _, _ = ideal_flight
    dec, _, sfm_stats = _decode(ideal_flight[3])
    assert sfm_stats.crc_errors == 0 and sfm_stats.invalid_reads == 1  # the first read after start
    v_air = truth.v_air_b()
    k = _truth_index(truth, data.flow_t)
    speeds = np.array([ev.flow_slm for ev in dec["sfm"]]) * sc.installation.mps_per_slm
    assert len(speeds) == len(k)
    quantum = 4.0 / 140.0 * sc.installation.mps_per_slm  # bits 1:0 are always zero
    np.testing.assert_allclose(speeds, v_air[k, 0], atol=0.5 * quantum + 1e-9)
    assert raw_to_slm(32000) == 0.0


def test_streams_have_realistic_timing(ideal_flight):
    sc, truth, _, records, stats = ideal_flight
    t = np.array([r[0] for r in records])
    assert np.all(np.diff(t) >= 0)
    assert t[0] >= sc.timing.start_unix_s * 1e6
    dec, _, _ = _decode(records)
    # FC messages arrive after their sample instant by the link latency (1.5-4 ms + byte time).
    drift = 1.0 + sc.timing.fc_clock_drift_ppm * 1e-6
    lag = [t_usec / 1e6 - sc.timing.start_unix_s - (m.time_usec / 1e6 / drift - sc.timing.fc_booted_before_s)
           for t_usec, m in dec["RAW_IMU"]]
    assert min(lag) > 1.4e-3 and max(lag) < 8e-3
    # TIMESYNC: one request per second, each answered.
    reqs = [m for _, m in dec["TIMESYNC"] if m.tc1 == 0]
    replies = [m for _, m in dec["TIMESYNC"] if m.tc1 != 0]
    assert len(reqs) == len(replies) >= int(truth.t[-1]) - 1
    assert {m.ts1 for m in replies} == {m.ts1 for m in reqs}
    assert stats.counts["HEARTBEAT"] >= 2 * int(truth.t[-1]) - 2  # FC and companion


def test_default_models_and_faults_keep_every_frame_valid():
    """A faulted flight: garbage is the only thing the decoders skip; outages leave gaps; the FC reboots."""
    data = dict(SHORT)
    data["faults"] = {
        "ultrasonic_outages": [[6.0, 8.0]],
        "serial_garbage": [{"at_s": 5.0, "n_bytes": 50}],
        "fc_reboots": [{"at_s": 9.0, "gap_s": 2.0}],
        "flow_dead": [[10.0, 11.0]],
    }
    sc = scenario_from_dict(data)
    truth = simulate_truth(build_reference(sc.build_route(), 1.0 / sc.rates.grid_hz), Dynamics(), 9.81,
                           np.random.default_rng(2))
    ss = np.random.SeedSequence(9)
    sensors = sensor_suite.simulate_sensors(sc, truth, ss.spawn(1)[0])
    records, _ = build_records(sc, truth, sensors, ss.spawn(1)[0])
    dec, mm_stats, sfm_stats = _decode(records)
    assert mm_stats.crc_errors + mm_stats.length_errors + mm_stats.unknown_codes <= 3
    assert 0 < mm_stats.skipped_bytes <= 50 + 3 * 40  # the garbage (and frames it may have cut)
    assert sfm_stats.crc_errors == 0
    t0 = sc.timing.start_unix_s
    mm_times = np.array([t for t, f in dec["mm"] if isinstance(f, RawDistances)]) / 1e6 - t0
    assert not np.any((mm_times > 6.1) & (mm_times < 8.0))
    boots = [m.time_usec for _, m in dec["RAW_IMU"]]
    assert min(np.diff(boots)) < -1e6  # the boot clock restarted
    imu_times = np.array([t for t, _ in dec["RAW_IMU"]]) / 1e6 - t0
    assert not np.any((imu_times > 9.01) & (imu_times < 11.0))
