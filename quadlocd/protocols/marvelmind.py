"""Sans-I/O codec for the Marvelmind hedgehog/modem serial stream (protocols.md section 1).

A frame on the wire is ``FF | type | code (uint16 LE) | N | payload[N] | CRC-16/MODBUS (LE)``,
``type`` 0x47 (streaming) or 0x4A (needs a reply / user payload). :class:`MarvelmindDecoder`
turns a byte stream into frame objects; the ``encode_*`` functions build frames for the
simulator; :func:`frame_to_event` turns frames into core sensor events.

Frame objects keep wire units (cm or mm, mm/s, raw timestamp counts) and expose SI values
through properties (``p_m`` in metres in the Marvelmind map frame ``m``, ``t_source_s`` in
seconds on the Marvelmind clock). Timestamps: NT packets (codes 0x008x, 0x0280) carry int64
Unix milliseconds; regular packets carry a uint32 counting ms when position flag bit 1 is set,
else 1/64 s ticks (protocols.md section 1.5).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final, overload

import numpy as np
from fastcrc.crc16 import modbus as _modbus  # compiled CRC (a pymavlink dependency)
from numpy.typing import NDArray

from quadlocd.core.errors import DecodeError
from quadlocd.core.events import BeaconPositionsEvent, HedgePositionEvent, RangesEvent, SensorEvent

Vec = NDArray[np.float64]

DEST_BROADCAST = 0xFF
"""Byte 0 of every frame the hedgehog streams."""
TYPE_STREAM = 0x47
"""Packet type of streamed data."""
TYPE_REPLY = 0x4A
"""Packet type of data that needs a reply, and of user payloads."""

CODE_POSITION_CM = 0x0001
CODE_BEACONS_CM = 0x0002
CODE_IMU_RAW = 0x0003
CODE_RAW_DISTANCES = 0x0004
CODE_IMU_FUSION = 0x0005
CODE_TELEMETRY = 0x0006
CODE_QUALITY = 0x0007
CODE_POSITION_MM = 0x0011
CODE_BEACONS_MM = 0x0012
CODE_NT_POSITION_MM = 0x0081
CODE_NT_IMU_RAW = 0x0083
CODE_NT_RAW_DISTANCES = 0x0084
CODE_NT_IMU_FUSION = 0x0085
CODE_WAYPOINT = 0x0201
CODE_USER_PAYLOAD = 0x0280

FLAG_NOT_AVAILABLE = 0x01
"""Position flag bit 0: coordinates not available; the fix must not be used."""
FLAG_TIMESTAMP_MS = 0x02
"""Position flag bit 1: the uint32 timestamps count ms (clear: 1/64 s ticks)."""

HEADER_LEN = 5
"""Destination, type, code (2), length."""
CRC_LEN = 2
MAX_FRAME_LEN = HEADER_LEN + 255 + CRC_LEN
MIN_FRAME_LEN = HEADER_LEN + CRC_LEN
"""No frame is shorter (an empty payload), bytes."""
"""Longest possible frame (N = 255): the decoder never buffers more."""

_TICK_S = 1.0 / 64.0
_HEADING_MASK = 0x0FFF
_QUAT_SCALE = 10000.0
_SPEED_SUBCOMMAND = 1

_PACKET_TYPES = frozenset((TYPE_STREAM, TYPE_REPLY))
_HEADER = struct.Struct("<BBHB")
_CRC = struct.Struct("<H")
_POS_CM = struct.Struct("<IhhhBBH2x")
_POS_MM = struct.Struct("<IiiiBBH2x")
_POS_NT = struct.Struct("<qiiiBBH2x")
_POS_NT_SPEED = struct.Struct("<Bhhh")
_BEACON_CM = struct.Struct("<Bhhhx")
_BEACON_MM = struct.Struct("<Biiix")
_DIST_SLOTS = struct.Struct("<B" + "BIx" * 4)
_DIST_TAIL = struct.Struct("<IHx")
_DIST_TAIL_NT = struct.Struct("<qHx")
_DIST = struct.Struct(_DIST_SLOTS.format + _DIST_TAIL.format[1:])
_DIST_NT = struct.Struct(_DIST_SLOTS.format + _DIST_TAIL_NT.format[1:])
_IMU_RAW = struct.Struct("<9h6xI4x")
_IMU_RAW_NT = struct.Struct("<9h6xq4x")
_FUSION = struct.Struct("<iii4h3h3h2xI4x")
_FUSION_NT = struct.Struct("<iii4h3h3h2xq4x")
_TELEMETRY = struct.Struct("<Hb13x")
_QUALITY = struct.Struct("<BB14x")
_WAYPOINT = struct.Struct("<BBBhhh3x")
_USER_TS = struct.Struct("<q")


def crc16_modbus(data: bytes) -> int:
    """CRC-16/MODBUS: polynomial 0x8005 reflected (0xA001), init 0xFFFF, no final XOR.

    Over a whole frame including its two CRC bytes (low byte first) the result is 0.
    """
    return int(_modbus(bytes(data)))


def _regular_timestamp_s(timestamp: int, in_ms: bool) -> float:
    """uint32 timestamp of a regular packet in seconds (ms or 1/64 s ticks)."""
    return timestamp / 1000.0 if in_ms else timestamp * _TICK_S


def _is_nt(code: int) -> bool:
    """True for the real-time-stamped packets (int64 Unix ms)."""
    return code & 0x0080 != 0


def _source_time_s(code: int, timestamp: int, in_ms: bool) -> float:
    """A packet's timestamp in seconds: Unix time for NT codes, else as :func:`_regular_timestamp_s`."""
    return timestamp / 1000.0 if _is_nt(code) else _regular_timestamp_s(timestamp, in_ms)


