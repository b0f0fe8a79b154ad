"""The files shipped for installations: configs/*.toml, the ArduPilot .parm, the systemd unit, the udev rule.

Independent truth: the config loader and the simulator for the TOML files, pymavlink's own
.parm reader and ArduPilot's parameter semantics (protocols.md sections 4 and 5, the ARMING_CHECK
bitmask of ``AP_Arming.cpp``) for the .parm, ``configparser`` and, where installed,
``systemd-analyze`` for the unit, the command line's exit codes for ``RestartPreventExitStatus``,
and the kernel's W^X policy (``PR_SET_MDWE``) for ``MemoryDenyWriteExecute``.
"""

from __future__ import annotations

import configparser
import ctypes
import ipaddress
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from pymavlink import mavparm

from quadlocd.cli import main as cli_main
from quadlocd.config import Config, load_config
from quadlocd.sim.scenario import builtin_names, load_scenario
from quadlocd.sim.simulate import installation_config

ROOT = Path(__file__).resolve().parents[3]
CONFIGS = ROOT / "configs"
SYSTEMD = ROOT / "systemd"
UNIT = SYSTEMD / "quadlocd.service"
RULE = SYSTEMD / "99-quadlocd-marvelmind.rules"
PARM = CONFIGS / "ardupilot-externalnav.parm"
TOML_FILES = sorted(CONFIGS.glob("*.toml"))


# --- TOML configs ----------------------------------------------------------------------------


def test_the_shipped_configs_are_there() -> None:
    names = {p.name for p in TOML_FILES}
    assert {"default.toml", "lattepanda.toml", "sim.toml"} <= names


@pytest.mark.parametrize("path", TOML_FILES, ids=lambda p: p.name)
def test_every_shipped_config_loads(path: Path) -> None:
    assert isinstance(load_config(path), Config)


NETWORK_SCHEMES = ("udpin", "udpout", "udpbcast", "udp", "tcpin", "tcp")  # pymavlink's, as HOST:PORT


@pytest.mark.parametrize("path", [p for p in TOML_FILES if p.name != "default.toml"], ids=lambda p: p.name)
def test_network_links_of_installation_configs_stay_on_loopback(path: Path) -> None:
    # (default.toml listens on all interfaces: that default is fixed by interfaces.md)
    scheme, _, rest = load_config(path).mavlink.url.partition(":")
    if scheme in NETWORK_SCHEMES:
        assert ipaddress.ip_address(rest.rpartition(":")[0]).is_loopback, rest


def test_lattepanda_installation() -> None:
    cfg = load_config(CONFIGS / "lattepanda.toml")
    assert (cfg.mavlink.url, cfg.mavlink.baud) == ("/dev/ttyS4", 921600)
    assert cfg.marvelmind.enabled and cfg.marvelmind.port == "/dev/marvelmind"
    assert cfg.flow.enabled and (cfg.flow.bus, cfg.flow.address) == (1, 0x40)
    assert cfg.recording.enabled and cfg.recording.directory == "/var/lib/quadlocd/recordings"
    assert cfg.logging.format == "json"
    assert cfg.estimator.strategy == "full"
    # every section is written out, so an installer sees all of them
    text = (CONFIGS / "lattepanda.toml").read_text(encoding="utf-8")
    assert [name for name, _ in cfg if f"\n[{name}]\n" not in text] == []


def test_sim_config_matches_the_simulated_installation() -> None:
    cfg = load_config(CONFIGS / "sim.toml")
    assert cfg.mavlink.url == "udpin:127.0.0.1:14550"
    assert cfg.marvelmind.port == "/tmp/quadlocd-sim/hedgehog"
    assert cfg.recording.directory == "/tmp/quadlocd-sim/recordings"
    assert not cfg.flow.enabled
    assert cfg.logging.format == "console"
    for name in builtin_names():  # the simulator's own description of its hall
        sim = installation_config(load_scenario(name))
        assert cfg.origin == sim.origin, name
        for key in ("map_yaw_deg", "map_origin_ned_m", "antenna_body_m", "latency_ms"):
            assert getattr(cfg.marvelmind, key) == getattr(sim.marvelmind, key), (name, key)
        for key in ("declination_deg", "field_ut", "inclination_deg"):
            assert getattr(cfg.mag, key) == getattr(sim.mag, key), (name, key)


