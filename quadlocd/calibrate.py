"""``quadlocd calibrate flow|mag``: a sensor calibration from a recording, printed as config TOML.

Flow (paper section 2.3.2, eq. 10; paper-notes.md): ``v_f = s_f v_ref + b_f``. The recording is
replayed through the daemon's pipeline (:class:`~quadlocd.replay.ReplayRun`) with the ``full``
strategy; the reference ``v_ref`` is the EKF's own velocity while ultrasonic updates are fused,
resolved on the tube axis. The reference run does not fuse the flow sensor at all (``[flow]
enabled = false`` for it), so neither the sensor's errors nor the config's ``bias_mps`` and
``scale_factor`` can leak into the reference. An observing :class:`Estimator` subclass
(:class:`_ObservedEstimator`) sees every event and every output of ``handle()``: it keeps the
FlowEvents itself and, at the estimator's velocity-update rate, pairs the mean *raw* flow speed
of each interval (``flow_slm * mps_per_slm``, uncalibrated) with the mean tube-axis EKF speed over
the same interval. Intervals that are level, steady, forward flight
(:func:`~quadlocd.estimation.flowcal.select_samples`, plus at most 10 deg between the tube axis
and the EKF's direction of travel, :data:`MAX_LATERAL_RATIO`) and well aided (a position fused
within 0.2 s, velocity sigma below 0.05 m/s, the estimator's own online-calibration rule) go
into the batch least squares :func:`~quadlocd.estimation.flowcal.fit_flow_calibration`.

Magnetometer: every raw sample the decoder delivers (MagEvents, uT, body FRD, the config's
hard and soft iron not applied) goes into the ellipsoid fit
:func:`~quadlocd.estimation.magcal.fit_magnetometer`; a fit that falls back to 2D (the vehicle
only yawed) or covers fewer than :data:`MIN_COVERAGE` of the directions is refused unless the
caller allows 2D.

``--write`` edits the config text in place (:func:`set_toml_keys`): only the keys of the one
section change, everything else (comments, order, formatting, other values) stays as it was;
the result is checked to parse to exactly the old document with the new values, and the
written file is validated with :func:`~quadlocd.config.load_config` (the original is restored
when that fails).
"""

from __future__ import annotations

import copy
import math
import os
import sys
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from quadlocd.app import decoder_settings, estimator_params
from quadlocd.config import Config, load_config
from quadlocd.core.errors import ConfigError, InputError, QuadlocdError
from quadlocd.core.events import FlowEvent, MagEvent, SensorEvent, Source
from quadlocd.core.frames import dcm_from_quat
from quadlocd.core.outputs import Mode, NavSolution
from quadlocd.estimation.filter import Estimator, Output
from quadlocd.estimation.flowcal import FlowFit, fit_flow_calibration, select_samples
from quadlocd.estimation.magcal import MagCalResult, fit_magnetometer
from quadlocd.estimation.measurements.body_velocity import sensor_axes
from quadlocd.estimation.params import EstimatorParams
from quadlocd.pipeline.decode import RecordingDecoder
from quadlocd.protocols.mavlink_wire import TUNNEL_ID, packet_header
from quadlocd.protocols.tlog import TlogReader
from quadlocd.replay import ReplayRun

MIN_COVERAGE = 0.5
"""Smallest accepted fraction of the 32 direction cells holding a calibrated magnetometer sample:
a hand-held turn through all orientations covers nearly all; yawing with small tilts covers
the few cells around body +z."""

MAX_SINCE_POSITION_S = 0.2
"""A reference sample needs an ultrasonic update fused at most this long before it, s."""

MAX_VELOCITY_SIGMA_MPS = 0.05
"""A reference sample needs every NED velocity sigma of the EKF below this, m/s."""

MAX_LATERAL_RATIO = math.tan(math.radians(10.0))
"""Largest lateral EKF speed relative to the speed along the tube axis (10 deg of sideslip):
keeps forward flight, and refuses the time a wrong EKF heading would spoil the projection."""

FLOW_MAX_AGE_S = 0.25
"""Flow samples older than this at the end of an interval are not averaged (as the estimator does), s."""


class CalibrationError(QuadlocdError):
    """The recording cannot give a calibration (exit code 1); the message says why."""


# --- flow ----------------------------------------------------------------------------------------


