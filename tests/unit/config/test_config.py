"""The config: defaults, the loader's precise errors through the real CLI, and the TOML writer.

Independent truth: the defaults and the sample file are copied from interfaces.md section 5;
positions of bad bytes are counted by hand; tomllib (not our code) parses what dump_toml writes.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from quadlocd import cli
from quadlocd.config import Config, config_from_dict, dump_toml, load_config
from quadlocd.core.errors import ConfigError

REPO = Path(__file__).resolve().parents[3]
DEFAULT_TOML = REPO / "configs" / "default.toml"

INTERFACES_SAMPLE = """
[origin]              # geodetic origin of the local NED frame; also sent as SET_GPS_GLOBAL_ORIGIN
lat_deg = 51.0795
lon_deg = -114.1337
alt_m = 1100.0

[mavlink]
url = "udpin:0.0.0.0:14550"      # pymavlink-style connection string
baud = 921600                    # for a serial device
system_id = 1                     # our own ids on the link
component_id = 197

[marvelmind]
enabled = true
port = "/dev/ttyACM0"
baud = 115200
map_yaw_deg = 90.0
map_origin_ned_m = [0.0, 0.0, 0.0]
antenna_body_m = [0.0, 0.0, -0.10]
latency_ms = 0.0

[flow]
enabled = true
bus = 1
address = 0x40
offset = 32000
scale = 140.0
mps_per_slm = 0.053
axis_body = [1.0, 0.0, 0.0]
bias_mps = 0.0
scale_factor = 1.0

[mag]
declination_deg = 0.0
hard_iron_ut = [0.0, 0.0, 0.0]
soft_iron = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
"""
"""The fixed keys and defaults, as printed in interfaces.md section 5."""


def write(tmp_path: Path, text: str | bytes, name: str = "cfg.toml") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    return path


def check_config(path: Path | str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Run ``quadlocd check-config PATH`` in-process: (exit code, stdout, stderr)."""
    code = cli.main(["check-config", str(path)])
    out, err = capsys.readouterr()
    return code, out, err


def error_line(path: Path | str, capsys: pytest.CaptureFixture[str]) -> str:
    """The one stderr line of a failing check-config, after the ``quadlocd check-config: FILE: `` prefix."""
    code, out, err = check_config(path, capsys)
    assert code == 2
    assert out == ""
    assert "Traceback" not in err
    assert err.endswith("\n") and err.count("\n") == 1
    prefix = f"quadlocd check-config: {path}: "
    assert err.startswith(prefix), err
    return err[len(prefix) : -1]


# --- defaults ------------------------------------------------------------------------------------


def test_empty_file_gives_the_defaults_of_the_interface(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, ""))
    assert cfg == Config()
    assert (cfg.origin.lat_deg, cfg.origin.lon_deg, cfg.origin.alt_m) == (51.0795, -114.1337, 1100.0)
    assert cfg.mavlink.url == "udpin:0.0.0.0:14550"
    assert (cfg.mavlink.baud, cfg.mavlink.system_id, cfg.mavlink.component_id) == (921600, 1, 197)
    assert cfg.marvelmind.enabled is True
    assert (cfg.marvelmind.port, cfg.marvelmind.baud) == ("/dev/ttyACM0", 115200)
    assert cfg.marvelmind.map_yaw_deg == 90.0
    assert cfg.marvelmind.map_origin_ned_m == (0.0, 0.0, 0.0)
    assert cfg.marvelmind.antenna_body_m == (0.0, 0.0, -0.10)
    assert cfg.marvelmind.latency_ms == 0.0
    assert cfg.flow.enabled is True
    assert (cfg.flow.bus, cfg.flow.address, cfg.flow.offset) == (1, 64, 32000)
    assert (cfg.flow.scale, cfg.flow.mps_per_slm) == (140.0, 0.053)
    assert cfg.flow.axis_body == (1.0, 0.0, 0.0)
    assert (cfg.flow.bias_mps, cfg.flow.scale_factor) == (0.0, 1.0)
    assert cfg.mag.declination_deg == 0.0
    assert cfg.mag.hard_iron_ut == (0.0, 0.0, 0.0)
    assert cfg.mag.soft_iron == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    assert (cfg.logging.level, cfg.logging.format) == ("info", "auto")
    assert cfg.recording.enabled is True
    assert cfg.recording.directory == "/var/lib/quadlocd/recordings"
    assert (cfg.recording.max_file_mb, cfg.recording.max_total_mb) == (64, 2048)
    assert cfg.recording.flush_interval_s == 1.0


