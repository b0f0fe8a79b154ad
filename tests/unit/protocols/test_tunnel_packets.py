"""The daemon's fast TUNNEL packer is byte for byte pymavlink's packing."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from quadlocd.protocols.mavlink import new_mav
from quadlocd.protocols.mavlink_wire import (
    PAYLOAD_MARVELMIND,
    PAYLOAD_SFM3000,
    tunnel_message_for_sfm3000,
    tunnel_messages_for_serial,
    tunnel_packets,
    untunnel_packet,
)


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=1, max_size=400), seq=st.integers(0, 255), sysid=st.integers(1, 255),
       compid=st.integers(1, 255))
def test_same_bytes_as_pymavlink(data: bytes, seq: int, sysid: int, compid: int) -> None:
    mav = new_mav(sysid, compid)
    mav.seq = seq
    reference = []
    for m in tunnel_messages_for_serial(data):
        reference.append(bytes(m.pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    packets = tunnel_packets(seq, sysid, compid, PAYLOAD_MARVELMIND, data)
    assert packets == reference
    assert b"".join(untunnel_packet(p)[1] for p in packets) == data  # type: ignore[index]


def test_sfm3000_read_and_zero_bytes() -> None:
    mav = new_mav(1, 197)
    for read in (b"\x7d\x00\x00", b"\x00\x00\x00", b"\xff\xff\xff"):
        expected = bytes(tunnel_message_for_sfm3000(read).pack(mav))
        assert tunnel_packets(mav.seq, 1, 197, PAYLOAD_SFM3000, read) == [expected]
        mav.seq += 1
