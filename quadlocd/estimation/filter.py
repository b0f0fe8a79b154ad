"""The estimator: a push API over the strapdown INS and the 15-state error-state EKF.

``Estimator.handle(event)`` takes sensor events in measurement-time order (the pipeline's
reorder buffer guarantees it) and returns outputs: a :class:`~quadlocd.core.outputs.NavSolution`
after every IMU sample and an :class:`~quadlocd.core.outputs.AidStatus` for every aiding
update. It has no I/O, no clock and no logging: it is deterministic.

When to fuse (this module) is kept apart from how (``measurements``, ``kalman``):

- **Alignment**: while still (accelerometer and gyro spread below thresholds) for
  ``align_min_s``: roll and pitch from the mean specific force, the gyro bias from the mean
  rate (minus the earth rate), heading from the calibrated, tilt-compensated magnetometer
  (its norm and dip start the disturbance check, which then follows their medians over the
  flight: the alignment spot may be near steel), position from the
  first ultrasonic fix (waiting up to ``align_position_wait_s`` for one). Every strategy starts
  from that fix; only ``full`` fuses ultrasonic data afterwards. Never still but with fixes (a
  restart in flight): after ``align_in_flight_s``, the velocity from the fixes' track, tilt sigma
  5 deg; with neither, after 30 s.
- **Propagation** at every IMU sample; aiding measurements are fused at their own time
  (the state is propagated to it with the latest IMU sample first).
- **Heading** from the magnetometer (or, with ``heading_source = ahrs``, from the AHRS that fuses
  the gyro yaw rate with the magnetometer, the paper's choice) at ``heading_update_hz``, skipped when the field's norm
  or dip says it is disturbed, gated by its innovation, and not fused while the filter's yaw
  uncertainty is already below ``heading_floor_rad`` (the magnetometer's errors indoors are
  correlated, so they cannot be averaged below that).
- **Velocity** at ``velocity_update_hz``: the mean mass-flow forward speed of the interval
  (raw or calibrated) and the lateral/vertical non-holonomic zeros, per strategy, each
  component gated; the paper's QC sets the forward and vertical noise. While ultrasonic
  updates are being fused (``full``, aided) the zeros are left out unless
  ``nhc_while_aided``: a quadrotor climbs and strafes, and the ranges observe that motion
  better than an assumption that it does not happen. Only the lateral zero stays, with a wide
  noise (``aided_lateral_sigma_mps``): it makes a grossly wrong heading observable from the
  direction of flight.
- **Position** (``full`` only): each range with its own gate, or a multilateration or
  hedgehog fix; a long run of rejections re-initialises the position from multilateration, and
  so does a self-consistent fix returning after an outage outside the filter's position gate.
- **Barometric height** (``full``): the offset between baro and NED height is learned slowly
  while the ultrasonic height is good, then every baro sample constrains the height. Four
  beacons at one height see height poorly near their plane; the barometer does not.
- **ZUPT/ZARU** while still and known to be on the ground (:mod:`ground`: the FC's land detector or
  armed state, or before the first take-off; never in flight), every strategy.
- **No zeros in dead reckoning with ``full``** (unless ``dead_reckoning_zeros``): in the loop with the
  flight controller a zero holds the sideways velocity the FC flies on at 0, so the real drift is never
  corrected and the zero cannot see it (docs/estimator.md; ArduCopter SITL: 8-16 m off the path in a 12 s
  outage with the flow on). The paper's dead-reckoning strategies keep them beside a flow reading (none
  with the flow disabled, dead, stuck -- 20 identical readings in a row while moving, then until the
  reading changes -- or silent in the interval).
- **Rotor drag** (``full``, :mod:`drag`): learned while aided, fused in dead reckoning as the body-axis
  ground velocity; the learned draft also turns the flow's air speed into a ground speed there.
- **The non-holonomic zeros check themselves** (:mod:`nhc_check`): each is fused only where the aided
  flight showed the body velocity along its axis to stay near zero, and while the state agrees with it.
- **Online flow calibration** (``full``): least squares of the raw flow speed against the
  EKF's own body-axis speed while ultrasonic updates are fused, in level, steady, forward flight.
"""

from __future__ import annotations

import math
import operator
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from quadlocd.core.errors import EstimatorDivergenceError
from quadlocd.core.events import (
    AttitudeEvent,
    BaroEvent,
    BeaconPositionsEvent,
    FlowEvent,
    HedgePositionEvent,
    ImuEvent,
    MagEvent,
    RangesEvent,
    SensorEvent,
    Source,
    VehicleStateEvent,
)
from quadlocd.core.frames import dcm_from_quat, earth_rate_n, map_to_ned, quat_from_euler, quat_from_rotvec, quat_mul
from quadlocd.core.outputs import AidStatus, Mode, NavSolution
from quadlocd.core.units import baro_height_m
from quadlocd.estimation import kalman
from quadlocd.estimation.ahrs import AhrsHeading, AhrsParams
from quadlocd.estimation.drag import EPOCH_S as _DRAG_EPOCH_S
from quadlocd.estimation.drag import DragLearner, drag_velocity
from quadlocd.estimation.flowcal import FlowCalibration, OnlineFlowCalibration
from quadlocd.estimation.gating import chi2_quantile, normal_quantile
from quadlocd.estimation.ground import GroundState
from quadlocd.estimation.heading_check import CourseHeadingCheck
from quadlocd.estimation.magcal import field_check, tilt_compensated_heading
from quadlocd.estimation.measurements import Measurement
from quadlocd.estimation.measurements.body_velocity import (
    body_velocity,
    level_axes_velocity,
    level_velocity,
    sensor_axes,
)
from quadlocd.estimation.measurements.heading import heading
from quadlocd.estimation.measurements.height import baro_height
from quadlocd.estimation.measurements.position import position
from quadlocd.estimation.measurements.ranges import beacon_ranges
from quadlocd.estimation.measurements.zero_velocity import zaru, zupt
from quadlocd.estimation.multilateration import multilaterate
from quadlocd.estimation.nhc_check import NhcCheck
from quadlocd.estimation.params import EstimatorParams, HeadingSource, PositionSource
from quadlocd.estimation.process import CovariancePropagator
from quadlocd.estimation.qc import HeightChangeDetector, forward_velocity_sigma, vertical_velocity_sigma
from quadlocd.estimation.state import BA, BG, DP, DV, N_STATES, PSI, Array, NominalState, correct
from quadlocd.estimation.strapdown import propagate

Output = NavSolution | AidStatus

_ZUPT_PERIOD_S = 0.1
_FLOW_MAX_AGE_S = 0.25
_MIN_RANGES = 3
_FLOW_STUCK_READS = 20
"""Identical flow readings in a row that mark the sensor as stuck while the vehicle moves (0.2 s at 100 Hz)."""
_FLOW_STUCK_SPEED_MPS = 0.3
"""Estimated speed above which a repeating flow reading is a stuck sensor (at rest it may repeat), m/s."""
_FRESH_FIX_S = 0.2
"""A position fused this recently counts as aided (the velocity update's zeros, the heading check, the online
flow calibration), s."""
_EXTRAPOLATE_MAX_S = 0.05
"""Aiding measurements up to this long after the latest IMU sample compare with an extrapolated state."""


@dataclass
class FusionCounters:
    """Measurement updates accepted (``fused``) and refused by the checks (``rejected``), by source."""

    fused: Counter[str] = field(default_factory=Counter)
    rejected: Counter[str] = field(default_factory=Counter)
    resets: Counter[str] = field(default_factory=Counter)
    nhc_skipped: Counter[str] = field(default_factory=Counter)
    """Non-holonomic zeros not fused because they did not hold (:mod:`nhc_check`), by axis."""


