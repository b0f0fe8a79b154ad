"""RecordingDecoder's per-message rules (duplicate readings, the preferred IMU type), its packet path
against its message path, and the CSV row."""

from __future__ import annotations

import dataclasses
import io
import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.core.events import BaroEvent, ImuEvent
from quadlocd.core.outputs import Mode, NavSolution
from quadlocd.pipeline.decode import PACKET_IDS, DecoderSettings, RecordingDecoder
from quadlocd.pipeline.sinks import ESTIMATE_COLUMNS, EstimateCsvWriter
from quadlocd.protocols.mavlink_wire import packet_header
from quadlocd.protocols.tlog import TlogReader

FIXTURE = Path(__file__).parents[2] / "data" / "ardusub-small.tlog"


def _pressure(t_ms: int, hpa: float) -> object:
    return mavlink2.MAVLink_scaled_pressure_message(t_ms, hpa, 0.0, 2000)


def test_repeated_pressure_is_a_duplicate_and_non_finite_pressure_a_decode_error() -> None:
    dec = RecordingDecoder(DecoderSettings())
    readings = [1000.0, 1000.0, 1000.5, math.nan, 1000.5, 1000.0, -1.0, 1000.0]
    events = []
    for k, hpa in enumerate(readings):
        events += dec.feed(1.7e9 + 0.01 * k, _pressure(10 * k, hpa))
    assert [e.pressure_pa for e in events if isinstance(e, BaroEvent)] == [100000.0, 100050.0, 100000.0]
    assert dec.counters.duplicates["baro"] == 3  # the repeats, also right after a bad reading
    assert dec.counters.decode_errors["baro"] == 2  # NaN and a negative pressure
    assert dec.counters.events["baro"] == 3


def _scaled_imu(t_ms: int) -> Any:
    return mavlink2.MAVLink_scaled_imu_message(t_ms, 0, 0, -1000, 1, 2, 3, 0, 0, 0)


def _raw_imu(t_us: int) -> Any:
    return mavlink2.MAVLink_raw_imu_message(t_us, 0, 0, -1000, 1, 2, 3, 0, 0, 0)


def test_the_most_preferred_imu_type_seen_is_followed() -> None:
    dec = RecordingDecoder(DecoderSettings())
    kinds = []
    for k in range(6):
        t = 1.7e9 + 0.01 * k
        msgs = [_scaled_imu(10 * k)] + ([_raw_imu(10_000 * k)] if k >= 2 else [])
        for msg in msgs:
            if any(isinstance(e, ImuEvent) for e in dec.feed(t, msg)):
                kinds.append(msg.get_type())
    # SCALED_IMU until the first RAW_IMU (preferred) arrives; SCALED_IMU is ignored after that.
    assert kinds == ["SCALED_IMU"] * 3 + ["RAW_IMU"] * 4


def test_csv_row_values_and_nan_for_a_negative_variance() -> None:
    P = np.diag([0.01, 0.04, 0.09, 1e-4, 4e-4, 9e-4, 0.0, 0.0, 0.0025, 0, 0, 0, 0, 0, 0])
    sol = NavSolution(t=1234.5, p_n=np.array([1.0, -2.0, 3.0]), v_n=np.array([0.1, 0.2, -0.3]),
                      q_nb=np.array([1.0, 0.0, 0.0, 0.0]), euler=(0.1, -0.2, 3.0), P=P, mode=Mode.AIDED,
                      since_position_s=math.inf, reset_counter=2)
    out = io.StringIO()
    writer = EstimateCsvWriter(out)
    writer.write(sol, True)
    P2 = P.copy()
    P2[1, 1] = -1.0
    writer.write(NavSolution(1234.6, sol.p_n, sol.v_n, sol.q_nb, sol.euler, P2, Mode.DEAD_RECKONING, 0.25, 2), False)
    header, row, row2 = out.getvalue().splitlines()
    assert header == ESTIMATE_COLUMNS
    assert row == ("1234.500000,1.00000,-2.00000,3.00000,0.10000,0.20000,-0.30000,0.100000,-0.200000,3.000000,"
                   "0.10000,0.20000,0.30000,1,0.01000,0.02000,0.03000,0.050000,aided,-1.000,2")
    assert row2.split(",")[11] == "nan" and row2.split(",")[18:] == ["dead_reckoning", "0.250", "2"]
    assert writer.rows == 2


def _plain(v: object) -> object:
    if isinstance(v, np.ndarray):
        return v.tolist()
    return {k: _plain(x) for k, x in v.items()} if isinstance(v, dict) else v


