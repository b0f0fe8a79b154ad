"""Frozen parameters of the estimator, built once from the validated config by the composition roots.

Units follow :mod:`quadlocd.core` (SI; angles in rad here even where the config says deg).
Defaults are the paper's values (section 3.2) where it gives one, otherwise documented choices.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from quadlocd.estimation.process import ProcessNoise
from quadlocd.estimation.qc import QcParams
from quadlocd.estimation.state import Array
from quadlocd.estimation.strapdown import InsParams


class Strategy(enum.StrEnum):
    """The velocity strategies of the paper's section 3.2.4, plus the full system (interfaces.md)."""

    AHRS_INS = "ahrs-ins"
    FLOW_RAW = "flow-raw"
    VEL_RAW = "vel-raw"
    VEL_CALI = "vel-cali"
    VEL_CALI_QC = "vel-cali-qc"
    FULL = "full"

    @property
    def forward_velocity(self) -> bool:
        """Fuse the mass-flow forward speed."""
        return self is not Strategy.AHRS_INS

    @property
    def nhc(self) -> bool:
        """Fuse the lateral and vertical non-holonomic zeros."""
        return self not in (Strategy.AHRS_INS, Strategy.FLOW_RAW)

    @property
    def calibrated(self) -> bool:
        """Correct the flow speed by the calibration (paper eq. 10) before fusing it."""
        return self in (Strategy.VEL_CALI, Strategy.VEL_CALI_QC, Strategy.FULL)

    @property
    def quality_control(self) -> bool:
        """Re-weight the velocity update by height change and pitch (paper section 2.3.3)."""
        return self in (Strategy.VEL_CALI_QC, Strategy.FULL)

    @property
    def position_updates(self) -> bool:
        """Fuse ultrasonic positions or ranges (all others are pure dead reckoning)."""
        return self is Strategy.FULL


class HeadingSource(enum.StrEnum):
    """Where the heading update's yaw comes from (paper section 2.2 allows either)."""

    MAG = "mag"
    """The calibrated, tilt-compensated magnetometer heading of each update."""
    AHRS = "ahrs"
    """The AHRS heading: the gyro yaw rate fused with the magnetometer heading (the paper's choice)."""


class PositionSource(enum.StrEnum):
    """Which Marvelmind data the position update uses."""

    RANGES = "ranges"
    """Each raw range separately, with its own gate (needs the beacon positions frame)."""
    MULTILATERATION = "multilateration"
    """quadlocd's own Gauss-Newton fix from the ranges (paper section 2.4.1), fused as a position."""
    HEDGEHOG = "hedgehog"
    """The hedgehog's own position fix."""