def _position_m(code: int, x: int, y: int, z: int) -> Vec:
    """A hedgehog position in metres in the map frame from its wire units (cm for 0x0001, else mm)."""
    unit_m = 0.01 if code == CODE_POSITION_CM else 0.001
    return np.array([x * unit_m, y * unit_m, z * unit_m])


def _ranges_m(slots: tuple[tuple[int, int], ...]) -> tuple[tuple[int, float], ...]:
    """``(beacon_address, distance in m)`` of the used ``(address, distance_mm)`` slots."""
    return tuple([(a, d / 1000.0) for a, d in slots if a != 0])


# --- frames ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class HedgePosition:
    """Hedgehog position fix: 0x0001 (cm), 0x0011 (mm), 0x0081 (NT, mm, int64 Unix ms).

    ``x, y, z`` in cm (0x0001) or mm; ``heading_raw`` as sent (low 12 bits: 0.1 deg);
    ``velocity_mmps`` only from the optional 0x0081 speed trailer.
    """

    code: int
    timestamp: int
    x: int
    y: int
    z: int
    flags: int
    address: int
    heading_raw: int
    velocity_mmps: tuple[int, int, int] | None = None

    @property
    def valid(self) -> bool:
        """False when flag bit 0 says the coordinates are not available."""
        return not self.flags & FLAG_NOT_AVAILABLE

    @property
    def p_m(self) -> Vec:
        """Position in metres in the Marvelmind map frame (z up)."""
        return _position_m(self.code, self.x, self.y, self.z)

    @property
    def v_m(self) -> Vec | None:
        """Velocity in m/s in the map frame, when the speed trailer was present."""
        if self.velocity_mmps is None:
            return None
        return np.array(self.velocity_mmps, dtype=np.float64) * 0.001

    @property
    def heading_rad(self) -> float:
        """Heading as reported (0.1 deg units, masked to 12 bits), in rad; convention [U]."""
        return math.radians((self.heading_raw & _HEADING_MASK) / 10.0)

    @property
    def t_source_s(self) -> float:
        """Marvelmind timestamp in seconds (Unix time for 0x0081)."""
        return _source_time_s(self.code, self.timestamp, bool(self.flags & FLAG_TIMESTAMP_MS))


