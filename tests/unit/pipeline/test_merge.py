"""The reorder buffer: measurement-time order out of arrival order, late events counted."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from quadlocd.core.events import BaroEvent
from quadlocd.pipeline.merge import ReorderBuffer


def _ev(t: float) -> BaroEvent:
    return BaroEvent(t=t, pressure_pa=1e5)


def test_releases_in_time_order_after_the_horizon():
    buf = ReorderBuffer(0.1)
    assert buf.push(_ev(1.00), 1.00) == ()
    assert buf.push(_ev(0.96), 1.05) == ()  # measured earlier, arrived later (latency)
    out = buf.push(_ev(1.10), 1.12)  # 1.12 - 0.1 = 1.02: releases 0.96 and 1.00
    assert [e.t for e in out] == [0.96, 1.00]
    assert [e.t for e in buf.flush()] == [1.10]


def test_late_event_is_counted_and_dropped():
    buf = ReorderBuffer(0.05)
    buf.push(_ev(1.0), 1.0)
    assert [e.t for e in buf.push(_ev(1.1), 1.2)] == [1.0, 1.1]
    assert buf.push(_ev(1.05), 1.21) == ()  # older than what was released
    assert buf.stats.late == 1 and len(buf) == 0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 10), st.floats(0, 0.2)), min_size=1, max_size=60))
def test_output_is_sorted_and_complete_when_latency_is_within_the_horizon(items):
    buf = ReorderBuffer(0.2)
    arrivals = sorted((t + lat, t) for t, lat in items)
    out = []
    for arrival, t in arrivals:
        out += buf.push(_ev(t), arrival)
    out += buf.flush()
    times = [e.t for e in out]
    assert times == sorted(times)
    assert len(times) == len(items) and buf.stats.late == 0
    assert np.allclose(sorted(times), sorted(t for t, _ in items))
