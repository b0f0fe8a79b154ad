"""The estimation clock: UNIX time that a wall-clock step cannot step."""

from __future__ import annotations

import time

import pytest

from quadlocd.io import clock
from quadlocd.io.clock import MonotonicUnix, ScaledClock


def test_default_clock_is_unix_time_advanced_by_the_monotonic_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    c = MonotonicUnix()
    assert abs(c() - time.time()) < 0.01
    before = c()
    real_time = time.time
    monkeypatch.setattr(time, "time", lambda: real_time() - 3600.0)  # NTP steps the wall clock back an hour
    after = c()
    assert 0.0 <= after - before < 0.01  # the estimation time base goes on


def test_install_and_restore() -> None:
    sim = ScaledClock(1_767_225_600.0, 10.0)
    previous = clock.install(sim)
    try:
        t0 = clock.now()
        time.sleep(0.05)
        assert 0.4 < clock.now() - t0 < 0.8  # ten times as fast
        assert abs(t0 - 1_767_225_600.0) < 1.0
    finally:
        clock.install(previous)
    assert abs(clock.now() - time.time()) < 1.0


def test_a_shared_scaled_clock_counts_on_the_wall_clock() -> None:
    wall_t0 = time.time() + 2.0
    c = ScaledClock(100.0, 5.0, wall_t0)
    assert c() == pytest.approx(100.0 - 10.0, abs=0.1)  # two wall seconds before its start