@dataclass(frozen=True, slots=True)
class BeaconPositions:
    """Stationary beacon positions: 0x0002 (cm) or 0x0012 (mm).

    ``beacons``: ``(address, x, y, z)`` per beacon, in the code's wire unit.
    """

    code: int
    beacons: tuple[tuple[int, int, int, int], ...]

    @property
    def positions_m(self) -> dict[int, Vec]:
        """``{address: position in metres in the map frame}``."""
        unit_m = 0.01 if self.code == CODE_BEACONS_CM else 0.001
        return {a: np.array([x, y, z], dtype=np.float64) * unit_m for a, x, y, z in self.beacons}


@dataclass(frozen=True, slots=True)
class RawDistances:
    """Raw hedgehog-to-beacon distances: 0x0004 (uint32 timestamp) or 0x0084 (NT).

    ``slots``: the four ``(beacon_address, distance_mm)`` slots as sent (address 0 = unused).
    ``timestamp_ms``: format of a regular timestamp, taken by the decoder from the latest
    position frame's flag bit 1 (this packet has no flags byte). ``time_shift``: sent by the
    hedgehog, meaning undocumented [U].
    """

    code: int
    hedge_address: int
    slots: tuple[tuple[int, int], ...]
    timestamp: int
    time_shift: int
    timestamp_ms: bool = True

    @property
    def ranges(self) -> tuple[tuple[int, float], ...]:
        """``(beacon_address, distance in m)`` for the used slots."""
        return _ranges_m(self.slots)

    @property
    def t_source_s(self) -> float:
        """Marvelmind timestamp in seconds (Unix time for 0x0084)."""
        return _source_time_s(self.code, self.timestamp, self.timestamp_ms)


@dataclass(frozen=True, slots=True)
class RawImu:
    """Raw IMU sample: 0x0003 or 0x0083 (NT). Axis counts as sent; LSB scaling unknown [U]."""

    code: int
    acc: tuple[int, int, int]
    gyro: tuple[int, int, int]
    mag: tuple[int, int, int]
    timestamp: int
    timestamp_ms: bool = True

    @property
    def t_source_s(self) -> float:
        """Marvelmind timestamp in seconds (Unix time for 0x0083)."""
        if _is_nt(self.code):
            return self.timestamp / 1000.0
        return _regular_timestamp_s(self.timestamp, self.timestamp_ms)


@dataclass(frozen=True, slots=True)
class ImuFusion:
    """Marvelmind's IMU fusion: 0x0005 or 0x0085 (NT).

    Position mm, quaternion scaled by 10000 (``[w, x, y, z]``), velocity mm/s, acceleration
    mm/s^2, all in the map frame.
    """

    code: int
    position_mm: tuple[int, int, int]
    quaternion: tuple[int, int, int, int]
    velocity_mmps: tuple[int, int, int]
    acceleration_mmps2: tuple[int, int, int]
    timestamp: int
    timestamp_ms: bool = True

    @property
    def p_m(self) -> Vec:
        """Position in metres in the map frame."""
        return np.array(self.position_mm, dtype=np.float64) * 0.001

    @property
    def q(self) -> Vec:
        """Quaternion ``[w, x, y, z]`` as sent divided by 10000 (not renormalised)."""
        return np.array(self.quaternion, dtype=np.float64) / _QUAT_SCALE

    @property
    def v_m(self) -> Vec:
        """Velocity in m/s in the map frame."""
        return np.array(self.velocity_mmps, dtype=np.float64) * 0.001

    @property
    def a_m(self) -> Vec:
        """Acceleration in m/s^2 in the map frame."""
        return np.array(self.acceleration_mmps2, dtype=np.float64) * 0.001

    @property
    def t_source_s(self) -> float:
        """Marvelmind timestamp in seconds (Unix time for 0x0085)."""
        if _is_nt(self.code):
            return self.timestamp / 1000.0
        return _regular_timestamp_s(self.timestamp, self.timestamp_ms)


@dataclass(frozen=True, slots=True)
class Telemetry:
    """0x0006: battery voltage (mV) and radio RSSI (dBm)."""

    battery_mv: int
    rssi_dbm: int

    @property
    def battery_v(self) -> float:
        """Battery voltage in volts."""
        return self.battery_mv * 0.001


@dataclass(frozen=True, slots=True)
class Quality:
    """0x0007: positioning quality of a hedgehog, in percent."""

    address: int
    quality_pct: int


