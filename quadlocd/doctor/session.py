"""The doctor's time on the flight-controller link: connect, read, observe, and (``--fix``) set parameters.

One :class:`~quadlocd.devices.autopilot.AutopilotLink` (the daemon's link: framing, signing, heartbeats,
the rate requests of ``[mavlink]``, TIMESYNC into an FcClock), plus EKF_STATUS_REPORT and
LOCAL_POSITION_NED requested at a few Hz. The parameters are read first, then the streams are counted for
the observation window once the rate requests are acknowledged: ArduPilot slows every stream by 4 while
it sends a parameter list (``get_reschedule_interval_ms``), so the two are kept apart.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from dataclasses import dataclass
from types import TracebackType
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.config import Config
from quadlocd.core.errors import DeviceGoneError
from quadlocd.devices.autopilot import AutopilotLink
from quadlocd.doctor.checks import EXTNAV_RATES_HZ, mavlink_channel, stream_rate_names
from quadlocd.doctor.observation import Observation, StreamStats
from quadlocd.doctor.param_client import Param, ParamClient
from quadlocd.doctor.results import Result, needs_reboot
from quadlocd.doctor.rules import parameter_names
from quadlocd.io import clock
from quadlocd.protocols import mavlink
from quadlocd.protocols.mavlink_params import INT_TYPES

CONNECT_TIMEOUT_S: Final = 5.0
"""Wait this long for the FC's first heartbeat before giving up (exit 2), s."""
RATE_ACK_WAIT_S: Final = 4.0
"""Wait at most this long for the rate requests to be acknowledged before counting, s."""
ORIGIN_ASK_S: Final = 1.0
"""Ask for GPS_GLOBAL_ORIGIN this often until it comes, s."""
TIMESYNC_HZ: Final = 4.0
"""TIMESYNC requests per second (the daemon: 1): enough round trips in a short observation."""
HEARTBEAT_HZ: Final = 1.0
"""ArduPilot's HEARTBEAT rate, Hz."""


async def read_parameters(client: ParamClient, fc_serial: int | None) -> dict[str, Param | None]:
    """Every parameter the checks read (None: absent on this firmware), the stream-rate ones of the link's MAVLink
    channel included once ``fc_serial`` makes it known. The doctor's session and the daemon both read with this."""
    params = await client.read_many(parameter_names(fc_serial))
    channel = mavlink_channel(Observation(params=params, fc_serial=fc_serial))
    if channel is not None:
        params.update(await client.read_many(stream_rate_names(channel)))
    return params


@dataclass(frozen=True, slots=True)
class FixOutcome:
    """One PARAM_SET of ``--fix``: the value before, the one asked, the one echoed (None: no echo)."""

    name: str
    old: float
    new: float
    echoed: float | None

    @property
    def confirmed(self) -> bool:
        """The PARAM_VALUE echo carries the new value."""
        return self.echoed is not None and math.isclose(self.echoed, self.new, rel_tol=1e-6, abs_tol=1e-6)

    @property
    def reboot_required(self) -> bool:
        """The change takes effect at the next boot."""
        return needs_reboot(self.name)


