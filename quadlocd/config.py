"""The validated configuration: pydantic models, the TOML loader with precise errors, a TOML writer.

The fixed sections (``[origin]``, ``[mavlink]``, ``[marvelmind]``, ``[flow]``, ``[mag]``) are the
contract of interfaces.md section 5; ``[logging]`` and ``[recording]`` are the team's. Every key
has a default, so an empty file is a valid config. Key names carry their units (``_m``, ``_deg``,
``_ms``, ``_mps``, ``_ut``, ``_mb``, ``_s``); frames as in :mod:`quadlocd.core` (``ned``: the
navigation frame ``n``, ``body``: FRD).

Validation is strict: no type coercion except an integer where a float is expected; unknown
keys, non-finite floats and out-of-range values are errors. Vectors are TOML arrays of 3
numbers and become tuples of floats. Every problem is raised as one
:class:`~quadlocd.core.errors.ConfigError` whose message starts with the file name, then the key
path (dotted, with list indices: ``marvelmind.map_origin_ned_m[2]``), what was expected and
what was found. When a file has several problems, the message describes the first (in section
and key order) and ends with ``(and N more: key, key, ...)``, so it stays on one line.

Adding a section: write a model deriving from :class:`Section` and add a field with a default
factory to :class:`Config`; :func:`dump_toml` and the loader pick it up.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
)
from pydantic_core import ErrorDetails

from quadlocd.core.errors import ConfigError
from quadlocd.logsetup import LogFormat, LogLevel

# --- field types and their checks ----------------------------------------------------------------
# A check raises ValueError whose text says what was *expected*; the loader adds where and what.


def _in_range(lo: float, hi: float) -> AfterValidator:
    def check(value: float) -> float:
        if not lo <= value <= hi:
            raise ValueError(f"a number in [{lo:g}, {hi:g}]")
        return value

    return AfterValidator(check)


_INT64_MAX = 2**63 - 1
"""Largest integer TOML promises to represent (a signed 64-bit integer)."""


def _int_in(lo: int, hi: int | None = None, form: str = "d") -> AfterValidator:
    expected = f"an integer >= {lo:{form}}" if hi is None else f"an integer in {lo:{form}}..{hi:{form}}"

    def check(value: int) -> int:
        if hi is None and value > _INT64_MAX:
            raise ValueError(f"{expected} below 2**63 (TOML's limit)")
        if value < lo or (hi is not None and value > hi):
            raise ValueError(expected)
        return value

    return AfterValidator(check)


def _positive(value: float) -> float:
    if not value > 0.0:
        raise ValueError("a number > 0")
    return value


def _non_negative(value: float) -> float:
    if not value >= 0.0:
        raise ValueError("a number >= 0")
    return value


def _non_zero(value: float) -> float:
    if value == 0.0:
        raise ValueError("a non-zero number")
    return value


def _non_empty(value: str) -> str:
    if not value.strip():
        raise ValueError("a non-empty string")
    return value


def _array_of(n: int, items: str) -> BeforeValidator:
    """Accept a list or tuple of exactly ``n`` items, passed on as a tuple."""

    def check(value: object) -> object:
        if not isinstance(value, list | tuple) or len(value) != n:
            raise ValueError(f"an array of {n} {items}")
        return tuple(value)

    return BeforeValidator(check)


Vec3 = Annotated[tuple[float, float, float], _array_of(3, "numbers")]
"""A 3-vector of finite floats; in TOML an array of 3 numbers."""
Mat3 = Annotated[tuple[Vec3, Vec3, Vec3], _array_of(3, "rows (arrays of 3 numbers)")]
"""A 3x3 matrix as a tuple of rows; in TOML an array of 3 arrays of 3 numbers."""


def _non_zero_vector(value: Vec3) -> Vec3:
    if not any(value):
        raise ValueError("a non-zero vector")
    return value


_MIN_INDEPENDENCE = 1e-9
"""Smallest accepted |det| of a matrix whose rows are scaled to unit length (1 for orthogonal rows)."""


def _invertible(value: Mat3) -> Mat3:
    """Reject (nearly) singular matrices, independently of scale: Hadamard's ratio, |det| / prod |row|."""
    unit_rows = []
    for row in value:
        peak = max(abs(x) for x in row)
        if peak == 0.0:
            raise ValueError("an invertible 3x3 matrix (this one has a zero row)")
        scaled = [x / peak for x in row]  # entries in [-1, 1]: nothing below can overflow
        norm = math.sqrt(sum(x * x for x in scaled))
        unit_rows.append([x / norm for x in scaled])
    (a, b, c), (d, e, f), (g, h, i) = unit_rows
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if abs(det) < _MIN_INDEPENDENCE:
        raise ValueError("an invertible 3x3 matrix (the rows of this one are linearly dependent)")
    return value


