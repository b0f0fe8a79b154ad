"""Fuzz of the Marvelmind stream decoder (protocols.md section 1) against a reference decoder.

Independent truth: a slow reference decoder written here from protocols.md 1.2 and 1.4 (header
rules, the length rules the decoder documents, a bitwise CRC-16/MODBUS, the payload tables),
which scans the bytes as a whole; and, for frames built with the module's encoders, the field
values the frames were built from. The streaming decoder must agree with the reference for any
bytes cut into any chunks, never raise, and keep its counters consistent.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field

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

FUZZ = settings.get_profile("quadlocd-fuzz")

# --- the reference decoder -------------------------------------------------------------------

FIXED = {0x0001: 16, 0x0011: 22, 0x0003: 32, 0x0004: 32, 0x0005: 42, 0x0006: 16, 0x0007: 16, 0x0201: 12}
"""Fixed payload lengths of protocols.md 1.2."""
MINIMUM = {0x0081: 26, 0x0083: 36, 0x0084: 36, 0x0085: 46, 0x0280: 8}
"""Free-length codes: the smallest payload that holds the fields of protocols.md 1.4."""
RECORD = {0x0002: 8, 0x0012: 14}
"""Beacon-position codes: payload 1 + record * n."""
TYPES = (0x47, 0x4A)


def ref_crc16(data: bytes) -> int:
    """CRC-16/MODBUS, bit by bit with the reflected polynomial 0xA001."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def length_ok(code: int, n: int) -> bool:
    if code in FIXED:
        return n == FIXED[code]
    if code in MINIMUM:
        return n >= MINIMUM[code]
    return n >= 1 and (n - 1) % RECORD[code] == 0


def ref_parse(code: int, p: bytes, ts_ms: bool) -> mm.Frame | None:
    """The frame of one CRC-valid payload, from the tables of protocols.md 1.4; None if inconsistent."""
    nt = code & 0x80 != 0
    if code in (0x0001, 0x0011, 0x0081):
        fmt = {0x0001: "<IhhhBBH2x", 0x0011: "<IiiiBBH2x", 0x0081: "<qiiiBBH2x"}[code]
        ts, x, y, z, flags, addr, heading = struct.unpack_from(fmt, p)
        velocity = None
        if code == 0x0081 and len(p) >= 33 and p[26] == 1:  # optional speed trailer
            velocity = struct.unpack_from("<hhh", p, 27)
        return HedgePosition(code, ts, x, y, z, flags, addr, heading, velocity)
    if code in RECORD:
        n, size = p[0], RECORD[code]
        if len(p) != 1 + n * size:
            return None
        fmt = "<Bhhhx" if code == 0x0002 else "<Biiix"
        return BeaconPositions(code, tuple(struct.unpack_from(fmt, p, 1 + k * size) for k in range(n)))
    if code in (0x0004, 0x0084):
        h, *slots = struct.unpack_from("<B" + "BIx" * 4, p)
        ts, shift = struct.unpack_from("<qHx" if nt else "<IHx", p, 25)
        pairs = tuple((slots[2 * k], slots[2 * k + 1]) for k in range(4))
        return RawDistances(code, h, pairs, ts, shift, ts_ms)
    if code in (0x0003, 0x0083):
        *v, ts = struct.unpack_from("<9h6xq4x" if nt else "<9h6xI4x", p)
        return RawImu(code, tuple(v[0:3]), tuple(v[3:6]), tuple(v[6:9]), ts, ts_ms)
    if code in (0x0005, 0x0085):
        *v, ts = struct.unpack_from("<iii4h3h3h2xq4x" if nt else "<iii4h3h3h2xI4x", p)
        return ImuFusion(code, tuple(v[0:3]), tuple(v[3:7]), tuple(v[7:10]), tuple(v[10:13]),
                         ts, ts_ms)
    if code == 0x0006:
        return Telemetry(*struct.unpack_from("<Hb", p))
    if code == 0x0007:
        return Quality(*struct.unpack_from("<BB", p))
    if code == 0x0201:
        return Waypoint(*struct.unpack_from("<BBBhhh", p))
    (ts,) = struct.unpack_from("<q", p)
    return UserPayload(ts, p[8:])


