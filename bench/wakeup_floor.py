"""What being woken costs on this machine: the floor under the daemon's CPU share (issue #7).

    python bench/wakeup_floor.py                       # both parts below, at the daemon's rates
    python bench/wakeup_floor.py --udp-hz 163 --pty-hz 0 --work-us 0 --duration 30 --no-pipeline

Part 1, wake-ups.
An asyncio event loop in this process reads a UDP socket on 127.0.0.1 (``loop.add_reader``,
draining it each time, like the flight-controller link) and a raw pty (like the hedgehog's
port), fed by a child process at the given rates: by default the wake-up sources measured in
``bench/daemon_load.py`` at the paper's rates (163 FC datagrams/s, ~170 hedgehog reads/s). Each
callback does ``--work-us`` of pure-Python work, calibrated hot beforehand. Printed for each work
size: the loop's CPU share of one core (this process's CPU time, which the child does not add
to), what the work alone would cost hot, and the difference per wake-up: the price of being
woken, which no code in the daemon can lower except by being woken less often.

Part 2, the real pipeline paced by the clock. A simulated ``paper-1`` flight (seed 1, the paper's
rates) is replayed through the replay pipeline (decoder, reorder buffer, estimator, estimate
rows into memory; no I/O): its first 100 s as fast as possible, then the next ``--duration``
seconds of records (a) again as fast as possible (hot), (b) each record at its own recorded
time, sleeping in ``epoll`` in between (how the daemon meets them: a wake-up per arrival), and
(c) in batches released every ``--batch-s`` of flight. Printed: CPU time per record and the
share of one core. The same records in the same order give the same estimates in every mode;
only the CPU time differs.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import pty
import socket
import sys
import time
import timeit
import tty
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine


def _work(n: int) -> float:
    """Pure-Python arithmetic, ``n`` rounds (a stand-in for decoding and filter code)."""
    x = 0.0
    for i in range(n):
        x = x * 0.5 + i * 1e-3
    return x


def _rounds_for(us: float) -> int:
    """Rounds of :func:`_work` that take ``us`` microseconds hot."""
    if us <= 0.0:
        return 0
    per = min(timeit.repeat(lambda: _work(1000), number=200, repeat=5)) / 200 / 1000
    return max(1, round(us * 1e-6 / per))


def _feed(port: int, master: int, udp_hz: float, pty_hz: float, duration_s: float) -> None:
    """The child: datagrams of 40 bytes and pty writes of 30 bytes at the given rates, evenly spaced."""
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    next_udp = t0 if udp_hz > 0 else float("inf")
    next_pty = t0 + 0.37e-3 if pty_hz > 0 else float("inf")
    while time.monotonic() - t0 < duration_s:
        t = min(next_udp, next_pty)
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if next_udp <= next_pty:
            tx.sendto(b"u" * 40, ("127.0.0.1", port))
            next_udp += 1.0 / udp_hz
        else:
            os.write(master, b"p" * 30)
            next_pty += 1.0 / pty_hz


async def _measure(rx: socket.socket, slave: int, rounds: int, duration_s: float) -> tuple[float, float]:
    """(CPU share of one core, wake-ups per second) of the reading loop over ``duration_s``."""
    loop = asyncio.get_running_loop()
    count = [0]

    def on_udp() -> None:
        count[0] += 1
        while True:
            try:
                rx.recv(2048)
            except BlockingIOError:
                break
        _work(rounds)

    def on_pty() -> None:
        count[0] += 1
        os.read(slave, 4096)
        _work(rounds)

    loop.add_reader(rx.fileno(), on_udp)
    loop.add_reader(slave, on_pty)
    try:
        await asyncio.sleep(1.0)  # the feeder settles
        c0, w0, n0 = time.process_time(), time.monotonic(), count[0]
        await asyncio.sleep(duration_s)
        c1, w1, n1 = time.process_time(), time.monotonic(), count[0]
    finally:
        loop.remove_reader(rx.fileno())
        loop.remove_reader(slave)
    return (c1 - c0) / (w1 - w0), (n1 - n0) / (w1 - w0)


def _pipeline_paced(duration_s: float, batches: list[float]) -> None:
    """Part 2 (module docstring): CPU per record of the replay pipeline, hot and paced by the clock."""
    import io
    import selectors
    import tempfile

    from _common import simulate_to

    from quadlocd.config import load_config
    from quadlocd.pipeline.decode import PACKET_IDS
    from quadlocd.protocols.tlog import TlogReader
    from quadlocd.replay import ReplayRun

    with tempfile.TemporaryDirectory() as tmp:
        rec, _, cfg_path = simulate_to(Path(tmp), "paper-1", 1)
        cfg = load_config(str(cfg_path))
        records = [(t * 1e-6, m, p) for t, m, p in TlogReader(str(rec), raw_ids=PACKET_IDS)]
    t_first = records[0][0]
    warm = [r for r in records if r[0] - t_first < 100.0]
    segment = [r for r in records if 100.0 <= r[0] - t_first < 100.0 + duration_s]
    flight_s = segment[-1][0] - segment[0][0]
    print(f"part 2: the replay pipeline, {len(segment)} records of {flight_s:.0f} s of paper-1 "
          f"({len(segment) / flight_s:.0f} records/s)")
    selector = selectors.DefaultSelector()
    for mode in ["hot", "each", *(f"batch {b:g}" for b in batches)]:
        run = ReplayRun(cfg, io.StringIO(), "full")

        def feed(record: tuple[float, object, bytes | None], run: ReplayRun = run) -> None:
            t, msg, packet = record
            if msg is not None:
                run.feed(t, msg)
            elif packet is not None:
                run.feed_packet(t, packet)

        for record in warm:
            feed(record)
        batch_s = float(mode.split()[1]) if mode.startswith("batch") else 0.0
        c0, w0, t0 = time.process_time(), time.monotonic(), segment[0][0]
        j = 0
        while j < len(segment):
            if mode != "hot":
                due = segment[j][0] - t0
                if batch_s:
                    due = (due // batch_s + 1.0) * batch_s
                delay = w0 + due - time.monotonic()
                if delay > 0.0:
                    selector.select(delay)  # asleep in epoll_wait, as the event loop is between arrivals
            now = t0 + time.monotonic() - w0 if mode != "hot" else float("inf")
            while j < len(segment) and segment[j][0] <= now:
                feed(segment[j])
                j += 1
                if mode == "each":
                    break
        cpu = time.process_time() - c0
        print(f"  {mode:10s}: {cpu / len(segment) * 1e6:6.1f} us CPU per record, {100 * cpu / flight_s:5.2f} % of one "
              f"core over the {flight_s:.0f} s of flight")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--udp-hz", type=float, default=163.0, help="datagrams per second (default 163)")
    parser.add_argument("--pty-hz", type=float, default=170.0, help="pty writes per second (default 170)")
    parser.add_argument("--work-us", type=float, nargs="+", default=[0.0, 20.0, 60.0],
                        help="hot pure-Python work per wake-up, us (default 0 20 60)")
    parser.add_argument("--duration", type=float, default=20.0,
                        help="seconds measured per work size and pipeline mode (default 20)")
    parser.add_argument("--batch-s", type=float, nargs="+", default=[0.02, 0.1, 0.5],
                        help="part 2's batch periods, s of flight (default 0.02 0.1 0.5)")
    parser.add_argument("--no-pipeline", action="store_true", help="part 1 only")
    args = parser.parse_args()
    print(f"machine: {machine()}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
          f"load {os.getloadavg()[0]:.2f}")
    print(f"part 1: an event loop woken by UDP datagrams ({args.udp_hz:g}/s) and pty writes ({args.pty_hz:g}/s)")
    for work_us in args.work_us:
        rounds = _rounds_for(work_us)
        master, slave = pty.openpty()
        tty.setraw(slave)
        os.set_blocking(slave, False)
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        pid = os.fork()
        if pid == 0:
            try:
                _feed(rx.getsockname()[1], master, args.udp_hz, args.pty_hz, args.duration + 2.0)
            finally:
                os._exit(0)
        try:
            share, rate = asyncio.run(_measure(rx, slave, rounds, args.duration))
        finally:
            os.waitpid(pid, 0)
            rx.close()
            os.close(master)
            os.close(slave)
        hot = rate * work_us * 1e-6
        excess_us = (share - hot) / rate * 1e6 if rate > 0 else float("nan")
        print(f"  {rate:5.0f} wake-ups/s, {work_us:4.0f} us hot work each: CPU {100 * share:5.2f} % of one core "
              f"(the work alone {100 * hot:4.2f} %); {excess_us:5.1f} us per wake-up beyond the work")
    if not args.no_pipeline:
        _pipeline_paced(args.duration, args.batch_s)


if __name__ == "__main__":
    main()