_NETWORK_SCHEMES = ("udpin", "udpout", "udpbcast", "udp", "tcpin", "tcp")
_PORT_MAX = 65535


def _mavlink_url(value: str) -> str:
    """A network URL must be ``scheme:HOST:PORT`` (as pymavlink requires); anything else is a device."""
    scheme, colon, rest = value.partition(":")
    if colon and scheme in _NETWORK_SCHEMES:
        host, colon, port = rest.rpartition(":")
        if not (colon and host and port.isdigit() and 1 <= int(port) <= _PORT_MAX):
            raise ValueError(f"'{scheme}:HOST:PORT' with a port in 1..{_PORT_MAX}")
    return _non_empty(value)


class _TomlHex:
    """Field marker: :func:`dump_toml` writes this integer in hexadecimal."""


Positive = Annotated[float, AfterValidator(_positive)]
NonNegative = Annotated[float, AfterValidator(_non_negative)]
NonZero = Annotated[float, AfterValidator(_non_zero)]
NonEmptyStr = Annotated[str, AfterValidator(_non_empty)]
PositiveInt = Annotated[int, _int_in(1)]
LinkId = Annotated[int, _int_in(1, 255)]

_I2C_FIRST, _I2C_LAST = 0x08, 0x77
"""Usable 7-bit I2C addresses (the I2C specification reserves 0x00-0x07 and 0x78-0x7F)."""
_RAW_MAX = 0xFFFF
"""Largest SFM3000 raw reading (16-bit unsigned)."""


# --- the models ----------------------------------------------------------------------------------


class Section(BaseModel):
    """Base of every config model: frozen, strict types, unknown keys and inf/nan rejected."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, strict=True, allow_inf_nan=False, use_attribute_docstrings=True
    )


class OriginConfig(Section):
    """``[origin]``: geodetic origin of the local NED frame ``n``; also sent as SET_GPS_GLOBAL_ORIGIN."""

    lat_deg: Annotated[float, _in_range(-90.0, 90.0)] = 51.0795
    """Latitude, degrees north (WGS-84)."""
    lon_deg: Annotated[float, _in_range(-180.0, 180.0)] = -114.1337
    """Longitude, degrees east (WGS-84)."""
    alt_m: float = 1100.0
    """Altitude of the origin, metres."""


class MavlinkConfig(Section):
    """``[mavlink]``: the link to the flight controller."""

    url: Annotated[str, AfterValidator(_mavlink_url)] = "udpin:0.0.0.0:14550"
    """pymavlink connection string: ``udpin:``/``udpout:``/``tcp:HOST:PORT`` or a serial device."""
    baud: PositiveInt = 921600
    """Serial baud rate, bit/s (used for a serial device only)."""
    system_id: LinkId = 1
    """Our own MAVLink system id, 1..255."""
    component_id: LinkId = 197
    """Our own MAVLink component id, 1..255."""
    signing_key_file: str = ""
    """File holding the MAVLink 2 signing key (64 hex digits = 32 bytes, as set on the flight controller
    with SETUP_SIGNING); empty: no signing. With a key, everything sent is signed and unsigned input refused."""
    imu_rate_hz: NonNegative = 100.0
    """RAW_IMU rate requested from the flight controller, Hz; 0: request nothing, keep the FC's stream rate."""
    pressure_rate_hz: NonNegative = 50.0
    """SCALED_PRESSURE rate requested, Hz; 0: request nothing."""
    attitude_rate_hz: NonNegative = 10.0
    """ATTITUDE rate requested (the FC's own heading, a fallback at alignment), Hz; 0: request nothing."""


