"""Simulation scenarios: a TOML description of the hall, the installation, the flight and its faults.

Built-in scenarios are TOML files shipped in ``quadlocd/sim/scenarios/`` and read by the very
same parser as a user's file, so every built-in is also an example. The schema (all keys
optional unless noted; times in seconds from the start of the recording):

``name``, ``description``
``[installation]``: ``map_yaw_deg``, ``map_origin_ned_m`` (the Marvelmind map, as in the
    daemon config), ``beacons = [{address, map_m = [x, y, z]}]`` (map frame, z up),
    ``hedge_address``, ``antenna_body_m`` (FRD), ``flow_axis_body``, ``mps_per_slm``
    (the nominal duct factor written to the config), ``declination_deg``.
``[rates]``: ``grid_hz`` (truth), ``imu_hz``, ``mag_hz``, ``baro_hz``, ``flow_hz``,
    ``ultrasonic_hz``, ``attitude_hz``, ``truth_hz`` (rows of the truth CSV).
``[timing]``: clocks and latencies of the simulated links (see :class:`Timing`).
``[route]``: ``start_map_m = [x, y]``, ``start_yaw_deg``, ``takeoff_height_m``,
    ``ground_before_s``, ``ground_after_s``, ``repeat`` and ``items``: a list of tables, one of
    ``{goto = [x, y], height_m, speed_mps, heading_deg}`` (map-frame x, y; nose along the path, or with
    ``heading_deg`` (true north, like ``turn_deg``) held fixed: a PosHold pilot strafing),
    ``{hover_s}``, ``{turn_deg, rate_dps}`` (turn on the spot to a true heading) or
    ``{climb_m, speed_mps}``.
``[dynamics]``: overrides of :class:`quadlocd.sim.trajectory.Dynamics`.
``[sensors.imu|mag|baro|flow|ultrasonic]``: overrides of the sensor error models.
``[faults]``: ``ultrasonic_outages = [[t0, t1]]``, ``outlier_bursts = [{start_s, end_s,
    probability}]``, ``mag_zones = [{center_map_m = [x, y], radius_m, field_ned_ut}]``,
    ``flow_stuck = [[t0, t1]]``, ``flow_dead = [[t0, t1]]``, ``fc_reboots = [{at_s, gap_s}]``,
    ``serial_garbage = [{at_s, n_bytes}]``.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from quadlocd.core.errors import InputError
from quadlocd.core.frames import map_rotation, map_to_ned
from quadlocd.sim.route import Climb, Goto, Hover, Route, RouteItem, Turn

Vec3 = tuple[float, float, float]
Vec2 = tuple[float, float]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Beacon(_Model):
    """A stationary Marvelmind beacon: its address and map-frame position (m, z up)."""

    address: int = Field(ge=1, le=254)
    map_m: Vec3


def _default_beacons() -> list[Beacon]:
    # Four pillars 4 m high at the corners of a 20 m x 20 m hall (paper section 3.1).
    corners = [(0.5, 0.5), (19.5, 0.5), (19.5, 19.5), (0.5, 19.5)]
    return [Beacon(address=i + 1, map_m=(x, y, 4.0)) for i, (x, y) in enumerate(corners)]


class Installation(_Model):
    """The hall and the vehicle's sensor installation (the facts the daemon config describes)."""

    lat_deg: float = 51.0795
    lon_deg: float = -114.1337
    alt_m: float = 1100.0
    map_yaw_deg: float = 113.0
    map_origin_ned_m: Vec3 | None = None
    """NED of the map origin; default: the hall centre (map x = y = 10 m) is the NED origin."""
    hall_size_m: Vec2 = (20.0, 20.0)
    beacons: list[Beacon] = Field(default_factory=_default_beacons)
    hedge_address: int = Field(default=5, ge=1, le=254)
    antenna_body_m: Vec3 = (0.0, 0.0, -0.10)
    flow_axis_body: Vec3 = (1.0, 0.0, 0.0)
    mps_per_slm: float = 0.053
    declination_deg: float = 13.41
    """WMM2025 declination at the default origin (Calgary), deg east."""

    def origin_ned(self) -> np.ndarray:
        """NED position (m) of the map origin relative to the NED origin."""
        if self.map_origin_ned_m is not None:
            return np.array(self.map_origin_ned_m, dtype=float)
        centre = np.array([self.hall_size_m[0] / 2.0, self.hall_size_m[1] / 2.0, 0.0])
        return -map_rotation(self.map_yaw_deg) @ centre

    def map_to_ned(self, p_m: np.ndarray) -> np.ndarray:
        """Map-frame point (m) -> NED (m)."""
        return map_to_ned(p_m, self.map_yaw_deg, self.origin_ned())


