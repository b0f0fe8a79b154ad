"""The flight-controller session, sans I/O: the FC clock, reboot detection, TIMESYNC and rate requests.

:class:`FcSession` is fed what the flight controller sends (:meth:`FcSession.on_message`), what we
send (:meth:`FcSession.on_sent`) and readings of the FC boot clock (:meth:`FcSession.fc_time`),
and says what to do: :meth:`~FcSession.on_message` returns :data:`Action` records (a TIMESYNC
answer to send now, the link coming up, a reboot, a refused rate) and :meth:`~FcSession.poll` the
messages due at a time (our HEARTBEAT and TIMESYNC requests, the rate requests), the next of which
:meth:`~FcSession.next_poll` tells. It reads no clock and does no I/O: the live link
(:class:`~quadlocd.devices.autopilot.AutopilotLink`) drives one with the received messages and
a timer, replay (:class:`~quadlocd.pipeline.decode.RecordingDecoder`) one with a recording's
messages, and its tests with built messages and times.

Times, all in seconds: ``t`` is the estimation time base (companion UNIX time, in replay the
tlog clock), which TIMESYNC requests carry and the FC clock maps onto; ``mono`` the clock of
timeouts and round trips (``time.monotonic()`` on the live link; None: ``t``, as in replay).

- **FC clock**: :attr:`FcSession.clock`, a :class:`~quadlocd.core.timebase.FcClock` fed with the
  round trips of our TIMESYNC requests and the arrivals of FC-stamped messages.
- **Reboot** (protocols.md section 3.2: the FC forgets the requested rates): a boot-clock reading
  (a message's ``time_usec`` / ``time_boot_ms`` or a TIMESYNC ``tc1``) more than
  :data:`REBOOT_BACKSTEP_S` behind the previous one, or FC heartbeats resuming after more than
  :data:`HEARTBEAT_TIMEOUT_S`. The clock estimate and the unanswered TIMESYNC requests are
  forgotten and the rates requested again.
- **TIMESYNC**: a request of ours (tc1 = 0, ts1 = our send time in ns) is paired by its ts1 with
  the FC's answer (tc1 = the FC's receive time in ns); the FC's own requests are answered with
  our receive time. Requests unanswered for :data:`TIMESYNC_PENDING_S` are forgotten.
- **Rates**: after the first FC heartbeat (of a connection: :meth:`FcSession.connected`) and after
  a reboot, MAV_CMD_SET_MESSAGE_INTERVAL for each of ``rates_hz``, one at a time, each sent up to
  :data:`ACK_ATTEMPTS` times (``confirmation`` 0, 1, 2) :data:`ACK_TIMEOUT_S` apart until a
  COMMAND_ACK comes; those still unacknowledged are asked again every :data:`RATE_RETRY_S`.
- **Upkeep**: our HEARTBEAT at ``heartbeat_hz`` and a TIMESYNC request at ``timesync_hz``, from
  :meth:`~FcSession.poll`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, MutableMapping
from dataclasses import dataclass
from typing import Final, TypeAlias

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.core.timebase import FcClock
from quadlocd.protocols.mavlink import (
    MavMessage,
    build_command_long_set_message_interval,
    build_heartbeat_companion,
    build_timesync,
    source_time_s,
)

HEARTBEAT_TIMEOUT_S: Final = 3.0
"""FC heartbeats missing this long = FC lost (and, when they resume, a possible reboot), s."""
REBOOT_BACKSTEP_S: Final = 1.0
"""A boot-clock reading this much behind the previous one means the FC rebooted, s."""
ACK_TIMEOUT_S: Final = 1.0
"""Wait for a COMMAND_ACK before resending the command, s."""
ACK_ATTEMPTS: Final = 3
"""Sends of one command per round (``confirmation`` 0, 1, 2)."""
RATE_RETRY_S: Final = 5.0
"""Pause between rounds of rate requests that are still unacknowledged, s."""
TIMESYNC_PENDING_S: Final = 5.0
"""TIMESYNC requests unanswered for this long are forgotten, s."""

FC_CLOCK_MESSAGES: Final = frozenset(
    {
        "RAW_IMU",
        "SCALED_IMU",
        "SCALED_IMU2",
        "SCALED_IMU3",
        "HIGHRES_IMU",
        "SCALED_PRESSURE",
        "SCALED_PRESSURE2",
        "SCALED_PRESSURE3",
        "ATTITUDE",
        "SYSTEM_TIME",
    }
)
"""Types whose ``time_usec`` / ``time_boot_ms`` is the FC boot clock (not e.g. GPS UNIX time)."""

COUNTERS: Final = ("fc_heartbeats", "fc_reboots", "timesync_samples", "command_retries")
"""The keys :attr:`FcSession.counters` keeps."""


@dataclass(frozen=True, slots=True)
class Send:
    """Send ``msg`` to the FC now (the answer to its TIMESYNC request, stamped with its arrival)."""

    msg: MavMessage


@dataclass(frozen=True, slots=True)
class FcHeard:
    """FC heartbeats are coming (the first one, or the first after :meth:`FcSession.heartbeat_lost`)."""


@dataclass(frozen=True, slots=True)
class LinkUp:
    """The first FC heartbeat of a connection: the rates are being requested."""


@dataclass(frozen=True, slots=True)
class FcRebooted:
    """The FC (probably) rebooted: the clock restarts and the rates are requested again."""

    reason: str


@dataclass(frozen=True, slots=True)
class RateRefused:
    """The FC answered a rate request with ``result`` (a MAV_RESULT other than ACCEPTED)."""

    msg_id: int
    rate_hz: float
    result: int


Action: TypeAlias = Send | FcHeard | LinkUp | FcRebooted | RateRefused
"""What :meth:`FcSession.on_message` asks of its driver, in order."""


@dataclass(slots=True)
class _Command:
    """The SET_MESSAGE_INTERVAL awaiting its COMMAND_ACK."""

    msg_id: int
    attempt: int
    deadline: float
    """``mono`` time at which it is sent again (or given up), s."""


class FcSession:
    """One flight controller's session (module docstring), for our ids ``system_id``/``component_id``.

    ``rates_hz``: message id -> rate to request, Hz (empty: none, as in replay); ``fc_component_id``:
    the FC's component (its system id is ours, protocols.md section 4.6), used as the command target;
    ``heartbeat_hz``/``timesync_hz``: our HEARTBEAT and TIMESYNC request rates (> 0). ``counters``:
    where to count :data:`COUNTERS` (e.g. the link's health counters; default a new dict).

    The caller hands :meth:`on_message` the FC's messages only (the session does not look at the
    sender), and everything it sends to :meth:`on_sent`.
    """

    def __init__(
        self,
        system_id: int,
        component_id: int,
        *,
        rates_hz: Mapping[int, float] | None = None,
        fc_component_id: int = mavlink2.MAV_COMP_ID_AUTOPILOT1,
        heartbeat_hz: float = 1.0,
        timesync_hz: float = 1.0,
        counters: MutableMapping[str, int] | None = None,
    ) -> None:
        rates = dict(rates_hz or {})
        if any(not hz > 0.0 for hz in rates.values()) or not (heartbeat_hz > 0.0 and timesync_hz > 0.0):
            raise ValueError("message, heartbeat and TIMESYNC rates must be > 0 Hz")
        self.system_id = system_id
        self.component_id = component_id
        self.fc_component_id = fc_component_id
        self.rates_hz = rates
        self.heartbeat_period_s = 1.0 / heartbeat_hz
        self.timesync_period_s = 1.0 / timesync_hz
        self.clock = FcClock()
        """The FC clock estimate: FC boot clock (s) -> ``t``."""
        self.rate_results: dict[int, int | None] = dict.fromkeys(rates)
        """Message id -> MAV_RESULT of the last SET_MESSAGE_INTERVAL (None: not acknowledged yet)."""
        self.counters: MutableMapping[str, int] = {} if counters is None else counters
        for key in COUNTERS:
            self.counters[key] = 0
        self.fc_alive = False
        """Whether FC heartbeats are coming (False again after :meth:`heartbeat_lost` found them missing)."""
        self.last_fc_heartbeat: float | None = None
        """``mono`` time of the last FC heartbeat (or of the last reboot), s."""
        self._last_fc_time: float | None = None  # the last boot-clock reading, s
        self._timesync_pending: dict[int, tuple[float, float]] = {}  # ts1 ns -> (t, mono) of our request
        self._actions: list[Action] = []
        self._rates_requested = False  # on the current connection
        self._unacked: dict[int, float] = {}  # id -> Hz of the rates not acknowledged in this cycle
        self._round: list[int] = []  # ids still to ask in the current round
        self._command: _Command | None = None
        self._next_ask: float | None = None  # mono time of the next new request, s
        self._next_heartbeat = -math.inf  # mono, s
        self._next_timesync = -math.inf

    # -- inputs -------------------------------------------------------------------------------

    def connected(self, mono: float) -> None:
        """A new connection at ``mono`` (s): requests in flight are dropped, our HEARTBEAT and TIMESYNC are due
        now, and the next FC heartbeat requests the rates (the FC may have rebooted meanwhile)."""
        self._rates_requested = False
        self._stop_rates()
        self._next_heartbeat = self._next_timesync = mono

    def on_message(self, t: float, msg: MavMessage, mono: float | None = None) -> list[Action]:
        """One message from the FC, received at ``t`` (``mono``); the actions it calls for, in order.

        HEARTBEAT, TIMESYNC and COMMAND_ACK drive the session; FC-stamped messages
        (:data:`FC_CLOCK_MESSAGES`) feed the clock and the reboot check. ``msg`` is a pymavlink message
        or a :func:`~quadlocd.protocols.mavlink_wire.packet_fields` tuple (read by ``get_type()`` and fields).
        """
        mono = t if mono is None else mono
        name = msg.get_type()
        if name == "HEARTBEAT":
            self._fc_heartbeat(mono)
        elif name == "TIMESYNC":
            self._timesync(t, msg, mono)
        elif name == "COMMAND_ACK":
            self._command_ack(msg, mono)
        elif name in FC_CLOCK_MESSAGES:
            t_fc = source_time_s(msg)
            if t_fc is not None:
                self.fc_time(t, t_fc, mono)
        actions = self._actions
        self._actions = []
        return actions

    def on_sent(self, t: float, msg: MavMessage, mono: float | None = None) -> None:
        """A message we sent at ``t`` (``mono``): our TIMESYNC requests start round trips."""
        if msg.get_type() != "TIMESYNC" or msg.tc1 != 0:
            return
        mono = t if mono is None else mono
        pending = self._timesync_pending
        for key in [k for k, (_, sent) in pending.items() if sent < mono - TIMESYNC_PENDING_S]:
            del pending[key]
        pending[int(msg.ts1)] = (t, mono)

    def fc_time(self, t: float, t_fc: float, mono: float | None = None) -> float:
        """A reading ``t_fc`` of the FC boot clock (s) that arrived at ``t``: the reboot check, evidence for the
        clock, and ``t_fc`` mapped onto ``t``'s time base (s).

        Replay's decoder feeds the readings it makes events of; a reboot found here is among the actions of
        the next :meth:`on_message`.
        """
        self._boot_clock(t_fc, t if mono is None else mono)
        clock = self.clock
        clock.add_arrival(t_fc, t)
        return clock.to_local(t_fc)

    def poll(self, t: float, mono: float | None = None) -> list[MavMessage]:
        """The messages due at ``t`` (``mono``), to send in order: our HEARTBEAT, a TIMESYNC request (ts1 =
        ``t`` in ns), a rate request (the next one, or one sent again after :data:`ACK_TIMEOUT_S`)."""
        mono = t if mono is None else mono
        out: list[MavMessage] = []
        if mono >= self._next_heartbeat:
            out.append(build_heartbeat_companion())
            self._next_heartbeat = mono + self.heartbeat_period_s
        if mono >= self._next_timesync:
            out.append(build_timesync(0, round(t * 1e9)))
            self._next_timesync = mono + self.timesync_period_s
        out.extend(self._rate_requests(mono))
        return out

    def next_poll(self) -> float:
        """The ``mono`` time (s) at which :meth:`poll` has something to send next (it may be past: now); an
        input can bring it forward (the rates requested upon a heartbeat, the next one upon an ACK)."""
        due = min(self._next_heartbeat, self._next_timesync)
        if self._command is not None:
            due = min(due, self._command.deadline)
        if self._next_ask is not None:
            due = min(due, self._next_ask)
        return due

    def heartbeat_lost(self, mono: float) -> float | None:
        """If the FC was alive and its heartbeats have been missing for more than :data:`HEARTBEAT_TIMEOUT_S`
        at ``mono``: mark it not alive and return how long they have been missing (s); else None."""
        last = self.last_fc_heartbeat
        if self.fc_alive and last is not None and mono - last > HEARTBEAT_TIMEOUT_S:
            self.fc_alive = False
            return mono - last
        return None

    # -- the FC's messages --------------------------------------------------------------------

    def _fc_heartbeat(self, mono: float) -> None:
        self.counters["fc_heartbeats"] += 1
        last = self.last_fc_heartbeat
        self.last_fc_heartbeat = mono
        if not self.fc_alive:
            self.fc_alive = True
            self._actions.append(FcHeard())
        if last is not None and mono - last > HEARTBEAT_TIMEOUT_S:
            self._rebooted(f"heartbeat gap of {mono - last:.1f} s", mono)
        elif not self._rates_requested:
            self._actions.append(LinkUp())
            self._start_rates(mono)

    def _timesync(self, t: float, msg: MavMessage, mono: float) -> None:
        if msg.tc1 == 0:  # the FC asks: answer with our receive time, its ts1 echoed
            self._actions.append(Send(build_timesync(int(t * 1e9), msg.ts1)))
            return
        sent = self._timesync_pending.pop(int(msg.ts1), None)
        if sent is None:
            return  # not our request (or forgotten)
        t_send, mono_send = sent
        tc1_s = msg.tc1 * 1e-9
        self._boot_clock(tc1_s, mono)  # with no stream running, the only sign of a quick reboot
        self.clock.add_timesync(t_send, mono - mono_send, tc1_s)
        self.counters["timesync_samples"] += 1

    def _boot_clock(self, t_fc: float, mono: float) -> None:
        """A reading of the FC boot clock (s); one far behind the previous means a reboot."""
        last = self._last_fc_time
        if last is not None and t_fc < last - REBOOT_BACKSTEP_S:
            self._rebooted(f"boot clock went back from {last:.3f} s to {t_fc:.3f} s", mono)
        self._last_fc_time = t_fc

    def _rebooted(self, reason: str, mono: float) -> None:
        """The FC (probably) rebooted: a fresh clock and TIMESYNC requests, the rates again."""
        self.counters["fc_reboots"] += 1
        self.clock.reset()
        self._last_fc_time = None
        self._timesync_pending.clear()
        self.last_fc_heartbeat = mono
        self._actions.append(FcRebooted(reason))
        self._start_rates(mono)

    # -- rate requests ------------------------------------------------------------------------

    def _start_rates(self, mono: float) -> None:
        """(Re)start requesting every configured message rate: the first request is due now."""
        self._rates_requested = True
        self.rate_results = dict.fromkeys(self.rates_hz)
        self._unacked = dict(self.rates_hz)
        self._round = list(self._unacked)
        self._command = None
        self._next_ask = mono if self._round else None

    def _stop_rates(self) -> None:
        self._unacked = {}
        self._round = []
        self._command = None
        self._next_ask = None

    def _advance(self, mono: float) -> None:
        """After an answer or a request given up: the round's next request now, else another round in
        :data:`RATE_RETRY_S` if any rate is still unacknowledged."""
        if self._round:
            self._next_ask = mono
        elif self._unacked:
            self._next_ask = mono + RATE_RETRY_S
        else:
            self._next_ask = None

    def _rate_requests(self, mono: float) -> list[MavMessage]:
        """The rate request due at ``mono``: one sent again, or the next (of this round, or of a new one)."""
        command = self._command
        if command is not None and mono >= command.deadline:
            if command.attempt + 1 < ACK_ATTEMPTS:
                return [self._command_for(command.msg_id, command.attempt + 1, mono)]
            self._command = None  # unanswered: asked again in the next round
            self._advance(mono)
        if self._command is None and self._next_ask is not None and mono >= self._next_ask:
            self._next_ask = None
            if not self._round:
                self._round = list(self._unacked)
            if self._round:
                return [self._command_for(self._round.pop(0), 0, mono)]
        return []

    def _command_for(self, msg_id: int, attempt: int, mono: float) -> MavMessage:
        """SET_MESSAGE_INTERVAL for ``msg_id``, its ``attempt``-th send (``confirmation``), awaiting its ACK."""
        hz = self.rates_hz[msg_id]
        cmd = build_command_long_set_message_interval(self.system_id, self.fc_component_id, msg_id, 1e6 / hz)
        cmd.confirmation = attempt
        if attempt:
            self.counters["command_retries"] += 1
        self._command = _Command(msg_id, attempt, mono + ACK_TIMEOUT_S)
        return cmd

    def _command_ack(self, msg: MavMessage, mono: float) -> None:
        command = self._command
        if (
            command is None
            or msg.command != mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
            or msg.result == mavlink2.MAV_RESULT_IN_PROGRESS
            or msg.target_system not in (0, self.system_id)
            or msg.target_component not in (0, self.component_id)
        ):
            return
        self._command = None
        msg_id = command.msg_id
        result = int(msg.result)
        del self._unacked[msg_id]
        self.rate_results[msg_id] = result
        if result != mavlink2.MAV_RESULT_ACCEPTED:
            self._actions.append(RateRefused(msg_id, self.rates_hz[msg_id], result))
        self._advance(mono)
