"""tlog reader/writer and TUNNEL wrapping (interfaces.md section 2, protocols.md §6.1).

Independent truth: pymavlink's own tlog reader (mavutil), packets built byte by byte from the
MAVLink wire layout with a reference CRC-16/MCRF4XX written here, and the real ArduSub fixture.
"""

from __future__ import annotations

import io
import random
import struct
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.core.errors import DecodeError, InputError
from quadlocd.core.units import G0
from quadlocd.protocols import mavlink as mv
from quadlocd.protocols.mavlink_wire import (
    PAYLOAD_MARVELMIND,
    PAYLOAD_SFM3000,
    tunnel_message_for_sfm3000,
    tunnel_messages_for_serial,
    untunnel,
)
from quadlocd.protocols.tlog import TlogReader, TlogRecord, TlogWriter, read_tlog

FIXTURE = Path(__file__).parents[2] / "data" / "ardusub-small.tlog"
T0 = 1_700_000_000_000_001  # UNIX µs (2023-11-14), low bits deliberately not zero
HEARTBEAT_CRC_EXTRA = 50  # MAVLink common.xml HEARTBEAT; checked against pymavlink below


def x25(data: bytes) -> int:
    """Reference CRC-16/MCRF4XX (MAVLink's X.25 checksum), bit for bit from checksum.h."""
    crc = 0xFFFF
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def v1_heartbeat(seq: int, sysid: int, compid: int) -> bytes:
    """A MAVLink 1 HEARTBEAT built by hand: FE len seq sys comp msgid payload crc."""
    payload = struct.pack("<IBBBBB", 5, 2, 3, 0x81, 4, 3)  # custom_mode first (sorted by size)
    header = bytes([0xFE, len(payload), seq, sysid, compid, 0])
    crc = x25(header[1:] + payload + bytes([HEARTBEAT_CRC_EXTRA]))
    return header + payload + struct.pack("<H", crc)


def v2_unknown(msg_id: int, payload: bytes) -> bytes:
    """A MAVLink 2 packet with a message id the dialect lacks (CRC extra 0, as for any id)."""
    header = bytes([0xFD, len(payload), 0, 0, 9, 1, 197]) + msg_id.to_bytes(3, "little")
    return header + payload + struct.pack("<H", x25(header[1:] + payload + b"\x00"))


def sample_packets() -> list[bytes]:
    """Packets of varied types, as the daemon would send them (one MAVLink object, seq advancing)."""
    mav = mv.new_mav(1, 197)
    msgs = [
        mv.build_heartbeat_companion(),
        mv.build_raw_imu(1_000_000, [0.01, -0.02, 0.03], [0.1, 0.2, -9.8], [20.0, 3.0, 40.0], 35.0),
        *tunnel_messages_for_serial(bytes(range(1, 200)) + b"\x00\x00\x00"),
        tunnel_message_for_sfm3000(bytes([0x7D, 0x00, 0x7B])),
        mv.build_scaled_pressure(1000, 101325.0, 21.5),
        mv.build_statustext(6, "quadlocd started"),
        mv.build_attitude(1000, 0.1, -0.2, 3.0, [0.01, 0.02, 0.03]),
    ]
    flat = [m for item in msgs for m in (item if isinstance(item, list) else [item])]
    out = []
    for m in flat:
        out.append(m.pack(mav))
        mav.seq = (mav.seq + 1) % 256
    return out


def write_file(path: Path, records: list[tuple[int, bytes]]) -> bytes:
    with TlogWriter(path) as w:
        for t, p in records:
            w.write_packet(t, p)
    return path.read_bytes()


def clean_records(n_repeat: int = 3) -> list[tuple[int, bytes]]:
    packets = sample_packets() * n_repeat
    return [(T0 + 10_000 * i + (i % 4), p) for i, p in enumerate(packets)]


def read_all(path: Path, chunk_size: int = 1 << 16) -> tuple[list[TlogRecord], TlogReader]:
    reader = TlogReader(path, chunk_size=chunk_size)
    return list(reader), reader