# --- ArduPilot parameters --------------------------------------------------------------------

_PARM_LINE = re.compile(r"([A-Z][A-Z0-9_]*) (-?\d+(?:\.\d+)?)")


def _parm() -> dict[str, float]:
    """The .parm file read strictly: comment lines, blank lines and ``NAME VALUE`` lines only."""
    params: dict[str, float] = {}
    for number, line in enumerate(PARM.read_text(encoding="ascii").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        match = _PARM_LINE.fullmatch(line)
        assert match, f"line {number} is not 'NAME VALUE' (comments go on their own line): {line!r}"
        name, value = match.groups()
        assert len(name) <= 16, f"line {number}: ArduPilot parameter names have at most 16 characters"
        assert name not in params, f"line {number}: {name} set twice"
        params[name] = float(value)
    return params


def test_parm_reads_the_same_with_pymavlink() -> None:
    theirs = mavparm.MAVParmDict()
    assert theirs.load(str(PARM))
    assert dict(theirs) == _parm()


def test_parm_sets_what_external_navigation_needs() -> None:
    p = _parm()
    expected = {
        "SERIAL2_PROTOCOL": 2,  # MAVLink 2
        "AHRS_EKF_TYPE": 3, "EK3_ENABLE": 1, "EK2_ENABLE": 0,
        "VISO_POS_X": 0, "VISO_POS_Y": 0, "VISO_POS_Z": 0,  # quadlocd sends the IMU position
        "VISO_SCALE": 1,
        "VISO_POS_M_NSE": 0.05, "VISO_YAW_M_NSE": 0.05, "VISO_VEL_M_NSE": 0.1,
        "EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 6, "EK3_SRC1_VELZ": 6, "EK3_SRC1_YAW": 6,
        "GPS1_TYPE": 0,
    }
    assert {k: p.get(k) for k in expected} == expected
    assert p["VISO_TYPE"] in {1, 2, 3}
    assert p["EK3_SRC1_POSZ"] in {1, 6}  # baro or ExtNav
    assert 0 <= p["VISO_DELAY_MS"] <= 250  # ArduPilot's range
    assert p["VISO_QUAL_MIN"] <= 0  # VISION_POSITION_ESTIMATE carries quality 0: anything higher drops it all
    assert 0.05 <= p["VISO_VEL_M_NSE"] <= 5
    # yaw from quadlocd: the EKF must not also fuse the compass, whose field quadlocd still needs in RAW_IMU
    assert (p["COMPASS_ENABLE"], p["COMPASS_USE"], p["COMPASS_USE2"], p["COMPASS_USE3"]) == (1, 0, 0, 0)


def test_parm_link_matches_the_lattepanda_config() -> None:
    cfg = load_config(CONFIGS / "lattepanda.toml")
    ardupilot_baud = {57: 57600, 115: 115200, 230: 230400, 460: 460800, 500: 500000, 921: 921600}
    assert ardupilot_baud[int(_parm()["SERIAL2_BAUD"])] == cfg.mavlink.baud
    assert cfg.output.speed_estimate  # EK3_SRC1_VELXY = 6 needs VISION_SPEED_ESTIMATE
    assert cfg.mavlink.imu_rate_hz > 0  # rates are requested by quadlocd, not by SR2_* parameters


# ARMING_CHECK bits of ArduPilot's AP_Arming.cpp (Copter); 9 is Plane's airspeed.
ARMING_BITS = {0: "All", 1: "Barometer", 2: "Compass", 3: "GPS lock", 4: "INS", 5: "Parameters",
               6: "RC Channels", 7: "Board voltage", 8: "Battery Level", 10: "Logging Available",
               11: "Hardware safety switch", 12: "GPS Configuration", 13: "System", 14: "Mission",
               15: "Rangefinder", 16: "Camera", 17: "AuxAuth", 18: "VisualOdometry", 19: "FFT"}


def test_arming_checks_drop_only_the_gps_ones() -> None:
    value = int(_parm()["ARMING_CHECK"])
    enabled = {name for bit, name in ARMING_BITS.items() if value >> bit & 1}
    assert value < 1 << 20 and not value & 1 << 9
    assert enabled == set(ARMING_BITS.values()) - {"All", "GPS lock", "GPS Configuration"}


def test_parm_delay_is_the_measured_latency_with_its_source() -> None:
    lines = PARM.read_text(encoding="ascii").splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("VISO_DELAY_MS "))
    comment = " ".join(lines[max(0, i - 4):i])
    assert "docs/benchmarks.md" in comment
    assert 5 <= float(lines[i].split()[1]) <= 50  # a FC link's latency; 0 would disable the compensation


