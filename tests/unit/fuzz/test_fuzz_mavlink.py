"""Fuzz of the flight-controller message conversions (protocols.md section 3.1).

Messages arrive as MAVLink 2 packets whose payload bytes can be anything a sender puts there:
every bit pattern of the float fields (NaN, infinities, subnormals, +-3.4e38) and the whole range
of the integer fields. The packets are built here byte by byte (header, payload, X.25 CRC with
the message's CRC extra) and parsed by pymavlink, as the daemon and the replay do. Independent
truth: the payload unpacked here with struct, and the units of protocols.md 3.1 (mG, mrad/s,
mgauss, cdegC, hPa, gauss) written as numbers.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pymavlink.generator.mavcrc import x25crc

from quadlocd.core.events import AttitudeEvent, BaroEvent, ImuEvent, MagEvent
from quadlocd.protocols import mavlink as mv

FUZZ = settings.get_profile("quadlocd-fuzz")

G = 9.80665  # m/s^2 per g
MG, MRAD, MGAUSS_UT, GAUSS_UT, CDEG, HPA = G / 1000.0, 1e-3, 0.1, 100.0, 0.01, 100.0
ACCEL_GYRO_BITS, MAG_BITS, TEMPERATURE_BIT = 0x3F, 0x1C0, 0x1000  # HIGHRES_IMU_UPDATED_FLAGS


def packet(cls: Any, payload: bytes, seq: int = 0) -> bytes:
    """A MAVLink 2 packet of message class ``cls`` carrying ``payload`` (trailing zeros may be cut)."""
    header = bytes((0xFD, len(payload), 0, 0, seq, 1, 1)) + cls.id.to_bytes(3, "little")
    crc = x25crc(header[1:] + payload)
    crc.accumulate(bytes((cls.crc_extra,)))
    return header + payload + struct.pack("<H", crc.crc)


def decoded(cls: Any, payload: bytes) -> tuple[Any, tuple[Any, ...]]:
    """pymavlink's message for ``payload``, and the field values unpacked here (wire order)."""
    msg = mv.new_mav(255, 190).decode(bytearray(packet(cls, payload)))
    full = payload + bytes(cls.unpacker.size - len(payload))  # MAVLink 2 restores cut trailing zeros
    return msg, struct.unpack(cls.unpacker.format, full)


def payloads(cls: Any) -> st.SearchStrategy[bytes]:
    """Any payload up to the message's full length (extensions included), never empty."""
    return st.binary(min_size=1, max_size=cls.unpacker.size)


def close(got: np.ndarray, want: list[float]) -> bool:
    return bool(np.allclose(got, want, rtol=1e-15, atol=0.0))


def _check_int_imu(msg: Any, fields: dict[str, Any], t: float, convert: Callable[[Any, float], Any],
                   t_source: float) -> None:
    imu, mag = convert(msg, t)
    assert isinstance(imu, ImuEvent) and imu.t == t and imu.t_source == t_source
    assert close(imu.f_b, [fields[k] * MG for k in ("xacc", "yacc", "zacc")])
    assert close(imu.omega_b, [fields[k] * MRAD for k in ("xgyro", "ygyro", "zgyro")])
    temperature = fields.get("temperature", 0)
    assert imu.temperature_c == (None if temperature == 0 else temperature * CDEG)
    m = [fields[k] for k in ("xmag", "ymag", "zmag")]
    if m == [0, 0, 0]:
        assert mag is None
    else:
        assert isinstance(mag, MagEvent) and close(mag.m_b, [v * MGAUSS_UT for v in m])
    assert np.isfinite(imu.f_b).all() and np.isfinite(imu.omega_b).all()


@settings(FUZZ)
@given(payloads(mavlink2.MAVLink_raw_imu_message), st.floats(allow_nan=False))
def test_raw_imu(payload: bytes, t: float) -> None:
    cls = mavlink2.MAVLink_raw_imu_message
    msg, values = decoded(cls, payload)
    fields = dict(zip(cls.ordered_fieldnames, values, strict=True))
    _check_int_imu(msg, fields, t, mv.raw_imu_to_events, fields["time_usec"] * 1e-6)
    assert mv.source_time_s(msg) == fields["time_usec"] * 1e-6


@settings(FUZZ)
@given(st.sampled_from([mavlink2.MAVLink_scaled_imu_message, mavlink2.MAVLink_scaled_imu2_message,
                        mavlink2.MAVLink_scaled_imu3_message]).flatmap(lambda c: st.tuples(st.just(c), payloads(c))),
       st.floats(allow_nan=False))
def test_scaled_imu(cls_payload: tuple[Any, bytes], t: float) -> None:
    cls, payload = cls_payload
    msg, values = decoded(cls, payload)
    fields = dict(zip(cls.ordered_fieldnames, values, strict=True))
    _check_int_imu(msg, fields, t, mv.scaled_imu_to_events, fields["time_boot_ms"] * 1e-3)
    assert mv.source_time_s(msg) == fields["time_boot_ms"] * 1e-3