def test_reference_crc_check_value() -> None:
    assert x25(b"123456789") == 0x6F91  # CRC-16/MCRF4XX catalogue check value
    assert mavlink2.MAVLink_heartbeat_message.crc_extra == HEARTBEAT_CRC_EXTRA


# ------------------------------------------------------------------------------------------
# Writer


def test_writer_record_layout_and_low_bits_cleared() -> None:
    buf = io.BytesIO()
    pkt = v1_heartbeat(7, 1, 1)
    w = TlogWriter(buf)
    w.write_packet(T0 + 2, pkt)  # ...003: low 2 bits cleared -> ...000
    w.close()
    data = buf.getvalue()
    assert data == struct.pack(">Q", T0 + 2 - 3) + pkt
    assert not buf.closed  # a file we were given stays open


def test_writer_rejects_time_going_backwards_and_non_packets(tmp_path: Path) -> None:
    with TlogWriter(tmp_path / "a.tlog") as w:
        pkt = v1_heartbeat(0, 1, 1)
        w.write_packet(T0, pkt)
        w.write_packet(T0, pkt)  # equal times are fine
        with pytest.raises(ValueError, match="earlier"):
            w.write_packet(T0 - 1, pkt)
        with pytest.raises(ValueError, match="complete MAVLink packet"):
            w.write_packet(T0 + 1, pkt[:-1])
        with pytest.raises(ValueError, match="complete MAVLink packet"):
            w.write_packet(T0 + 1, b"\x00" + pkt)
        with pytest.raises(ValueError, match="range"):
            w.write_packet(-1, pkt)


def test_write_message_uses_senders_ids_and_advances_seq() -> None:
    mav = mv.new_mav(42, 197)
    mav.seq = 255
    w = TlogWriter(io.BytesIO())
    p1 = w.write_message(T0, mv.build_heartbeat_companion(), mav)
    p2 = w.write_message(T0 + 1, mv.build_heartbeat_companion(), mav)
    # MAVLink 2 header: FD len incompat compat seq sysid compid msgid[3]
    assert p1[0] == 0xFD and (p1[4], p1[5], p1[6]) == (255, 42, 197)
    assert p2[4] == 0 and mav.seq == 1


def test_pymavlink_reads_our_file(tmp_path: Path) -> None:
    """Plain pymavlink gives back every message, in order, with our timestamps within 4 µs."""
    signer = mv.new_mav(1, 197)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signer.signing.timestamp = 123_456
    signed = mv.build_timesync(0, 987_654_321).pack(signer)
    records = clean_records(2)
    records.insert(3, (records[2][0], v1_heartbeat(9, 1, 1)))  # a v1 packet mid-file
    records.insert(5, (records[4][0] + 1, signed))
    path = tmp_path / "ours.tlog"
    write_file(path, records)

    conn = mavutil.mavlink_connection(str(path))
    got = []
    while (m := conn.recv_msg()) is not None:
        got.append(m)
    conn.close()
    assert [bytes(m.get_msgbuf()) for m in got] == [p for _, p in records]
    for (t, _), m in zip(records, got, strict=True):
        assert abs(m._timestamp * 1e6 - t) <= 4.0
    tunnels = [tun for m in got if (tun := untunnel(m)) is not None]
    assert len(tunnels) == sum(m.get_type() == "TUNNEL" for m in got)
    expected = bytes(range(1, 200)) + b"\x00\x00\x00"
    serial = b"".join(data for ptype, data in tunnels if ptype == PAYLOAD_MARVELMIND)
    assert serial == expected * 2  # trailing zeros survive MAVLink 2 truncation
    assert [data for ptype, data in tunnels if ptype == PAYLOAD_SFM3000] == [b"\x7d\x00\x7b"] * 2


# ------------------------------------------------------------------------------------------
# Reader on the real fixture


@pytest.fixture(scope="module")
def fixture_records() -> tuple[list[TlogRecord], TlogReader]:
    return read_all(FIXTURE)


