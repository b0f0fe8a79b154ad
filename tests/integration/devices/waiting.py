"""Waiting for a condition in the device tests (no fixed sleeps: the machine may be loaded)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable


async def wait_until(
    cond: Callable[[], bool], timeout: float = 5.0, what: str = "condition", interval: float = 0.01
) -> None:
    """Return once ``cond()`` holds (checked every ``interval`` seconds); fail the test after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(interval)
