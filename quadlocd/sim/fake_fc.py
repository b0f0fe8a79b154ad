"""A fake ArduPilot flight controller on UDP 127.0.0.1, streaming a simulated flight live.

It sends what the simulated FC of :mod:`quadlocd.sim.recording` sends (RAW_IMU with the
compass, SCALED_PRESSURE, ATTITUDE, HEARTBEAT, SYSTEM_TIME), each at its simulated send time
on the harness clock (:class:`~quadlocd.io.clock.ScaledClock`: real time or sped up), stamped
on its own boot clock (offset, drift, the scenario's reboots, during which it is silent), to
the daemon's ``udpin`` port. Like ArduPilot it answers TIMESYNC requests with its boot clock,
acknowledges COMMAND_LONG (SET_MESSAGE_INTERVAL, DO_SET_HOME), takes SET_GPS_GLOBAL_ORIGIN
once per boot and confirms it with GPS_GLOBAL_ORIGIN, forgets both on a reboot, and with a
signing key signs what it sends and drops every unsigned or wrongly signed packet. With ``tcp`` it
serves TCP on 127.0.0.1 instead, as ArduCopter SITL does: it closes the connection and stops
listening when it reboots, and listens again on the same port when booted.

What the daemon sends is kept for checks (:attr:`FakeFlightController.vision`,
``speed``, ``statustext``, ``commands``, ``origins``) with the harness time of arrival; the
EKF's rule is applied too: a vision message less than 20 ms after the previous one is counted
in ``too_close`` (ArduPilot would drop it). ``link_loss`` windows (s from the flight start)
silence the link both ways.

It also speaks the parameter protocol (:attr:`FakeFlightController.params`, an ArduPilot-like table whose
saved values survive its reboots), and ``stream_caps_hz`` (message name -> highest rate) makes it
under-deliver a stream, as a link short of bandwidth does. EKF_STATUS_REPORT and LOCAL_POSITION_NED go out
at the interval a SET_MESSAGE_INTERVAL asked (until a reboot), as the bench FC sends them
(:mod:`quadlocd.sim.bench_fc`): the EKF uses our estimates when the parameters, as booted, say so, an origin
is set and an estimate came within 0.3 s; the NAMED_VALUE_FLOATs the daemon sends are kept in ``named_values``.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.io.clock import ScaledClock
from quadlocd.protocols import mavlink
from quadlocd.sim.bench_fc import EXTNAV_TIMEOUT_S, ekf_status_report, extnav_configured, local_position_ned
from quadlocd.sim.fake_params import FakeParameters
from quadlocd.sim.recording import (
    FC_ATTITUDE,
    FC_BARO,
    FC_COMPONENT_ID,
    FC_HEARTBEAT,
    FC_IMU,
    FC_LANDED,
    FC_SYSTEM_ID,
    FC_SYSTEM_TIME,
    FcClockModel,
    fc_message,
    fc_schedule,
)
from quadlocd.sim.simulate import Flight

_EKF_MESSAGES = frozenset({mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED})
"""Sent only at a requested interval (not part of the simulated flight's stream)."""
_KIND_NAMES = {FC_IMU: "RAW_IMU", FC_BARO: "SCALED_PRESSURE", FC_ATTITUDE: "ATTITUDE", FC_HEARTBEAT: "HEARTBEAT",
               FC_SYSTEM_TIME: "SYSTEM_TIME", FC_LANDED: "EXTENDED_SYS_STATE"}
MIN_VISION_INTERVAL_S = 0.020
"""ArduPilot's EKF drops external-navigation samples closer than this, s."""


@dataclass(frozen=True, slots=True)
class Received:
    """A message from the daemon and the harness time it arrived (UNIX s on the harness clock)."""

    t: float
    msg: Any


@dataclass
class FcLog:
    """Everything the fake FC received from the daemon, and its own counters."""

    vision: list[Received] = field(default_factory=list)
    speed: list[Received] = field(default_factory=list)
    statustext: list[Received] = field(default_factory=list)
    commands: list[Received] = field(default_factory=list)
    origins: list[Received] = field(default_factory=list)
    named_values: list[Received] = field(default_factory=list)
    heartbeats: int = 0
    timesync_answered: int = 0
    too_close: int = 0
    refused_unsigned: int = 0
    sent: Counter[str] = field(default_factory=Counter)
    reboots: int = 0


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: FakeFlightController) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.owner.received(data)