def test_fixture_matches_pymavlink(fixture_records: tuple[list[TlogRecord], TlogReader]) -> None:
    ours, reader = fixture_records
    conn = mavutil.mavlink_connection(str(FIXTURE))
    theirs = []
    while (m := conn.recv_msg()) is not None:
        theirs.append(m)
    conn.close()
    good = [m for m in theirs if m.get_type() != "BAD_DATA"]
    assert Counter(r.msg.get_type() for r in ours if r.msg is not None) == Counter(m.get_type() for m in good)
    assert all(r.msg is not None for r in ours)  # the fixture holds no unknown ids
    theirs_seq = [(m.get_type(), bytes(m.get_msgbuf())) for m in good]
    assert [(r.msg.get_type(), r.packet) for r in ours if r.msg is not None] == theirs_seq
    assert all(abs(r.t_usec * 1e-6 - m._timestamp) < 1e-6 for r, m in zip(ours, good, strict=True))
    # pymavlink reports the 4 packets whose CRC does not match this dialect as BAD_DATA
    assert reader.stats.bad_crc == sum(m.get_type() == "BAD_DATA" for m in theirs) == 4
    assert reader.stats.records == len(good) and reader.stats.truncated == 0
    size = FIXTURE.stat().st_size
    assert sum(8 + len(r.packet) for r in ours) + reader.stats.skipped_bytes == size


def test_fixture_physics(fixture_records: tuple[list[TlogRecord], TlogReader]) -> None:
    """RAW_IMU and SCALED_PRESSURE of a vehicle floating at the surface convert to plausible SI values."""
    ours, _ = fixture_records
    f, w, m, p = [], [], [], []
    for r in ours:
        if r.msg is None:
            continue
        if r.msg.get_type() == "RAW_IMU":
            imu, mag = mv.raw_imu_to_events(r.msg, r.t_usec * 1e-6)
            assert mag is not None and imu.temperature_c is not None and 20.0 < imu.temperature_c < 45.0
            f.append(imu.f_b)
            w.append(imu.omega_b)
            m.append(mag.m_b)
        elif r.msg.get_type() == "SCALED_PRESSURE":
            baro = mv.scaled_pressure_to_event(r.msg, r.t_usec * 1e-6)
            assert baro is not None
            p.append(baro.pressure_pa)
    f_b, omega, m_b = np.array(f), np.array(w), np.array(m)
    still = np.linalg.norm(omega, axis=1) < 0.02  # rad/s; the data show ~120 such samples
    assert still.sum() > 50
    f_norm = np.linalg.norm(f_b[still], axis=1)
    assert abs(np.median(f_norm) - G0) < 0.1
    assert np.all(np.abs(f_norm - G0) < 0.5)
    assert np.median(f_b[:, 2]) < -9.5  # FRD: at rest the specific force points up, -z
    assert np.all((np.linalg.norm(m_b, axis=1) > 25.0) & (np.linalg.norm(m_b, axis=1) < 65.0))  # µT
    assert len(p) > 100 and all(9.5e4 < x < 1.05e5 for x in p)


# ------------------------------------------------------------------------------------------
# Reader robustness


def test_clean_file_round_trip(tmp_path: Path) -> None:
    records = clean_records()
    path = tmp_path / "c.tlog"
    write_file(path, records)
    got, reader = read_all(path)
    assert [(r.t_usec, r.packet) for r in got] == [(t & ~3, p) for t, p in records]
    assert all(r.msg is not None for r in got)
    assert reader.stats.records == len(records)
    assert (reader.stats.bad_crc, reader.stats.skipped_bytes, reader.stats.truncated) == (0, 0, 0)


def _concat(records: list[tuple[int, bytes]]) -> list[bytes]:
    return [struct.pack(">Q", t & ~3) + p for t, p in records]