@dataclass(frozen=True, slots=True)
class Waypoint:
    """0x0201 (type 0x4A): one movement-path item, layout of MM-PY ``'<BBBhhhxxx'``.

    The device expects a reply; sending it is the session's job, not the codec's.
    """

    movement_type: int
    index: int
    total: int
    param1: int
    param2: int
    param3: int


@dataclass(frozen=True, slots=True)
class UserPayload:
    """0x0280 (type 0x4A): int64 Unix-ms timestamp followed by the user's bytes."""

    timestamp: int
    data: bytes

    @property
    def t_source_s(self) -> float:
        """Timestamp in seconds (Unix time)."""
        return self.timestamp / 1000.0


Frame = (
    HedgePosition | BeaconPositions | RawDistances | RawImu | ImuFusion | Telemetry | Quality
    | Waypoint | UserPayload
)
"""Any decoded Marvelmind frame."""


# --- payload parsers ------------------------------------------------------------------------


def _parse_position(code: int, payload: bytes, timestamp_ms: bool) -> Frame:
    if code == CODE_POSITION_CM:
        ts, x, y, z, flags, addr, heading = _POS_CM.unpack_from(payload)
        return HedgePosition(code, ts, x, y, z, flags, addr, heading)
    if code == CODE_POSITION_MM:
        ts, x, y, z, flags, addr, heading = _POS_MM.unpack_from(payload)
        return HedgePosition(code, ts, x, y, z, flags, addr, heading)
    ts, x, y, z, flags, addr, heading = _POS_NT.unpack_from(payload)
    velocity = None
    # Optional trailer of newer firmware: sub-command 1, then vx, vy, vz (int16 mm/s).
    if len(payload) >= _POS_NT.size + _POS_NT_SPEED.size and payload[_POS_NT.size] == _SPEED_SUBCOMMAND:
        _, vx, vy, vz = _POS_NT_SPEED.unpack_from(payload, _POS_NT.size)
        velocity = (vx, vy, vz)
    return HedgePosition(code, ts, x, y, z, flags, addr, heading, velocity)


def _parse_beacons(code: int, payload: bytes, timestamp_ms: bool) -> Frame:
    record = _BEACON_CM if code == CODE_BEACONS_CM else _BEACON_MM
    n = payload[0]
    if len(payload) != 1 + record.size * n:
        raise DecodeError(f"beacon positions 0x{code:04x}: N={len(payload)} but n={n}")
    beacons = tuple(
        (a, x, y, z) for a, x, y, z in record.iter_unpack(payload[1:])
    )
    return BeaconPositions(code, beacons)


def _parse_distances(code: int, payload: bytes, timestamp_ms: bool) -> Frame:
    h, a0, d0, a1, d1, a2, d2, a3, d3 = _DIST_SLOTS.unpack_from(payload)
    tail = _DIST_TAIL_NT if _is_nt(code) else _DIST_TAIL
    ts, shift = tail.unpack_from(payload, _DIST_SLOTS.size)
    slots = ((a0, d0), (a1, d1), (a2, d2), (a3, d3))
    return RawDistances(code, h, slots, ts, shift, timestamp_ms)


def _parse_imu_raw(code: int, payload: bytes, timestamp_ms: bool) -> Frame:
    fmt = _IMU_RAW_NT if _is_nt(code) else _IMU_RAW
    ax, ay, az, gx, gy, gz, mx, my, mz, ts = fmt.unpack_from(payload)
    return RawImu(code, (ax, ay, az), (gx, gy, gz), (mx, my, mz), ts, timestamp_ms)


def _parse_fusion(code: int, payload: bytes, timestamp_ms: bool) -> Frame:
    fmt = _FUSION_NT if _is_nt(code) else _FUSION
    x, y, z, qw, qx, qy, qz, vx, vy, vz, ax, ay, az, ts = fmt.unpack_from(payload)
    return ImuFusion(code, (x, y, z), (qw, qx, qy, qz), (vx, vy, vz), (ax, ay, az), ts, timestamp_ms)


def _parse_telemetry(code: int, payload: bytes, timestamp_ms: bool) -> Frame:
    return Telemetry(*_TELEMETRY.unpack_from(payload))


