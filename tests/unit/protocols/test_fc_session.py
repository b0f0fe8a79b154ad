"""FcSession without an event loop: pymavlink-encoded FC messages and times in, actions and messages out.

The FC's boot clock here reads ``t - OFFSET_S`` at companion time ``t`` (UNIX s); requests take
``LEG_S`` each way. Every FC message is packed by the FC's codec and decoded by ours, as the link
receives it; the replay path's field tuples (:func:`packet_fields`) are fed too.
"""

from __future__ import annotations

from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m2

from quadlocd.protocols.fc_session import (
    ACK_ATTEMPTS,
    ACK_TIMEOUT_S,
    HEARTBEAT_TIMEOUT_S,
    RATE_RETRY_S,
    TIMESYNC_PENDING_S,
    FcHeard,
    FcRebooted,
    FcSession,
    LinkUp,
    RateRefused,
    Send,
)
from quadlocd.protocols.mavlink import (
    build_attitude,
    build_heartbeat_fc,
    build_raw_imu,
    build_timesync,
    new_mav,
)
from quadlocd.protocols.mavlink_wire import packet_fields

T0 = 1_700_000_000.0  # companion UNIX s
OFFSET_S = T0 - 100.0  # the FC booted 100 s before T0
LEG_S = 0.002
RATES = {m2.MAVLINK_MSG_ID_RAW_IMU: 100.0, m2.MAVLINK_MSG_ID_ATTITUDE: 10.0}
RAW_IMU, ATTITUDE = RATES

_fc = new_mav(1, 1)
_ours = new_mav(1, 197)
_reader = new_mav(1, 197)


def from_fc(msg: Any) -> Any:
    """``msg`` as the FC packs it and we decode it."""
    return _reader.decode(bytearray(msg.pack(_fc)))


def sent(msg: Any) -> Any:
    """``msg`` as we pack it (what the link's ``on_sent`` sees, decoded back)."""
    return _reader.decode(bytearray(msg.pack(_ours)))


def fields(msg: Any, mav: Any = _fc) -> Any:
    """``msg`` as replay's packet path reads it: a named tuple of its fields."""
    view = packet_fields(bytes(msg.pack(mav)))
    assert view is not None
    return view


def heartbeat() -> Any:
    return from_fc(build_heartbeat_fc())


def raw_imu(t: float) -> Any:
    """A RAW_IMU the FC stamps at companion time ``t``."""
    return from_fc(build_raw_imu(round((t - OFFSET_S) * 1e6), (0, 0, 0), (0, 0, -9.8), (20, 0, 40), 25.0))


def ack(result: int = m2.MAV_RESULT_ACCEPTED, target: tuple[int, int] = (1, 197), **kw: int) -> Any:
    command = kw.get("command", m2.MAV_CMD_SET_MESSAGE_INTERVAL)
    return from_fc(m2.MAVLink_command_ack_message(command, result, 0, 0, *target))


def interval_requests(msgs: list[Any]) -> list[tuple[int, int]]:
    """(message id, confirmation) of the SET_MESSAGE_INTERVAL commands among ``msgs``."""
    return [
        (int(m.param1), m.confirmation)
        for m in msgs
        if m.get_type() == "COMMAND_LONG" and m.command == m2.MAV_CMD_SET_MESSAGE_INTERVAL
    ]


def timesync_round_trip(s: FcSession, t: float, mono: float | None = None, fc_offset_s: float = OFFSET_S) -> None:
    """One TIMESYNC request of ours sent at ``t`` and the FC's answer ``2 * LEG_S`` later."""
    request = sent(build_timesync(0, round(t * 1e9)))
    s.on_sent(t, request, mono)
    tc1 = round((t + LEG_S - fc_offset_s) * 1e9)
    back = None if mono is None else mono + 2 * LEG_S
    assert s.on_message(t + 2 * LEG_S, from_fc(build_timesync(tc1, request.ts1)), back) == []


# -- TIMESYNC --------------------------------------------------------------------------------


def test_timesync_round_trips_pair_by_ts1_and_give_the_offset() -> None:
    s = FcSession(1, 197)
    for k in range(5):
        timesync_round_trip(s, T0 + k)
    assert s.counters["timesync_samples"] == 5
    q = s.clock.quality
    assert q.source == "timesync" and q.rtt_s == pytest.approx(2 * LEG_S, abs=1e-6)
    assert s.clock.offset_s == pytest.approx(OFFSET_S, abs=1e-6)
    # an answer to nobody's request, and one to a request answered already, change nothing
    s.on_message(T0 + 10, from_fc(build_timesync(123, 456)))
    s.on_message(T0 + 10, from_fc(build_timesync(round((T0 - OFFSET_S) * 1e9), round(T0 * 1e9))))
    assert s.counters["timesync_samples"] == 5


