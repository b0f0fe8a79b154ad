"""A fake ArduPilot on the bench (not flying): the flight controller ``quadlocd doctor`` is tested against.

Unlike :class:`~quadlocd.sim.fake_fc.FakeFlightController`, which streams a simulated flight at the
scenario's rates, this one streams what it is asked for: each of RAW_IMU, SCALED_PRESSURE, ATTITUDE,
SYSTEM_TIME, EXTENDED_SYS_STATE (on the ground), EKF_STATUS_REPORT and LOCAL_POSITION_NED at the
interval a SET_MESSAGE_INTERVAL set (none
before, as Copter with its SRn_* rates at 0), from a 400 Hz loop as ArduPilot's scheduler sends them, a
HEARTBEAT at 1 Hz. Over UDP on 127.0.0.1 to a ``udpin`` port, in real MAVLink 2 bytes. Like ArduPilot it:

- refuses (MAV_RESULT_DENIED) intervals shorter than 1.25 loop periods (``cap_message_interval``);
- answers TIMESYNC with its boot clock, MAV_CMD_REQUEST_MESSAGE for GPS_GLOBAL_ORIGIN once it has an
  origin, takes SET_GPS_GLOBAL_ORIGIN once per boot (and announces it);
- speaks the parameter protocol (:class:`~quadlocd.sim.fake_params.FakeParameters`);
- uses VISION_POSITION_ESTIMATE (from any sender) as external navigation when, as booted, AHRS_EKF_TYPE
  is 3, EK3_ENABLE 1, VISO_TYPE not 0, EK3_SRC1_POSXY 6, VISO_QUAL_MIN <= 0 and an origin is set: its
  EKF_STATUS_REPORT then has the absolute-position flags and LOCAL_POSITION_NED is the last estimate,
  and it says ``EKF3 IMU0 is using external nav data`` once; estimates are forwarded to the peer, as
  ArduPilot routes broadcast messages between its links.

Test knobs: ``stream_caps_hz`` (message name -> highest rate sent, an under-delivering FC),
``answer_timesync``, :meth:`BenchFlightController.reboot` (parameters kept in the EEPROM, intervals and
origin forgotten, the boot clock restarts).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Mapping
from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.core.events import LandedState
from quadlocd.protocols import mavlink
from quadlocd.sim.fake_params import FakeParameters

FC_SYSTEM_ID: Final = 1
FC_COMPONENT_ID: Final = mavlink2.MAV_COMP_ID_AUTOPILOT1
LOOP_HZ: Final = 400.0
"""The fake's scheduler rate (ArduCopter's SCHED_LOOP_RATE default), Hz."""
EXTNAV_TIMEOUT_S: Final = 0.3
"""External navigation unhealthy after this long without an estimate (AP_VISUALODOM_TIMEOUT_MS), s."""
USING_EXTNAV_TEXT: Final = "EKF3 IMU0 is using external nav data"
_USING_FLAGS: Final = (mavlink2.EKF_ATTITUDE | mavlink2.EKF_VELOCITY_HORIZ | mavlink2.EKF_POS_HORIZ_REL
                       | mavlink2.EKF_POS_HORIZ_ABS | mavlink2.EKF_POS_VERT_ABS | mavlink2.EKF_PRED_POS_HORIZ_REL
                       | mavlink2.EKF_PRED_POS_HORIZ_ABS)
_IDLE_FLAGS: Final = mavlink2.EKF_ATTITUDE | mavlink2.EKF_POS_VERT_ABS | mavlink2.EKF_CONST_POS_MODE
_HEARTBEAT_S: Final = 1.0


def extnav_configured(params: FakeParameters) -> bool:
    """Whether the parameters let the EKF fuse VISION_POSITION_ESTIMATE: AHRS_EKF_TYPE 3, EK3_ENABLE 1, VISO_TYPE not
    0 and EK3_SRC1_POSXY 6 as booted, VISO_QUAL_MIN <= 0 now (an estimate and an origin are needed as well)."""
    boot, now = params.boot, params.values
    return (boot.get("AHRS_EKF_TYPE") == 3 and boot.get("EK3_ENABLE") == 1 and boot.get("VISO_TYPE", 0) != 0
            and boot.get("EK3_SRC1_POSXY") == 6 and now.get("VISO_QUAL_MIN", 0) <= 0)


def ekf_status_report(using: bool) -> Any:
    """EKF_STATUS_REPORT of an EKF that fuses our estimates (absolute position), or of one that does not."""
    return mavlink2.MAVLink_ekf_status_report_message(_USING_FLAGS if using else _IDLE_FLAGS, 0.1, 0.1, 0.1, 0.1,
                                                      0.0, 0.0)


def local_position_ned(time_boot_ms: int, estimate: Any | None) -> Any:
    """LOCAL_POSITION_NED: the position of ``estimate`` (the last VISION_POSITION_ESTIMATE fused), else 0, 0, 0."""
    x, y, z = (estimate.x, estimate.y, estimate.z) if estimate is not None else (0.0, 0.0, 0.0)
    return mavlink2.MAVLink_local_position_ned_message(time_boot_ms, x, y, z, 0.0, 0.0, 0.0)


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, on_data: Callable[[bytes], None]) -> None:
        self.on_data = on_data

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.on_data(data)


class BenchFlightController:
    """See the module docstring. ``peer_port``: the doctor's (or daemon's) ``udpin`` port on 127.0.0.1."""

    def __init__(self, peer_port: int, params: FakeParameters | None = None, *,
                 stream_caps_hz: Mapping[str, float] | None = None, answer_timesync: bool = True) -> None:
        self.peer_port = peer_port
        self.params = params if params is not None else FakeParameters()
        self.stream_caps_hz = dict(stream_caps_hz or {})
        self.answer_timesync = answer_timesync
        self.origin: tuple[int, int, int] | None = None
        """(lat degE7, lon degE7, alt mm) of this boot."""
        self.intervals_s: dict[int, float] = {}
        """Message id -> interval set by SET_MESSAGE_INTERVAL, s."""
        self.sent: dict[str, int] = {}
        """Messages sent, by name."""
        self.vision: list[Any] = []
        """VISION_POSITION_ESTIMATEs received."""
        self.address: tuple[str, int] | None = None
        """Where the fake listens (127.0.0.1, port), once running."""
        self._mav = mavlink.new_mav(FC_SYSTEM_ID, FC_COMPONENT_ID)
        self._rx = mavlink.new_mav(0, 0)
        self._transport: asyncio.DatagramTransport | None = None
        self._boot_monotonic = time.monotonic()
        self._last_sent: dict[int, float] = {}
        self._last_vision: tuple[float, Any] | None = None  # (monotonic, message)
        self._said_using = False

    # -- state -----------------------------------------------------------------------------------

    def boot_s(self) -> float:
        """The boot clock, s."""
        return time.monotonic() - self._boot_monotonic

    def reboot(self) -> None:
        """Reboot: parameters from the EEPROM, no intervals, no origin, the boot clock from 0."""
        self.params.reboot()
        self.intervals_s.clear()
        self._last_sent.clear()
        self.origin = None
        self._last_vision = None
        self._said_using = False
        self._boot_monotonic = time.monotonic()

    def using_extnav(self) -> bool:
        """Whether the EKF fuses our estimates now (module docstring)."""
        recent = self._last_vision is not None and time.monotonic() - self._last_vision[0] < EXTNAV_TIMEOUT_S
        return extnav_configured(self.params) and recent and self.origin is not None

    # -- running ---------------------------------------------------------------------------------

    async def run(self) -> None:
        """Serve until cancelled."""
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self.received), local_addr=("127.0.0.1", 0))  # unconnected: hears every sender
        self._transport = transport
        self.address = transport.get_extra_info("sockname")
        next_heartbeat = 0.0
        try:
            while True:
                now = self.boot_s()
                if now >= next_heartbeat:
                    next_heartbeat = now + _HEARTBEAT_S
                    self._send(mavlink.build_heartbeat_fc())
                self._stream(now)
                await asyncio.sleep(1.0 / LOOP_HZ)
        finally:
            transport.close()
            self._transport = None

    def _stream(self, now: float) -> None:
        """Send each requested message that is due (and not above its cap)."""
        for msg_id, interval in list(self.intervals_s.items()):
            cls = mavlink2.mavlink_map[msg_id]
            cap = self.stream_caps_hz.get(cls.msgname)
            period = max(interval, 1.0 / cap) if cap else interval
            last = self._last_sent.get(msg_id)
            if last is None or now - last >= period - 0.5 / LOOP_HZ:
                self._last_sent[msg_id] = now if last is None or now - last > 2 * period else last + period
                self._send(self._message(msg_id, now))

    def _message(self, msg_id: int, now: float) -> Any:
        """The message ``msg_id`` of a vehicle standing still, level, heading north, at boot time ``now`` (s)."""
        ms = round(now * 1e3)
        if msg_id == mavlink2.MAVLINK_MSG_ID_RAW_IMU:
            return mavlink.build_raw_imu(round(now * 1e6), (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665), (20.0, 0.0, 45.0),
                                         25.0)
        if msg_id == mavlink2.MAVLINK_MSG_ID_SCALED_PRESSURE:
            return mavlink.build_scaled_pressure(ms, 101325.0, 25.0)
        if msg_id == mavlink2.MAVLINK_MSG_ID_ATTITUDE:
            return mavlink.build_attitude(ms, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0))
        if msg_id == mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME:
            return mavlink.build_system_time(0, ms)
        if msg_id == mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mavlink.build_extended_sys_state(LandedState.ON_GROUND)
        using = self.using_extnav()
        if msg_id == mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            return ekf_status_report(using)
        return local_position_ned(ms, self._last_vision[1] if using and self._last_vision is not None else None)

    def _send(self, msg: Any) -> None:
        self.sent[msg.get_type()] = self.sent.get(msg.get_type(), 0) + 1
        packet: bytes = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self._sendto(packet)

    def _sendto(self, packet: bytes) -> None:
        if self._transport is not None:
            with contextlib.suppress(OSError):  # the peer's port may be closed: UDP drops it
                self._transport.sendto(packet, ("127.0.0.1", self.peer_port))

    # -- receiving -------------------------------------------------------------------------------

    def received(self, data: bytes) -> None:
        """Datagrams from the peer (or anyone): parse and handle each message."""
        try:
            msgs = self._rx.parse_buffer(data) or []
        except mavlink2.MAVError:
            return
        for msg in msgs:
            if msg.get_type() != "BAD_DATA":
                self._handle(msg)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind.startswith("PARAM_"):
            for reply in self.params.handle(msg):
                self._send(reply)
        elif kind == "TIMESYNC" and msg.tc1 == 0 and self.answer_timesync:
            self._send(mavlink.build_timesync(round(self.boot_s() * 1e9), msg.ts1))
        elif kind == "COMMAND_LONG":
            self._command(msg)
        elif kind == "SET_GPS_GLOBAL_ORIGIN" and self.origin is None:
            self.origin = (msg.latitude, msg.longitude, msg.altitude)
            self._send_origin()
        elif kind == "VISION_POSITION_ESTIMATE":
            self.vision.append(msg)
            self._last_vision = (time.monotonic(), msg)
            self._sendto(bytes(msg.get_msgbuf()))  # routed to the other link as received
            if self.using_extnav() and not self._said_using:
                self._said_using = True
                self._send(mavlink.build_statustext(mavlink2.MAV_SEVERITY_INFO, USING_EXTNAV_TEXT)[0])

    def _command(self, msg: Any) -> None:
        result = mavlink2.MAV_RESULT_ACCEPTED
        if msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(msg.param1), float(msg.param2)
            if interval_us < 0:
                self.intervals_s.pop(msg_id, None)
            elif msg_id not in mavlink2.mavlink_map:
                result = mavlink2.MAV_RESULT_FAILED
            elif 0 < interval_us < 1.25e6 / LOOP_HZ:  # ArduPilot: faster than 0.8 x the loop rate
                result = mavlink2.MAV_RESULT_DENIED
            else:
                self.intervals_s[msg_id] = interval_us * 1e-6
                self._last_sent.pop(msg_id, None)
        elif msg.command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            if int(msg.param1) != mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
                result = mavlink2.MAV_RESULT_UNSUPPORTED
            elif self.origin is not None:
                self._send_origin()
        else:
            result = mavlink2.MAV_RESULT_UNSUPPORTED
        self._send(mavlink2.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                        msg.get_srcComponent()))

    def _send_origin(self) -> None:
        assert self.origin is not None
        self._send(mavlink2.MAVLink_gps_global_origin_message(*self.origin, round(time.time() * 1e6)))