class _StillDetector:
    """Stillness from the spread of the last ``window_s`` of IMU samples (running sums: O(1) a sample).

    The sums are of ``d = [omega_b, f_b] - reference`` (rad/s, m/s^2; the reference is the first
    sample, which keeps the variance exact) and of ``d^2``, per axis, in floats.
    """

    def __init__(self, window_s: float, accel_std: float, gyro_std: float) -> None:
        self.window_s = window_s
        self.accel_var = accel_std**2
        self.gyro_var = gyro_std**2
        self.samples: deque[tuple[float, tuple[float, ...]]] = deque()
        """(t, d and d^2 (12,)) per sample in the window."""
        self._sums = [0.0] * 12
        self._ref: list[float] | None = None
        self.still_since: float | None = None

    def update(self, t: float, omega_b: Array, f_b: Array) -> bool:
        x = omega_b.tolist() + f_b.tolist()
        ref = self._ref
        if ref is None:
            ref = self._ref = x
        d0, d1, d2 = x[0] - ref[0], x[1] - ref[1], x[2] - ref[2]
        d3, d4, d5 = x[3] - ref[3], x[4] - ref[4], x[5] - ref[5]
        dd = (d0, d1, d2, d3, d4, d5, d0 * d0, d1 * d1, d2 * d2, d3 * d3, d4 * d4, d5 * d5)
        s = self.samples
        s.append((t, dd))
        sums = list(map(operator.add, self._sums, dd))
        while s and s[0][0] < t - self.window_s:
            sums = list(map(operator.sub, sums, s.popleft()[1]))
        self._sums = sums
        still = False
        n = len(s)
        if n >= 5 and t - s[0][0] >= 0.8 * self.window_s:
            m0, m1, m2, m3, m4, m5, q0, q1, q2, q3, q4, q5 = sums
            m0, m1, m2, m3, m4, m5 = m0 / n, m1 / n, m2 / n, m3 / n, m4 / n, m5 / n
            av, gv = self.accel_var, self.gyro_var
            # var = E[d^2] - E[d]^2 per axis; a NaN variance is not still.
            still = (q3 / n - m3 * m3 < av and q4 / n - m4 * m4 < av and q5 / n - m5 * m5 < av
                     and q0 / n - m0 * m0 < gv and q1 / n - m1 * m1 < gv and q2 / n - m2 * m2 < gv)
        if not still:
            self.still_since = None
        elif self.still_since is None:
            self.still_since = s[0][0]
        return still

    def means(self) -> tuple[Array, Array]:
        """Mean gyro rate and specific force over the window."""
        assert self._ref is not None
        n = max(1, len(self.samples))
        mean = [r + m / n for r, m in zip(self._ref, self._sums[:6], strict=True)]
        return np.array(mean[:3]), np.array(mean[3:])