class MarvelmindConfig(Section):
    """``[marvelmind]``: the ultrasonic hedgehog and its map frame ``m`` (right-handed, +z up)."""

    enabled: bool = True
    """False: run without ultrasonic positioning (pure dead reckoning)."""
    port: NonEmptyStr = "/dev/ttyACM0"
    """pyserial URL: a device, ``socket://``, ``loop://`` or a pty."""
    baud: PositiveInt = 115200
    """Serial baud rate, bit/s."""
    map_yaw_deg: Annotated[float, _in_range(-360.0, 360.0)] = 90.0
    """Heading of the map's +x axis from true north, clockwise, degrees (90: the map is ENU)."""
    map_origin_ned_m: Vec3 = (0.0, 0.0, 0.0)
    """NED position of the map origin relative to ``[origin]``, metres."""
    antenna_body_m: Vec3 = (0.0, 0.0, -0.10)
    """Hedgehog antenna position in the body frame (FRD) relative to the IMU, metres."""
    latency_ms: NonNegative = 0.0
    """Known delay of Marvelmind data behind the measurement instant, milliseconds."""


class FlowConfig(Section):
    """``[flow]``: the SFM3000 mass-flow sensor and its calibration (paper section 2.3.2)."""

    enabled: bool = True
    """False: run without the mass-flow sensor (non-holonomic constraints only)."""
    bus: Annotated[int, _int_in(0)] = 1
    """I2C bus number (``/dev/i2c-N``)."""
    address: Annotated[int, _int_in(_I2C_FIRST, _I2C_LAST, form="#04x"), _TomlHex()] = 0x40
    """7-bit I2C address of the sensor."""
    offset: Annotated[int, _int_in(0, _RAW_MAX)] = 32000
    """Datasheet conversion ``slm = (raw - offset) / scale``: offset, raw counts."""
    scale: NonZero = 140.0
    """Datasheet conversion: scale, raw counts per slm (standard litre per minute)."""
    mps_per_slm: Positive = 0.053
    """Nominal airspeed along the tube per slm, (m/s)/slm, from the duct geometry."""
    axis_body: Annotated[Vec3, AfterValidator(_non_zero_vector)] = (1.0, 0.0, 0.0)
    """Tube axis in the body frame (FRD); any non-zero length, kept as given."""
    lever_body_m: Vec3 = (0.0, 0.0, 0.0)
    """Position of the tube's inlet relative to the IMU in the body frame (FRD), metres."""
    bias_mps: float = 0.0
    """Calibration (paper eq. 10) ``v_ref = (v_f - bias) / scale_factor``: bias, m/s."""
    scale_factor: Positive = 1.0
    """Calibration (paper eq. 10): scale factor, dimensionless."""
    rate_hz: Annotated[float, _in_range(1.0, 1000.0)] = 100.0
    """Rate at which the daemon reads the sensor, Hz (one 3-byte read each, as recorded)."""


class MagConfig(Section):
    """``[mag]``: magnetometer calibration ``m_cal = soft_iron @ (m - hard_iron_ut)``, fields in uT."""

    declination_deg: Annotated[float, _in_range(-180.0, 180.0)] = 0.0
    """Magnetic declination, degrees: true heading = magnetic heading + declination."""
    hard_iron_ut: Vec3 = (0.0, 0.0, 0.0)
    """Hard-iron offset in the body frame, microtesla, subtracted first."""
    soft_iron: Annotated[Mat3, AfterValidator(_invertible)] = (
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (0.0, 0.0, 1.0),
    )
    """Soft-iron matrix (a tuple of rows), dimensionless, applied after the offset; invertible."""
    field_ut: NonNegative = 0.0
    """Earth-field intensity at the site (a geomagnetic model such as the WMM), microtesla; 0: learn in flight."""
    inclination_deg: Annotated[float, _in_range(-90.0, 90.0)] = 0.0
    """Inclination (dip) of the field at the site, degrees, positive down; used when ``field_ut`` is set."""


class LoggingConfig(Section):
    """``[logging]``: log lines on stderr (see :mod:`quadlocd.logsetup`)."""

    level: LogLevel = "info"
    """Lowest level written: debug, info, warning, error or critical."""
    format: LogFormat = "auto"
    """``console`` (for people), ``json`` (one object per line) or ``auto`` (console on a terminal)."""