# --- systemd unit ----------------------------------------------------------------------------


def _unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",),
                                       empty_lines_in_values=False)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # keys are case-sensitive
    assert parser.read(UNIT, encoding="utf-8") == [str(UNIT)]
    return parser


def _all_values(key: str) -> list[str]:
    """Every value given to a repeatable key such as DeviceAllow= (configparser keeps only the last)."""
    return [line.split("=", 1)[1] for line in UNIT.read_text(encoding="utf-8").splitlines()
            if line.startswith(f"{key}=")]


def test_unit_service_settings() -> None:
    s = _unit()["Service"]
    assert s["Type"] == "notify" and s["NotifyAccess"] == "main"
    assert s["ExecStart"] == "/usr/local/bin/quadlocd run --config /etc/quadlocd/quadlocd.toml"
    assert (s["WatchdogSec"], s["Restart"], s["RestartSec"], s["TimeoutStopSec"]) == ("5", "on-failure", "2", "5")
    assert s["User"] == "quadlocd"
    assert s["SupplementaryGroups"].split() == ["dialout", "i2c"]
    assert s["StateDirectory"] == "quadlocd"
    assert s["UMask"] == "0027"
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "ProtectKernelTunables", "ProtectKernelModules",
                "ProtectKernelLogs", "ProtectControlGroups", "RestrictNamespaces", "LockPersonality",
                "MemoryDenyWriteExecute", "RestrictRealtime"):
        assert s[key] == "yes", key
    assert s["ProtectSystem"] == "strict" and s["CapabilityBoundingSet"] == ""
    assert s["SystemCallArchitectures"] == "native"
    assert _all_values("SystemCallFilter")[0] == "@system-service"
    assert "AF_UNIX" in s["RestrictAddressFamilies"].split()  # sd_notify's socket
    assert _unit()["Install"]["WantedBy"] == "multi-user.target"


def test_unit_devices() -> None:
    assert _unit()["Service"]["DevicePolicy"] == "closed"
    allowed = dict(value.split() for value in _all_values("DeviceAllow"))
    assert allowed == {"char-ttyACM": "rw", "char-ttyS": "rw", "char-i2c": "rw", "/dev/marvelmind": "rw"}


def test_unit_state_directory_holds_the_recordings() -> None:
    state = Path("/var/lib") / _unit()["Service"]["StateDirectory"]
    recordings = Path(load_config(CONFIGS / "lattepanda.toml").recording.directory)
    assert state in recordings.parents