def _fields(ev: object) -> tuple[str, list[object]]:
    values = [getattr(ev, f.name) for f in dataclasses.fields(ev)]  # type: ignore[arg-type]
    return type(ev).__name__, [_plain(v) for v in values]


def _both_ways(records: list[tuple[float, bytes]]) -> tuple[RecordingDecoder, RecordingDecoder]:
    """The same packets through ``feed`` (pymavlink messages) and ``feed_packet`` (bytes): same events."""
    by_msg, by_packet = RecordingDecoder(DecoderSettings()), RecordingDecoder(DecoderSettings())
    mav = mavlink2.MAVLink(None)
    for t, packet in records:
        msg = mav.decode(bytearray(packet))
        expected = by_msg.feed(t, msg)
        got = by_packet.feed_packet(t, packet)
        if packet_header(packet)[0] in PACKET_IDS:
            assert got is not None and [_fields(e) for e in got] == [_fields(e) for e in expected], msg
        else:
            assert got is None and expected == []
    assert by_packet.counters == by_msg.counters
    assert by_packet.session.clock.offset_s == by_msg.session.clock.offset_s
    assert by_packet.session.counters == by_msg.session.counters
    return by_msg, by_packet


def test_packets_decode_to_the_events_of_their_messages() -> None:
    fc, own = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1), mavlink2.MAVLink(None, srcSystem=1, srcComponent=197)
    records = []
    for k in range(30):
        t = 1.7e9 + 0.02 * k
        msgs = [(fc, mavlink2.MAVLink_raw_imu_message(20_000 * k, 1, -2, -1000 + k, 3, 4, 5, 100, 0, -400 + k % 3)),
                (fc, _pressure(20 * k, 1000.0 + 0.1 * (k // 3))),
                (fc, mavlink2.MAVLink_attitude_message(20 * k, 0.1, -0.2, 3.0, 0.01, 0.02, 0.03)),
                (own, mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))]
        if k % 5 == 0:
            msgs += [(own, mavlink2.MAVLink_timesync_message(0, 1_000_000 * k)),
                     (fc, mavlink2.MAVLink_timesync_message(20_000_000 * k + 1000, 1_000_000 * k)),
                     (fc, mavlink2.MAVLink_system_time_message(1_700_000_000_000_000 + 20_000 * k, 20 * k))]
        records += [(t, bytes(m.pack(mav))) for mav, m in msgs]
    by_msg, _ = _both_ways(records)
    assert by_msg.counters.events["imu"] == 30 and by_msg.counters.events["baro"] == 10
    assert by_msg.session.clock.quality.source == "timesync"


def test_the_fixture_decodes_alike_from_messages_and_from_packets() -> None:
    by_msg, _ = _both_ways([(r.t_usec * 1e-6, r.packet) for r in TlogReader(FIXTURE)])
    assert by_msg.counters.events["imu"] > 100 and by_msg.counters.events["baro"] > 10


def _hedge_frames() -> list[bytes]:
    from quadlocd.protocols import marvelmind as mm

    pos = mm.encode_hedge_position_mm(1000, 1500, -2500, 1800, 0x02, 9)
    beacons = mm.encode_beacon_positions_mm([(1, 0, 0, 4000), (2, 20000, 0, 4000), (3, 0, 20000, 4000)])
    ranges = mm.encode_raw_distances(9, [(1, 5000), (2, 6000), (3, 7000)], 1000)
    return [pos, ranges, beacons, pos, ranges, pos]


def test_hedge_fixes_are_counted_but_not_decoded_once_the_beacons_are_known_unless_used() -> None:
    from quadlocd.core.events import BeaconPositionsEvent, HedgePositionEvent, RangesEvent
    from quadlocd.protocols.mavlink_wire import PAYLOAD_MARVELMIND

    kinds = {}
    for used in (True, False):
        dec = RecordingDecoder(DecoderSettings(hedge_positions=used))
        events = [e for k, frame in enumerate(_hedge_frames())  # one read per frame, as a port delivers them
                  for e in dec.feed_device(100.0 + 0.01 * k, PAYLOAD_MARVELMIND, frame)]
        kinds[used] = [type(e) for e in events]
        assert dec.marvelmind.stats.frames == 6  # every frame checked and counted either way
        assert dec.decode_errors()["marvelmind"] == 0
    assert kinds[True] == [HedgePositionEvent, RangesEvent, BeaconPositionsEvent,
                           HedgePositionEvent, RangesEvent, HedgePositionEvent]
    # Not used: the fix before the beacon map still goes to the estimator (it aligns on it); from the
    # read after the map on, fixes are not decoded into events.
    assert kinds[False] == [HedgePositionEvent, RangesEvent, BeaconPositionsEvent, RangesEvent]


def test_device_reads_from_packets_decode_as_their_pymavlink_messages() -> None:
    """Marvelmind and SFM3000 TUNNEL packets: reads that end in zero bytes (which MAVLink 2 drops from the
    packet), an empty one, one of 128 bytes, payload_length beyond 128, another sender, an unknown payload
    type; the packet path must give the events and counters pymavlink's messages give."""
    from quadlocd.protocols import marvelmind as mm
    from quadlocd.protocols.mavlink_wire import PAYLOAD_MARVELMIND, PAYLOAD_SFM3000

    own = mavlink2.MAVLink(None, srcSystem=1, srcComponent=197)
    other = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)

    def tunnel(mav: Any, kind: int, data: bytes, length: int | None = None) -> bytes:
        msg = mavlink2.MAVLink_tunnel_message(0, 0, kind, len(data) if length is None else length,
                                              list(data) + [0] * (128 - len(data)))
        return bytes(msg.pack(mav))

    frames = [mm.encode_beacon_positions_mm([(1, 0, 0, 0), (2, 20000, 0, 4000), (3, 0, 20000, 0)])]
    for k in range(20):  # zero coordinates and slots: many frames and cuts end in zero bytes
        frames += [mm.encode_raw_distances(9, [(1, 5000 + k), (2, 0), (3, 7000)][: 1 + k % 3], 256 * k),
                   mm.encode_hedge_position_mm(256 * k, 0, 0, 1000 * (k % 2), 0x02, 9)]
    stream = b"".join(frames)
    cuts = [0]
    while cuts[-1] < len(stream):
        # Cut after a zero byte where there is one within a few bytes, else after 1..37 bytes.
        nxt = cuts[-1] + 1 + (7 * len(cuts)) % 37
        zero = stream.find(b"\0", cuts[-1], nxt)
        cuts.append(min(len(stream), zero + 1 if zero >= 0 else nxt))
    reads = [stream[a:b] for a, b in itertools.pairwise(cuts)]
    assert sum(r.endswith(b"\0") for r in reads) > 20
    packets = [tunnel(own, PAYLOAD_MARVELMIND, r) for r in reads]
    assert any(len(p) < 12 + 5 + len(r) for p, r in zip(packets, reads, strict=True))  # trailing zeros dropped
    packets[1:1] = [tunnel(own, PAYLOAD_MARVELMIND, b""), tunnel(own, PAYLOAD_MARVELMIND, stream[:128]),
                    tunnel(own, PAYLOAD_MARVELMIND, stream[:20], length=200),
                    tunnel(other, PAYLOAD_MARVELMIND, reads[0]),
                    tunnel(own, 0xA003, reads[0]), tunnel(own, PAYLOAD_SFM3000, bytes([0x7D, 0x00, 0x7B])),
                    tunnel(own, PAYLOAD_SFM3000, bytes([0x80, 0x00, 0x00])), tunnel(own, PAYLOAD_SFM3000, b"\x80"),
                    tunnel(own, PAYLOAD_SFM3000, b"", length=129)]
    by_msg, by_packet = _both_ways([(100.0 + 0.001 * k, p) for k, p in enumerate(packets)])
    assert list(by_packet.counters.events.items()) == list(by_msg.counters.events.items())  # keys, order, counts
    assert by_packet.decode_errors() == by_msg.decode_errors()
    assert by_packet.counters.decode_errors["tunnel"] == 2
    assert by_packet.marvelmind.stats == by_msg.marvelmind.stats and by_packet.sfm3000.stats == by_msg.sfm3000.stats
    assert by_msg.marvelmind.stats.frames == len(frames) + 2  # the stream, and the beacon frame in the 128 bytes twice


def test_a_device_is_counted_from_its_first_read_even_without_events() -> None:
    """The summary lists a source from its first read on, in the order the sources were first read."""
    from quadlocd.protocols.mavlink_wire import PAYLOAD_MARVELMIND, PAYLOAD_SFM3000, tunnel_packets

    dec = RecordingDecoder(DecoderSettings())
    (half_frame,) = tunnel_packets(0, 1, 197, PAYLOAD_MARVELMIND, b"\xff\x47\x11\x00\x16\x01\x02")
    flow = bytes([0x7D, 0x00, 0x7B])  # 7B: the CRC-8 of 7D 00 (protocols.md section 7: init 0, polynomial 0x31)
    (flow_read,) = tunnel_packets(1, 1, 197, PAYLOAD_SFM3000, flow)
    assert dec.feed_packet(1.0, half_frame) == [] and dec.feed_packet(1.1, flow_read) != []
    assert list(dec.counters.events.items()) == [("marvelmind", 0), ("flow", 1)]
