"""Replay throughput of the full strategy as a real-time factor (flight seconds per wall second, one core).

    python bench/replay_speed.py [--imu-hz 50 200] [--repeat 3]

Simulates paper-1 (seed 1) at the paper's rates and with the IMU at each requested rate, then
replays each recording ``--repeat`` times with ``quadlocd replay``'s pipeline and prints flight s,
the best wall s with the spread over the repeats, the real-time factor of the best and of the
slowest run, and the horizontal RMS of the last replay.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, replay_and_evaluate, simulate_to


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--imu-hz", type=int, nargs="+", default=[50, 200])
    parser.add_argument("--repeat", type=int, default=3, help="replays per recording (default 3)")
    args = parser.parse_args()
    print(f"machine: {machine()}")
    with tempfile.TemporaryDirectory() as tmp:
        for hz in args.imu_hz:
            rec, truth, cfg = simulate_to(Path(tmp), "paper-1", 1, rates={"imu_hz": hz})
            walls = []
            for _ in range(max(1, args.repeat)):
                res = replay_and_evaluate(rec, truth, cfg)
                walls.append(res["replay"]["wall_s"])
            flight = res["replay"]["flight_s"]
            rms = res["stats"]["horizontal"]["rms"]
            best, worst = min(walls), max(walls)
            print(f"paper-1 IMU {hz:3d} Hz: {flight:.1f} s of flight in {best:.2f} s (best of {len(walls)}; "
                  f"{best:.2f}-{worst:.2f} s) = {flight / best:.0f}x real time ({flight / worst:.0f}x slowest); "
                  f"horizontal RMS {rms:.3f} m")


if __name__ == "__main__":
    main()
