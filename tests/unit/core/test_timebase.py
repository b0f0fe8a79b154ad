"""Minimum-latency clock mapping on simulated jittery arrivals."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadlocd.core.timebase import FcClock, MinLatencyClock


def test_converges_to_offset_plus_minimum_latency_with_jitter() -> None:
    rng = np.random.default_rng(5)
    offset, lat_min = 1767225600.0 - 42.0, 0.0015
    clock = MinLatencyClock(window_s=10.0, latency_min_s=lat_min)
    src = np.arange(0.0, 60.0, 0.02)
    arrivals = src + offset + lat_min + rng.exponential(0.002, len(src))
    for s, a in zip(src, arrivals, strict=True):
        clock.update(float(s), float(a))
    assert clock.offset_s == pytest.approx(offset, abs=1e-4)


def test_reboot_resets() -> None:
    clock = MinLatencyClock()
    clock.update(100.0, 1000.0)
    clock.update(100.5, 1000.5)
    clock.update(0.2, 1003.0)  # source clock restarted
    assert clock.resets == 1
    assert clock.to_local(0.2) == pytest.approx(1003.0)


def test_no_samples() -> None:
    with pytest.raises(ValueError):
        MinLatencyClock().to_local(1.0)


def _offset_from_the_definition(timesyncs: list[tuple[float, float, float]], arrivals: list[tuple[float, float]],
                                now: float, window: float, best_n: int,
                                latency_min: float) -> tuple[float | None, float]:
    """FcClock's docstring, computed from scratch: TIMESYNC samples of the window ending at ``now``, the arrival
    bound over the window ending at the latest arrival (the minimum-latency clock moves with arrivals).
    Returns (offset, latency_min)."""
    sync = [s for s in timesyncs if s[0] >= now - window]
    last_arrival = arrivals[-1][1] if arrivals else now
    bound_samples = [a - t for t, a in arrivals if a >= last_arrival - window]
    bound = min(bound_samples) if bound_samples else None
    best = sorted(sync, key=lambda s: s[1])[:best_n]
    if best:
        offset = float(np.median([s[2] for s in best]))
        if bound is not None:
            offset = min(offset, bound)
            latency_min = bound - offset
        return offset, latency_min
    return (None if bound is None else bound - latency_min), latency_min


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.floats(0.0, 3.0), st.floats(0.0, 0.02), st.floats(0.0, 0.01)),
                min_size=1, max_size=60))
def test_fc_clock_equals_its_definition_after_every_sample(steps: list[tuple[bool, float, float, float]]) -> None:
    """TIMESYNC round trips and arrivals in time order: after each, the offset is what the docstring defines."""
    offset_true, window = 1767225600.0, 10.0
    clock = FcClock(window_s=window, best_n=3)
    timesyncs: list[tuple[float, float, float]] = []  # (t_mid, rtt, offset)
    arrivals: list[tuple[float, float]] = []  # (t_fc, arrival)
    now, latency_min = offset_true + 5.0, 0.0
    for is_sync, advance, rtt_or_latency, asymmetry in steps:
        now += advance
        if is_sync:
            t_send, rtt = now, 0.001 + rtt_or_latency
            tc1 = t_send + 0.5 * rtt - asymmetry - offset_true  # the request's leg took rtt/2 - asymmetry
            clock.add_timesync(t_send, rtt, tc1)
            timesyncs.append((t_send + 0.5 * rtt, rtt, t_send + 0.5 * rtt - tc1))
            now = t_send + 0.5 * rtt
        else:
            t_fc = now - offset_true - 0.0005 - rtt_or_latency
            clock.add_arrival(t_fc, now)
            arrivals.append((t_fc, now))
        expected, latency_min = _offset_from_the_definition(timesyncs, arrivals, now, window, 3, latency_min)
        if expected is None:
            assert clock.offset_s is None
        else:
            assert clock.offset_s == pytest.approx(expected, abs=1e-9)


def _sitl_like(pauses: list[tuple[float, float]], rate: float, seed: int) -> float:
    """The worst mapping error (s) of an FC clock that pauses (``(local time, seconds)``) and runs at ``rate``,
    read at 100 Hz with 0.5 ms + exponential(2 ms) latency, TIMESYNC at 1 Hz with 2-250 ms round trips; judged
    from 15 s on and outside the 1.5 s after each pause (STEP_WINDOW_S to notice it)."""
    rng = np.random.default_rng(seed)
    local0 = 1797791865.0
    clock = FcClock()
    worst, next_sync, lost = 0.0, 0.0, 0.0
    t_fc = 30.0
    for local in np.arange(local0, local0 + 60.0, 0.01):
        rel = local - local0
        paused = next((s for a, s in pauses if a <= rel < a + s), None)
        if paused is not None:
            lost += 0.01
            continue  # the FC clock stands still and sends nothing
        t_fc = 30.0 + rate * (rel - lost)
        clock.add_arrival(float(t_fc), float(local + 0.0005 + rng.exponential(0.002)))
        if local >= next_sync:
            next_sync = local + 1.0
            rtt = float(rng.uniform(0.002, 0.25))
            clock.add_timesync(float(local), rtt, float(30.0 + rate * (rel + 0.5 * rtt - lost)))
        settling = any(a <= rel < a + s + 1.5 for a, s in pauses)
        if rel > 15.0 and not settling:
            worst = max(worst, abs(clock.to_local(float(t_fc)) - local))
    return worst


def test_a_source_clock_that_pauses_is_followed() -> None:
    """ArduPilot SITL on a loaded computer: its clock stood still for 0.13 s and 0.2 s, and did not catch up.
    Before, the mapped times lagged by the pauses for the 10 s window, longer than the fusion horizon."""
    assert _sitl_like([(20.0, 0.13), (33.0, 0.2)], 1.0, 7) < 0.06


def test_a_source_clock_slower_than_ours_is_followed() -> None:
    """SITL at 92 % of real time: the lag stays within the step tolerance and the drift over the recent window."""
    assert _sitl_like([], 0.92, 8) < 0.06 + 0.08 + 0.01


def test_a_steady_clock_takes_no_step() -> None:
    rng = np.random.default_rng(9)
    clock = MinLatencyClock()
    for s in np.arange(0.0, 120.0, 0.01):
        clock.update(float(s), float(s + 1e9 + 0.0005 + rng.exponential(0.01)))
    assert clock.steps == 0
