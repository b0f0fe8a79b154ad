"""Turning simulated measurements into a recording exactly as the live daemon writes it.

Three streams share the companion computer's clock (the recording's time base, UNIX s):

- the flight controller (system 1, component 1): RAW_IMU (with the latest magnetometer sample,
  as ArduPilot sends it), SCALED_PRESSURE, ATTITUDE, HEARTBEAT, SYSTEM_TIME and TIMESYNC
  replies, stamped on its own boot clock (offset and drift), arriving after a link delay with
  jitter, in FIFO order; a reboot silences it and restarts its clock at zero;
- the companion (system 1, component 197): HEARTBEAT, TIMESYNC requests, and TUNNEL messages
  carrying the Marvelmind serial bytes (chunked as reads return them) and the SFM3000 reads;
- the Marvelmind hedgehog: 0x0004 raw distances and 0x0011 positions per measurement, 0x0012
  beacon positions every few seconds, on its own millisecond clock, after a processing delay.

Every random draw comes from a generator passed in, so a seed gives byte-identical files.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from quadlocd.core.events import LandedState
from quadlocd.core.frames import map_rotation
from quadlocd.protocols import marvelmind, mavlink, mavlink_wire, sfm3000
from quadlocd.sim.scenario import Scenario
from quadlocd.sim.sensor_suite import SensorData
from quadlocd.sim.truth import Truth

Array = NDArray[np.float64]

FC_SYSTEM_ID = 1
FC_COMPONENT_ID = 1
COMPANION_COMPONENT_ID = 197
FC_LINK_BAUD = 921600
MARVELMIND_BAUD = 115200
SERIAL_READ_MAX = 64
"""Largest chunk a serial read returns here (a USB CDC packet); interfaces allow up to 128."""
MM_FLAG_MS_TIMESTAMP = 0x02
MM_FLAG_NO_FIX = 0x01


@dataclass
class RecordStats:
    """What went into a recording: message counts by name, bytes."""

    counts: dict[str, int] = field(default_factory=dict)
    n_records: int = 0
    marvelmind_bytes: int = 0

    def add(self, name: str, n: int = 1) -> None:
        self.counts[name] = self.counts.get(name, 0) + n


class _Packer:
    """Packs messages for one MAVLink sender, advancing its sequence number in send order."""

    def __init__(self, system_id: int, component_id: int, stats: RecordStats) -> None:
        self.mav = mavlink.new_mav(system_id, component_id)
        self.stats = stats

    def pack(self, msg: mavlink.MavMessage) -> bytes:
        packet: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.stats.add(msg.get_type())
        return packet


def _in_windows(t: Array, windows: Iterable[tuple[float, float]]) -> NDArray[np.bool_]:
    mask = np.zeros(len(t), dtype=bool)
    for t0, t1 in windows:
        mask |= (t >= t0) & (t < t1)
    return mask


class _FcClock:
    """The flight controller's boot clock as a function of true (companion) time, across reboots."""

    def __init__(self, scenario: Scenario) -> None:
        timing = scenario.timing
        self.drift = 1.0 + timing.fc_clock_drift_ppm * 1e-6
        self.boots = [-timing.fc_booted_before_s]
        self.silent: list[tuple[float, float]] = []
        for r in sorted(scenario.faults.fc_reboots, key=lambda r: r.at_s):
            self.boots.append(r.at_s)
            self.silent.append((r.at_s, r.at_s + r.gap_s))

    def boot_time(self, t: Array) -> Array:
        """Seconds since the most recent boot at each true time ``t`` (s from recording start)."""
        boots = np.array(self.boots)
        idx = np.searchsorted(boots, t, side="right") - 1
        return (t - boots[idx]) * self.drift

    def running(self, t: Array) -> NDArray[np.bool_]:
        return ~_in_windows(t, self.silent)


def _fifo_arrivals(send: Array, sizes: Array, baud: float, latency_s: float, jitter_s: float,
                   rng: np.random.Generator) -> Array:
    """Arrival times of messages sent at ``send`` (s) over a serial link: FIFO, byte time, delay, jitter."""
    arrive = send + latency_s + rng.uniform(0.0, jitter_s, len(send))
    byte_time = sizes * 10.0 / baud
    out = np.empty_like(arrive)
    last = -math.inf
    for i in range(len(arrive)):
        last = max(arrive[i], last + byte_time[i])
        out[i] = last
    return out


