"""``quadlocd demo``: the real daemon flying the built-in simulated vehicle, with a verdict.

The harness (:mod:`quadlocd.sim.harness`) simulates the ``demo`` flight (laps of the hall, IMU
at 100 Hz, a 10 s ultrasonic outage) and plays it, ``speedup`` times faster than real time,
through a fake flight controller on UDP 127.0.0.1, a fake Marvelmind hedgehog on a pty and a
fake SFM3000 bus, while :class:`~quadlocd.daemon.Daemon` runs against them exactly as
``quadlocd run`` would. The installation is calibrated first as an installer would do it: the
mass-flow bias and scale come from ``quadlocd calibrate flow`` on a simulated training flight. A
status line shows the flight; at the end the VISION_POSITION_ESTIMATE
messages the flight controller received are compared with the simulation's truth.

With ``--out DIR``: the daemon's recording (``DIR/recordings``), the truth (``truth.csv``), the
training flight (``training.tlog``), what the FC received as an estimate CSV (``vision.csv``,
interfaces.md section 3; ``quadlocd evaluate --truth DIR/truth.csv --estimate DIR/vision.csv``
reproduces the summary) and, with matplotlib installed, the plots of ``quadlocd evaluate --plots``.

Exit 0 when the daemon fed the flight controller (>= 90 % of the expected messages) with a
horizontal RMS error of at most 0.10 m while the beacons were heard, and the flight controller
reported our origin on each of its boots; 1 otherwise.
"""

from __future__ import annotations

import asyncio
import math
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from quadlocd.calibrate import calibrate_flow
from quadlocd.config import Config
from quadlocd.core.errors import QuadlocdError
from quadlocd.daemon import Daemon
from quadlocd.evaluation.evaluate_cmd import format_table
from quadlocd.evaluation.metrics import align, summarize
from quadlocd.evaluation.trajectory_csv import read_trajectory
from quadlocd.io.i2c import Bus
from quadlocd.io.sdnotify import Notifier
from quadlocd.logsetup import setup_logging
from quadlocd.pipeline.sinks import ESTIMATE_COLUMNS
from quadlocd.sim.harness import Harness, VisionReport, vision_report
from quadlocd.sim.scenario import load_scenario
from quadlocd.sim.simulate import installation_config, simulate_flight, write_recording, write_truth_csv

PASS_FRACTION = 0.90
"""Share of the expected VISION_POSITION_ESTIMATE messages the FC must receive."""
PASS_RMS_M = 0.10
"""Largest horizontal RMS error (m) of the received estimates while the beacons are heard."""


def training_calibration(seed: int, workdir: Path) -> tuple[float, float]:
    """The flow calibration ``(bias_mps, scale_factor)`` from the simulated ``training`` flight, made
    as an installer makes it (``quadlocd calibrate flow``, paper section 2.3.2)."""
    scenario = load_scenario("training")
    flight = simulate_flight(scenario, seed)
    path = workdir / "training.tlog"
    write_recording(flight.records, path)
    fit = calibrate_flow(path, installation_config(scenario))
    if fit.calibration is None:
        raise QuadlocdError(f"the training flight gave no flow calibration: {fit.reason}")
    return fit.calibration.bias_mps, fit.calibration.scale


def write_vision_csv(h: Harness, report: VisionReport, path: Path) -> None:
    """The estimates the FC received as an estimate CSV (times UNIX s, like the truth CSV)."""
    assert h.fc_log is not None
    speed = {r.msg.usec: r.msg for r in h.fc_log.speed}
    with path.open("w", encoding="utf-8") as f:
        f.write(ESTIMATE_COLUMNS.split(",std_vn")[0] + "\n")
        for r, outage in zip(h.fc_log.vision, report.in_outage, strict=True):
            m = r.msg
            v = speed.get(m.usec)
            vn, ve, vd = (v.x, v.y, v.z) if v is not None else (math.nan,) * 3
            c = m.covariance
            f.write(f"{m.usec * 1e-6:.6f},{m.x:.5f},{m.y:.5f},{m.z:.5f},{vn:.5f},{ve:.5f},{vd:.5f},"
                    f"{m.roll:.6f},{m.pitch:.6f},{m.yaw:.6f},{math.sqrt(c[0]):.5f},{math.sqrt(c[6]):.5f},"
                    f"{math.sqrt(c[11]):.5f},{int(outage)}\n")


async def _status(h: Harness, holder: list[Daemon]) -> None:
    """One status line per wall second on stderr (a terminal: rewritten in place)."""
    tty = sys.stderr.isatty()
    while True:
        await asyncio.sleep(1.0)
        if not holder or h.clock is None or h.fc_log is None:
            continue
        d = holder[0]
        t = h.clock() - h.start_unix_s
        sol = d.health.solution
        mode = "starting" if sol is None else str(sol.mode)
        std = "" if sol is None else f"  sigma {math.sqrt(float(sol.P[0, 0] + sol.P[1, 1])):.2f} m"
        err = ""
        if h.fc_log.vision:
            m = h.fc_log.vision[-1].msg
            tr = h.flight.truth
            tv = m.usec * 1e-6 - h.start_unix_s
            e = math.hypot(m.x - np.interp(tv, tr.t, tr.p_n[:, 0]), m.y - np.interp(tv, tr.t, tr.p_n[:, 1]))
            err = f"  error {e:.3f} m"
        line = f"flight {t:6.1f}/{h.duration_s:.0f} s  {mode:14s}{std}  to FC {len(h.fc_log.vision):5d}{err}"
        print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)