def _parse_quality(code: int, payload: bytes, timestamp_ms: bool) -> Frame:
    return Quality(*_QUALITY.unpack_from(payload))


def _parse_waypoint(code: int, payload: bytes, timestamp_ms: bool) -> Frame:
    return Waypoint(*_WAYPOINT.unpack_from(payload))


def _parse_user(code: int, payload: bytes, timestamp_ms: bool) -> Frame:
    (ts,) = _USER_TS.unpack_from(payload)
    return UserPayload(ts, payload[_USER_TS.size :])


_Parser = Callable[[int, bytes, bool], Frame]


# Payload -> core event, for the frames frame_to_event converts (the same values, without the frame).
def _position_event(code: int, payload: bytes, timestamp_ms: bool, t: float) -> SensorEvent | None:
    record = _POS_CM if code == CODE_POSITION_CM else _POS_MM if code == CODE_POSITION_MM else _POS_NT
    ts, x, y, z, flags, addr, _ = record.unpack_from(payload)
    if flags & FLAG_NOT_AVAILABLE:
        return None
    return HedgePositionEvent(t=t, p_m=_position_m(code, x, y, z), hedge_address=addr, flags=flags,
                              t_source=_source_time_s(code, ts, bool(flags & FLAG_TIMESTAMP_MS)))


def _ranges_event(code: int, payload: bytes, timestamp_ms: bool, t: float) -> SensorEvent | None:
    if code == CODE_RAW_DISTANCES:
        h, a0, d0, a1, d1, a2, d2, a3, d3, ts, _ = _DIST.unpack_from(payload)
        t_source = ts / 1000.0 if timestamp_ms else ts * _TICK_S
    else:
        h, a0, d0, a1, d1, a2, d2, a3, d3, ts, _ = _DIST_NT.unpack_from(payload)
        t_source = ts / 1000.0
    if a0 and a1 and a2 and a3:  # all four slots used: _ranges_m written out
        return RangesEvent(t, h, ((a0, d0 / 1000.0), (a1, d1 / 1000.0), (a2, d2 / 1000.0), (a3, d3 / 1000.0)),
                           t_source)
    ranges = _ranges_m(((a0, d0), (a1, d1), (a2, d2), (a3, d3)))
    if not ranges:
        return None
    return RangesEvent(t, h, ranges, t_source)


def _beacons_event(code: int, payload: bytes, timestamp_ms: bool, t: float) -> SensorEvent | None:
    frame = _parse_beacons(code, payload, timestamp_ms)
    assert isinstance(frame, BeaconPositions)
    return BeaconPositionsEvent(t=t, beacons=frame.positions_m)


_EventParser = Callable[[int, bytes, bool, float], SensorEvent | None]


@dataclass(frozen=True, slots=True)
class _Spec:
    """Length rule of one data code: ``N == size`` (fixed), ``N >= size``, or ``N == 1 + record*n``."""

    size: int
    fixed: bool
    parse: _Parser
    event: _EventParser | None = None
    """The frame's core event straight from the payload (what frame_to_event gives, or None); None: never one."""
    record: int = 0

    def length_ok(self, n: int) -> bool:
        if self.record:
            return n >= 1 and (n - 1) % self.record == 0
        return n == self.size if self.fixed else n >= self.size