def _us(start_unix_s: float, t: float) -> int:
    return round((start_unix_s + t) * 1e6)


FC_IMU, FC_BARO, FC_ATTITUDE, FC_HEARTBEAT, FC_SYSTEM_TIME, FC_TIMESYNC, FC_LANDED = range(7)
"""Kinds of flight-controller message, in the order they are sent when simultaneous."""
ON_GROUND_HEIGHT_M = 0.05
"""The simulated land detector: on the ground while within this of the ground (the start height) and the
rotors are off or the vehicle is slower than :data:`ON_GROUND_SPEED_MPS`."""
ON_GROUND_SPEED_MPS = 0.05


class FcClockModel(_FcClock):
    """The simulated flight controller's boot clock (offset, drift, reboots): public for the fake FC."""


def fc_schedule(scenario: Scenario, truth: Truth, data: SensorData) -> list[tuple[float, int, int]]:
    """The FC's streamed messages as (send time s from start, kind, sample index), sorted; none
    while it is rebooting. HEARTBEAT and SYSTEM_TIME once a second, the index counting seconds;
    EXTENDED_SYS_STATE twice a second, the index being its landed state (:func:`landed_states`)."""
    clock = _FcClock(scenario)
    sends: list[tuple[float, int, int]] = []
    for kind, times in ((FC_IMU, data.imu_t), (FC_BARO, data.baro_t), (FC_ATTITUDE, data.att_t)):
        alive = clock.running(times)
        sends.extend((float(times[i]), kind, int(i)) for i in np.flatnonzero(alive))
    seconds = np.arange(0.0, truth.t[-1], 1.0)
    for j in np.flatnonzero(clock.running(seconds)).tolist():
        sends.append((float(seconds[j]) + 0.0005, FC_HEARTBEAT, j))
        sends.append((float(seconds[j]) + 0.0007, FC_SYSTEM_TIME, j))
    halves = np.arange(0.0, truth.t[-1], 0.5)
    landed = landed_states(truth, halves)
    for j in np.flatnonzero(clock.running(halves)).tolist():
        sends.append((float(halves[j]) + 0.0009, FC_LANDED, int(landed[j])))
    sends.sort()
    return sends


def landed_states(truth: Truth, t: Array) -> NDArray[np.int64]:
    """What ArduCopter's land detector says at ``t`` (s from start), as MAV_LANDED_STATE: ON_GROUND while
    at the ground (the start height) and still or with the rotors off, IN_AIR otherwise."""
    k = np.clip(np.searchsorted(truth.t, t), 0, len(truth.t) - 1)
    low = np.abs(truth.p_n[k, 2] - truth.p_n[0, 2]) < ON_GROUND_HEIGHT_M
    slow = np.linalg.norm(truth.v_n[k], axis=1) < ON_GROUND_SPEED_MPS
    off = ~truth.motors_on[k] if truth.motors_on is not None else np.zeros(len(k), dtype=bool)
    on_ground = low & (slow | off)
    return np.where(on_ground, int(LandedState.ON_GROUND), int(LandedState.IN_AIR)).astype(np.int64)


def fc_message(kind: int, i: int, t_boot_s: float, data: SensorData, sample_boot_s: float,
               mag_index: int) -> mavlink.MavMessage:
    """One streamed FC message: ``t_boot_s`` its send time on the FC boot clock, ``sample_boot_s`` the
    IMU sample's (RAW_IMU's ``time_usec``), ``mag_index`` the latest compass sample."""
    t_boot_ms = int(t_boot_s * 1e3)
    if kind == FC_IMU:
        return mavlink.build_raw_imu(int(sample_boot_s * 1e6), data.imu_omega_b[i], data.imu_f_b[i],
                                     data.mag_b_ut[max(mag_index, 0)], float(data.imu_temperature_c[i]))
    if kind == FC_BARO:
        return mavlink.build_scaled_pressure(t_boot_ms, float(data.baro_pa[i]), float(data.baro_temperature_c[i]))
    if kind == FC_ATTITUDE:
        roll, pitch, yaw = (float(v) for v in data.att_euler[i])
        return mavlink.build_attitude(t_boot_ms, roll, pitch, yaw, data.att_rates_b[i])
    if kind == FC_HEARTBEAT:
        return mavlink.build_heartbeat_fc(custom_mode=5, armed=True)
    if kind == FC_LANDED:  # (the index is the state)
        return mavlink.build_extended_sys_state(LandedState(i))
    return mavlink.build_system_time(0, t_boot_ms)