async def run_demo(duration_s: float, speedup: float, out: str | None, seed: int, scenario: str) -> int:
    """The ``demo`` subcommand; returns the exit code."""
    setup_logging("warning", "console")
    with tempfile.TemporaryDirectory(prefix="quadlocd-demo-") as tmp:
        workdir = Path(out) if out is not None else Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        started = time.perf_counter()
        print(f"calibrating the mass-flow sensor on the simulated training flight (seed {seed}) ...", file=sys.stderr)
        bias, scale = training_calibration(seed, workdir)
        print(f"  [flow] bias_mps = {bias:.4f}, scale_factor = {scale:.4f}", file=sys.stderr)
        print(f"simulating the '{scenario}' flight (seed {seed}) ...", file=sys.stderr)
        h = Harness(scenario, seed, workdir, speedup=speedup, duration_s=duration_s, flow_calibration=(bias, scale))
        cfg = h.config()
        print(f"flying {h.duration_s:.0f} s at {speedup:g}x: fake FC udp 127.0.0.1:{h.port}, hedgehog "
              f"{h.hedgehog_path}, SFM3000 on a fake bus; daemon recording to {cfg.recording.directory}",
              file=sys.stderr)
        holder: list[Daemon] = []

        async def daemon(c: Config, bus: Callable[[], Bus], stop: asyncio.Event) -> None:
            d = Daemon(c, bus_factory=bus, notifier=Notifier({}))
            holder.append(d)
            await d.run(stop)

        status = asyncio.get_running_loop().create_task(_status(h, holder))
        try:
            await h.run(daemon, cfg)
        finally:
            status.cancel()
        print(file=sys.stderr)
        return _verdict(h, holder[0], workdir, out is not None, cfg.output.vision_rate_hz, started)


def _verdict(h: Harness, d: Daemon, workdir: Path, keep: bool, rate_hz: float, started: float) -> int:
    report = vision_report(h, rate_hz)
    if report.received == 0:
        print("the flight controller received no VISION_POSITION_ESTIMATE", file=sys.stderr)
        return 1
    truth_csv, vision_csv = workdir / "truth.csv", workdir / "vision.csv"
    write_truth_csv(h.flight.truth, truth_csv, h.start_unix_s, 1)
    write_vision_csv(h, report, vision_csv)
    reference, est = read_trajectory(truth_csv), read_trajectory(vision_csv)
    alignment = align(reference, est)
    print("what the flight controller received, against the truth:")
    print(format_table(summarize(alignment)))
    rms_aided = report.rms(~report.in_outage)
    max_outage = float(np.max(report.horizontal_error_m[report.in_outage])) if report.in_outage.any() else math.nan
    lat = d.stats.latency_percentiles_ms()
    fraction = report.received / max(report.expected, 1)
    print(f"\nVISION_POSITION_ESTIMATE: {report.received} received of {report.expected} expected "
          f"({100 * fraction:.1f} %), {report.too_close} closer than 20 ms, reset_counter "
          f"{int(report.reset_counter[0])}..{int(report.reset_counter[-1])}")
    print(f"horizontal RMS {rms_aided:.3f} m with beacons ({int(np.count_nonzero(~report.in_outage))} epochs), max "
          f"{max_outage:.3f} m during and just after the ultrasonic outage")
    if lat is not None:
        print(f"daemon latency, IMU arrival to message sent: p50 {lat[0]:.2f} ms, p99 {lat[1]:.2f} ms")
    boots = 1 + (h.fc_log.reboots if h.fc_log is not None else 0)
    origin_ok = d.stats.origin_confirmed >= boots and not d.stats.origin_mismatch
    print(f"origin sent {d.stats.origin_sent}x, confirmed {d.stats.origin_confirmed}x for {boots} FC boot"
          f"{'s' if boots > 1 else ''}{'' if origin_ok else ' (NOT CONFIRMED)'}; STATUSTEXT "
          f"{d.stats.statustexts}; transitions: " + ", ".join(f"{k} {v}" for k, v in sorted(d.stats.notices.items())))
    if keep:
        try:
            from quadlocd.evaluation.plots import write_plots

            paths = write_plots(workdir, reference, est, alignment)
            print("plots: " + ", ".join(str(p) for p in paths))
        except Exception as exc:  # matplotlib is optional: say so, keep the verdict
            print(f"no plots: {exc}")
        print(f"files in {workdir}: recordings/, truth.csv, vision.csv")
    print(f"done in {time.perf_counter() - started:.0f} s")
    ok = fraction >= PASS_FRACTION and rms_aided <= PASS_RMS_M and origin_ok
    print("demo " + ("passed" if ok else f"FAILED (needs >= {100 * PASS_FRACTION:.0f} % of the messages, "
                                         f"RMS <= {PASS_RMS_M} m and the origin confirmed on every FC boot)"))
    return 0 if ok else 1
