"""AutopilotLink.send_many over a real UDP socket: one datagram, consecutive sequence numbers, each packet seen."""

from __future__ import annotations

import asyncio
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as m2

from quadlocd.devices.autopilot import AutopilotLink
from quadlocd.devices.reconnect import LinkState
from quadlocd.protocols.mavlink import build_vision_position_estimate, build_vision_speed_estimate

KEY = bytes(range(32))


def datagrams_until(sock: socket.socket, msg_id: int, timeout: float = 5.0) -> bytes:
    """The first datagram whose first packet is a MAVLink 2 message ``msg_id`` (the link's heartbeats pass)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            data = sock.recv(65535)
        except BlockingIOError:
            time.sleep(0.005)
            continue
        if data[0] == 0xFD and data[7] | data[8] << 8 | data[9] << 16 == msg_id:
            return data
    raise AssertionError("no such datagram")


def run_send_many(signing_key: bytes | None) -> tuple[bytes, list[bytes], list[bytes], int]:
    """(datagram received, packets returned, packets passed to on_sent, 'sent' counter) for VPE + VSE."""
    fc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fc.bind(("127.0.0.1", 0))
    fc.setblocking(False)
    seen: list[bytes] = []

    async def main() -> tuple[bytes, list[bytes], int]:
        link = AutopilotLink(f"udpout:127.0.0.1:{fc.getsockname()[1]}", 0, 1, 197, lambda t, m, r: None,
                             signing_key, on_sent=lambda t, p: seen.append(p))
        task = asyncio.create_task(link.run())
        try:
            while link.health.state is not LinkState.CONNECTED:
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.05)  # past the first heartbeat and TIMESYNC
            seen.clear()
            sent_before = link.health.counters["sent"]
            msgs = [build_vision_position_estimate(1_000_000, [1.0, 2.0, -3.0], 0.1, -0.2, 2.0, None, 7),
                    build_vision_speed_estimate(1_000_000, [0.5, -0.5, 0.25], None, 7)]
            packets = link.send_many(msgs)
            got = await asyncio.to_thread(datagrams_until, fc, m2.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE)
            return got, packets, link.health.counters["sent"] - sent_before
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    try:
        got, packets, sent = asyncio.run(asyncio.wait_for(main(), 10))
    finally:
        fc.close()
    return got, packets, [p for p in seen if p in packets], sent


def test_messages_sent_together_go_in_one_datagram_with_consecutive_sequence_numbers() -> None:
    datagram, packets, seen, sent = run_send_many(None)
    assert datagram == packets[0] + packets[1]  # one write, both packets, in order
    assert seen == packets and sent == 2
    rx = m2.MAVLink(None)
    msgs = rx.parse_buffer(datagram)
    assert [m.get_type() for m in msgs] == ["VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE"]
    assert msgs[1].get_seq() == (msgs[0].get_seq() + 1) % 256  # seq is header byte 4
    assert msgs[0].x == 1.0 and msgs[0].reset_counter == 7 and msgs[1].z == 0.25
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 197 for m in msgs)


def test_with_a_key_each_packet_is_signed_and_verifies() -> None:
    datagram, packets, _, _ = run_send_many(KEY)
    assert all(p[2] & 0x01 for p in packets)  # incompat flag: signed (13-byte signature appended)
    rx = m2.MAVLink(None)
    rx.signing.secret_key = KEY
    rx.signing.allow_unsigned_callback = lambda mav, msg_id: False
    msgs = rx.parse_buffer(datagram)
    assert [m.get_type() for m in msgs] == ["VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE"]
    assert rx.signing.goodsig_count == 2 and rx.signing.reject_count == 0
