"""Fast decoding paths against the plain ones: Marvelmind payloads straight to events, and the tlog
reader's own construction of plain message types against pymavlink's decoder."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.core.events import SensorEvent
from quadlocd.protocols import marvelmind as mm
from quadlocd.protocols.mavlink import new_mav
from quadlocd.protocols.mavlink_wire import packet_fields
from quadlocd.protocols.tlog import TlogReader
from tests.unit.protocols.test_marvelmind import STREAM

FIXTURE = Path(__file__).parents[2] / "data" / "ardusub-small.tlog"


def _plain(ev: SensorEvent) -> tuple[str, dict[str, Any]]:
    """An event as comparable values (arrays by dtype and contents)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(ev):
        v = getattr(ev, f.name)
        if isinstance(v, np.ndarray):
            v = (v.dtype.str, v.tolist())
        elif isinstance(v, dict):
            v = {k: (a.dtype.str, a.tolist()) for k, a in v.items()}
        out[f.name] = v
    return type(ev).__name__, out


def _both(chunks: list[bytes]) -> None:
    frames_dec, events_dec = mm.MarvelmindDecoder(), mm.MarvelmindDecoder()
    for k, chunk in enumerate(chunks):
        t = 100.0 + k
        expected = [ev for f in frames_dec.feed(chunk) if (ev := mm.frame_to_event(f, t)) is not None]
        got = events_dec.feed_events(chunk, t)
        assert [_plain(e) for e in got] == [_plain(e) for e in expected]
        assert events_dec.stats == frames_dec.stats
        assert events_dec.buffered == frames_dec.buffered


def test_feed_events_equals_frame_to_event_of_feed_whole_and_byte_by_byte() -> None:
    _both([STREAM])
    _both([STREAM[i : i + 1] for i in range(len(STREAM))])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 80), min_size=1, max_size=60), st.binary(max_size=40))
def test_feed_events_equals_frame_to_event_of_feed_in_chunks(sizes: list[int], junk: bytes) -> None:
    data = junk + STREAM + junk
    chunks, pos, k = [], 0, 0
    while pos < len(data):
        chunks.append(data[pos : pos + sizes[k % len(sizes)]])
        pos += sizes[k % len(sizes)]
        k += 1
    _both(chunks)


def _attributes(msg: Any) -> dict[str, Any]:
    return {k: (vars(v) if k == "_header" else v) for k, v in vars(msg).items()}


def test_reader_messages_equal_pymavlink_decode_for_every_record_of_the_fixture() -> None:
    """Every attribute of every message (the reader builds plain types itself), in both raw and decoded runs."""
    mav = new_mav(0, 0)
    types = set()
    for record in TlogReader(FIXTURE):
        if record.msg is None:
            continue
        theirs = mav.decode(bytearray(record.packet))
        assert type(record.msg) is type(theirs)
        assert _attributes(record.msg) == _attributes(theirs)
        types.add(record.msg.get_type())
    assert {"RAW_IMU", "SCALED_PRESSURE", "ATTITUDE", "HEARTBEAT"} <= types


def test_packet_fields_equal_pymavlink_decode_for_every_plain_record_of_the_fixture() -> None:
    """The field views read from the bytes: pymavlink's type name, field names and values, in its order."""
    mav = new_mav(0, 0)
    types = set()
    for record in TlogReader(FIXTURE):
        theirs = mav.decode(bytearray(record.packet))
        view = packet_fields(record.packet)
        if view is None:
            assert record.msg is None or not _is_plain(theirs)
            continue
        assert view.get_type() == theirs.get_type()
        assert view.get_fieldnames() == theirs.get_fieldnames()
        assert [(k, getattr(view, k)) for k in view.get_fieldnames()] == [
            (k, getattr(theirs, k)) for k in theirs.get_fieldnames()]
        types.add(view.get_type())
    assert {"RAW_IMU", "SCALED_PRESSURE", "ATTITUDE", "HEARTBEAT", "SYSTEM_TIME"} <= types


def _is_plain(msg: Any) -> bool:
    return sum(msg.lengths) == len(msg.lengths) and not any(c in msg.unpacker.format for c in "sc")


def test_packet_fields_of_a_truncated_mavlink2_payload_restore_the_zeros() -> None:
    """MAVLink 2 drops trailing zero bytes of a payload: the fields read as pymavlink reads them."""
    mav = new_mav(1, 1)
    msg = mavlink2.MAVLink_raw_imu_message(123456789, 5, -6, 7, 0, 0, 0, 0, 0, 0, 0, 0)
    packet = bytes(msg.pack(mav))
    assert packet[1] < msg.unpacker.size  # the payload was truncated
    view = packet_fields(packet)
    assert view is not None
    assert tuple(view) == (123456789, 5, -6, 7, 0, 0, 0, 0, 0, 0, 0, 0)
    assert view.time_usec == 123456789 and view.yacc == -6 and view.temperature == 0
