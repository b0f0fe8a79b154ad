"""Marvelmind codec against hand-worked byte vectors from protocols.md section 1.

Every vector below is written byte by byte from the payload tables of protocols.md 1.4 (all
little-endian). CRCs come from ``ref_crc16``, an independent MSB-first formulation of
CRC-16/MODBUS (input and output bit-reflected, polynomial 0x8005), checked against the
catalogue value 0x4B37, not from the code under test.
"""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadlocd.core.events import BeaconPositionsEvent, HedgePositionEvent, RangesEvent
from quadlocd.protocols import marvelmind as mm
from quadlocd.protocols.marvelmind import (
    BeaconPositions,
    HedgePosition,
    ImuFusion,
    MarvelmindDecoder,
    Quality,
    RawDistances,
    RawImu,
    Telemetry,
    UserPayload,
    Waypoint,
)


def _reflect(value: int, bits: int) -> int:
    return int(f"{value:0{bits}b}"[::-1], 2)


def ref_crc16(data: bytes) -> int:
    """CRC-16/MODBUS the textbook way: reflect in, shift left with 0x8005, reflect out."""
    crc = 0xFFFF
    for byte in data:
        crc ^= _reflect(byte, 8) << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return _reflect(crc, 16)


def with_crc(hex_body: str) -> bytes:
    """Frame bytes from a hex body (header + payload), CRC appended low byte first."""
    body = bytes.fromhex(hex_body)
    crc = ref_crc16(body)
    return body + bytes((crc & 0xFF, crc >> 8))


def test_reference_crc_check_value() -> None:
    assert ref_crc16(b"123456789") == 0x4B37


def test_crc16_modbus_check_value() -> None:
    assert mm.crc16_modbus(b"123456789") == 0x4B37
    assert mm.crc16_modbus(b"") == 0xFFFF


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=64))
def test_crc16_matches_reference_and_frame_residue_is_zero(data: bytes) -> None:
    crc = mm.crc16_modbus(data)
    assert crc == ref_crc16(data)
    assert mm.crc16_modbus(data + bytes((crc & 0xFF, crc >> 8))) == 0


# --- hand-worked vectors --------------------------------------------------------------------

# 0x0011 position, mm; CRC written out literally (computed with ref_crc16: 0x61A4).
POS_MM = bytes.fromhex(
    "ff"            # destination: broadcast
    "47"            # packet type: streaming
    "11 00"         # data code 0x0011, low byte first
    "16"            # N = 22
    "34 12 00 00"   # timestamp 0x1234 = 4660 (ms: flag bit 1 set below)
    "dc 05 00 00"   # x = 1500 mm
    "06 ff ff ff"   # y = -250 mm
    "e8 03 00 00"   # z = 1000 mm
    "02"            # flags: bit 1 (timestamps in ms), bit 0 clear (fix valid)
    "05"            # hedge address 5
    "84 03"         # heading 0x0384 = 900 -> 90.0 deg
    "00 00"         # reserved
    "a4 61"         # CRC 0x61A4, low byte first
)
POS_MM_FRAME = HedgePosition(0x0011, 4660, 1500, -250, 1000, 0x02, 5, 0x0384)

POS_CM = with_crc(
    "ff 47 01 00 10"  # header: code 0x0001, N = 16
    "80 00 00 00"     # timestamp 128 ticks of 1/64 s = 2.0 s (flag bit 1 clear)
    "7b 00"           # x = 123 cm
    "d3 ff"           # y = -45 cm
    "c8 00"           # z = 200 cm
    "00"              # flags: valid, 1/64 s ticks
    "07"              # hedge address 7
    "08 77"           # heading 0x7708: low 12 bits 0x708 = 1800 -> 180.0 deg
    "00 00"           # reserved
)
POS_CM_FRAME = HedgePosition(0x0001, 128, 123, -45, 200, 0x00, 7, 0x7708)

NT_POS_SPEED = with_crc(
    "ff 47 81 00 21"            # header: code 0x0081, N = 33 (26 + speed trailer of 7)
    "7b 68 e5 cf 8b 01 00 00"   # int64 timestamp 1_700_000_000_123 ms (Unix)
    "d0 07 00 00"               # x = 2000 mm
    "b8 0b 00 00"               # y = 3000 mm
    "9c ff ff ff"               # z = -100 mm
    "00"                        # flags
    "09"                        # hedge address 9
    "00 00"                     # heading 0
    "00 00"                     # reserved
    "01"                        # sub-command 1: speed follows
    "64 00"                     # vx = 100 mm/s
    "38 ff"                     # vy = -200 mm/s
    "32 00"                     # vz = 50 mm/s
)
NT_POS_SPEED_FRAME = HedgePosition(0x0081, 1_700_000_000_123, 2000, 3000, -100, 0, 9, 0, (100, -200, 50))