class FakeFlightController:
    """See the module docstring. ``t_end_s``: stop streaming at this flight time (s)."""

    def __init__(self, flight: Flight, daemon_port: int, *, t_end_s: float | None = None,
                 signing_key: bytes | None = None, link_loss: list[tuple[float, float]] | None = None,
                 drop_origin_replies: int = 0, tcp: bool = False, params: FakeParameters | None = None,
                 stream_caps_hz: dict[str, float] | None = None) -> None:
        self.flight = flight
        self.clock: ScaledClock | None = None
        self.daemon_port = daemon_port
        self.drop_origin_replies = drop_origin_replies
        """GPS_GLOBAL_ORIGIN replies to leave unsent (a datagram lost on the way), the first ones."""
        self.tcp = tcp
        """Serve TCP on 127.0.0.1:``daemon_port`` (as ArduCopter SITL does) instead of sending UDP to it."""
        self.t_end_s = float(flight.truth.t[-1]) if t_end_s is None else t_end_s
        self.link_loss = link_loss or []
        self.log = FcLog()
        self.origin: tuple[int, int, int] | None = None
        self.message_intervals: dict[int, float] = {}
        self.params = params if params is not None else FakeParameters()
        self.stream_caps_hz = stream_caps_hz or {}
        """Message name -> highest rate sent, Hz (the rest of that stream is dropped)."""
        self._start_unix = flight.scenario.timing.start_unix_s
        self._boot = FcClockModel(flight.scenario)
        self._reboots = sorted(r.at_s for r in flight.scenario.faults.fc_reboots)
        # The stream is packed ahead, replies when they are due: two packers, so that with signing each
        # has its own link id and increasing timestamps (a receiver checks them per link).
        self._mav = mavlink.new_mav(FC_SYSTEM_ID, FC_COMPONENT_ID)
        self._reply_mav = mavlink.new_mav(FC_SYSTEM_ID, FC_COMPONENT_ID)
        self._rx = mavlink.new_mav(0, 0)
        if signing_key is not None:
            for link_id, m in enumerate((self._mav, self._reply_mav, self._rx)):
                m.signing.secret_key = signing_key
                m.signing.link_id = link_id
                m.signing.timestamp = int((time.time() - 1420070400) * 1e5)  # 10 µs units since 2015 (wall clock)
                m.signing.sign_outgoing = m is not self._rx
        self._transport: asyncio.BaseTransport | None = None
        self._server: asyncio.Server | None = None
        self._reader_task: asyncio.Task[None] | None = None
        self._last_vision_t: float | None = None
        self._ekf_sent: dict[int, float] = {}  # message id -> flight time of its last send
        # The whole stream packed now, before the flight clock runs: packing takes a while (~30 µs a message),
        # and a stream that started after it would go out as one burst of everything due meanwhile, seconds
        # of messages at once, which no FC sends (it overflowed the daemon's receive buffer at the start).
        data = flight.sensors
        self._sends = [s for s in fc_schedule(flight.scenario, flight.truth, data) if s[0] < self.t_end_s]
        boot = self._boot.boot_time(np.array([s[0] for s in self._sends]))
        imu_boot = self._boot.boot_time(data.imu_t)
        mag_idx = np.searchsorted(data.mag_t, data.imu_t, side="right") - 1
        self._packets = [self._pack(fc_message(kind, i, float(boot[k]), data,
                                               float(imu_boot[i]) if kind == FC_IMU else 0.0,
                                               int(mag_idx[i]) if kind == FC_IMU else 0))
                         for k, (_, kind, i) in enumerate(self._sends)]
        self._names = [_KIND_NAMES[kind] for _, kind, _ in self._sends]

    def flight_time(self) -> float:
        """Seconds since the flight's start on the harness clock."""
        assert self.clock is not None, "the fake FC is not running"
        return self.clock() - self._start_unix

    def _silent(self, t: float) -> bool:
        """Link lost, or rebooting: nothing sent, nothing heard, at flight time ``t``."""
        return any(a <= t < b for a, b in self.link_loss) or any(
            r.at_s <= t < r.at_s + r.gap_s for r in self.flight.scenario.faults.fc_reboots)

    def boot_s(self, t: float) -> float:
        """The FC boot clock (s) at flight time ``t``."""
        return float(self._boot.boot_time(np.array([t]))[0])

    async def run(self, clock: ScaledClock) -> None:
        """Stream the flight on ``clock`` (which reads the flight's start at its first instant) until
        ``t_end_s`` (or cancelled)."""
        self.clock = clock
        self._start_unix = clock.start_unix_s
        loop = asyncio.get_running_loop()
        if self.tcp:
            await self._listen()
        else:
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(self), local_addr=("127.0.0.1", 0), remote_addr=("127.0.0.1", self.daemon_port))
        sends, packets, names = self._sends, self._packets, self._names
        next_reboot = 0
        last_sent: dict[str, float] = {}  # message name -> flight time of its last send
        back_at: float | None = None  # flight time a TCP FC listens again after its reboot
        k = 0
        try:
            while k < len(sends):
                now = self.flight_time()
                while next_reboot < len(self._reboots) and now >= self._reboots[next_reboot]:
                    reboot = self.flight.scenario.faults.fc_reboots[next_reboot]
                    next_reboot += 1
                    self.origin = None
                    self.message_intervals.clear()
                    self._ekf_sent.clear()
                    self.params.reboot()
                    self.log.reboots += 1
                    if self.tcp:  # SITL closes its sockets, and listens again once booted
                        self._close_tcp()
                        back_at = reboot.at_s + reboot.gap_s
                if back_at is not None and now >= back_at:
                    back_at = None
                    await self._listen()
                while k < len(sends) and sends[k][0] <= now:
                    if not self._silent(sends[k][0]) and self._within_cap(names[k], sends[k][0], last_sent):
                        self.log.sent[names[k]] += 1
                        self._sendto(packets[k])
                    k += 1
                if not self._silent(now):
                    self._send_ekf(now)
                if k < len(sends):
                    await asyncio.sleep(max(0.0, clock.wall_delay(sends[k][0] - self.flight_time())))
        finally:
            self._close_tcp()
            if self._transport is not None:
                self._transport.close()
                self._transport = None

    def using_extnav(self, t: float) -> bool:
        """Whether the EKF fuses our estimates at flight time ``t`` (module docstring)."""
        vision = self.log.vision
        recent = bool(vision) and t - (vision[-1].t - self._start_unix) < EXTNAV_TIMEOUT_S
        return recent and self.origin is not None and extnav_configured(self.params)

    def _send_ekf(self, t: float) -> None:
        """EKF_STATUS_REPORT and LOCAL_POSITION_NED at flight time ``t``, where requested and due."""
        for msg_id in _EKF_MESSAGES.intersection(self.message_intervals):
            interval = self.message_intervals[msg_id] * 1e-6
            last = self._ekf_sent.get(msg_id)
            if interval <= 0 or (last is not None and t - last < interval):
                continue
            self._ekf_sent[msg_id] = t if last is None or t - last > 2 * interval else last + interval
            using = self.using_extnav(t)
            if msg_id == mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
                self._send(ekf_status_report(using))
            else:
                self._send(local_position_ned(int(self.boot_s(t) * 1e3),
                                              self.log.vision[-1].msg if using else None))

    def _within_cap(self, name: str, t: float, last_sent: dict[str, float]) -> bool:
        """Whether a ``name`` message due at flight time ``t`` (s) stays within its cap (and count it sent)."""
        cap = self.stream_caps_hz.get(name)
        last = last_sent.get(name)
        if cap is not None and last is not None and t - last < 1.0 / cap:
            return False
        last_sent[name] = t
        return True

    async def _listen(self) -> None:
        """Serve the daemon's TCP connection on 127.0.0.1:``daemon_port`` (one client, as SITL's SERIALn)."""
        def connected(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            if self._transport is not None:  # one client at a time
                writer.close()
                return
            self._transport = writer.transport
            self._reader_task = asyncio.get_running_loop().create_task(self._read_tcp(reader, writer.transport))

        self._server = await asyncio.start_server(connected, "127.0.0.1", self.daemon_port, reuse_address=True)

    async def _read_tcp(self, reader: asyncio.StreamReader, transport: asyncio.BaseTransport) -> None:
        while data := await reader.read(65536):
            self.received(data)
        if self._transport is transport:
            self._transport = None

    def _close_tcp(self) -> None:
        """Close the TCP connection and stop listening (a reboot, or the end)."""
        if self._server is not None:
            self._server.close()
            self._server = None
        if self.tcp and self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._reader_task is not None:
            self._reader_task.cancel()
            self._reader_task = None

    def _pack(self, msg: Any, mav: Any = None) -> bytes:
        mav = self._mav if mav is None else mav
        packet: bytes = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return packet

    def _sendto(self, packet: bytes) -> None:
        transport = self._transport
        if transport is None or transport.is_closing():
            return
        if self.tcp:
            cast(asyncio.WriteTransport, transport).write(packet)
        else:  # (selector UDP transports are not DatagramTransport instances on Python 3.11)
            with contextlib.suppress(OSError):  # the daemon's port may be closed (restart): UDP drops it
                cast(asyncio.DatagramTransport, transport).sendto(packet)

    def _send(self, msg: Any) -> None:
        """A reply, packed now by the reply packer."""
        self.log.sent[msg.get_type()] += 1
        self._sendto(self._pack(msg, self._reply_mav))

    # -- what the daemon sends ------------------------------------------------------------------

    def received(self, data: bytes) -> None:
        assert self.clock is not None
        t = self.clock()
        if self._silent(t - self._start_unix):
            return
        try:
            msgs = self._rx.parse_buffer(data) or []
        except mavlink2.MAVError:
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.log.refused_unsigned += 1
                continue
            self._handle(t, msg)

    def _handle(self, t: float, msg: Any) -> None:
        name = msg.get_type()
        log = self.log
        if name.startswith("PARAM_"):
            for reply in self.params.handle(msg):
                self._send(reply)
        elif name == "HEARTBEAT":
            log.heartbeats += 1
        elif name == "TIMESYNC" and msg.tc1 == 0:
            log.timesync_answered += 1
            self._send(mavlink.build_timesync(round(self.boot_s(t - self._start_unix) * 1e9), msg.ts1))
        elif name == "COMMAND_LONG":
            log.commands.append(Received(t, msg))
            if msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.message_intervals[int(msg.param1)] = float(msg.param2)
            self._send(mavlink2.MAVLink_command_ack_message(msg.command, mavlink2.MAV_RESULT_ACCEPTED, 0, 0,
                                                            msg.get_srcSystem(), msg.get_srcComponent()))
            if (msg.command == mavlink2.MAV_CMD_REQUEST_MESSAGE and int(msg.param1) ==
                    mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN and self.origin is not None):
                self._send_origin(t)  # ArduPilot sends nothing while it has no origin
        elif name == "SET_GPS_GLOBAL_ORIGIN":
            log.origins.append(Received(t, msg))
            if self.origin is None:  # ArduPilot takes it only while no origin is set, and then says so
                self.origin = (msg.latitude, msg.longitude, msg.altitude)
                self._send_origin(t)
        elif name == "VISION_POSITION_ESTIMATE":
            if self._last_vision_t is not None and msg.usec * 1e-6 - self._last_vision_t < MIN_VISION_INTERVAL_S:
                log.too_close += 1
            self._last_vision_t = msg.usec * 1e-6
            log.vision.append(Received(t, msg))
        elif name == "VISION_SPEED_ESTIMATE":
            log.speed.append(Received(t, msg))
        elif name == "STATUSTEXT":
            log.statustext.append(Received(t, msg))
        elif name == "NAMED_VALUE_FLOAT":
            log.named_values.append(Received(t, msg))

    def _send_origin(self, t: float) -> None:
        """GPS_GLOBAL_ORIGIN with the origin this boot took (unless a lost reply is simulated)."""
        assert self.origin is not None
        if self.drop_origin_replies > 0:
            self.drop_origin_replies -= 1
            return
        self._send(mavlink2.MAVLink_gps_global_origin_message(*self.origin, round(t * 1e6)))