@dataclass(frozen=True)
class EstimatorParams:
    """Everything the estimator needs (see module docstring)."""

    ins: InsParams
    noise: ProcessNoise = field(default_factory=ProcessNoise)
    strategy: Strategy = Strategy.FULL
    # Installation.
    antenna_body_m: Array = field(default_factory=lambda: np.array([0.0, 0.0, -0.10]))
    map_yaw_deg: float = 90.0
    map_origin_ned_m: Array = field(default_factory=lambda: np.zeros(3))
    flow_enabled: bool = True
    flow_axis_body: Array = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    flow_lever_body_m: Array = field(default_factory=lambda: np.zeros(3))
    mps_per_slm: float = 0.053
    flow_bias_mps: float = 0.0
    flow_scale_factor: float = 1.0
    online_flow_calibration: bool = True
    hard_iron_ut: Array = field(default_factory=lambda: np.zeros(3))
    soft_iron: Array = field(default_factory=lambda: np.eye(3))
    declination_rad: float = 0.0
    field_ut: float = 0.0
    """Expected field intensity at the site, uT (0: learn it: medians over the flight)."""
    inclination_rad: float = 0.0
    gyro_scale_uncertainty: float = 0.01
    """Unestimated gyro scale and cross-axis error (1 sigma): MPU-6000 class parts are specified to
    +-3 % scale and +-2 % cross-axis, and ArduPilot calibrates neither."""
    rate_error_tau_s: float = 5.0
    """Correlation time given to that rate-proportional attitude error, s (a turn lasts seconds)."""
    # Heading.
    heading_source: HeadingSource = HeadingSource.MAG
    heading_sigma_rad: float = math.radians(5.0)
    heading_update_hz: float = 2.0
    heading_floor_rad: float = math.radians(2.0)
    mag_norm_tolerance: float = 0.15
    """Reject a heading when |m| differs from the aligned field norm by more than this fraction."""
    mag_dip_tolerance_rad: float = math.radians(8.0)
    # Velocity.
    velocity_update_hz: float = 10.0
    sigma_lateral_mps: float = 0.2
    nhc_while_aided: bool = False
    aided_lateral_sigma_mps: float = 0.25
    drag_aiding: bool = True
    """``full``: learn the rotor drag while aided and fuse it in dead reckoning (:mod:`drag`)."""
    dead_reckoning_zeros: bool = False
    """``full``: fuse the non-holonomic zeros in dead reckoning too (the paper's strategies always do)."""
    velocity_gate_sigma: float = 5.0
    qc: QcParams = field(default_factory=QcParams)
    # Position.
    expect_position: bool = True
    """Wait (up to ``align_position_wait_s``) for an ultrasonic fix before initialising."""
    position_source: PositionSource = PositionSource.RANGES
    range_sigma_m: float = 0.05
    position_update_hz: float = 20.0
    position_sigma_m: float = 0.05
    gate_probability: float = 0.999
    dead_reckoning_timeout_s: float = 1.0
    dead_reckoning_velocity_error_mps: float = 0.08
    reinit_after_rejections_s: float = 5.0
    reacquire_after_s: float = 2.0
    inflate_period_s: float = 0.5
    inflate_position_m: float = 0.1
    inflate_velocity_mps: float = 0.1
    inflate_attitude_rad: float = math.radians(1.0)
    # Barometric height (full strategy).
    baro_height_update: bool = True
    baro_sigma_m: float = 0.15
    baro_update_hz: float = 5.0
    baro_offset_tau_s: float = 30.0
    baro_learn_sigma_m: float = 0.1
    baro_offset_sigma_m: float = 0.2
    """Error of the learned baro offset once learning stops (no ultrasonic height), m: the barometer's slowly
    varying errors (rotor wash with thrust, the board warming, HVAC) move its height by this much over the tens
    of seconds the offset averages. Without ultrasonic height its square (grown by ``baro_drift_m_per_min``) is
    added to the reported down variance: repeated baro updates do not average a common error away."""
    baro_drift_m_per_min: float = 0.2
    """Growth of that error after one minute without ultrasonic height, m (random walk: sqrt(minutes) times this)."""
    # Stillness (ZUPT/ZARU) and alignment.
    zupt: bool = True
    still_window_s: float = 1.0
    still_speed_mps: float = 0.15
    still_accel_std_mps2: float = 0.05
    still_gyro_std_radps: float = math.radians(0.5)
    align_min_s: float = 2.0
    align_position_wait_s: float = 10.0
    align_in_flight_s: float = 3.0
    """Without stillness but with ultrasonic fixes (a restart in flight), initialise after this long, s
    (without fixes, after 30 s)."""
    max_imu_gap_s: float = 0.5
    covariance_period_s: float = 0.02
    """IMU steps of the covariance are gathered over about this long and taken as one (and at each
    measurement), s: every step at 50 Hz, every 4th at 200 Hz; rows in between carry the last P."""
    imu_gap_bridge_s: float = 5.0
    """An IMU gap longer than ``max_imu_gap_s`` but at most this, while aided, is bridged, not a restart."""
    bridge_accel_mps2: float = 2.0
    """Acceleration an unseen manoeuvre may have during a bridged gap, m/s^2."""
    bridge_rate_radps: float = math.radians(30.0)
    """Turn rate an unseen manoeuvre may have during a bridged gap, rad/s."""
    # Initial uncertainties (1 sigma).
    init_sigma_attitude_rad: float = math.radians(2.0)
    init_sigma_heading_rad: float = math.radians(30.0)
    heading_reset_sigma_rad: float = math.radians(10.0)
    """Yaw sigma after a heading reset from the course over ground (:mod:`heading_check`)."""
    """The alignment heading may come from a disturbed spot (steel): start with a wide prior."""
    init_sigma_gyro_bias_radps: float = math.radians(0.3)
    init_sigma_accel_bias_mps2: float = 0.1
    init_sigma_velocity_mps: float = 0.05
    init_sigma_position_m: float = 0.1
    unknown_position_sigma_m: float = 100.0