def test_the_round_trip_is_timed_on_mono_and_the_offset_on_t() -> None:
    """A wall-clock step between request and answer moves ``t`` but not ``mono``: the round trip stays 4 ms."""
    s = FcSession(1, 197)
    request = sent(build_timesync(0, round(T0 * 1e9)))
    s.on_sent(T0, request, mono=50.0)
    tc1 = round((T0 + LEG_S - OFFSET_S) * 1e9)
    s.on_message(T0 + 3600.0, from_fc(build_timesync(tc1, request.ts1)), mono=50.0 + 2 * LEG_S)
    assert s.clock.quality.rtt_s == pytest.approx(2 * LEG_S, abs=1e-9)
    assert s.clock.offset_s == pytest.approx(OFFSET_S, abs=1e-6)


def test_the_fcs_own_request_is_answered_with_our_receive_time() -> None:
    s = FcSession(1, 197)
    (action,) = s.on_message(T0 + 0.25, from_fc(build_timesync(0, 777_000)))
    assert isinstance(action, Send) and action.msg.get_type() == "TIMESYNC"
    assert (action.msg.tc1, action.msg.ts1) == (int((T0 + 0.25) * 1e9), 777_000)
    assert s.counters["timesync_samples"] == 0


def test_requests_unanswered_for_too_long_are_forgotten() -> None:
    s = FcSession(1, 197)
    old = sent(build_timesync(0, round(T0 * 1e9)))
    s.on_sent(T0, old)
    s.on_sent(T0 + TIMESYNC_PENDING_S + 0.5, sent(build_timesync(0, round((T0 + TIMESYNC_PENDING_S + 0.5) * 1e9))))
    s.on_message(T0 + 6.0, from_fc(build_timesync(round((T0 - OFFSET_S) * 1e9), old.ts1)))
    assert s.counters["timesync_samples"] == 0 and s.clock.offset_s is None


def test_replay_feeds_field_tuples_alike() -> None:
    """The decoder's packet path hands the session named tuples of the fields: the same round trips."""
    s = FcSession(1, 197)
    for k in range(3):
        t = T0 + k
        request = build_timesync(0, round(t * 1e9))
        s.on_sent(t, fields(request, _ours))
        s.on_message(t + 2 * LEG_S, fields(build_timesync(round((t + LEG_S - OFFSET_S) * 1e9), request.ts1)))
    s.on_message(T0 + 3, fields(build_heartbeat_fc()))
    assert s.counters["timesync_samples"] == 3 and s.counters["fc_heartbeats"] == 1
    assert s.clock.offset_s == pytest.approx(OFFSET_S, abs=1e-6)


# -- the FC clock and reboots ----------------------------------------------------------------


def test_fc_stamped_messages_feed_the_arrival_bound() -> None:
    s = FcSession(1, 197)
    for k, latency in enumerate((0.009, 0.003, 0.006)):
        t = T0 + 0.01 * k
        s.on_message(t + latency, raw_imu(t))
    assert s.clock.quality.source == "arrival"
    assert s.clock.offset_s == pytest.approx(OFFSET_S + 0.003, abs=1e-6)  # the smallest latency, unknown
    assert s.fc_time(T0 + 1.004, 100.999) == pytest.approx(T0 + 0.999 + 0.003, abs=1e-6)


def test_a_boot_clock_far_behind_is_a_reboot_with_a_fresh_clock_and_rates_again() -> None:
    s = FcSession(1, 197, rates_hz=RATES)
    s.on_message(T0, heartbeat())
    s.poll(T0)  # the first request (RAW_IMU) out
    timesync_round_trip(s, T0)
    for k in range(1, 4):
        s.on_message(T0 + 0.01 * k + 0.001, raw_imu(T0 + 0.01 * k))
    s.on_message(T0 + 0.5, from_fc(build_attitude(99_330, 0, 0, 0, (0, 0, 0))))  # boot clock 99.33 s
    assert s.counters["fc_reboots"] == 0  # 0.7 s behind the last RAW_IMU: not a reboot
    pending = sent(build_timesync(0, round((T0 + 0.9) * 1e9)))
    s.on_sent(T0 + 0.9, pending)

    # the FC reboots at T0 + 1: its boot clock restarts at 0
    t_boot = T0 + 1.0
    actions = s.on_message(
        t_boot + 0.2 + 0.001, from_fc(build_raw_imu(200_000, (0, 0, 0), (0, 0, -9.8), (0, 0, 0), None))
    )
    assert actions == [FcRebooted("boot clock went back from 99.330 s to 0.200 s")]
    assert s.counters["fc_reboots"] == 1
    # the clock is the new boot's alone: the old TIMESYNC samples and bound are gone
    q = s.clock.quality
    assert q.source == "arrival" and s.clock.offset_s == pytest.approx(t_boot + 0.001, abs=1e-6)
    assert s.fc_time(t_boot + 0.3 + 0.001, 0.3) == pytest.approx(t_boot + 0.3 + 0.001, abs=1e-6)
    # a pre-reboot request is no longer paired: its answer would be on the old boot clock
    s.on_message(t_boot + 0.35, from_fc(build_timesync(round(99.9e9), pending.ts1)))
    assert s.counters["timesync_samples"] == 1
    # the rates are asked again from the first one
    assert interval_requests(s.poll(t_boot + 0.35)) == [(RAW_IMU, 0)]
    assert s.rate_results == dict.fromkeys(RATES)


