"""Long-run stability (issue #7): a 2-hour simulated flight, replayed with periodic ultrasonic
outages; the filter must neither diverge nor become overconfident anywhere in it.

    python bench/long_run.py [--hours 2] [--outage 10] [--period 120] [--seed 1]

The flight is the paper-1 laps repeated, at the paper's sensor rates (the simulation holds the
whole truth in memory: about 1 GB for 2 hours). Reported per 10-minute segment and overall: horizontal RMS, the
horizontal-position NEES ``(e_n/s_n)^2 + (e_e/s_e)^2`` (2 dof; consistent: mean ~2, at most
~1 % of epochs above the 99 % quantile 9.21), its share above 9.21, the resets, and the
outage errors. Bounds checked as in the scenario tests: mean NEES within [0.5, 4], <= 5 % above
the 99 % quantile, no filter restart. Also reported, not bounded: the height's NEES ``(e_d/s_d)^2``
(1 dof) while aided and inside outages, and the share of outage epochs within 3 sigma of the height.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, simulate_to

from quadlocd.evaluation.outages import OutageSchedule
from quadlocd.evaluation.trajectory_csv import read_trajectory
from quadlocd.replay import run_replay

CHI2_2_99 = 9.2103
SEGMENT_S = 600.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hours", type=float, default=2.0)
    ap.add_argument("--outage", type=float, default=10.0, help="outage length, s")
    ap.add_argument("--period", type=float, default=120.0, help="outage period, s")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    laps = max(1, round(args.hours * 3600.0 / 45.0))  # a paper-1 lap takes about 45 s
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="quadlocd-long-") as tmp:
        rec, truth_csv, cfg = simulate_to(Path(tmp), "paper-1", args.seed, route={"repeat": laps})
        t_sim = time.perf_counter() - started
        est_csv = Path(tmp) / "est.csv"
        summary = run_replay(str(rec), str(cfg), str(est_csv), "full",
                             OutageSchedule(args.outage, args.period, 60.0), progress=False)
        est, ref = read_trajectory(est_csv), read_trajectory(truth_csv)
    t = est.t
    inside = (t >= ref.t[0]) & (t <= ref.t[-1])
    t, p, std = t[inside], est.p_n[inside], est.std_p[inside] if est.std_p is not None else None
    assert std is not None and est.in_outage is not None
    outage = est.in_outage[inside]
    ref_n = np.interp(t, ref.t, ref.p_n[:, 0])
    ref_e = np.interp(t, ref.t, ref.p_n[:, 1])
    en, ee = p[:, 0] - ref_n, p[:, 1] - ref_e
    nees = (en / std[:, 0]) ** 2 + (ee / std[:, 1]) ** 2
    nees_d = ((p[:, 2] - np.interp(t, ref.t, ref.p_n[:, 2])) / std[:, 2]) ** 2
    horiz = np.hypot(en, ee)
    print(f"machine: {machine()}; {time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC")
    print(f"{summary.flight_s / 3600:.2f} h of flight (simulated in {t_sim:.0f} s, replayed in {summary.wall_s:.0f} s, "
          f"{summary.flight_s / summary.wall_s:.0f}x), outages {args.outage:g} s every {args.period:g} s; "
          f"resets {json.dumps(summary.resets)}")
    print("| segment | horizontal RMS m | outage mean m | NEES mean | NEES > 9.21 |")
    print("|---|---|---|---|---|")
    t0 = t[0]
    k = 0
    while t0 + k * SEGMENT_S < t[-1]:
        m = (t >= t0 + k * SEGMENT_S) & (t < t0 + (k + 1) * SEGMENT_S)
        mo = m & outage
        print(f"| {k * 10}-{(k + 1) * 10} min | {np.sqrt(np.mean(horiz[m] ** 2)):.3f} | "
              f"{horiz[mo].mean() if mo.any() else float('nan'):.3f} | {nees[m].mean():.2f} | "
              f"{100 * np.mean(nees[m] > CHI2_2_99):.1f} % |")
        k += 1
    mean, above = float(nees.mean()), float(np.mean(nees > CHI2_2_99))
    # filter restarts (divergence, an IMU gap); "reposition" (a re-acquisition jump after an outage)
    # and "inflate" (covariance widening when the fixes keep failing the gate) are not restarts
    restarts = {k: v for k, v in summary.resets.items() if k not in ("reposition", "inflate")}
    ok = 0.5 <= mean <= 4.0 and above <= 0.05 and not restarts
    print(f"overall: horizontal RMS {np.sqrt(np.mean(horiz ** 2)):.3f} m, outage mean {horiz[outage].mean():.3f} m, "
          f"NEES mean {mean:.2f}, {100 * above:.1f} % above 9.21 -> {'within bounds' if ok else 'OUT OF BOUNDS'}")
    print(f"height (not bounded): NEES mean {nees_d[~outage].mean():.2f} aided, {nees_d[outage].mean():.2f} in outages "
          f"(1 dof); {100 * np.mean(nees_d[outage] <= 9.0):.1f} % of outage epochs within 3 sigma")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