_SPECS: dict[int, _Spec] = {
    CODE_POSITION_CM: _Spec(_POS_CM.size, True, _parse_position, _position_event),
    CODE_POSITION_MM: _Spec(_POS_MM.size, True, _parse_position, _position_event),
    CODE_NT_POSITION_MM: _Spec(_POS_NT.size, False, _parse_position, _position_event),
    CODE_BEACONS_CM: _Spec(1, False, _parse_beacons, _beacons_event, _BEACON_CM.size),
    CODE_BEACONS_MM: _Spec(1, False, _parse_beacons, _beacons_event, _BEACON_MM.size),
    CODE_RAW_DISTANCES: _Spec(_DIST.size, True, _parse_distances, _ranges_event),
    CODE_NT_RAW_DISTANCES: _Spec(_DIST_NT.size, False, _parse_distances, _ranges_event),
    CODE_IMU_RAW: _Spec(_IMU_RAW.size, True, _parse_imu_raw),
    CODE_NT_IMU_RAW: _Spec(_IMU_RAW_NT.size, False, _parse_imu_raw),
    CODE_IMU_FUSION: _Spec(_FUSION.size, True, _parse_fusion),
    CODE_NT_IMU_FUSION: _Spec(_FUSION_NT.size, False, _parse_fusion),
    CODE_TELEMETRY: _Spec(_TELEMETRY.size, True, _parse_telemetry),
    CODE_QUALITY: _Spec(_QUALITY.size, True, _parse_quality),
    CODE_WAYPOINT: _Spec(_WAYPOINT.size, True, _parse_waypoint),
    CODE_USER_PAYLOAD: _Spec(_USER_TS.size, False, _parse_user),
}
"""Known data codes. Regular codes have fixed lengths (protocols.md 1.2); NT codes and 0x0280
have a documented minimum and may grow (extra bytes are ignored)."""

POSITION_CODES: Final = frozenset({CODE_POSITION_CM, CODE_POSITION_MM, CODE_NT_POSITION_MM})
"""The codes of the hedgehog's own position fix."""

_POSITION_FLAGS_AT = {
    CODE_POSITION_CM: struct.calcsize("<Ihhh"),
    CODE_POSITION_MM: struct.calcsize("<Iiii"),
    CODE_NT_POSITION_MM: struct.calcsize("<qiii"),
}
"""Offset of the flags byte in the payload of each position code (never 0)."""

_ScanEntry = tuple[bytes, _Parser, _EventParser | None, int, bool]
_SCAN: dict[int, _ScanEntry] = {
    code: (bytes(spec.length_ok(n) for n in range(256)), spec.parse, spec.event, _POSITION_FLAGS_AT.get(code, 0),
           code in _POSITION_FLAGS_AT and not _is_nt(code))
    for code, spec in _SPECS.items()
}
"""What the decoder's scan needs of each known code: which payload lengths N are allowed (indexed by N), the
frame and event parsers, the offset of the position flags byte (0: none), whether the frame sets the format
of later regular timestamps (a regular position frame)."""


# --- decoder --------------------------------------------------------------------------------


@dataclass(slots=True)
class DecoderStats:
    """Counters of a :class:`MarvelmindDecoder`.

    Every byte fed ends up exactly once in ``frame_bytes`` (bytes of returned frames), in
    ``skipped_bytes``, or in the decoder's buffer (:attr:`MarvelmindDecoder.buffered`).
    """

    frames: int = 0
    frame_bytes: int = 0
    crc_errors: int = 0
    length_errors: int = 0
    unknown_codes: int = 0
    skipped_bytes: int = 0
    stray_runs: int = 0
    invalid_fixes: int = 0

    @property
    def decode_errors(self) -> int:
        """Rejected frame candidates (CRC, length and unknown-code errors) plus ``stray_runs``: the
        runs of skipped bytes between frames that do not begin with a rejected candidate (line
        noise with no frame header in it is one error per run, not none)."""
        return self.crc_errors + self.length_errors + self.unknown_codes + self.stray_runs