@settings(FUZZ)
@given(payloads(mavlink2.MAVLink_highres_imu_message), st.integers(0, 0xFFFF), st.floats(allow_nan=False))
def test_highres_imu(payload: bytes, flags: int, t: float) -> None:
    cls = mavlink2.MAVLink_highres_imu_message
    # fields_updated drawn apart from the rest, so that both outcomes are common
    i = struct.calcsize(cls.unpacker.format[:-2])  # offset of fields_updated (uint16 before id)
    payload = (payload + bytes(cls.unpacker.size))[:i] + struct.pack("<H", flags) + payload[i + 2 : i + 3]
    msg, values = decoded(cls, payload)
    f = dict(zip(cls.ordered_fieldnames, values, strict=True))
    out = mv.highres_imu_to_events(msg, t)
    accel_gyro = [f[k] for k in ("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro")]
    if flags & ACCEL_GYRO_BITS != ACCEL_GYRO_BITS or not all(map(math.isfinite, accel_gyro)):
        assert out is None
        return
    assert out is not None
    imu, mag = out
    assert close(imu.f_b, accel_gyro[:3]) and close(imu.omega_b, accel_gyro[3:])
    assert imu.t_source == f["time_usec"] * 1e-6
    finite_temperature = flags & TEMPERATURE_BIT and math.isfinite(f["temperature"])
    assert imu.temperature_c == (f["temperature"] if finite_temperature else None)
    m = [f[k] for k in ("xmag", "ymag", "zmag")]
    if flags & MAG_BITS == MAG_BITS and all(map(math.isfinite, m)):
        assert isinstance(mag, MagEvent) and close(mag.m_b, [v * GAUSS_UT for v in m])
    else:
        assert mag is None


@settings(FUZZ)
@given(st.sampled_from([mavlink2.MAVLink_scaled_pressure_message, mavlink2.MAVLink_scaled_pressure2_message,
                        mavlink2.MAVLink_scaled_pressure3_message]).flatmap(
                            lambda c: st.tuples(st.just(c), payloads(c))),
       st.floats(allow_nan=False))
def test_scaled_pressure(cls_payload: tuple[Any, bytes], t: float) -> None:
    cls, payload = cls_payload
    msg, values = decoded(cls, payload)
    f = dict(zip(cls.ordered_fieldnames, values, strict=True))
    event = mv.scaled_pressure_to_event(msg, t)
    if not (math.isfinite(f["press_abs"]) and f["press_abs"] > 0):
        assert event is None
        return
    assert isinstance(event, BaroEvent) and event.t == t
    assert event.pressure_pa == f["press_abs"] * HPA and math.isfinite(event.pressure_pa)
    assert event.temperature_c == f["temperature"] * CDEG
    assert event.t_source == f["time_boot_ms"] * 1e-3


@settings(FUZZ)
@given(payloads(mavlink2.MAVLink_attitude_message), st.floats(allow_nan=False))
def test_attitude(payload: bytes, t: float) -> None:
    cls = mavlink2.MAVLink_attitude_message
    msg, values = decoded(cls, payload)
    f = dict(zip(cls.ordered_fieldnames, values, strict=True))
    event = mv.attitude_to_event(msg, t)
    angles = [f[k] for k in ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")]
    if not all(map(math.isfinite, angles)):
        assert event is None
        return
    assert isinstance(event, AttitudeEvent) and (event.roll, event.pitch) == (f["roll"], f["pitch"])
    assert -math.pi < event.yaw <= math.pi
    # the same direction as sent, up to the reduction by the float nearest 2 pi (off by 2.4e-16 per turn)
    tolerance = 1e-12 + 1e-15 * abs(f["yaw"])
    assert math.isclose(math.cos(event.yaw), math.cos(f["yaw"]), abs_tol=tolerance)
    assert math.isclose(math.sin(event.yaw), math.sin(f["yaw"]), abs_tol=tolerance)
    assert close(event.rates_b, angles[3:])
    assert event.t_source == f["time_boot_ms"] * 1e-3


# Messages built in memory (the simulator, tests) can hold any float, beyond float32's range too.
floats64 = st.floats(allow_nan=True, allow_infinity=True)


@settings(FUZZ)
@given(st.lists(floats64, min_size=6, max_size=6), st.integers(0, 2**32 - 1), floats64, st.integers(0, 0xFFFF),
       st.integers(-(2**15), 2**15 - 1))
def test_float_messages_built_in_memory_never_raise(
    v: list[float], boot_ms: int, press: float, flags: int, temperature: int,
) -> None:
    assert mv.attitude_to_event(mavlink2.MAVLink_attitude_message(boot_ms, *v), 0.0) is None or all(
        map(math.isfinite, v))
    baro = mv.scaled_pressure_to_event(mavlink2.MAVLink_scaled_pressure_message(boot_ms, press, 0.0, temperature),
                                       0.0)
    assert baro is None or (math.isfinite(press) and press > 0)
    highres = mavlink2.MAVLink_highres_imu_message(boot_ms * 1000, *v, *v[:3], press, press, press, press, flags, 0)
    out = mv.highres_imu_to_events(highres, 0.0)
    assert out is None or all(map(math.isfinite, v))