def test_unit_does_not_restart_on_the_bad_config_exit_code(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[mavlink]\nbaud = 0\n", encoding="utf-8")
    code = cli_main(["check-config", str(bad)])
    assert _unit()["Service"]["RestartPreventExitStatus"].split() == [str(code)]


def _systemd_analyze() -> str:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze not installed")
    return tool


def test_unit_has_no_unknown_or_invalid_settings(tmp_path: Path) -> None:
    tool = _systemd_analyze()
    # verify also checks that ExecStart exists: point it at a program this machine has
    copy = tmp_path / "quadlocd.service"
    text = UNIT.read_text(encoding="utf-8")
    copy.write_text(re.sub(r"(?m)^ExecStart=/\S+", f"ExecStart={sys.executable}", text), encoding="utf-8")
    out = subprocess.run([tool, "verify", str(copy)], capture_output=True, text=True, check=False, timeout=60)
    assert out.returncode == 0 and out.stdout + out.stderr == "", out.stdout + out.stderr


def test_unit_exposure_level(tmp_path: Path) -> None:
    tool = _systemd_analyze()
    out = subprocess.run([tool, "security", "--offline=yes", str(UNIT)], capture_output=True, text=True,
                         check=False, timeout=60)
    match = re.search(r"Overall exposure level for quadlocd\.service: (\d+\.\d+)", out.stdout)
    if match is None:
        pytest.skip(f"systemd-analyze has no offline security analysis: {out.stderr.strip()[:200]}")
    assert float(match.group(1)) <= 2.0, out.stdout


# --- udev rule -------------------------------------------------------------------------------

_UDEV_PAIR = re.compile(r'([A-Z_]+)(\{[A-Za-z_]+\})?(==|!=|\+=|:=|=)"([^"]*)"')


def _rule_lines() -> list[str]:
    return [line for line in RULE.read_text(encoding="utf-8").splitlines() if line and not line.startswith("#")]


def test_udev_rule_names_the_hedgehog() -> None:
    (line,) = _rule_lines()
    assert 'SYMLINK+="marvelmind"' in line
    pairs = line.split(", ")
    parsed = [_UDEV_PAIR.fullmatch(pair) for pair in pairs]
    assert all(parsed), [p for p, m in zip(pairs, parsed, strict=True) if m is None]
    keys = {(m.group(1) + (m.group(2) or ""), m.group(3)): m.group(4) for m in parsed if m}
    assert keys[("SUBSYSTEM", "==")] == "tty"
    assert re.fullmatch("[0-9a-f]{4}", keys[("ATTRS{idVendor}", "==")])
    assert re.fullmatch("[0-9a-f]{4}", keys[("ATTRS{idProduct}", "==")])
    assert (keys[("GROUP", "=")], keys[("MODE", "=")]) == ("dialout", "0660")
    # the group the rule gives is one the unit's user has, the name is the one the config and unit use
    assert keys[("GROUP", "=")] in _unit()["Service"]["SupplementaryGroups"].split()
    assert load_config(CONFIGS / "lattepanda.toml").marvelmind.port == "/dev/" + keys[("SYMLINK", "+=")]


# --- MemoryDenyWriteExecute ------------------------------------------------------------------

_PR_SET_MDWE, _PR_MDWE_REFUSE_EXEC_GAIN = 65, 1

_UNDER_MDWE = textwrap.dedent("""
    import ctypes, mmap, sys
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl({set_mdwe}, {refuse}, 0, 0, 0) != 0:
        sys.exit(77)
    try:  # the policy is on: a writable and executable mapping is refused
        mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
        sys.exit(78)
    except PermissionError:
        pass
    import asyncio, serial, serial_asyncio_fast, smbus2, structlog  # the live daemon's modules
    asyncio.run(asyncio.sleep(0))
    from quadlocd.cli import main
    d = sys.argv[1]
    rc = main(["simulate", "--scenario", d + "/tiny.toml", "--seed", "3", "--out", d + "/f.tlog",
               "--truth", d + "/truth.csv", "--config-out", d + "/f.toml", "--quiet"])
    rc = rc or main(["replay", d + "/f.tlog", "--config", d + "/f.toml", "--out", d + "/est.csv", "--no-progress"])
    sys.exit(rc)
""").format(set_mdwe=_PR_SET_MDWE, refuse=_PR_MDWE_REFUSE_EXEC_GAIN)

_TINY_SCENARIO = """\
name = "tiny"
description = "a second of hover"

[route]
start_map_m = [10.0, 10.0]
start_yaw_deg = 0.0
takeoff_height_m = 1.0
repeat = 1
items = [{ hover_s = 1.0 }]
"""


def _kernel_has_mdwe() -> bool:
    """Whether PR_GET_MDWE (= PR_SET_MDWE + 1) exists, i.e. the kernel has the W^X policy."""
    return int(ctypes.CDLL(None).prctl(_PR_SET_MDWE + 1, 0, 0, 0, 0)) >= 0


@pytest.mark.skipif(not sys.platform.startswith("linux") or not _kernel_has_mdwe(),
                    reason="needs Linux 6.3+ (PR_SET_MDWE)")
def test_pipeline_runs_without_writable_executable_memory(tmp_path: Path) -> None:
    (tmp_path / "tiny.toml").write_text(_TINY_SCENARIO, encoding="utf-8")
    out = subprocess.run([sys.executable, "-c", _UNDER_MDWE, str(tmp_path)], capture_output=True, text=True,
                         cwd=ROOT, check=False, timeout=120)
    if out.returncode == 77:
        pytest.skip("PR_SET_MDWE refused here")
    assert out.returncode == 0, out.stdout + out.stderr
    assert len((tmp_path / "est.csv").read_text(encoding="utf-8").splitlines()) > 100
