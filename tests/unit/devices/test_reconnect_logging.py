"""GIVEN a device that stays unavailable for an hour, retried with the real backoff, THEN its session logs
one warning when it goes and one summary a minute (attempts, time down, last error), never a line per
attempt; and the line that says it is back says how long it was down. Time is the monotonic clock, moved
by hand."""

from __future__ import annotations

import random

import pytest
import structlog

from quadlocd.devices import reconnect
from quadlocd.devices.reconnect import Backoff, Reconnect


class FakeMonotonic:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_an_hour_down_is_a_line_a_minute(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = FakeMonotonic()
    monkeypatch.setattr(reconnect.time, "monotonic", clock)
    r = Reconnect("mavlink tcp:127.0.0.1:5763", Backoff(max_s=2.0, rng=random.Random(1)))
    with structlog.testing.capture_logs() as logs:
        r.connecting()
        r.connected()
        r.data(0.0, clock.now)
        delay = r.failed(ConnectionError("the peer closed the connection"))
        attempts = 1
        while clock.now < 1000.0 + 3600.0:
            clock.now += delay
            r.connecting()
            delay = r.failed(ConnectionRefusedError(111, "Connection refused"))
            attempts += 1
        clock.now += delay
        r.connecting()
        r.connected()
    loud = [e for e in logs if e["log_level"] in ("warning", "error", "info")]
    events = [e["event"] for e in loud]
    assert events[0] == "device connected" and events[1] == "device lost"
    summaries = [e for e in loud if e["event"] == "device still unavailable"]
    assert 59 <= len(summaries) <= 61  # one a minute
    assert summaries[-1]["attempts"] > 1700  # every ~2 s for an hour
    assert "Connection refused" in summaries[-1]["error"]
    assert events[-1] == "device connected"
    assert loud[-1]["down_s"] == pytest.approx(3600.0, abs=5.0) and loud[-1]["attempts"] == attempts
    assert len(loud) <= 64
    assert len(logs) - len(loud) == attempts - 1 - len(summaries)  # the rest are debug lines, off by default