class MarvelmindDecoder:
    """Streaming decoder: finds each candidate frame's 0xFF with ``bytes.find`` and checks it whole.

    Header rules of protocols.md 1.2: byte 0 ``0xFF``, byte 1 ``0x47``/``0x4A``, a known code,
    a length allowed for that code, then CRC-16/MODBUS over the whole frame == 0 (the packet
    type is not cross-checked against the code, as in MM-C and ArduPilot). A candidate is
    rejected as soon as one of its bytes breaks a rule, and the search restarts at the byte after
    its ``0xFF``, so a frame that begins inside a rejected one is still found. An incomplete
    candidate whose bytes so far are valid is held until more data comes (once its header is
    whole, until it can be complete). Position frames with flag bit 0 set are returned
    (``valid`` False) and counted in ``stats.invalid_fixes``.
    """

    def __init__(self) -> None:
        self.stats = DecoderStats()
        self._buf = b""  # an incomplete candidate frame, starting with 0xFF
        self._need = 0  # its length when its header is whole (it cannot be complete before), else 0
        self._timestamp_ms = True  # latest regular position frame's flag bit 1
        self._in_frame_run = True  # no byte skipped since the last frame (or the start)
        self.skip_events: frozenset[int] = frozenset()
        """Codes whose frames :meth:`feed_events` checks and counts but turns into no event."""

    @property
    def buffered(self) -> int:
        """Bytes of an incomplete frame candidate held (always < :data:`MAX_FRAME_LEN`)."""
        return len(self._buf)

    def lacking(self, events: bool) -> int:
        """Bytes the decoder needs before it can give anything: the rest of the candidate it holds (at least the
        rest of a header and a CRC), or the shortest frame when it holds none. ``events``: for
        :meth:`feed_events`, where a held frame of a ``skip_events`` code gives nothing, so the shortest frame
        after it is needed too."""
        buf = self._buf
        held = len(buf)
        if held < HEADER_LEN:
            return MIN_FRAME_LEN - held
        rest = self._need - held
        if events and buf[2] | buf[3] << 8 in self.skip_events:
            rest += MIN_FRAME_LEN
        return rest

    def feed(self, data: bytes) -> list[Frame]:
        """Consume ``data``; return every complete, length- and CRC-valid frame, in order."""
        return self._decode(data, None)

    def feed_events(self, data: bytes, t: float) -> list[SensorEvent]:
        """Like :meth:`feed`, but return the core events of the frames (``frame_to_event(frame, t)`` of
        each, Nones left out), parsed straight from the payloads; the same state and counters."""
        return self._decode(data, t)

    @overload
    def _decode(self, data: bytes, t: None) -> list[Frame]: ...

    @overload
    def _decode(self, data: bytes, t: float) -> list[SensorEvent]: ...

    def _decode(self, data: bytes, t: float | None) -> list[Frame] | list[SensorEvent]:
        """The scan of :meth:`feed` (``t`` None: frames) and :meth:`feed_events` (events at ``t``)."""
        frames: list[Frame] = []
        out: list[SensorEvent] = []
        buf = self._buf
        if buf:
            if len(buf) + len(data) < self._need:  # the held candidate is still incomplete: nothing else to do
                self._buf = buf + data
                return frames if t is None else out
            work = buf + data
        else:
            work = bytes(data)
        stats = self.stats
        skip = self.skip_events
        n = len(work)
        pos = 0
        need = 0
        while True:
            # The next frame usually starts right where the last one ended: test that byte before calling find.
            if pos >= n:
                i = -1
            elif work[pos] == DEST_BROADCAST:
                i = pos
            else:
                i = work.find(DEST_BROADCAST, pos)
            if i != pos:
                stray = (n if i < 0 else i) - pos
                if stray:
                    stats.skipped_bytes += stray
                    if self._in_frame_run:
                        stats.stray_runs += 1
                        self._in_frame_run = False
                if i < 0:
                    self._buf = b""
                    self._need = 0
                    return frames if t is None else out
            pos = i + 1  # where the search goes on if this candidate is rejected
            avail = n - i
            if avail < 2:
                break
            if work[i + 1] not in _PACKET_TYPES:
                stats.skipped_bytes += 1
                if self._in_frame_run:
                    stats.stray_runs += 1
                    self._in_frame_run = False
                continue
            if avail < 4:
                break
            code = work[i + 2] | work[i + 3] << 8
            entry = _SCAN.get(code)
            if entry is None:
                stats.unknown_codes += 1
                stats.skipped_bytes += 1
                self._in_frame_run = False
                continue
            if avail < HEADER_LEN:
                break
            lengths, parse, event, flags_at, sets_format = entry
            length = work[i + 4]
            if not lengths[length]:
                stats.length_errors += 1
                stats.skipped_bytes += 1
                self._in_frame_run = False
                continue
            end = i + HEADER_LEN + length + CRC_LEN
            if end > n:
                need = end - i
                break
            if _modbus(work[i:end]) != 0:
                stats.crc_errors += 1
                stats.skipped_bytes += 1
                self._in_frame_run = False
                continue
            try:
                if t is None:
                    frames.append(parse(code, work[i + HEADER_LEN : end - CRC_LEN], self._timestamp_ms))
                elif event is not None and code not in skip:
                    ev = event(code, work[i + HEADER_LEN : end - CRC_LEN], self._timestamp_ms, t)
                    if ev is not None:
                        out.append(ev)
            except DecodeError:
                stats.length_errors += 1
                stats.skipped_bytes += 1
                self._in_frame_run = False
                continue
            stats.frames += 1
            stats.frame_bytes += end - i
            self._in_frame_run = True
            if flags_at:
                flags = work[i + HEADER_LEN + flags_at]
                if flags & FLAG_NOT_AVAILABLE:
                    stats.invalid_fixes += 1
                if sets_format:
                    self._timestamp_ms = bool(flags & FLAG_TIMESTAMP_MS)
            pos = end
        self._buf = work[i:]
        self._need = need
        return frames if t is None else out


