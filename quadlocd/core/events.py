"""Timestamped sensor events: the one vocabulary every producer emits.

Every event carries ``t``: its measurement instant on the run's estimation time base
(seconds; see :mod:`quadlocd.core`). Source timestamps are kept for diagnostics as
``t_source`` (seconds on the source's own clock, or None where the source has none).
Vectors are numpy arrays of shape (3,), SI units, in the frame their name says.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]


class Source(enum.StrEnum):
    """Aiding/sensor sources as named in summaries (interfaces.md section 4)."""

    IMU = "imu"
    BARO = "baro"
    MAG = "mag"
    FLOW = "flow"
    MARVELMIND = "marvelmind"


@dataclass(frozen=True, slots=True)
class ImuEvent:
    """One IMU sample: angular rate ``omega_b`` (rad/s) and specific force ``f_b`` (m/s^2), FRD."""

    t: float
    omega_b: Vec
    f_b: Vec
    t_source: float | None = None
    temperature_c: float | None = None


@dataclass(frozen=True, slots=True)
class MagEvent:
    """One magnetometer sample ``m_b`` in microtesla, body frame FRD, as delivered (uncalibrated)."""

    t: float
    m_b: Vec
    t_source: float | None = None


@dataclass(frozen=True, slots=True)
class BaroEvent:
    """One static-pressure sample in Pa (and the sensor's temperature in degC, if known)."""

    t: float
    pressure_pa: float
    temperature_c: float | None = None
    t_source: float | None = None


@dataclass(frozen=True, slots=True)
class FlowEvent:
    """One mass-flow sample in standard litres per minute (positive along the sensor arrow)."""

    t: float
    flow_slm: float
    raw: int | None = None


@dataclass(frozen=True, slots=True)
class RangesEvent:
    """Marvelmind raw distances: ``(beacon_address, distance_m)`` pairs from one hedgehog."""

    t: float
    hedge_address: int
    ranges: tuple[tuple[int, float], ...]
    t_source: float | None = None


@dataclass(frozen=True, slots=True)
class HedgePositionEvent:
    """Marvelmind's own position fix ``p_m`` (m) in the Marvelmind map frame (z up)."""

    t: float
    p_m: Vec
    hedge_address: int
    flags: int
    t_source: float | None = None


@dataclass(frozen=True, slots=True)
class BeaconPositionsEvent:
    """Stationary beacon positions in the map frame: ``{address: p_m (m)}``."""

    t: float
    beacons: dict[int, Vec] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class AttitudeEvent:
    """The flight controller's own attitude estimate (ZYX Euler, rad) and rates (rad/s)."""

    t: float
    roll: float
    pitch: float
    yaw: float
    rates_b: Vec
    t_source: float | None = None


class LandedState(enum.IntEnum):
    """MAVLink MAV_LANDED_STATE, as EXTENDED_SYS_STATE carries it (ArduCopter's land detector)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True, slots=True)
class VehicleStateEvent:
    """What the flight controller says of the vehicle at arrival time ``t``: ``armed`` (HEARTBEAT) or the
    land detector's ``landed`` state (EXTENDED_SYS_STATE); None where the message does not say."""

    t: float
    armed: bool | None = None
    landed: LandedState | None = None


SensorEvent = (
    ImuEvent
    | MagEvent
    | BaroEvent
    | FlowEvent
    | RangesEvent
    | HedgePositionEvent
    | BeaconPositionsEvent
    | AttitudeEvent
    | VehicleStateEvent
)
"""Anything a producer may push into the pipeline."""