@pytest.mark.parametrize("where", [0, 4, "end"])
def test_garbage_is_skipped(tmp_path: Path, where: int | str) -> None:
    records = clean_records()
    chunks = _concat(records)
    garbage = random.Random(1).randbytes(777)
    k = len(chunks) if where == "end" else int(where)
    chunks.insert(k, garbage)
    path = tmp_path / "g.tlog"
    path.write_bytes(b"".join(chunks))
    for chunk_size in (1, 1 << 16):
        got, reader = read_all(path, chunk_size)
        assert [r.packet for r in got] == [p for _, p in records]
        assert reader.stats.skipped_bytes == len(garbage)
        assert (reader.stats.bad_crc, reader.stats.truncated) == (0, 0)


def test_flipped_byte_is_a_bad_crc(tmp_path: Path) -> None:
    records = clean_records()
    chunks = _concat(records)
    k = 2
    bad = bytearray(chunks[k])
    bad[8 + 10 + 3] ^= 0x40  # a payload byte of a MAVLink 2 packet
    chunks[k] = bytes(bad)
    path = tmp_path / "f.tlog"
    path.write_bytes(b"".join(chunks))
    got, reader = read_all(path)
    assert [r.packet for r in got] == [p for i, (_, p) in enumerate(records) if i != k]
    assert reader.stats.bad_crc == 1
    assert reader.stats.skipped_bytes == len(bad)


@pytest.mark.parametrize("cut", [1, 5, 20])
def test_truncated_last_record(tmp_path: Path, cut: int) -> None:
    records = clean_records(1)
    data = b"".join(_concat(records))
    path = tmp_path / "t.tlog"
    last = 8 + len(records[-1][1])
    path.write_bytes(data[: len(data) - last + cut])  # keep `cut` bytes of the last record
    got, reader = read_all(path)
    assert [r.packet for r in got] == [p for _, p in records[:-1]]
    assert reader.stats.truncated == 1
    assert (reader.stats.skipped_bytes, reader.stats.bad_crc) == (0, 0)


def test_v1_signed_and_unknown_packets(tmp_path: Path) -> None:
    signer = mv.new_mav(3, 1)
    signer.signing.secret_key = b"k" * 32
    signer.signing.sign_outgoing = True
    signer.signing.link_id = 2
    signer.signing.timestamp = 5_000
    signed = mv.build_system_time(T0, 42).pack(signer)
    assert signed[2] & 0x01 and len(signed) == 10 + signed[1] + 2 + 13
    unknown_id = 0x0F0F0F
    assert unknown_id not in mavlink2.mavlink_map
    unknown = v2_unknown(unknown_id, b"\x01\x02\x03\x04")
    v1 = v1_heartbeat(200, 7, 8)
    records = clean_records(1)
    records[2:2] = [(records[1][0], v1), (records[1][0] + 1, signed), (records[1][0] + 2, unknown)]
    path = tmp_path / "v.tlog"
    write_file(path, records)
    got, reader = read_all(path)
    assert [r.packet for r in got] == [p for _, p in records]
    hb, st_, unk = got[2], got[3], got[4]
    assert hb.msg is not None and st_.msg is not None
    assert hb.msg.get_type() == "HEARTBEAT" and hb.packet[0] == 0xFE
    assert (hb.msg.custom_mode, hb.msg.type, hb.msg.autopilot, hb.msg.base_mode) == (5, 2, 3, 0x81)
    assert (hb.msg.get_seq(), hb.msg.get_srcSystem(), hb.msg.get_srcComponent()) == (200, 7, 8)
    assert st_.msg.get_type() == "SYSTEM_TIME" and (st_.msg.time_unix_usec, st_.msg.time_boot_ms) == (T0, 42)
    assert unk.msg is None
    assert reader.stats.unknown_ids == 1 and reader.stats.records == len(records)
    assert (reader.stats.bad_crc, reader.stats.skipped_bytes) == (0, 0)