# --- encoder (simulator) --------------------------------------------------------------------


def encode_frame(code: int, payload: bytes, packet_type: int = TYPE_STREAM,
                 address: int = DEST_BROADCAST) -> bytes:
    """One complete frame: header, ``payload`` (at most 255 bytes) and CRC (low byte first)."""
    if len(payload) > 255:
        raise ValueError(f"Marvelmind payload of {len(payload)} bytes exceeds 255")
    body = _HEADER.pack(address, packet_type, code, len(payload)) + payload
    return body + _CRC.pack(crc16_modbus(body))


def encode_hedge_position_mm(timestamp: int, x_mm: int, y_mm: int, z_mm: int, flags: int,
                             address: int, heading_ddeg: int = 0) -> bytes:
    """0x0011 frame: uint32 timestamp (ms if flag bit 1, else 1/64 s), map-frame mm, 0.1 deg."""
    payload = _POS_MM.pack(timestamp, x_mm, y_mm, z_mm, flags, address, heading_ddeg)
    return encode_frame(CODE_POSITION_MM, payload)


def encode_raw_distances(hedge_address: int, distances: Sequence[tuple[int, int]], timestamp: int,
                         time_shift: int = 0) -> bytes:
    """0x0004 frame from up to four ``(beacon_address, distance_mm)``; empty slots get address 0."""
    if len(distances) > 4:
        raise ValueError(f"at most 4 distances per frame, got {len(distances)}")
    slots = [*distances, *[(0, 0)] * (4 - len(distances))]
    payload = _DIST_SLOTS.pack(hedge_address, *(v for slot in slots for v in slot))
    payload += _DIST_TAIL.pack(timestamp, time_shift)
    return encode_frame(CODE_RAW_DISTANCES, payload)


def encode_beacon_positions_mm(beacons: Sequence[tuple[int, int, int, int]]) -> bytes:
    """0x0012 frame from ``(address, x_mm, y_mm, z_mm)`` per beacon (at most 18)."""
    payload = bytes((len(beacons),)) + b"".join(_BEACON_MM.pack(*b) for b in beacons)
    return encode_frame(CODE_BEACONS_MM, payload)


# --- frames -> core events ------------------------------------------------------------------


def frame_to_event(frame: Frame, t: float) -> SensorEvent | None:
    """Core event of a frame at estimation time ``t`` (s), or None.

    Hedge positions -> :class:`HedgePositionEvent` (None when flag bit 0 marks the fix
    invalid); raw distances -> :class:`RangesEvent` (None when every slot is empty); beacon
    positions -> :class:`BeaconPositionsEvent`. Other frames -> None. ``t_source`` is the
    frame's own timestamp in seconds.
    """
    if isinstance(frame, HedgePosition):
        if not frame.valid:
            return None
        return HedgePositionEvent(t=t, p_m=frame.p_m, hedge_address=frame.address,
                                  flags=frame.flags, t_source=frame.t_source_s)
    if isinstance(frame, RawDistances):
        ranges = frame.ranges
        if not ranges:
            return None
        return RangesEvent(t=t, hedge_address=frame.hedge_address, ranges=ranges,
                           t_source=frame.t_source_s)
    if isinstance(frame, BeaconPositions):
        return BeaconPositionsEvent(t=t, beacons=frame.positions_m)
    return None
