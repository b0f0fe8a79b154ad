"""Fuzz of the tlog reader (interfaces.md section 2, protocols.md 6.1) over damaged recordings.

Recordings are built from pymavlink messages with :class:`TlogWriter` (MAVLink 2, MAVLink 2
signed, MAVLink 1), then damaged: garbage between records, records cut short, bits flipped,
the file truncated. Independent truth: the records as written, and which of them the damage
touched. The reader may raise nothing but :class:`InputError`, must yield only records that were
written, in file order, and must yield every record the damage left intact wherever the
documented resynchronisation can find it (a record is accepted after damage when the next
record follows it, or the file ends there once some record has been read; a record stamped more
than 3 days from the last one read when the next record follows it stamped within 3 days of it).
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pymavlink.generator.mavcrc import x25crc

from quadlocd.core.errors import InputError
from quadlocd.protocols import mavlink as mv
from quadlocd.protocols.mavlink_wire import tunnel_messages_for_serial
from quadlocd.protocols.tlog import TlogReader, TlogWriter

FUZZ = settings.get_profile("quadlocd-fuzz")

# Messages without text fields (their random payload bytes re-pack unchanged), ids below 256 so
# that MAVLink 1 can carry them too, and TUNNEL (385) as the daemon records device bytes.
CLASSES = [mavlink2.MAVLink_heartbeat_message, mavlink2.MAVLink_raw_imu_message,
           mavlink2.MAVLink_scaled_pressure_message, mavlink2.MAVLink_attitude_message,
           mavlink2.MAVLink_system_time_message, mavlink2.MAVLink_timesync_message,
           mavlink2.MAVLink_highres_imu_message, mavlink2.MAVLink_vision_position_estimate_message,
           mavlink2.MAVLink_vision_speed_estimate_message, mavlink2.MAVLink_command_long_message]
UNIX_2000_US, UNIX_2090_US = 946_684_800_000_000, 3_786_912_000_000_000
WINDOW_US = 3 * 86_400_000_000  # the reader's time window (docs/recording-format.md), µs


def message(cls: Any, payload: bytes) -> Any:
    """A pymavlink message of ``cls`` whose fields are ``payload``'s bytes (any bit pattern)."""
    payload = payload[: cls.unpacker.size]
    header = bytes((0xFD, len(payload), 0, 0, 0, 1, 1)) + cls.id.to_bytes(3, "little")
    crc = x25crc(header[1:] + payload)
    crc.accumulate(bytes((cls.crc_extra,)))
    return mv.new_mav(1, 1).decode(bytearray(header + payload + struct.pack("<H", crc.crc)))


@dataclass(frozen=True)
class Spec:
    """One message to record and how: protocol version 1 or 2, signed or not."""

    msg: Any
    version: int
    signed: bool


specs = st.one_of(
    st.builds(Spec, st.builds(message, st.sampled_from(CLASSES), st.binary(min_size=1, max_size=64)),
              st.sampled_from([2, 2, 2, 1]), st.booleans()),
    st.builds(lambda data: Spec(tunnel_messages_for_serial(data)[0], 2, False), st.binary(min_size=1, max_size=128)),
)


def write_records(spec_list: list[Spec], t0: int, steps: list[int]) -> list[tuple[int, bytes]]:
    """The records (stored timestamp, packet) TlogWriter writes for ``spec_list``."""
    plain, signer = mv.new_mav(1, 197), mv.new_mav(1, 197)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signer.signing.link_id = 1
    signer.signing.timestamp = 1
    out = io.BytesIO()
    writer = TlogWriter(out)
    records, t = [], t0
    for k, spec in enumerate(spec_list):
        t += steps[k % len(steps)]
        if spec.version == 1:
            packet = spec.msg.pack(plain, force_mavlink1=True)
            writer.write_packet(t, packet)
        else:
            packet = writer.write_message(t, spec.msg, signer if spec.signed else plain)
        records.append((t & ~3, packet))
    writer.flush()
    data = out.getvalue()
    assert data == b"".join(struct.pack(">Q", s) + p for s, p in records)
    return records


@dataclass
class Damaged:
    """A damaged recording: its bytes and, per written record, whether it is intact and where it is."""

    data: bytes
    intact: list[bool]
    offsets: list[int]