@dataclass
class Reference:
    """What the reference decoder found in a whole byte string."""

    frames: list[tuple[int, int, mm.Frame]] = field(default_factory=list)  # (offset, length, frame)
    crc_errors: int = 0
    length_errors: int = 0
    unknown_codes: int = 0
    skipped: int = 0
    stray_runs: int = 0  # runs of skipped bytes that begin with a byte that starts no candidate
    pending: int = 0  # bytes of an incomplete candidate at the end


def ref_decode(b: bytes) -> Reference:
    """Leftmost-first scan: at each 0xFF try a frame; a rejected candidate moves on by one byte."""
    ref = Reference()
    ts_ms = True
    after_frame = True  # nothing skipped since the last frame

    def stray() -> None:
        nonlocal after_frame
        ref.skipped += 1
        ref.stray_runs += after_frame
        after_frame = False

    def rejected() -> None:
        nonlocal after_frame
        ref.skipped += 1
        after_frame = False

    i, n = 0, len(b)
    while i < n:
        if b[i] != 0xFF:
            stray()
            i += 1
            continue
        rest = n - i
        if rest < 2:
            ref.pending = rest
            break
        if b[i + 1] not in TYPES:
            stray()
            i += 1
            continue
        if rest < 4:
            ref.pending = rest
            break
        code = b[i + 2] | b[i + 3] << 8
        if code not in FIXED and code not in MINIMUM and code not in RECORD:
            ref.unknown_codes += 1
            rejected()
            i += 1
            continue
        if rest < 5:
            ref.pending = rest
            break
        if not length_ok(code, b[i + 4]):
            ref.length_errors += 1
            rejected()
            i += 1
            continue
        total = b[i + 4] + 7
        if rest < total:
            ref.pending = rest
            break
        if ref_crc16(b[i : i + total]) != 0:
            ref.crc_errors += 1
            rejected()
            i += 1
            continue
        frame = ref_parse(code, b[i + 5 : i + total - 2], ts_ms)
        if frame is None:
            ref.length_errors += 1
            rejected()
            i += 1
            continue
        if isinstance(frame, HedgePosition) and code != 0x0081:
            ts_ms = bool(frame.flags & 0x02)
        ref.frames.append((i, total, frame))
        after_frame = True
        i += total
    return ref


def feed_in_chunks(data: bytes, sizes: list[int]) -> tuple[list[mm.Frame], MarvelmindDecoder]:
    dec = MarvelmindDecoder()
    frames: list[mm.Frame] = []
    pos, k = 0, 0
    while pos < len(data):
        size = sizes[k % len(sizes)]
        frames += dec.feed(data[pos : pos + size])
        assert dec.buffered < mm.MAX_FRAME_LEN
        pos += size
        k += 1
    return frames, dec


def assert_matches_reference(data: bytes, frames: list[mm.Frame], dec: MarvelmindDecoder) -> Reference:
    ref = ref_decode(data)
    assert frames == [f for _, _, f in ref.frames]
    s = dec.stats
    assert (s.frames, s.crc_errors, s.length_errors, s.unknown_codes) == (
        len(ref.frames), ref.crc_errors, ref.length_errors, ref.unknown_codes)
    assert s.frame_bytes == sum(length for _, length, _ in ref.frames)
    assert (s.skipped_bytes, s.stray_runs, dec.buffered) == (ref.skipped, ref.stray_runs, ref.pending)
    assert s.frame_bytes + s.skipped_bytes + dec.buffered == len(data)
    assert s.invalid_fixes == sum(isinstance(f, HedgePosition) and f.flags & 1 for f in frames)
    assert s.decode_errors == s.crc_errors + s.length_errors + s.unknown_codes + s.stray_runs
    return ref


def test_reference_crc_and_decoder_agree_on_a_known_frame() -> None:
    assert ref_crc16(b"123456789") == 0x4B37  # the CRC catalogue's check value
    frame = mm.encode_hedge_position_mm(1000, 1, -2, 3, 0x02, 7, 450)
    (f,) = ref_decode(frame).frames
    assert f == (0, 29, HedgePosition(0x0011, 1000, 1, -2, 3, 0x02, 7, 450))