class Rates(_Model):
    """Sample rates, Hz. Defaults are the paper's (section 3.1); sensor rates must divide ``grid_hz``."""

    grid_hz: int = Field(default=400, ge=50, le=2000)
    imu_hz: int = Field(default=50, ge=1, le=400)
    mag_hz: int = Field(default=100, ge=1, le=400)
    baro_hz: int = Field(default=100, ge=1, le=400)
    flow_hz: int = Field(default=100, ge=1, le=400)
    ultrasonic_hz: int = Field(default=100, ge=1, le=200)
    attitude_hz: int = Field(default=10, ge=1, le=400)
    truth_hz: int = Field(default=100, ge=1, le=2000)

    @model_validator(mode="after")
    def _divides_grid(self) -> Rates:
        for name in ("imu_hz", "mag_hz", "baro_hz", "flow_hz", "ultrasonic_hz", "attitude_hz", "truth_hz"):
            rate = getattr(self, name)
            if self.grid_hz % rate:
                raise ValueError(f"{name} = {rate} must divide grid_hz = {self.grid_hz}")
        return self


class Timing(_Model):
    """Clocks and link delays of the simulated installation."""

    start_unix_s: float = 1767225600.0
    """Companion-computer UNIX time of the first truth sample (2026-01-01T00:00:00Z)."""
    fc_booted_before_s: float = 42.0
    """How long the flight controller had been running when the recording starts, s."""
    fc_clock_drift_ppm: float = 18.0
    """Flight-controller crystal error relative to the companion clock (a few tens of ppm is usual)."""
    fc_latency_ms: float = 1.5
    """Minimum flight controller -> companion delay: UART at 921600 baud plus OS wake-up, ms."""
    fc_jitter_ms: float = 2.5
    """Extra delay, uniform in [0, jitter]: ArduPilot sends from its 400 Hz loop, ms."""
    marvelmind_latency_ms: float = 45.0
    """Marvelmind measurement-to-serial delay, ms (ultrasound flight time plus processing)."""
    marvelmind_jitter_ms: float = 6.0
    """Standard deviation of the Marvelmind delay, ms."""
    marvelmind_clock_drift_ppm: float = -25.0
    marvelmind_booted_before_s: float = 300.0
    i2c_latency_ms: float = 0.3
    """SFM3000 read duration (3 bytes at 100 kHz plus the ioctl), ms."""
    beacon_period_s: float = 5.0
    """Period of the stationary-beacon positions frame (0x0012), s."""
    timesync_period_s: float = 1.0
    """Period of the companion's TIMESYNC requests, s."""


class Window(_Model):
    """A time window [start_s, end_s) with an optional probability."""

    start_s: float
    end_s: float
    probability: float = Field(default=1.0, ge=0.0, le=1.0)


class MagZone(_Model):
    """A magnetically disturbed area: extra field (uT, NED) tapering to zero at ``radius_m``."""

    center_map_m: Vec2
    radius_m: float = Field(gt=0.0)
    field_ned_ut: Vec3


class Reboot(_Model):
    """A flight-controller reboot at ``at_s``: silence for ``gap_s``, then a new boot clock from zero."""

    at_s: float
    gap_s: float = Field(default=3.0, gt=0.0)


class Garbage(_Model):
    """``n_bytes`` random bytes injected into the Marvelmind serial stream at ``at_s``."""

    at_s: float
    n_bytes: int = Field(default=64, ge=1, le=100000)


class Faults(_Model):
    """Faults to inject (times from the start of the recording, s)."""

    ultrasonic_outages: list[Vec2] = Field(default_factory=list)
    outlier_bursts: list[Window] = Field(default_factory=list)
    mag_zones: list[MagZone] = Field(default_factory=list)
    flow_stuck: list[Vec2] = Field(default_factory=list)
    flow_dead: list[Vec2] = Field(default_factory=list)
    fc_reboots: list[Reboot] = Field(default_factory=list)
    serial_garbage: list[Garbage] = Field(default_factory=list)


class RouteSpec(_Model):
    """The flight plan (map-frame waypoints; see module docstring)."""

    start_map_m: Vec2 = (3.0, 3.0)
    start_yaw_deg: float = 0.0
    takeoff_height_m: float = Field(default=1.5, gt=0.2, le=3.5)
    ground_before_s: float = Field(default=20.0, ge=1.0)
    ground_after_s: float = Field(default=5.0, ge=0.0)
    repeat: int = Field(default=1, ge=1, le=1000)
    items: list[dict[str, Any]]


