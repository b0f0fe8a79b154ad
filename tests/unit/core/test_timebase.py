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
