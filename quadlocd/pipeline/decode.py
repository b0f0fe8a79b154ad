"""Recorded MAVLink traffic -> sensor events, exactly as the live daemon produces them.

:class:`RecordingDecoder` takes each recorded message with its arrival time (the tlog
timestamp, UNIX s) and returns the events it carries:

- flight-controller IMU, magnetometer, barometer and attitude messages, their FC boot-clock
  stamps mapped onto the recording clock by an :class:`~quadlocd.protocols.fc_session.FcSession`,
  the live link's session class (its clock fed by the recorded TIMESYNC round trips and by the
  arrival times of the readings made events; a reboot, seen as the live link sees it, restarts
  the clock estimate);
- the companion's TUNNEL messages: Marvelmind serial bytes through the real Marvelmind decoder
  (event time = arrival of the read that completed the frame minus the configured latency)
  and SFM3000 reads through the real SFM3000 decoder.

An ordinary ground-station tlog (no TUNNEL, no TIMESYNC) decodes too: its IMU and barometer
events are timed by the arrival-time bound alone.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.core.errors import DecodeError
from quadlocd.core.events import (
    AttitudeEvent,
    BaroEvent,
    BeaconPositionsEvent,
    MagEvent,
    SensorEvent,
    Source,
)
from quadlocd.core.units import MGAUSS_TO_UT
from quadlocd.protocols import mavlink
from quadlocd.protocols.fc_session import FcSession
from quadlocd.protocols.marvelmind import POSITION_CODES, MarvelmindDecoder
from quadlocd.protocols.mavlink_wire import (
    MAGIC_V2,
    PAYLOAD_MARVELMIND,
    PAYLOAD_SFM3000,
    TUNNEL_ID,
    TUNNEL_KEY,
    packet_fields,
    packet_header,
    tunnel_key,
    tunnel_payload,
    untunnel,
    untunnel_packet,
)
from quadlocd.protocols.sfm3000 import Sfm3000Decoder

IMU_PRIORITY = ("RAW_IMU", "SCALED_IMU", "HIGHRES_IMU", "SCALED_IMU2", "SCALED_IMU3")
"""IMU message types in order of preference; the decoder follows the best one present."""

PACKET_IDS: frozenset[int] = frozenset([TUNNEL_ID] + [
    getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")
    for name in ("TIMESYNC", *IMU_PRIORITY, "SCALED_PRESSURE", "ATTITUDE", "SYSTEM_TIME", "HEARTBEAT",
                 "EXTENDED_SYS_STATE")
])
"""Ids of the messages the decoder reads: replay has the tlog reader leave them raw for
:meth:`RecordingDecoder.feed_packet` (all of plain types: :func:`~quadlocd.protocols.mavlink_wire.packet_fields` reads
them)."""

FC_COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1
"""The flight controller's component id (its system id is ``[mavlink] system_id``, protocols.md 4.6)."""

_VEHICLE_STATE = frozenset({"HEARTBEAT", "EXTENDED_SYS_STATE"})
"""Messages read only from the autopilot component."""
_VEHICLE_STATE_IDS = frozenset(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}") for name in _VEHICLE_STATE)

_MARVELMIND: Final = Source.MARVELMIND  # a global is found faster than an enum member


@dataclass(frozen=True)
class DecoderSettings:
    """What the decoder needs from the config."""

    system_id: int = 1
    component_id: int = 197
    marvelmind_latency_s: float = 0.0
    flow_offset: float = 32000.0
    flow_scale: float = 140.0
    hedge_positions: bool = True
    """Whether the estimator uses the hedgehog's own fixes once the beacons are known (``position_source =
    hedgehog``); if not, they are checked and counted but not decoded into events after the first beacon map."""


@dataclass
class DecodeCounters:
    """Counts by source: events produced and inputs that could not be decoded."""

    events: Counter[str] = field(default_factory=Counter)
    decode_errors: Counter[str] = field(default_factory=Counter)
    duplicates: Counter[str] = field(default_factory=Counter)


