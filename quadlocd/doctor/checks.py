"""The doctor's checks: pure functions from an :class:`Observation` (and the config) to :class:`Result` lists.

Parameters are in :mod:`quadlocd.doctor.rules`; here the streams (achieved against requested rates, a
shortfall explained by the link's baud budget, an SRn_*/MAVn_* stream-rate override or ArduPilot's
scheduler), the origin, the FC clock (TIMESYNC) and whether ArduPilot uses quadlocd's estimates.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.config import Config
from quadlocd.doctor.observation import Observation, StreamStats
from quadlocd.doctor.results import Result, Status, shown
from quadlocd.doctor.rules import BITS_PER_BYTE, MAVLINK_PROTOCOLS, baud_bps, parameter_checks, stream_bytes_per_s

OK_RATIO: Final = 0.9
"""Achieved / requested rate at or above this is ok."""
FAIL_RATIO: Final = 0.5
"""Below this a shortfall is a failure (between the two: a warning)."""
STREAM_GROUPS: Final = {
    mavlink2.MAVLINK_MSG_ID_RAW_IMU: "RAW_SENS", mavlink2.MAVLINK_MSG_ID_SCALED_PRESSURE: "RAW_SENS",
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: "EXTRA1", mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME: "EXTRA3",
}
"""Message id -> the ArduPilot stream group it belongs to (protocols.md section 3.2)."""
RTT_WARN_S: Final = 0.020
"""A TIMESYNC round trip above this is a slow or congested link, s."""
SPREAD_WARN_S: Final = 0.005
"""Offsets of the best round trips spread more than this: the clock estimate is poor, s."""
POSITION_AGREEMENT_M: Final = 0.5
"""LOCAL_POSITION_NED within this of our last estimate counts as agreeing, m."""
EXTNAV_RATES_HZ: Final = {mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 2.0,
                          mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 4.0}
"""Requested for the external-navigation check (by the doctor and the daemon), Hz: not among the sensor streams
of :func:`quadlocd.daemon.requested_rates` the stream checks and the baud budget count (~200 B/s)."""


def mavlink_channel(obs: Observation) -> int | None:
    """The MAVLink channel of ``fc_serial``: how many lower SERIALm speak MAVLink (ArduPilot numbers its
    MAVLink links in serial-port order; SRk_* and MAV(k+1)_* are channel k's stream rates)."""
    n = obs.fc_serial
    if n is None:
        return None
    protocols = [obs.value(f"SERIAL{m}_PROTOCOL") for m in range(n)]
    if any(p is None for p in protocols):
        return None
    return sum(1 for p in protocols if p in MAVLINK_PROTOCOLS)


def stream_rate_names(channel: int) -> list[str]:
    """The stream-rate parameters of MAVLink channel ``channel`` under both namings (SRk_ up to 4.6, MAV(k+1)_)."""
    groups = sorted(set(STREAM_GROUPS.values()))
    return [f"SR{channel}_{g}" for g in groups] + [f"MAV{channel + 1}_{g}" for g in groups]


def _explain(stream: StreamStats, achieved: float, obs: Observation,
             requested: Mapping[int, float]) -> tuple[str, str]:
    """Why ``stream`` falls short, as far as the observation tells: the fix, and the fix in a few words."""
    loop_hz = obs.value("SCHED_LOOP_RATE") or 400.0
    if stream.result is not None and stream.result != mavlink2.MAV_RESULT_ACCEPTED:
        name = mavlink2.enums["MAV_RESULT"][stream.result].name
        if stream.result == mavlink2.MAV_RESULT_DENIED and stream.requested_hz > 0.8 * loop_hz:
            return (f"SET_MESSAGE_INTERVAL {name}: faster than 0.8 x SCHED_LOOP_RATE {shown(loop_hz)} Hz; "
                    f"lower the [mavlink] rate or raise SCHED_LOOP_RATE"), "lower [mavlink] rate"
        return f"SET_MESSAGE_INTERVAL answered {name}", "rate refused"
    if stream.result is None and stream.requested_hz > 0 and stream.msg_id in requested:
        return ("SET_MESSAGE_INTERVAL never acknowledged: is the link one-way, or the FC another autopilot?",
                "not ACKed")
    baud = obs.value(f"SERIAL{obs.fc_serial}_BAUD") if obs.fc_serial is not None else None
    if baud is not None:
        need, have = stream_bytes_per_s(requested), baud_bps(baud) / BITS_PER_BYTE
        if need > have:
            return (f"baud budget: the requested streams need {need:.0f} B/s, SERIAL{obs.fc_serial}_BAUD "
                    f"{shown(baud)} gives {have:.0f} B/s; set SERIAL{obs.fc_serial}_BAUD 921 and [mavlink] baud "
                    f"921600"), f"set SERIAL{obs.fc_serial}_BAUD 921"
    channel = mavlink_channel(obs)
    group = STREAM_GROUPS.get(stream.msg_id)
    if channel is not None and group is not None:
        for name in (f"SR{channel}_{group}", f"MAV{channel + 1}_{group}"):
            rate = obs.value(name)
            if rate and abs(rate - achieved) <= max(1.0, 0.3 * rate):
                return (f"{name} = {shown(rate)} Hz: a stream-rate request (a ground station's REQUEST_DATA_STREAM "
                        f"writes it) overrides SET_MESSAGE_INTERVAL; set {name} 0 and keep ground stations from "
                        f"requesting streams on this link (MAV{channel + 1}_OPTIONS bit 2 where it exists)"), \
                    f"set {name} 0"
    interval_ms = math.floor(1e3 / stream.requested_hz) if stream.requested_hz > 0 else 0
    return (f"ArduPilot's scheduler: streams go out from the main loop (SCHED_LOOP_RATE {shown(loop_hz)} Hz) in "
            f"whole-ms intervals ({interval_ms} ms here), one rate bucket at a time within the loop's time budget "
            f"(GCS update_send); a late loop (a busy FC, SITL on a loaded host) sends a bucket late and the "
            f"schedule restarts from then; and every stream goes 4x slower while the FC sends a parameter list, "
            f"mission or FTP on this link (a ground station sharing it)"), "FC busy (scheduler)"


def _rate(hz: float) -> str:
    """A rate in a few characters: ``48``, ``9.8``."""
    return f"{hz:.0f}" if hz >= 10 else f"{hz:.1f}"


def stream_checks(obs: Observation, requested: Mapping[int, float]) -> list[Result]:
    """Achieved against requested rate of every stream the daemon needs (HEARTBEAT: 1 Hz)."""
    out = []
    for stream in obs.streams:
        achieved = stream.achieved_hz(obs.window_s)
        check = f"stream {stream.name}"
        expected = f">= {OK_RATIO * stream.requested_hz:.1f} Hz (requested {shown(stream.requested_hz)} Hz)"
        found = f"{achieved:.1f} Hz ({stream.received} in {obs.window_s:.1f} s)"
        ratio = achieved / stream.requested_hz if stream.requested_hz > 0 else 1.0
        if ratio >= OK_RATIO:
            out.append(Result(check, "ok", found, expected))
        else:
            status: Status = "FAIL" if ratio < FAIL_RATIO else "warn"
            fix, brief = _explain(stream, achieved, obs, requested)
            out.append(Result(check, status, found, expected, fix,
                              brief=f"{stream.name} {_rate(achieved)}/{shown(stream.requested_hz)}Hz, {brief}"))
    return out


def origin_check(obs: Observation, cfg: Config) -> Result:
    """The FC's EKF origin: ours ([origin] in degE7 and mm, as the daemon sends it), or none set yet."""
    o = cfg.origin
    ours = (round(o.lat_deg * 1e7), round(o.lon_deg * 1e7), round(o.alt_m * 1e3))
    expected = f"[origin] {o.lat_deg:.7f}, {o.lon_deg:.7f}, {o.alt_m:.3f} m, or none yet"
    if obs.origin is None:
        return Result("origin", "ok", "not set yet (takeable this boot: quadlocd sets [origin] when it starts)",
                      expected)
    lat, lon, alt = obs.origin
    found = f"{lat * 1e-7:.7f}, {lon * 1e-7:.7f}, {alt * 1e-3:.3f} m"
    if obs.origin == ours:
        return Result("origin", "ok", found, expected)
    return Result("origin", "FAIL", f"{found}: another origin (a ground station or another companion set it)",
                  expected, "reboot the flight controller (ArduPilot keeps its origin until it reboots), then start "
                  "quadlocd; or make [origin] this one if it is the site's",
                  brief="FC origin is not [origin]; reboot FC")


def time_check(obs: Observation) -> Result:
    """TIMESYNC round trip and the spread of the offsets the FC clock estimate uses."""
    q = obs.clock
    expected = f"TIMESYNC answered, round trip <= {RTT_WARN_S * 1e3:.0f} ms, spread <= {SPREAD_WARN_S * 1e3:.0f} ms"
    if q is None or q.rtt_s is None or q.spread_s is None:
        return Result("time", "FAIL", "no TIMESYNC answer from the FC", expected,
                      "the daemon then maps the FC clock from arrival times only: check that nothing between "
                      "(a router, a radio) drops TIMESYNC, and that the FC is ArduPilot")
    found = (f"round trip {q.rtt_s * 1e3:.2f} ms, offset spread {q.spread_s * 1e3:.2f} ms over {q.samples} "
             f"round trips, source {q.source}")
    if q.rtt_s > RTT_WARN_S or q.spread_s > SPREAD_WARN_S:
        return Result("time", "warn", found, expected,
                      "a slow or congested link: raise the baud rate, drop other streams on it, or use USB")
    return Result("time", "ok", found, expected)


def extnav_check(obs: Observation) -> Result:
    """Whether ArduPilot uses quadlocd's estimates: EKF_STATUS_REPORT, its STATUSTEXT, LOCAL_POSITION_NED."""
    expected = "EKF pos_horiz_abs set, not in constant-position mode; LOCAL_POSITION_NED = our estimate"
    said = any("is using external nav" in text for text in obs.statustexts)
    flags = obs.ekf_flags
    if flags is None:
        return Result("extnav", "n/a", "no EKF_STATUS_REPORT received", expected,
                      "cannot be judged: is the FC ArduPilot with EKF3 running?")
    using = bool(flags & mavlink2.EKF_POS_HORIZ_ABS) and not flags & mavlink2.EKF_CONST_POS_MODE
    found = f"EKF flags 0x{flags:04x} ({'absolute position' if using else 'no absolute position'})"
    if said:
        found += ", said 'is using external nav'"
    if obs.vision_received == 0:
        if using or said:
            return Result("extnav", "ok", found + "; estimates arrive on another link", expected)
        return Result("extnav", "n/a", found + "; no quadlocd estimates seen", expected,
                      "cannot be judged yet: start quadlocd (quadlocd run) and run the doctor again")
    found += f"; {obs.vision_received} quadlocd estimates seen"
    if not using:
        return Result("extnav", "FAIL", found + ", not used", expected,
                      "fix the parameter failures above (VISO_TYPE, EK3_SRC1_POSXY, AHRS_EKF_TYPE, ...), reboot the "
                      "flight controller; the origin must be set", brief="EKF ignores our estimate; fix VISO/EK3")
    if obs.local_position is not None and obs.vision_position is not None:
        gap = math.dist(obs.local_position, obs.vision_position)
        if gap > POSITION_AGREEMENT_M:
            return Result("extnav", "FAIL", f"{found}; LOCAL_POSITION_NED {gap:.2f} m from our estimate", expected,
                          "check VISO_POS_*, VISO_SCALE and the origin: the EKF reads our estimate elsewhere",
                          brief=f"EKF {_rate(gap)}m off ours; check VISO_POS/origin")
        found += f"; LOCAL_POSITION_NED within {gap:.2f} m"
    return Result("extnav", "ok", found, expected)


def all_checks(obs: Observation, cfg: Config, requested: Mapping[int, float]) -> list[Result]:
    """Every check, in report order: parameters, streams, origin, time, external navigation."""
    return [*parameter_checks(obs, requested, cfg.mavlink.baud), *stream_checks(obs, requested),
            origin_check(obs, cfg), time_check(obs), extnav_check(obs)]