class DoctorSession:
    """The link for one doctor run (an async context manager: connected inside, closed after)."""

    def __init__(self, cfg: Config, requested_hz: dict[int, float], signing_key: bytes | None,
                 fc_serial: int | None) -> None:
        m = cfg.mavlink
        self.cfg = cfg
        self.requested_hz = requested_hz
        self.fc_serial = fc_serial
        self.link = AutopilotLink(m.url, m.baud, m.system_id, m.component_id, self._on_message, signing_key,
                                  rates_hz={**requested_hz, **EXTNAV_RATES_HZ}, timesync_hz=TIMESYNC_HZ)
        self.params = ParamClient(self.link)
        self._heartbeat: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self._counting = False
        self._counts: dict[int, list[float]] = {}  # msg id -> [count, first arrival, last arrival]
        self._obs = Observation(fc_serial=fc_serial, serial_link=not m.url.startswith(
            ("udpin:", "udpout:", "udpbcast:", "udp:", "tcpin:", "tcp:", "mcast:")))

    async def __aenter__(self) -> DoctorSession:
        self._heartbeat = asyncio.Event()
        self._task = asyncio.get_running_loop().create_task(self.link.run())
        try:
            await asyncio.wait_for(self._heartbeat.wait(), CONNECT_TIMEOUT_S)
        except TimeoutError:
            await self._close()
            error = self.link.health.last_error
            raise DeviceGoneError(f"no heartbeat from the flight controller on {self.cfg.mavlink.url} within "
                                  f"{CONNECT_TIMEOUT_S:.0f} s" + (f" ({error})" if error else "")) from None
        return self

    async def __aexit__(self, kind: type[BaseException] | None, error: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self._close()

    async def _close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    def _on_message(self, t: float, msg: mavlink.MavMessage, raw: bytes) -> None:
        self.params.on_message(msg)
        src = msg.get_srcSystem(), msg.get_srcComponent()
        obs, kind = self._obs, msg.get_type()
        if src == (self.cfg.mavlink.system_id, self.cfg.mavlink.component_id):
            if kind == "VISION_POSITION_ESTIMATE":  # ours, routed from the daemon's link
                obs.vision_received += 1
                obs.vision_position = (msg.x, msg.y, msg.z)
            return
        if src != (self.cfg.mavlink.system_id, self.link.fc_component_id):
            return
        if kind == "HEARTBEAT" and self._heartbeat is not None:
            self._heartbeat.set()
        if self._counting:
            entry = self._counts.setdefault(msg.get_msgId(), [0.0, t, t])
            entry[0] += 1
            entry[2] = t
        if kind == "EKF_STATUS_REPORT":
            obs.ekf_flags = int(msg.flags)
        elif kind == "LOCAL_POSITION_NED":
            obs.local_position = (msg.x, msg.y, msg.z)
        elif kind == "GPS_GLOBAL_ORIGIN":
            obs.origin = (int(msg.latitude), int(msg.longitude), int(msg.altitude))
        elif kind == "STATUSTEXT":
            obs.statustexts.append(str(msg.text))

    async def observe(self, duration_s: float) -> Observation:
        """Read the parameters, then count the streams for ``duration_s`` while asking for the origin."""
        obs = self._obs
        obs.params.update(await read_parameters(self.params, self.fc_serial))
        loop = asyncio.get_running_loop()
        deadline = loop.time() + RATE_ACK_WAIT_S
        while any(r is None for r in self.link.rate_results.values()) and loop.time() < deadline:
            await asyncio.sleep(0.05)
        ids = self.cfg.mavlink.system_id, self.link.fc_component_id
        self._counting = True
        start = clock.now()
        end = loop.time() + duration_s
        while (now := loop.time()) < end:
            if obs.origin is None:
                self.link.send(mavlink.build_command_long_request_message(
                    *ids, mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN))
            await asyncio.sleep(min(ORIGIN_ASK_S, end - now))
        self._counting = False
        obs.window_s = clock.now() - start
        obs.clock = self.link.clock_quality
        wanted = {**self.requested_hz, mavlink2.MAVLINK_MSG_ID_HEARTBEAT: HEARTBEAT_HZ}
        for msg_id, hz in wanted.items():
            seen = self._counts.get(msg_id)
            name = mavlink2.mavlink_map[msg_id].msgname
            result = self.link.rate_results.get(msg_id)
            obs.streams.append(StreamStats(name, msg_id, hz, 0, result=result) if seen is None else
                               StreamStats(name, msg_id, hz, int(seen[0]), seen[1], seen[2], result))
        return obs

    async def fix(self, results: list[Result]) -> list[FixOutcome]:
        """PARAM_SET every parameter a failed or warned check names, each confirmed by its echo."""
        outcomes = []
        for result in results:
            if result.status not in ("FAIL", "warn") or result.set_param is None:
                continue
            name, value = result.set_param
            param = self._obs.params.get(name)
            if param is None:
                continue
            if param.param_type in INT_TYPES:
                value = float(round(value))
            echo = await self.params.set(name, value, param.param_type)
            outcomes.append(FixOutcome(name, param.value, value, None if echo is None else echo.value))
        return outcomes
