"""The simulated vehicle harness: one simulated flight driving a fake flight controller, a fake
Marvelmind hedgehog and a fake SFM3000 bus, in real time or sped up, around the real daemon.

:class:`Harness` simulates the flight (:func:`quadlocd.sim.simulate.simulate_flight`), writes
nothing to hardware and talks only to 127.0.0.1: the FC over UDP to the daemon's ``udpin``
port, the hedgehog through a pty, the SFM3000 as an in-process bus. Its clock
(:class:`~quadlocd.io.clock.ScaledClock`, installed as the daemon's time base for the run)
starts at the flight's first truth sample, so estimates compare with the truth directly.
:meth:`Harness.config` is the daemon config of the simulated installation (the installation
that ``quadlocd simulate --config-out`` describes, plus the loopback endpoints and, when given,
the flow calibration ``(bias_mps, scale_factor)`` an installer got from ``quadlocd calibrate flow``);
:meth:`Harness.run` runs the fakes and, when given one, a daemon in-process (the composition
roots pass :class:`quadlocd.daemon.Daemon`; the harness itself imports no daemon);
:func:`vision_report` measures what reached the FC against the truth.

Faults (:class:`HarnessFaults`, times in flight seconds) come on top of the scenario's own
(ultrasonic outages, serial garbage, FC reboots): the hedgehog unplugged, I2C errors, the FC
link lost.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import socket
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from quadlocd.config import Config, config_from_dict
from quadlocd.io import clock
from quadlocd.io.clock import ScaledClock
from quadlocd.io.i2c import Bus
from quadlocd.sim.fake_devices import FakeHedgehog, FakeSfm3000Bus
from quadlocd.sim.fake_fc import FakeFlightController, FcLog
from quadlocd.sim.fake_params import EXTERNALNAV_PARM, FakeParameters
from quadlocd.sim.recording import RecordStats, marvelmind_stream
from quadlocd.sim.scenario import Scenario, load_scenario
from quadlocd.sim.simulate import Flight, installation_config, simulate_flight

Array = NDArray[np.float64]
DaemonRunner = Callable[[Config, Callable[[], Bus], asyncio.Event], Awaitable[None]]
"""Runs a daemon with a config and an I2C bus factory until the event is set."""


@dataclass(frozen=True)
class HarnessFaults:
    """Faults added by the harness: windows ``(start, end)`` in flight seconds."""

    marvelmind_unplugged: list[tuple[float, float]] = field(default_factory=list)
    i2c_errors: list[tuple[float, float]] = field(default_factory=list)
    fc_link_loss: list[tuple[float, float]] = field(default_factory=list)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now."""
    return _free_port(socket.SOCK_DGRAM)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    return _free_port(socket.SOCK_STREAM)


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Harness:
    """The simulated vehicle around a daemon (module docstring); ``flight``: an already simulated flight
    of ``scenario`` and ``seed`` (saves simulating it again); ``wall_clock``: the flight starts at the
    computer's UNIX time when :meth:`run` starts (for a daemon in another process, on ``time.time()``;
    use ``speedup`` 1); ``wall_t0``: the UNIX wall time at which the flight starts (the harness clock
    counts on ``time.time()``, to be shared with a daemon in another process); ``drop_origin_replies``: the
    fake FC loses its first so many GPS_GLOBAL_ORIGIN replies; ``fc_tcp``: the fake FC serves TCP (as SITL does),
    the daemon connects to it; ``fc_params``: the fake FC's parameters (default: ArduCopter's with
    configs/ardupilot-externalnav.parm loaded, a vehicle set up for quadlocd); ``fc_stream_caps_hz``: message
    name -> the highest rate the fake FC sends it at (an under-delivered stream)."""

    def __init__(self, scenario: Scenario | str, seed: int, workdir: Path, *, speedup: float = 4.0,
                 duration_s: float | None = None, faults: HarnessFaults | None = None,
                 signing_key: bytes | None = None, flow: bool = True, port: int | None = None,
                 flow_calibration: tuple[float, float] | None = None, flight: Flight | None = None,
                 wall_clock: bool = False, wall_t0: float | None = None, drop_origin_replies: int = 0,
                 fc_tcp: bool = False, fc_params: FakeParameters | None = None,
                 fc_stream_caps_hz: dict[str, float] | None = None) -> None:
        self.scenario = load_scenario(scenario) if isinstance(scenario, str) else scenario
        self.seed = seed
        self.workdir = workdir
        self.speedup = speedup
        self.faults = faults or HarnessFaults()
        self.signing_key = signing_key
        self.flow = flow
        self.flow_calibration = flow_calibration
        self.wall_clock = wall_clock
        self.wall_t0 = wall_t0
        self.drop_origin_replies = drop_origin_replies
        self.fc_tcp = fc_tcp
        self.fc_params = fc_params if fc_params is not None else FakeParameters(parm_texts=[EXTERNALNAV_PARM])
        self.fc_stream_caps_hz = fc_stream_caps_hz
        self.port = (free_tcp_port() if fc_tcp else free_udp_port()) if port is None else port
        self.flight: Flight = simulate_flight(self.scenario, seed) if flight is None else flight
        end = float(self.flight.truth.t[-1])
        self.duration_s = end if duration_s is None else min(duration_s, end)
        self.hedgehog_path = workdir / "hedgehog"
        self.fc_log: FcLog | None = None
        self.fc: FakeFlightController | None = None
        self.clock: ScaledClock | None = None
        self.hedgehog: FakeHedgehog | None = None
        self.bus: FakeSfm3000Bus | None = None

    @property
    def start_unix_s(self) -> float:
        return self.scenario.timing.start_unix_s

    def config(self) -> Config:
        """The daemon config for this harness: the simulated installation on loopback endpoints."""
        data = installation_config(self.scenario).model_dump()
        data["mavlink"]["url"] = f"tcp:127.0.0.1:{self.port}" if self.fc_tcp else f"udpin:127.0.0.1:{self.port}"
        data["marvelmind"]["port"] = str(self.hedgehog_path)
        data["flow"]["enabled"] = self.flow
        if self.flow_calibration is not None:
            data["flow"]["bias_mps"], data["flow"]["scale_factor"] = self.flow_calibration
        data["recording"]["directory"] = str(self.workdir / "recordings")
        data["recording"]["flush_interval_s"] = 0.5
        if self.signing_key is not None:
            key_file = self.workdir / "signing.key"
            key_file.write_text(self.signing_key.hex() + "\n", encoding="ascii")
            data["mavlink"]["signing_key_file"] = str(key_file)
        return config_from_dict({k: _tuples_to_lists(v) for k, v in data.items()}, "harness config")

    async def run(self, daemon: DaemonRunner | None = None, cfg: Config | None = None) -> None:
        """Run the fakes over the flight, and ``daemon`` in-process with ``cfg`` (default :meth:`config`)."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        cfg = cfg or self.config()
        # The FC's stream is packed before the flight clock starts (it would otherwise start with a burst).
        fc = FakeFlightController(self.flight, self.port, t_end_s=self.duration_s, signing_key=self.signing_key,
                                  link_loss=self.faults.fc_link_loss, drop_origin_replies=self.drop_origin_replies,
                                  tcp=self.fc_tcp, params=self.fc_params, stream_caps_hz=self.fc_stream_caps_hz)
        self.fc, self.fc_log = fc, fc.log
        rng = np.random.default_rng(np.random.SeedSequence(self.seed).spawn(4)[3])
        reads = marvelmind_stream(self.scenario, self.flight.sensors, rng, RecordStats())
        if self.wall_clock:
            timing = self.scenario.timing.model_copy(update={"start_unix_s": time.time()})
            self.scenario = self.scenario.model_copy(update={"timing": timing})
            self.flight = dataclasses.replace(self.flight, scenario=self.scenario)
        self.clock = ScaledClock(self.start_unix_s, self.speedup, self.wall_t0)
        previous = clock.install(self.clock)
        flight = self.flight
        self.hedgehog = FakeHedgehog(reads, self.clock, self.start_unix_s, self.hedgehog_path,
                                     unplugged=self.faults.marvelmind_unplugged, t_end_s=self.duration_s)
        self.bus = FakeSfm3000Bus(flight.sensors.flow_t, flight.sensors.flow_raw, self.clock, self.start_unix_s,
                                  address=cfg.flow.address, error_windows=self.faults.i2c_errors)
        stop = asyncio.Event()
        self.hedgehog.plug()  # the port exists before the daemon opens it, as a device plugged in at boot
        try:
            async with asyncio.TaskGroup() as group:
                running = None
                if daemon is not None:
                    running = group.create_task(_awaited(daemon(cfg, self.bus.open, stop)), name="daemon")
                    await asyncio.sleep(0.05)  # the daemon's socket is up before the FC speaks
                hedgehog = group.create_task(self.hedgehog.run(), name="hedgehog")
                await fc.run(self.clock)
                stop.set()
                if running is not None:
                    await running  # stopped before its devices vanish
                hedgehog.cancel()
        finally:
            clock.install(previous)


async def _awaited(job: Awaitable[None]) -> None:
    await job


def _tuples_to_lists(value: object) -> object:
    if isinstance(value, dict):
        return {k: _tuples_to_lists(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_tuples_to_lists(v) for v in value]
    return value


@dataclass(frozen=True)
class VisionReport:
    """What reached the FC, against the truth. Times are flight seconds; errors m; rates Hz."""

    t: Array
    horizontal_error_m: Array
    std_h_m: Array
    reset_counter: NDArray[np.int64]
    in_outage: NDArray[np.bool_]
    received: int
    expected: int
    too_close: int
    latency_ms: Array
    """Arrival at the FC minus the message's ``usec`` (measurement instant), ms."""

    def rms(self, mask: NDArray[np.bool_]) -> float:
        e = self.horizontal_error_m[mask]
        return float(np.sqrt(np.mean(e**2))) if len(e) else math.nan