NT_POS = with_crc(
    "ff 47 81 00 1a"            # header: code 0x0081, N = 26 (no trailer)
    "e8 6b e5 cf 8b 01 00 00"   # timestamp 1_700_000_001_000 ms
    "d0 07 00 00 b8 0b 00 00 9c ff ff ff"  # x, y, z = 2000, 3000, -100 mm
    "00 09 00 00 00 00"         # flags, address 9, heading, reserved
)
NT_POS_FRAME = HedgePosition(0x0081, 1_700_000_001_000, 2000, 3000, -100, 0, 9, 0)

NT_POS_OTHER_TRAILER = with_crc(
    "ff 47 81 00 21"            # N = 33, but the trailer's sub-command is 2, not speed
    "e8 6b e5 cf 8b 01 00 00"
    "d0 07 00 00 b8 0b 00 00 9c ff ff ff"
    "00 09 00 00 00 00"
    "02 64 00 38 ff 32 00"
)

RAW_DIST = with_crc(
    "ff 47 04 00 20"     # header: code 0x0004, N = 32
    "05"                 # hedge address 5
    "01 29 09 00 00 00"  # slot 0: beacon 1, 2345 mm, reserved
    "02 00 10 00 00 00"  # slot 1: beacon 2, 4096 mm, reserved
    "00 00 00 00 00 00"  # slot 2: unused (address 0)
    "04 b8 0b 00 00 00"  # slot 3: beacon 4, 3000 mm, reserved
    "40 00 00 00"        # timestamp 64
    "0a 00"              # time shift 10
    "00"                 # reserved
)
RAW_DIST_FRAME = RawDistances(0x0004, 5, ((1, 2345), (2, 4096), (0, 0), (4, 3000)), 64, 10)

NT_RAW_DIST = with_crc(
    "ff 47 84 00 24"     # header: code 0x0084, N = 36
    "05"                 # hedge address 5
    "01 29 09 00 00 00 02 00 10 00 00 00 00 00 00 00 00 00 04 b8 0b 00 00 00"  # as above
    "f4 69 e5 cf 8b 01 00 00"  # int64 timestamp 1_700_000_000_500 ms
    "03 00"              # time shift 3
    "00"                 # reserved
)
NT_RAW_DIST_FRAME = RawDistances(
    0x0084, 5, ((1, 2345), (2, 4096), (0, 0), (4, 3000)), 1_700_000_000_500, 3)

BEACONS_MM = with_crc(
    "ff 47 12 00 1d"                               # header: code 0x0012, N = 29 = 1 + 14*2
    "02"                                           # n = 2 beacons
    "01 00 00 00 00 00 00 00 00 d0 07 00 00 00"    # beacon 1 at (0, 0, 2000) mm, reserved
    "02 a0 0f 00 00 18 fc ff ff d0 07 00 00 00"    # beacon 2 at (4000, -1000, 2000) mm
)
BEACONS_MM_FRAME = BeaconPositions(0x0012, ((1, 0, 0, 2000), (2, 4000, -1000, 2000)))

BEACONS_CM = with_crc(
    "ff 47 02 00 09"           # header: code 0x0002, N = 9 = 1 + 8*1
    "01"                       # n = 1
    "03 64 00 9c ff 2c 01 00"  # beacon 3 at (100, -100, 300) cm, reserved
)
BEACONS_CM_FRAME = BeaconPositions(0x0002, ((3, 100, -100, 300),))

IMU_RAW = with_crc(
    "ff 47 03 00 20"      # header: code 0x0003, N = 32
    "01 00 fe ff e8 03"   # acc 1, -2, 1000
    "0a 00 14 00 e2 ff"   # gyro 10, 20, -30
    "64 00 c8 00 d4 fe"   # mag 100, 200, -300
    "00 00 00 00 00 00"   # reserved
    "e8 03 00 00"         # timestamp 1000
    "00 00 00 00"         # reserved
)
IMU_RAW_FRAME = RawImu(0x0003, (1, -2, 1000), (10, 20, -30), (100, 200, -300), 1000)

NT_IMU_RAW = with_crc(
    "ff 47 83 00 24"      # header: code 0x0083, N = 36
    "01 00 fe ff e8 03 0a 00 14 00 e2 ff 64 00 c8 00 d4 fe 00 00 00 00 00 00"  # as above
    "d0 6f e5 cf 8b 01 00 00"  # int64 timestamp 1_700_000_002_000 ms
    "00 00 00 00"         # reserved
)
NT_IMU_RAW_FRAME = RawImu(0x0083, (1, -2, 1000), (10, 20, -30), (100, 200, -300), 1_700_000_002_000)

FUSION = with_crc(
    "ff 47 05 00 2a"                     # header: code 0x0005, N = 42
    "e8 03 00 00 d0 07 00 00 f4 01 00 00"  # x, y, z = 1000, 2000, 500 mm
    "10 27 00 00 00 00 00 00"            # qw, qx, qy, qz = 10000, 0, 0, 0 (x 1e-4)
    "64 00 9c ff 00 00"                  # vx, vy, vz = 100, -100, 0 mm/s
    "0a 00 00 00 f6 ff"                  # ax, ay, az = 10, 0, -10 mm/s^2
    "00 00"                              # reserved
    "d0 07 00 00"                        # timestamp 2000
    "00 00 00 00"                        # reserved
)
FUSION_FRAME = ImuFusion(0x0005, (1000, 2000, 500), (10000, 0, 0, 0), (100, -100, 0), (10, 0, -10), 2000)

