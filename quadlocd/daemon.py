"""``quadlocd run``: the daemon's composition root.

config -> device sessions (flight controller, Marvelmind, SFM3000) -> the recorder and the
shared pipeline (:mod:`quadlocd.pipeline.run`, exactly as replay runs it) -> output predictor
-> VISION_POSITION_ESTIMATE / VISION_SPEED_ESTIMATE to the flight controller, STATUSTEXT and
log lines for every transition (:mod:`quadlocd.pipeline.health`), the doctor's checks of the flight
controller at each connection and reboot and continuously (:mod:`quadlocd.doctor.live`), the mode,
horizontal sigma and trust horizon as NAMED_VALUE_FLOAT at 1 Hz, a periodic health summary, and systemd
notifications.

Everything the pipeline sees is recorded first, in the same order: FC messages as received,
our own packets as sent (the TIMESYNC requests feed the FC clock estimate in replay as live),
device bytes as TUNNEL messages, all with the timestamps the recording stores (µs, low 2 bits
cleared, non-decreasing). A replay of the recording therefore reproduces the live estimates.

The sessions run in one asyncio TaskGroup; each reconnects on its own, so one device failing
never stops the others. :meth:`Daemon.run` returns when ``stop`` is set (SIGTERM/SIGINT in
:func:`main`), after flushing and fsyncing the recording, within a second.

systemd (``Type=notify``): READY=1 once the flight controller's IMU is streaming and the
filter has initialised (STATUS= tells what it waits for); WATCHDOG=1 every half watchdog
interval while the pipeline advances: the event loop runs, and whenever IMU data arrive the
estimator consumes them (a silent flight controller is a degraded mode, not a hang, and does
not trip the watchdog; a wedged pipeline does); STOPPING=1 at shutdown.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import signal
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
import structlog
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd import app
from quadlocd.config import Config
from quadlocd.core.errors import DeviceGoneError, InputError
from quadlocd.core.events import ImuEvent, SensorEvent, Source
from quadlocd.core.outputs import AidStatus, NavSolution
from quadlocd.devices.autopilot import AutopilotLink
from quadlocd.devices.marvelmind import MarvelmindSession
from quadlocd.devices.sfm3000 import Sfm3000Session
from quadlocd.doctor.checks import EXTNAV_RATES_HZ, origin_check
from quadlocd.doctor.live import FcChecks
from quadlocd.doctor.observation import Observation
from quadlocd.estimation.predictor import OutputPredictor
from quadlocd.io import clock
from quadlocd.io.i2c import Bus, open_bus
from quadlocd.io.sdnotify import Notifier
from quadlocd.pipeline.health import HealthMonitor, Notice
from quadlocd.pipeline.recorder import Recorder
from quadlocd.pipeline.vision import VisionOutput, VisionSettings
from quadlocd.protocols import mavlink
from quadlocd.protocols.mavlink_wire import (
    PAYLOAD_MARVELMIND,
    PAYLOAD_SFM3000,
    tunnel_packets,
)

_log = structlog.get_logger("quadlocd.daemon")

ORIGIN_RETRY_S: Final = 2.0
"""Until the FC reports our origin, send SET_GPS_GLOBAL_ORIGIN and ask for GPS_GLOBAL_ORIGIN this often, wall s."""
HOUSEKEEPING_S: Final = 0.1
"""Period of the health checks, wall s."""
LATENCY_SAMPLES: Final = 20_000
"""Latency samples kept (the newest, in a preallocated ring: memory stays flat), for the p50/p99 figures."""
GRAPH_HZ: Final = 1.0
"""NAMED_VALUE_FLOAT (``QL_MODE``, ``QL_HSIG``, ``QL_TRUST``) sends per second, on the estimation clock."""


def load_signing_key(path: str) -> bytes | None:
    """The 32-byte MAVLink signing key from ``path`` (64 hex digits), None for an empty path."""
    if not path:
        return None
    try:
        text = Path(path).read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the MAVLink signing key: {exc}") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise InputError(f"{path}: a MAVLink signing key is 64 hexadecimal digits (32 bytes)")
    return key


def requested_rates(cfg: Config) -> dict[int, float]:
    """Message id -> rate (Hz) to request from the FC (rates set to 0 are left alone)."""
    m = cfg.mavlink
    rates = {
        mavlink2.MAVLINK_MSG_ID_RAW_IMU: m.imu_rate_hz,
        mavlink2.MAVLINK_MSG_ID_SCALED_PRESSURE: m.pressure_rate_hz,
        mavlink2.MAVLINK_MSG_ID_ATTITUDE: m.attitude_rate_hz,
        mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
        # the land detector's state: zero-velocity updates only on the ground (docs/estimator.md)
        mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    }
    return {k: v for k, v in rates.items() if v > 0.0}


@dataclass
class DaemonStats:
    """What the daemon did: messages sent, latencies (s, arrival of an IMU sample to the message using it)."""

    vision_sent: int = 0
    send_errors: int = 0
    origin_sent: int = 0
    origin_confirmed: int = 0
    """Times the FC reported our origin: once per FC boot and per link (re)connection."""
    origin_mismatch: int = 0
    """Times the FC reported an origin other than ours."""
    statustexts: int = 0
    graph_sends: int = 0
    """NAMED_VALUE_FLOAT datagrams sent (each with every value)."""
    notices: Counter[str] = field(default_factory=Counter)
    latencies_s: np.ndarray = field(default_factory=lambda: np.zeros(LATENCY_SAMPLES))
    latency_count: int = 0

    def add_latency(self, seconds: float) -> None:
        self.latencies_s[self.latency_count % LATENCY_SAMPLES] = seconds
        self.latency_count += 1

    def latency_percentiles_ms(self) -> tuple[float, float] | None:
        """(p50, p99) in ms over the newest samples, None before any message."""
        n = min(self.latency_count, LATENCY_SAMPLES)
        if n == 0:
            return None
        p50, p99 = np.percentile(self.latencies_s[:n] * 1e3, [50, 99])
        return float(p50), float(p99)


class Daemon:
    """The live daemon for one validated config (module docstring).

    ``bus_factory`` opens the SFM3000's I2C bus (default ``/dev/i2c-<[flow] bus>``);
    ``notifier`` talks to systemd (default from the environment); ``observer`` sees every filter
    solution (tests, benchmarks).
    """

    def __init__(self, cfg: Config, *, bus_factory: Callable[[], Bus] | None = None,
                 notifier: Notifier | None = None, observer: Callable[[NavSolution], None] | None = None) -> None:
        self.cfg = cfg
        self._observer = observer
        self.stats = DaemonStats()
        self.notifier = notifier if notifier is not None else Notifier()
        key = load_signing_key(cfg.mavlink.signing_key_file)
        rec = cfg.recording
        self.recorder = Recorder(rec.directory, max_file_bytes=rec.max_file_mb * 1_000_000,
                                 max_total_bytes=rec.max_total_mb * 1_000_000,
                                 flush_interval_s=rec.flush_interval_s, max_file_s=rec.max_file_s) \
            if rec.enabled else None
        self._tunnel_seq = 0
        self.pipeline = app.pipeline(cfg, on_solution=self._on_solution, on_status=self._on_status,
                                     on_event=self._on_event)
        self.predictor = OutputPredictor(self.pipeline.estimator.p.ins)
        out = cfg.output
        self.vision = VisionOutput(VisionSettings(out.vision_rate_hz, out.speed_estimate, out.max_position_std_m,
                                                  out.max_solution_age_s))
        expected: set[str] = {Source.IMU, Source.BARO, Source.MAG}
        if cfg.marvelmind.enabled:
            expected.add(Source.MARVELMIND)
        if cfg.flow.enabled:
            expected.add(Source.FLOW)
        self.health = HealthMonitor(expected, out.max_position_std_m)
        self.link = AutopilotLink(
            cfg.mavlink.url, cfg.mavlink.baud, cfg.mavlink.system_id, cfg.mavlink.component_id,
            self._on_fc_message, key, rates_hz={**requested_rates(cfg), **EXTNAV_RATES_HZ}, on_sent=self._on_sent,
            on_fc_reboot=self._on_fc_reboot, on_link_up=self._on_link_up,
        )
        self.checks = FcChecks(cfg, self.link, requested_rates(cfg), self._notify)
        """The doctor's checks on this link (parameters, origin, streams, external navigation)."""
        self._next_graph = 0.0
        self.marvelmind = MarvelmindSession(cfg.marvelmind.port, cfg.marvelmind.baud, self._on_marvelmind_bytes,
                                            _ignore, cfg.marvelmind.latency_ms * 1e-3, decode=False,
                                            decoder=self.pipeline.decoder.marvelmind) \
            if cfg.marvelmind.enabled else None
        fl = cfg.flow
        self.flow = Sfm3000Session(bus_factory or functools.partial(open_bus, fl.bus), fl.address, fl.rate_hz, 1,
                                   fl.offset, fl.scale, self._on_flow_read, _ignore) if fl.enabled else None
        self.ready = False
        self._last_usec = 0
        self._arrival_monotonic = 0.0
        self._imu_in = 0
        self._imu_fused = 0
        self._origin_confirmed = False
        """The FC reported its origin this boot (ours or not: :attr:`_origin_ours`)."""
        self._origin_ours = False
        m = self._origin_message()
        self._origin_e7 = (m.latitude, m.longitude, m.altitude)
        """Our ``[origin]`` as SET_GPS_GLOBAL_ORIGIN carries it: degE7, degE7, mm."""
        self._next_origin = 0.0
        self._home_sent = False
        self._pending_solution: NavSolution | None = None
        """The newest solution not yet given to the predictor (see ``_on_event``)."""

    # -- inputs (all on the event loop) -----------------------------------------------------

    def _stamp(self, t: float) -> float:
        """``t`` (UNIX s) as the recording stores it: whole µs, low 2 bits cleared, never decreasing.

        The pipeline gets the same times as the recording, so its replay reproduces the live run
        exactly (arrival stamps of a batch can precede a send stamped during its processing).
        """
        usec = max(round(t * 1e6) & ~3, self._last_usec)
        self._last_usec = usec
        return usec * 1e-6

    def _record(self, t: float, packet: bytes) -> None:
        if self.recorder is not None:
            self.recorder.write(t, packet)

    def _on_fc_message(self, t: float, msg: mavlink.MavMessage, raw: bytes) -> None:
        self._arrival_monotonic = time.monotonic()
        t = self._stamp(t)
        self._record(t, raw)
        if msg.get_srcComponent() == self.link.fc_component_id and msg.get_srcSystem() == self.cfg.mavlink.system_id:
            self.checks.on_message(t, msg)
        if msg.get_type() == "GPS_GLOBAL_ORIGIN" and not self._origin_confirmed:
            self._fc_origin(msg)
        self.pipeline.feed_packet(t, raw)  # as replay feeds the recorded packet (False: a type it does not read)

    def _fc_origin(self, msg: mavlink.MavMessage) -> None:
        """The FC's GPS_GLOBAL_ORIGIN (degE7, mm): ours (confirmed for this boot), or another one, which
        ArduPilot keeps until it reboots (our NED estimates would then be read from the wrong point)."""
        if msg.get_srcSystem() != self.cfg.mavlink.system_id or msg.get_srcComponent() != self.link.fc_component_id:
            return
        self._origin_confirmed = True
        check = origin_check(Observation(origin=(msg.latitude, msg.longitude, msg.altitude)), self.cfg)
        self._origin_ours = check.status == "ok"
        fields = {"lat": msg.latitude * 1e-7, "lon": msg.longitude * 1e-7, "alt_m": msg.altitude * 1e-3}
        if self._origin_ours:
            self.stats.origin_confirmed += 1
            _log.info("flight controller origin set", **fields)
            return
        self.stats.origin_mismatch += 1
        self._notify(Notice(2, f"QL: {check.brief}", "flight controller origin differs",
                            {**fields, "expected": self._origin_e7, "fix": check.fix}))

    def _origin_message(self) -> mavlink.MavMessage:
        o = self.cfg.origin
        return mavlink.build_set_gps_global_origin(self.cfg.mavlink.system_id, o.lat_deg, o.lon_deg, o.alt_m,
                                                   round(clock.now() * 1e6))

    def _on_sent(self, t: float, packet: bytes) -> None:
        t = self._stamp(t)
        self._record(t, packet)
        self.pipeline.feed_packet(t, packet)  # our TIMESYNC requests time the FC clock

    def _record_tunnel(self, t: float, kind: int, data: bytes) -> None:
        """Record device bytes as TUNNEL packets of our own ids (their own sequence numbers)."""
        if self.recorder is None:
            return
        m = self.cfg.mavlink
        packets = tunnel_packets(self._tunnel_seq, m.system_id, m.component_id, kind, data)
        self._tunnel_seq = (self._tunnel_seq + len(packets)) % 256
        for packet in packets:
            self.recorder.write(t, packet)

    def _on_marvelmind_bytes(self, t: float, data: bytes) -> None:
        self._arrival_monotonic = time.monotonic()
        t = self._stamp(t)
        self._record_tunnel(t, PAYLOAD_MARVELMIND, data)
        self.pipeline.feed_device(t, PAYLOAD_MARVELMIND, data)

    def _on_flow_read(self, t: float, raw3: bytes) -> None:
        self._arrival_monotonic = time.monotonic()
        t = self._stamp(t)
        self._record_tunnel(t, PAYLOAD_SFM3000, raw3)
        self.pipeline.feed_device(t, PAYLOAD_SFM3000, raw3)

    def _on_link_up(self) -> None:
        """A (new) connection found the FC: it may have rebooted meanwhile, so ask for its origin again and check
        its parameters."""
        self._forget_origin()
        self.checks.new_episode()

    def _forget_origin(self) -> None:
        self._origin_confirmed = False
        self._origin_ours = False
        self._home_sent = False
        self._next_origin = 0.0

    def _on_fc_reboot(self, reason: str) -> None:
        self._forget_origin()
        self.checks.new_episode()
        self._notify(Notice(4, "QL: FC rebooted, resending origin", "flight controller reboot", {"reason": reason}))

    # -- pipeline outputs -------------------------------------------------------------------

    def _on_event(self, ev: SensorEvent) -> None:
        self.health.event(ev)
        if not isinstance(ev, ImuEvent):
            return
        self._imu_in += 1
        sol = self._pending_solution
        if sol is not None and (self.vision.due(ev.t) or not self.predictor.active):
            # The predictor needs only the newest solution, and only when a message may go out:
            # corrections at the output rate, not at every solution (the result is the same).
            self._pending_solution = None
            est = self.pipeline.estimator
            self.predictor.correct(sol, est.state.b_g, est.state.b_a)
        pred = self.predictor.imu(ev)
        if pred is None:
            return
        messages = self.vision.prediction(pred)
        for notice in self.health.output(self.vision.withheld_reason):
            self._notify(notice)
        if not messages:
            return
        try:
            self.link.send_many(messages)
        except DeviceGoneError:
            self.stats.send_errors += 1
            return
        self.stats.vision_sent += 1
        self.stats.add_latency(time.monotonic() - self._arrival_monotonic)
        vpe = messages[0]
        self.checks.sent_estimate(vpe.usec * 1e-6, (vpe.x, vpe.y, vpe.z))

    def _on_solution(self, sol: NavSolution, in_outage: bool) -> None:
        del in_outage
        self._imu_fused += 1
        self._pending_solution = sol
        self.vision.update(sol)
        if self._observer is not None:
            self._observer(sol)
        for notice in self.health.solution_out(sol):
            self._notify(notice)

    def _on_status(self, aid: AidStatus) -> None:
        for notice in self.health.status(aid):
            self._notify(notice)

    def _notify(self, notice: Notice) -> None:
        """Log a transition once and tell the ground station."""
        self.stats.notices[notice.event] += 1
        level = "warning" if notice.severity <= 4 else "info"
        getattr(_log, level)(notice.event, **notice.fields)
        if not self.cfg.output.statustext:
            return
        try:
            self.link.send_many(mavlink.build_statustext(notice.severity, notice.text))
            self.stats.statustexts += 1
        except DeviceGoneError:
            pass

    # -- housekeeping -----------------------------------------------------------------------

    def _origin(self) -> None:
        """Until the FC reports its origin, send ours and ask for the FC's; then home once.

        ArduPilot takes an origin once per boot and announces it once, so the announcement alone can be
        lost for good (a datagram dropped); asking (MAV_CMD_REQUEST_MESSAGE) is answered every time once an
        origin is set, and tells whether it is ours.
        """
        if not self.cfg.output.send_origin or not self.link.fc_alive:
            return
        o = self.cfg.origin
        now = time.monotonic()
        try:
            if not self._origin_confirmed and now >= self._next_origin:
                self._next_origin = now + ORIGIN_RETRY_S
                m = self.cfg.mavlink
                self.link.send_many((self._origin_message(), mavlink.build_command_long_request_message(
                    m.system_id, self.link.fc_component_id, mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)))
                self.stats.origin_sent += 1
            elif self._origin_confirmed and self._origin_ours and not self._home_sent:
                self._home_sent = True
                self.link.send(mavlink.build_command_long_do_set_home(self.cfg.mavlink.system_id, 1, o.lat_deg,
                                                                      o.lon_deg, o.alt_m))
        except DeviceGoneError:
            pass

    def _graph(self, now: float) -> None:
        """NAMED_VALUE_FLOAT at :data:`GRAPH_HZ` (estimation time ``now``, s): mode, horizontal sigma, trust horizon
        (:meth:`HealthMonitor.graph_values`), stamped with the FC's boot clock as we estimate it (0 before that)."""
        if now < self._next_graph or not self.link.fc_alive:
            return
        period = 1.0 / GRAPH_HZ
        self._next_graph += period  # the cadence kept across the housekeeping loop's coarser steps
        if self._next_graph <= now:
            self._next_graph = now + period
        offset = self.link.offset_s
        boot_ms = 0 if offset is None else max(0, round((now - offset) * 1e3))
        max_age_s = self.cfg.output.max_solution_age_s + self.cfg.estimator.fusion_horizon_ms * 1e-3
        try:
            self.link.send_many([mavlink.build_named_value_float(boot_ms, name, value)
                                 for name, value in self.health.graph_values(now, max_age_s)])
            self.stats.graph_sends += 1
        except DeviceGoneError:
            pass

    def summary(self) -> dict[str, object]:
        """The health summary: rates, counts, clock, mode, output, devices, recorder."""
        h = self.health
        sol = h.solution
        lat = self.stats.latency_percentiles_ms()
        devices = {"mavlink": self.link.health}
        if self.marvelmind is not None:
            devices["marvelmind"] = self.marvelmind.health
        if self.flow is not None:
            devices["sfm3000"] = self.flow.health
        return {
            "mode": None if sol is None else str(sol.mode),
            "std_h_m": None if sol is None else round(math.sqrt(float(sol.P[0, 0] + sol.P[1, 1])), 3),
            "sending": h.sending, "withheld": self.vision.withheld_reason, "vision_sent": self.stats.vision_sent,
            "events": dict(h.events), "fused": dict(h.fused), "rejected": dict(h.rejected),
            "lost": sorted(h.lost),
            "clock_offset_s": None if self.link.offset_s is None else round(self.link.offset_s, 6),
            "clock_rtt_ms": None if self.link.clock_quality.rtt_s is None
            else round(self.link.clock_quality.rtt_s * 1e3, 2),
            "latency_ms_p50_p99": None if lat is None else [round(lat[0], 2), round(lat[1], 2)],
            "devices": {k: d.state.value for k, d in devices.items()},
            "recorded": None if self.recorder is None else self.recorder.stats.records,
            "resets": self.pipeline.estimator.reset_counter,
            "fc_problems": sorted(self.checks.problems.active),
        }

    async def _housekeeping(self) -> None:
        next_summary = time.monotonic() + self.cfg.output.health_interval_s
        watchdog = self.notifier.watchdog_s
        next_watchdog = time.monotonic()
        imu_seen = self._imu_in
        fused_seen = self._imu_fused
        self.notifier.notify(STATUS="waiting for the flight controller's IMU")
        while True:
            await asyncio.sleep(HOUSEKEEPING_S)
            now = time.monotonic()
            t = clock.now()
            for notice in self.health.tick(t, self.pipeline.decoder.heard):
                self._notify(notice)
            self._origin()
            self.checks.tick(t, self.health.sending is True)
            self._graph(t)
            if not self.ready and self.pipeline.estimator.initialised:
                self.ready = True
                self.notifier.notify(READY=1, STATUS="filter initialised")
                _log.info("ready", mode=str(self.pipeline.estimator.mode))
            if watchdog is not None and now >= next_watchdog:
                stuck = self._imu_in > imu_seen and self._imu_fused == fused_seen and self.ready
                if not stuck:
                    self.notifier.notify(WATCHDOG=1)
                imu_seen, fused_seen = self._imu_in, self._imu_fused
                next_watchdog = now + watchdog / 2.0
            if now >= next_summary:
                next_summary = now + self.cfg.output.health_interval_s
                _log.info("health", **self.summary())

    # -- lifetime ---------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> None:
        """Run until ``stop`` is set; then close everything, the recording last (flushed, fsynced)."""
        if self.recorder is not None:
            self.recorder.open()
        _log.info("starting", mavlink=self.cfg.mavlink.url,
                  marvelmind=self.cfg.marvelmind.port if self.marvelmind else None,
                  sfm3000=f"i2c-{self.cfg.flow.bus}@0x{self.cfg.flow.address:02x}" if self.flow else None,
                  recording=str(self.recorder.current_path) if self.recorder else None)
        try:
            async with asyncio.TaskGroup() as group:
                tasks = [group.create_task(self.link.run(), name="mavlink"),
                         group.create_task(self._housekeeping(), name="housekeeping"),
                         group.create_task(self.checks.run(), name="fc checks")]
                if self.marvelmind is not None:
                    tasks.append(group.create_task(self.marvelmind.run(), name="marvelmind"))
                if self.flow is not None:
                    tasks.append(group.create_task(self.flow.run(), name="sfm3000"))
                await stop.wait()
                self.notifier.notify(STOPPING=1, STATUS="stopping")
                for task in tasks:
                    task.cancel()
        finally:
            if self.recorder is not None:
                await asyncio.to_thread(self.recorder.close)
            _log.info("stopped", **self.summary())
            self.notifier.close()


