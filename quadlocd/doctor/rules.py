"""The parameter checks: what configs/ardupilot-externalnav.parm sets that external navigation needs.

Each rule names the parameter under every firmware generation's name (the first one the FC has is
checked; none present: n/a, "absent on this firmware") and returns a :class:`Result` with the value to
set. Pure functions over an :class:`Observation`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.doctor.observation import Observation
from quadlocd.doctor.results import Result, Status, needs_reboot, param_fix, shown

EXTNAV: Final = 6
"""EK3_SRCn_* value ExternalNav."""
ARMING_ALL: Final = 1 << 0
ARMING_GPS: Final = (1 << 3) | (1 << 12)
"""ARMING_CHECK / ARMING_SKIPCHK bits 3 (GPS lock) and 12 (GPS configuration)."""
ARMING_VISODOM: Final = 1 << 18
"""The visual-odometry arming check (external navigation healthy)."""
PARM_ARMING_CHECK: Final = 1043958
"""ARMING_CHECK of configs/ardupilot-externalnav.parm: every check but All, GPS lock, GPS configuration."""
MAVLINK_PROTOCOLS: Final = (1, 2)
"""SERIALn_PROTOCOL MAVLink1, MAVLink2."""
DAEMON_MS: Final = 1.0
"""quadlocd's own time from an IMU sample's arrival to the estimate's send, ms (docs/benchmarks.md: 0.6)."""
DELAY_MARGIN_MS: Final = 20.0
"""VISO_DELAY_MS may exceed the measured latency by this much before it is flagged, ms."""
_BAUD_CODES: Final = {1: 1200, 2: 2400, 4: 4800, 9: 9600, 19: 19200, 38: 38400, 57: 57600, 111: 111100,
                      115: 115200, 230: 230400, 256: 256000, 460: 460800, 500: 500000, 921: 921600,
                      1500: 1500000, 2000: 2000000}
"""SERIALn_BAUD value -> bit/s (AP_SerialManager::map_baudrate; larger values are bit/s themselves)."""
BITS_PER_BYTE: Final = 10
"""A UART byte with start and stop bit."""


def baud_bps(code: float) -> int:
    """SERIALn_BAUD -> bit/s."""
    return _BAUD_CODES.get(int(code), int(code))


def baud_code(bps: int) -> int:
    """bit/s -> the SERIALn_BAUD value that gives it."""
    return next((code for code, rate in _BAUD_CODES.items() if rate == bps), bps)


def _present(obs: Observation, names: tuple[str, ...]) -> tuple[str, float] | None:
    for name in names:
        value = obs.value(name)
        if value is not None:
            return name, value
    return None


def _absent(names: tuple[str, ...]) -> Result:
    return Result(f"param {' / '.join(names)}", "n/a", "absent on this firmware", "-")


def _judge(name: str, value: float, good: bool, expected: str, why: str, want: float,
           severity: Status = "FAIL") -> Result:
    if good:
        return Result(f"param {name}", "ok", shown(value), expected)
    reboot = " +reboot" if needs_reboot(name) else ""
    return Result(f"param {name}", severity, f"{shown(value)}: {why}", expected, param_fix(name, want), (name, want),
                  f"{name} {shown(value)}, set {shown(want)}{reboot}")


@dataclass(frozen=True)
class Rule:
    """``names`` (per generation), ``allowed`` values (``want`` first is what --fix sets) or ``good`` test."""

    names: tuple[str, ...]
    want: float
    expected: str
    why: str
    severity: Status = "FAIL"
    good: Callable[[float], bool] | None = None

    def __call__(self, obs: Observation) -> Result:
        found = _present(obs, self.names)
        if found is None:
            return _absent(self.names)
        name, value = found
        good = self.good(value) if self.good is not None else value == self.want
        return _judge(name, value, good, self.expected, self.why, self.want, self.severity)


def _one_of(*allowed: float) -> Callable[[float], bool]:
    return lambda value: value in allowed