class RecordingConfig(Section):
    """``[recording]``: the daemon's ``.tlog`` recordings (interfaces.md section 2)."""

    enabled: bool = True
    """False: record nothing."""
    directory: NonEmptyStr = "/var/lib/quadlocd/recordings"
    """Directory the recordings are written to."""
    max_file_mb: PositiveInt = 64
    """A recording is closed and the next one started at this size, megabytes (10^6 bytes)."""
    max_total_mb: PositiveInt = 2048
    """The oldest recordings are deleted to keep the directory below this size, megabytes."""
    flush_interval_s: Positive = 1.0
    """Longest time recorded data stay buffered before they are written and fsynced, seconds (a crash
    or power cut loses at most this much)."""
    max_file_s: Positive = 3600.0
    """A recording is also closed and the next one started after this long, seconds."""

    @field_validator("max_total_mb")
    @classmethod
    def _total_holds_a_file(cls, value: int, info: ValidationInfo) -> int:
        max_file_mb = info.data.get("max_file_mb")  # absent when that key was itself invalid
        if max_file_mb is not None and value < max_file_mb:
            raise ValueError(f"an integer >= max_file_mb ({max_file_mb})")
        return value


class OutputConfig(Section):
    """``[output]``: what the daemon sends to the flight controller (protocols.md section 4)."""

    vision_rate_hz: Annotated[float, _in_range(1.0, 50.0)] = 30.0
    """VISION_POSITION_ESTIMATE rate, Hz. Messages go out on IMU sample times at least 25 ms apart
    (ArduPilot drops samples closer than 20 ms): at most 40 Hz in effect, 25 Hz with the IMU at 50 Hz."""
    speed_estimate: bool = True
    """Also send VISION_SPEED_ESTIMATE (NED velocity), used by ArduPilot when EK3_SRC1_VELXY = 6."""
    max_position_std_m: Positive = 2.0
    """Stop sending while the horizontal position sigma exceeds this, metres (ArduPilot's failsafe acts)."""
    max_solution_age_s: Positive = 0.5
    """Stop sending when the filter's last solution is older than this (IMU lost, pipeline stalled), seconds."""
    send_origin: bool = True
    """Send [origin] as SET_GPS_GLOBAL_ORIGIN (and home) when the link comes up and after an FC reboot."""
    statustext: bool = True
    """Send mode changes and faults to the ground station as STATUSTEXT."""
    health_interval_s: Positive = 10.0
    """Period of the one-line health summary in the log, seconds."""


Strategy = Literal["ahrs-ins", "flow-raw", "vel-raw", "vel-cali", "vel-cali-qc", "full"]
PositionSource = Literal["ranges", "multilateration", "hedgehog"]
Probability = Annotated[float, _in_range(0.5, 0.999999)]
Thresholds = Annotated[tuple[Positive, Positive], _array_of(2, "positive numbers")]