NT_FUSION = with_crc(
    "ff 47 85 00 2e"                     # header: code 0x0085, N = 46
    "e8 03 00 00 d0 07 00 00 f4 01 00 00 10 27 00 00 00 00 00 00"
    "64 00 9c ff 00 00 0a 00 00 00 f6 ff 00 00"  # as above up to the reserved pair
    "d0 6f e5 cf 8b 01 00 00"            # int64 timestamp 1_700_000_002_000 ms
    "00 00 00 00"                        # reserved
)
NT_FUSION_FRAME = ImuFusion(
    0x0085, (1000, 2000, 500), (10000, 0, 0, 0), (100, -100, 0), (10, 0, -10), 1_700_000_002_000)

TELEMETRY = with_crc(
    "ff 47 06 00 10"  # header: code 0x0006, N = 16
    "3c 0f"           # battery 3900 mV
    "c4"              # RSSI -60 dBm
    + "00" * 13       # reserved
)
TELEMETRY_FRAME = Telemetry(3900, -60)

QUALITY = with_crc(
    "ff 47 07 00 10"  # header: code 0x0007, N = 16
    "05"              # address 5
    "5a"              # quality 90 %
    + "00" * 14       # reserved
)
QUALITY_FRAME = Quality(5, 90)

WAYPOINT = with_crc(
    "ff 4a 01 02 0c"  # header: type 0x4A, code 0x0201, N = 12
    "01 00 03"        # movement type 1, index 0, total 3
    "64 00 38 ff 00 00"  # param1 100, param2 -200, param3 0
    "00 00 00"        # reserved
)
WAYPOINT_FRAME = Waypoint(1, 0, 3, 100, -200, 0)

USER = with_crc(
    "ff 4a 80 02 0b"            # header: type 0x4A, code 0x0280, N = 11
    "7b 68 e5 cf 8b 01 00 00"   # int64 timestamp 1_700_000_000_123 ms
    "de ad be"                  # user bytes
)
USER_FRAME = UserPayload(1_700_000_000_123, b"\xde\xad\xbe")

VECTORS = [
    (POS_MM, POS_MM_FRAME),
    (POS_CM, POS_CM_FRAME),
    (NT_POS_SPEED, NT_POS_SPEED_FRAME),
    (NT_POS, NT_POS_FRAME),
    (RAW_DIST, RAW_DIST_FRAME),
    (NT_RAW_DIST, NT_RAW_DIST_FRAME),
    (BEACONS_MM, BEACONS_MM_FRAME),
    (BEACONS_CM, BEACONS_CM_FRAME),
    (IMU_RAW, IMU_RAW_FRAME),
    (NT_IMU_RAW, NT_IMU_RAW_FRAME),
    (FUSION, FUSION_FRAME),
    (NT_FUSION, NT_FUSION_FRAME),
    (TELEMETRY, TELEMETRY_FRAME),
    (QUALITY, QUALITY_FRAME),
    (WAYPOINT, WAYPOINT_FRAME),
    (USER, USER_FRAME),
]


def assert_ranges(actual: Sequence[tuple[int, float]], expected: Sequence[tuple[int, float]]) -> None:
    assert [a for a, _ in actual] == [a for a, _ in expected]
    np.testing.assert_allclose([d for _, d in actual], [d for _, d in expected], rtol=1e-12)


def decode_all(data: bytes) -> tuple[list[mm.Frame], MarvelmindDecoder]:
    dec = MarvelmindDecoder()
    return dec.feed(data), dec


def test_vector_lengths_follow_the_tables() -> None:
    for frame, _ in VECTORS:
        assert len(frame) == frame[4] + 7


@pytest.mark.parametrize(("wire", "expected"), VECTORS, ids=[f"0x{v[0][2] | v[0][3] << 8:04x}-{i}"
                                                             for i, v in enumerate(VECTORS)])
def test_hand_vector_decodes(wire: bytes, expected: mm.Frame) -> None:
    frames, dec = decode_all(wire)
    assert frames == [expected]
    assert dec.stats.frames == 1
    assert dec.stats.decode_errors == 0
    assert dec.stats.skipped_bytes == 0
    assert dec.buffered == 0


def test_position_si_values() -> None:
    (f,), _ = decode_all(POS_MM)
    assert isinstance(f, HedgePosition)
    np.testing.assert_allclose(f.p_m, [1.5, -0.25, 1.0])
    assert f.valid
    assert f.t_source_s == pytest.approx(4.660)  # flag bit 1 set: ms
    assert f.heading_rad == pytest.approx(math.pi / 2)
    assert f.v_m is None

    (g,), _ = decode_all(POS_CM)
    assert isinstance(g, HedgePosition)
    np.testing.assert_allclose(g.p_m, [1.23, -0.45, 2.0])
    assert g.t_source_s == pytest.approx(2.0)  # 128 ticks of 1/64 s
    assert g.heading_rad == pytest.approx(math.pi)  # upper 4 bits masked off


