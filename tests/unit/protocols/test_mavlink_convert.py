"""MAVLink <-> event conversion against hand-computed values (units from the MAVLink XML).

Messages go through a real pack/parse round trip where the wire matters (int16 fields,
float32 fields, MAVLink 2 extension truncation).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.protocols import mavlink as mv


def wire(msg: mv.MavMessage) -> mv.MavMessage:
    """Pack with one MAVLink 2 object and parse with another: what a receiver sees."""
    (parsed,) = mv.new_mav(0, 0).parse_buffer(msg.pack(mv.new_mav(1, 1)))
    return parsed


# ------------------------------------------------------------------------------------------
# decoding


def test_raw_imu_units_and_frame() -> None:
    msg = wire(
        mavlink2.MAVLink_raw_imu_message(123_456_789, -1000, 500, -1000, 1000, -250, 3, 2500, -1200, 4000, 0, 3150)
    )
    imu, mag = mv.raw_imu_to_events(msg, t=10.5)
    assert imu.t == 10.5 and imu.t_source == pytest.approx(123.456789, abs=1e-9)
    np.testing.assert_allclose(imu.f_b, [-9.80665, 4.903325, -9.80665], rtol=0, atol=1e-12)
    np.testing.assert_allclose(imu.omega_b, [1.0, -0.25, 0.003], rtol=0, atol=1e-12)
    assert imu.temperature_c == pytest.approx(31.5)
    assert mag is not None and mag.t == 10.5 and mag.t_source == imu.t_source
    np.testing.assert_allclose(mag.m_b, [250.0, -120.0, 400.0], rtol=0, atol=1e-12)  # 1 mG = 0.1 µT


def test_raw_imu_without_temperature_or_compass() -> None:
    # 0 cdegC means "no temperature" in the MAVLink definition; all-zero field means no compass
    imu, mag = mv.raw_imu_to_events(wire(mavlink2.MAVLink_raw_imu_message(1, 0, 0, -1000, 0, 0, 0, 0, 0, 0)), 0.0)
    assert imu.temperature_c is None and mag is None


@pytest.mark.parametrize("cls", ["scaled_imu", "scaled_imu2", "scaled_imu3"])
def test_scaled_imu(cls: str) -> None:
    msg = wire(getattr(mavlink2, f"MAVLink_{cls}_message")(5_000, 0, 0, -1000, 0, 0, -100, 10, 20, 30, -1050))
    imu, mag = mv.scaled_imu_to_events(msg, 1.0)
    assert imu.t_source == 5.0
    np.testing.assert_allclose(imu.f_b, [0.0, 0.0, -9.80665], atol=1e-12)
    np.testing.assert_allclose(imu.omega_b, [0.0, 0.0, -0.1], atol=1e-12)
    assert imu.temperature_c == pytest.approx(-10.5)
    assert mag is not None
    np.testing.assert_allclose(mag.m_b, [1.0, 2.0, 3.0], atol=1e-12)


def test_highres_imu_honours_fields_updated() -> None:
    # ArduPilot: accel and gyro only (0x3F), magnetometer zeroed
    ap = wire(mavlink2.MAVLink_highres_imu_message(2_000_000, 0.5, -0.25, -9.75, 0.125, 0.0, -1.5,
                                                   0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x3F))
    result = mv.highres_imu_to_events(ap, 3.0)
    assert result is not None
    imu, mag = result
    assert mag is None and imu.temperature_c is None and imu.t_source == 2.0
    np.testing.assert_allclose(imu.f_b, [0.5, -0.25, -9.75])  # exact in float32
    np.testing.assert_allclose(imu.omega_b, [0.125, 0.0, -1.5])
    full = wire(mavlink2.MAVLink_highres_imu_message(0, 0.0, 0.0, -9.75, 0.0, 0.0, 0.0,
                                                     0.5, -0.25, 0.375, 1000.0, 0.0, 0.0, 36.5, 0x11FF))
    result = mv.highres_imu_to_events(full, 0.0)
    assert result is not None and result[1] is not None
    np.testing.assert_allclose(result[1].m_b, [50.0, -25.0, 37.5])  # 1 gauss = 100 µT
    assert result[0].temperature_c == 36.5
    no_gyro = wire(mavlink2.MAVLink_highres_imu_message(0, 0.0, 0.0, -9.75, 0.0, 0.0, 0.0,
                                                        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x07))
    assert mv.highres_imu_to_events(no_gyro, 0.0) is None
    nan = wire(mavlink2.MAVLink_highres_imu_message(0, math.nan, 0.0, -9.75, 0.0, 0.0, 0.0,
                                                    0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x3F))
    assert mv.highres_imu_to_events(nan, 0.0) is None


def test_scaled_pressure() -> None:
    baro = mv.scaled_pressure_to_event(wire(mavlink2.MAVLink_scaled_pressure_message(7_250, 1013.25, 0.0, 2150)), 2.0)
    assert baro is not None
    assert baro.pressure_pa == pytest.approx(101325.0, abs=1e-9)  # 1013.25 is exact in float32
    assert baro.temperature_c == pytest.approx(21.5) and baro.t_source == 7.25 and baro.t == 2.0
    for bad in (math.nan, math.inf, 0.0):
        assert mv.scaled_pressure_to_event(mavlink2.MAVLink_scaled_pressure_message(0, bad, 0.0, 0), 0.0) is None


def test_attitude() -> None:
    msg = wire(mavlink2.MAVLink_attitude_message(1_500, 0.25, -0.5, -math.pi, 0.125, 0.0, -2.0))
    att = mv.attitude_to_event(msg, 4.0)
    assert att is not None
    assert (att.roll, att.pitch, att.t_source, att.t) == (0.25, -0.5, 1.5, 4.0)
    assert att.yaw == pytest.approx(math.pi, abs=1e-6)  # float32(-pi) is just beyond -pi: wrapped into (-pi, pi]
    assert att.yaw > 0.0
    np.testing.assert_allclose(att.rates_b, [0.125, 0.0, -2.0])
    bad = mavlink2.MAVLink_attitude_message(0, 0.0, math.inf, 0.0, 0.0, 0.0, 0.0)
    assert mv.attitude_to_event(bad, 0.0) is None


def test_source_time() -> None:
    assert mv.source_time_s(mavlink2.MAVLink_raw_imu_message(2_500_000, 0, 0, 0, 0, 0, 0, 0, 0, 0)) == 2.5
    assert mv.source_time_s(mavlink2.MAVLink_attitude_message(750, 0, 0, 0, 0, 0, 0)) == 0.75
    # SYSTEM_TIME: the boot clock, not the UNIX time it also carries
    assert mv.source_time_s(mavlink2.MAVLink_system_time_message(1_700_000_000_000_000, 42_000)) == 42.0
    assert mv.source_time_s(mv.build_heartbeat_fc()) is None
    assert mv.source_time_s(mv.build_timesync(0, 5)) is None


# ------------------------------------------------------------------------------------------
# building


def test_build_raw_imu_rounding_and_saturation() -> None:
    msg = wire(mv.build_raw_imu(9_000_000, [1.0, -0.0004, 40.0], [-9.80665, 0.0068, 400.0],
                                [25.0, -0.06, 5000.0], 25.004))
    assert msg.time_usec == 9_000_000
    assert (msg.xacc, msg.yacc, msg.zacc) == (-1000, 1, 32767)  # 0.0068 m/s^2 = 0.69 mG -> 1; 40.8 g saturates
    assert (msg.xgyro, msg.ygyro, msg.zgyro) == (1000, 0, 32767)  # 40 rad/s saturates
    assert (msg.xmag, msg.ymag, msg.zmag) == (250, -1, 32767)  # 25 µT = 250 mG; 5000 µT saturates
    assert msg.temperature == 2500
    low = wire(mv.build_raw_imu(0, [-40.0, 0.0, 0.0], [-400.0, 0.0, 0.0], [-5000.0, 0.0, 0.0], None))
    assert (low.xgyro, low.xacc, low.xmag) == (-32768, -32768, -32768)  # int16 minimum
    assert low.temperature == 0  # "no temperature"
    assert mv.build_raw_imu(0, [0, 0, 0], [0, 0, 0], [0, 0, 0], 0.001).temperature == 1  # 0 C is sent as 1
    with pytest.raises(ValueError):
        mv.build_raw_imu(0, [math.nan, 0, 0], [0, 0, 0], [0, 0, 0], None)
    with pytest.raises(ValueError):
        mv.build_raw_imu(0, [0, 0], [0, 0, 0], [0, 0, 0], None)


def test_build_raw_imu_round_trips_within_half_a_unit() -> None:
    omega, f, m = np.array([0.1234, -0.5678, 0.9]), np.array([0.31, -0.22, -9.81]), np.array([21.37, -3.3, 44.44])
    imu, mag = mv.raw_imu_to_events(wire(mv.build_raw_imu(1, omega, f, m, 30.0)), 0.0)
    assert mag is not None
    assert np.all(np.abs(imu.omega_b - omega) <= 0.5e-3)
    assert np.all(np.abs(imu.f_b - f) <= 0.5 * 9.80665e-3)
    assert np.all(np.abs(mag.m_b - m) <= 0.05)


def test_build_scaled_pressure_and_attitude() -> None:
    msg = wire(mv.build_scaled_pressure(1234, 101325.0, 21.5))
    assert (msg.time_boot_ms, msg.press_abs, msg.press_diff, msg.temperature) == (1234, 1013.25, 0.0, 2150)
    att = wire(mv.build_attitude(99, 0.5, -0.25, 3 * math.pi / 2, [0.125, -0.5, 1.0]))
    assert (att.time_boot_ms, att.roll, att.pitch) == (99, 0.5, -0.25)
    assert att.yaw == pytest.approx(-math.pi / 2)
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == (0.125, -0.5, 1.0)


def test_heartbeats() -> None:
    fc = mv.build_heartbeat_fc(custom_mode=5, armed=True)
    assert (fc.type, fc.autopilot, fc.custom_mode) == (2, 3, 5)  # QUADROTOR, ARDUPILOTMEGA, LOITER
    assert fc.base_mode & 0x80 and fc.base_mode & 0x01 and fc.system_status == 4
    assert mv.build_heartbeat_fc().system_status == 3  # disarmed: STANDBY
    comp = wire(mv.build_heartbeat_companion())
    assert (comp.type, comp.autopilot, comp.system_status, comp.mavlink_version) == (18, 8, 4, 3)


def test_time_messages() -> None:
    st = wire(mv.build_system_time(1_700_000_000_123_456, 98_765))
    assert (st.time_unix_usec, st.time_boot_ms) == (1_700_000_000_123_456, 98_765)
    ts = wire(mv.build_timesync(0, -123_456_789_012))
    assert (ts.tc1, ts.ts1) == (0, -123_456_789_012)


def test_vision_position_covariance_layout() -> None:
    cov = np.array([[10.0 * i + j for j in range(6)] for i in range(6)])  # distinct entries, c[i, j] = 10 i + j
    msg = wire(mv.build_vision_position_estimate(5_000_000, [1.5, -2.25, -0.75], 0.1, -0.2, 3.0, cov, 257))
    # the row-major upper triangle written out by hand
    expected = [0, 1, 2, 3, 4, 5, 11, 12, 13, 14, 15, 22, 23, 24, 25, 33, 34, 35, 44, 45, 55]
    assert list(msg.covariance) == expected
    assert [msg.covariance[k] for k in (0, 6, 11, 15, 18, 20)] == [0, 11, 22, 33, 44, 55]  # protocols.md §4.1
    assert (msg.usec, msg.x, msg.y, msg.z) == (5_000_000, 1.5, -2.25, -0.75)
    assert msg.roll == pytest.approx(0.1) and msg.pitch == pytest.approx(-0.2) and msg.yaw == pytest.approx(3.0)
    assert msg.reset_counter == 1  # wraps modulo 256
    unknown = wire(mv.build_vision_position_estimate(0, [0, 0, 0], 0, 0, 0, None, 0))
    assert math.isnan(unknown.covariance[0])
    with pytest.raises(ValueError):
        mv.build_vision_position_estimate(0, [0, 0, 0], 0, 0, 0, np.eye(3), 0)


def test_vision_speed() -> None:
    cov = np.arange(9.0).reshape(3, 3)
    msg = wire(mv.build_vision_speed_estimate(7, [0.5, -1.0, 0.25], cov, 3))
    assert (msg.usec, msg.x, msg.y, msg.z, msg.reset_counter) == (7, 0.5, -1.0, 0.25, 3)
    assert list(msg.covariance) == [0, 1, 2, 3, 4, 5, 6, 7, 8]
    assert math.isnan(wire(mv.build_vision_speed_estimate(0, [0, 0, 0], None, 0)).covariance[0])


def test_set_gps_global_origin() -> None:
    msg = wire(mv.build_set_gps_global_origin(1, 51.0795, -114.1337, 1100.0, 12_345))
    assert (msg.target_system, msg.latitude, msg.longitude, msg.altitude, msg.time_usec) == (
        1, 510_795_000, -1_141_337_000, 1_100_000, 12_345)
    with pytest.raises(ValueError):
        mv.build_set_gps_global_origin(1, 91.0, 0.0, 0.0, 0)


def test_statustext_chunking() -> None:
    (short,) = mv.build_statustext(4, "EKF diverged")
    short = wire(short)
    assert (short.severity, short.text, short.id, short.chunk_seq) == (4, "EKF diverged", 0, 0)
    text = "".join(chr(ord("a") + i % 26) for i in range(120))
    parts = [wire(m) for m in mv.build_statustext(6, text, text_id=9)]
    assert [(p.id, p.chunk_seq, len(p.text)) for p in parts] == [(9, 0, 50), (9, 1, 50), (9, 2, 20)]
    assert "".join(p.text for p in parts) == text
    exact = [wire(m) for m in mv.build_statustext(6, "x" * 100, text_id=2)]
    # the receiver ends a text at the first chunk holding a NUL: an exact multiple needs an empty chunk
    assert [(p.chunk_seq, p.text) for p in exact] == [(0, "x" * 50), (1, "x" * 50), (2, "")]
    assert mv.build_statustext(6, "é")[0].text == "?"


def test_set_message_interval() -> None:
    msg = wire(mv.build_command_long_set_message_interval(1, 1, 27, 10_000))
    assert (msg.target_system, msg.target_component, msg.command, msg.confirmation) == (1, 1, 511, 0)
    assert (msg.param1, msg.param2) == (27.0, 10_000.0)
    assert (msg.param3, msg.param4, msg.param5, msg.param6, msg.param7) == (0.0,) * 5


def test_new_mav() -> None:
    mav = mv.new_mav(17, 197)
    assert (mav.srcSystem, mav.srcComponent, mav.robust_parsing, mav.file) == (17, 197, True, None)
    packet = mv.build_heartbeat_companion().pack(mav)
    assert packet[0] == 0xFD and (packet[5], packet[6]) == (17, 197)


def test_named_value_names_fit_the_field() -> None:
    mav = mv.new_mav(1, 197)
    packet = bytes(mv.build_named_value_float(2**32 + 5, "QL_TRUST", -1.0).pack(mav))
    (msg,) = mv.new_mav(0, 0).parse_buffer(packet)
    assert (msg.name, msg.value, msg.time_boot_ms) == ("QL_TRUST", -1.0, 5)
    with pytest.raises(ValueError, match=r"1\.\.10 characters"):
        mv.build_named_value_float(0, "QL_TOO_LONG", 0.0)
