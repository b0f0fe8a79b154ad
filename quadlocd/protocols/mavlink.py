"""MAVLink messages <-> core events: the one place where MAVLink units and frames are converted.

Decoders turn flight-controller messages into :mod:`quadlocd.core.events`; the caller supplies
``t``, the event's instant on the estimation time base (the clock mapping is the caller's, fed
with :func:`source_time_s`). They return None for a message whose fields are not finite (the
caller counts those). Builders are the inverse, from SI values, for the simulator and the
daemon; they return pymavlink message objects, which the caller packs with its own
:func:`new_mav` object (its system/component ids and sequence numbers).

Wire units (protocols.md section 3.1): RAW_IMU / SCALED_IMU* carry int16 mG, mrad/s, mgauss and
cdegC; HIGHRES_IMU floats in m/s^2, rad/s, gauss, degC; SCALED_PRESSURE* float hPa and int16
cdegC. ArduPilot sends IMU vectors already rotated into the body frame, FRD.
"""

from __future__ import annotations

import math
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.core.events import (
    AttitudeEvent,
    BaroEvent,
    ImuEvent,
    LandedState,
    MagEvent,
    Vec,
    VehicleStateEvent,
)
from quadlocd.core.units import CDEG_TO_DEG, HPA_TO_PA, MG_TO_MPS2, MGAUSS_TO_UT, MRAD_TO_RAD, wrap_pi

MavMessage: TypeAlias = Any
"""A pymavlink ``MAVLink_message`` (pymavlink ships no type information)."""

MAVLink: TypeAlias = Any
"""A pymavlink ardupilotmega v2 ``MAVLink`` codec object."""

GAUSS_TO_UT = 100.0
"""One gauss in microtesla (HIGHRES_IMU magnetometer)."""

INT16_MIN = -32768
INT16_MAX = 32767

STATUSTEXT_CHUNK = 50
"""Characters per STATUSTEXT message (``char text[50]``)."""

_HIGHRES_IMU_ACCEL_GYRO = 0x3F  # XACC..ZGYRO bits of HIGHRES_IMU_UPDATED_FLAGS
_HIGHRES_IMU_MAG = (
    mavlink2.HIGHRES_IMU_UPDATED_XMAG | mavlink2.HIGHRES_IMU_UPDATED_YMAG | mavlink2.HIGHRES_IMU_UPDATED_ZMAG
)


def new_mav(system_id: int, component_id: int) -> MAVLink:
    """A MAVLink 2 ardupilotmega codec with no file, robust parsing on, for packing and parsing."""
    mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    return mav


# --------------------------------------------------------------------------------------------
# Decoding: flight-controller messages -> events


def source_time_s(msg: MavMessage) -> float | None:
    """The message's own timestamp in seconds on the sender's clock, or None if it has none.

    ``time_usec`` (µs) where the message has it (RAW_IMU, HIGHRES_IMU, GPS_RAW_INT, ...), else
    ``time_boot_ms`` (ms; SCALED_IMU*, SCALED_PRESSURE*, ATTITUDE, SYSTEM_TIME, ...). For
    ArduPilot both are the flight controller's boot clock.
    """
    kind = _TIME_FIELD.get(type(msg))
    if kind is None:
        fields = msg.get_fieldnames()
        kind = _TIME_FIELD[type(msg)] = (
            "time_usec" if "time_usec" in fields else "time_boot_ms" if "time_boot_ms" in fields else "")
    if kind == "time_usec":
        return float(msg.time_usec) * 1e-6
    if kind == "time_boot_ms":
        return float(msg.time_boot_ms) * 1e-3
    return None


_TIME_FIELD: dict[type, str] = {}
"""Message class -> the field :func:`source_time_s` reads ("" for none), learned on first sight."""


def _vec(x: float, y: float, z: float, scale: float) -> Vec:
    return np.array([x * scale, y * scale, z * scale], dtype=np.float64)


