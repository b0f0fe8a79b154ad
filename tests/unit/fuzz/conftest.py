"""Hypothesis settings of the fuzz tests.

``QUADLOCD_FUZZ_EXAMPLES`` sets the examples per test (default 200, the CI share). Unset, the run
is derandomised, so CI sees the same cases every time; set (``bench/fuzz.py`` sets thousands),
each run draws new cases. Each test module takes its settings with
``settings(settings.get_profile("quadlocd-fuzz"), ...)``.
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

PROFILE = "quadlocd-fuzz"
_CHOSEN = os.environ.get("QUADLOCD_FUZZ_EXAMPLES")

settings.register_profile(
    PROFILE,
    max_examples=int(_CHOSEN) if _CHOSEN else 200,
    derandomize=not _CHOSEN,
    deadline=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)