class _FlowReference:
    """Pairs of (mean raw flow speed, mean EKF tube-axis speed) per velocity-update interval.

    Fed by :class:`_ObservedEstimator` with each event and the outputs it produced. Per interval
    ending at ``t`` (a NavSolution at or after the scheduled time) a row of :attr:`rows` holds:
    the mean raw flow speed ``v_f`` (m/s, NaN without flow samples); the mean EKF velocity over
    the interval resolved on the tube axis ``v_ref`` and on the lateral axis ``v_lat`` (m/s; axes
    of :func:`sensor_axes`, lateral = horizontal across the tube for a level vehicle); roll and
    pitch at ``t`` (rad); the magnitude of the EKF velocity change since the previous interval
    per second (m/s^2; NaN after a gap); 1.0 when the EKF was well aided at ``t``, else 0.0.
    """

    def __init__(self, params: EstimatorParams) -> None:
        self.axes = sensor_axes(params.flow_axis_body)
        self.mps_per_slm = params.mps_per_slm
        self.period_s = 1.0 / params.velocity_update_hz
        self.flow_events = 0
        self._flow: list[tuple[float, float]] = []
        self._v_axes: list[np.ndarray] = []
        self._next_t = -math.inf
        self._prev: tuple[float, np.ndarray] | None = None
        self.rows: list[tuple[float, float, float, float, float, float, float]] = []

    def observe(self, event: SensorEvent, outputs: list[Output]) -> None:
        """One event given to the estimator and what it returned."""
        if isinstance(event, FlowEvent):
            if math.isfinite(event.flow_slm):
                self._flow.append((event.t, event.flow_slm * self.mps_per_slm))
                self.flow_events += 1
            return
        for out in outputs:
            if isinstance(out, NavSolution):
                self._solution(out)

    def _solution(self, nav: NavSolution) -> None:
        c_nb = dcm_from_quat(nav.q_nb)
        self._v_axes.append(self.axes @ (c_nb.T @ nav.v_n))
        if nav.t < self._next_t:
            return
        self._next_t = nav.t + self.period_s
        flow = [v for (t, v) in self._flow if t >= nav.t - FLOW_MAX_AGE_S]
        self._flow.clear()
        v_axes = np.mean(self._v_axes, axis=0)
        self._v_axes.clear()
        accel = math.nan
        if self._prev is not None and nav.t - self._prev[0] <= 2.5 * self.period_s:
            accel = float(np.linalg.norm(nav.v_n - self._prev[1])) / (nav.t - self._prev[0])
        self._prev = (nav.t, nav.v_n)
        roll, pitch, _ = nav.euler
        aided = (nav.mode is Mode.AIDED and nav.since_position_s <= MAX_SINCE_POSITION_S
                 and float(np.max(nav.std_v)) <= MAX_VELOCITY_SIGMA_MPS)
        v_f = float(np.mean(flow)) if flow else math.nan
        self.rows.append((v_f, float(v_axes[0]), float(v_axes[1]), roll, pitch, accel, float(aided)))


class _ObservedEstimator(Estimator):
    """The estimator, unchanged, reporting each event and its outputs to a :class:`_FlowReference`."""

    def __init__(self, params: EstimatorParams, reference: _FlowReference) -> None:
        super().__init__(params)
        self._reference = reference

    def handle(self, event: SensorEvent) -> list[Output]:
        outputs = super().handle(event)
        self._reference.observe(event, outputs)
        return outputs


def _refused_flow(reason: str) -> FlowFit:
    return FlowFit(None, np.full((2, 2), math.nan), math.nan, 0.0, 0.0, reason)