def _int_imu_events(msg: MavMessage, t: float, t_source: float,
                    with_mag: bool = True) -> tuple[ImuEvent, MagEvent | None]:
    """Events of the int16 IMU messages (mG, mrad/s, mgauss, cdegC; 0 cdegC = no temperature); no MagEvent
    unless ``with_mag``."""
    temperature_c = None if msg.temperature == 0 else msg.temperature * CDEG_TO_DEG
    imu = ImuEvent(
        t=t,
        omega_b=_vec(msg.xgyro, msg.ygyro, msg.zgyro, MRAD_TO_RAD),
        f_b=_vec(msg.xacc, msg.yacc, msg.zacc, MG_TO_MPS2),
        t_source=t_source,
        temperature_c=temperature_c,
    )
    if not with_mag or (msg.xmag == 0 and msg.ymag == 0 and msg.zmag == 0):
        return imu, None  # ArduPilot sends zeros when it has no compass
    return imu, MagEvent(t=t, m_b=_vec(msg.xmag, msg.ymag, msg.zmag, MGAUSS_TO_UT), t_source=t_source)


def raw_imu_to_events(msg: MavMessage, t: float, with_mag: bool = True) -> tuple[ImuEvent, MagEvent | None]:
    """RAW_IMU -> (ImuEvent, MagEvent), FRD; ``t_source`` = time_usec / 1e6 (FC boot clock).

    The MagEvent is None when all three magnetometer fields are 0 (no compass), or when not
    ``with_mag``. The integer fields cannot be NaN, so there is no None result.
    """
    return _int_imu_events(msg, t, float(msg.time_usec) * 1e-6, with_mag)


def scaled_imu_to_events(msg: MavMessage, t: float, with_mag: bool = True) -> tuple[ImuEvent, MagEvent | None]:
    """SCALED_IMU / SCALED_IMU2 / SCALED_IMU3 -> events as :func:`raw_imu_to_events`.

    ``t_source`` = time_boot_ms / 1e3 (FC boot clock).
    """
    return _int_imu_events(msg, t, float(msg.time_boot_ms) * 1e-3, with_mag)


def highres_imu_to_events(msg: MavMessage, t: float) -> tuple[ImuEvent, MagEvent | None] | None:
    """HIGHRES_IMU (SI floats, gauss) -> events, honouring ``fields_updated``.

    None unless all accelerometer and gyro bits are set and those fields are finite. The
    MagEvent is present only when the three magnetometer bits are set (ArduPilot zeroes the
    magnetometer and clears its bits); the temperature only when its bit is set.
    ``t_source`` = time_usec / 1e6.
    """
    updated = int(msg.fields_updated)
    if updated & _HIGHRES_IMU_ACCEL_GYRO != _HIGHRES_IMU_ACCEL_GYRO:
        return None
    accel_gyro = (msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro)
    if not all(math.isfinite(v) for v in accel_gyro):
        return None
    t_source = float(msg.time_usec) * 1e-6
    temperature_c = None
    if updated & mavlink2.HIGHRES_IMU_UPDATED_TEMPERATURE and math.isfinite(msg.temperature):
        temperature_c = float(msg.temperature)
    imu = ImuEvent(
        t=t,
        omega_b=_vec(msg.xgyro, msg.ygyro, msg.zgyro, 1.0),
        f_b=_vec(msg.xacc, msg.yacc, msg.zacc, 1.0),
        t_source=t_source,
        temperature_c=temperature_c,
    )
    mag = None
    if updated & _HIGHRES_IMU_MAG == _HIGHRES_IMU_MAG and all(
        math.isfinite(v) for v in (msg.xmag, msg.ymag, msg.zmag)
    ):
        mag = MagEvent(t=t, m_b=_vec(msg.xmag, msg.ymag, msg.zmag, GAUSS_TO_UT), t_source=t_source)
    return imu, mag


def scaled_pressure_to_event(msg: MavMessage, t: float) -> BaroEvent | None:
    """SCALED_PRESSURE / 2 / 3 -> BaroEvent (press_abs hPa -> Pa, temperature cdegC -> degC).

    None if the pressure is not finite or not positive. ``t_source`` = time_boot_ms / 1e3.
    """
    if not math.isfinite(msg.press_abs) or msg.press_abs <= 0.0:
        return None
    return BaroEvent(
        t=t,
        pressure_pa=float(msg.press_abs) * HPA_TO_PA,
        temperature_c=msg.temperature * CDEG_TO_DEG,
        t_source=float(msg.time_boot_ms) * 1e-3,
    )


