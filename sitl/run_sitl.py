#!/usr/bin/env python3
"""quadlocd against ArduPilot SITL (ArduCopter) on one machine, loopback only (sitl/README.md).

SITL started with ``sim_vehicle.py -v ArduCopter --no-mavproxy`` listens on three TCP ports of
127.0.0.1:

- 5760, SERIAL0: this script. SITL's SERIAL0 is ``tcp:0:wait``: SITL does not even start its
  physics until something connects there, so the script takes it (with MAVProxy running,
  MAVProxy would);
- 5762, SERIAL1: free, for a ground station to watch (``mavproxy.py --master tcp:127.0.0.1:5762``);
- 5763, SERIAL2: the daemon (``[mavlink] url``), the TELEM2 of configs/ardupilot-externalnav.parm,
  exactly as on the vehicle.

The script reads SITL's ground truth (SIM_STATE #108 and SIMSTATE #164, SITL-only messages)
on its own link, turns it into NED metres from the config origin (SITL's home) and from there
into the Marvelmind map frame, and writes what a hedgehog would send (0x0004 raw distances to
4 beacons and 0x0011 position, ~16 Hz, 40 ms behind the measurement, plus 0x0012 beacon
positions every 2 s) into a pseudo-terminal linked at WORKDIR/hedgehog. The daemon runs in this
process (same asyncio loop) with a config written for this room (WORKDIR/quadlocd-sitl.toml),
reads SITL's IMU, compass and barometer through its own link and sends VISION_POSITION_ESTIMATE
/ VISION_SPEED_ESTIMATE there. The mass-flow sensor is off (``[flow] enabled = false``): SITL has
no I2C bus with an SFM3000 on it; quadlocd's own harness (``quadlocd demo``, the tests) exercises
that sensor.

Then it waits until ArduPilot's EKF navigates on external navigation (EKF_STATUS_REPORT says
absolute horizontal position, GPS_GLOBAL_ORIGIN was received and LOCAL_POSITION_NED arrives),
sets GUIDED, arms, takes off to ``--height``, flies a square of side ``--square`` metres with
SET_POSITION_TARGET_LOCAL_NED, lands, and compares ArduPilot's LOCAL_POSITION_NED with SITL's
truth all along. Exit 0 when the square was flown within ``--tolerance``, 1 when not (or on a
runtime failure), 2 on bad usage.

The pure pieces (geodetic -> NED, NED -> Marvelmind frames, the config, the waypoints, the
verdict) are plain functions, tested in tests/unit/sitl/ without SITL.
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import contextlib
import json
import math
import os
import signal
import sys
import time
import tty
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Final, Literal, TextIO

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from sitl_figures import Sample, error_stats, fc_phase_stats, safety_figures, write_samples
from sitl_flow import SITL_FLOW_MODEL, FaultKind, FlowTruth, LiveSfm3000Bus, flow_config, wind_ned

from quadlocd.config import Config, config_from_dict, dump_toml
from quadlocd.core.errors import QuadlocdError
from quadlocd.core.frames import dcm_from_euler, map_rotation, ned_to_map, quat_from_euler
from quadlocd.core.outputs import NavSolution
from quadlocd.daemon import Daemon
from quadlocd.io.sdnotify import Notifier
from quadlocd.logsetup import setup_logging
from quadlocd.protocols import marvelmind
from quadlocd.protocols.mavlink import MavMessage, new_mav, raw_imu_to_events

Vec = NDArray[np.float64]
Vec3 = tuple[float, float, float]

# --- facts about ArduPilot (sources in sitl/README.md, "What this relies on") ---------------------

LOCATION_SCALING_FACTOR: Final = 0.011131884502145034
"""Metres per 1e-7 degree of latitude in ArduPilot's ``Location`` (a sphere of radius 6378100 m):
the flat earth SITL uses to turn its NED position into the latitude/longitude it reports."""
MIN_LONGITUDE_SCALE: Final = 0.01
"""ArduPilot's ``Location::longitude_scale`` never goes below this (near the poles)."""
COPTER_MODE_GUIDED: Final = 4
COPTER_MODE_LAND: Final = 9
TYPE_MASK_POSITION_ONLY: Final = (
    mavlink2.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
"""SET_POSITION_TARGET_LOCAL_NED ``type_mask``: x, y, z used; velocity, acceleration, yaw, yaw rate ignored."""

# --- the simulated installation ------------------------------------------------------------------

MARVELMIND_RATE_HZ: Final = 16.0
"""Update rate of the simulated hedgehog (4 beacons), Hz."""
MARVELMIND_LATENCY_S: Final = 0.040
"""Fixed delay of each hedgehog burst behind its measurement instant, s (``[marvelmind] latency_ms``)."""
BEACON_PERIOD_S: Final = 2.0
"""Period of the 0x0012 stationary-beacon frame, s."""
RANGE_NOISE_M: Final = 0.01
"""Standard deviation of the simulated ultrasonic range noise, m."""
MM_FLAG_MS_TIMESTAMP: Final = 0x02
"""Position flags bit 1: the timestamps count milliseconds."""
DAEMON_SYSTEM_ID: Final = 1
"""The daemon uses the vehicle's system id (SITL's SYSID_THISMAV default, protocols.md 4.6)."""
SCRIPT_SYSTEM_ID: Final = 255
SCRIPT_COMPONENT_ID: Final = 190
"""The script is a ground station (MAV_COMP_ID_MISSIONPLANNER)."""
AUTOPILOT_COMPONENT_ID: Final = 1
FORCE_DISARM_MAGIC: Final = 21196.0
"""MAV_CMD_COMPONENT_ARM_DISARM param2 that disarms even in flight (ArduPilot)."""
LOOPBACK_HOSTS: Final = ("127.0.0.1", "localhost")


@dataclass(frozen=True)
class Home:
    """SITL's home (``sim_vehicle.py --custom-location=LAT,LON,ALT,HDG``), also the daemon's ``[origin]``."""

    lat_deg: float
    lon_deg: float
    alt_m: float


def parse_home(text: str) -> Home:
    """``"LAT,LON,ALT"`` or ``"LAT,LON,ALT,HDG"`` (the heading is SITL's business) -> :class:`Home`."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (3, 4):
        raise ValueError(f"--home wants LAT,LON,ALT[,HDG] as given to sim_vehicle.py --custom-location, got {text!r}")
    lat, lon, alt = (float(p) for p in parts[:3])
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and math.isfinite(alt)):
        raise ValueError(f"--home {text!r}: latitude in [-90, 90], longitude in [-180, 180], finite altitude")
    return Home(lat, lon, alt)


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float, home: Home) -> Vec:
    """NED metres of a point from ``home``, flat earth as ArduPilot's ``Location`` computes it.

    North: degrees of latitude times :data:`LOCATION_SCALING_FACTOR` (per 1e-7 deg); east: the
    same scaled by the cosine of the mean latitude; down: ``home.alt_m - alt_m``. Over a room this
    inverts SITL's own NED -> latitude/longitude exactly; it differs from a WGS-84 flat earth by
    about 0.1 % (4 mm over 4 m).
    """
    d_lat_e7 = (lat_deg - home.lat_deg) * 1e7
    d_lon_deg = (lon_deg - home.lon_deg + 180.0) % 360.0 - 180.0
    scale = max(math.cos(math.radians(0.5 * (lat_deg + home.lat_deg))), MIN_LONGITUDE_SCALE)
    return np.array([d_lat_e7 * LOCATION_SCALING_FACTOR, d_lon_deg * 1e7 * LOCATION_SCALING_FACTOR * scale,
                     home.alt_m - alt_m])


@dataclass(frozen=True)
class Room:
    """The simulated Marvelmind installation: map frame, beacons (map metres, z up), hedgehog."""

    map_yaw_deg: float
    map_origin_ned_m: Vec3
    beacons: tuple[tuple[int, Vec3], ...]
    hedge_address: int = 5
    antenna_body_m: Vec3 = (0.0, 0.0, -0.10)

    def to_map(self, p_ned: Sequence[float] | Vec) -> Vec:
        """NED position (m, from the origin) -> map frame (m), with quadlocd's own conversion."""
        return ned_to_map(p_ned, self.map_yaw_deg, self.map_origin_ned_m)

    def contains(self, p_ned: Sequence[float] | Vec, margin_m: float = 0.5) -> bool:
        """True when the point's map x, y lie inside the beacons' bounding box, ``margin_m`` from its edges."""
        x, y, _ = self.to_map(p_ned)
        xs = [b[1][0] for b in self.beacons]
        ys = [b[1][1] for b in self.beacons]
        return bool(min(xs) + margin_m <= x <= max(xs) - margin_m and min(ys) + margin_m <= y <= max(ys) - margin_m)


def make_room(centre_ned: Vec3 = (2.0, 2.0, 0.0), size_m: float = 14.0, map_yaw_deg: float = 30.0) -> Room:
    """A square hall of side ``size_m`` with a beacon near each corner (heights 3.0-3.6 m, so the
    geometry also holds vertically), its map frame turned ``map_yaw_deg`` from north, the hall
    centre at NED ``centre_ned`` and the map's z = 0 at the origin's height."""
    half = 0.5 * size_m
    c_nm = map_rotation(map_yaw_deg)
    origin = np.asarray(centre_ned, dtype=float) - c_nm @ np.array([half, half, 0.0])
    lo, hi = 0.5, size_m - 0.5
    corners = ((lo, lo, 3.0), (hi, lo, 3.4), (hi, hi, 3.2), (lo, hi, 3.6))
    return Room(map_yaw_deg=map_yaw_deg, map_origin_ned_m=(float(origin[0]), float(origin[1]), float(origin[2])),
                beacons=tuple((i + 1, c) for i, c in enumerate(corners)))


def antenna_ned(p_ned: Sequence[float] | Vec, roll: float, pitch: float, yaw: float, lever_body_m: Vec3) -> Vec:
    """NED position of the hedgehog antenna: the vehicle position plus ``C_nb`` times the lever arm (FRD)."""
    return np.asarray(p_ned, dtype=float) + dcm_from_euler(roll, pitch, yaw) @ np.asarray(lever_body_m, dtype=float)


def hedgehog_ranges_m(p_antenna_ned: Sequence[float] | Vec, room: Room) -> list[tuple[int, float]]:
    """True distances (m) from the antenna to each beacon: ``(address, range)``."""
    p_m = room.to_map(p_antenna_ned)
    return [(a, float(np.linalg.norm(p_m - np.asarray(b, dtype=float)))) for a, b in room.beacons]


def marvelmind_frames(p_antenna_ned: Sequence[float] | Vec, room: Room, timestamp_ms: int, *,
                      range_noise_m: float = 0.0, rng: np.random.Generator | None = None) -> bytes:
    """One hedgehog burst, as ``recording.marvelmind_stream`` builds it: a 0x0004 frame with the
    ranges to (up to) 4 beacons in mm, then a 0x0011 position frame (map mm, flags: ms timestamps).

    ``range_noise_m`` > 0 adds Gaussian noise to each range (needs ``rng``); the position is exact.
    """
    if len(room.beacons) > 4:
        raise ValueError("a raw-distances frame has 4 slots")
    stamp = timestamp_ms % (1 << 32)
    slots = []
    for address, r_true in hedgehog_ranges_m(p_antenna_ned, room):
        r = r_true
        if range_noise_m > 0.0:
            if rng is None:
                raise ValueError("range noise needs a random generator")
            r += float(rng.normal(0.0, range_noise_m))
        slots.append((address, max(round(r * 1000.0), 0)))
    frame = marvelmind.encode_raw_distances(room.hedge_address, slots, stamp)
    x, y, z = (round(float(v) * 1000.0) for v in room.to_map(p_antenna_ned))
    return frame + marvelmind.encode_hedge_position_mm(stamp, x, y, z, MM_FLAG_MS_TIMESTAMP, room.hedge_address)


def beacon_frame(room: Room) -> bytes:
    """The 0x0012 frame with the stationary beacons' map positions in mm."""
    return marvelmind.encode_beacon_positions_mm(
        [(a, round(x * 1000.0), round(y * 1000.0), round(z * 1000.0)) for a, (x, y, z) in room.beacons])


@dataclass(frozen=True)
class MagSite:
    """The simulated Earth field at the site, as the daemon's ``[mag]`` wants it."""

    declination_deg: float
    field_ut: float
    inclination_deg: float


def mag_site(samples: Sequence[tuple[Sequence[float] | Vec, float, float, float]]) -> MagSite:
    """Declination, intensity and inclination from compass samples ``(m_b uT, roll, pitch, yaw)``
    taken with the true attitude (SITL's): the mean of ``C_nb m_b`` is the field in NED."""
    if not samples:
        raise ValueError("no compass samples")
    m_n = np.mean([dcm_from_euler(r, p, y) @ np.asarray(m, dtype=float) for m, r, p, y in samples], axis=0)
    horizontal = math.hypot(float(m_n[0]), float(m_n[1]))
    return MagSite(declination_deg=math.degrees(math.atan2(float(m_n[1]), float(m_n[0]))),
                   field_ut=float(np.linalg.norm(m_n)),
                   inclination_deg=math.degrees(math.atan2(float(m_n[2]), horizontal)))


def daemon_config_dict(*, home: Home, room: Room, hedgehog: Path, recordings: Path, mavlink_url: str,
                       mag: MagSite, flow: dict[str, Any] | None = None, speed_estimate: bool = True
                       ) -> dict[str, dict[str, Any]]:
    """The daemon's config for SITL, as TOML tables (only the keys that differ from the defaults).

    ``flow``: the ``[flow]`` table of a simulated SFM3000 (:func:`sitl_flow.flow_config`); None: no
    sensor. ``speed_estimate`` False: VISION_POSITION_ESTIMATE only (``--ekf-sources position-only``).
    """
    return {
        "origin": {"lat_deg": home.lat_deg, "lon_deg": home.lon_deg, "alt_m": home.alt_m},
        "mavlink": {"url": mavlink_url, "system_id": DAEMON_SYSTEM_ID, "component_id": 197},
        "marvelmind": {"enabled": True, "port": str(hedgehog), "map_yaw_deg": room.map_yaw_deg,
                       "map_origin_ned_m": list(room.map_origin_ned_m),
                       "antenna_body_m": list(room.antenna_body_m), "latency_ms": MARVELMIND_LATENCY_S * 1e3},
        "flow": flow if flow is not None else {"enabled": False},
        "mag": {"declination_deg": round(mag.declination_deg, 3), "field_ut": round(mag.field_ut, 3),
                "inclination_deg": round(mag.inclination_deg, 3)},
        "recording": {"enabled": True, "directory": str(recordings)},
        "output": {"vision_rate_hz": 30.0, "speed_estimate": speed_estimate},
    }


def daemon_config(**kwargs: Any) -> Config:
    """:func:`daemon_config_dict` validated by quadlocd's own loader."""
    return config_from_dict(daemon_config_dict(**kwargs), "sitl config")


def square_waypoints(start_ne: tuple[float, float], side_m: float, height_m: float) -> list[Vec3]:
    """The corners of the square, NED (z = -height), flown counter-clockwise seen from above the
    map: north ``side_m``, then east, then back south, then west to the start."""
    n0, e0 = start_ne
    d = -height_m
    return [(n0 + side_m, e0, d), (n0 + side_m, e0 + side_m, d), (n0, e0 + side_m, d), (n0, e0, d)]


def ekf_uses_extnav(flags: int) -> bool:
    """EKF_STATUS_REPORT flags of an EKF navigating on an absolute position (ext nav here)."""
    return bool(flags & mavlink2.EKF_POS_HORIZ_ABS) and not flags & (
        mavlink2.EKF_CONST_POS_MODE | mavlink2.EKF_UNINITIALIZED)


def position_target(target_system: int, target_component: int, time_boot_ms: int, p_ned: Vec3) -> MavMessage:
    """SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED (from the EKF origin), position only."""
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF, target_system, target_component, mavlink2.MAV_FRAME_LOCAL_NED,
        TYPE_MASK_POSITION_ONLY, p_ned[0], p_ned[1], p_ned[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def loopback_tcp(url: str) -> tuple[str, int]:
    """``tcp:127.0.0.1:PORT`` -> (host, port); anything that is not TCP on loopback is refused."""
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme != "tcp" or host not in LOOPBACK_HOSTS or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{url!r}: expected tcp:127.0.0.1:PORT (loopback only)")
    return host, int(port)


@dataclass
class ErrorStats:
    """Horizontal and vertical errors (m) of one estimate against the truth."""

    h: list[float] = field(default_factory=list)
    v: list[float] = field(default_factory=list)

    def add(self, est: Sequence[float] | Vec, truth: Sequence[float] | Vec) -> tuple[float, float]:
        eh = math.hypot(float(est[0]) - float(truth[0]), float(est[1]) - float(truth[1]))
        ev = abs(float(est[2]) - float(truth[2]))
        self.h.append(eh)
        self.v.append(ev)
        return eh, ev

    @property
    def n(self) -> int:
        return len(self.h)

    def describe(self) -> str:
        if not self.h:
            return "no samples"
        h, v = np.array(self.h), np.array(self.v)
        return (f"{self.n} samples: horizontal RMS {math.sqrt(float(np.mean(h * h))):.3f} m, "
                f"max {float(h.max()):.3f} m; vertical RMS {math.sqrt(float(np.mean(v * v))):.3f} m, "
                f"max {float(v.max()):.3f} m")


@dataclass(frozen=True)
class Corner:
    """One corner of the square: commanded, and where the truth was when ArduPilot said it was there."""

    target: Vec3
    reached: bool
    truth_error_m: float = math.nan


def judge(corners: Sequence[Corner], square: ErrorStats, tolerance_m: float, landed: bool) -> list[str]:
    """Why the flight failed (empty: it passed): every corner reached, with the truth within
    ``tolerance_m`` of it; ArduPilot's horizontal position never more than ``tolerance_m`` from
    the truth during the square; landed and disarmed at the end."""
    problems = []
    for i, c in enumerate(corners, 1):
        if not c.reached:
            problems.append(f"corner {i} not reached")
        elif not c.truth_error_m <= tolerance_m:
            problems.append(f"corner {i}: the vehicle was {c.truth_error_m:.2f} m from it (> {tolerance_m} m)")
    if not corners:
        problems.append("no square flown")
    if square.n == 0:
        problems.append("no LOCAL_POSITION_NED during the square")
    elif max(square.h) > tolerance_m:
        problems.append(f"ArduPilot's position was up to {max(square.h):.2f} m from the truth (> {tolerance_m} m)")
    if not landed:
        problems.append("did not land and disarm")
    return problems


REBOOT_RECOVERY_LIMIT_S: Final = 30.0
"""``--reboot-first``: EKF3 must be back on external navigation within this after the reboot, s."""


def safety_problems(figures: dict[str, Any], reboot_recovery_s: float | None) -> list[str]:
    """The safety failures among :func:`sitl_figures.safety_figures` (EKF3 claiming an absolute
    position while more than 3 m off) and the reboot's recovery time (s; None: no reboot,
    inf: never recovered)."""
    problems = []
    if figures["confident_while_wrong"]:
        problems.append("EKF3 claimed an absolute horizontal position while more than 3 m from the truth")
    if reboot_recovery_s is not None and not reboot_recovery_s <= REBOOT_RECOVERY_LIMIT_S:
        problems.append(f"back on external navigation {reboot_recovery_s:.1f} s after the reboot "
                        f"(> {REBOOT_RECOVERY_LIMIT_S:g} s)")
    return problems


@dataclass
class Outage:
    """``--outage-leg N --outage-s S``: the hedgehog is silent for ``duration_s`` from 1 s into leg ``leg``."""

    leg: int
    duration_s: float
    start: float | None = None
    """``time.monotonic()`` at which it starts, once leg ``leg`` has begun."""

    LEAD_S: ClassVar[float] = 1.0
    """Delay from the start of the leg to the start of the outage, s."""

    def begin_leg(self, leg: int, now: float) -> None:
        """Leg ``leg`` starts at ``now`` (monotonic s): schedules the outage if it is this one."""
        if leg == self.leg and self.start is None:
            self.start = now + self.LEAD_S

    def active(self, now: float) -> bool:
        """Whether the hedgehog is silent at ``now`` (monotonic s)."""
        return self.start is not None and self.start <= now < self.start + self.duration_s


# --- runtime: the link to SITL, the truth, the fake hedgehog ---------------------------------------


@dataclass(frozen=True)
class TruthSample:
    t: float
    """Arrival time at the script (UNIX s): taken as the measurement instant."""
    ned: Vec
    euler: tuple[float, float, float]
    vel: Vec = field(default_factory=lambda: np.zeros(3))
    """Velocity, NED m/s."""
    f_b: Vec = field(default_factory=lambda: np.zeros(3))
    """Specific force in FRD, m/s^2."""

    def position_at(self, t: float) -> Vec:
        """The position carried to ``t`` (UNIX s, shortly after :attr:`t`) with the velocity, NED m."""
        return self.ned + (t - self.t) * self.vel


class TruthHistory:
    """SITL's truth over the last seconds, by arrival time."""

    def __init__(self, keep_s: float = 10.0) -> None:
        self.keep_s = keep_s
        self._t: list[float] = []
        self._samples: list[TruthSample] = []

    def add(self, s: TruthSample) -> None:
        self._t.append(s.t)
        self._samples.append(s)
        cut = bisect.bisect_left(self._t, s.t - self.keep_s)
        if cut > 100:
            del self._t[:cut], self._samples[:cut]

    @property
    def latest(self) -> TruthSample | None:
        return self._samples[-1] if self._samples else None

    def position_at(self, t: float) -> Vec | None:
        """Truth position at ``t``, linearly interpolated; None outside the history."""
        i = bisect.bisect_left(self._t, t)
        if i == 0 or i >= len(self._t):
            return None
        a, b = self._samples[i - 1], self._samples[i]
        w = (t - a.t) / (b.t - a.t) if b.t > a.t else 0.0
        return a.ned + w * (b.ned - a.ned)


class SitlLink:
    """The script's MAVLink link to SITL: TCP on loopback, pymavlink's MAVLink 2 codec, asyncio streams."""

    def __init__(self, url: str, home: Home) -> None:
        self.url = url
        self.host, self.port = loopback_tcp(url)
        self.home = home
        self.mav = new_mav(SCRIPT_SYSTEM_ID, SCRIPT_COMPONENT_ID)
        self.target_system = 1
        self.truth = TruthHistory()
        self.custom_mode = -1
        self.armed = False
        self.last_heartbeat = 0.0
        self.ekf_flags = 0
        self.origin: tuple[float, float, float] | None = None
        self.local: tuple[float, Vec, Vec] | None = None
        """(arrival UNIX s, NED position, NED velocity) of the latest LOCAL_POSITION_NED."""
        self.on_local: Callable[[float, Vec, Vec], None] | None = None
        self.on_raw_imu: Callable[[float, MavMessage], None] | None = None
        self.on_truth: Callable[[TruthSample], None] | None = None
        self.texts: list[str] = []
        self.expecting_drop = False
        """True while SITL is asked to reboot: the end of the connection is not a failure."""
        self.dropped = asyncio.Event()
        """Set when an expected end of the connection came."""
        self._params: dict[str, asyncio.Future[float]] = {}
        self._simstate_e7: tuple[int, int] | None = None
        self._acks: dict[int, asyncio.Future[int]] = {}
        self._writer: asyncio.StreamWriter | None = None
        self._reader: asyncio.StreamReader | None = None
        self.lost: asyncio.Future[None] | None = None
        self._tasks: list[asyncio.Task[None]] = []

    async def connect(self, timeout_s: float, retry_s: float = 1.0) -> None:
        """Connect (retrying every ``retry_s`` while SITL starts) and wait for the autopilot's HEARTBEAT."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
                break
            except OSError as exc:
                if time.monotonic() > deadline:
                    raise QuadlocdError(f"cannot connect to SITL at {self.url}: {exc} (is SITL running?)"
                                        ) from None
                await asyncio.sleep(retry_s)
        self.mav.file = _StreamFile(self._writer)
        loop = asyncio.get_running_loop()
        if self.lost is None:
            self.lost = loop.create_future()
        self._tasks = [loop.create_task(self._read_loop(), name="sitl-read"),
                       loop.create_task(self._heartbeats(), name="sitl-heartbeat")]
        while self.last_heartbeat == 0.0:
            if time.monotonic() > deadline:
                raise QuadlocdError(f"{self.url}: connected, but no autopilot HEARTBEAT")
            await asyncio.sleep(0.1)

    async def _read_loop(self) -> None:
        assert self._reader is not None and self.lost is not None
        try:
            while True:
                data = await self._reader.read(65536)
                if not data:
                    raise ConnectionError("SITL closed the connection")
                t = time.time()
                for msg in self.mav.parse_buffer(data) or []:
                    self._dispatch(t, msg)
        except Exception as exc:  # OSError, the end of the stream, or a bug in a handler: the run ends
            if self.expecting_drop and isinstance(exc, OSError):  # ConnectionError is one
                self.dropped.set()
            elif not self.lost.done():
                self.lost.set_exception(QuadlocdError(f"{self.url}: link lost: {exc!r}"))

    async def _heartbeats(self) -> None:
        while True:
            with contextlib.suppress(OSError):
                self.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                                             0, 0, mavlink2.MAV_STATE_ACTIVE, 3))
            await asyncio.sleep(1.0)

    def send(self, msg: MavMessage) -> None:
        self.mav.send(msg)

    def close(self) -> None:
        self._close_connection()
        if self.lost is not None and not self.lost.done():
            self.lost.cancel()

    def _close_connection(self) -> None:
        for task in self._tasks:
            task.cancel()
        if self._writer is not None:
            self._writer.close()

    async def reconnect_after_reboot(self, timeout_s: float) -> None:
        """After SITL ended the connection for a reboot: forget what the old boot said, connect again."""
        self._close_connection()
        self.last_heartbeat = 0.0
        self.ekf_flags = 0
        self.origin = None
        self.local = None
        await self.connect(timeout_s, retry_s=0.1)
        self.expecting_drop = False
        self.dropped.clear()

    def _dispatch(self, t: float, msg: MavMessage) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        # ArduPilot routes other components' broadcasts (the daemon's, on SERIAL2) to us too.
        if msg.get_srcComponent() != AUTOPILOT_COMPONENT_ID:
            return
        if kind == "HEARTBEAT":
            if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                return
            self.target_system = msg.get_srcSystem()
            self.custom_mode = msg.custom_mode
            self.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            self.last_heartbeat = time.monotonic()
        elif kind == "SIMSTATE":
            self._simstate_e7 = (msg.lat, msg.lng)
        elif kind == "SIM_STATE":
            lat_e7, lon_e7 = getattr(msg, "lat_int", 0), getattr(msg, "lon_int", 0)
            if not (lat_e7 or lon_e7):  # firmware without the extension: float lat/lon are too coarse
                if self._simstate_e7 is None:
                    return
                lat_e7, lon_e7 = self._simstate_e7
            ned = geodetic_to_ned(lat_e7 * 1e-7, lon_e7 * 1e-7, msg.alt, self.home)
            sample = TruthSample(t, ned, (msg.roll, msg.pitch, msg.yaw), np.array([msg.vn, msg.ve, msg.vd]),
                                 np.array([msg.xacc, msg.yacc, msg.zacc]))
            self.truth.add(sample)
            if self.on_truth is not None:
                self.on_truth(sample)
        elif kind == "LOCAL_POSITION_NED":
            p = np.array([msg.x, msg.y, msg.z])
            v = np.array([msg.vx, msg.vy, msg.vz])
            self.local = (t, p, v)
            if self.on_local is not None:
                self.on_local(t, p, v)
        elif kind == "EKF_STATUS_REPORT":
            if msg.flags != self.ekf_flags:
                self.ekf_flags = msg.flags
                say(f"EKF_STATUS_REPORT flags 0x{msg.flags:04x} ({ekf_flag_names(msg.flags)})")
        elif kind == "GPS_GLOBAL_ORIGIN":
            if self.origin is None:
                say(f"GPS_GLOBAL_ORIGIN {msg.latitude * 1e-7:.7f}, {msg.longitude * 1e-7:.7f}, "
                    f"{msg.altitude * 1e-3:.2f} m")
            self.origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "STATUSTEXT":
            text = msg.text.rstrip("\x00")
            self.texts.append(text)
            say(f"FC: {text}")
        elif kind == "COMMAND_ACK":
            fut = self._acks.get(msg.command)
            if fut is not None and not fut.done() and msg.result != mavlink2.MAV_RESULT_IN_PROGRESS:
                fut.set_result(msg.result)
        elif kind == "RAW_IMU" and self.on_raw_imu is not None:
            self.on_raw_imu(t, msg)
        elif kind == "PARAM_VALUE":
            fut_p = self._params.get(msg.param_id)
            if fut_p is not None and not fut_p.done():
                fut_p.set_result(msg.param_value)

    async def command(self, command: int, *params: float, timeout_s: float = 1.5, attempts: int = 3) -> int | None:
        """COMMAND_LONG to the autopilot; the COMMAND_ACK result, None without one."""
        p = [*params, *[0.0] * (7 - len(params))]
        for confirmation in range(attempts):
            fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()
            self._acks[command] = fut
            self.send(mavlink2.MAVLink_command_long_message(self.target_system, AUTOPILOT_COMPONENT_ID, command,
                                                            confirmation, *p))
            with contextlib.suppress(TimeoutError):
                return await asyncio.wait_for(fut, timeout_s)
        return None

    async def set_param(self, name: str, value: float, timeout_s: float = 1.0, attempts: int = 2) -> bool:
        """PARAM_SET; True when ArduPilot answers with PARAM_VALUE equal to ``value`` (float32). A
        parameter the firmware lacks gets no answer: False."""
        for _ in range(attempts):
            fut: asyncio.Future[float] = asyncio.get_running_loop().create_future()
            self._params[name] = fut
            self.send(mavlink2.MAVLink_param_set_message(self.target_system, AUTOPILOT_COMPONENT_ID,
                                                         name.encode("ascii"), value, mavlink2.MAV_PARAM_TYPE_REAL32))
            with contextlib.suppress(TimeoutError):
                got = await asyncio.wait_for(fut, timeout_s)
                return bool(np.float32(got) == np.float32(value))
        return False

    async def set_interval(self, msg_id: int, hz: float) -> int | None:
        """MAV_CMD_SET_MESSAGE_INTERVAL on this link (ArduPilot keeps intervals per channel); hz <= 0 stops it."""
        interval = 1e6 / hz if hz > 0 else -1.0
        return await self.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval)

    async def set_mode(self, custom_mode: int, timeout_s: float = 5.0) -> bool:
        result = await self.command(mavlink2.MAV_CMD_DO_SET_MODE, float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                                    float(custom_mode))
        if result != mavlink2.MAV_RESULT_ACCEPTED:
            return False
        return await until(lambda: self.custom_mode == custom_mode, timeout_s)


class _StreamFile:
    """What pymavlink's ``MAVLink.send`` writes to."""

    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer

    def write(self, data: bytes) -> None:
        self.writer.write(bytes(data))


class PtyHedgehog:
    """A pty whose slave is symlinked at ``path`` (as quadlocd.sim.fake_devices.FakeHedgehog does)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.master: int | None = None
        self.slave: int | None = None
        self.bytes_written = 0
        self.bytes_dropped = 0

    def plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline
        os.set_blocking(master, False)
        self.master, self.slave = master, slave
        tmp = self.path.with_name(self.path.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.path)

    def unplug(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        for fd in (self.master, self.slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self.slave = None

    def write(self, data: bytes) -> None:
        if self.master is None:
            return
        try:
            n = os.write(self.master, data)
        except OSError:  # nobody reads and the buffer is full: lost, as on a real port
            n = 0
        self.bytes_written += n
        self.bytes_dropped += len(data) - n


async def hedgehog_task(link: SitlLink, pty: PtyHedgehog, room: Room, rng: np.random.Generator,
                        silent: Callable[[], bool]) -> None:
    """~16 Hz: the latest truth sample becomes a burst written :data:`MARVELMIND_LATENCY_S` after it.
    While ``silent()`` (an outage) nothing is written at all, beacon frames included."""
    loop = asyncio.get_running_loop()
    period = 1.0 / MARVELMIND_RATE_HZ
    next_beacons = 0.0
    last_used = 0.0
    while True:
        await asyncio.sleep(period)
        if silent():
            continue
        now = time.time()
        if now >= next_beacons:
            pty.write(beacon_frame(room))
            next_beacons = now + BEACON_PERIOD_S
        s = link.truth.latest
        if s is None or s.t == last_used or now - s.t > 0.2:
            continue  # no fresh truth: the hedgehog stays silent
        last_used = s.t
        p_ant = antenna_ned(s.ned, *s.euler, room.antenna_body_m)
        burst = marvelmind_frames(p_ant, room, round(s.t * 1000.0), range_noise_m=RANGE_NOISE_M, rng=rng)
        loop.call_later(max(s.t + MARVELMIND_LATENCY_S - time.time(), 0.0), _write_unless_silent, pty, burst, silent)


def _write_unless_silent(pty: PtyHedgehog, data: bytes, silent: Callable[[], bool]) -> None:
    if not silent():
        pty.write(data)


# --- the run -----------------------------------------------------------------------------------------

T0 = time.monotonic()


class _Console:
    """Where the script's lines go: stdout, or stderr when ``--json -`` takes stdout."""

    stream: TextIO = sys.stdout


def say(text: str) -> None:
    print(f"[{time.monotonic() - T0:7.1f} s] {text}", file=_Console.stream, flush=True)


def ekf_flag_names(flags: int) -> str:
    names = [name.removeprefix("EKF_").lower() for name, value in (
        ("EKF_ATTITUDE", mavlink2.EKF_ATTITUDE), ("EKF_VELOCITY_HORIZ", mavlink2.EKF_VELOCITY_HORIZ),
        ("EKF_VELOCITY_VERT", mavlink2.EKF_VELOCITY_VERT), ("EKF_POS_HORIZ_REL", mavlink2.EKF_POS_HORIZ_REL),
        ("EKF_POS_HORIZ_ABS", mavlink2.EKF_POS_HORIZ_ABS), ("EKF_POS_VERT_ABS", mavlink2.EKF_POS_VERT_ABS),
        ("EKF_CONST_POS_MODE", mavlink2.EKF_CONST_POS_MODE), ("EKF_UNINITIALIZED", mavlink2.EKF_UNINITIALIZED),
    ) if flags & value]
    return ", ".join(names) or "none"


async def until(condition: Callable[[], bool], timeout_s: float, poll_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        await asyncio.sleep(poll_s)
    return True


class Tracker:
    """Compares each LOCAL_POSITION_NED (and the daemon's own solutions) with the truth, per phase,
    and keeps each LOCAL_POSITION_NED as a :class:`sitl_figures.Sample`."""

    def __init__(self, link: SitlLink, silent: Callable[[], bool]) -> None:
        self.link = link
        self.silent = silent
        self.phase = "ground"
        self.fc: dict[str, ErrorStats] = {}
        self.daemon: dict[str, ErrorStats] = {}
        self.samples: list[Sample] = []
        self.daemon_mode = "starting"
        self._next_print = 0.0
        self._solutions = 0

    def on_local(self, t: float, p: Vec, v: Vec) -> None:
        del v
        s = self.link.truth.latest
        if s is None or t - s.t > 0.1 or self.phase == "ground":
            return
        truth = s.position_at(t)
        eh, ev = self.fc.setdefault(self.phase, ErrorStats()).add(p, truth)
        silent = self.silent()
        self.samples.append(Sample(time.monotonic() - T0, float(p[0]), float(p[1]), float(p[2]), float(truth[0]),
                                   float(truth[1]), float(truth[2]), self.link.ekf_flags, int(silent), self.phase))
        if t >= self._next_print:
            self._next_print = t + 1.0
            say(f"{self.phase:9s} FC N {p[0]:6.2f} E {p[1]:6.2f} D {p[2]:6.2f} | truth N {truth[0]:6.2f} "
                f"E {truth[1]:6.2f} D {truth[2]:6.2f} | error h {eh:.3f} v {ev:.3f} m | daemon {self.daemon_mode}"
                + (" | beacons silent" if silent else ""))

    def on_solution(self, sol: NavSolution) -> None:
        self.daemon_mode = str(sol.mode)
        self._solutions += 1
        if self._solutions % 10 or self.phase == "ground":
            return
        truth = self.link.truth.position_at(sol.t)
        if truth is not None:
            self.daemon.setdefault(self.phase, ErrorStats()).add(sol.p_n, truth)


EkfSources = Literal["full", "position-only"]
POSITION_ONLY_PARAMS: Final = (("EK3_SRC1_POSXY", 6.0), ("EK3_SRC1_VELXY", 0.0), ("EK3_SRC1_VELZ", 0.0),
                               ("EK3_SRC1_POSZ", 1.0), ("EK3_SRC1_YAW", 1.0), ("COMPASS_USE", 1.0))
"""``--ekf-sources position-only``: EKF3 takes only the horizontal position from quadlocd, the
height from the barometer and the yaw from the compass (fused again)."""
WIND_FROM_DEG: Final = 0.0
"""``--wind``: SITL's wind blows from this direction (SIM_WIND_DIR), degrees from north."""


@dataclass
class Options:
    sitl: str
    daemon_url: str
    home: Home
    square_m: float
    height_m: float
    tolerance_m: float
    accept_m: float
    workdir: Path
    ready_timeout_s: float
    seed: int
    speed_mps: float | None = None
    """Horizontal waypoint speed, m/s; None: the parameter files' (sitl.parm: 1 m/s)."""
    outage: Outage | None = None
    ekf_sources: EkfSources = "full"
    wind_mps: float | None = None
    """SITL's steady wind, m/s, from :data:`WIND_FROM_DEG`; None: SITL's own (none)."""
    flow_sim: bool = False
    flow_fail: FaultKind | None = None
    flow_fail_at_s: float = 0.0
    """Seconds into the outage at which ``flow_fail`` starts."""
    reboot_first: bool = False
    samples: Path | None = None
    json_out: Path | None = None
    """The JSON summary's file; ``-``: stdout (the script's lines then go to stderr)."""


@dataclass
class FlightResult:
    """What the flight got to, filled in as it goes (a failed run still has its part)."""

    start_ne: tuple[float, float] | None = None
    """Where the square starts (after the climb), NED m."""
    planned: list[Vec3] = field(default_factory=list)
    corners: list[Corner] = field(default_factory=list)
    landed: bool = False
    reboot_recovery_s: float | None = None
    """``--reboot-first``: reboot command to EKF3 back on external navigation, s."""


async def measure_mag_site(link: SitlLink, duration_s: float = 2.0) -> MagSite:
    """The field SITL's compass sees (RAW_IMU on this link) levelled with SITL's true attitude."""
    samples: list[tuple[Vec, float, float, float]] = []

    def on_raw_imu(t: float, msg: MavMessage) -> None:
        _, mag = raw_imu_to_events(msg, t)
        s = link.truth.latest
        if mag is not None and s is not None and abs(t - s.t) < 0.1:
            samples.append((mag.m_b, *s.euler))

    link.on_raw_imu = on_raw_imu
    await link.set_interval(mavlink2.MAVLINK_MSG_ID_RAW_IMU, 20.0)
    await asyncio.sleep(duration_s)
    link.on_raw_imu = None
    await link.set_interval(mavlink2.MAVLINK_MSG_ID_RAW_IMU, 0.0)
    if len(samples) < 10:
        raise QuadlocdError(f"only {len(samples)} compass samples from SITL's RAW_IMU (COMPASS_ENABLE 1 needed)")
    return mag_site(samples)


async def request_streams(link: SitlLink) -> None:
    """The truth, LOCAL_POSITION_NED and EKF_STATUS_REPORT on this link (again after a reboot)."""
    for msg_id, hz in ((mavlink2.MAVLINK_MSG_ID_SIM_STATE, 50.0), (mavlink2.MAVLINK_MSG_ID_SIMSTATE, 50.0),
                       (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0),
                       (mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 4.0)):
        result = await link.set_interval(msg_id, hz)
        if result != mavlink2.MAV_RESULT_ACCEPTED:
            say(f"SET_MESSAGE_INTERVAL {msg_id} {hz} Hz: result {result}")


async def set_params(link: SitlLink, params: Sequence[tuple[str, float]], *, any_of: bool = False) -> None:
    """PARAM_SET each; all must be taken (``any_of``: at least one, for names that differ between firmwares)."""
    taken = [name for name, value in params if await link.set_param(name, value)]
    for name, value in params:
        say(f"param {name} = {value:g}: {'set' if name in taken else 'NOT taken (unknown to this firmware?)'}")
    if not taken if any_of else len(taken) < len(params):
        raise QuadlocdError("ArduPilot did not take " + ", ".join(n for n, _ in params if n not in taken))


async def configure_sitl(link: SitlLink, opts: Options) -> None:
    """The options' parameters, by PARAM_SET before the EKF gets its origin (all take effect
    without a reboot: the EKF3 source parameters are read each time they are used, GUIDED reads
    the waypoint speed when it is entered)."""
    if opts.speed_mps is not None:
        await set_params(link, (("WPNAV_SPEED", round(opts.speed_mps * 100.0)), ("WP_SPD", opts.speed_mps)),
                         any_of=True)
    if opts.wind_mps is not None:
        # SIM_WIND_T 1: the same wind at every height (the default square law scales it down near the ground)
        await set_params(link, (("SIM_WIND_SPD", opts.wind_mps), ("SIM_WIND_DIR", WIND_FROM_DEG),
                                ("SIM_WIND_TURB", 0.0), ("SIM_WIND_T", 1.0)))
    if opts.ekf_sources == "position-only":
        await set_params(link, POSITION_ONLY_PARAMS)


def flow_truth(s: TruthSample, armed: bool) -> FlowTruth:
    """The flow model's view of one truth sample."""
    return FlowTruth(v_n=s.vel, q_nb=quat_from_euler(*s.euler), euler=s.euler, f_b=s.f_b, motors_on=armed)


async def fly(link: SitlLink, opts: Options, tracker: Tracker, result: FlightResult,
              on_leg: Callable[[int], None]) -> None:
    """GUIDED, arm, take off, the square, land; fills ``result``. ``on_leg(n)`` when leg n starts."""
    if not await link.set_mode(COPTER_MODE_GUIDED):
        raise QuadlocdError("ArduPilot refused GUIDED (no position estimate?)")
    say("mode GUIDED")
    deadline = time.monotonic() + 60.0
    while not link.armed:
        ack = await link.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        if ack == mavlink2.MAV_RESULT_ACCEPTED and await until(lambda: link.armed, 3.0):
            break
        if time.monotonic() > deadline:
            raise QuadlocdError("ArduPilot did not arm in 60 s (see the PreArm messages above)")
        await asyncio.sleep(2.0)
    say("armed")
    tracker.phase = "takeoff"
    ack = await link.command(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, opts.height_m)
    if ack != mavlink2.MAV_RESULT_ACCEPTED:
        raise QuadlocdError(f"takeoff refused (MAV_RESULT {ack})")
    if not await until(lambda: link.local is not None and -link.local[1][2] >= 0.9 * opts.height_m, 30.0):
        raise QuadlocdError(f"did not climb to {opts.height_m} m in 30 s")
    await asyncio.sleep(2.0)  # settle
    assert link.local is not None
    result.start_ne = (float(link.local[1][0]), float(link.local[1][1]))
    result.planned = square_waypoints(result.start_ne, opts.square_m, opts.height_m)
    t_boot = time.monotonic()
    tracker.phase = "square"
    for i, target in enumerate(result.planned, 1):
        say(f"corner {i}/4: N {target[0]:.2f} E {target[1]:.2f} D {target[2]:.2f}")
        on_leg(i)
        result.corners.append(await fly_to(link, target, opts.accept_m, round((time.monotonic() - t_boot) * 1e3),
                                           timeout_s=20.0 + opts.square_m / 0.5))
        if not result.corners[-1].reached:
            break
    tracker.phase = "land"
    if not await link.set_mode(COPTER_MODE_LAND):
        raise QuadlocdError("ArduPilot refused LAND")
    say("mode LAND")
    result.landed = await until(lambda: not link.armed, 60.0)
    if result.landed:
        say("landed and disarmed")
    else:  # on the ground outside the hall, or still descending after a flyaway: stop the motors
        say("still armed 60 s after LAND: forced disarm")
        await link.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM_MAGIC)
    tracker.phase = "ground"


async def fly_to(link: SitlLink, target: Vec3, accept_m: float, boot_ms: int, timeout_s: float) -> Corner:
    """Send the position target (again every second) until ArduPilot's estimate holds within
    ``accept_m`` of it, slower than 0.2 m/s, for a second; then note where the truth is."""
    deadline = time.monotonic() + timeout_s
    settled_since: float | None = None
    next_send = 0.0
    while time.monotonic() < deadline:
        now = time.monotonic()
        if now >= next_send:
            link.send(position_target(link.target_system, AUTOPILOT_COMPONENT_ID, boot_ms, target))
            next_send = now + 1.0
        if link.local is not None:
            _, p, v = link.local
            close = math.hypot(p[0] - target[0], p[1] - target[1]) <= accept_m and abs(p[2] - target[2]) <= 0.3
            slow = math.hypot(v[0], v[1]) < 0.2
            if close and slow:
                settled_since = settled_since or now
                if now - settled_since >= 1.0:
                    s = link.truth.latest
                    err = math.hypot(s.ned[0] - target[0], s.ned[1] - target[1]) if s is not None else math.nan
                    say(f"  reached; the truth is {err:.3f} m from the corner")
                    return Corner(target, True, err)
            else:
                settled_since = None
        await asyncio.sleep(0.05)
    say("  not reached in time")
    return Corner(target, False)


async def run(opts: Options) -> int:
    """The whole run; the exit code."""
    # The hall is centred on the square and big enough for it, beacons at its corners.
    room = make_room(centre_ned=(0.5 * opts.square_m, 0.5 * opts.square_m, 0.0), size_m=max(14.0, opts.square_m + 6.0))
    if not all(room.contains(c) for c in square_waypoints((0.0, 0.0), opts.square_m, opts.height_m)):
        say("the square leaves the simulated hall")
        return 2
    main_task = asyncio.current_task()
    assert main_task is not None
    for sig in (signal.SIGINT, signal.SIGTERM):  # both: LAND if armed, stop the daemon, remove the pty link
        asyncio.get_running_loop().add_signal_handler(sig, main_task.cancel)
    opts.workdir.mkdir(parents=True, exist_ok=True)
    link = SitlLink(opts.sitl, opts.home)
    try:
        return await _run_on(link, opts, room)
    finally:
        link.close()


async def _run_on(link: SitlLink, opts: Options, room: Room) -> int:
    """Everything after the link exists: preflight, the daemon and the hedgehog, the flight, the summary."""
    say(f"connecting to SITL at {opts.sitl} (SERIAL0) ...")
    await link.connect(60.0)
    say(f"autopilot system {link.target_system}: mode {link.custom_mode}, {'armed' if link.armed else 'disarmed'}")
    await request_streams(link)
    if not await until(lambda: link.truth.latest is not None, 10.0):
        say("no SIM_STATE from the autopilot: is this ArduPilot SITL?")
        return 1
    s = link.truth.latest
    assert s is not None
    say(f"truth at NED {s.ned[0]:.2f}, {s.ned[1]:.2f}, {s.ned[2]:.2f} m from --home "
        "(should be ~0: --home must equal SITL's --home / sim_vehicle.py --custom-location)")
    if math.hypot(s.ned[0], s.ned[1]) > 5.0:
        say("the vehicle is more than 5 m from --home: give --home the LAT,LON,ALT of SITL's home")
        return 2
    await configure_sitl(link, opts)
    mag = await measure_mag_site(link)
    say(f"SITL's field: declination {mag.declination_deg:.2f} deg, {mag.field_ut:.2f} uT, inclination "
        f"{mag.inclination_deg:.2f} deg")

    bus: LiveSfm3000Bus | None = None
    if opts.flow_sim:
        bus = LiveSfm3000Bus(wind_ned(opts.wind_mps or 0.0, WIND_FROM_DEG), np.random.default_rng(opts.seed + 1))
        flow_bus = bus
        link.on_truth = lambda sample: setattr(flow_bus, "latest", flow_truth(sample, link.armed))
    outage = opts.outage

    def silent() -> bool:
        return outage is not None and outage.active(time.monotonic())

    def on_leg(leg: int) -> None:
        if outage is None:
            return
        outage.begin_leg(leg, time.monotonic())
        if leg == outage.leg and outage.start is not None:
            say(f"  the hedgehog falls silent for {outage.duration_s:g} s from 1 s into this leg")
            if bus is not None and opts.flow_fail is not None:
                bus.fail_at(opts.flow_fail, outage.start + opts.flow_fail_at_s)

    log_file = (opts.workdir / "daemon.log").open("a", encoding="utf-8")
    setup_logging("info", "console", stream=log_file)
    pty = PtyHedgehog(opts.workdir / "hedgehog")
    cfg = daemon_config(home=opts.home, room=room, hedgehog=pty.path, recordings=opts.workdir / "recordings",
                        mavlink_url=opts.daemon_url, mag=mag,
                        flow=flow_config(SITL_FLOW_MODEL) if opts.flow_sim else None,
                        speed_estimate=opts.ekf_sources == "full")
    (opts.workdir / "quadlocd-sitl.toml").write_text(dump_toml(cfg), encoding="utf-8")
    tracker = Tracker(link, silent)
    link.on_local = tracker.on_local
    pty.plug()
    daemon = Daemon(cfg, bus_factory=bus.open if bus is not None else None, notifier=Notifier({}),
                    observer=tracker.on_solution)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    daemon_task = loop.create_task(daemon.run(stop), name="daemon")
    hedgehog = loop.create_task(hedgehog_task(link, pty, room, np.random.default_rng(opts.seed), silent),
                                name="hedgehog")
    say(f"daemon started: {opts.daemon_url} (SERIAL2), hedgehog {pty.path}, config "
        f"{opts.workdir / 'quadlocd-sitl.toml'}, log {opts.workdir / 'daemon.log'}"
        + (", SFM3000 simulated on its I2C bus" if bus is not None else ""))
    result = FlightResult()
    flight = loop.create_task(_flight(link, opts, tracker, result, on_leg), name="flight")
    failure: str | None = None
    try:
        assert link.lost is not None
        waiting: set[asyncio.Future[Any]] = {flight, link.lost, daemon_task}
        done, _ = await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
        if flight not in done:
            flight.cancel()
            for task in done:
                task.result()  # raises what ended the run
            raise QuadlocdError("the daemon stopped")
        flight.result()
    except asyncio.CancelledError:  # Ctrl-C: ask for LAND on the way out
        flight.cancel()
        if link.armed:
            with contextlib.suppress(Exception):
                link.send(mavlink2.MAVLink_command_long_message(
                    link.target_system, AUTOPILOT_COMPONENT_ID, mavlink2.MAV_CMD_DO_SET_MODE, 0,
                    float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(COPTER_MODE_LAND), 0, 0, 0, 0, 0))
        raise
    except Exception as exc:  # the flight's, the link's or the daemon's failure: land, then the summary
        failure = str(exc)
        say(f"FAILED: {exc}")
        if link.armed:
            with contextlib.suppress(Exception):
                await link.set_mode(COPTER_MODE_LAND)
    finally:
        stop.set()
        hedgehog.cancel()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(daemon_task, 5.0)
        pty.unplug()
        log_file.close()
    return summary(tracker, daemon, result, opts, bus, failure)


async def wait_extnav(link: SitlLink, tracker: Tracker, timeout_s: float) -> None:
    """Until EKF3 navigates on external navigation: absolute horizontal position, the origin
    known and LOCAL_POSITION_NED arriving; asks for GPS_GLOBAL_ORIGIN every 2 s until then."""
    deadline = time.monotonic() + timeout_s
    next_request = 0.0
    while True:
        local_fresh = link.local is not None and time.time() - link.local[0] < 1.0
        if ekf_uses_extnav(link.ekf_flags) and link.origin is not None and local_fresh:
            return
        if time.monotonic() > deadline:
            raise QuadlocdError(
                f"no external navigation after {timeout_s:.0f} s: EKF flags 0x{link.ekf_flags:04x} "
                f"({ekf_flag_names(link.ekf_flags)}), origin {'set' if link.origin else 'NOT set'}, daemon "
                f"{tracker.daemon_mode} (sitl/README.md, Troubleshooting)")
        if time.monotonic() >= next_request and link.origin is None:
            next_request = time.monotonic() + 2.0
            link.send(mavlink2.MAVLink_command_long_message(
                link.target_system, AUTOPILOT_COMPONENT_ID, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                float(mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN), 0, 0, 0, 0, 0, 0))
        await asyncio.sleep(0.2)


async def reboot_on_ground(link: SitlLink, tracker: Tracker) -> float:
    """Reboot SITL (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN 1), connect again, wait until EKF3 is back
    on external navigation; the seconds from the command to that."""
    say("rebooting SITL on the ground (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN 1) ...")
    link.expecting_drop = True
    t0 = time.monotonic()
    ack = await link.command(mavlink2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0, attempts=1)
    say(f"reboot command: MAV_RESULT {ack}")
    if not await until(link.dropped.is_set, 20.0):
        raise QuadlocdError("SITL did not close the connection in 20 s after the reboot command")
    await link.reconnect_after_reboot(60.0)
    say(f"connected again {time.monotonic() - t0:.1f} s after the reboot command")
    await request_streams(link)
    await wait_extnav(link, tracker, 60.0)
    elapsed = time.monotonic() - t0
    say(f"EKF3 back on external navigation {elapsed:.1f} s after the reboot command")
    return elapsed


async def _flight(link: SitlLink, opts: Options, tracker: Tracker, result: FlightResult,
                  on_leg: Callable[[int], None]) -> None:
    say("waiting for ArduPilot's EKF to use external navigation ...")
    await wait_extnav(link, tracker, opts.ready_timeout_s)
    say("ArduPilot navigates on quadlocd's external navigation")
    if opts.reboot_first:
        result.reboot_recovery_s = math.inf
        result.reboot_recovery_s = await reboot_on_ground(link, tracker)
    await asyncio.sleep(3.0)
    await fly(link, opts, tracker, result, on_leg)


def _finite_or_none(x: Any) -> Any:
    """JSON has no NaN/inf: those become null, recursively."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_or_none(v) for v in x]
    return x


def summary(tracker: Tracker, daemon: Daemon, result: FlightResult, opts: Options, bus: LiveSfm3000Bus | None,
            failure: str | None) -> int:
    """Prints the summary (and writes ``--samples`` / ``--json``); the exit code."""
    out = _Console.stream
    print("\n=== summary ===", file=out)
    for phase in ("takeoff", "square", "land"):
        if phase in tracker.fc:
            print(f"ArduPilot LOCAL_POSITION_NED vs truth, {phase:7s}: {tracker.fc[phase].describe()}", file=out)
    for phase in ("takeoff", "square", "land"):
        if phase in tracker.daemon:
            print(f"quadlocd's own solution vs truth,     {phase:7s}: {tracker.daemon[phase].describe()}", file=out)
    for i, c in enumerate(result.corners, 1):
        state = f"truth {c.truth_error_m:.3f} m from it" if c.reached else "NOT reached"
        print(f"corner {i} N {c.target[0]:6.2f} E {c.target[1]:6.2f}: {state}", file=out)
    st = daemon.stats
    print(f"daemon: {st.vision_sent} vision messages sent, origin sent {st.origin_sent}x / confirmed "
          f"{st.origin_confirmed}x, transitions: " + (", ".join(f"{k} {v}" for k, v in sorted(st.notices.items()))
                                                      or "none"), file=out)
    path = [result.start_ne, *[(c[0], c[1]) for c in result.planned]] if result.start_ne is not None else []
    corner_errors = [c.truth_error_m if c.reached else math.nan for c in result.corners]
    figures = safety_figures(tracker.samples, path, corner_errors, corner_limit_m=opts.tolerance_m) \
        if path else None
    if figures is not None:
        print("safety: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                     for k, v in figures.items()), file=out)
    if result.reboot_recovery_s is not None:
        print(f"reboot: back on external navigation after {result.reboot_recovery_s:.1f} s", file=out)
    problems = judge(result.corners, tracker.fc.get("square", ErrorStats()), opts.tolerance_m, result.landed)
    if figures is not None:
        problems += safety_problems(figures, result.reboot_recovery_s)
    if failure is not None:
        problems.insert(0, failure)
    if opts.samples is not None:
        write_samples(opts.samples, tracker.samples)
    if opts.json_out is not None:
        o = opts.outage
        doc = {
            "options": {"square_m": opts.square_m, "height_m": opts.height_m, "speed_mps": opts.speed_mps,
                        "ekf_sources": opts.ekf_sources, "wind_mps": opts.wind_mps, "wind_from_deg": WIND_FROM_DEG,
                        "flow": "sim" if opts.flow_sim else "off", "flow_fail": opts.flow_fail,
                        "flow_fail_at_s": opts.flow_fail_at_s, "reboot_first": opts.reboot_first},
            "start_ne": result.start_ne,
            "planned_corners": result.planned,
            "corners": [{"target": c.target, "reached": c.reached, "truth_error_m": c.truth_error_m}
                        for c in result.corners],
            "fc_vs_truth": fc_phase_stats(tracker.samples),
            "daemon_vs_truth": {k: error_stats(v.h, v.v) for k, v in tracker.daemon.items()},
            "outage": None if o is None else {
                "leg": o.leg, "duration_s": o.duration_s, "start_s": None if o.start is None else o.start - T0,
                "end_s": None if o.start is None else o.start + o.duration_s - T0},
            "flow_sensor": None if bus is None else {"reads": bus.reads, "errors": bus.errors},
            "reboot_recovery_s": result.reboot_recovery_s,
            "safety": figures,
            "daemon": {"vision_sent": st.vision_sent, "transitions": dict(st.notices)},
            "problems": problems,
            "passed": not problems,
        }
        text = json.dumps(_finite_or_none(doc), indent=1)
        if str(opts.json_out) == "-":
            print(text, flush=True)
        else:
            opts.json_out.write_text(text + "\n", encoding="utf-8")
    if problems:
        print("FAILED: " + "; ".join(problems), file=out)
        return 1
    print(f"passed: the {opts.square_m:g} m square was flown on external navigation within {opts.tolerance_m} m",
          file=out)
    return 0


def parse_args(argv: Sequence[str] | None = None) -> Options:
    p = argparse.ArgumentParser(description="Fly ArduPilot SITL on quadlocd's external navigation (sitl/README.md).")
    p.add_argument("--sitl", default="tcp:127.0.0.1:5760",
                   help="the script's link to SITL (SERIAL0, which SITL waits for); default %(default)s")
    p.add_argument("--daemon-url", default="tcp:127.0.0.1:5763",
                   help="the daemon's link to SITL, its [mavlink] url (SERIAL2 = TELEM2); default %(default)s")
    p.add_argument("--home", default="-35.363261,149.165230,584",
                   help="SITL's home LAT,LON,ALT[,HDG], as given to SITL (--home, or sim_vehicle.py "
                        "--custom-location); write --home=LAT,... (a negative latitude would read as an option); "
                        "default %(default)s (CMAC)")
    p.add_argument("--square", type=float, default=4.0, help="side of the square, m; default %(default)s")
    p.add_argument("--height", type=float, default=1.5, help="flight height above home, m; default %(default)s")
    p.add_argument("--speed", type=float, metavar="M/S",
                   help="horizontal waypoint speed, m/s (WPNAV_SPEED / WP_SPD by PARAM_SET); default: the "
                        "parameter files' (1 m/s)")
    p.add_argument("--tolerance", type=float, default=0.5,
                   help="largest horizontal error of ArduPilot's position and at the corners, m; default %(default)s")
    p.add_argument("--accept-radius", type=float, default=0.25,
                   help="a corner is reached when ArduPilot holds within this, m; default %(default)s")
    p.add_argument("--outage-leg", type=int, metavar="N",
                   help="the hedgehog falls silent from 1 s into leg N of the square (1-4; leg 1 = the first side)")
    p.add_argument("--outage-s", type=float, metavar="S", help="length of the outage, s (with --outage-leg)")
    p.add_argument("--ekf-sources", choices=("full", "position-only"), default="full",
                   help="full: the parameter files' EKF3 sources (ext nav position, velocity, yaw); position-only: "
                        "ext nav horizontal position, baro height, compass yaw, no velocity; default %(default)s")
    p.add_argument("--wind", type=float, metavar="M/S",
                   help=f"SITL's steady wind, m/s, from {WIND_FROM_DEG:g} deg, no turbulence; default: none")
    p.add_argument("--flow", choices=("off", "sim"), default="off",
                   help="sim: an SFM3000 on the daemon's I2C bus, fed from SITL's truth; default %(default)s")
    p.add_argument("--flow-fail", choices=("stuck", "dead"),
                   help="the flow sensor sticks at its last word (stuck) or stops answering (dead) in the outage")
    p.add_argument("--flow-fail-at", type=float, default=0.0, metavar="S",
                   help="seconds into the outage at which --flow-fail starts; default %(default)s")
    p.add_argument("--reboot-first", action="store_true",
                   help="reboot SITL on the ground once EKF3 navigates on quadlocd, wait until it does again, then fly")
    p.add_argument("--samples", type=Path, metavar="FILE", help="CSV, one row per LOCAL_POSITION_NED")
    p.add_argument("--json", type=Path, metavar="FILE", help="JSON summary; - for stdout (the lines go to stderr)")
    p.add_argument("--workdir", type=Path, default=Path("/tmp/quadlocd-sitl"),
                   help="pty link, config, daemon log and recordings; default %(default)s")
    p.add_argument("--ready-timeout", type=float, default=120.0,
                   help="wait this long for ArduPilot to use external navigation, s; default %(default)s")
    p.add_argument("--seed", type=int, default=1, help="seed of the range and flow noise; default %(default)s")
    a = p.parse_args(argv)
    try:
        home = parse_home(a.home)
        for url in (a.sitl, a.daemon_url):
            loopback_tcp(url)
    except ValueError as exc:
        p.error(str(exc))
    if a.sitl == a.daemon_url:
        p.error("--sitl and --daemon-url must be different SITL ports")
    if not (0.0 < a.square <= 10.0 and 0.5 <= a.height <= 3.0 and a.tolerance > 0.0 and a.accept_radius > 0.0):
        p.error("--square in (0, 10] m, --height in [0.5, 3] m (indoors), --tolerance and --accept-radius > 0")
    if a.speed is not None and not 0.1 <= a.speed <= 5.0:
        p.error("--speed in [0.1, 5] m/s")
    if (a.outage_leg is None) != (a.outage_s is None):
        p.error("--outage-leg and --outage-s go together")
    if a.outage_leg is not None and not (1 <= a.outage_leg <= 4 and a.outage_s > 0.0):
        p.error("--outage-leg in 1..4, --outage-s > 0")
    if a.wind is not None and not 0.0 <= a.wind <= 10.0:
        p.error("--wind in [0, 10] m/s")
    if a.flow_fail is not None and (a.flow != "sim" or a.outage_leg is None):
        p.error("--flow-fail needs --flow sim and an outage (--outage-leg, --outage-s)")
    if not a.flow_fail_at >= 0.0:
        p.error("--flow-fail-at >= 0")
    return Options(a.sitl, a.daemon_url, home, a.square, a.height, a.tolerance, a.accept_radius, a.workdir,
                   a.ready_timeout, a.seed, speed_mps=a.speed,
                   outage=Outage(a.outage_leg, a.outage_s) if a.outage_leg is not None else None,
                   ekf_sources=a.ekf_sources, wind_mps=a.wind, flow_sim=a.flow == "sim", flow_fail=a.flow_fail,
                   flow_fail_at_s=a.flow_fail_at, reboot_first=a.reboot_first, samples=a.samples, json_out=a.json)


def main(argv: Sequence[str] | None = None) -> int:
    opts = parse_args(argv)
    _Console.stream = sys.stderr if str(opts.json_out) == "-" else sys.stdout
    try:
        return asyncio.run(run(opts))
    except QuadlocdError as exc:
        say(f"FAILED: {exc}")
        return 1
    except (KeyboardInterrupt, asyncio.CancelledError):
        say("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