class EstimatorConfig(Section):
    """``[estimator]``: the EKF's strategy, noise and gates (defaults: the paper's section 3.2 values)."""

    strategy: Strategy = "full"
    """Velocity strategy of the paper's section 3.2.4, or ``full`` (with ultrasonic position updates)."""
    fusion_horizon_ms: NonNegative = 150.0
    """Events are fused this long after they arrive, in measurement-time order, milliseconds;
    must exceed the largest sensor latency (Marvelmind ``latency_ms`` plus jitter)."""
    position_source: PositionSource = "ranges"
    """``ranges`` (each range gated and fused), ``multilateration`` (our own fix) or ``hedgehog``."""
    range_sigma_m: Positive = 0.05
    """Noise of one ultrasonic range, metres (noise plus speed-of-sound and timing errors)."""
    position_update_hz: Positive = 20.0
    """Largest rate of ultrasonic position/range updates, Hz (their errors are correlated in time)."""
    position_sigma_m: Positive = 0.05
    """Noise of a position fix per axis, metres (added to the multilateration covariance)."""
    gate_probability: Probability = 0.999
    """Probability of the chi-square innovation gate of position and range updates (paper eq. 28)."""
    heading_source: Literal["mag", "ahrs"] = "mag"
    """Heading updates from the magnetometer directly, or from the AHRS (gyro + magnetometer, paper 2.2)."""
    heading_sigma_deg: Positive = 5.0
    """Noise of the magnetometer heading, degrees (indoor fields are disturbed)."""
    heading_update_hz: Positive = 2.0
    """Rate of heading updates, Hz (indoor field errors are correlated over seconds: fuse them slowly)."""
    heading_floor_deg: Positive = 2.0
    """No heading update while the filter's yaw sigma is below this, degrees (correlated field errors)."""
    mag_norm_tolerance: Annotated[float, _in_range(0.01, 1.0)] = 0.15
    """A heading is refused when |m| differs from the field at alignment by more than this fraction."""
    mag_dip_tolerance_deg: Annotated[float, _in_range(0.1, 90.0)] = 8.0
    """A heading is refused when the dip differs from the one at alignment by more, degrees."""
    velocity_update_hz: Positive = 10.0
    """Rate of the 3D velocity update (mean flow speed of each interval), Hz."""
    forward_sigma_mps: Positive = 0.3
    """Forward-velocity noise sigma_vf, m/s (paper: 0.3)."""
    lateral_sigma_mps: Positive = 0.2
    """Lateral non-holonomic noise, m/s."""
    vertical_sigma_mps: Positive = 0.1
    """Vertical non-holonomic noise sigma_vv, m/s (paper: 0.1)."""
    max_sigma_mps: Positive = 100.0
    """sigma_vmax: the noise that switches a velocity component off, m/s (paper: 100)."""
    velocity_gate_sigma: Positive = 5.0
    """A velocity component is refused when its normalised innovation exceeds this."""
    height_change_m: Thresholds = (0.02, 0.06)
    """T_hc1, T_hc2 of the height-change detector, metres (paper: 0.02, 0.06)."""
    height_window_s: Positive = 0.5
    """Span of the height-change score (n_h samples), seconds (paper: 50 samples at 100 Hz)."""
    smoother_taps: Annotated[int, _int_in(1, 1000)] = 10
    """n_bs, taps of the barometer smoother (paper: 10)."""
    pitch_deg: Thresholds = (10.0, 30.0)
    """T_theta1, T_theta2 of the pitch rule, degrees (paper: 10, 30)."""
    online_flow_calibration: bool = True
    """Estimate the flow bias and scale while ultrasonic updates are fused (``full`` only)."""
    drag_aiding: bool = True
    """Learn the rotor drag and the draft while ultrasonic updates are fused, and fuse the drag's velocity in
    dead reckoning (``full`` only; docs/estimator.md)."""
    dead_reckoning_zeros: bool = False
    """Fuse the non-holonomic zeros in dead reckoning with ``full`` too (docs/estimator.md: in the loop with
    the flight controller they hold only because the estimate says so)."""
    zupt: bool = True
    """Zero-velocity and zero-rate updates while still."""
    gyro_noise_dps_rthz: Positive = 0.05
    """Effective in-flight gyro noise density, deg/s/sqrt(Hz): vibration aliased through the FC's
    filters dominates the datasheet's 0.005 (ArduPilot EK3_GYRO_P_NSE 0.015 rad/s at 400 Hz is 0.043)."""
    accel_noise_ug_rthz: Positive = 3000.0
    """Effective in-flight accelerometer noise density, micro-g/sqrt(Hz) (datasheet 400 without vibration;
    ArduPilot EK3_ACC_P_NSE 0.35 m/s^2 at 400 Hz is 1800)."""
    gyro_bias_dps: Positive = 0.1
    """Steady-state sigma of the gyro bias random process, deg/s (covers the warm-up drift of an
    uncompensated MEMS gyro)."""
    accel_bias_mg: Positive = 3.0
    """Steady-state sigma of the accelerometer bias random process, milli-g."""
    bias_tau_s: Positive = 300.0
    """Correlation time of both bias processes, seconds."""
    dead_reckoning_timeout_s: Positive = 1.0
    """Without a fused position for this long the mode becomes dead reckoning, seconds."""
    dead_reckoning_velocity_error_mps: NonNegative = 0.08
    """Unmodelled, slowly varying velocity-aiding error per horizontal axis (air drafts, flow calibration
    residual, heading error), m/s: while dead reckoning the horizontal position variance grows by
    its square times the squared time since the last fix (the covariance stays honest); 0: off."""
    imu_gap_bridge_s: NonNegative = 5.0
    """An IMU gap (lost link, stalled host) of up to this long while ultrasonic-aided is bridged: the
    position carried with the last velocity, the covariance grown for an unseen manoeuvre. Longer
    gaps, or any while not aided, restart the filter (it aligns again when still), seconds; 0: always restart."""
    output_hz: NonNegative = 0.0
    """Rate of estimate rows in replay, Hz; 0: one per IMU sample."""

    @field_validator("height_change_m", "pitch_deg")
    @classmethod
    def _increasing(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not value[0] < value[1]:
            raise ValueError("two increasing numbers")
        return value


class Config(Section):
    """The whole configuration: one field per section, each defaulting to that section's defaults."""

    origin: OriginConfig = Field(default_factory=OriginConfig)
    mavlink: MavlinkConfig = Field(default_factory=MavlinkConfig)
    marvelmind: MarvelmindConfig = Field(default_factory=MarvelmindConfig)
    flow: FlowConfig = Field(default_factory=FlowConfig)
    mag: MagConfig = Field(default_factory=MagConfig)
    logging: LoggingConfig = Field(default_factory=LoggingConfig)
    recording: RecordingConfig = Field(default_factory=RecordingConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig)


# --- loading -------------------------------------------------------------------------------------


def load_config(path: str | os.PathLike[str]) -> Config:
    """Read and validate a TOML config file; any problem raises one precise :class:`ConfigError`."""
    source = os.fspath(path)
    try:
        raw = Path(source).read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{source}: file does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"{source}: is a directory, not a config file") from None
    except OSError as exc:
        raise ConfigError(f"{source}: cannot read the file: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        column = exc.start - raw.rfind(b"\n", 0, exc.start)
        raise ConfigError(
            f"{source}: not UTF-8 text: byte 0x{raw[exc.start]:02x} at line {line}, column {column}"
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    except ValueError:  # tomllib lets int()'s digit limit (sys.get_int_max_str_digits) through
        raise ConfigError(f"{source}: not valid TOML: an integer with too many digits") from None
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise ConfigError(f"{source}: not valid TOML: {_deep_nesting(text)}: arrays or tables nested too "
                          f"deeply") from None
    return config_from_dict(data, source)


_MAX_SHOWN_DEPTH = 64
"""Nesting depth of arrays/inline tables reported as 'too deep' when tomllib gives up."""


def _deep_nesting(text: str) -> str:
    """Where the nesting first gets deep: ``line N (key = ...)``; strings are skipped roughly."""
    depth, quote = 0, ""
    for number, line in enumerate(text.splitlines(), start=1):
        for char in line:
            if quote:
                quote = "" if char == quote else quote
            elif char in "\"'":
                quote = char
            elif char in "[{":
                depth += 1
                if depth > _MAX_SHOWN_DEPTH:
                    key = line.split("=", 1)[0].strip() if "=" in line else ""
                    return f"line {number}" + (f" ({key} = ...)" if key else "")
            elif char in "]}":
                depth -= 1
    return "somewhere"


def config_from_dict(data: Mapping[str, object], source: str = "<dict>") -> Config:
    """Validate dicts of dicts, as tomllib returns them; any problem raises :class:`ConfigError`."""
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        try:
            message = _message(source, data, exc.errors(include_url=False))
        except RecursionError:
            message = f"{source}: a value nested too deeply to describe"
        raise ConfigError(message) from None
    except RecursionError:
        raise ConfigError(f"{source}: values nested too deeply") from None


_MAX_REPR = 60
"""Longest shown offending value, characters."""
_MAX_MORE = 5
"""Most key paths listed for the problems after the first."""
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_EXPECTED = {
    "float_type": "a number",
    "finite_number": "a finite number",
    "int_type": "an integer",
    "bool_type": "true or false",
    "string_type": "a string",
    "model_type": "a table",
}
"""What was expected, by pydantic error type (the types that strict validation of these models raises)."""


def _message(source: str, data: object, errors: Sequence[ErrorDetails]) -> str:
    problems = [_problem(data, error) for error in errors]
    message = f"{source}: {problems[0][0]}: {problems[0][1]}"
    others = [key for key, _ in problems[1:]]
    if others:
        listed = ", ".join(others[:_MAX_MORE]) + (", ..." if len(others) > _MAX_MORE else "")
        message += f" (and {len(others)} more: {listed})"
    return message


def _problem(data: object, error: ErrorDetails) -> tuple[str, str]:
    """The key path of one validation error and what is wrong there."""
    loc, kind = error["loc"], error["type"]
    if kind == "extra_forbidden":
        return _key_path(loc), _unknown_key(loc, error["input"])
    found = _found(_as_written(data, loc, error["input"]))
    ctx = error.get("ctx", {})
    if kind == "value_error":
        expected = str(ctx["error"])
    elif kind == "literal_error":
        expected = f"one of {ctx['expected']}"
    elif kind in _EXPECTED:
        expected = _EXPECTED[kind]
    else:  # a type no current section raises: pydantic's own words
        return _key_path(loc), f"{error['msg']}, found {found}"
    return _key_path(loc), f"expected {expected}, found {found}"


def _as_written(data: object, loc: tuple[int | str, ...], validated: object) -> object:
    """The value at ``loc`` in the input as given (validators may have converted what pydantic reports)."""
    node = data
    for part in loc:
        in_table = isinstance(node, Mapping) and part in node
        in_array = isinstance(node, list | tuple) and isinstance(part, int) and part < len(node)
        if not (in_table or in_array):
            return validated
        node = node[part]  # type: ignore[index]
    return node


def _unknown_key(loc: tuple[int | str, ...], value: object) -> str:
    """Describe an unknown key, suggesting the valid key it was probably meant to be."""
    sections = {name: list(type(section).model_fields) for name, section in Config()}
    key = str(loc[-1])
    shown = f"'{key}'" if _BARE_KEY.fullmatch(key) else _toml_string(key)
    if len(loc) == 1:
        kind = f"section [{_key_path(loc)}]" if isinstance(value, dict) else f"top-level key {shown}"
        what = f"unknown {kind}"
        valid, form, label = list(sections), "[{}]", "valid sections"
    else:
        what = f"unknown key {shown} in [{_key_path(loc[:-1])}]"
        valid, form, label = sections.get(str(loc[0]), []), "'{}'", "valid keys"
    homes = [name for name, keys in sections.items() if key in keys]
    if homes:
        return f"{what} (it belongs in [{homes[0]}])"
    close = difflib.get_close_matches(key, valid, n=1)
    if close:
        return f"{what} (did you mean {form.format(close[0])}?)"
    return f"{what} ({label}: {', '.join(valid)})" if valid else what


def _key_path(loc: tuple[int | str, ...]) -> str:
    """``('marvelmind', 'map_origin_ned_m', 2)`` -> ``marvelmind.map_origin_ned_m[2]``."""
    path = ""
    for part in loc:
        if isinstance(part, int):
            path += f"[{part}]"
        else:
            name = part if _BARE_KEY.fullmatch(part) else _toml_string(part)
            path += f".{name}" if path else name
    return path or "(top level)"


def _found(value: object) -> str:
    """The offending value for a message: its repr, truncated, and its TOML type."""
    try:
        text = repr(value)
    except (ValueError, RecursionError):  # too many digits (sys.get_int_max_str_digits()), too deep
        text = f"<{type(value).__name__}>"
    if len(text) > _MAX_REPR:
        text = text[: _MAX_REPR - 3] + "..."
    return f"{text} ({_toml_type(value)})"


def _toml_type(value: object) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, list | tuple):
        return f"array of {len(value)} item{'' if len(value) == 1 else 's'}"
    if isinstance(value, dict):
        return "table"
    return {float: "float", str: "string"}.get(type(value), type(value).__name__)


# --- writing -------------------------------------------------------------------------------------


def dump_toml(config: Config) -> str:
    """A complete TOML document of ``config`` (every section, every key) that loads back equal."""
    blocks = []
    for name, section in config:
        lines = [f"[{name}]"]
        for key, field in type(section).model_fields.items():
            in_hex = any(isinstance(marker, _TomlHex) for marker in field.metadata)
            lines.append(f"{key} = {_toml_value(getattr(section, key), in_hex)}")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks) + "\n"


def _toml_value(value: object, in_hex: bool = False) -> str:
    """A TOML value for the types the models use; floats as repr, which round-trips exactly."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return f"{value:#04x}" if in_hex else str(value)
    if isinstance(value, float):
        return repr(value)  # "1e-05", "inf", "nan" are TOML floats too
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(item) for item in value) + "]"
    raise TypeError(f"dump_toml cannot write a {type(value).__name__}")


_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def _toml_string(text: str) -> str:
    """A TOML basic string: quote, backslash and control characters escaped."""
    out = []
    for char in text:
        if char in _ESCAPES:
            out.append(_ESCAPES[char])
        elif char < " " or char == "\x7f":
            out.append(f"\\u{ord(char):04x}")
        else:
            out.append(char)
    return '"' + "".join(out) + '"'