def attitude_to_event(msg: MavMessage, t: float) -> AttitudeEvent | None:
    """ATTITUDE -> AttitudeEvent (ZYX Euler rad, yaw wrapped to (-pi, pi]; body rates rad/s, FRD).

    None if any field is not finite. ``t_source`` = time_boot_ms / 1e3.
    """
    values = (msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
    if not all(math.isfinite(v) for v in values):
        return None
    return AttitudeEvent(
        t=t,
        roll=float(msg.roll),
        pitch=float(msg.pitch),
        yaw=wrap_pi(float(msg.yaw)),
        rates_b=_vec(msg.rollspeed, msg.pitchspeed, msg.yawspeed, 1.0),
        t_source=float(msg.time_boot_ms) * 1e-3,
    )


def heartbeat_to_event(msg: MavMessage, t: float) -> VehicleStateEvent | None:
    """An autopilot's HEARTBEAT -> its armed state (MAV_MODE_FLAG_SAFETY_ARMED); None for a HEARTBEAT of
    something that is no autopilot (MAV_AUTOPILOT_INVALID: a companion, a ground station, a gimbal)."""
    if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
        return None
    return VehicleStateEvent(t, armed=bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED))


def extended_sys_state_to_event(msg: MavMessage, t: float) -> VehicleStateEvent:
    """EXTENDED_SYS_STATE -> the land detector's state (an unknown value counts as UNDEFINED)."""
    state = int(msg.landed_state)
    return VehicleStateEvent(t, landed=LandedState(state) if state in LandedState._value2member_map_
                             else LandedState.UNDEFINED)


# --------------------------------------------------------------------------------------------
# Building: SI values -> messages


def _int16(value: float, what: str) -> int:
    """Round to the nearest integer and saturate to the int16 range, as a real sensor link does."""
    if not math.isfinite(value):
        raise ValueError(f"{what} is not finite: {value!r}")
    return max(INT16_MIN, min(INT16_MAX, round(value)))


def _vec3(v: ArrayLike, what: str) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{what} must have shape (3,), got {a.shape}")
    return float(a[0]), float(a[1]), float(a[2])


def build_raw_imu(
    time_usec: int, omega_b: ArrayLike, f_b: ArrayLike, m_b_ut: ArrayLike, temperature_c: float | None
) -> MavMessage:
    """RAW_IMU from SI values (FRD): rad/s -> mrad/s, m/s^2 -> mG, uT -> mgauss, degC -> cdegC.

    Each field is rounded to the nearest unit and saturated to int16 (±32.7 g, ±32.7 rad/s).
    ``time_usec`` is the FC boot clock in µs. A temperature of None is sent as 0 ("none"),
    and one that rounds to 0 cdegC as 1, as the MAVLink definition requires.
    """
    wx, wy, wz = _vec3(omega_b, "omega_b")
    fx, fy, fz = _vec3(f_b, "f_b")
    mx, my, mz = _vec3(m_b_ut, "m_b_ut")
    temperature = 0 if temperature_c is None else _int16(temperature_c / CDEG_TO_DEG, "temperature_c") or 1
    return mavlink2.MAVLink_raw_imu_message(
        time_usec,
        _int16(fx / MG_TO_MPS2, "f_b"), _int16(fy / MG_TO_MPS2, "f_b"), _int16(fz / MG_TO_MPS2, "f_b"),
        _int16(wx / MRAD_TO_RAD, "omega_b"), _int16(wy / MRAD_TO_RAD, "omega_b"),
        _int16(wz / MRAD_TO_RAD, "omega_b"),
        _int16(mx / MGAUSS_TO_UT, "m_b_ut"), _int16(my / MGAUSS_TO_UT, "m_b_ut"),
        _int16(mz / MGAUSS_TO_UT, "m_b_ut"),
        0,
        temperature,
    )


def build_scaled_pressure(time_boot_ms: int, pressure_pa: float, temperature_c: float) -> MavMessage:
    """SCALED_PRESSURE from Pa and degC (press_abs in hPa, temperature in int16 cdegC)."""
    if not math.isfinite(pressure_pa):
        raise ValueError(f"pressure_pa is not finite: {pressure_pa!r}")
    return mavlink2.MAVLink_scaled_pressure_message(
        time_boot_ms, pressure_pa / HPA_TO_PA, 0.0, _int16(temperature_c / CDEG_TO_DEG, "temperature_c")
    )


def build_attitude(
    time_boot_ms: int, roll: float, pitch: float, yaw: float, rates_b: ArrayLike
) -> MavMessage:
    """ATTITUDE from ZYX Euler angles (rad; yaw sent wrapped to (-pi, pi]) and body rates (rad/s, FRD)."""
    p, q, r = _vec3(rates_b, "rates_b")
    return mavlink2.MAVLink_attitude_message(time_boot_ms, roll, pitch, wrap_pi(yaw), p, q, r)