class RecordingDecoder:
    """Recorded messages -> events (see module docstring)."""

    def __init__(self, settings: DecoderSettings) -> None:
        self.settings = settings
        self.session = FcSession(settings.system_id, settings.component_id)
        """The FC session of the recording (its clock, reboots and TIMESYNC pairing; it requests no rates)."""
        self.marvelmind = MarvelmindDecoder()
        self.sfm3000 = Sfm3000Decoder(settings.flow_offset, settings.flow_scale)
        self.counters = DecodeCounters()
        self._imu_type: str | None = None
        self._last_mag: tuple[float, ...] | None = None
        self._last_pressure: float | None = None
        self._last_press_abs: float | None = None  # SCALED_PRESSURE.press_abs (hPa) of the last baro event
        self.heard: dict[str, float] = {}
        """Source -> arrival time (s) of its latest valid reading, repeats included: a sensor at rest whose
        reading does not change (SITL's barometer and compass) is there, though it gives no new event; a compass
        reading 0 (none) or an invalid pressure is not heard."""
        ids = (settings.system_id, settings.component_id)
        self._fc_ids = (settings.system_id, FC_COMPONENT_ID)
        self._own_devices: dict[bytes, Callable[[float, bytes], list[SensorEvent]]] = {
            tunnel_key(*ids, PAYLOAD_MARVELMIND): self._marvelmind_bytes,
            tunnel_key(*ids, PAYLOAD_SFM3000): self._sfm3000_read,
        } if all(0 <= k <= 0xFF for k in ids) else {}
        """Our own MAVLink 2 TUNNEL packets of each device by their :data:`TUNNEL_KEY` bytes."""
        handler = Callable[[float, mavlink.MavMessage, str], list[SensorEvent]]
        self._fc_handlers: dict[str, handler] = {
            "TIMESYNC": self._timesync, **dict.fromkeys(IMU_PRIORITY, self._imu), "SCALED_PRESSURE": self._baro,
            "ATTITUDE": self._attitude, "SYSTEM_TIME": self._system_time,
            "HEARTBEAT": self._vehicle_state, "EXTENDED_SYS_STATE": self._vehicle_state,
        }
        """What the decoder does with each type of the FC's messages."""

    def _own(self, msg: mavlink.MavMessage) -> bool:
        return bool(msg.get_srcSystem() == self.settings.system_id
                    and msg.get_srcComponent() == self.settings.component_id)

    def feed(self, arrival_s: float, msg: mavlink.MavMessage) -> list[SensorEvent]:
        """Decode one recorded message that arrived (or was sent) at ``arrival_s``."""
        name = msg.get_type()
        if self._own(msg):
            if name == "TUNNEL":
                return self._tunnel(arrival_s, msg)
            return self._own_message(arrival_s, msg, name)
        if name in _VEHICLE_STATE and (msg.get_srcSystem(), msg.get_srcComponent()) != self._fc_ids:
            return []  # another component's HEARTBEAT (a ground station, a gimbal)
        return self._fc_message(arrival_s, msg, name)

    def feed_packet(self, arrival_s: float, packet: bytes) -> list[SensorEvent] | None:
        """Decode a recorded packet left undecoded by the tlog reader (replay's fast path): what :meth:`feed`
        gives for its message, read straight from the bytes; None for a type not in :data:`PACKET_IDS`."""
        if packet[0] == MAGIC_V2:
            # Our own device reads, the bulk of a recording: the payload taken straight from the packet when
            # it is all there (MAVLink 2 drops trailing zero bytes) and valid; anything else as below.
            device = self._own_devices.get(packet[TUNNEL_KEY])
            if device is not None and (data := tunnel_payload(packet)) is not None:
                return device(arrival_s, data)
        msg_id, system_id, component_id = packet_header(packet)
        own = system_id == self.settings.system_id and component_id == self.settings.component_id
        if msg_id == TUNNEL_ID:
            if not own:
                return []
            try:
                tunnel = untunnel_packet(packet)
            except DecodeError:
                self.counters.decode_errors["tunnel"] += 1
                return []
            return self._device_bytes(arrival_s, tunnel)
        if msg_id not in PACKET_IDS or (msg := packet_fields(packet)) is None:
            return None
        if msg_id in _VEHICLE_STATE_IDS and (system_id, component_id) != self._fc_ids:
            return []
        name = msg.get_type()
        return self._own_message(arrival_s, msg, name) if own else self._fc_message(arrival_s, msg, name)

    def _own_message(self, arrival_s: float, msg: mavlink.MavMessage, name: str) -> list[SensorEvent]:
        """One of our own messages other than TUNNEL: our TIMESYNC requests time the FC clock."""
        if name == "TIMESYNC":
            self.session.on_sent(arrival_s, msg)
        return []

    def _fc_message(self, arrival_s: float, msg: mavlink.MavMessage, name: str) -> list[SensorEvent]:
        """A message from the flight controller (or any other sender): by type through ``_fc_handlers``."""
        handler = self._fc_handlers.get(name)
        return [] if handler is None else handler(arrival_s, msg, name)

    def _timesync(self, arrival_s: float, msg: mavlink.MavMessage, name: str) -> list[SensorEvent]:
        """The FC's TIMESYNC: an answer to one of our requests is a round trip for the clock."""
        self.session.on_message(arrival_s, msg)
        return []

    def _attitude(self, arrival_s: float, msg: mavlink.MavMessage, name: str) -> list[SensorEvent]:
        t = self._fc_time(arrival_s, msg, name)
        ev = mavlink.attitude_to_event(msg, t) if t is not None else None
        return [ev] if isinstance(ev, AttitudeEvent) else []

    def _vehicle_state(self, arrival_s: float, msg: mavlink.MavMessage, name: str) -> list[SensorEvent]:
        """The FC's armed (HEARTBEAT) or landed (EXTENDED_SYS_STATE) state, at arrival (the callers pass only the
        autopilot's: :data:`_VEHICLE_STATE`); its heartbeats go to the session too."""
        if name == "HEARTBEAT":
            self.session.on_message(arrival_s, msg)
            ev = mavlink.heartbeat_to_event(msg, arrival_s)
            return [] if ev is None else [ev]
        return [mavlink.extended_sys_state_to_event(msg, arrival_s)]

    def _system_time(self, arrival_s: float, msg: mavlink.MavMessage, name: str) -> list[SensorEvent]:
        self._fc_time(arrival_s, msg, name)
        return []

    def _fc_time(self, arrival_s: float, msg: mavlink.MavMessage, name: str) -> float | None:
        """The message's FC boot-clock stamp through the session (reboot check, clock evidence), mapped onto the
        recording clock (s); None if it has none."""
        t_fc = mavlink.source_time_s(msg)
        if t_fc is None or not math.isfinite(t_fc):
            return None
        return self.session.fc_time(arrival_s, t_fc)

    def _imu(self, arrival_s: float, msg: mavlink.MavMessage, name: str) -> list[SensorEvent]:
        if name != self._imu_type:
            if self._imu_type is not None and IMU_PRIORITY.index(name) >= IMU_PRIORITY.index(self._imu_type):
                return []
            self._imu_type = name  # the first, or a preferred type
        t = self._fc_time(arrival_s, msg, name)
        if t is None:
            return []
        mag: MagEvent | None
        if name == "HIGHRES_IMU":
            pair = mavlink.highres_imu_to_events(msg, t)
            if pair is None or not all(map(math.isfinite, pair[0].omega_b.tolist() + pair[0].f_b.tolist())):
                self.counters.decode_errors[Source.IMU] += 1
                return []
            imu, mag = pair
            repeat = mag is not None and tuple(mag.m_b.tolist()) == self._last_mag
        else:
            # Integer fields (finite by construction). The compass is read slower than the IMU is sent: a
            # repeated reading is known from its integers (the same floats the event would hold), unbuilt.
            key = (msg.xmag * MGAUSS_TO_UT, msg.ymag * MGAUSS_TO_UT, msg.zmag * MGAUSS_TO_UT)
            repeat = key == self._last_mag and not (msg.xmag == 0 and msg.ymag == 0 and msg.zmag == 0)
            convert = mavlink.raw_imu_to_events if name == "RAW_IMU" else mavlink.scaled_imu_to_events
            imu, mag = convert(msg, t, not repeat)
        out: list[SensorEvent] = [imu]
        self.counters.events[Source.IMU] += 1
        if repeat:
            # An identical reading is the FC re-sending its last compass sample, not a new one.
            self.counters.duplicates[Source.MAG] += 1
            self.heard[Source.MAG] = arrival_s
        elif mag is not None:
            self.heard[Source.MAG] = arrival_s
            self._last_mag = tuple(mag.m_b.tolist())
            out.append(mag)
            self.counters.events[Source.MAG] += 1
        return out

    def _baro(self, arrival_s: float, msg: mavlink.MavMessage, name: str) -> list[SensorEvent]:
        if msg.press_abs == self._last_press_abs:
            # The last event's reading again (so valid, same pressure): the FC re-sending its barometer's last
            # sample (its task runs slower than the message). A duplicate, known before its time is mapped:
            # the FC clock and the reboot check have the other messages' stamps (RAW_IMU alone 50 a second;
            # with a millisecond-stamped IMU type a repeat could have set the minimum-latency bound, < 1 ms).
            self.counters.duplicates[Source.BARO] += 1
            self.heard[Source.BARO] = arrival_s
            return []
        t = self._fc_time(arrival_s, msg, name)
        ev = mavlink.scaled_pressure_to_event(msg, t) if t is not None else None
        if not isinstance(ev, BaroEvent):
            self.counters.decode_errors[Source.BARO] += 1
            return []
        self.heard[Source.BARO] = arrival_s
        if ev.pressure_pa == self._last_pressure:
            self.counters.duplicates[Source.BARO] += 1
            return []
        self._last_pressure = ev.pressure_pa
        self._last_press_abs = msg.press_abs
        self.counters.events[Source.BARO] += 1
        return [ev]

    def _tunnel(self, arrival_s: float, msg: mavlink.MavMessage) -> list[SensorEvent]:
        try:
            tunnel = untunnel(msg)
        except DecodeError:
            self.counters.decode_errors["tunnel"] += 1
            return []
        return self._device_bytes(arrival_s, tunnel)

    def feed_device(self, arrival_s: float, kind: int, data: bytes) -> list[SensorEvent]:
        """Decode device bytes read live at ``arrival_s``: ``kind`` is the TUNNEL payload type they are recorded as."""
        return self._device_bytes(arrival_s, (kind, data))

    def _device_bytes(self, arrival_s: float, tunnel: tuple[int, bytes] | None) -> list[SensorEvent]:
        """The companion's device bytes (one TUNNEL payload) through the device codecs."""
        if tunnel is None:
            return []
        kind, data = tunnel
        if kind == PAYLOAD_MARVELMIND:
            return self._marvelmind_bytes(arrival_s, data)
        if kind == PAYLOAD_SFM3000:
            return self._sfm3000_read(arrival_s, data)
        return []

    def _marvelmind_bytes(self, arrival_s: float, data: bytes) -> list[SensorEvent]:
        """Bytes of one Marvelmind serial read, through the frame decoder (events at arrival - latency)."""
        marvelmind = self.marvelmind
        events = marvelmind.feed_events(data, arrival_s - self.settings.marvelmind_latency_s)
        counted = self.counters.events
        if events:
            counted[_MARVELMIND] += len(events)
            if not self.settings.hedge_positions and not marvelmind.skip_events \
                    and any(isinstance(e, BeaconPositionsEvent) for e in events):
                marvelmind.skip_events = POSITION_CODES
        elif _MARVELMIND not in counted:
            counted[_MARVELMIND] = 0  # counted from the first read on, as a source that is there
        return events

    def _sfm3000_read(self, arrival_s: float, data: bytes) -> list[SensorEvent]:
        """One SFM3000 read through its decoder."""
        try:
            flow = self.sfm3000.feed(data, arrival_s)
        except DecodeError:
            return []
        if flow is None:
            return []
        self.counters.events[Source.FLOW] += 1
        return [flow]

    def decode_errors(self) -> dict[str, int]:
        """Undecodable inputs by source (interfaces.md section 4 ``decode_errors``)."""
        errors = {str(k): v for k, v in self.counters.decode_errors.items()}
        errors[Source.MARVELMIND] = errors.get(Source.MARVELMIND, 0) + self.marvelmind.stats.decode_errors
        sfm = self.sfm3000.stats
        errors[Source.FLOW] = errors.get(Source.FLOW, 0) + sfm.crc_errors + sfm.length_errors
        return errors
