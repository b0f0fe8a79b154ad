"""Fuzz of the SFM3000 codec (protocols.md section 2) with arbitrary reads.

Independent truth: the CRC-8 computed here as a polynomial remainder (data(x) * x^8 mod
x^8 + x^5 + x^4 + 1 over GF(2), which is what init 0x00, no reflection, no final XOR means),
checked against the catalogue values of protocols.md 2.3; the conversion slm = (raw - offset) /
scale computed exactly with fractions.
"""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadlocd.core.errors import DecodeError
from quadlocd.core.events import FlowEvent
from quadlocd.protocols import sfm3000 as sfm

FUZZ = settings.get_profile("quadlocd-fuzz")
POLY = 0x131  # x^8 + x^5 + x^4 + 1


def ref_crc8(data: bytes) -> int:
    """Remainder of data(x) * x^8 divided by POLY, by long division on one big integer."""
    value = int.from_bytes(data, "big") << 8
    for bit in range(value.bit_length() - 1, 7, -1):
        if value >> bit & 1:
            value ^= POLY << (bit - 8)
    return value


@pytest.mark.parametrize(("data", "crc"), [(b"\xbe\xef", 0x13), (b"\x7d\x00", 0x7B), (b"\x00\x00", 0x00),
                                           (b"123456789", 0xA2)])
def test_reference_crc_check_values(data: bytes, crc: int) -> None:
    assert ref_crc8(data) == crc


def _is_valid_read(data: bytes) -> bool:
    return len(data) == 3 and data[:2] != b"\xff\xff" and ref_crc8(data[:2]) == data[2]


# reads: anything, three arbitrary bytes, and three bytes with a correct CRC
reads = st.one_of(
    st.binary(max_size=8),
    st.binary(min_size=3, max_size=3),
    st.binary(min_size=2, max_size=2).map(lambda w: w + bytes((ref_crc8(w),))),
)


@settings(FUZZ)
@given(reads)
def test_decode_measurement_raises_only_decode_error(data: bytes) -> None:
    try:
        raw = sfm.decode_measurement(data)
    except sfm.InvalidReadError:
        assert len(data) == 3 and data[:2] == b"\xff\xff"
    except DecodeError:
        assert not _is_valid_read(data)
    else:
        assert _is_valid_read(data)
        assert raw == int.from_bytes(data[:2], "big")


@settings(FUZZ)
@given(st.lists(reads, max_size=30), st.integers(0, 0xFFFF),
       st.floats(1e-6, 1e6) | st.floats(-1e6, -1e-6), st.floats(allow_nan=False, allow_infinity=False))
def test_decoder_returns_events_or_none_and_counts_every_read(
    batch: list[bytes], offset: int, scale: float, t: float,
) -> None:
    dec = sfm.Sfm3000Decoder(offset, scale)
    events = 0
    for data in batch:
        event = dec.feed(data, t)
        assert (event is not None) == _is_valid_read(data)
        if event is not None:
            events += 1
            raw = int.from_bytes(data[:2], "big")
            assert isinstance(event, FlowEvent) and (event.t, event.raw) == (t, raw)
            exact = (Fraction(raw) - Fraction(offset)) / Fraction(scale)
            assert math.isclose(event.flow_slm, float(exact), rel_tol=4e-16, abs_tol=1e-300)
    s = dec.stats
    assert s.reads == len(batch)
    assert events + s.crc_errors + s.length_errors + s.invalid_reads == s.reads
    assert s.length_errors == sum(len(d) != 3 for d in batch)
    assert s.invalid_reads == sum(len(d) == 3 and d[:2] == b"\xff\xff" for d in batch)


@settings(FUZZ)
@given(st.integers(0, 0xFFFE))
def test_encoded_measurement_decodes_to_its_value(raw: int) -> None:
    wire = sfm.encode_measurement(raw)
    assert wire[2] == ref_crc8(wire[:2])
    event = sfm.Sfm3000Decoder().feed(wire, 0.0)
    assert event is not None and event.raw == raw
    assert event.flow_slm == pytest.approx((raw - 32000) / 140, rel=1e-15, abs=1e-15)


@settings(FUZZ)
@given(st.binary(max_size=8), st.none() | st.binary(max_size=4))
def test_serial_number_raises_only_decode_error(high: bytes, low: bytes | None) -> None:
    words = [high[:3], high[3:]] if low is None else [high, low]
    try:
        serial = sfm.decode_serial_number(high, low)
    except DecodeError:
        assert not all(len(w) == 3 and ref_crc8(w[:2]) == w[2] for w in words)
    else:
        assert all(len(w) == 3 and ref_crc8(w[:2]) == w[2] for w in words)
        assert serial == int.from_bytes(words[0][:2] + words[1][:2], "big")