def build_heartbeat_fc(custom_mode: int = 0, armed: bool = False) -> MavMessage:
    """HEARTBEAT of an ArduPilot quadrotor (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA).

    ``custom_mode`` is the Copter flight-mode number (0 = STABILIZE); armed sets
    MAV_MODE_FLAG_SAFETY_ARMED and MAV_STATE_ACTIVE, disarmed is MAV_STATE_STANDBY.
    """
    base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    return mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_QUADROTOR,
        mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode,
        custom_mode,
        mavlink2.MAV_STATE_ACTIVE if armed else mavlink2.MAV_STATE_STANDBY,
        3,
    )


def build_extended_sys_state(landed: LandedState) -> MavMessage:
    """EXTENDED_SYS_STATE of a multirotor (vtol_state MAV_VTOL_STATE_UNDEFINED) in ``landed`` state."""
    return mavlink2.MAVLink_extended_sys_state_message(mavlink2.MAV_VTOL_STATE_UNDEFINED, int(landed))


def build_heartbeat_companion() -> MavMessage:
    """HEARTBEAT of the companion (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, ACTIVE; §4.6)."""
    return mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
        mavlink2.MAV_STATE_ACTIVE, 3,
    )


def build_system_time(time_unix_usec: int, time_boot_ms: int) -> MavMessage:
    """SYSTEM_TIME: UNIX time in µs (0 = unknown) and the sender's boot clock in ms."""
    return mavlink2.MAVLink_system_time_message(time_unix_usec, time_boot_ms)


def build_timesync(tc1_ns: int, ts1_ns: int) -> MavMessage:
    """TIMESYNC (ns). A request has tc1 = 0 and ts1 = our time; a reply tc1 = our time, ts1 echoed."""
    return mavlink2.MAVLink_timesync_message(tc1_ns, ts1_ns)


def _upper_triangle_6x6(cov6x6: ArrayLike | None) -> list[float]:
    """Row-major upper triangle of a 6x6 covariance (21 floats); None -> NaN first ("unknown")."""
    if cov6x6 is None:
        return [math.nan] + [0.0] * 20
    c = np.asarray(cov6x6, dtype=np.float64)
    if c.shape != (6, 6):
        raise ValueError(f"pose covariance must have shape (6, 6), got {c.shape}")
    return [float(c[i, j]) for i in range(6) for j in range(i, 6)]


def build_vision_position_estimate(
    usec: int,
    p_n: ArrayLike,
    roll: float,
    pitch: float,
    yaw: float,
    cov6x6: ArrayLike | None,
    reset_counter: int,
) -> MavMessage:
    """VISION_POSITION_ESTIMATE: NED position (m) from the EKF origin and ZYX Euler angles (rad).

    ``cov6x6`` over (north, east, down, roll, pitch, yaw) in m^2, rad^2 is sent as its row-major
    upper triangle (diagonal at indices 0, 6, 11, 15, 18, 20; protocols.md §4.1); None sends
    NaN in index 0 ("unknown"). ``reset_counter`` wraps modulo 256.
    """
    north, east, down = _vec3(p_n, "p_n")
    return mavlink2.MAVLink_vision_position_estimate_message(
        usec, north, east, down, roll, pitch, yaw, _upper_triangle_6x6(cov6x6), reset_counter % 256
    )


def build_vision_speed_estimate(
    usec: int, v_n: ArrayLike, cov3x3: ArrayLike | None, reset_counter: int
) -> MavMessage:
    """VISION_SPEED_ESTIMATE: NED velocity (m/s), full 3x3 covariance (m^2/s^2) row-major.

    None sends NaN in index 0 ("unknown"). ``reset_counter`` wraps modulo 256.
    """
    vn, ve, vd = _vec3(v_n, "v_n")
    if cov3x3 is None:
        cov = [math.nan] + [0.0] * 8
    else:
        c = np.asarray(cov3x3, dtype=np.float64)
        if c.shape != (3, 3):
            raise ValueError(f"velocity covariance must have shape (3, 3), got {c.shape}")
        cov = [float(x) for x in c.reshape(9)]
    return mavlink2.MAVLink_vision_speed_estimate_message(usec, vn, ve, vd, cov, reset_counter % 256)