class Scenario(_Model):
    """A complete simulation scenario."""

    name: str = "custom"
    description: str = ""
    installation: Installation = Field(default_factory=Installation)
    rates: Rates = Field(default_factory=Rates)
    timing: Timing = Field(default_factory=Timing)
    route: RouteSpec
    dynamics: dict[str, float] = Field(default_factory=dict)
    sensors: dict[str, dict[str, Any]] = Field(default_factory=dict)
    faults: Faults = Field(default_factory=Faults)

    def build_route(self) -> Route:
        """The route in NED (metres from the origin), waypoints converted from the map frame."""
        inst = self.installation
        items: list[RouteItem] = []
        for idx, raw in enumerate(self.route.items):
            items.append(_route_item(raw, inst, idx))
        start = inst.map_to_ned(np.array([*self.route.start_map_m, 0.0]))
        return Route(
            start_north_m=float(start[0]),
            start_east_m=float(start[1]),
            start_yaw_deg=self.route.start_yaw_deg,
            items=items * self.route.repeat,
            ground_before_s=self.route.ground_before_s,
            ground_after_s=self.route.ground_after_s,
            takeoff_height_m=self.route.takeoff_height_m,
        )

    def beacons_ned(self) -> tuple[list[int], np.ndarray]:
        """Beacon addresses and their NED positions (B, 3), m."""
        inst = self.installation
        return [b.address for b in inst.beacons], np.array([inst.map_to_ned(np.array(b.map_m)) for b in inst.beacons])


_ITEM_KEYS = {
    "goto": {"goto", "height_m", "speed_mps", "heading_deg"},
    "hover_s": {"hover_s"},
    "turn_deg": {"turn_deg", "rate_dps"},
    "climb_m": {"climb_m", "speed_mps"},
}


def _route_item(raw: dict[str, Any], inst: Installation, idx: int) -> RouteItem:
    where = f"route.items[{idx}]"
    kinds = [k for k in _ITEM_KEYS if k in raw]
    if len(kinds) != 1:
        raise ValueError(f"{where}: expected exactly one of {sorted(_ITEM_KEYS)}, found keys {sorted(raw)}")
    kind = kinds[0]
    extra = set(raw) - _ITEM_KEYS[kind]
    if extra:
        raise ValueError(f"{where}: unknown key(s) {sorted(extra)} for a '{kind}' item")
    try:
        if kind == "goto":
            x, y = (float(v) for v in raw["goto"])
            p = inst.map_to_ned(np.array([x, y, 0.0]))
            height = float(raw.get("height_m", 1.5))
            speed = float(raw.get("speed_mps", 1.0))
            if not (0.2 <= height <= 3.5) or not (0.05 <= speed <= 5.0):
                raise ValueError("height_m must be in [0.2, 3.5] and speed_mps in [0.05, 5]")
            heading = raw.get("heading_deg")
            return Goto(float(p[0]), float(p[1]), height, speed, None if heading is None else float(heading))
        if kind == "hover_s":
            return Hover(float(raw["hover_s"]))
        if kind == "turn_deg":
            return Turn(float(raw["turn_deg"]), float(raw.get("rate_dps", 45.0)))
        return Climb(float(raw["climb_m"]), float(raw.get("speed_mps", 0.5)))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from exc


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with quadlocd."""
    folder = resources.files("quadlocd.sim") / "scenarios"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a scenario TOML file by path.

    Raises :class:`InputError` naming the file, the key and the problem.
    """
    path = Path(name_or_path)
    if name_or_path in builtin_names():
        source = f"built-in scenario '{name_or_path}'"
        text = (resources.files("quadlocd.sim") / "scenarios" / f"{name_or_path}.toml").read_text("utf-8")
    elif path.is_file():
        source = str(path)
        try:
            text = path.read_text("utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: cannot read scenario: {exc}") from exc
    else:
        raise InputError(
            f"{name_or_path}: no such scenario file, and not a built-in scenario "
            f"(built-ins: {', '.join(builtin_names())})"
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not valid TOML: {exc}") from exc
    return scenario_from_dict(data, source)


def scenario_from_dict(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a scenario given as a dict (parsed TOML)."""
    try:
        scenario = Scenario.model_validate(data)
        scenario.build_route()
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise InputError(f"{source}: {loc}: {err['msg']} (found {err.get('input')!r})") from exc
    except ValueError as exc:
        raise InputError(f"{source}: {exc}") from exc
    if not math.isfinite(scenario.timing.start_unix_s) or scenario.timing.start_unix_s < 1e9:
        raise InputError(f"{source}: timing.start_unix_s: expected a UNIX time after 2001")
    return scenario