def test_nt_position_si_values_and_speed_trailer() -> None:
    (f,), _ = decode_all(NT_POS_SPEED)
    assert isinstance(f, HedgePosition)
    assert f.t_source_s == pytest.approx(1_700_000_000.123)
    np.testing.assert_allclose(f.p_m, [2.0, 3.0, -0.1])
    assert f.v_m is not None
    np.testing.assert_allclose(f.v_m, [0.1, -0.2, 0.05])

    (g,), _ = decode_all(NT_POS_OTHER_TRAILER)
    assert g == NT_POS_FRAME  # 33 bytes but sub-command 2: no speed


def test_raw_distances_si_values_and_timestamp_format_from_position_flags() -> None:
    (f,), _ = decode_all(RAW_DIST)
    assert isinstance(f, RawDistances)
    assert_ranges(f.ranges, [(1, 2.345), (2, 4.096), (4, 3.0)])
    assert f.t_source_s == pytest.approx(0.064)  # no position seen yet: ms by default

    # After a position frame with flag bit 1 clear, the uint32 counts 1/64 s ticks.
    frames, _ = decode_all(POS_CM + RAW_DIST + IMU_RAW + FUSION)
    _, dist, imu, fusion = frames
    assert isinstance(dist, RawDistances) and isinstance(imu, RawImu) and isinstance(fusion, ImuFusion)
    assert not dist.timestamp_ms
    assert dist.t_source_s == pytest.approx(1.0)      # 64 / 64
    assert imu.t_source_s == pytest.approx(15.625)    # 1000 / 64
    assert fusion.t_source_s == pytest.approx(31.25)  # 2000 / 64

    # ... and a later position frame with bit 1 set switches back to ms.
    frames, _ = decode_all(POS_CM + POS_MM + RAW_DIST)
    assert frames[2] == RAW_DIST_FRAME
    assert frames[2].t_source_s == pytest.approx(0.064)

    (nt,), _ = decode_all(NT_RAW_DIST)
    assert isinstance(nt, RawDistances)
    assert nt.t_source_s == pytest.approx(1_700_000_000.5)


def test_nt_timestamps_are_unix_ms_whatever_the_position_flags() -> None:
    frames, _ = decode_all(POS_CM + NT_RAW_DIST + NT_IMU_RAW + NT_FUSION)
    stamps = [f.t_source_s for f in frames[1:] if isinstance(f, RawDistances | RawImu | ImuFusion)]
    assert stamps == pytest.approx([1_700_000_000.5, 1_700_000_002.0, 1_700_000_002.0])


def test_nt_position_does_not_change_regular_timestamp_format() -> None:
    frames, _ = decode_all(POS_CM + NT_POS + RAW_DIST)
    assert isinstance(frames[2], RawDistances)
    assert not frames[2].timestamp_ms