def calibrate_flow(recording: str | os.PathLike[str], cfg: Config) -> FlowFit:
    """Flow bias and scale (paper eq. 10, m/s and 1) from a recording; refused with a reason in the fit.

    Method in the module docstring. ``cfg`` describes the installation; its ``[flow] bias_mps``
    and ``scale_factor`` do not enter the result.
    """
    reference_cfg = cfg.model_copy(update={"flow": cfg.flow.model_copy(update={"enabled": False})})
    params = estimator_params(reference_cfg, "full")
    reference = _FlowReference(params)
    with open(os.devnull, "w", encoding="utf-8") as no_csv:
        run = ReplayRun(reference_cfg, no_csv, "full")
        run.estimator = _ObservedEstimator(params, reference)
        for rec in TlogReader(recording, raw_ids=frozenset({TUNNEL_ID})):
            if rec.msg is not None:
                run.feed(rec.t_usec * 1e-6, rec.msg)
            elif packet_header(rec.packet)[0] == TUNNEL_ID:
                run.feed_packet(rec.t_usec * 1e-6, rec.packet)
        run.finish()
    if reference.flow_events == 0:
        return _refused_flow("the recording has no mass-flow (SFM3000) samples")
    if run.decoder.counters.events[Source.MARVELMIND] == 0:
        return _refused_flow("the recording has no ultrasonic (Marvelmind) data: the reference speed is the EKF's "
                             "while ultrasonic position updates are fused")
    if not reference.rows:
        return _refused_flow("the estimator never initialised (no still period, or no IMU data)")
    v_f, v_ref, v_lat, roll, pitch, accel, aided_flag = np.array(reference.rows, dtype=float).T
    aided = aided_flag > 0.5
    if not np.any(aided):
        return _refused_flow("ultrasonic position updates were never fused well enough to give a reference speed")
    with np.errstate(invalid="ignore"):
        usable = (aided & np.isfinite(v_f) & (np.abs(v_lat) <= MAX_LATERAL_RATIO * v_ref)
                  & select_samples(pitch, roll, accel, v_ref, v_lat))
    fit = fit_flow_calibration(v_f[usable], v_ref[usable])
    if fit.reason is not None:
        what = (f"{int(np.count_nonzero(usable))} of {int(np.count_nonzero(aided))} ultrasonic-aided intervals "
                "are level, steady, forward flight with flow data")
        return FlowFit(None, fit.cov, fit.residual_rms_mps, fit.n_eff, fit.speed_spread_mps, f"{what}: {fit.reason}")
    return fit


def _number(value: float, decimals: int) -> str:
    """A TOML float with ``decimals`` digits after the point (never ``-0.0...``)."""
    return f"{round(value, decimals) + 0.0:.{decimals}f}"


def flow_values(fit: FlowFit) -> dict[str, str]:
    """The ``[flow]`` keys of a usable fit as TOML value texts."""
    assert fit.calibration is not None
    return {"bias_mps": _number(fit.calibration.bias_mps, 4), "scale_factor": _number(fit.calibration.scale, 4)}


def flow_toml(fit: FlowFit, recording: str | os.PathLike[str]) -> str:
    """The snippet to paste into the config: comment lines on the fit, then ``[flow]`` and its keys."""
    sigma_scale, sigma_bias = (math.sqrt(fit.cov[i, i]) for i in range(2))
    lines = [
        f"# flow calibration from {os.fspath(recording)} (v_ref = (v_f - bias_mps) / scale_factor)",
        f"# {fit.n_eff:.0f} samples of level, steady, forward, ultrasonic-aided flight; "
        f"reference speed spread {fit.speed_spread_mps:.3f} m/s",
        f"# residual RMS {fit.residual_rms_mps:.4f} m/s; 1-sigma: bias_mps {sigma_bias:.4f} m/s, "
        f"scale_factor {sigma_scale:.4f}",
        "[flow]",
    ]
    lines += [f"{key} = {value}" for key, value in flow_values(fit).items()]
    return "\n".join(lines) + "\n"


# --- magnetometer --------------------------------------------------------------------------------


def calibrate_mag(recording: str | os.PathLike[str], cfg: Config) -> MagCalResult:
    """Hard and soft iron (uT, body FRD) from every raw magnetometer sample of a recording.

    The samples are the decoder's MagEvents, as the flight controller reported them; the
    config's ``[mag]`` calibration is not applied. The radius is the data's own (``det(soft_iron)
    = 1``).
    """
    decoder = RecordingDecoder(decoder_settings(cfg))
    samples = [ev.m_b for rec in TlogReader(recording, raw_ids=frozenset({TUNNEL_ID})) if rec.msg is not None
               for ev in decoder.feed(rec.t_usec * 1e-6, rec.msg) if isinstance(ev, MagEvent)]
    if not samples:
        return MagCalResult(None, "3d", math.nan, math.nan, 0.0, math.nan, 0,
                            "the recording has no magnetometer samples (RAW_IMU, SCALED_IMU or HIGHRES_IMU "
                            "with a compass)")
    return fit_magnetometer(np.array(samples))


def mag_refusal(result: MagCalResult, allow_2d: bool) -> str | None:
    """Why ``result`` should not be used (None: usable); ``allow_2d`` accepts a 2D fallback."""
    if result.reason is not None:
        return result.reason
    if result.mode == "2d":
        if allow_2d:
            return None
        return (f"the samples are flat (spread ratio {result.spread_ratio:.2f}): the vehicle only yawed, so only "
                "a 2D (horizontal) fit is possible; turn the vehicle through all orientations by hand and record "
                "again, or pass --allow-2d to accept a heading-only calibration")
    if result.coverage < MIN_COVERAGE:
        return (f"the samples cover {result.coverage:.0%} of the field directions (minimum {MIN_COVERAGE:.0%}): "
                "turn the vehicle through all orientations and record again")
    return None