def test_unknown_id_followed_by_garbage_is_not_trusted(tmp_path: Path) -> None:
    """An unknown id cannot be CRC-checked: it is kept only where the next record starts plausibly."""
    records = clean_records(1)
    chunks = _concat(records)
    unknown = struct.pack(">Q", records[0][0]) + v2_unknown(0x0F0F0F, b"\x05" * 6)
    garbage = b"\x00" * 30
    chunks[1:1] = [unknown, garbage]
    path = tmp_path / "u.tlog"
    path.write_bytes(b"".join(chunks))
    got, reader = read_all(path)
    assert [r.packet for r in got] == [p for _, p in records]
    assert reader.stats.unknown_ids == 0
    assert reader.stats.skipped_bytes == len(unknown) + len(garbage)


def test_unknown_id_whose_length_covers_a_record_is_not_trusted(tmp_path: Path) -> None:
    """An unknown id whose length byte claims the next record too (a record does start where it says it
    ends) is skipped up to that record rather than kept with it inside."""
    records = clean_records(1)
    chunks = _concat(records)
    unknown = bytearray(struct.pack(">Q", records[0][0]) + v2_unknown(0x0F0F0F, b"\x05" * 6))
    unknown[8 + 1] += len(chunks[1])  # the length byte (6 + 49 bytes: still one byte)
    chunks[1:1] = [bytes(unknown)]
    path = tmp_path / "u.tlog"
    path.write_bytes(b"".join(chunks))
    for chunk_size in (1, 1 << 16):
        got, reader = read_all(path, chunk_size)
        assert [r.packet for r in got] == [p for _, p in records]
        assert (reader.stats.unknown_ids, reader.stats.bad_crc) == (0, 0)
        assert reader.stats.skipped_bytes == len(unknown)


def test_input_errors(tmp_path: Path) -> None:
    missing = tmp_path / "missing.tlog"
    with pytest.raises(InputError, match=r"missing\.tlog"):
        TlogReader(missing)
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="no valid tlog record"):
        list(read_tlog(empty))
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(random.Random(2).randbytes(5000))
    with pytest.raises(InputError, match=r"junk\.tlog"):
        list(read_tlog(junk))
    no_time = tmp_path / "raw.tlog"  # MAVLink packets without the 8-byte timestamps
    no_time.write_bytes(b"".join(sample_packets()))
    with pytest.raises(InputError, match="no valid tlog record"):
        list(read_tlog(no_time))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    inserts=st.lists(st.tuples(st.integers(0, 30), st.binary(min_size=1, max_size=300)), max_size=4),
    flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 7)), max_size=3),
    cut=st.integers(0, 400),
    chunk_size=st.sampled_from([1, 700, 4096]),
)
# found by hypothesis in session 6: a byte of junk before the last record and zeros after it lost that record
@example(inserts=[(15, b"\x00"), (16, b"\x00" * 11)], flips=[], cut=0, chunk_size=1)
def test_damage_never_raises_undocumented(
    tmp_path_factory: pytest.TempPathFactory,
    inserts: list[tuple[int, bytes]],
    flips: list[tuple[int, int]],
    cut: int,
    chunk_size: int,
) -> None:
    records = clean_records(2)
    chunks = _concat(records)
    for k, junk in sorted(inserts, reverse=True):
        chunks.insert(min(k, len(chunks)), junk)
    inner = sum(len(j) for k, j in inserts if k < len(records))
    tail = sum(len(j) for k, j in inserts if k >= len(records))
    data = bytearray(b"".join(chunks))
    for where, bit in flips:
        data[where % len(data)] ^= 1 << bit
    data = data[: len(data) - cut]
    path = tmp_path_factory.mktemp("h") / "h.tlog"
    path.write_bytes(data)
    reader = TlogReader(path, chunk_size=chunk_size)
    try:
        got = list(reader)
    except InputError:
        return
    originals = {p for _, p in records}
    # a CRC-checked record is always one that was written (an unknown id cannot be checked)
    assert all(r.packet in originals for r in got if r.msg is not None)
    s = reader.stats
    assert s.records == len(got) and s.truncated in (0, 1)
    assert sum(8 + len(r.packet) for r in got) + s.skipped_bytes <= len(data)
    if cut == 0 and not flips:  # garbage only between records: every record comes back
        assert [r.packet for r in got] == [p for _, p in records]
        # junk after the last record is skipped, or, where it can be the start of a record,
        # reported as a truncated record
        assert s.skipped_bytes + (tail if s.truncated else 0) == inner + tail
        assert s.bad_crc == 0 and (s.truncated == 0 or tail > 0)