def test_other_frames_si_values() -> None:
    (b,), _ = decode_all(BEACONS_MM)
    assert isinstance(b, BeaconPositions)
    pos = b.positions_m
    assert sorted(pos) == [1, 2]
    np.testing.assert_allclose(pos[2], [4.0, -1.0, 2.0])
    (c,), _ = decode_all(BEACONS_CM)
    assert isinstance(c, BeaconPositions)
    np.testing.assert_allclose(c.positions_m[3], [1.0, -1.0, 3.0])

    (f,), _ = decode_all(FUSION)
    assert isinstance(f, ImuFusion)
    np.testing.assert_allclose(f.p_m, [1.0, 2.0, 0.5])
    np.testing.assert_allclose(f.q, [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(f.v_m, [0.1, -0.1, 0.0])
    np.testing.assert_allclose(f.a_m, [0.01, 0.0, -0.01])
    assert f.t_source_s == pytest.approx(2.0)
    (nf,), _ = decode_all(NT_FUSION)
    assert isinstance(nf, ImuFusion)
    assert nf.t_source_s == pytest.approx(1_700_000_002.0)

    (t,), _ = decode_all(TELEMETRY)
    assert isinstance(t, Telemetry)
    assert t.battery_v == pytest.approx(3.9)
    (u,), _ = decode_all(USER)
    assert isinstance(u, UserPayload)
    assert u.t_source_s == pytest.approx(1_700_000_000.123)


def test_invalid_fix_is_returned_flagged_and_counted() -> None:
    wire = with_crc("ff 47 11 00 16 34 12 00 00 dc 05 00 00 06 ff ff ff e8 03 00 00"
                    "03"  # flags: bit 0 set (coordinates not available), bit 1 (ms)
                    "05 84 03 00 00")
    frames, dec = decode_all(wire)
    (f,) = frames
    assert isinstance(f, HedgePosition)
    assert not f.valid
    assert dec.stats.invalid_fixes == 1
    assert dec.stats.frames == 1
    assert mm.frame_to_event(f, 1.0) is None


# --- encoder --------------------------------------------------------------------------------


def test_encoders_reproduce_hand_vectors() -> None:
    assert mm.encode_hedge_position_mm(0x1234, 1500, -250, 1000, 0x02, 5, 900) == POS_MM
    assert mm.encode_raw_distances(5, [(1, 2345), (2, 4096), (0, 0), (4, 3000)], 64, 10) == RAW_DIST
    assert mm.encode_beacon_positions_mm([(1, 0, 0, 2000), (2, 4000, -1000, 2000)]) == BEACONS_MM
    assert mm.encode_frame(0x0280, bytes.fromhex("7b68e5cf8b010000deadbe"), packet_type=0x4A) == USER


def test_encode_raw_distances_pads_empty_slots() -> None:
    wire = mm.encode_raw_distances(7, [(3, 1234)], 99)
    (f,), _ = decode_all(wire)
    assert f == RawDistances(0x0004, 7, ((3, 1234), (0, 0), (0, 0), (0, 0)), 99, 0)
    with pytest.raises(ValueError, match="at most 4"):
        mm.encode_raw_distances(7, [(1, 1)] * 5, 0)
    with pytest.raises(ValueError, match="exceeds 255"):
        mm.encode_frame(0x0280, bytes(256))


i32 = st.integers(-(2**31), 2**31 - 1)
u32 = st.integers(0, 2**32 - 1)
u8 = st.integers(0, 255)


@settings(max_examples=150, deadline=None)
@given(u32, i32, i32, i32, u8, u8, st.integers(0, 0xFFFF))
def test_encode_position_round_trip(ts: int, x: int, y: int, z: int, flags: int, addr: int,
                                    heading: int) -> None:
    (f,), _ = decode_all(mm.encode_hedge_position_mm(ts, x, y, z, flags, addr, heading))
    assert f == HedgePosition(0x0011, ts, x, y, z, flags, addr, heading)


@settings(max_examples=150, deadline=None)
@given(u8, st.lists(st.tuples(u8, u32), max_size=4), u32, st.integers(0, 0xFFFF))
def test_encode_raw_distances_round_trip(hedge: int, dists: list[tuple[int, int]], ts: int,
                                         shift: int) -> None:
    (f,), _ = decode_all(mm.encode_raw_distances(hedge, dists, ts, shift))
    assert isinstance(f, RawDistances)
    assert f.slots[: len(dists)] == tuple(dists)
    assert_ranges(f.ranges, [(a, d * 1e-3) for a, d in dists if a != 0])
    assert (f.hedge_address, f.timestamp, f.time_shift) == (hedge, ts, shift)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(u8, i32, i32, i32), max_size=18))
def test_encode_beacons_round_trip(beacons: list[tuple[int, int, int, int]]) -> None:
    (f,), _ = decode_all(mm.encode_beacon_positions_mm(beacons))
    assert f == BeaconPositions(0x0012, tuple(beacons))


# --- resynchronisation ----------------------------------------------------------------------


def test_fake_header_before_real_frame_does_not_hide_it() -> None:
    # A complete-looking 0x0011 header (N = 22) directly in front of a real frame: the fake
    # candidate swallows 24 bytes of the real one and fails its CRC; the search must restart
    # at the byte after the fake 0xFF, which finds the real frame inside the rejected bytes.
    frames, dec = decode_all(bytes.fromhex("ff 47 11 00 16") + POS_MM)
    assert frames == [POS_MM_FRAME]
    assert dec.stats.crc_errors == 1
    assert dec.stats.skipped_bytes == 5
    assert dec.buffered == 0


@pytest.mark.parametrize(("prefix", "counter"), [
    ("ff", None),               # 0xFF then another 0xFF: not a packet type
    ("ff 00", None),            # bad packet type
    ("ff 47", "unknown_codes"),  # code bytes ff 47 -> 0x47FF unknown
    ("ff 47 11 00", "length_errors"),  # length byte 0xFF is wrong for 0x0011
    ("ff 4a 99 99", "unknown_codes"),
])
def test_partial_header_before_real_frame(prefix: str, counter: str | None) -> None:
    frames, dec = decode_all(bytes.fromhex(prefix) + POS_MM)
    assert frames == [POS_MM_FRAME]
    errors = {"unknown_codes": dec.stats.unknown_codes, "length_errors": dec.stats.length_errors,
              "crc_errors": dec.stats.crc_errors}
    assert errors == {k: int(k == counter) for k in errors}
    assert dec.stats.skipped_bytes == len(bytes.fromhex(prefix))


def test_good_frame_inside_corrupted_frame() -> None:
    # A user-payload frame carrying a complete position frame, with its own CRC broken.
    outer_body = bytes.fromhex("ff 4a 80 02") + bytes((8 + 2 + len(POS_MM) + 2,))
    outer_body += bytes(8) + b"\x11\x22" + POS_MM + b"\x33\x44"
    crc = ref_crc16(outer_body) ^ 0x0100
    outer = outer_body + bytes((crc & 0xFF, crc >> 8))
    frames, dec = decode_all(outer + RAW_DIST)
    assert frames == [POS_MM_FRAME, RAW_DIST_FRAME]
    assert dec.stats.crc_errors == 1
    assert dec.stats.skipped_bytes == len(outer) - len(POS_MM)