def test_the_interface_sample_loads_to_the_defaults(tmp_path: Path) -> None:
    assert load_config(write(tmp_path, INTERFACES_SAMPLE)) == Config()


def test_default_toml_equals_the_defaults_and_lists_every_key() -> None:
    assert load_config(DEFAULT_TOML) == Config()
    written = tomllib.loads(DEFAULT_TOML.read_text(encoding="utf-8"))
    expected = {name: set(type(section).model_fields) for name, section in Config()}
    assert {name: set(keys) for name, keys in written.items()} == expected


def test_default_toml_comments_every_key() -> None:
    for number, line in enumerate(DEFAULT_TOML.read_text(encoding="utf-8").splitlines(), 1):
        if "=" in line and not line.lstrip().startswith("#"):
            assert "#" in line.split("=", 1)[1], f"default.toml line {number} has no comment: {line}"


def test_valid_file_exits_0(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, "[flow]\naddress = 0x41\n[mag]\ndeclination_deg = 14\n")
    assert check_config(path, capsys) == (0, f"{path}: OK\n", "")
    cfg = load_config(path)
    assert cfg.flow.address == 0x41
    assert cfg.mag.declination_deg == 14.0 and isinstance(cfg.mag.declination_deg, float)


def test_config_is_frozen() -> None:
    cfg = Config()
    with pytest.raises(ValidationError):
        cfg.flow.bus = 2  # type: ignore[misc]
    assert hash(cfg) == hash(Config())


def test_programmatic_dict_accepts_tuples_and_names_its_source() -> None:
    cfg = config_from_dict({"flow": {"axis_body": (0, 1, 0)}})
    assert cfg.flow.axis_body == (0.0, 1.0, 0.0)
    with pytest.raises(ConfigError, match=r"^scenario 'hover': flow\.bus: expected an integer"):
        config_from_dict({"flow": {"bus": "1"}}, source="scenario 'hover'")


# --- the file itself -----------------------------------------------------------------------------


def test_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert error_line(tmp_path / "nope.toml", capsys) == "file does not exist"


def test_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert error_line(tmp_path, capsys) == "is a directory, not a config file"


def test_path_through_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, "") / "inner.toml"
    assert error_line(path, capsys) == "cannot read the file: Not a directory"


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their mode")
def test_unreadable_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, "")
    path.chmod(0)
    assert error_line(path, capsys) == "cannot read the file: Permission denied"


def test_not_utf8_names_line_and_column_of_the_bad_byte(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, b"[origin]\nlat_deg = 1.0\n# caf\xe9 (latin-1)\n")
    assert error_line(path, capsys) == "not UTF-8 text: byte 0xe9 at line 3, column 6"


def test_not_toml_names_line_and_column(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, "[flow]\naddress = \n")
    assert error_line(path, capsys) == "not valid TOML: Invalid value (at line 2, column 11)"


def test_integer_too_long_for_python(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, "[origin]\nalt_m = 1" + "0" * 5000 + "\n")
    assert error_line(path, capsys) == "not valid TOML: an integer with too many digits"


# --- values and keys -----------------------------------------------------------------------------