RULES: Final = (
    Rule(("AHRS_EKF_TYPE",), 3, "3 (EKF3)", "EKF3 is the estimator that fuses external navigation"),
    Rule(("EK3_ENABLE",), 1, "1", "EKF3 is not running"),
    Rule(("EK3_SRC1_POSXY",), EXTNAV, "6 (ExternalNav)", "horizontal position not from quadlocd"),
    Rule(("EK3_SRC1_VELXY",), EXTNAV, "6 (ExternalNav) or 0", "horizontal velocity from a source this vehicle lacks",
         good=_one_of(EXTNAV, 0)),
    Rule(("EK3_SRC1_POSZ",), 1, "1 (Baro) or 6", "height from a source this vehicle lacks", good=_one_of(1, EXTNAV)),
    Rule(("EK3_SRC1_VELZ",), EXTNAV, "6 (ExternalNav) or 0", "vertical velocity from a source this vehicle lacks",
         good=_one_of(EXTNAV, 0)),
    Rule(("EK3_SRC1_YAW",), EXTNAV, "6 (ExternalNav) or 1 (Compass)", "yaw from a source this vehicle lacks",
         good=_one_of(EXTNAV, 1)),
    Rule(("VISO_TYPE",), 1, "1 (MAVLink), 2 or 3", "external navigation is off: every estimate is ignored",
         good=lambda v: v in (1, 2, 3)),
    Rule(("VISO_QUAL_MIN",), 0, "<= 0", "estimates carry quality 0: every one is dropped", good=lambda v: v <= 0),
    Rule(("VISO_SCALE",), 1, "1", "positions scaled: quadlocd sends metres"),
    *(Rule((f"VISO_POS_{axis}",), 0, "0", "quadlocd already sends the IMU's position", "warn") for axis in "XYZ"),
    Rule(("VISO_POS_M_NSE",), 0.05, "<= 0.1 m", "a floor above quadlocd's covariance hides it", "warn",
         good=lambda v: v <= 0.1),
    Rule(("VISO_YAW_M_NSE",), 0.05, "<= 0.1 rad", "a floor above quadlocd's covariance hides it", "warn",
         good=lambda v: v <= 0.1),
    Rule(("GPS1_TYPE", "GPS_TYPE"), 0, "0 (none)", "a GPS is expected: arming checks and EKF wait for it"),
    Rule(("COMPASS_ENABLE",), 1, "1", "no compass field in RAW_IMU: quadlocd's magnetometer input is gone"),
    Rule(("FS_EKF_ACTION",), 1, "1 (Land), 2 or 3", "report only: nothing acts when quadlocd stops sending",
         good=lambda v: v in (1, 2, 3)),
    Rule(("FS_EKF_THRESH",), 0.8, "0.6..1.0 (0.8)", "the EKF failsafe the outage policy relies on is off or lax",
         good=lambda v: 0.0 < v <= 1.0),
    Rule(("EK2_ENABLE",), 0, "0", "EKF2 runs for nothing (CPU, memory)", "warn"),
)
"""The rules that look at one parameter alone."""


def compass_use(obs: Observation) -> list[Result]:
    """COMPASS_USE/2/3: 0 when yaw comes from quadlocd (EK3_SRC1_YAW 6); COMPASS_USE 1 when from the compass."""
    yaw = obs.value("EK3_SRC1_YAW")
    out = []
    for name in ("COMPASS_USE", "COMPASS_USE2", "COMPASS_USE3"):
        value = obs.value(name)
        if value is None:
            out.append(_absent((name,)))
        elif yaw == EXTNAV:
            out.append(_judge(name, value, value == 0, "0 (EK3_SRC1_YAW is 6)",
                              "the EKF fuses the indoor compass against quadlocd's yaw", 0, "warn"))
        elif yaw == 1 and name == "COMPASS_USE":
            out.append(_judge(name, value, value == 1, "1 (EK3_SRC1_YAW is 1: compass yaw)", "no yaw source", 1))
    return out


def arming(obs: Observation) -> Result:
    """ARMING_CHECK (up to 4.6: checks to run) or ARMING_SKIPCHK (4.7: checks to skip): GPS off, VisOdom on."""
    value = obs.value("ARMING_CHECK")
    if value is not None:
        bits = int(value)
        expected = "GPS bits 3, 12 and All (0) clear, visual odometry (18) set, e.g. 1043958"
        if bits & ARMING_ALL or bits & ARMING_GPS:
            want = PARM_ARMING_CHECK if bits & ARMING_ALL else (bits & ~ARMING_GPS) | ARMING_VISODOM
            return _judge("ARMING_CHECK", value, False, expected, "GPS checks on: arming is refused without GPS", want)
        return _judge("ARMING_CHECK", value, bool(bits & ARMING_VISODOM), expected,
                      "visual-odometry check off: arms without quadlocd's estimate", bits | ARMING_VISODOM, "warn")
    value = obs.value("ARMING_SKIPCHK")
    if value is None:
        return _absent(("ARMING_CHECK", "ARMING_SKIPCHK"))
    bits = int(value)
    want = (bits | ARMING_GPS) & ~(ARMING_VISODOM | ARMING_ALL)
    if bits & ARMING_GPS != ARMING_GPS:
        return _judge("ARMING_SKIPCHK", value, False, "bits 3 and 12 (GPS) set, 0 and 18 clear, e.g. 4104",
                      "GPS checks run: arming is refused without GPS", want)
    return _judge("ARMING_SKIPCHK", value, not bits & (ARMING_VISODOM | ARMING_ALL),
                  "bits 3 and 12 (GPS) set, 0 and 18 clear, e.g. 4104",
                  "visual-odometry check skipped: arms without quadlocd's estimate", want, "warn")