def mag_values(result: MagCalResult) -> dict[str, str]:
    """The ``[mag]`` keys of a usable fit as TOML value texts."""
    assert result.calibration is not None
    hard = ", ".join(_number(float(v), 2) for v in result.calibration.hard_iron_ut)
    rows = ", ".join("[" + ", ".join(_number(float(v), 4) for v in row) + "]"
                     for row in result.calibration.soft_iron)
    return {"hard_iron_ut": f"[{hard}]", "soft_iron": f"[{rows}]"}


def mag_toml(result: MagCalResult, recording: str | os.PathLike[str]) -> str:
    """The snippet to paste into the config: comment lines on the fit, then ``[mag]`` and its keys."""
    lines = [
        f"# magnetometer calibration from {os.fspath(recording)} (m_cal = soft_iron @ (m - hard_iron_ut))",
        f"# {result.mode} fit of {result.n_samples} samples: {'horizontal ' if result.mode == '2d' else ''}"
        f"radius {result.radius_ut:.2f} uT, "
        f"fit RMS {result.residual_rms_ut:.3f} uT, direction coverage {result.coverage:.0%}",
    ]
    if result.mode == "2d":
        lines += [
            "# WARNING: 2D fit (the vehicle only yawed): the body z axis is not calibrated (hard iron 0,",
            "# scale 1); good for the heading of near-level flight only, and the field norm and dip",
            "# checks are less reliable. Calibrate in 3D when you can.",
        ]
    lines.append("[mag]")
    lines += [f"{key} = {value}" for key, value in mag_values(result).items()]
    return "\n".join(lines) + "\n"


# --- editing the config file ---------------------------------------------------------------------


def _parse(text: str) -> dict[str, Any] | None:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return None


def _statements(lines: list[str]) -> list[tuple[str, int, int, tuple[str, ...]]]:
    """The TOML statements of a document: ``(kind, first line, end line, path)``.

    ``kind`` is ``table`` (``[a.b]``, path ``("a", "b")``), ``array`` (``[[a]]``) or ``key`` (a
    key/value pair, path ``(first key,)``); a statement spans ``lines[first:end]``. Found by
    parsing: a statement ends at the first line at which it parses on its own, so strings,
    arrays and comments spanning lines are handled as TOML does.
    """
    out: list[tuple[str, int, int, tuple[str, ...]]] = []
    i = 0
    while i < len(lines):
        stripped = lines[i].strip()
        if not stripped or stripped.startswith("#"):
            i += 1
            continue
        for end in range(i + 1, len(lines) + 1):
            parsed = _parse("".join(lines[i:end]))
            if parsed is not None:
                break
        else:
            raise ValueError(f"line {i + 1}: not a TOML statement")
        path: list[str] = []
        node: object = parsed
        kind = "array" if stripped.startswith("[[") else "table" if stripped.startswith("[") else "key"
        while isinstance(node, dict) and len(node) == 1:
            name, node = next(iter(node.items()))
            path.append(name)
            if kind == "key":
                break
            if isinstance(node, list):
                node = node[0]
        out.append((kind, i, end, tuple(path)))
        i = end
    return out


def _trailing_comment(lines: list[str]) -> str:
    """The comment (with the blanks before it) ending the statement ``lines``, or ''."""
    whole = _parse("".join(lines))
    last = lines[-1].rstrip("\r\n")
    head = "".join(lines[:-1])
    for p, char in enumerate(last):
        if char == "#" and _parse(head + last[:p]) == whole:
            value_end = len(last[:p].rstrip())
            return last[value_end:]
    return ""


