"""The figures of a SITL flight, from its samples: error statistics and safety (sitl/README.md).

One :class:`Sample` per LOCAL_POSITION_NED (NED metres from ``--home``). All functions are pure.
"""

from __future__ import annotations

import csv
import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import astuple, dataclass, fields
from pathlib import Path
from typing import Any, Final

import numpy as np

EKF_POS_HORIZ_ABS: Final = 16
"""EKF_STATUS_REPORT flag: absolute horizontal position (MAVLink EKF_STATUS_FLAGS)."""
EKF_CONST_POS_MODE: Final = 128
"""EKF_STATUS_REPORT flag: constant position mode (no position source)."""
PHASES: Final = ("takeoff", "square", "land")


@dataclass(frozen=True)
class Sample:
    """One LOCAL_POSITION_NED beside SITL's truth; one row of ``--samples``."""

    t: float
    """Seconds since the script started."""
    fc_n: float
    fc_e: float
    fc_d: float
    """ArduPilot's position, NED m."""
    truth_n: float
    truth_e: float
    truth_d: float
    """SITL's true position at the same instant, NED m."""
    ekf_flags: int
    """The latest EKF_STATUS_REPORT flags."""
    beacons_silent: int
    """1 while the hedgehog sends nothing (an outage), else 0."""
    phase: str
    """``takeoff``, ``square`` or ``land``."""

    @property
    def error_h(self) -> float:
        """Horizontal distance of ArduPilot's position from the truth, m."""
        return math.hypot(self.fc_n - self.truth_n, self.fc_e - self.truth_e)

    @property
    def error_v(self) -> float:
        """Vertical distance of ArduPilot's position from the truth, m."""
        return abs(self.fc_d - self.truth_d)


SAMPLE_COLUMNS: Final = tuple(f.name for f in fields(Sample))


def write_samples(path: Path, samples: Iterable[Sample]) -> None:
    """The samples as CSV, a header row first."""
    with path.open("w", newline="", encoding="ascii") as f:
        w = csv.writer(f)
        w.writerow(SAMPLE_COLUMNS)
        for s in samples:
            w.writerow(f"{v:.4f}" if isinstance(v, float) else v for v in astuple(s))


def read_samples(path: Path) -> list[Sample]:
    """A ``--samples`` file back as samples."""
    with path.open(newline="", encoding="ascii") as f:
        return [Sample(float(r["t"]), float(r["fc_n"]), float(r["fc_e"]), float(r["fc_d"]), float(r["truth_n"]),
                       float(r["truth_e"]), float(r["truth_d"]), int(r["ekf_flags"]), int(r["beacons_silent"]),
                       r["phase"]) for r in csv.DictReader(f)]


def distance_to_segment(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    """Distance (m) from point ``p`` to the segment ``a``-``b`` (north, east)."""
    ab = np.subtract(b, a)
    ap = np.subtract(p, a)
    denom = float(ab @ ab)
    w = 0.0 if denom == 0.0 else min(max(float(ap @ ab) / denom, 0.0), 1.0)
    return float(np.linalg.norm(ap - w * ab))


def distance_to_path(p: tuple[float, float], path: Sequence[tuple[float, float]]) -> float:
    """Distance (m) from ``p`` to the polyline ``path`` (north, east; one point: to that point)."""
    if len(path) == 1:
        return math.dist(p, path[0])
    return min(distance_to_segment(p, a, b) for a, b in itertools.pairwise(path))


def max_path_deviation(samples: Sequence[Sample], path: Sequence[tuple[float, float]]) -> float:
    """Largest horizontal distance (m) of the TRUE position from ``path`` during the square; nan without samples."""
    d = [distance_to_path((s.truth_n, s.truth_e), path) for s in samples if s.phase == "square"]
    return max(d) if d else math.nan


def true_speeds(samples: Sequence[Sample]) -> list[float]:
    """True horizontal speeds (m/s) between consecutive samples of the same phase."""
    return [math.hypot(b.truth_n - a.truth_n, b.truth_e - a.truth_e) / (b.t - a.t)
            for a, b in itertools.pairwise(samples) if b.t > a.t and a.phase == b.phase]


def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile (linear interpolation); nan when empty."""
    return float(np.percentile(values, q)) if len(values) else math.nan


def claims_absolute(flags: int) -> bool:
    """EKF3 says it has an absolute horizontal position (EKF_POS_HORIZ_ABS without const_pos_mode)."""
    return bool(flags & EKF_POS_HORIZ_ABS) and not flags & EKF_CONST_POS_MODE


def confident_while_wrong(samples: Sequence[Sample], limit_m: float = 3.0) -> bool:
    """Whether EKF3 claimed an absolute horizontal position while its position was more than
    ``limit_m`` from the truth (horizontally) in any sample."""
    return any(claims_absolute(s.ekf_flags) and s.error_h > limit_m for s in samples)


def rms(values: Sequence[float]) -> float:
    """Root mean square; nan when empty."""
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else math.nan


def error_stats(errors_h: Sequence[float], errors_v: Sequence[float]) -> dict[str, float | int]:
    """Count, RMS and maximum of horizontal and vertical errors (m); nan where empty."""
    return {"n": len(errors_h), "h_rms": rms(errors_h), "h_max": max(errors_h, default=math.nan),
            "v_rms": rms(errors_v), "v_max": max(errors_v, default=math.nan)}


def fc_phase_stats(samples: Sequence[Sample]) -> dict[str, dict[str, float | int]]:
    """ArduPilot's position vs truth, per phase (only the phases that have samples)."""
    out = {}
    for phase in PHASES:
        ss = [s for s in samples if s.phase == phase]
        if ss:
            out[phase] = error_stats([s.error_h for s in ss], [s.error_v for s in ss])
    return out


def safety_figures(samples: Sequence[Sample], path: Sequence[tuple[float, float]],
                   corner_errors_m: Sequence[float], *, corner_limit_m: float = 0.5,
                   wrong_limit_m: float = 3.0) -> dict[str, Any]:
    """The safety figures of a flight.

    ``path``: the planned polyline (north, east m; the take-off point, then the corners);
    ``corner_errors_m``: the truth's distance from each corner flown when ArduPilot said it was
    there (nan: not reached). Keys: ``max_path_deviation_m`` (truth from ``path``, square phase),
    ``p99_true_speed_mps`` (square phase), ``confident_while_wrong`` (EKF_POS_HORIZ_ABS while
    more than ``wrong_limit_m`` off), ``ekf_h_rms_beacons_m`` (flight samples with beacons),
    ``ekf_h_max_outage_m`` (samples in the outage; nan without one), ``corners_within``
    (corners with the truth within ``corner_limit_m``) and ``corners_planned`` (``len(path) - 1``).
    """
    flying = [s for s in samples if s.phase in PHASES]
    square = [s for s in flying if s.phase == "square"]
    seen = [s.error_h for s in flying if not s.beacons_silent]
    silent = [s.error_h for s in flying if s.beacons_silent]
    return {
        "max_path_deviation_m": max_path_deviation(square, path),
        "p99_true_speed_mps": percentile(true_speeds(square), 99.0),
        "confident_while_wrong": confident_while_wrong(flying, wrong_limit_m),
        "ekf_h_rms_beacons_m": rms(seen),
        "ekf_h_max_outage_m": max(silent, default=math.nan),
        "corners_within": sum(1 for e in corner_errors_m if e <= corner_limit_m),
        "corners_planned": len(path) - 1,
    }