def stream_bytes_per_s(requested_hz: Mapping[int, float]) -> float:
    """Bytes per second the requested streams take on the wire (MAVLink 2, unsigned, no truncation)."""
    return sum(hz * (12 + mavlink2.mavlink_map[msg_id].unpacker.size) for msg_id, hz in requested_hz.items())


def serial_port(obs: Observation, requested_hz: Mapping[int, float], cfg_baud: int) -> list[Result]:
    """SERIALn_PROTOCOL (MAVLink 2) and SERIALn_BAUD (= ``[mavlink] baud`` on a serial link; fits the streams)."""
    n = obs.fc_serial
    if n is None:
        return [Result("param SERIALn_*", "n/a", "which SERIALn of the FC this link is on is unknown",
                       "--fc-serial N", "pass --fc-serial N (the FC port the companion is wired to: 2 for TELEM2)")]
    out = []
    name = f"SERIAL{n}_PROTOCOL"
    value = obs.value(name)
    if value is None:
        out.append(_absent((name,)))
    else:
        out.append(_judge(name, value, value == 2, "2 (MAVLink2)",
                          "MAVLink 1: no signing, no message extensions" if value == 1 else "not MAVLink", 2,
                          "warn" if value == 1 else "FAIL"))
    name = f"SERIAL{n}_BAUD"
    value = obs.value(name)
    if value is None:
        out.append(_absent((name,)))
        return out
    bps = baud_bps(value)
    need = stream_bytes_per_s(requested_hz)
    if obs.serial_link and bps != cfg_baud:
        out.append(_judge(name, value, False, f"{baud_code(cfg_baud)} ([mavlink] baud {cfg_baud})",
                          f"{bps} bit/s, not [mavlink] baud {cfg_baud}", baud_code(cfg_baud)))
    else:
        out.append(_judge(name, value, need * BITS_PER_BYTE <= bps, f">= {need * BITS_PER_BYTE:.0f} bit/s",
                          f"{bps // BITS_PER_BYTE} B/s, the requested streams need {need:.0f} B/s", 921, "FAIL"))
    return out


def viso_delay(obs: Observation) -> Result:
    """VISO_DELAY_MS against the latency measured here: the TIMESYNC round trip of this link (FC -> companion
    -> FC, the path an IMU sample takes to come back as an estimate), one main-loop period (ArduPilot sends
    RAW_IMU from its loop) and quadlocd's own processing (the daemon's latency figures are not seen here)."""
    value = obs.value("VISO_DELAY_MS")
    if value is None:
        return _absent(("VISO_DELAY_MS",))
    if obs.clock is None or obs.clock.rtt_s is None:
        return Result("param VISO_DELAY_MS", "n/a", f"{shown(value)}; no TIMESYNC round trip measured",
                      "the measured latency", "see the time check")
    loop_hz = obs.value("SCHED_LOOP_RATE") or 400.0
    latency_ms = obs.clock.rtt_s * 1e3 + 1e3 / loop_hz + DAEMON_MS
    want = max(10, math.ceil(latency_ms))
    expected = (f"{latency_ms:.1f}..{latency_ms + DELAY_MARGIN_MS:.0f} ms (measured: TIMESYNC round trip + loop "
                f"+ quadlocd)")
    return _judge("VISO_DELAY_MS", value, latency_ms <= value <= latency_ms + DELAY_MARGIN_MS, expected,
                  "estimates fused at the wrong time: oscillation in position hold", want, "warn")


def parameter_checks(obs: Observation, requested_hz: Mapping[int, float], cfg_baud: int) -> list[Result]:
    """Every parameter check, in the order of configs/ardupilot-externalnav.parm."""
    return [*serial_port(obs, requested_hz, cfg_baud), *(rule(obs) for rule in RULES), viso_delay(obs),
            *compass_use(obs), arming(obs)]


def parameter_names(fc_serial: int | None) -> list[str]:
    """The parameters the checks read (the stream-rate ones follow once the MAVLink channel is known)."""
    names = [name for rule in RULES for name in rule.names]
    names += ["COMPASS_USE", "COMPASS_USE2", "COMPASS_USE3", "ARMING_CHECK", "ARMING_SKIPCHK", "VISO_DELAY_MS",
              "SCHED_LOOP_RATE"]
    if fc_serial is not None:
        names += [f"SERIAL{m}_PROTOCOL" for m in range(fc_serial + 1)] + [f"SERIAL{fc_serial}_BAUD"]
    return names