# --- strategies --------------------------------------------------------------------------------

u8, u16, u32 = st.integers(0, 0xFF), st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF)
i16, i32 = st.integers(-(2**15), 2**15 - 1), st.integers(-(2**31), 2**31 - 1)
i64 = st.integers(-(2**63), 2**63 - 1)


@dataclass(frozen=True)
class Built:
    """A frame on the wire and the frame object it must decode to (given the timestamp format)."""

    wire: bytes
    expect: Callable[[bool], mm.Frame]
    sets_ts_ms: bool | None = None  # a regular position frame sets the format of later timestamps


def _hedge_mm() -> st.SearchStrategy[Built]:
    def build(ts: int, x: int, y: int, z: int, flags: int, addr: int, heading: int) -> Built:
        frame = HedgePosition(0x0011, ts, x, y, z, flags, addr, heading)
        return Built(mm.encode_hedge_position_mm(ts, x, y, z, flags, addr, heading), lambda _: frame,
                     bool(flags & 0x02))
    return st.builds(build, u32, i32, i32, i32, u8, u8, u16)


def _hedge_cm() -> st.SearchStrategy[Built]:
    def build(ts: int, x: int, y: int, z: int, flags: int, addr: int, heading: int) -> Built:
        payload = struct.pack("<IhhhBBH2x", ts, x, y, z, flags, addr, heading)
        frame = HedgePosition(0x0001, ts, x, y, z, flags, addr, heading)
        return Built(mm.encode_frame(0x0001, payload), lambda _: frame, bool(flags & 0x02))
    return st.builds(build, u32, i16, i16, i16, u8, u8, u16)


def _hedge_nt() -> st.SearchStrategy[Built]:
    def build(ts: int, xyz: tuple[int, int, int], flags: int, addr: int, heading: int,
              speed: tuple[int, int, int] | None, extra: bytes) -> Built:
        payload = struct.pack("<qiiiBBH2x", ts, *xyz, flags, addr, heading)
        if speed is not None:
            payload += struct.pack("<Bhhh", 1, *speed) + extra
        elif extra[:1] != b"\x01":  # extra bytes that do not announce a speed trailer
            payload += extra
        frame = HedgePosition(0x0081, ts, *xyz, flags, addr, heading, speed)
        return Built(mm.encode_frame(0x0081, payload), lambda _: frame)
    return st.builds(build, i64, st.tuples(i32, i32, i32), u8, u8, u16, st.none() | st.tuples(i16, i16, i16),
                     st.binary(max_size=20))


def _beacons_mm() -> st.SearchStrategy[Built]:
    def build(beacons: list[tuple[int, int, int, int]]) -> Built:
        frame = BeaconPositions(0x0012, tuple(beacons))
        return Built(mm.encode_beacon_positions_mm(beacons), lambda _: frame)
    return st.builds(build, st.lists(st.tuples(u8, i32, i32, i32), max_size=18))


def _beacons_cm() -> st.SearchStrategy[Built]:
    def build(beacons: list[tuple[int, int, int, int]]) -> Built:
        payload = bytes((len(beacons),)) + b"".join(struct.pack("<Bhhhx", *b) for b in beacons)
        frame = BeaconPositions(0x0002, tuple(beacons))
        return Built(mm.encode_frame(0x0002, payload), lambda _: frame)
    return st.builds(build, st.lists(st.tuples(u8, i16, i16, i16), max_size=31))


def _distances() -> st.SearchStrategy[Built]:
    def build(hedge: int, dists: list[tuple[int, int]], ts: int, shift: int) -> Built:
        slots = tuple(dists) + ((0, 0),) * (4 - len(dists))
        return Built(mm.encode_raw_distances(hedge, dists, ts, shift),
                     lambda ts_ms: RawDistances(0x0004, hedge, slots, ts, shift, ts_ms))
    return st.builds(build, u8, st.lists(st.tuples(u8, u32), max_size=4), u32, u16)