def test_beacon_count_inconsistent_with_length_is_a_length_error() -> None:
    # N = 29 = 1 + 14*2 passes the header test, but the payload says n = 3; CRC is valid.
    bad = with_crc("ff 47 12 00 1d 03"
                   "01 00 00 00 00 00 00 00 00 d0 07 00 00 00"
                   "02 a0 0f 00 00 18 fc ff ff d0 07 00 00 00")
    frames, dec = decode_all(bad + BEACONS_CM)
    assert frames == [BEACONS_CM_FRAME]
    assert dec.stats.length_errors == 1
    assert dec.stats.crc_errors == 0


@pytest.mark.parametrize(("code", "n"), [(0x0012, 0), (0x0012, 28), (0x0002, 10), (0x0081, 25),
                                         (0x0084, 35), (0x0280, 7), (0x0004, 36), (0x0201, 16)])
def test_length_rules_at_header(code: int, n: int) -> None:
    wire = struct.pack("<BBHB", 0xFF, 0x47, code, n)
    dec = MarvelmindDecoder()
    assert dec.feed(wire) == []
    assert dec.stats.length_errors == 1
    assert dec.buffered == 0


def test_incomplete_frame_waits_for_the_rest() -> None:
    dec = MarvelmindDecoder()
    assert dec.feed(POS_MM[:10]) == []
    assert dec.buffered == 10
    assert dec.feed(POS_MM[10:]) == [POS_MM_FRAME]
    assert dec.buffered == 0


def test_buffer_bounded_by_one_maximal_frame() -> None:
    body = bytes.fromhex("ff 4a 80 02 ff") + bytes(range(255))  # user payload, N = 255
    good = body + struct.pack("<H", ref_crc16(body))
    bad = body + struct.pack("<H", ref_crc16(body) ^ 1)
    dec = MarvelmindDecoder()
    peak = 0
    for i in range(len(bad)):
        dec.feed(bad[i : i + 1])
        peak = max(peak, dec.buffered)
    assert peak == mm.MAX_FRAME_LEN - 1
    assert dec.stats.crc_errors == 1
    (f,) = dec.feed(good)
    assert f == UserPayload(int.from_bytes(bytes(range(8)), "little"), bytes(range(8, 255)))
    assert len(good) == mm.MAX_FRAME_LEN


# --- streams: whole, byte by byte, random chunks --------------------------------------------


def _garbage(seed: int, n: int) -> bytes:
    """Random bytes without 0xFF, so they can never start a candidate frame."""
    rng = random.Random(seed)
    return bytes(rng.randrange(0xFF) for _ in range(n))


def _flip(frame: bytes, index: int) -> bytes:
    out = bytearray(frame)
    out[index] ^= 0x10
    return bytes(out)


def _with_length(frame: bytes, n: int) -> bytes:
    out = bytearray(frame)
    out[4] = n
    return bytes(out)


STREAM_PARTS: list[tuple[bytes, mm.Frame | None]] = [
    (_garbage(1, 40), None),
    (POS_CM, POS_CM_FRAME),
    (_garbage(2, 7), None),
    (POS_MM, POS_MM_FRAME),        # sets ms timestamps for the frames after it
    (_flip(RAW_DIST, 12), None),   # flipped bit in the payload: CRC error
    (RAW_DIST, RAW_DIST_FRAME),
    (bytes.fromhex("ff 00 ff ff 13"), None),  # lone 0xFF bytes, no header
    (_with_length(IMU_RAW, 0x21), None),      # wrong length byte for 0x0003: length error
    (IMU_RAW, IMU_RAW_FRAME),
    (FUSION[:10], None),           # truncated frame followed by a good one: CRC error
    (FUSION, FUSION_FRAME),
    (BEACONS_MM, BEACONS_MM_FRAME),
    (bytes.fromhex("ff 47 99 00"), None),     # unknown code
    (_garbage(3, 25), None),
    (NT_POS_SPEED, NT_POS_SPEED_FRAME),
    (WAYPOINT, WAYPOINT_FRAME),
    (_flip(TELEMETRY, 6), None),   # CRC error
    (QUALITY, QUALITY_FRAME),
    (NT_RAW_DIST[:30], None),      # truncated NT frame followed by a good one: CRC error
    (NT_RAW_DIST, NT_RAW_DIST_FRAME),
    (USER, USER_FRAME),
    (_garbage(4, 33), None),       # trailing garbage
]
STREAM = b"".join(p for p, _ in STREAM_PARTS)
EXPECTED = [f for _, f in STREAM_PARTS if f is not None]
EXPECTED_COUNTS = {"frames": len(EXPECTED), "crc_errors": 4, "length_errors": 1, "unknown_codes": 1}


def _counts(dec: MarvelmindDecoder) -> dict[str, int]:
    s = dec.stats
    return {"frames": s.frames, "crc_errors": s.crc_errors, "length_errors": s.length_errors,
            "unknown_codes": s.unknown_codes}