class Estimator:
    """The push API: ``handle(event) -> outputs`` (see module docstring)."""

    def __init__(self, params: EstimatorParams) -> None:
        self.p = params
        self.counters = FusionCounters()
        self.reset_counter = 0
        self._cov = CovariancePropagator(params.ins, params.noise)
        self._omega_ie_n = earth_rate_n(params.ins.lat_rad)
        self._axes = sensor_axes(params.flow_axis_body)
        self._flow_lever = np.asarray(params.flow_lever_body_m, dtype=float)
        self._soft_iron = np.asarray(params.soft_iron, dtype=float)
        self._hard_iron = np.asarray(params.hard_iron_ut, dtype=float)
        self._antenna = np.asarray(params.antenna_body_m, dtype=float)
        self._flow_cal_config = FlowCalibration(params.flow_scale_factor, params.flow_bias_mps)
        self._online_cal = OnlineFlowCalibration()
        self._course_check = CourseHeadingCheck()
        a = self._axes[0]
        self._tube_azimuth = math.atan2(float(a[1]), float(a[0])) if math.hypot(a[0], a[1]) > 0.5 else None
        """Azimuth of the flow tube axis in the body's horizontal plane, rad (None: a near-vertical tube)."""
        self._heading_gate = normal_quantile(0.9973)
        self._range_gate = chi2_quantile(1, params.gate_probability)
        self._pos_gate = chi2_quantile(3, params.gate_probability)
        self._beacons: dict[int, Array] = {}
        self._beacon_rows: dict[tuple[int, ...], Array] = {}
        """NED positions (k, 3) of the beacons of an address tuple (cleared when the beacons change)."""
        self._still = _StillDetector(params.still_window_s, params.still_accel_std_mps2, params.still_gyro_std_radps)
        self._height_change: HeightChangeDetector | None = None
        self._baro_rate = _RateEstimator()
        self._alpha: float | None = None
        self._seen_marvelmind = False
        self._ground = GroundState()
        """Whether the vehicle stands on the ground (zero-motion updates only then); kept across restarts."""
        self._nhc = NhcCheck()
        """Where the non-holonomic zeros hold, learned while aided; kept across restarts."""
        self._drag = DragLearner()
        """The rotor drag and the draft, learned while aided (:mod:`drag`); kept across restarts."""
        self._drag_on = params.drag_aiding and params.strategy.position_updates
        """Whether the drag is learned and fused at all (``full`` with ``drag_aiding``)."""
        self._handlers: dict[type, Callable[[Any], list[Output]]] = {
            ImuEvent: self._imu, BeaconPositionsEvent: self._beacon_positions, BaroEvent: self._baro,
            AttitudeEvent: self._attitude, MagEvent: self._mag, FlowEvent: self._flow, RangesEvent: self._ranges,
            HedgePositionEvent: self._hedge, VehicleStateEvent: self._vehicle_state,
        }
        """Handler of each event type (``handle`` dispatches on the type)."""
        self._reset_runtime()

    # ------------------------------------------------------------------ state and lifecycle
    def _reset_runtime(self) -> None:
        self.mode = Mode.ALIGNING
        self.state = NominalState()
        self.P = np.eye(N_STATES)
        self.t: float | None = None
        self._last_imu: tuple[Array, Array] | None = None
        self._mag_recent: deque[tuple[float, Array]] = deque(maxlen=50)
        self._attitude_yaw: float | None = None
        self._last_fix: tuple[float, Array] | None = None
        self._recent_fixes: deque[tuple[float, Array]] = deque(maxlen=256)
        self._field_norm: float | None = None
        self._field_dip: float | None = None
        self._field_samples: deque[tuple[float, float]] = deque(maxlen=600)
        self._ahrs: AhrsHeading | None = None
        self._next_heading_t = -math.inf
        self._next_velocity_t = -math.inf
        self._next_zupt_t = -math.inf
        self._next_position_t = -math.inf
        self._flow_bucket: list[tuple[float, float]] = []
        self._flow_last = math.nan
        self._flow_repeats = 0
        self._flow_stuck = False
        self._last_position_t = -math.inf
        self._first_rejection_t: float | None = None
        self._aligning_since: float | None = None
        self._baro_offset: float | None = None
        self._baro_offset_t: float | None = None
        self._next_baro_t = -math.inf
        self._reject_share = 0.0
        self._next_inflate_t = -math.inf
        self._fix_consistent = False
        self._is_still = False
        self._cov.discard()
        self._cov_from_t = 0.0
        self._cov_imu_steps = 0
        self._last_imu_t: float | None = None
        self._course_check.clear()
        self._f_sum = np.zeros(3)
        self._f_count = 0
        self._drag_samples: list[tuple[Array, Array]] = []
        self._next_drag_t = -math.inf

    @property
    def initialised(self) -> bool:
        return self.mode is not Mode.ALIGNING

    def handle(self, event: SensorEvent) -> list[Output]:
        """Process one event (in measurement-time order) and return what it produced."""
        try:
            handler = self._handlers.get(type(event))
            return handler(event) if handler is not None else self._dispatch(event)
        except EstimatorDivergenceError:
            self._restart("divergence")
            return []

    def _restart(self, reason: str) -> None:
        self.counters.resets[reason] += 1
        was_initialised = self.initialised
        self._reset_runtime()
        if was_initialised:
            self.reset_counter += 1

    def _dispatch(self, event: SensorEvent) -> list[Output]:
        """An event whose type is not a key of ``_handlers``: a subclass of an event type."""
        handler = next((h for cls, h in self._handlers.items() if isinstance(event, cls)),
                       self._handlers[HedgePositionEvent])
        return handler(event)

    def _beacon_positions(self, ev: BeaconPositionsEvent) -> list[Output]:
        for address, p_m in ev.beacons.items():
            self._beacons[address] = map_to_ned(p_m, self.p.map_yaw_deg, self.p.map_origin_ned_m)
        self._beacon_rows.clear()
        return []

    def _vehicle_state(self, ev: VehicleStateEvent) -> list[Output]:
        self._ground.vehicle_state(ev)
        return []

    def _attitude(self, ev: AttitudeEvent) -> list[Output]:
        self._attitude_yaw = ev.yaw
        return []

    def _flow(self, ev: FlowEvent) -> list[Output]:
        if not (self.p.flow_enabled and math.isfinite(ev.flow_slm)):
            return []
        repeated = ev.flow_slm == self._flow_last
        self._flow_repeats = self._flow_repeats + 1 if repeated else 0
        self._flow_last = ev.flow_slm
        if self._flow_repeats >= _FLOW_STUCK_READS and float(np.linalg.norm(self.state.v_n)) > _FLOW_STUCK_SPEED_MPS:
            # A stuck sensor: a moving vehicle's flow reading never repeats to the bit (turbulence, 0.5 % noise).
            self._flow_stuck = True
        # Stuck until the reading changes, whatever the speed: a stuck reading once fused while the estimate was
        # slow held the estimate against the drag and tilted it (ArduCopter SITL, the flow stuck in an outage).
        self._flow_stuck = self._flow_stuck and repeated
        if self._flow_stuck:
            self.counters.rejected["flow_stuck"] += 1
            return []
        self._flow_bucket.append((ev.t, ev.flow_slm * self.p.mps_per_slm))
        return []

    # ------------------------------------------------------------------ alignment
    def _try_align(self, t: float) -> bool:
        """Initialise if the conditions hold (see module docstring); whether it did."""
        p = self.p
        if self._aligning_since is None:
            self._aligning_since = t
        since = self._still.still_since
        still_long = since is not None and t - since >= p.align_min_s
        waited = t - self._aligning_since
        # A restart in flight (the daemon restarted, a long IMU gap) cannot wait for stillness: with
        # ultrasonic fixes coming in, initialise after ``align_in_flight_s`` from the fixes' track.
        in_flight = not still_long and self._last_fix is not None and waited >= p.align_in_flight_s
        if not still_long and waited < 30.0 and not in_flight:
            return False
        if self._last_fix is None and waited < p.align_position_wait_s and self._expect_position():
            return False
        w_mean, f_mean = self._still.means()
        roll = math.atan2(-f_mean[1], -f_mean[2])
        pitch = math.atan2(f_mean[0], math.hypot(f_mean[1], f_mean[2]))
        yaw, sigma_yaw = self._initial_heading(t, roll, pitch)
        st = NominalState()
        st.q_nb = quat_from_euler(roll, pitch, yaw)
        c_nb = dcm_from_quat(st.q_nb)
        st.b_g = w_mean - c_nb.T @ self._omega_ie_n if still_long else np.zeros(3)
        P = np.zeros((N_STATES, N_STATES))
        sigma_v, sigma_tilt = p.init_sigma_velocity_mps, p.init_sigma_attitude_rad
        if not still_long:
            # Moving: the mean specific force holds the manoeuvre's acceleration too (a tilt error of a
            # few degrees); the velocity comes from the track of the recent fixes, if there is one.
            sigma_tilt = max(sigma_tilt, math.radians(5.0))
            track = self._fix_velocity(t)
            sigma_v = 1.0 if track is None else 0.3
            if track is not None:
                st.v_n = track
        if self._last_fix is not None:
            st.p_n = self._initial_fix(t, st.v_n) - c_nb @ self._antenna
            sp = p.init_sigma_position_m
        else:
            sp = p.unknown_position_sigma_m
        P[DP, DP] = np.eye(3) * sp**2
        P[DV, DV] = np.eye(3) * sigma_v**2
        P[PSI, PSI] = np.diag([sigma_tilt**2, sigma_tilt**2, sigma_yaw**2])
        P[BG, BG] = np.eye(3) * p.init_sigma_gyro_bias_radps**2
        P[BA, BA] = np.eye(3) * p.init_sigma_accel_bias_mps2**2
        self.state, self.P, self.t = st, P, t
        self.mode = Mode.AIDED if self._last_fix is not None and p.strategy.position_updates else Mode.DEAD_RECKONING
        self._last_position_t = t if self._last_fix is not None else -math.inf
        return True

    def _expect_position(self) -> bool:
        return self.p.expect_position or bool(self._beacons) or self._seen_marvelmind

    def _initial_heading(self, t: float, roll: float, pitch: float) -> tuple[float, float]:
        recent = [m for (tm, m) in self._mag_recent if tm >= t - 2.0]
        if recent:
            m = np.mean(recent, axis=0)
            yaw = tilt_compensated_heading(m, roll, pitch, self.p.declination_rad)
            self._field_norm = float(np.linalg.norm(m))
            _, _, dip = field_check(m, roll, pitch, expected_norm_ut=1.0, expected_dip_rad=0.0,
                                    tol_norm_ut=math.inf, tol_dip_rad=math.inf)
            self._field_dip = dip
            if self.p.field_ut > 0.0:
                self._field_norm, self._field_dip = self.p.field_ut, self.p.inclination_rad
                dip = self._field_dip
            if self.p.heading_source is HeadingSource.AHRS:
                self._ahrs = AhrsHeading(AhrsParams(
                    expected_norm_ut=self._field_norm, expected_dip_rad=dip, declination_rad=self.p.declination_rad,
                    tol_norm_ut=self.p.mag_norm_tolerance * self._field_norm, tol_dip_rad=self.p.mag_dip_tolerance_rad))
            if self.p.field_ut > 0.0 and not self._field_ok(m, roll, pitch):
                # Standing next to steel: the heading is unknown until an undisturbed field is seen.
                self.counters.rejected[Source.MAG] += 1
                return yaw, math.pi
            return yaw, self.p.init_sigma_heading_rad
        if self._attitude_yaw is not None:
            return self._attitude_yaw, self.p.init_sigma_heading_rad
        return 0.0, math.pi

    # ------------------------------------------------------------------ propagation
    def _imu(self, ev: ImuEvent) -> list[Output]:
        still = self._still.update(ev.t, ev.omega_b, ev.f_b)
        interval = math.inf if self._last_imu_t is None else ev.t - self._last_imu_t
        self._last_imu_t = ev.t
        if not self.initialised:
            self._last_imu = (ev.omega_b, ev.f_b)
            return [self._solution()] if self._try_align(ev.t) else []
        assert self.t is not None
        dt = ev.t - self.t
        if dt <= 0.0:
            self._last_imu = (ev.omega_b, ev.f_b)
            return []
        if dt > self.p.max_imu_gap_s:
            if dt <= self.p.imu_gap_bridge_s and self.mode is Mode.AIDED:
                self._flush_covariance()
                self._bridge_gap(ev, dt)
                return [self._solution()]
            self._restart("imu_gap")
            self._still.update(ev.t, ev.omega_b, ev.f_b)
            return []
        # The covariance runs at about 1 / covariance_period_s: every IMU step at 50 Hz, every 4th at 200 Hz.
        self._cov_imu_steps += 1
        self._propagate(ev.t, ev.omega_b, ev.f_b,
                        flush=(self._cov_imu_steps + 0.5) * interval >= self.p.covariance_period_s)
        if self._ahrs is not None:
            roll, pitch, _ = _euler(self.state.q_nb)
            self._ahrs.update_gyro(ev.t, ev.omega_b - self.state.b_g, roll, pitch)
        out: list[Output] = []
        self._nhc.rate(ev.t, float(ev.omega_b[2] - self.state.b_g[2]))
        # A steady IMU also means steady *flight*: a constant velocity in a straight line is as quiet as
        # standing still. Still means a quiet IMU, a small estimated speed, no airflow through the tube,
        # and the vehicle known to be on the ground (:mod:`ground`): never in flight.
        still = still and self._slow(ev.t) and self._ground.on_ground(ev.t)
        self._is_still = still
        if still and self.p.zupt and ev.t >= self._next_zupt_t:
            self._next_zupt_t = ev.t + _ZUPT_PERIOD_S
            out += self._zero_motion(ev)
        if self._drag_on:
            self._f_sum += ev.f_b
            self._f_count += 1
        if ev.t >= self._next_velocity_t:
            self._next_velocity_t = ev.t + 1.0 / self.p.velocity_update_hz
            if self._drag_on:
                out += self._drag_epoch(ev.t)
            out += self._velocity(ev.t, still)
        self._check_health(ev.t)
        out.append(self._solution())
        return out

    def _bridge_gap(self, ev: ImuEvent, dt: float) -> None:
        """Carry the aided solution across an IMU gap of ``dt`` s instead of restarting.

        A dropped link or a stalled host can lose a second of IMU data in flight; a restart would
        need the vehicle standing still to align again. Across the gap the position moves with the
        last velocity, and the covariance grows by what an unknown manoeuvre can do in that time:
        ``bridge_accel_mps2`` on position (a dt^2 / 2) and velocity (a dt), ``bridge_rate_radps`` on
        attitude (w dt, yaw capped at pi) — a vehicle standing still is taken to stay so (a tenth of
        that). The ultrasonic updates then pull the state back (re-acquisition if needed).
        """
        scale = 0.1 if self._is_still else 1.0
        a = scale * self.p.bridge_accel_mps2
        w = scale * self.p.bridge_rate_radps * dt
        self.state.p_n += self.state.v_n * dt
        grow = np.zeros(N_STATES)
        grow[DP] = (0.5 * a * dt * dt) ** 2
        grow[DV] = (a * dt) ** 2
        grow[PSI] = w * w
        grow[PSI.stop - 1] = min(w * w, math.pi ** 2)
        self.P[np.diag_indices(N_STATES)] += grow
        self.counters.resets["imu_gap_bridged"] += 1
        self._last_imu = (ev.omega_b, ev.f_b)
        self._still.update(ev.t, ev.omega_b, ev.f_b)
        self.t = ev.t

    def _slow(self, t: float) -> bool:
        """The estimated speed is below ``still_speed_mps`` and the recent flow speed (if any) too. The speed also
        feeds the take-off latch of :mod:`ground`, consulted only right after this, when the IMU is quiet."""
        speed = float(np.linalg.norm(self.state.v_n))
        self._ground.speed(speed)
        if speed > self.p.still_speed_mps:
            return False
        recent = [abs(v) for (tf, v) in self._flow_bucket if tf >= t - _FLOW_MAX_AGE_S]
        return not recent or max(recent) < 2.0 * self.p.still_speed_mps

    def _propagate(self, t: float, omega_b: Array, f_b: Array, flush: bool) -> None:
        """Strapdown step to ``t``; the covariance step too if ``flush``, else gathered (``_flush_covariance``)."""
        assert self.t is not None
        dt = t - self.t
        wx, wy, wz = omega_b.tolist()
        gx, gy, gz = self.state.b_g.tolist()
        wx, wy, wz = wx - gx, wy - gy, wz - gz
        rate = math.sqrt(wx * wx + wy * wy + wz * wz)
        extra = 0.0
        if rate > 0.05:
            # Unestimated gyro scale-factor and cross-axis errors turn rotation into attitude error:
            # modelled as extra attitude noise proportional to the rate, correlated over rate_error_tau_s.
            extra = (self.p.gyro_scale_uncertainty * rate) ** 2 * self.p.rate_error_tau_s
        # The covariance step linearises about the state at the start of the step: before the strapdown.
        cov = self._cov
        if not cov.pending_s:
            self._cov_from_t = self.t
        if flush:
            if cov.pending_s:
                cov.accumulate(self.state, f_b, dt, extra)
                self.P = cov.flush(self.P)
            else:
                self.P = cov.step(self.P, self.state, f_b, dt, extra)
            self._cov_imu_steps = 0
            if self.mode is Mode.DEAD_RECKONING:
                self._grow_dead_reckoning(self._cov_from_t, t)
        else:
            cov.accumulate(self.state, f_b, dt, extra)
        propagate(self.state, omega_b, f_b, dt, self.p.ins, prev=self._last_imu)
        self._last_imu = (omega_b, f_b)
        self.t = t

    def _advance_to(self, t: float) -> bool:
        """Bring the state to time ``t`` (an aiding measurement's) with the latest IMU sample."""
        if self.t is None or self._last_imu is None:
            return False
        if t - self.t > self.p.max_imu_gap_s:
            return False
        if t > self.t + 1e-6:
            omega, f = self._last_imu
            self._propagate(t, omega, f, flush=True)
        else:
            self._flush_covariance()
        return True

    def _state_at(self, t: float) -> NominalState | None:
        """The nominal state at an aiding measurement's time ``t``, or None if there is none to compare with.

        Within ``_EXTRAPOLATE_MAX_S`` of the latest IMU sample the position is carried forward with
        the velocity (``p + v (t - t_imu)``: what the acceleration adds is ``a dt^2 / 2``, 0.6 mm
        for 3 m/s^2 over a 20 ms sample interval, 4 mm at the 50 ms limit; the lever arm keeps the
        attitude of the IMU time) and the update corrects the state at the IMU sample, whose covariance is
        flushed; no extra strapdown and covariance step splits the IMU interval. Further off (a
        stalled IMU stream), the state is propagated to ``t`` with the latest IMU sample.
        """
        if self.t is None or self._last_imu is None:
            return None
        dt = t - self.t
        if dt > _EXTRAPOLATE_MAX_S:
            return self.state if self._advance_to(t) else None
        self._flush_covariance()
        st = self.state
        if dt <= 0.0:
            return st
        return NominalState(st.p_n + st.v_n * dt, st.v_n, st.q_nb, st.b_g, st.b_a)

    def _flush_covariance(self) -> None:
        """Apply the gathered covariance steps: P then holds at ``self.t``."""
        if self._cov.pending_s:
            assert self.t is not None
            self.P = self._cov.flush(self.P)
            self._cov_imu_steps = 0
            if self.mode is Mode.DEAD_RECKONING:
                self._grow_dead_reckoning(self._cov_from_t, self.t)

    def _check_health(self, t: float) -> None:
        d = self.P.diagonal().tolist()
        px, py, pz = self.state.p_n.tolist()
        # Every variance finite and positive: min and max are exact unless a NaN is there, which the sum shows.
        if not (min(d) > 0.0 and max(d) < math.inf) or math.isnan(sum(d)) \
                or not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)):
            raise EstimatorDivergenceError("covariance or state not finite")
        if self.p.strategy.position_updates and self.mode is Mode.AIDED \
                and t - self._last_position_t > self.p.dead_reckoning_timeout_s:
            self._flush_covariance()
            self.mode = Mode.DEAD_RECKONING
            self._grow_dead_reckoning(self._last_position_t, t)
        if max(d[0], d[1], d[2]) > 1e6:
            raise EstimatorDivergenceError("position uncertainty beyond 1 km")

    def _grow_dead_reckoning(self, t_from: float, t_to: float) -> None:
        """Horizontal position variance of the velocity-aiding errors the filter does not model.

        Flow and NHC errors are not white: an air draft, the flow calibration's residual, a heading
        error carry a velocity error that holds for many seconds, while the updates treat it as
        noise and shrink the velocity variance. As a consider state, an unestimated constant
        velocity error of sigma ``dead_reckoning_velocity_error_mps`` per horizontal axis since the
        last position fix adds ``sigma^2 (t - t_fix)^2`` to the north and east variances; the
        estimate itself is untouched (no position update in dead reckoning uses them).
        """
        t0 = self._last_position_t
        sigma = self.p.dead_reckoning_velocity_error_mps
        if not math.isfinite(t0) or sigma <= 0.0:
            return
        grow = sigma * sigma * ((t_to - t0) ** 2 - (max(t_from, t0) - t0) ** 2)
        if grow > 0.0:
            self.P[0, 0] += grow
            self.P[1, 1] += grow

    def _solution(self) -> NavSolution:
        assert self.t is not None
        st = self.state
        P = self.P.copy()
        if self.mode is not Mode.AIDED:
            P[2, 2] += self._baro_consider_variance()
        return NavSolution(
            t=self.t, p_n=st.p_n.copy(), v_n=st.v_n.copy(), q_nb=st.q_nb.copy(),
            euler=_euler(st.q_nb), P=P, mode=self.mode,
            since_position_s=self.t - self._last_position_t, reset_counter=self.reset_counter,
        )

    # ------------------------------------------------------------------ updates
    def _fuse_sequential(self, source: str, kind: str, t: float, m: Measurement,
                         gates: list[float]) -> AidStatus:
        """Fuse the components of ``m`` one at a time, each refused if |normalised innovation| > its gate."""
        self._flush_covariance()
        res = kalman.update_sequential(self.P, m.z, m.H, m.R.diagonal(), gates)
        fused_any = res.fused > 0
        rejected_any = res.fused < len(res.ratio)
        if fused_any:
            self.P = res.P
            correct(self.state, res.dx)
            self.counters.fused[source] += 1
        if rejected_any:
            self.counters.rejected[source] += 1
        return AidStatus(source, kind, t, tuple(res.innovation), tuple(res.variance), max(res.ratio), fused_any,
                         rejected_any)

    def _fuse_batch(self, source: str, kind: str, t: float, m: Measurement, nis_gate: float) -> AidStatus:
        self._flush_covariance()
        HP = m.H @ self.P
        S = HP @ m.H.T + m.R
        nis = float(m.z @ np.linalg.solve(S, m.z))
        ratio = nis / nis_gate
        fused = ratio <= 1.0
        if fused:
            res = kalman.update(self.P, m.z, m.H, m.R)
            self.P = res.P
            correct(self.state, res.dx)
            self.counters.fused[source] += 1
        else:
            self.counters.rejected[source] += 1
        return AidStatus(source, kind, t, tuple(m.z.tolist()), tuple(np.diag(S).tolist()), ratio, fused, not fused)

    def _zero_motion(self, ev: ImuEvent) -> list[Output]:
        z_v = zupt(self.state, 0.02)
        z_w = zaru(self.state, ev.omega_b, self._omega_ie_n, math.radians(0.05))
        m = Measurement(np.concatenate([z_v.z, z_w.z]), np.vstack([z_v.H, z_w.H]),
                        np.diag(np.concatenate([np.diag(z_v.R), np.diag(z_w.R)])))
        return [self._fuse_sequential(Source.IMU, "zupt", ev.t, m, [10.0] * 6)]

    def _mag(self, ev: MagEvent) -> list[Output]:
        m_cal = self._soft_iron @ (ev.m_b - self._hard_iron)
        self._mag_recent.append((ev.t, m_cal))
        if not self.initialised or ev.t < self._next_heading_t or self._field_norm is None:
            return []
        if not self._advance_to(ev.t):
            return []
        assert self._field_dip is not None
        roll, pitch, _ = _euler(self.state.q_nb)
        self._learn_field(m_cal, roll, pitch)
        if self._ahrs is not None:
            self._ahrs.update_mag(ev.t, m_cal, roll, pitch)
        ok = self._field_ok(m_cal, roll, pitch)
        self._next_heading_t = ev.t + 1.0 / self.p.heading_update_hz
        if not ok:
            self.counters.rejected[Source.MAG] += 1
            return [AidStatus(Source.MAG, "heading", ev.t, (), (), math.inf, False, True)]
        if self._is_still:
            # Standing still, every reading sees the same local field (and the same steel): the
            # alignment has used it once; repeating it would only make a possibly wrong heading confident.
            return []
        if self.P[8, 8] < self.p.heading_floor_rad**2:
            # Indoor field errors are correlated over metres and minutes: averaging more headings would
            # make the filter believe its yaw better than the magnetometer can ever tell it.
            return []
        sigma = self.p.heading_sigma_rad
        if self._ahrs is not None:
            if not self._ahrs.initialised:
                return []
            yaw = self._ahrs.yaw
            sigma = max(sigma, math.sqrt(self._ahrs.yaw_var))
        else:
            yaw = tilt_compensated_heading(m_cal, roll, pitch, self.p.declination_rad)
        m = heading(self.state, yaw, sigma)
        return [self._fuse_sequential(Source.MAG, "heading", ev.t, m, [self._heading_gate])]

    def _field_ok(self, m_cal: Array, roll: float, pitch: float) -> bool:
        """Whether the field's norm and dip match the undisturbed field (see ``_learn_field``)."""
        assert self._field_norm is not None and self._field_dip is not None
        ok, _, _ = field_check(m_cal, roll, pitch, expected_norm_ut=self._field_norm,
                               expected_dip_rad=self._field_dip,
                               tol_norm_ut=self.p.mag_norm_tolerance * self._field_norm,
                               tol_dip_rad=self.p.mag_dip_tolerance_rad)
        return ok

    def _learn_field(self, m_cal: Array, roll: float, pitch: float) -> None:
        """The undisturbed field's norm and dip: medians over the flight, not the alignment spot's.

        Steel disturbs the field locally; where the vehicle stood at alignment may be such a spot.
        Over the positions a flight visits, the median norm and dip approach the earth's field.
        """
        _, norm, dip = field_check(m_cal, roll, pitch, expected_norm_ut=1.0, expected_dip_rad=0.0,
                                   tol_norm_ut=math.inf, tol_dip_rad=math.inf)
        if self.p.field_ut > 0.0:
            return
        self._field_samples.append((norm, dip))
        if len(self._field_samples) >= 20 and len(self._field_samples) % 10 == 0:
            arr = np.array(self._field_samples)
            self._field_norm = float(np.median(arr[:, 0]))
            self._field_dip = float(np.median(arr[:, 1]))

    def _baro(self, ev: BaroEvent) -> list[Output]:
        rate = self._baro_rate.update(ev.t)
        if rate is not None:
            if self._height_change is None:
                self._height_change = HeightChangeDetector(self.p.qc, rate)
            self._alpha = self._height_change.update(ev.t, ev.pressure_pa)
        self._ground.baro_height(baro_height_m(ev.pressure_pa))
        if not (self.initialised and self.p.strategy.position_updates and self.p.baro_height_update):
            return []
        at = self._state_at(ev.t)
        if at is None:
            return []
        h = baro_height_m(ev.pressure_pa)
        # The offset between barometric and NED height drifts with the weather and the HVAC: learn it
        # slowly while the ultrasonic height is good, hold it otherwise.
        if self.mode is Mode.AIDED and self.P[2, 2] < self.p.baro_learn_sigma_m**2:
            sample = h + float(at.p_n[2])
            if self._baro_offset is None or self._baro_offset_t is None:
                self._baro_offset = sample
            else:
                gain = min(1.0, (ev.t - self._baro_offset_t) / self.p.baro_offset_tau_s)
                self._baro_offset += gain * (sample - self._baro_offset)
            self._baro_offset_t = ev.t
        if self._baro_offset is None or ev.t < self._next_baro_t:
            return []
        self._next_baro_t = ev.t + 1.0 / self.p.baro_update_hz
        m = baro_height(at, h, self._baro_offset, self.p.baro_sigma_m)
        return [self._fuse_sequential(Source.BARO, "height", ev.t, m, [self.p.velocity_gate_sigma])]

    def _baro_consider_variance(self) -> float:
        """Variance (m^2) the reported height lacks while only the barometer holds it, 0 otherwise.

        The baro updates treat each sample's error as independent, which is right for the gain (the
        white part averages) but not for the error: most of it is common to all of them, the learned
        offset's own error, ``baro_offset_sigma_m``, which grows as a random walk by
        ``baro_drift_m_per_min`` after one minute since the offset was last learned. A consider term,
        like the horizontal dead-reckoning growth: added to the reported down variance only; the
        filter's own covariance, its gains and its estimate are untouched.
        """
        if self.mode is Mode.AIDED or self._baro_offset_t is None or self.t is None:
            return 0.0
        p = self.p
        since_min = max(0.0, self.t - self._baro_offset_t) / 60.0
        return p.baro_offset_sigma_m ** 2 + p.baro_drift_m_per_min ** 2 * since_min

    def _flow_calibration(self) -> FlowCalibration | None:
        if not self.p.strategy.calibrated:
            return None
        if self.p.strategy.position_updates and self.p.online_flow_calibration:
            fit = self._online_cal.estimate()
            if fit.calibration is not None:
                return fit.calibration
        return self._flow_cal_config

    def _aided(self, t: float) -> bool:
        """Fixes are being fused now: in the second before an outage is declared the ranges are gone already."""
        return self.mode is Mode.AIDED and t - self._last_position_t <= _FRESH_FIX_S

    def _drag_epoch(self, t: float) -> list[Output]:
        """At each velocity-update time: collect the state for the drag epoch; at its end learn the drag while
        aided, or fuse it in dead reckoning (:mod:`drag`)."""
        c_nb = dcm_from_quat(self.state.q_nb)
        self._drag_samples.append((c_nb.T @ self.state.v_n, c_nb))
        if t < self._next_drag_t:
            return []
        self._next_drag_t = t + _DRAG_EPOCH_S
        f_mean = self._f_sum / max(self._f_count, 1)
        v_b = np.mean([v for v, _ in self._drag_samples], axis=0)
        c_mean = np.mean([c for _, c in self._drag_samples], axis=0)
        self._f_sum = np.zeros(3)
        self._f_count = 0
        self._drag_samples.clear()
        if self._ground.on_ground(t):
            return []
        if self._aided(t):
            self._drag.add(t, f_mean - self.state.b_a, v_b, c_mean)
            return []
        if not self._drag.ready():
            return []
        m = drag_velocity(self._drag, f_mean, self.state.b_a, v_b, c_nb, self.state.v_n)
        return [self._fuse_sequential("drag", "velocity", t, m, [self.p.velocity_gate_sigma] * 2)]

    def _wind_along_tube(self, c_nb: Array) -> float:
        """The learned draft's component along the flow tube (m/s; 0 before the drag fit is ready)."""
        if not (self._drag_on and self._drag.ready()):
            return 0.0
        w = self._drag.wind_n()
        return float(self._axes[0] @ (c_nb.T @ np.array([w[0], w[1], 0.0])))

    def _velocity(self, t: float, still: bool) -> list[Output]:
        strategy = self.p.strategy
        bucket = [v for (tf, v) in self._flow_bucket if tf >= t - _FLOW_MAX_AGE_S]
        self._flow_bucket.clear()
        rows: list[int] = []
        v_f_raw = sum(bucket) / len(bucket) if bucket else math.nan
        if strategy.forward_velocity and bucket:
            rows.append(0)
        aided = self._aided(t)
        sigma_lat = self.p.sigma_lateral_mps
        if strategy.nhc and (self.p.nhc_while_aided or not aided):
            # Dead reckoning: the zeros only beside a forward speed (module docstring, "without a flow reading"),
            # and with position updates only where configured ("in the loop").
            dr_zeros = self.p.dead_reckoning_zeros or not strategy.position_updates
            if aided or (rows and dr_zeros):
                rows += [1, 2]
        elif strategy.nhc:
            # Aided: the lateral zero only with a wide noise, enough to make a grossly wrong heading
            # observable from the velocity direction, too wide to bias the position by a strafe.
            rows.append(1)
            sigma_lat = max(sigma_lat, self.p.aided_lateral_sigma_mps)
        if not rows or still or self._last_imu is None:
            return []
        c_nb = dcm_from_quat(self.state.q_nb)
        roll, pitch, _ = _euler(self.state.q_nb)
        qc = self.p.qc
        sigma_f = forward_velocity_sigma(pitch, qc) if strategy.quality_control else qc.sigma_vf_mps
        alpha = self._alpha if self._alpha is not None else 0.0
        sigma_v = vertical_velocity_sigma(alpha, qc) if strategy.quality_control else qc.sigma_vv_mps
        if strategy.nhc:
            self._nhc.learn(t, level_axes_velocity(c_nb, self.state.v_n, self._axes[0]), aided)
        cal = self._flow_calibration()
        v_f = cal.apply(v_f_raw) if (cal is not None and bucket) else v_f_raw
        if not aided:
            # The flow measures the air's speed through the tube; the draft along it makes that a ground speed.
            # Only in dead reckoning: while aided the draft is learned from the velocity the flow helps estimate.
            v_f += self._wind_along_tube(c_nb)
        if self._check_heading(t, v_f):
            return []
        v_meas = np.array([v_f if bucket else 0.0, 0.0, 0.0])
        m = self._velocity_measurement(v_meas, np.array([sigma_f, sigma_lat, sigma_v]))
        self._learn_flow(v_f_raw, c_nb, roll, pitch, t)
        rows = self._checked_zeros(t, rows, m, aided)
        if not rows:
            return []
        m = m.select(rows)
        source = Source.FLOW if 0 in rows else "nhc"
        status = self._fuse_sequential(source, "velocity", t, m, [self.p.velocity_gate_sigma] * len(rows))
        return [status]

    def _velocity_measurement(self, v_meas: Array, sigmas: Array) -> Measurement:
        """Rows: the flow's forward speed on the sensor axis (body frame, paper eq. 7), then the lateral and
        vertical zeros in the sensor axis' level frame (:func:`level_velocity`: a multirotor tilts, its velocity
        does not), all at the sensor point."""
        assert self._last_imu is not None
        omega = self._last_imu[0]
        forward = body_velocity(self.state, v_meas, omega, self._flow_lever, axes=self._axes, sigmas=sigmas).select([0])
        zeros = level_velocity(self.state, omega, self._flow_lever, axis_b=self._axes[0], sigmas=sigmas[1:])
        return Measurement(np.concatenate([forward.z, zeros.z]), np.vstack([forward.H, zeros.H]),
                           np.diag(np.square(sigmas)))

    def _checked_zeros(self, t: float, rows: list[int], m: Measurement, aided: bool) -> list[int]:
        """``rows`` less the zeros that do not hold now (:mod:`nhc_check`); the noise of those that do in ``m``."""
        kept = []
        for row in rows:
            if row == 0:
                kept.append(row)
                continue
            sigma = self._nhc.sigma(t, row, math.sqrt(float(m.R[row, row])), float(m.z[row]), aided=aided)
            if sigma is None:
                self.counters.nhc_skipped["lateral" if row == 1 else "vertical"] += 1
                continue
            m.R[row, row] = sigma * sigma
            kept.append(row)
        return kept

    def _check_heading(self, t: float, v_f: float) -> bool:
        """Reset a grossly wrong heading from the course over ground (:mod:`heading_check`); whether it was."""
        stale = t - self._last_position_t > _FRESH_FIX_S
        if self._tube_azimuth is None or not self.p.strategy.position_updates or stale:
            self._course_check.clear()
            return False
        _, _, yaw = _euler(self.state.q_nb)
        vn, ve, _ = self.state.v_n.tolist()
        sigma_yaw = math.sqrt(max(float(self.P[PSI.stop - 1, PSI.stop - 1]), 0.0))
        correction = self._course_check.update(t, vn, ve, yaw + self._tube_azimuth, sigma_yaw, v_f)
        if correction is None:
            return False
        # yaw_new = yaw + correction: rotate the body about the navigation down axis.
        self.state.q_nb = quat_mul(quat_from_rotvec(np.array([0.0, 0.0, correction])), self.state.q_nb)
        self._flush_covariance()
        k = PSI.stop - 1
        self.P[k, :] = 0.0
        self.P[:, k] = 0.0
        self.P[k, k] = self.p.heading_reset_sigma_rad ** 2
        self.reset_counter += 1
        self.counters.resets["heading"] += 1
        return True

    def _learn_flow(self, v_f_raw: float, c_nb: Array, roll: float, pitch: float, t: float) -> None:
        """Feed the online flow calibration with the EKF's own tube-axis speed while well aided."""
        if not (self.p.strategy.position_updates and self.p.online_flow_calibration and math.isfinite(v_f_raw)):
            return
        if t - self._last_position_t > _FRESH_FIX_S or abs(roll) > math.radians(10) or abs(pitch) > math.radians(10):
            return
        v_b = self._axes @ (c_nb.T @ self.state.v_n)
        if v_b[0] < 0.3 or abs(v_b[1]) > 0.3 * v_b[0] or float(self.P.diagonal()[DV].max()) > 0.05**2:
            return
        self._online_cal.add(v_f_raw, float(v_b[0]))

    def _note_fix(self, t: float, p_antenna_n: Array) -> None:
        self._last_fix = (t, p_antenna_n)
        if not self.initialised:
            self._recent_fixes.append((t, p_antenna_n))

    def _initial_fix(self, t: float, v_n: Array, window_s: float = 1.0) -> Array:
        """Antenna position (NED, m) to initialise at ``t``: the median of the fixes of the last ``window_s``,
        each carried to ``t`` with ``v_n``; the latest fix when there are fewer than three.

        One fix can be far off (a range through a reflection, a beacon blocked): starting from it would
        put the filter a metre away with a 10 cm sigma, until the updates it then refuses widen it again.
        The median of a second of fixes is not moved by a few such outliers.
        """
        assert self._last_fix is not None
        fixes = [(tf, pf) for tf, pf in self._recent_fixes if t - window_s <= tf <= t]
        if len(fixes) < 3:
            return self._last_fix[1] + v_n * (t - self._last_fix[0])
        return np.median(np.array([pf + v_n * (t - tf) for tf, pf in fixes]), axis=0)

    def _fix_velocity(self, t: float, window_s: float = 0.5) -> Array | None:
        """NED velocity (m/s) of the fixes of the last ``window_s`` before ``t``, or None: per axis the median of
        the slopes between every pair of fixes (Theil-Sen), which a few fixes far off do not move."""
        fixes = [(tf, pf) for tf, pf in self._recent_fixes if t - window_s <= tf <= t]
        if len(fixes) < 5 or fixes[-1][0] - fixes[0][0] < 0.5 * window_s:
            return None
        ts = np.array([tf for tf, _ in fixes])
        ps = np.array([pf for _, pf in fixes])
        i, j = np.triu_indices(len(ts), 1)
        dt = ts[j] - ts[i]
        apart = dt > 1e-3
        return np.asarray(np.median((ps[j] - ps[i])[apart] / dt[apart, None], axis=0), dtype=float)

    def _ranges(self, ev: RangesEvent) -> list[Output]:
        self._seen_marvelmind = True
        mlat = None
        # Our own fix is needed to initialise, for multilateration updates, and as the candidate for a
        # re-initialisation while updates are being rejected; otherwise it is not computed (it is costly).
        p = self.p
        initialised = self.mode is not Mode.ALIGNING
        returning = initialised and ev.t - self._last_position_t > p.reacquire_after_s
        wanted = (not initialised or p.position_source is PositionSource.MULTILATERATION
                  or self._first_rejection_t is not None or self._reject_share > 0.2 or returning)
        if not wanted and (ev.t < self._next_position_t or not p.strategy.position_updates):
            return []  # neither a fix nor an update is due
        known = [(a, d) for a, d in ev.ranges if a in self._beacons and math.isfinite(d) and d > 0.0]
        if len(known) >= _MIN_RANGES and wanted:
            guess = None if self._last_fix is None else self._last_fix[1]
            mlat = multilaterate([d for _, d in known], self._beacon_matrix(known), guess)
            if mlat.ok:
                self._note_fix(ev.t, mlat.p_n)
                self._fix_consistent = len(known) > _MIN_RANGES and mlat.residual_rms_m < 2.0 * self.p.range_sigma_m
        if not self.initialised or not self.p.strategy.position_updates or ev.t < self._next_position_t:
            return []
        if self.p.position_source is PositionSource.HEDGEHOG or not known:
            return []
        at = self._state_at(ev.t)
        if at is None:
            return []
        self._next_position_t = ev.t + 1.0 / self.p.position_update_hz
        if returning and self.p.strategy.position_updates and mlat is not None and mlat.ok and self._fix_consistent \
                and self._far_from(at, mlat.p_n, mlat.cov):
            # Re-acquisition after an outage: the dead-reckoned estimate is outside what the returning,
            # self-consistent fix allows: jump to it (reset_counter says so) rather than reject it.
            self._reposition(ev.t, mlat.p_n - (at.p_n - self.state.p_n))  # the fix, carried back to the IMU time
            return []
        if self.p.position_source is PositionSource.MULTILATERATION:
            if mlat is None or not mlat.ok:
                return []
            cov = mlat.cov + np.eye(3) * self.p.position_sigma_m**2
            m = position(at, mlat.p_n, self._antenna, cov)
            return self._position_status(ev.t, self._fuse_batch(Source.MARVELMIND, "position", ev.t, m,
                                                                self._pos_gate))
        m = beacon_ranges(at, [d for _, d in known], self._beacon_matrix(known), self._antenna,
                          self.p.range_sigma_m)
        # Most consistent first: each accepted range sharpens the gate for the next (NLoS outliers last).
        m = m.select(np.argsort(np.abs(m.z), kind="stable"))
        gate = math.sqrt(self._range_gate)
        return self._position_status(ev.t, self._fuse_sequential(Source.MARVELMIND, "range", ev.t, m,
                                                                 [gate] * len(known)))

    def _beacon_matrix(self, known: list[tuple[int, float]]) -> Array:
        """NED positions (k, 3) of the beacons of ``known`` ((address, range) pairs), in that order."""
        key = tuple(a for a, _ in known)
        rows = self._beacon_rows.get(key)
        if rows is None:
            rows = self._beacon_rows[key] = np.array([self._beacons[a] for a in key])
        return rows

    def _hedge(self, ev: HedgePositionEvent) -> list[Output]:
        self._seen_marvelmind = True
        # The hedgehog's own fix is used only as the position source, or while no beacon is known.
        if not (self.p.position_source is PositionSource.HEDGEHOG or not self._beacons):
            return []
        p_n = map_to_ned(ev.p_m, self.p.map_yaw_deg, self.p.map_origin_ned_m)
        self._note_fix(ev.t, p_n)
        if not self.initialised or not self.p.strategy.position_updates:
            return []
        at = None if ev.t < self._next_position_t else self._state_at(ev.t)
        if at is None:
            return []
        self._next_position_t = ev.t + 1.0 / self.p.position_update_hz
        m = position(at, p_n, self._antenna, np.eye(3) * self.p.position_sigma_m**2)
        return self._position_status(ev.t, self._fuse_batch(Source.MARVELMIND, "position", ev.t, m, self._pos_gate))

    def _position_status(self, t: float, status: AidStatus) -> list[Output]:
        """Bookkeeping after a position-type update: aided mode, and re-initialisation after long rejection.

        When a large share of the components keeps failing the gate, the filter has become
        overconfident (an unmodelled error, e.g. a gyro scale error in a fast turn, moved it
        away from good data): its position, velocity and attitude uncertainty is widened, at
        most every ``inflate_period_s``, so that the measurements can pull it back.
        """
        n = max(1, len(status.innovation))
        gate = self._component_gate(status.kind)
        rejected = sum(1 for nu, s in zip(status.innovation, status.variance, strict=True)
                       if abs(nu) > gate * math.sqrt(s))
        self._reject_share += 0.2 * (rejected / n - self._reject_share)
        # Widen only when the ranges agree among themselves (an over-determined fix with small residuals)
        # but not with the filter, some predicting too long and some too short: NLoS and multipath
        # outliers are always too long, and must stay rejected.
        fix_recent = self._last_fix is not None and t - self._last_fix[0] < 0.2 and self._fix_consistent
        large = [nu for nu, s in zip(status.innovation, status.variance, strict=True) if abs(nu) > 2.0 * math.sqrt(s)]
        both_signs = any(nu > 0.0 for nu in large) and any(nu < 0.0 for nu in large)
        if status.kind != "range":
            both_signs = True
        if self._reject_share > 0.35 and fix_recent and both_signs and t >= self._next_inflate_t:
            self._next_inflate_t = t + self.p.inflate_period_s
            worst = max((abs(nu) for nu in status.innovation), default=0.0)
            self.P[DP, DP] += np.eye(3) * max(self.p.inflate_position_m, worst) ** 2
            self.P[DV, DV] += np.eye(3) * self.p.inflate_velocity_mps**2
            self.P[PSI, PSI] += np.eye(3) * self.p.inflate_attitude_rad**2
            self.counters.resets["inflate"] += 1
        if status.fused:
            if self.mode is Mode.DEAD_RECKONING:
                # The first fix after an outage moves the estimate by the dead-reckoning error at once: the
                # reset_counter tells the flight controller to take the new position rather than gate it out
                # (ArduPilot EKF3 resets to it; docs/daemon.md, "When the daemon cannot vouch").
                self.reset_counter += 1
                self.counters.resets["reacquired"] += 1
            self._last_position_t = t
            self._first_rejection_t = None
            self.mode = Mode.AIDED
        elif status.rejected:
            if self._first_rejection_t is None:
                self._first_rejection_t = t
            elif t - self._first_rejection_t > self.p.reinit_after_rejections_s and self._last_fix is not None \
                    and t - self._last_fix[0] < 0.5:
                t_fix, p_fix = self._last_fix
                # The fix (up to 0.5 s old) moved with the velocity to the state's time, the latest IMU sample.
                self._reposition(t, p_fix + self.state.v_n * ((self.t if self.t is not None else t_fix) - t_fix))
        return [status]

    def _far_from(self, at: NominalState, p_antenna_n: Array, cov: Array) -> bool:
        """Whether a fix lies outside the position gate of the antenna position of ``at`` (the state at the fix)."""
        d = at.p_n + dcm_from_quat(at.q_nb) @ self._antenna - p_antenna_n
        S = self.P[DP, DP] + cov + np.eye(3) * self.p.position_sigma_m**2
        return float(d @ np.linalg.solve(S, d)) > self._pos_gate

    def _component_gate(self, kind: str) -> float:
        return math.sqrt(self._range_gate) if kind == "range" else math.sqrt(self._pos_gate)

    def _reposition(self, t: float, p_antenna_n: Array) -> None:
        """Jump to a fix the filter kept rejecting: the filter, not the sensor, was wrong."""
        c_nb = dcm_from_quat(self.state.q_nb)
        self.state.p_n = p_antenna_n - c_nb @ self._antenna
        self.P[DP, :] = 0.0
        self.P[:, DP] = 0.0
        self.P[DP, DP] = np.eye(3) * self.p.init_sigma_position_m**2
        self.P[DV, DV] += np.eye(3) * 0.5**2
        self._first_rejection_t = None
        self._last_position_t = t
        self.reset_counter += 1
        self.counters.resets["reposition"] += 1


def _euler(q_nb: Array) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw; rad) of ``q_nb``: ``euler_from_dcm(dcm_from_quat(q_nb))`` without the DCM."""
    w, x, y, z = q_nb.tolist()
    roll = math.atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    pitch = -math.asin(max(-1.0, min(1.0, 2 * (x * z - w * y))))
    yaw = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
    return roll, pitch, (math.pi if yaw == -math.pi else yaw)


class _RateEstimator:
    """The rate of a sample stream (Hz) from its first few intervals."""

    def __init__(self, n: int = 20) -> None:
        self.n = n
        self.times: list[float] = []
        self.rate: float | None = None

    def update(self, t: float) -> float | None:
        if self.rate is None:
            self.times.append(t)
            if len(self.times) > self.n:
                span = self.times[-1] - self.times[0]
                self.rate = (len(self.times) - 1) / span if span > 0 else None
                if self.rate is None:
                    self.times = []
        return self.rate