def _distances_nt() -> st.SearchStrategy[Built]:
    def build(hedge: int, slots: tuple[tuple[int, int], ...], ts: int, shift: int, extra: bytes) -> Built:
        payload = struct.pack("<B" + "BIx" * 4, hedge, *(v for s in slots for v in s))
        payload += struct.pack("<qHx", ts, shift) + extra
        return Built(mm.encode_frame(0x0084, payload),
                     lambda ts_ms: RawDistances(0x0084, hedge, slots, ts, shift, ts_ms))
    slot = st.tuples(u8, u32)
    return st.builds(build, u8, st.tuples(slot, slot, slot, slot), i64, u16, st.binary(max_size=10))


def _imu(code: int) -> st.SearchStrategy[Built]:
    nt = code & 0x80 != 0

    def build(v: tuple[int, ...], ts: int, extra: bytes) -> Built:
        payload = struct.pack("<9h6xq4x" if nt else "<9h6xI4x", *v, ts) + (extra if nt else b"")
        acc, gyro, mag = (v[0], v[1], v[2]), (v[3], v[4], v[5]), (v[6], v[7], v[8])
        return Built(mm.encode_frame(code, payload), lambda ts_ms: RawImu(code, acc, gyro, mag, ts, ts_ms))
    return st.builds(build, st.tuples(*[i16] * 9), i64 if nt else u32, st.binary(max_size=10))


def _fusion(code: int) -> st.SearchStrategy[Built]:
    nt = code & 0x80 != 0

    def build(p: tuple[int, int, int], v: tuple[int, ...], ts: int, extra: bytes) -> Built:
        payload = struct.pack("<iii4h3h3h2xq4x" if nt else "<iii4h3h3h2xI4x", *p, *v, ts) + (extra if nt else b"")
        q, vel, acc = (v[0], v[1], v[2], v[3]), (v[4], v[5], v[6]), (v[7], v[8], v[9])
        return Built(mm.encode_frame(code, payload), lambda ts_ms: ImuFusion(code, p, q, vel, acc, ts, ts_ms))
    return st.builds(build, st.tuples(i32, i32, i32), st.tuples(*[i16] * 10), i64 if nt else u32,
                     st.binary(max_size=10))


def _small_frames() -> st.SearchStrategy[Built]:
    def telemetry(mv: int, rssi: int) -> Built:
        frame = Telemetry(mv, rssi)
        return Built(mm.encode_frame(0x0006, struct.pack("<Hb13x", mv, rssi)), lambda _: frame)

    def quality(addr: int, pct: int) -> Built:
        frame = Quality(addr, pct)
        return Built(mm.encode_frame(0x0007, struct.pack("<BB14x", addr, pct)), lambda _: frame)

    def waypoint(a: int, b: int, c: int, p: tuple[int, int, int]) -> Built:
        frame = Waypoint(a, b, c, *p)
        return Built(mm.encode_frame(0x0201, struct.pack("<BBBhhh3x", a, b, c, *p), mm.TYPE_REPLY),
                     lambda _: frame)

    def user(ts: int, data: bytes) -> Built:
        frame = UserPayload(ts, data)
        return Built(mm.encode_frame(0x0280, struct.pack("<q", ts) + data, mm.TYPE_REPLY), lambda _: frame)

    return st.one_of(
        st.builds(telemetry, u16, st.integers(-128, 127)),
        st.builds(quality, u8, u8),
        st.builds(waypoint, u8, u8, u8, st.tuples(i16, i16, i16)),
        st.builds(user, i64, st.binary(max_size=247)),
    )


built_frames = st.one_of(
    _hedge_mm(), _hedge_cm(), _hedge_nt(), _beacons_mm(), _beacons_cm(), _distances(), _distances_nt(),
    _imu(0x0003), _imu(0x0083), _fusion(0x0005), _fusion(0x0085), _small_frames(),
)

HEADER_FRAGMENTS = [b"\xff", b"\xff\x47", b"\xff\x4a", b"\xff\x47\x11\x00", b"\xff\x47\x11\x00\x16",
                    b"\xff\x47\x81\x00", b"\xff\x4a\x80\x02\xff", b"\xff\x47\x12\x00\x0f", b"\xff\xff\x47"]