def _check_stream(chunks: list[bytes]) -> None:
    assert b"".join(chunks) == STREAM
    dec = MarvelmindDecoder()
    frames: list[mm.Frame] = []
    for chunk in chunks:
        frames += dec.feed(chunk)
        assert dec.buffered < mm.MAX_FRAME_LEN
    assert frames == EXPECTED
    assert _counts(dec) == EXPECTED_COUNTS
    good_bytes = sum(len(p) for p, f in STREAM_PARTS if f is not None)
    assert dec.stats.frame_bytes == good_bytes
    assert dec.stats.skipped_bytes == len(STREAM) - good_bytes
    assert dec.buffered == 0


def test_stream_preconditions() -> None:
    # Candidate starts (FF 47 / FF 4A) occur only where a part begins with one, so the expected
    # error counts above are exact; no good frame is a prefix of anything else.
    starts = [i for i in range(len(STREAM) - 1) if STREAM[i] == 0xFF and STREAM[i + 1] in (0x47, 0x4A)]
    offsets, pos = [], 0
    for part, _ in STREAM_PARTS:
        if part[:1] == b"\xff" and part[1:2] in (b"\x47", b"\x4a"):
            offsets.append(pos)
        pos += len(part)
    assert starts == offsets


def test_stream_whole() -> None:
    _check_stream([STREAM])


def test_stream_byte_by_byte() -> None:
    _check_stream([STREAM[i : i + 1] for i in range(len(STREAM))])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 80), min_size=1, max_size=60))
def test_stream_random_chunks(sizes: list[int]) -> None:
    chunks, pos, k = [], 0, 0
    while pos < len(STREAM):
        n = sizes[k % len(sizes)]
        chunks.append(STREAM[pos : pos + n])
        pos += n
        k += 1
    _check_stream(chunks)


def test_stream_ending_mid_frame_keeps_the_tail() -> None:
    dec = MarvelmindDecoder()
    frames = dec.feed(STREAM + POS_MM[:9])
    assert frames == EXPECTED
    assert dec.buffered == 9
    assert dec.feed(POS_MM[9:]) == [POS_MM_FRAME]


# --- fuzz -----------------------------------------------------------------------------------

FRAME_TYPES = (HedgePosition, BeaconPositions, RawDistances, RawImu, ImuFusion, Telemetry,
               Quality, Waypoint, UserPayload)


def _feed_chunks(data: bytes, sizes: list[int]) -> tuple[list[mm.Frame], MarvelmindDecoder]:
    dec = MarvelmindDecoder()
    frames: list[mm.Frame] = []
    pos, k = 0, 0
    while pos < len(data):
        n = sizes[k % len(sizes)]
        frames += dec.feed(data[pos : pos + n])
        assert dec.buffered < mm.MAX_FRAME_LEN
        pos += n
        k += 1
    return frames, dec


def _header_biased_bytes() -> st.SearchStrategy[bytes]:
    """Random bytes rich in header fragments, so the fuzz reaches the deeper states."""
    fragments = st.sampled_from([b"\xff", b"\xff\x47", b"\xff\x4a", b"\xff\x47\x11\x00\x16",
                                 b"\xff\x47\x12\x00\x0f\x01", b"\xff\x4a\x80\x02\x08", b"\x00"])
    return st.lists(st.one_of(fragments, st.binary(max_size=8)), max_size=80).map(b"".join)


@settings(max_examples=1500, deadline=None)
@given(st.one_of(st.binary(max_size=400), _header_biased_bytes()),
       st.lists(st.integers(1, 64), min_size=1, max_size=8))
def test_fuzz_random_bytes(data: bytes, sizes: list[int]) -> None:
    frames, dec = _feed_chunks(data, sizes)
    assert all(isinstance(f, FRAME_TYPES) for f in frames)
    s = dec.stats
    assert s.frames == len(frames)
    assert s.frame_bytes + s.skipped_bytes + dec.buffered == len(data)
    whole, dec_whole = decode_all(data)
    assert whole == frames
    assert dec_whole.stats == s


def _payload_for(code: int) -> st.SearchStrategy[bytes]:
    fixed = {0x0001: 16, 0x0011: 22, 0x0003: 32, 0x0004: 32, 0x0005: 42, 0x0006: 16, 0x0007: 16,
             0x0201: 12}
    minimum = {0x0081: 26, 0x0083: 36, 0x0084: 36, 0x0085: 46, 0x0280: 8}
    if code in fixed:
        return st.binary(min_size=fixed[code], max_size=fixed[code])
    if code in minimum:
        return st.binary(min_size=minimum[code], max_size=minimum[code] + 20)
    record = 8 if code == 0x0002 else 14
    return st.integers(0, 254 // record).flatmap(
        lambda n: st.binary(min_size=n * record, max_size=n * record).map(lambda b: bytes((n,)) + b))