def test_a_timesync_answer_far_behind_is_a_reboot_and_starts_the_new_clock() -> None:
    """With no stream running, the FC's answer is the only sign of a quick reboot."""
    s = FcSession(1, 197)
    timesync_round_trip(s, T0)
    t_boot = T0 + 2.0  # boot clock 0 here
    request = sent(build_timesync(0, round((t_boot + 0.5) * 1e9)))
    s.on_sent(t_boot + 0.5, request)
    tc1 = round((0.5 + LEG_S) * 1e9)
    actions = s.on_message(t_boot + 0.5 + 2 * LEG_S, from_fc(build_timesync(tc1, request.ts1)))
    assert [type(a) for a in actions] == [FcRebooted] and "boot clock went back" in actions[0].reason
    assert s.counters["timesync_samples"] == 2
    assert s.clock.quality.samples == 1 and s.clock.offset_s == pytest.approx(t_boot, abs=1e-6)


def test_a_reboot_found_by_fc_time_is_reported_by_the_next_message() -> None:
    s = FcSession(1, 197)
    s.fc_time(T0, 100.0)
    s.fc_time(T0 + 1.0, 0.5)
    assert s.counters["fc_reboots"] == 1
    # the reboot asked for the rates (none here), so this first heartbeat is no separate "link up"
    assert s.on_message(T0 + 1.1, heartbeat()) == [
        FcRebooted("boot clock went back from 100.000 s to 0.500 s"),
        FcHeard(),
    ]


def test_heartbeats_lost_then_resuming_after_the_timeout_are_a_reboot() -> None:
    s = FcSession(1, 197, rates_hz=RATES)
    assert s.on_message(T0, heartbeat(), mono=10.0) == [FcHeard(), LinkUp()]
    assert s.fc_alive and s.heartbeat_lost(10.0 + HEARTBEAT_TIMEOUT_S) is None
    assert s.on_message(T0 + 1, heartbeat(), mono=11.0) == []
    assert s.heartbeat_lost(14.2) == pytest.approx(3.2) and not s.fc_alive
    assert s.heartbeat_lost(14.7) is None  # said once
    actions = s.on_message(T0 + 4.5, heartbeat(), mono=14.5)
    assert actions == [FcHeard(), FcRebooted("heartbeat gap of 3.5 s")]
    assert s.counters == {"fc_heartbeats": 3, "fc_reboots": 1, "timesync_samples": 0, "command_retries": 0}
    assert interval_requests(s.poll(T0 + 4.5, 14.5)) == [(RAW_IMU, 0)]
    # a gap within the timeout is none
    assert s.on_message(T0 + 7.4, heartbeat(), mono=17.4) == []


# -- rate requests -----------------------------------------------------------------------------