def garbage(frames: st.SearchStrategy[Built]) -> st.SearchStrategy[bytes]:
    """Junk that is hard on a resynchronising parser: random bytes, header fragments, cut frames."""
    cut = st.tuples(frames, st.integers(1, 300)).map(lambda fb: fb[0].wire[: min(fb[1], len(fb[0].wire) - 1)])
    parts = st.one_of(st.binary(max_size=24), st.sampled_from(HEADER_FRAGMENTS), cut)
    return st.lists(parts, max_size=4).map(b"".join)


chunk_sizes = st.lists(st.integers(1, 300), min_size=1, max_size=8)


# --- properties --------------------------------------------------------------------------------


@settings(FUZZ)
@given(st.one_of(st.binary(max_size=600), garbage(built_frames)), chunk_sizes)
def test_arbitrary_bytes_decode_as_the_reference_does(data: bytes, sizes: list[int]) -> None:
    frames, dec = feed_in_chunks(data, sizes)
    assert_matches_reference(data, frames, dec)


@settings(FUZZ)
@given(st.lists(st.tuples(garbage(built_frames), built_frames), max_size=8), garbage(built_frames),
       st.sets(st.integers(0, 7), max_size=3), st.integers(0, 1 << 16), chunk_sizes, st.floats(allow_nan=False))
def test_valid_frames_among_garbage_are_all_decoded(
    parts: list[tuple[bytes, Built]], tail: bytes, damaged: set[int], where: int, sizes: list[int], t: float,
) -> None:
    """Every frame that is not damaged, nor overlapped by a frame the garbage happens to hold, comes out."""
    wire = bytearray()
    spans: list[tuple[int, int, Built, bool]] = []  # offset, length, frame, intact
    for k, (junk, built) in enumerate(parts):
        wire += junk
        body = bytearray(built.wire)
        if k in damaged:
            body[where % len(body)] ^= 1 << (where % 8)  # any single-bit error is caught by the CRC
        spans.append((len(wire), len(body), built, k not in damaged))
        wire += body
    wire += tail
    data = bytes(wire) + bytes(mm.MAX_FRAME_LEN)  # zero padding completes any candidate still open
    frames, dec = feed_in_chunks(data, sizes)
    ref = assert_matches_reference(data, frames, dec)
    assert dec.buffered == 0

    found = {offset: frame for offset, _, frame in ref.frames}
    ours = {offset for offset, _, _, intact in spans if intact}
    foreign = [(o, n) for o, n, _ in ref.frames if o not in ours]  # a frame held by the garbage itself
    ts_ms = True
    for offset, length, built, intact in spans:
        overlapped = any(o < offset + length and offset < o + n for o, n in foreign)
        if intact and not overlapped:
            assert found.get(offset) == built.expect(ts_ms), offset
        if intact and built.sets_ts_ms is not None:
            ts_ms = built.sets_ts_ms
        if foreign:  # the timestamp format of later frames may come from a foreign frame: stop here
            break
    for f in frames:  # every decoded frame converts to its event, or to None
        event = mm.frame_to_event(f, t)
        assert event is None or event.t == t
        if isinstance(f, HedgePosition):
            assert (event is None) == (not f.valid)
            assert event is None or (isinstance(event, HedgePositionEvent) and event.hedge_address == f.address)
        elif isinstance(f, RawDistances):
            assert (event is None) == (not f.ranges)
            assert event is None or isinstance(event, RangesEvent)
        elif isinstance(f, BeaconPositions):
            assert isinstance(event, BeaconPositionsEvent) and set(event.beacons) == {b[0] for b in f.beacons}
        else:
            assert event is None


@settings(FUZZ)
@given(st.lists(built_frames, min_size=1, max_size=6), st.integers(1, 40))
def test_frames_alone_decode_whole_and_byte_by_byte(builts: list[Built], size: int) -> None:
    wire = b"".join(b.wire for b in builts)
    for sizes in ([len(wire)], [1], [size]):
        frames, dec = feed_in_chunks(wire, sizes)
        ts_ms, expected = True, []
        for b in builts:
            expected.append(b.expect(ts_ms))
            ts_ms = ts_ms if b.sets_ts_ms is None else b.sets_ts_ms
        assert frames == expected
        assert (dec.stats.skipped_bytes, dec.stats.decode_errors, dec.buffered) == (0, 0, 0)
