"""parse_unsigned: template-decoded messages equal pymavlink's, and whatever it does not take goes to pymavlink."""

from __future__ import annotations

from typing import Any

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