BROKEN = [
    ("[flow]\nbus = 'one'\n", "flow.bus: expected an integer, found 'one' (string)"),
    ("[flow]\nbus = 1.0\n", "flow.bus: expected an integer, found 1.0 (float)"),
    ("[flow]\nenabled = 1\n", "flow.enabled: expected true or false, found 1 (integer)"),
    ("[origin]\nlat_deg = true\n", "origin.lat_deg: expected a number, found True (boolean)"),
    ("[origin]\nalt_m = nan\n", "origin.alt_m: expected a finite number, found nan (float)"),
    ("[marvelmind]\nport = 5\n", "marvelmind.port: expected a string, found 5 (integer)"),
    ("origin = 5\n", "origin: expected a table, found 5 (integer)"),
    ("[flow]\nadress = 0x41\n", "flow.adress: unknown key 'adress' in [flow] (did you mean 'address'?)"),
    ("[marvelmnd]\n", "marvelmnd: unknown section [marvelmnd] (did you mean [marvelmind]?)"),
    ("lat_deg = 45.0\n[origin]\n", "lat_deg: unknown top-level key 'lat_deg' (it belongs in [origin])"),
    ("[flow]\nport = '/dev/x'\n", "flow.port: unknown key 'port' in [flow] (it belongs in [marvelmind])"),
    (
        "[mag]\nxyzzy = 1\n",
        "mag.xyzzy: unknown key 'xyzzy' in [mag] (valid keys: declination_deg, hard_iron_ut, soft_iron, field_ut, "
        "inclination_deg)",
    ),
    (
        "[estimatr]\nq = 1\n",
        "estimatr: unknown section [estimatr] (did you mean [estimator]?)",
    ),
    ("[origin]\nlat_deg = 90.5\n", "origin.lat_deg: expected a number in [-90, 90], found 90.5 (float)"),
    ("[origin]\nlon_deg = -181\n", "origin.lon_deg: expected a number in [-180, 180], found -181 (integer)"),
    ("[mavlink]\nbaud = 0\n", "mavlink.baud: expected an integer >= 1, found 0 (integer)"),
    ("[mavlink]\nsystem_id = 0\n", "mavlink.system_id: expected an integer in 1..255, found 0 (integer)"),
    (
        "[mavlink]\ncomponent_id = 256\n",
        "mavlink.component_id: expected an integer in 1..255, found 256 (integer)",
    ),
    (
        "[mavlink]\nurl = 'udpin:0.0.0.0'\n",
        "mavlink.url: expected 'udpin:HOST:PORT' with a port in 1..65535, found 'udpin:0.0.0.0' (string)",
    ),
    (
        "[mavlink]\nurl = 'tcp:127.0.0.1:70000'\n",
        "mavlink.url: expected 'tcp:HOST:PORT' with a port in 1..65535, found 'tcp:127.0.0.1:70000' (string)",
    ),
    ("[mavlink]\nurl = ' '\n", "mavlink.url: expected a non-empty string, found ' ' (string)"),
    ("[flow]\naddress = 0x80\n", "flow.address: expected an integer in 0x08..0x77, found 128 (integer)"),
    ("[flow]\noffset = 65536\n", "flow.offset: expected an integer in 0..65535, found 65536 (integer)"),
    ("[flow]\nbus = -1\n", "flow.bus: expected an integer >= 0, found -1 (integer)"),
    ("[flow]\nscale = 0.0\n", "flow.scale: expected a non-zero number, found 0.0 (float)"),
    ("[flow]\nscale_factor = 0\n", "flow.scale_factor: expected a number > 0, found 0 (integer)"),
    ("[flow]\nmps_per_slm = -0.05\n", "flow.mps_per_slm: expected a number > 0, found -0.05 (float)"),
    (
        "[marvelmind]\nlatency_ms = -1.0\n",
        "marvelmind.latency_ms: expected a number >= 0, found -1.0 (float)",
    ),
    (
        "[mag]\ndeclination_deg = 200\n",
        "mag.declination_deg: expected a number in [-180, 180], found 200 (integer)",
    ),
    (
        "[marvelmind]\nmap_yaw_deg = 361.0\n",
        "marvelmind.map_yaw_deg: expected a number in [-360, 360], found 361.0 (float)",
    ),
    (
        "[flow]\naxis_body = [0.0, 0.0, 0.0]\n",
        "flow.axis_body: expected a non-zero vector, found [0.0, 0.0, 0.0] (array of 3 items)",
    ),
    (
        "[marvelmind]\nmap_origin_ned_m = [1.0, 2.0, 'x']\n",
        "marvelmind.map_origin_ned_m[2]: expected a number, found 'x' (string)",
    ),
    (
        "[marvelmind]\nmap_origin_ned_m = [1.0, 2.0]\n",
        "marvelmind.map_origin_ned_m: expected an array of 3 numbers, found [1.0, 2.0] (array of 2 items)",
    ),
    (
        "[marvelmind]\nantenna_body_m = 0.1\n",
        "marvelmind.antenna_body_m: expected an array of 3 numbers, found 0.1 (float)",
    ),
    (
        "[mag]\nsoft_iron = [[1, 0, 0], [0, 1, 0], [0, 0, '1']]\n",
        "mag.soft_iron[2][2]: expected a number, found '1' (string)",
    ),
    (
        "[mag]\nsoft_iron = [[1, 0, 0], [0, 1], [0, 0, 1]]\n",
        "mag.soft_iron[1]: expected an array of 3 numbers, found [0, 1] (array of 2 items)",
    ),
    (
        "[mag]\nsoft_iron = [1, 0, 0]\n",
        "mag.soft_iron[0]: expected an array of 3 numbers, found 1 (integer) "
        "(and 2 more: mag.soft_iron[1], mag.soft_iron[2])",
    ),
    (
        "[mag]\nsoft_iron = [[1, 2, 3], [4, 5, 6], [7, 8, 9]]\n",
        "mag.soft_iron: expected an invertible 3x3 matrix (the rows of this one are linearly dependent), "
        "found [[1, 2, 3], [4, 5, 6], [7, 8, 9]] (array of 3 items)",
    ),
    (
        "[mag]\nsoft_iron = [[1, 0, 0], [0, 0, 0], [0, 0, 1]]\n",
        "mag.soft_iron: expected an invertible 3x3 matrix (this one has a zero row), "
        "found [[1, 0, 0], [0, 0, 0], [0, 0, 1]] (array of 3 items)",
    ),
    (
        "[logging]\nlevel = 'INFO'\n",
        "logging.level: expected one of 'debug', 'info', 'warning', 'error' or 'critical', found 'INFO' (string)",
    ),
    (
        "[logging]\nformat = 'text'\n",
        "logging.format: expected one of 'auto', 'console' or 'json', found 'text' (string)",
    ),
    (
        "[recording]\nmax_file_mb = 100\nmax_total_mb = 50\n",
        "recording.max_total_mb: expected an integer >= max_file_mb (100), found 50 (integer)",
    ),
    (
        "[recording]\nflush_interval_s = 0\n",
        "recording.flush_interval_s: expected a number > 0, found 0 (integer)",
    ),
    ("[recording]\ndirectory = ''\n", "recording.directory: expected a non-empty string, found '' (string)"),
    (
        '[flow]\n"odd key" = 1\n',
        'flow."odd key": unknown key "odd key" in [flow] (valid keys: enabled, bus, '
        "address, offset, scale, mps_per_slm, axis_body, lever_body_m, bias_mps, scale_factor, rate_hz)",
    ),
]


