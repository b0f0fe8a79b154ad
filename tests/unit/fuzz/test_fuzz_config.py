"""Fuzz of the config loader (interfaces.md section 5): nothing escapes but ConfigError.

``config_from_dict`` gets nested dicts of every type tomllib returns (and tuples, None, bytes,
which programmatic callers may pass) under real and made-up section and key names;
``load_config`` gets arbitrary bytes and TOML-like text built from the real keys. Any failure
must be one :class:`ConfigError` whose message starts with the source name; a success must be a
config that writes back to TOML and loads to the same config.
"""

from __future__ import annotations

import datetime
import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadlocd.config import Config, config_from_dict, dump_toml, load_config
from quadlocd.core.errors import ConfigError

FUZZ = settings.get_profile("quadlocd-fuzz")

SECTIONS = {name: sorted(type(section).model_fields) for name, section in Config()}
KEYS = sorted({key for keys in SECTIONS.values() for key in keys})

scalars = st.one_of(
    st.booleans(), st.integers(), st.integers(-(2**63), 2**63 - 1), st.floats(), st.floats(-1e3, 1e3),
    st.text(max_size=20), st.sampled_from(["", " ", "/dev/ttyACM0", "udpin:127.0.0.1:14550", "tcp:localhost:x",
                                           "udpout::1", "json", "auto", "full", "ranges", "mag"]),
    st.datetimes(), st.datetimes(timezones=st.just(datetime.UTC)), st.dates(), st.times(),
    st.none(), st.binary(max_size=4),
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.lists(inner, max_size=4).map(tuple)
    | st.dictionaries(st.text(max_size=6) | st.sampled_from(KEYS), inner, max_size=3),
    max_leaves=16,
)
section_bodies = st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=8), values, max_size=8)
documents = st.dictionaries(st.sampled_from(sorted(SECTIONS)) | st.text(max_size=8), section_bodies | values,
                            max_size=6)


def _check(call: Callable[[], Config], source: str) -> None:
    try:
        cfg = call()
    except ConfigError as exc:
        assert str(exc).startswith(f"{source}: "), str(exc)
        return
    assert isinstance(cfg, Config)
    assert config_from_dict(tomllib.loads(dump_toml(cfg))) == cfg


@settings(FUZZ)
@given(documents, st.text(min_size=1, max_size=12))
def test_any_nested_dict_gives_a_config_or_one_config_error(document: dict[str, object], source: str) -> None:
    _check(lambda: config_from_dict(document, source), source)


# TOML text from real names and values of every TOML type, plus broken fragments
toml_values = st.one_of(
    st.sampled_from(["0x40", "0o17", "0b1", "1_000", "-0.0", "+inf", "nan", "1e400", "9" * 30, "1979-05-27",
                     "07:32:00", "1979-05-27T07:32:00Z", "true", "[1, 2, 3]", "[[1, 0, 0], [0, 1, 0], [0, 0, 1]]",
                     "{ a = 1 }", '"\\u00e9"', "'lit'", '"""multi\nline"""', "[1, 2", "=", '"\\ud800"', ""]),
    st.integers().map(str), st.floats(allow_nan=False).map(repr), st.text(max_size=8).map(lambda s: '"' + s + '"'),
    st.integers(1, 60).map(lambda n: "[" * n + "]" * n),
)
lines = st.one_of(
    st.sampled_from([f"[{name}]" for name in SECTIONS] + ["[bogus]", "[[flow]]", "[flow", "[flow.x]", "[ flow ]"]),
    st.builds("{} = {}".format, st.sampled_from(KEYS) | st.text(max_size=5), toml_values),
    st.text(max_size=12),
)
files = st.one_of(
    st.binary(max_size=200),
    st.builds(lambda ls, sep, tail: sep.join(ls).encode("utf-8", "surrogatepass") + tail,
              st.lists(lines, max_size=10), st.sampled_from(["\n", "\r\n", "\n\n"]), st.binary(max_size=3)),
    st.builds(lambda ls: b"\xef\xbb\xbf" + "\n".join(ls).encode("utf-8", "surrogatepass"), st.lists(lines, max_size=5)),
)


@settings(FUZZ)
@given(files)
def test_any_file_gives_a_config_or_one_config_error(tmp_path_factory: pytest.TempPathFactory, raw: bytes) -> None:
    path = tmp_path_factory.mktemp("c") / "fuzz.toml"
    path.write_bytes(raw)
    _check(lambda: load_config(path), str(path))


# --- the bug the fuzz found: deep nesting used to escape as RecursionError ---------------------


@pytest.mark.parametrize("via", ["load_config", "config_from_dict"])
def test_deeply_nested_value_is_a_config_error(tmp_path: Path, via: str) -> None:
    depth = 2000  # a 4 kB file
    with pytest.raises(ConfigError, match=r"lat_deg"):
        if via == "load_config":
            path = tmp_path / "deep.toml"
            path.write_text("[origin]\nlat_deg = " + "[" * depth + "]" * depth + "\n", encoding="utf-8")
            load_config(path)
        else:
            value: object = 1.0
            for _ in range(depth):
                value = [value]
            config_from_dict({"origin": {"lat_deg": value}}, "deep")