def vision_report(h: Harness, rate_hz: float, settle_s: float = 5.0) -> VisionReport:
    """Compare the VISION_POSITION_ESTIMATEs the fake FC received with the truth at their ``usec``.

    ``expected``: messages at ``rate_hz`` from the first received one to the end of the flight
    (less the scenario's FC reboot gaps); ``in_outage``: inside an ultrasonic outage or an
    unplugged window, or within ``settle_s`` after one.
    """
    assert h.fc_log is not None
    vis = h.fc_log.vision
    tr = h.flight.truth
    t = np.array([r.msg.usec * 1e-6 - h.start_unix_s for r in vis])
    p = np.array([[r.msg.x, r.msg.y, r.msg.z] for r in vis]).reshape(-1, 3)
    cov = np.array([[r.msg.covariance[0], r.msg.covariance[6]] for r in vis]).reshape(-1, 2)
    truth_n = np.interp(t, tr.t, tr.p_n[:, 0])
    truth_e = np.interp(t, tr.t, tr.p_n[:, 1])
    err = np.hypot(p[:, 0] - truth_n, p[:, 1] - truth_e)
    windows = list(h.scenario.faults.ultrasonic_outages) + list(h.faults.marvelmind_unplugged)
    outage = np.zeros(len(t), dtype=bool)
    for a, b in windows:
        outage |= (t >= a) & (t < b + settle_s)
    gaps = sum(r.gap_s for r in h.scenario.faults.fc_reboots) + sum(b - a for a, b in h.faults.fc_link_loss)
    expected = round((h.duration_s - t[0] - gaps) * rate_hz) if len(t) else 0
    lat = np.array([(r.t - r.msg.usec * 1e-6) * 1e3 / h.speedup for r in vis])
    return VisionReport(t=t, horizontal_error_m=err, std_h_m=np.sqrt(cov[:, 0] + cov[:, 1]),
                        reset_counter=np.array([r.msg.reset_counter for r in vis], dtype=np.int64),
                        in_outage=outage, received=len(vis), expected=expected, too_close=h.fc_log.too_close,
                        latency_ms=lat)