@pytest.mark.parametrize(("text", "message"), BROKEN, ids=[m.split(":")[0] for _, m in BROKEN])
def test_broken_value_gives_one_precise_line(
    text: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert error_line(write(tmp_path, text), capsys) == message


def test_soft_iron_invertibility_is_scale_free() -> None:
    scaled = [[1e-200, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1e200]]  # det 1, rows orthogonal
    assert config_from_dict({"mag": {"soft_iron": scaled}}).mag.soft_iron[2][2] == 1e200
    nearly = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 1e-12]]  # row 3 = row 1 + row 2 + 1e-12 z
    with pytest.raises(ConfigError, match=r"mag\.soft_iron: expected an invertible 3x3 matrix"):
        config_from_dict({"mag": {"soft_iron": nearly}})
    skewed = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 1e-3]]  # badly conditioned, but invertible
    assert config_from_dict({"mag": {"soft_iron": skewed}}).mag.soft_iron == tuple(map(tuple, skewed))


def test_integers_beyond_toml_range_are_refused() -> None:
    with pytest.raises(ConfigError, match=r"mavlink\.baud: expected an integer >= 1 below 2\*\*63"):
        config_from_dict({"mavlink": {"baud": 2**63}})
    with pytest.raises(ConfigError, match=r"system_id: expected an integer in 1\.\.255, found 18446744073709551616 "):
        config_from_dict({"mavlink": {"system_id": 2**64}})


