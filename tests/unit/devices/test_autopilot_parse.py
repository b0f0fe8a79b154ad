"""parse_unsigned: template-decoded messages equal pymavlink's, and whatever it does not take goes to pymavlink."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v10 import ardupilotmega as m1
from pymavlink.dialects.v20 import ardupilotmega as m2

from quadlocd.devices.autopilot import parse_unsigned
from quadlocd.protocols.mavlink import build_raw_imu, build_scaled_pressure, build_statustext, new_mav


def _packets() -> tuple[bytes, bytes, bytes]:
    fc = new_mav(1, 1)
    imu = bytes(build_raw_imu(123_456_789, [0.1, -0.2, 0.3], [0.5, -1.0, -9.8], [20.0, 3.0, -40.0], 31.5).pack(fc))
    baro = bytes(build_scaled_pressure(123_456, 101_325.0, 21.5).pack(fc))
    text = bytes(build_statustext(6, "hello")[0].pack(fc))  # a string field: not a plain type
    return imu, baro, text


def _same(ours: Any, theirs: Any) -> None:
    assert ours.get_type() == theirs.get_type() and ours.get_msgbuf() == theirs.get_msgbuf()
    mine, other = dict(vars(ours)), dict(vars(theirs))
    assert vars(mine.pop("_header")) == vars(other.pop("_header"))
    assert mine == other


def test_plain_packets_decode_as_pymavlink_does_and_the_rest_goes_to_pymavlink() -> None:
    imu, baro, text = _packets()
    datagram = imu + baro + text + imu
    got = parse_unsigned(new_mav(0, 0), datagram)
    truth = new_mav(0, 0).parse_buffer(datagram)
    assert [m.get_type() for m, _ in got] == ["RAW_IMU", "SCALED_PRESSURE", "STATUSTEXT", "RAW_IMU"]
    for (msg, _), expected in zip(got, truth, strict=True):
        _same(msg, expected)
    assert got[0][1] == imu and got[1][1] == baro  # by template: the packet itself
    assert got[2][1] is None and got[3][1] is None  # pymavlink's from the first other packet on
    assert got[0][0].time_usec == 123_456_789 and got[0][0].get_srcSystem() == 1


def test_a_bad_crc_or_a_signed_packet_is_left_to_pymavlink() -> None:
    imu, baro, _ = _packets()
    damaged = bytearray(imu)
    damaged[12] ^= 0x01  # a payload bit: the CRC no longer checks
    mav = new_mav(0, 0)
    got = parse_unsigned(mav, bytes(damaged) + baro)
    assert [m.get_type() for m, _ in got] == ["BAD_DATA", "SCALED_PRESSURE"]
    assert mav.total_receive_errors == 1
    signer = new_mav(1, 1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signed = bytes(build_raw_imu(5, [0, 0, 0], [0, 0, -9.8], [0, 0, 0], None).pack(signer))
    assert signed[2] & m2.MAVLINK_IFLAG_SIGNED
    got = parse_unsigned(new_mav(0, 0), signed)
    assert len(got) == 1 and got[0][1] is None and bytes(got[0][0].get_msgbuf()) == signed  # signature kept


def test_a_packet_cut_short_by_a_serial_read_is_kept_by_pymavlink_until_the_rest_comes() -> None:
    imu, baro, _ = _packets()
    stream = imu + baro + imu
    mav = new_mav(0, 0)
    cut = len(imu) + 7
    first = parse_unsigned(mav, stream[:cut])
    assert [m.get_type() for m, _ in first] == ["RAW_IMU"] and mav.buf_len() == 7
    second = parse_unsigned(mav, stream[cut:])  # the codec holds a start: all of this read goes to it
    assert [m.get_type() for m, _ in second] == ["SCALED_PRESSURE", "RAW_IMU"]
    assert all(packet is None for _, packet in second)
    _same(second[1][0], new_mav(0, 0).parse_buffer(imu)[0])


def _stream_packets(data: st.DataObject) -> bytes:
    """A link's bytes: plain and non-plain MAVLink 2 messages, MAVLink 1, signed packets and junk, maybe damaged."""
    fc, v1 = new_mav(1, 1), m1.MAVLink(None, 1, 1)
    signer = new_mav(1, 1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    ints = st.integers(-3000, 3000)
    makers: list[Callable[[], Any]] = [
        lambda: fc.raw_imu_encode(data.draw(st.integers(0, 2**40)), *data.draw(st.lists(ints, min_size=9, max_size=9)),
                                  0, data.draw(st.sampled_from([0, 25]))).pack(fc),
        lambda: fc.scaled_pressure_encode(data.draw(st.integers(0, 2**31)), data.draw(st.floats(0, 1100)), 0.5,
                                          data.draw(st.sampled_from([0, 2000]))).pack(fc),
        lambda: fc.heartbeat_encode(2, 3, 81, 0, 4).pack(fc),
        lambda: fc.timesync_encode(data.draw(st.integers(0, 2**62)), data.draw(st.integers(0, 2**62))).pack(fc),
        lambda: fc.statustext_encode(6, b"hello").pack(fc),
        lambda: v1.raw_imu_encode(5, 1, 2, 3, 4, 5, 6, 7, 8, 9).pack(v1),
        lambda: signer.raw_imu_encode(9, *range(9), 0, 0).pack(signer),
        lambda: data.draw(st.binary(min_size=1, max_size=8)),
    ]
    stream = bytearray()
    for k in data.draw(st.lists(st.integers(0, len(makers) - 1), min_size=1, max_size=25)):
        stream += bytes(makers[k]())
    for pos in data.draw(st.lists(st.integers(0, len(stream) - 1), max_size=2)):
        stream[pos] ^= 0x10
    return bytes(stream)


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_any_stream_in_any_reads_decodes_exactly_as_pymavlink_alone(data: st.DataObject) -> None:
    """The truth is pymavlink's own parser over the same reads: same messages, fields, ids and order."""
    stream = _stream_packets(data)
    cuts = sorted(set(data.draw(st.lists(st.integers(1, max(1, len(stream) - 1)), max_size=10))))
    reads = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True) if b > a]
    ours_mav, their_mav = new_mav(0, 0), new_mav(0, 0)
    ours: list[Any] = []
    theirs: list[Any] = []
    for chunk in reads:
        got = parse_unsigned(ours_mav, chunk)
        assert all(packet is None or packet == bytes(msg.get_msgbuf()) for msg, packet in got)
        ours += [msg for msg, _ in got]
        theirs += their_mav.parse_buffer(chunk) or []
    assert [m.get_type() for m in ours] == [m.get_type() for m in theirs]
    for mine, other in zip(ours, theirs, strict=True):
        if other.get_type() == "BAD_DATA":
            assert bytes(mine.get_msgbuf()) == bytes(other.get_msgbuf())
        else:
            _same(mine, other)