CODE_TYPES: dict[int, type] = {
    0x0001: HedgePosition, 0x0011: HedgePosition, 0x0081: HedgePosition,
    0x0002: BeaconPositions, 0x0012: BeaconPositions, 0x0004: RawDistances, 0x0084: RawDistances,
    0x0003: RawImu, 0x0083: RawImu, 0x0005: ImuFusion, 0x0085: ImuFusion, 0x0006: Telemetry,
    0x0007: Quality, 0x0201: Waypoint, 0x0280: UserPayload,
}
frame_st = st.sampled_from(sorted(CODE_TYPES)).flatmap(
    lambda c: _payload_for(c).map(lambda p: (c, p)))
garbage_st = st.binary(max_size=20).map(lambda b: b.replace(b"\xff", b"\xfe"))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(garbage_st, frame_st), max_size=6), garbage_st,
       st.lists(st.integers(1, 64), min_size=1, max_size=8))
def test_fuzz_valid_frames_in_garbage_all_decoded(parts: list[tuple[bytes, tuple[int, bytes]]],
                                                   tail: bytes, sizes: list[int]) -> None:
    # Frames built with the reference CRC and written header by hand (struct, not the encoder).
    wire = b""
    for junk, (code, payload) in parts:
        ptype = 0x4A if code in (0x0201, 0x0280) else 0x47
        body = struct.pack("<BBHB", 0xFF, ptype, code, len(payload)) + payload
        wire += junk + body + struct.pack("<H", ref_crc16(body))
    wire += tail
    frames, dec = _feed_chunks(wire, sizes)
    assert len(frames) == len(parts)
    for f, (_, (code, _payload)) in zip(frames, parts, strict=True):
        assert isinstance(f, CODE_TYPES[code])
        assert getattr(f, "code", code) == code
    assert dec.stats.decode_errors == dec.stats.stray_runs == sum(1 for j, _ in parts if j) + (len(tail) > 0)
    assert dec.stats.skipped_bytes == sum(len(j) for j, _ in parts) + len(tail)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_fuzz_mutated_stream(data: st.DataObject) -> None:
    wire = bytearray(STREAM)
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(wire) - 1))
        wire[i] = data.draw(u8)
    frames, dec = decode_all(bytes(wire))
    assert all(isinstance(f, FRAME_TYPES) for f in frames)
    s = dec.stats
    assert s.frame_bytes + s.skipped_bytes + dec.buffered == len(wire)
    # Frames untouched by the mutations are still decoded (at most 8 of them can be hit).
    assert len(frames) >= len(EXPECTED) - 8


# --- events ---------------------------------------------------------------------------------


def test_frame_to_event() -> None:
    ev = mm.frame_to_event(POS_MM_FRAME, 12.5)
    assert isinstance(ev, HedgePositionEvent)
    assert ev.t == 12.5
    np.testing.assert_allclose(ev.p_m, [1.5, -0.25, 1.0])
    assert (ev.hedge_address, ev.flags) == (5, 0x02)
    assert ev.t_source == pytest.approx(4.66)

    rng = mm.frame_to_event(RAW_DIST_FRAME, 3.0)
    assert isinstance(rng, RangesEvent)
    assert rng.hedge_address == 5
    assert_ranges(rng.ranges, [(1, 2.345), (2, 4.096), (4, 3.0)])
    assert rng.t_source == pytest.approx(0.064)

    bcn = mm.frame_to_event(BEACONS_MM_FRAME, 4.0)
    assert isinstance(bcn, BeaconPositionsEvent)
    assert bcn.t == 4.0
    np.testing.assert_allclose(bcn.beacons[1], [0.0, 0.0, 2.0])

    empty = RawDistances(0x0004, 5, ((0, 0),) * 4, 0, 0)
    assert mm.frame_to_event(empty, 1.0) is None
    assert mm.frame_to_event(TELEMETRY_FRAME, 1.0) is None


def test_lacking_counts_down_to_the_last_byte_of_the_held_frame() -> None:
    """The bytes the decoder still needs, from the frame layout (protocols.md 1.4): 5-byte header, N, 2-byte CRC."""
    payload = bytes(range(32))  # a raw-distances payload is 32 bytes (code 0x0004)
    frame = bytes([0xFF, 0x47, 0x04, 0x00, 32]) + payload
    frame += struct.pack("<H", ref_crc16(frame))
    dec = MarvelmindDecoder()
    assert dec.lacking(events=True) == 7  # nothing held: the shortest frame, a header and a CRC
    dec.feed(frame[:3])
    assert dec.lacking(events=True) == 4  # the rest of the header and the CRC at least
    dec.feed(frame[3:5])
    assert dec.lacking(events=True) == 39 - 5  # the header says 32 payload bytes
    dec.feed(frame[5:30])
    assert dec.lacking(events=True) == 9
    dec.skip_events = frozenset({0x0004})
    assert dec.lacking(events=True) == 9 + 7  # that frame gives no event: the next one is needed too
    assert dec.lacking(events=False) == 9  # feed() returns it as a frame
    dec.feed(frame[30:])
    assert dec.buffered == 0 and dec.lacking(events=True) == 7