def test_long_value_is_truncated(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    line = error_line(write(tmp_path, f"[marvelmind]\nport = {'9' * 500}\n"), capsys)
    assert line == f"marvelmind.port: expected a string, found {'9' * 57}... (integer)"


def test_several_problems_report_the_first_and_count_the_rest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = "[origin]\nlat_deg = 100\n[flow]\nbus = 'x'\nscale = 0\n[mag]\nsoft_iron = 1\n"
    line = error_line(write(tmp_path, text), capsys)
    assert line == (
        "origin.lat_deg: expected a number in [-90, 90], found 100 (integer) "
        "(and 3 more: flow.bus, flow.scale, mag.soft_iron)"
    )


def test_many_problems_list_only_a_few_keys(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = "[flow]\n" + "".join(f"k{i} = 1\n" for i in range(8))
    line = error_line(write(tmp_path, text), capsys)
    assert line.endswith("(and 7 more: flow.k1, flow.k2, flow.k3, flow.k4, flow.k5, ...)")


def test_real_process_exit_codes_and_no_traceback(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    bad = write(tmp_path, "[flow]\naddress = 0x80\n", "bad.toml")
    run = subprocess.run(
        [sys.executable, "-m", "quadlocd", "check-config", str(bad)],
        check=False,
        capture_output=True,
        text=True,
        env=env,
    )
    assert run.returncode == 2
    assert run.stdout == ""
    assert run.stderr == (
        f"quadlocd check-config: {bad}: flow.address: expected an integer in 0x08..0x77, found 128 (integer)\n"
    )
    run = subprocess.run(
        [sys.executable, "-m", "quadlocd", "check-config", str(DEFAULT_TOML)],
        check=False,
        capture_output=True,
        text=True,
        env=env,
    )
    assert (run.returncode, run.stdout, run.stderr) == (0, f"{DEFAULT_TOML}: OK\n", "")


# --- the writer ----------------------------------------------------------------------------------


def test_dump_of_defaults_is_complete_and_writes_the_address_in_hex() -> None:
    text = dump_toml(Config())
    assert "\naddress = 0x40\n" in text
    assert tomllib.loads(text) == tomllib.loads(DEFAULT_TOML.read_text(encoding="utf-8"))


def test_dump_escapes_strings_for_an_independent_parser() -> None:
    nasty = "a\"b\\c\nd\te\x00f\x1fg\x7fh é \U0001f681 'q' \b\f\r"
    cfg = config_from_dict({"marvelmind": {"port": nasty}, "recording": {"directory": nasty}})
    parsed = tomllib.loads(dump_toml(cfg))
    assert parsed["marvelmind"]["port"] == nasty
    assert parsed["recording"]["directory"] == nasty


def any_float() -> st.SearchStrategy[float]:
    return st.floats(allow_nan=False, allow_infinity=False)


def bounded(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def positive() -> st.SearchStrategy[float]:
    return st.floats(min_value=0.0, exclude_min=True, allow_infinity=False)


def vec3() -> st.SearchStrategy[list[float]]:
    return st.lists(any_float(), min_size=3, max_size=3)


text_value = st.text(min_size=1).filter(str.strip)
device_url = text_value.filter(lambda s: ":" not in s)
network_url = st.builds(
    "{}:{}:{}".format,
    st.sampled_from(["udpin", "udpout", "udpbcast", "udp", "tcpin", "tcp"]),
    st.sampled_from(["0.0.0.0", "127.0.0.1", "localhost", "::1"]),
    st.integers(1, 65535),
)
invertible = st.lists(st.lists(bounded(-0.3, 0.3), min_size=3, max_size=3), min_size=3, max_size=3).map(
    lambda rows: [[x + (1.0 if i == j else 0.0) for j, x in enumerate(row)] for i, row in enumerate(rows)]
)
recording = st.integers(1, 10**6).flatmap(
    lambda file_mb: st.fixed_dictionaries(
        {
            "enabled": st.booleans(),
            "directory": text_value,
            "max_file_mb": st.just(file_mb),
            "max_total_mb": st.integers(file_mb, 10**7),
            "flush_interval_s": positive(),
        }
    )
)
valid_documents = st.fixed_dictionaries(
    {
        "origin": st.fixed_dictionaries(
            {"lat_deg": bounded(-90, 90), "lon_deg": bounded(-180, 180), "alt_m": any_float()}
        ),
        "mavlink": st.fixed_dictionaries(
            {
                "url": network_url | device_url,
                "baud": st.integers(1, 2**40),
                "system_id": st.integers(1, 255),
                "component_id": st.integers(1, 255),
            }
        ),
        "marvelmind": st.fixed_dictionaries(
            {
                "enabled": st.booleans(),
                "port": text_value,
                "baud": st.integers(1, 2**40),
                "map_yaw_deg": bounded(-360, 360),
                "map_origin_ned_m": vec3(),
                "antenna_body_m": vec3(),
                "latency_ms": st.floats(min_value=0.0, allow_infinity=False),
            }
        ),
        "flow": st.fixed_dictionaries(
            {
                "enabled": st.booleans(),
                "bus": st.integers(0, 2**31),
                "address": st.integers(0x08, 0x77),
                "offset": st.integers(0, 0xFFFF),
                "scale": any_float().filter(bool),
                "mps_per_slm": positive(),
                "axis_body": vec3().filter(any),
                "bias_mps": any_float(),
                "scale_factor": positive(),
            }
        ),
        "mag": st.fixed_dictionaries(
            {"declination_deg": bounded(-180, 180), "hard_iron_ut": vec3(), "soft_iron": invertible}
        ),
        "logging": st.fixed_dictionaries(
            {
                "level": st.sampled_from(["debug", "info", "warning", "error", "critical"]),
                "format": st.sampled_from(["auto", "console", "json"]),
            }
        ),
        "recording": recording,
    }
)


@settings(max_examples=200, deadline=None)
@given(valid_documents)
def test_dump_round_trips_exactly(document: dict[str, dict[str, object]]) -> None:
    cfg = config_from_dict(document)
    text = dump_toml(cfg)
    assert config_from_dict(tomllib.loads(text)) == cfg
    parsed = tomllib.loads(text)
    for name, section in document.items():
        for key, value in section.items():
            if isinstance(value, float):  # bit-exact, including -0.0 and subnormals
                assert math.copysign(1.0, parsed[name][key]) == math.copysign(1.0, value)
            assert parsed[name][key] == value


def test_dump_round_trips_through_a_file(tmp_path: Path) -> None:
    cfg = config_from_dict(
        {
            "origin": {"lat_deg": 0.1 + 0.2, "alt_m": -1e-310, "lon_deg": 1e-5},
            "flow": {"address": 0x08, "scale": -1.7976931348623157e308},
            "mag": {"soft_iron": [[2.0, 0.1, 0.0], [0.0, 1e-3, 0.0], [0.5, 0.0, 3.0]]},
        }
    )
    assert load_config(write(tmp_path, dump_toml(cfg))) == cfg


# --- fuzz: nothing but ConfigError ---------------------------------------------------------------

SECTION_KEYS = {name: sorted(type(section).model_fields) for name, section in Config()}
ALL_KEYS = sorted({key for keys in SECTION_KEYS.values() for key in keys})

scalars = st.one_of(
    st.booleans(),
    st.integers(),
    st.floats(),
    st.text(max_size=12),
    st.datetimes(),
    st.dates(),
    st.times(),
    st.none(),
    st.builds(pow, st.just(10), st.just(5000)),  # too long for repr()
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=12,
)
section_bodies = st.dictionaries(st.sampled_from(ALL_KEYS) | st.text(max_size=8), values, max_size=6)
documents = st.dictionaries(
    st.sampled_from(sorted(SECTION_KEYS)) | st.text(max_size=8), section_bodies | values, max_size=5
)


@settings(max_examples=200, deadline=None)
@given(documents)
def test_random_documents_raise_only_config_error(document: dict[str, object]) -> None:
    try:
        cfg = config_from_dict(document, source="<fuzz>")
    except ConfigError as exc:
        message = str(exc)
        assert message.startswith("<fuzz>: ")
        assert "\n" not in message
    else:
        assert config_from_dict(tomllib.loads(dump_toml(cfg))) == cfg


FRAGMENTS = [
    "0x40",
    "1e400",
    "-0.0",
    "nan",
    "inf",
    "1979-05-27",
    "1979-05-27T07:32:00Z",
    '"x"',
    '"\\u00e9"',
    "'lit'",
    "[1, 2, 3]",
    "[[1, 0, 0], [0, 1, 0], [0, 0, 1]]",
    "{a = 1}",
    "true",
    "1_000",
    "[1, 2",
    "=",
    "0o17",
    "",
]
lines = st.one_of(
    st.sampled_from([f"[{name}]" for name in SECTION_KEYS] + ["[bogus]", "[[flow]]", "[flow", "[flow.x]"]),
    st.builds(
        "{} = {}".format,
        st.sampled_from(ALL_KEYS) | st.text(max_size=5),
        st.sampled_from(FRAGMENTS) | st.text(max_size=6),
    ),
    st.text(max_size=10),
)
raw_documents = st.builds(
    lambda ls, tail: "\n".join(ls).encode("utf-8") + tail,
    st.lists(lines, max_size=8),
    st.binary(max_size=3),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw_documents)
def test_random_files_raise_only_config_error(tmp_path: Path, raw: bytes) -> None:
    path = write(tmp_path, raw, "fuzz.toml")
    try:
        load_config(path)
    except ConfigError as exc:
        assert str(exc).startswith(f"{path}: ")
        assert "\n" not in str(exc)