def damage(records: list[tuple[int, bytes]], garbage: dict[int, bytes], flips: dict[int, int],
           cuts: dict[int, int], truncate: int, payload_only: bool = False) -> Damaged:
    """Insert ``garbage[k]`` before record k (k = len: at the end), flip a bit in, or cut short, record k.

    With ``payload_only`` the flipped bit lies in the packet's payload or CRC: neither the (unprotected)
    timestamp nor the header, whose length byte says where the next record starts.
    """
    data, intact, offsets = bytearray(), [], []
    for k, (stamp, packet) in enumerate(records):
        data += garbage.get(k, b"")
        record = bytearray(struct.pack(">Q", stamp) + packet)
        ok = True
        if k in flips:
            first = 8 + (10 if packet[0] == 0xFD else 6) if payload_only else 0
            last = len(record) - (13 if packet[0] == 0xFD and packet[2] & 1 else 0) if payload_only else len(record)
            bit = 8 * first + flips[k] % (8 * (last - first))
            record[bit // 8] ^= 1 << (bit % 8)
            ok = False
        if k in cuts:
            record = record[: cuts[k] % len(record)]
            ok = False
        offsets.append(len(data))
        data += record
        intact.append(ok)
    data += garbage.get(len(records), b"")
    end = len(data) - min(truncate, len(data))
    for k, (_, packet) in enumerate(records):
        if offsets[k] + 8 + len(packet) > end:
            intact[k] = False
    return Damaged(bytes(data[:end]), intact, offsets)


def same_packet(got: bytes, written: bytes) -> bool:
    """Equal, but for the 13 signature bytes of a signed MAVLink 2 packet, which nothing checks."""
    if written[0] == 0xFD and written[2] & 0x01:
        return len(got) == len(written) and got[:-13] == written[:-13]
    return got == written


def read(tmp: Path, data: bytes, chunk_size: int) -> tuple[list[Any], TlogReader] | None:
    path = tmp / "fuzz.tlog"
    path.write_bytes(data)
    reader = TlogReader(path, chunk_size=chunk_size)
    try:
        return list(reader), reader
    except InputError as exc:
        assert str(path) in str(exc)
        assert reader.stats.records == 0
        return None


record_lists = st.lists(specs, min_size=1, max_size=12)
starts = st.integers(UNIX_2000_US, UNIX_2090_US)
steps_us = st.lists(st.integers(0, 5_000_000), min_size=1, max_size=4)
junk = st.binary(min_size=1, max_size=300)
chunk_sizes = st.sampled_from([1, 333, 1 << 16])


@settings(FUZZ)
@given(record_lists, starts, steps_us, st.dictionaries(st.integers(0, 12), junk, max_size=3),
       st.dictionaries(st.integers(0, 11), st.integers(0, 1 << 20), max_size=2),
       st.dictionaries(st.integers(0, 11), st.integers(0, 1 << 20), max_size=2),
       st.integers(0, 400), chunk_sizes)
def test_damaged_recordings_yield_only_written_records_in_order(
    tmp_path_factory: pytest.TempPathFactory, spec_list: list[Spec], t0: int, steps: list[int],
    garbage: dict[int, bytes], flips: dict[int, int], cuts: dict[int, int], truncate: int, chunk_size: int,
) -> None:
    records = write_records(spec_list, t0, steps)
    dmg = damage(records, garbage, flips, cuts, truncate)
    result = read(tmp_path_factory.mktemp("t"), dmg.data, chunk_size)
    if result is None:
        return
    got, reader = result
    # A CRC-checked packet is one that was written, and they come in file order. (A timestamp has no
    # checksum: a flipped bit in one cannot be told from a real time.)
    it = iter(p for _, p in records)
    assert all(any(same_packet(r.packet, written) for written in it) for r in got if r.msg is not None)
    s = reader.stats
    assert s.records == len(got) and s.truncated in (0, 1)
    assert sum(8 + len(r.packet) for r in got) + s.skipped_bytes <= len(dmg.data)
    assert s.unknown_ids == sum(r.msg is None for r in got)


def must_be_found(dmg: Damaged, records: list[tuple[int, bytes]], garbage: dict[int, bytes]) -> list[int]:
    """The intact records the documented rules guarantee (garbage only, no other damage; clock steps allowed).

    Reading on from a record, the next one is taken as it is if stamped within 3 days of the last one
    taken. After garbage the reader resynchronises: a record it finds is taken when a record stamped
    within 3 days of it starts right after it (a truncated one will do) or, once some record was taken,
    when the file ends there. A record stamped more than 3 days from the last one taken (a clock step)
    is taken when the next record follows it whole, stamped within 3 days of it. (The reader may take
    more: a later record within one maximal record also confirms one.)
    """
    n, end = len(records), len(dmg.data)
    resync, last, out = False, None, []
    for k in range(n):
        if not dmg.intact[k]:
            break
        t = records[k][0]
        resync = resync or k in garbage
        stop = dmg.offsets[k] + 8 + len(records[k][1])
        close = k + 1 < n and k + 1 not in garbage and abs(records[k + 1][0] - t) <= WINDOW_US
        if last is not None and abs(t - last) > WINDOW_US:
            taken = close and dmg.intact[k + 1]
        else:
            taken = not resync or (close and dmg.offsets[k + 1] < end) or (last is not None and stop == end)
        if taken:
            out.append(k)
            resync, last = False, t
        else:
            resync = True
    return out


def restamp(records: list[tuple[int, bytes]], bases: dict[int, int]) -> list[tuple[int, bytes]]:
    """``records`` with the host clock set to ``bases[k]`` (UNIX µs) at record k: steps either way."""
    out, shift = [], 0
    for k, (stamp, packet) in enumerate(records):
        if k in bases:
            shift = bases[k] - stamp
        out.append(((stamp + shift) & ~3, packet))
    return out


@settings(FUZZ)
@given(record_lists, starts, steps_us, st.dictionaries(st.integers(1, 12), junk, max_size=3),
       st.integers(0, 400), chunk_sizes)
def test_garbage_between_records_loses_no_record_it_can_confirm(
    tmp_path_factory: pytest.TempPathFactory, spec_list: list[Spec], t0: int, steps: list[int],
    garbage: dict[int, bytes], truncate: int, chunk_size: int,
) -> None:
    records = write_records(spec_list, t0, steps)
    dmg = damage(records, garbage, {}, {}, truncate)
    result = read(tmp_path_factory.mktemp("t"), dmg.data, chunk_size)
    got = [] if result is None else [(r.t_usec, r.packet) for r in result[0]]
    assert [k for k in must_be_found(dmg, records, garbage) if records[k] not in got] == []
    it = iter(records)  # random junk never passes for a record, and the order is the file's
    assert all(any(r == written for written in it) for r in got)


@settings(FUZZ)
@given(record_lists, starts, steps_us, st.dictionaries(st.integers(1, 11), starts, max_size=3),
       st.dictionaries(st.integers(1, 12), junk, max_size=2), st.integers(0, 400), chunk_sizes)
def test_clock_steps_lose_no_record_they_can_confirm(
    tmp_path_factory: pytest.TempPathFactory, spec_list: list[Spec], t0: int, steps: list[int],
    bases: dict[int, int], garbage: dict[int, bytes], truncate: int, chunk_size: int,
) -> None:
    """The recording host's clock set anywhere in 2000-2090 before some records (NTP or RTC steps,
    forward or back), garbage between records, the file truncated."""
    records = restamp(write_records(spec_list, t0, steps), bases)
    dmg = damage(records, garbage, {}, {}, truncate)
    result = read(tmp_path_factory.mktemp("t"), dmg.data, chunk_size)
    got = [] if result is None else [(r.t_usec, r.packet) for r in result[0]]
    found = must_be_found(dmg, records, garbage)
    assert [k for k in found if records[k] not in got] == []
    it = iter(records)
    assert all(any(r == written for written in it) for r in got)
    if result is not None and not garbage and truncate == 0:  # what is not read is counted as skipped
        s = result[1].stats
        assert (s.bad_crc, s.truncated) == (0, 0)
        assert s.skipped_bytes == len(dmg.data) - sum(8 + len(p) for _, p in got)


@settings(FUZZ)
@given(record_lists, starts, steps_us, st.dictionaries(st.integers(0, 11), st.integers(0, 1 << 20), max_size=4),
       chunk_sizes)
def test_records_around_bad_packets_are_kept(
    tmp_path_factory: pytest.TempPathFactory, spec_list: list[Spec], t0: int, steps: list[int],
    flips: dict[int, int], chunk_size: int,
) -> None:
    """A packet whose payload or CRC is damaged costs that record alone, wherever it is.

    (A damaged header costs that record alone too: see test_damaged_header_hides_no_intact_record.)
    """
    records = write_records(spec_list, t0, steps)
    dmg = damage(records, {}, flips, {}, 0, payload_only=True)
    result = read(tmp_path_factory.mktemp("t"), dmg.data, chunk_size)
    got = [] if result is None else [(r.t_usec, r.packet) for r in result[0]]
    assert got == [rec for rec, ok in zip(records, dmg.intact, strict=True) if ok]
    if result is not None:
        assert result[1].stats.bad_crc == dmg.intact.count(False)


# --- bugs the fuzz found, fixed -----------------------------------------------------------------

T0 = 1_700_000_000_000_000  # UNIX µs, 2023-11-14
DAY_US = 86_400_000_000


def _write(tmp_path: Path, stamped: list[tuple[int, Any]]) -> tuple[Path, list[tuple[int, bytes]]]:
    mav, out = mv.new_mav(1, 197), io.BytesIO()
    writer = TlogWriter(out)
    records = [(t & ~3, writer.write_message(t, msg, mav)) for t, msg in stamped]
    path = tmp_path / "r.tlog"
    path.write_bytes(out.getvalue())
    return path, records


def _packets(path: Path) -> tuple[list[bytes], tuple[int, int, int]]:
    """The packets read from ``path``, and the damage counted: (bad_crc, skipped_bytes, truncated)."""
    reader = TlogReader(path)
    packets = [r.packet for r in reader]
    return packets, (reader.stats.bad_crc, reader.stats.skipped_bytes, reader.stats.truncated)


@pytest.mark.parametrize("case", ["clock step forward", "first timestamp damaged"])
def test_a_timestamp_jump_does_not_lose_the_rest_of_the_file(tmp_path: Path, case: str) -> None:
    from pymavlink import mavutil

    step = [0, 0, 0, 4 * DAY_US, 4 * DAY_US, 4 * DAY_US] if case == "clock step forward" else [0] * 6
    path, records = _write(tmp_path, [(T0 + 1000 * k + s, mv.build_heartbeat_companion()) for k, s in
                                      enumerate(step)])
    if case == "first timestamp damaged":  # bit 50 of the first stamp cleared: 1988, still a valid UNIX time
        data = bytearray(path.read_bytes())
        data[:8] = struct.pack(">Q", struct.unpack(">Q", data[:8])[0] ^ 1 << 50)
        path.write_bytes(data)
    log = mavutil.mavlink_connection(str(path))
    theirs = []
    while (msg := log.recv_match()) is not None:
        theirs.append(msg.get_msgbuf())
    assert theirs == [p for _, p in records]  # pymavlink reads all six
    assert _packets(path) == ([p for _, p in records], (0, 0, 0))  # (the bug: 3, or 1)


def test_a_lone_record_far_off_in_time_is_skipped(tmp_path: Path) -> None:
    """A stamp damaged 4 days ahead (or back), the next record not confirming it: garbage, counted."""
    path, records = _write(tmp_path, [(T0 + 1000 * k, mv.build_heartbeat_companion()) for k in range(5)])
    data = bytearray(path.read_bytes())
    size = 8 + len(records[0][1])
    for k, sign in ((1, 1), (3, -1)):
        data[k * size : k * size + 8] = struct.pack(">Q", records[k][0] + sign * 4 * DAY_US)
    path.write_bytes(data)
    assert _packets(path) == ([records[k][1] for k in (0, 2, 4)], (0, 2 * size, 0))


def test_a_record_cut_short_hides_no_record_after_it(tmp_path: Path) -> None:
    msgs = [mv.build_heartbeat_companion(), tunnel_messages_for_serial(bytes(range(1, 120)))[0],
            mv.build_heartbeat_companion(), mv.build_heartbeat_companion()]
    path, records = _write(tmp_path, [(T0 + 1000 * k, m) for k, m in enumerate(msgs)])
    data = path.read_bytes()
    start = 8 + len(records[0][1])
    path.write_bytes(data[: start + 30] + data[start + 8 + len(records[1][1]) :])  # record 1 keeps 30 bytes
    # its header claims more bytes than the file has left: skipped, not a truncated end (the bug: record 0 only)
    assert _packets(path) == ([records[0][1], records[2][1], records[3][1]], (0, 30, 0))


@pytest.mark.parametrize("case", ["length byte flipped", "record cut short"])
def test_damaged_header_hides_no_intact_record(tmp_path: Path, case: str) -> None:
    if case == "length byte flipped":
        # record 1: a 21-byte HEARTBEAT whose length 1 becomes 0x21, so its header claims 53 bytes;
        # record 2 is 32 bytes long, so record 3 starts exactly there and "confirms" the skip
        msgs = [mv.build_heartbeat_companion(), message(mavlink2.MAVLink_heartbeat_message, b"\x05"),
                tunnel_messages_for_serial(b"\x01" * 7)[0], *[mv.build_heartbeat_companion()] * 3]
        path, records = _write(tmp_path, [(T0 + 1000 * k, m) for k, m in enumerate(msgs)])
        data = bytearray(path.read_bytes())
        at = 8 + len(records[0][1])
        assert (len(records[1][1]), len(records[2][1]), data[at + 9]) == (13, 24, 1)
        data[at + 9] ^= 0x20
    else:
        # stamps whose 4th byte is 0xFE (MAVLink 1's magic) and 5th byte 0xDC: record 1 keeps 5 bytes, the
        # next stamp's bytes then read as a MAVLink 1 header claiming 236 bytes, where record 13 starts
        base = 0x000627FEDC000000
        msgs = [message(mavlink2.MAVLink_heartbeat_message, b"\x05")] * 15
        path, records = _write(tmp_path, [(base + 1000 * k, m) for k, m in enumerate(msgs)])
        data = bytearray(path.read_bytes())
        size = 8 + len(records[0][1])
        assert size == 21
        del data[size + 5 : 2 * size]
    path.write_bytes(data)
    # one bad packet where record 1 was due, skipped up to record 2 (21 bytes, or the 5 left of it)
    skipped = 21 if case == "length byte flipped" else 5
    assert _packets(path) == ([p for k, (_, p) in enumerate(records) if k != 1], (1, skipped, 0))