def set_toml_keys(text: str, section: str, values: Mapping[str, str]) -> str:
    """``text`` with the keys of table ``[section]`` set to ``values`` (key -> TOML value text).

    Existing keys are replaced in place (their indentation, the spacing before ``=`` and a
    comment at the end of the statement are kept; comments inside a replaced multi-line value
    are not); missing keys are added after the section's last key; a missing section is appended
    at the end. Every other line is kept byte for byte, line endings included. Raises
    :class:`ValueError` when the section exists but not as a ``[section]`` table header (dotted
    keys, an inline table), or when the result would not parse to the old document with exactly
    these values changed.
    """
    old = tomllib.loads(text)
    newline = "\r\n" if "\r\n" in text else "\n"
    lines = text.splitlines(keepends=True)
    statements = _statements(lines)
    headers = [(k, s, e) for (k, s, e, path) in statements if k != "key" and path == (section,)]
    if section in old and not (headers and headers[0][0] == "table"):
        raise ValueError(f"[{section}] is not written as a '[{section}]' table (dotted keys or an inline table): "
                         "edit it by hand")
    if not headers:
        tail = "" if not text or text.endswith(("\n", "\r")) else newline
        block = [f"[{section}]"] + [f"{key} = {value}" for key, value in values.items()]
        new_text = text + tail + (newline if text.strip() else "") + newline.join(block) + newline
    else:
        header_end = headers[0][2]
        next_header = next((s for (k, s, _, _) in statements if k != "key" and s >= header_end), len(lines))
        keys = [(s, e, path[0]) for (k, s, e, path) in statements if k == "key" and header_end <= s < next_header]
        replaced: dict[int, tuple[int, str]] = {}
        for start, end, key in keys:
            if key in values:
                lead = lines[start][: lines[start].index("=")]
                replaced[start] = (end, f"{lead}= {values[key]}{_trailing_comment(lines[start:end])}{newline}")
        present = {key for (_, _, key) in keys}
        missing = [f"{key} = {value}{newline}" for key, value in values.items() if key not in present]
        insert_at = keys[-1][1] if keys else header_end
        out: list[str] = []
        i = 0
        while i < len(lines):
            if i == insert_at:
                out += missing
            end, line = replaced.get(i, (i + 1, lines[i]))
            out.append(line)
            i = end
        if insert_at == len(lines) and missing:
            if not out[-1].endswith(("\n", "\r")):
                out[-1] += newline
            out += missing
        new_text = "".join(out)
    expected = copy.deepcopy(old)
    expected.setdefault(section, {}).update({key: tomllib.loads(f"v = {value}")["v"] for key, value in values.items()})
    if _parse(new_text) != expected:
        raise ValueError(f"the edited [{section}] would not read back as intended: edit it by hand")
    return new_text


def write_config_keys(path: str | os.PathLike[str], section: str, values: Mapping[str, str]) -> None:
    """Update ``[section]`` keys of the config file ``path`` in place (see :func:`set_toml_keys`).

    The file is rewritten in place (its permissions and owner stay), then validated with
    :func:`load_config`; when that fails the original bytes are written back and a
    :class:`ConfigError` says so.
    """
    source = os.fspath(path)
    try:
        original = Path(source).read_bytes()
        text = original.decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{source}: cannot read the config to update it: {exc}") from None
    try:
        new_text = set_toml_keys(text, section, values)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{source}: cannot update [{section}] in place: {exc}") from None
    try:
        Path(source).write_bytes(new_text.encode("utf-8"))
    except OSError as exc:
        raise ConfigError(f"{source}: cannot write the config: {exc.strerror or exc}") from None
    try:
        load_config(source)
    except ConfigError as exc:
        Path(source).write_bytes(original)
        raise ConfigError(f"{exc} (after updating [{section}]; the original file was restored)") from None


# --- the commands --------------------------------------------------------------------------------


def _check_recording(recording: str) -> None:
    if not os.path.isfile(recording):
        raise InputError(f"{recording}: no such recording")


def run_calibrate_flow(recording: str, config: str, write: bool) -> int:
    """``quadlocd calibrate flow``: print the ``[flow]`` calibration (and write it); exit code 0."""
    cfg = load_config(config)
    _check_recording(recording)
    fit = calibrate_flow(recording, cfg)
    if fit.reason is not None:
        raise CalibrationError(f"{recording}: no flow calibration: {fit.reason}")
    print(flow_toml(fit, recording), end="")
    if write:
        write_config_keys(config, "flow", flow_values(fit))
        print(f"updated [flow] bias_mps, scale_factor in {config}", file=sys.stderr)
    return 0


def run_calibrate_mag(recording: str, config: str, write: bool, allow_2d: bool) -> int:
    """``quadlocd calibrate mag``: print the ``[mag]`` calibration (and write it); exit code 0."""
    cfg = load_config(config)
    _check_recording(recording)
    result = calibrate_mag(recording, cfg)
    reason = mag_refusal(result, allow_2d)
    if reason is not None:
        raise CalibrationError(f"{recording}: no magnetometer calibration: {reason}")
    print(mag_toml(result, recording), end="")
    if write:
        write_config_keys(config, "mag", mag_values(result))
        print(f"updated [mag] hard_iron_ut, soft_iron in {config}", file=sys.stderr)
    return 0