def build_set_gps_global_origin(
    target_system: int, lat_deg: float, lon_deg: float, alt_m: float, time_usec: int
) -> MavMessage:
    """SET_GPS_GLOBAL_ORIGIN: latitude/longitude in degE7, altitude (MSL) in mm, rounded."""
    if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0 and math.isfinite(alt_m)):
        raise ValueError(f"invalid origin: lat {lat_deg!r} deg, lon {lon_deg!r} deg, alt {alt_m!r} m")
    return mavlink2.MAVLink_set_gps_global_origin_message(
        target_system, round(lat_deg * 1e7), round(lon_deg * 1e7), round(alt_m * 1000.0), time_usec
    )


def build_statustext(severity: int, text: str, text_id: int = 1) -> list[MavMessage]:
    """STATUSTEXT messages for ``text`` (ASCII; other characters become '?').

    Up to 50 characters: one message with id 0 ("the only chunk"). Longer: 50-character chunks
    sharing id ``text_id`` (1..65535; vary it between long texts) with chunk_seq 0, 1, ...;
    the last chunk is shorter than 50 so that it carries the NUL that ends the text, adding an
    empty chunk when the length is an exact multiple of 50. At most 256 chunks.
    """
    raw = text.encode("ascii", errors="replace")
    if len(raw) <= STATUSTEXT_CHUNK:
        return [mavlink2.MAVLink_statustext_message(severity, raw, 0, 0)]
    if not 1 <= text_id <= 0xFFFF:
        raise ValueError(f"text_id must be in 1..65535, got {text_id}")
    chunks = [raw[i : i + STATUSTEXT_CHUNK] for i in range(0, len(raw), STATUSTEXT_CHUNK)]
    if len(chunks[-1]) == STATUSTEXT_CHUNK:
        chunks.append(b"")
    if len(chunks) > 256:
        raise ValueError(f"text too long for STATUSTEXT chunking: {len(raw)} characters")
    return [mavlink2.MAVLink_statustext_message(severity, c, text_id, seq) for seq, c in enumerate(chunks)]


def build_command_long_set_message_interval(
    target_system: int, target_component: int, msg_id: int, interval_us: float
) -> MavMessage:
    """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL: param1 = message id, param2 = interval in µs.

    -1 stops the message, 0 restores its default rate; param3..7 are 0 (ArduPilot refuses a
    non-zero param3).
    """
    return mavlink2.MAVLink_command_long_message(
        target_system, target_component, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
        float(msg_id), float(interval_us), 0.0, 0.0, 0.0, 0.0, 0.0,
    )



def build_command_long_request_message(target_system: int, target_component: int, msg_id: int) -> MavMessage:
    """COMMAND_LONG MAV_CMD_REQUEST_MESSAGE: param1 = the message id to send once (ArduPilot sends it on the
    link the command came in on; GPS_GLOBAL_ORIGIN only once an origin is set)."""
    return mavlink2.MAVLink_command_long_message(
        target_system, target_component, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
        float(msg_id), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
    )


def build_command_long_do_set_home(target_system: int, target_component: int, lat_deg: float, lon_deg: float,
                                   alt_m: float) -> MavMessage:
    """COMMAND_LONG MAV_CMD_DO_SET_HOME: param1 = 0 (use the given location), param5/6 latitude and
    longitude in degrees, param7 altitude (MSL) in metres."""
    return mavlink2.MAVLink_command_long_message(
        target_system, target_component, mavlink2.MAV_CMD_DO_SET_HOME, 0,
        0.0, 0.0, 0.0, 0.0, float(lat_deg), float(lon_deg), float(alt_m),
    )


NAMED_VALUE_NAME_LEN = 10
"""Characters of a NAMED_VALUE_FLOAT name (``char name[10]``)."""


def build_named_value_float(time_boot_ms: int, name: str, value: float) -> MavMessage:
    """NAMED_VALUE_FLOAT: ``name`` (ASCII, at most 10 characters), ``value``; ``time_boot_ms`` is the sender's
    boot clock, ms (wrapped to uint32; 0 when unknown)."""
    raw = name.encode("ascii")
    if not 0 < len(raw) <= NAMED_VALUE_NAME_LEN:
        raise ValueError(f"a NAMED_VALUE_FLOAT name has 1..{NAMED_VALUE_NAME_LEN} characters, got {name!r}")
    return mavlink2.MAVLink_named_value_float_message(time_boot_ms % 2**32, raw, float(value))
