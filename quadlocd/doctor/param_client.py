"""Reading and setting flight-controller parameters by name over an :class:`AutopilotLink`.

Reads go out as PARAM_REQUEST_READ, at most :data:`WINDOW` unanswered at once (ArduPilot queues
requests in a small buffer and drops what does not fit), each retried after :data:`TIMEOUT_S` up to
:data:`ATTEMPTS` times. ArduPilot does not answer a name it does not have, so a read that stays
unanswered is reported as absent (None). A set is a PARAM_SET confirmed by the PARAM_VALUE echo with
the new value (protocols/mavlink_params.py).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Final

from quadlocd.devices.autopilot import AutopilotLink
from quadlocd.protocols import mavlink_params
from quadlocd.protocols.mavlink import MavMessage

WINDOW: Final = 8
"""Reads outstanding at once."""
TIMEOUT_S: Final = 0.5
"""Wait for a PARAM_VALUE before asking again, s."""
ATTEMPTS: Final = 3
"""Requests per parameter before it counts as absent."""
_REL_TOL: Final = 1e-6  # a float32 round trip of a float64


@dataclass(frozen=True, slots=True)
class Param:
    """A parameter as the FC reported it: ``value`` (integers as exact floats) and its MAV_PARAM_TYPE."""

    value: float
    param_type: int


class ParamClient:
    """Parameter reads and sets on ``link`` (feed it every received message with :meth:`on_message`)."""

    def __init__(self, link: AutopilotLink) -> None:
        self.link = link
        self._waiting: dict[str, asyncio.Future[Param]] = {}

    def on_message(self, msg: MavMessage) -> None:
        """Resolve the read or set waiting for this PARAM_VALUE (other messages are ignored)."""
        if msg.get_type() != "PARAM_VALUE" or msg.get_srcComponent() != self.link.fc_component_id:
            return
        waiter = self._waiting.get(mavlink_params.param_name(msg.param_id))
        if waiter is not None and not waiter.done():
            waiter.set_result(Param(mavlink_params.decode_value(msg.param_value, msg.param_type), msg.param_type))

    async def _exchange(self, name: str, request: MavMessage, accept: float | None = None) -> Param | None:
        """Send ``request`` until a PARAM_VALUE for ``name`` (with value ``accept``, when given) comes back; the last
        PARAM_VALUE seen, None if none came."""
        loop = asyncio.get_running_loop()
        last = None
        try:
            for _ in range(ATTEMPTS):
                waiter: asyncio.Future[Param] = loop.create_future()
                self._waiting[name] = waiter
                self.link.send(request)
                try:
                    param = await asyncio.wait_for(waiter, TIMEOUT_S)
                except TimeoutError:
                    continue
                last = param
                if accept is None or math.isclose(param.value, accept, rel_tol=_REL_TOL, abs_tol=_REL_TOL):
                    return param
            return last  # None, or another value: the write refused (read-only) or cast

        finally:
            self._waiting.pop(name, None)

    async def read(self, name: str) -> Param | None:
        """``name``'s value, or None when the FC never answered (absent on this firmware)."""
        ids = self.link.system_id, self.link.fc_component_id
        return await self._exchange(name, mavlink_params.build_param_request_read(*ids, name))

    async def read_many(self, names: Iterable[str]) -> dict[str, Param | None]:
        """Every one of ``names`` (duplicates read once), :data:`WINDOW` at a time."""
        wanted = list(dict.fromkeys(names))
        window = asyncio.Semaphore(WINDOW)

        async def one(name: str) -> Param | None:
            async with window:
                return await self.read(name)

        values = await asyncio.gather(*(one(name) for name in wanted))
        return dict(zip(wanted, values, strict=True))

    async def set(self, name: str, value: float, param_type: int) -> Param | None:
        """PARAM_SET ``name`` to ``value``; the echoed parameter (compare its value), None without an echo."""
        ids = self.link.system_id, self.link.fc_component_id
        return await self._exchange(name, mavlink_params.build_param_set(*ids, name, value, param_type), value)