def test_buffer_stays_bounded() -> None:
    chunk = 4096
    reader = TlogReader(FIXTURE, chunk_size=chunk)
    peak = 0
    for _ in reader:
        peak = max(peak, len(reader._buf))  # the reader's whole read buffer
    assert reader.stats.records > 30_000
    assert peak <= 2 * chunk + 1024  # vs a 1.5 MB file


# ------------------------------------------------------------------------------------------
# TUNNEL wrapping


def test_tunnel_wire_bytes_by_hand() -> None:
    """TUNNEL packed by pymavlink equals the packet built from the MAVLink 2 layout by hand."""
    mav = mv.new_mav(1, 197)
    data = bytes([1, 2, 3, 0, 0])
    (msg,) = tunnel_messages_for_serial(data)
    packet = msg.pack(mav)
    # wire field order: payload_type u16, target_system, target_component, payload_length, payload[128]
    payload = struct.pack("<HBBB", 0xA001, 0, 0, 5) + bytes([1, 2, 3])  # trailing zeros truncated
    header = bytes([0xFD, len(payload), 0, 0, 0, 1, 197]) + (385).to_bytes(3, "little")
    crc_extra = mavlink2.MAVLink_tunnel_message.crc_extra
    expected = header + payload + struct.pack("<H", x25(header[1:] + payload + bytes([crc_extra])))
    assert packet == expected
    (parsed,) = mv.new_mav(0, 0).parse_buffer(packet)
    assert untunnel(parsed) == (PAYLOAD_MARVELMIND, data)


def test_tunnel_splitting() -> None:
    data = bytes(random.Random(3).randbytes(300))
    msgs = tunnel_messages_for_serial(data)
    assert [m.payload_length for m in msgs] == [128, 128, 44]
    assert all((m.target_system, m.target_component, m.payload_type) == (0, 0, 0xA001) for m in msgs)
    assert all(len(m.payload) == 128 for m in msgs)
    assert list(msgs[2].payload[44:]) == [0] * 84
    assert b"".join(bytes(m.payload[: m.payload_length]) for m in msgs) == data
    assert tunnel_messages_for_serial(b"") == []


def test_sfm3000_and_untunnel_edges() -> None:
    msg = tunnel_message_for_sfm3000(b"\x7d\x00\x7b")
    assert (msg.payload_type, msg.payload_length) == (0xA002, 3)
    with pytest.raises(ValueError):
        tunnel_message_for_sfm3000(b"\x7d\x00")
    assert untunnel(mv.build_heartbeat_companion()) is None
    bad = mavlink2.MAVLink_tunnel_message(0, 0, 0xA001, 200, [0] * 128)
    with pytest.raises(DecodeError):
        untunnel(bad)


@settings(max_examples=60, deadline=None)
@given(data=st.binary(min_size=1, max_size=128), zeros=st.integers(0, 5), sfm=st.booleans())
def test_tunnel_round_trip(data: bytes, zeros: int, sfm: bool) -> None:
    data = (data + b"\x00" * zeros)[:128]
    if sfm:
        data = (data + b"\x00\x00\x00")[:3]
        msg = tunnel_message_for_sfm3000(data)
    else:
        (msg,) = tunnel_messages_for_serial(data)
    (parsed,) = mv.new_mav(0, 0).parse_buffer(msg.pack(mv.new_mav(1, 197)))
    assert untunnel(parsed) == (PAYLOAD_SFM3000 if sfm else PAYLOAD_MARVELMIND, data)