def fc_records(scenario: Scenario, truth: Truth, data: SensorData, rng: np.random.Generator,
               stats: RecordStats) -> tuple[list[tuple[int, bytes]], list[tuple[float, int]]]:
    """Flight-controller messages as (arrival UNIX µs, packet), and the companion's TIMESYNC
    requests they answer as (send time s from start, ts1 ns)."""
    timing = scenario.timing
    clock = _FcClock(scenario)
    fc = _Packer(FC_SYSTEM_ID, FC_COMPONENT_ID, stats)
    companion_requests: list[tuple[float, int]] = []
    sends = fc_schedule(scenario, truth, data)
    # TIMESYNC: the companion asks every period; the FC answers when it receives the request.
    req_t = np.arange(0.5, truth.t[-1], timing.timesync_period_s)
    uplink = timing.fc_latency_ms * 1e-3 + rng.uniform(0.0, timing.fc_jitter_ms * 1e-3, len(req_t))
    for i, t_req in enumerate(req_t.tolist()):
        companion_requests.append((float(t_req), round((timing.start_unix_s + t_req) * 1e9)))
        t_rx = float(t_req + uplink[i])
        if clock.running(np.array([t_rx]))[0]:
            sends.append((t_rx, FC_TIMESYNC, i))
    sends.sort()

    mag_idx = np.searchsorted(data.mag_t, data.imu_t, side="right") - 1
    imu_boot = clock.boot_time(data.imu_t)
    packets: list[bytes] = []
    send_t = np.array([s[0] for s in sends])
    boot = clock.boot_time(send_t)
    for (_, kind, i), t_boot in zip(sends, boot, strict=True):
        if kind == FC_TIMESYNC:
            msg = mavlink.build_timesync(int(t_boot * 1e6) * 1000, companion_requests[i][1])
        else:
            sample_boot = float(imu_boot[i]) if kind == FC_IMU else 0.0
            msg = fc_message(kind, i, float(t_boot), data, sample_boot, int(mag_idx[i]) if kind == FC_IMU else 0)
        packets.append(fc.pack(msg))
    sizes = np.array([len(p) for p in packets], dtype=float)
    arrive = _fifo_arrivals(send_t, sizes, FC_LINK_BAUD, timing.fc_latency_ms * 1e-3,
                            timing.fc_jitter_ms * 1e-3, rng)
    records = [(_us(timing.start_unix_s, float(a)), p) for a, p in zip(arrive, packets, strict=True)]
    return records, companion_requests