def test_each_rate_is_retried_until_acknowledged_then_given_up_for_a_later_round() -> None:
    s = FcSession(1, 197, rates_hz=RATES, heartbeat_hz=0.1, timesync_hz=0.1)
    s.connected(0.0)
    out = s.poll(T0, 0.0)
    assert [m.get_type() for m in out] == ["HEARTBEAT", "TIMESYNC"]  # no FC heard yet: no request
    assert s.on_message(T0, heartbeat(), 0.0) == [FcHeard(), LinkUp()]
    assert s.next_poll() == 0.0
    cmd = s.poll(T0, 0.0)
    assert interval_requests(cmd) == [(RAW_IMU, 0)]
    assert cmd[0].param2 == pytest.approx(1e4) and (cmd[0].target_system, cmd[0].target_component) == (1, 1)
    assert s.next_poll() == pytest.approx(ACK_TIMEOUT_S)
    assert s.poll(T0 + 0.5, 0.5) == []
    # no ACK: sent again with confirmation 1, 2, then the next rate of the round
    assert interval_requests(s.poll(T0 + 1.0, 1.0)) == [(RAW_IMU, 1)]
    assert interval_requests(s.poll(T0 + 2.0, 2.0)) == [(RAW_IMU, 2)]
    assert interval_requests(s.poll(T0 + 3.0, 3.0)) == [(ATTITUDE, 0)]
    assert s.counters["command_retries"] == ACK_ATTEMPTS - 1
    # ACKs that are not ours, not for this command, or still in progress are not the answer
    for other in (ack(target=(1, 190)), ack(command=m2.MAV_CMD_REQUEST_MESSAGE), ack(m2.MAV_RESULT_IN_PROGRESS)):
        assert s.on_message(T0 + 3.1, other, 3.1) == []
    assert s.rate_results == dict.fromkeys(RATES)
    # ATTITUDE acknowledged: the round is over; RAW_IMU is asked again RATE_RETRY_S later
    assert s.on_message(T0 + 3.2, ack(), 3.2) == []
    assert s.rate_results == {RAW_IMU: None, ATTITUDE: m2.MAV_RESULT_ACCEPTED}
    assert s.next_poll() == pytest.approx(3.2 + RATE_RETRY_S)
    assert s.poll(T0 + 8.0, 8.0) == []
    assert interval_requests(s.poll(T0 + 8.2, 8.2)) == [(RAW_IMU, 0)]
    assert s.on_message(T0 + 8.3, ack(m2.MAV_RESULT_DENIED, target=(0, 0)), 8.3) == [
        RateRefused(RAW_IMU, 100.0, m2.MAV_RESULT_DENIED)
    ]
    assert s.rate_results == {RAW_IMU: m2.MAV_RESULT_DENIED, ATTITUDE: m2.MAV_RESULT_ACCEPTED}
    assert s.next_poll() == pytest.approx(10.0)  # nothing left but our heartbeat and TIMESYNC
    assert interval_requests(s.poll(T0 + 60.0, 60.0)) == []


def test_an_ack_sends_the_next_request_at_once() -> None:
    s = FcSession(1, 197, rates_hz=RATES)
    s.on_message(T0, heartbeat(), 0.0)
    assert interval_requests(s.poll(T0, 0.0)) == [(RAW_IMU, 0)]
    s.on_message(T0 + 0.01, ack(), 0.01)
    assert s.next_poll() == pytest.approx(0.01)
    assert interval_requests(s.poll(T0 + 0.01, 0.01)) == [(ATTITUDE, 0)]
    s.on_message(T0 + 0.02, ack(), 0.02)
    assert s.rate_results == dict.fromkeys(RATES, m2.MAV_RESULT_ACCEPTED)
    assert s.counters["command_retries"] == 0


def test_a_new_connection_drops_requests_in_flight_and_asks_again_on_the_next_heartbeat() -> None:
    s = FcSession(1, 197, rates_hz=RATES)
    s.connected(0.0)
    s.on_message(T0, heartbeat(), 0.0)
    assert interval_requests(s.poll(T0, 0.0)) == [(RAW_IMU, 0)]
    s.connected(0.5)
    assert interval_requests(s.poll(T0 + 2.0, 2.0)) == []  # no retry of the old connection's request
    assert s.on_message(T0 + 2.1, heartbeat(), 2.1) == [LinkUp()]
    assert interval_requests(s.poll(T0 + 2.1, 2.1)) == [(RAW_IMU, 0)]


def test_heartbeat_and_timesync_requests_at_their_rates() -> None:
    s = FcSession(1, 197, heartbeat_hz=1.0, timesync_hz=4.0)
    s.connected(0.0)
    kinds = []
    for k in range(41):  # 2 s polled every 50 ms
        t = k * 50 / 1000
        kinds += [(round(t, 2), m.get_type()) for m in s.poll(T0 + t, t)]
    assert [t for t, kind in kinds if kind == "HEARTBEAT"] == [0.0, 1.0, 2.0]
    timesyncs = [t for t, kind in kinds if kind == "TIMESYNC"]
    assert timesyncs == [0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0]
    first = s.poll(T0 + 10.0, 10.0)[1]
    assert (first.tc1, first.ts1) == (0, round((T0 + 10.0) * 1e9))


@pytest.mark.parametrize("rates", [{RAW_IMU: 0.0}, {RAW_IMU: -1.0}])
def test_rates_must_be_positive(rates: dict[int, float]) -> None:
    with pytest.raises(ValueError, match="> 0 Hz"):
        FcSession(1, 197, rates_hz=rates)
