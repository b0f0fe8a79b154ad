"""The daemon under the simulated vehicle: CPU share, latency and resident memory (issue #7).

    python bench/daemon_load.py                                   # 120 s of paper-1 in real time
    python bench/daemon_load.py --laps 36 --duration 1800 --speedup 10   # 30 minutes, sped up: memory
    python bench/daemon_load.py --duration 60 --profile /tmp/daemon.prof  # the daemon under cProfile

The daemon runs as its own process (``quadlocd run``, on the harness's clock through
QUADLOCD_SIM_CLOCK when sped up), the simulated vehicle (fake FC on UDP 127.0.0.1, hedgehog on
a pty) in this one; the SFM3000 is off (it needs the in-process fake bus). Measured from outside:
the daemon's CPU time (/proc/PID/stat) and resident memory (/proc/PID/status, every wall second);
from its final log line: the latency from an IMU message's arrival to the VISION_POSITION_ESTIMATE
that carries it (p50, p99, wall ms); from the fake FC: the delay from the message's measurement
time (usec) to its arrival at the FC (what VISO_DELAY_MS should be set to), wall ms. Also the
CPU time of each of the daemon's threads (/proc/PID/task/*/stat), its context switches per
second (voluntary: wake-ups; /proc/PID/status), and how busy the rest of the machine was
(/proc/stat less the daemon and this process): other work on the shared cores makes the same
work cost more CPU time, so compare runs made under similar load.

``--profile PATH`` runs the daemon under cProfile (``python -m cProfile -o PATH -m quadlocd run``;
the profile, of the event-loop thread only, is written when it exits on SIGTERM; read it with
``python -m pstats PATH``). cProfile slows the daemon down: its CPU share is then not the figure.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import machine, scenario_dict

from quadlocd.config import dump_toml
from quadlocd.daemon import SIM_CLOCK_ENV
from quadlocd.sim.harness import Harness, vision_report
from quadlocd.sim.scenario import scenario_from_dict

TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def thread_cpu_s(pid: int) -> dict[str, tuple[float, float]]:
    """(user, system) CPU time (s) of each thread, by ``name/tid`` (/proc/PID/task/TID/stat)."""
    out: dict[str, tuple[float, float]] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):  # a thread that just ended
            comm, rest = (task / "stat").read_text().rsplit(")", 1)
            fields = rest.split()
            out[f"{comm.split('(', 1)[1]}/{task.name}"] = (int(fields[11]) / TICK, int(fields[12]) / TICK)
    return out


def ctxt_switches(pid: int) -> tuple[int, int]:
    """(voluntary, involuntary) context switches of the whole process so far."""
    values = dict(line.split(":\t") for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                  if "ctxt_switches" in line)
    return int(values["voluntary_ctxt_switches"]), int(values["nonvoluntary_ctxt_switches"])


def machine_busy_s() -> float:
    """CPU time (s) all cores spent busy so far (/proc/stat: everything but idle and iowait)."""
    fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    return (sum(fields[:8]) - fields[3] - fields[4]) / TICK


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


async def measure(h: Harness, config: Path, speedup: float, profile: str | None) -> dict[str, object]:
    wall_t0 = time.time() + 4.0  # the daemon is up before the flight starts
    h.wall_t0 = wall_t0
    env = dict(os.environ)
    if speedup != 1.0:
        env[SIM_CLOCK_ENV] = f"{h.start_unix_s}:{speedup}:{wall_t0}"
    else:
        h.wall_clock = True
    python = [sys.executable, "-m", "cProfile", "-o", profile] if profile else [sys.executable]
    proc = await asyncio.create_subprocess_exec(*python, "-m", "quadlocd", "run", "--config", str(config),
                                                stderr=asyncio.subprocess.PIPE, env=env)
    assert proc.stderr is not None
    lines: list[bytes] = []

    async def drain() -> None:
        assert proc.stderr is not None
        async for line in proc.stderr:
            lines.append(line)

    reader = asyncio.get_running_loop().create_task(drain())
    await asyncio.sleep(max(0.0, wall_t0 - time.time()))
    rss: list[tuple[float, float]] = []

    async def sample() -> None:
        while True:
            rss.append((time.time() - wall_t0, rss_mb(proc.pid)))
            await asyncio.sleep(1.0)

    sampler = asyncio.get_running_loop().create_task(sample())
    cpu0, w0, threads0, ctx0 = cpu_s(proc.pid), time.monotonic(), thread_cpu_s(proc.pid), ctxt_switches(proc.pid)
    busy0, own0 = machine_busy_s(), time.process_time()
    await h.run()
    cpu1, w1, threads1, ctx1 = cpu_s(proc.pid), time.monotonic(), thread_cpu_s(proc.pid), ctxt_switches(proc.pid)
    busy1, own1 = machine_busy_s(), time.process_time()
    sampler.cancel()
    proc.send_signal(signal.SIGTERM)
    await proc.wait()
    await reader
    stopped = [json.loads(x) for x in lines if x.startswith(b"{") and b'"stopped"' in x]
    threads = {k: (u - threads0.get(k, (0.0, 0.0))[0], s - threads0.get(k, (0.0, 0.0))[1])
               for k, (u, s) in threads1.items()}
    return {"cpu_s": cpu1 - cpu0, "wall_s": w1 - w0, "rss": rss, "stopped": stopped[-1] if stopped else {},
            "threads": threads, "ctxt": (ctx1[0] - ctx0[0], ctx1[1] - ctx0[1]),
            "others_s": (busy1 - busy0) - (cpu1 - cpu0) - (own1 - own0)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper-1")
    ap.add_argument("--laps", type=int, default=0, help="route repeats (0: the scenario's)")
    ap.add_argument("--duration", type=float, default=120.0, help="seconds of flight")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--imu-hz", type=int, default=0, help="IMU rate (0: the scenario's; paper: 50)")
    ap.add_argument("--profile", metavar="PATH", help="run the daemon under cProfile, the profile to PATH")
    args = ap.parse_args()
    overrides: dict[str, dict[str, object]] = {}
    if args.laps:
        overrides["route"] = {"repeat": args.laps}
    if args.imu_hz:
        overrides["rates"] = {"imu_hz": args.imu_hz}
    scenario = scenario_from_dict(scenario_dict(args.scenario, **overrides), args.scenario)
    with tempfile.TemporaryDirectory(prefix="quadlocd-bench-") as tmp:
        print(f"simulating {args.scenario} ...", file=sys.stderr)
        h = Harness(scenario, 1, Path(tmp), speedup=args.speedup, duration_s=args.duration, flow=False)
        cfg = h.config()
        cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"format": "json", "level": "info"})})
        config = Path(tmp) / "daemon.toml"
        config.write_text(dump_toml(cfg), encoding="utf-8")
        print(f"flying {h.duration_s:.0f} s at {args.speedup:g}x ...", file=sys.stderr)
        m = asyncio.run(measure(h, config, args.speedup, args.profile))
        report = vision_report(h, cfg.output.vision_rate_hz)
    rss = np.array(m["rss"])
    stopped: dict[str, object] = m["stopped"]  # type: ignore[assignment]
    share = 100.0 * float(m["cpu_s"]) / float(m["wall_s"])  # type: ignore[arg-type]
    half = rss[len(rss) // 2:, 1]
    slope = np.polyfit(rss[len(rss) // 2:, 0], half, 1)[0] * 3600.0 if len(half) > 10 else float("nan")
    imu_hz = scenario.rates.imu_hz
    print(f"machine: {machine()}; {time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC")
    print(f"flight {h.duration_s:.0f} s of {args.scenario} (IMU {imu_hz} Hz) at {args.speedup:g}x: "
          f"{report.received} VISION_POSITION_ESTIMATE of {report.expected} expected")
    print(f"daemon CPU: {share:.1f} % of one core at {args.speedup:g}x = {share / args.speedup:.2f} % per real-time "
          f"flight")
    wall_s = float(m["wall_s"])  # type: ignore[arg-type]
    threads: dict[str, tuple[float, float]] = m["threads"]  # type: ignore[assignment]
    print("  by thread (% of one core, user + system): " + ", ".join(
        f"{k} {100.0 * u / wall_s:.1f} + {100.0 * s / wall_s:.1f}"
        for k, (u, s) in sorted(threads.items(), key=lambda kv: -sum(kv[1])) if u + s > 0.0))
    ctxt: tuple[int, int] = m["ctxt"]  # type: ignore[assignment]
    print(f"context switches: {ctxt[0] / wall_s:.0f}/s voluntary (wake-ups), {ctxt[1] / wall_s:.0f}/s involuntary")
    others = float(m["others_s"])  # type: ignore[arg-type]
    print(f"the rest of the machine meanwhile (other work, shares the cores): {others / wall_s:.2f} cores busy")
    print(f"latency IMU arrival -> message sent (daemon, wall): p50/p99 {stopped.get('latency_ms_p50_p99')} ms")
    print(f"delay measurement -> arrival at the FC (wall): p50 {np.percentile(report.latency_ms, 50):.2f} ms, "
          f"p99 {np.percentile(report.latency_ms, 99):.2f} ms")
    print(f"resident memory: start {rss[min(5, len(rss) - 1), 1]:.1f} MB, max {rss[:, 1].max():.1f} MB, "
          f"end {rss[-1, 1]:.1f} MB; slope over the second half {slope:+.2f} MB/h")
    return 0


if __name__ == "__main__":
    sys.exit(main())