def marvelmind_stream(scenario: Scenario, data: SensorData, rng: np.random.Generator,
                      stats: RecordStats) -> list[tuple[float, bytes]]:
    """Serial reads from the hedgehog: (read time s from start, bytes), chunked as a port delivers them."""
    timing = scenario.timing
    inst = scenario.installation
    c_mn = map_rotation(inst.map_yaw_deg).T
    origin = inst.origin_ned()
    addresses = [b.address for b in inst.beacons]
    mm_drift = 1.0 + timing.marvelmind_clock_drift_ppm * 1e-6
    bursts: list[tuple[float, bytes]] = []
    outage = _in_windows(data.us_t, scenario.faults.ultrasonic_outages)
    delay = np.clip(rng.normal(timing.marvelmind_latency_ms, timing.marvelmind_jitter_ms, len(data.us_t)),
                    0.2 * timing.marvelmind_latency_ms, None) * 1e-3
    last_fix = np.zeros(3)
    for k in np.flatnonzero(~outage):
        t_meas = float(data.us_t[k])
        stamp = round((t_meas + timing.marvelmind_booted_before_s) * 1000.0 * mm_drift) % (1 << 32)
        valid_ranges = [(addresses[j], round(float(data.us_ranges_m[k, j]) * 1000.0))
                        for j in range(min(4, len(addresses))) if math.isfinite(data.us_ranges_m[k, j])]
        slots = valid_ranges + [(0, 0)] * (4 - len(valid_ranges))
        frame = marvelmind.encode_raw_distances(inst.hedge_address, slots, stamp)
        flags = MM_FLAG_MS_TIMESTAMP
        if data.us_fix_valid[k]:
            last_fix = c_mn @ (data.us_fix_ned[k] - origin)
        else:
            flags |= MM_FLAG_NO_FIX
        x, y, z = (round(float(v) * 1000.0) for v in last_fix)
        frame += marvelmind.encode_hedge_position_mm(stamp, x, y, z, flags, inst.hedge_address)
        bursts.append((t_meas + float(delay[k]), frame))
        stats.add("marvelmind_measurements")
    beacons = [(b.address, *(round(v * 1000.0) for v in b.map_m)) for b in inst.beacons]
    for t in np.arange(0.25, float(data.us_t[-1]), timing.beacon_period_s):
        bursts.append((float(t), marvelmind.encode_beacon_positions_mm(beacons)))  # type: ignore[arg-type]
    for g in scenario.faults.serial_garbage:
        bursts.append((g.at_s, bytes(rng.integers(0, 256, g.n_bytes, dtype=np.uint8))))
    bursts.sort(key=lambda b: b[0])

    reads: list[tuple[float, bytes]] = []
    t_free = -math.inf
    for t_avail, data_bytes in bursts:
        pos = 0
        t_cursor = max(t_avail, t_free)
        while pos < len(data_bytes):
            n = int(rng.integers(1, SERIAL_READ_MAX + 1))
            chunk = data_bytes[pos:pos + n]
            pos += len(chunk)
            t_cursor += len(chunk) * 10.0 / MARVELMIND_BAUD + float(rng.uniform(0.0, 1e-3))
            reads.append((t_cursor, chunk))
        t_free = t_cursor
        stats.marvelmind_bytes += len(data_bytes)
    return reads


def flow_reads(data: SensorData, scenario: Scenario, rng: np.random.Generator) -> list[tuple[float, bytes]]:
    """SFM3000 reads (time s from start, 3 bytes): the invalid first read, then one per valid sample."""
    lat = scenario.timing.i2c_latency_ms * 1e-3
    t = data.flow_t + lat + rng.uniform(0.0, 0.2e-3, len(data.flow_t))
    reads = [(float(data.flow_t[0]), b"\xff\xff\xff")]
    reads.extend((float(t[k]), sfm3000.encode_measurement(int(data.flow_raw[k])))
                 for k in np.flatnonzero(data.flow_valid))
    return reads


def build_records(scenario: Scenario, truth: Truth, data: SensorData, seed_seq: np.random.SeedSequence,
                  ) -> tuple[list[tuple[int, bytes]], RecordStats]:
    """Every record of the recording, sorted by time: (UNIX µs, MAVLink packet)."""
    rng_fc, rng_mm, rng_flow = (np.random.default_rng(s) for s in seed_seq.spawn(3))
    stats = RecordStats()
    timing = scenario.timing
    records, requests = fc_records(scenario, truth, data, rng_fc, stats)
    companion = _Packer(FC_SYSTEM_ID, COMPANION_COMPONENT_ID, stats)
    # Companion-originated messages (recorded when sent or read), packed in time order so that
    # its sequence numbers run in order.
    own: list[tuple[float, int, mavlink.MavMessage]] = [
        (t, 0, mavlink.build_timesync(0, ts1)) for t, ts1 in requests
    ]
    for t in np.arange(0.0, truth.t[-1], 1.0):
        own.append((float(t) + 0.2, 1, mavlink.build_heartbeat_companion()))
    for t_read, chunk in marvelmind_stream(scenario, data, rng_mm, stats):
        for msg in mavlink_wire.tunnel_messages_for_serial(chunk):
            own.append((t_read, 2, msg))
    for t_read, read3 in flow_reads(data, scenario, rng_flow):
        own.append((t_read, 3, mavlink_wire.tunnel_message_for_sfm3000(read3)))
    own.sort(key=lambda o: (o[0], o[1]))
    for t, _, msg in own:
        records.append((_us(timing.start_unix_s, t), companion.pack(msg)))
    records.sort(key=lambda r: r[0])
    stats.n_records = len(records)
    return records, stats