def _ignore(_: object) -> None:
    """The sessions' decoded events are not used: the pipeline decodes the same bytes (recorded order)."""


SIM_CLOCK_ENV: Final = "QUADLOCD_SIM_CLOCK"
"""Environment variable ``START_UNIX_S:SPEEDUP:WALL_T0``: run on a simulator's sped-up clock, which
reads ``START_UNIX_S`` at UNIX wall time ``WALL_T0`` (docs/daemon.md)."""


def sim_clock(spec: str) -> clock.ScaledClock:
    """The clock of :data:`SIM_CLOCK_ENV`, e.g. ``1767225600.0:10:1797000000.0``."""
    try:
        start, speedup, wall_t0 = (float(x) for x in spec.split(":"))
        return clock.ScaledClock(start, speedup, wall_t0)
    except ValueError:
        raise InputError(f"{SIM_CLOCK_ENV}={spec!r}: expected START_UNIX_S:SPEEDUP:WALL_T0 with SPEEDUP > 0") \
            from None


async def main(cfg: Config, sim_clock_spec: str | None = None) -> int:
    """The daemon until SIGTERM/SIGINT; the exit code. ``sim_clock_spec``: see :data:`SIM_CLOCK_ENV`."""
    if sim_clock_spec:
        clock.install(sim_clock(sim_clock_spec))
        _log.warning("running on a simulator clock", spec=sim_clock_spec)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    daemon = Daemon(cfg)
    try:
        await daemon.run(stop)
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(Exception):
                loop.remove_signal_handler(sig)
    return 0
