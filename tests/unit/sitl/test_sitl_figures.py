"""sitl/sitl_figures.py and the run's safety verdict, against hand-computed values."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

SITL_DIR = Path(__file__).resolve().parents[3] / "sitl"
if str(SITL_DIR) not in sys.path:
    sys.path.insert(0, str(SITL_DIR))

import sitl_figures as fg  # noqa: E402

ABS = 16 | 1 | 2 | 4 | 8 | 32  # pos_horiz_abs with attitude, velocities, relative, vertical
PATH = [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (0.0, 4.0), (0.0, 0.0)]


def _s(t, fc, truth, phase="square", flags=ABS, silent=0):
    return fg.Sample(t, fc[0], fc[1], -1.5, truth[0], truth[1], -1.4, flags, silent, phase)


def test_distance_to_segment_and_path():
    assert fg.distance_to_segment((2.0, 1.0), (0.0, 0.0), (4.0, 0.0)) == pytest.approx(1.0)
    # beyond the end: to the end point, a 3-4-5 triangle
    assert fg.distance_to_segment((7.0, 4.0), (0.0, 0.0), (4.0, 0.0)) == pytest.approx(5.0)
    assert fg.distance_to_segment((1.0, 1.0), (0.0, 0.0), (0.0, 0.0)) == pytest.approx(math.sqrt(2.0))
    # the centre of the square is 2 m from every side; a point outside the corner (4, 4) by (1, 1)
    assert fg.distance_to_path((2.0, 2.0), PATH) == pytest.approx(2.0)
    assert fg.distance_to_path((5.0, 5.0), PATH) == pytest.approx(math.sqrt(2.0))
    assert fg.distance_to_path((3.0, 4.0), [(0.0, 0.0)]) == pytest.approx(5.0)


def test_max_path_deviation_takes_the_true_position_in_the_square_only():
    samples = [_s(0.0, (0.0, 0.0), (2.0, 0.5)),  # 0.5 m off the first side
               _s(1.0, (9.0, 9.0), (4.3, 2.0)),  # 0.3 m outside the second; ArduPilot's position does not count
               _s(2.0, (0.0, 0.0), (2.0, 2.0), phase="land")]  # 2 m, but landing
    assert fg.max_path_deviation(samples, PATH) == pytest.approx(0.5)
    assert math.isnan(fg.max_path_deviation([], PATH))


def test_true_speeds_and_their_percentile():
    samples = [_s(0.0, (0, 0), (0.0, 0.0)), _s(0.1, (0, 0), (0.3, 0.4)),  # 0.5 m in 0.1 s: 5 m/s
               _s(0.3, (0, 0), (0.3, 0.6)),  # 0.2 m in 0.2 s: 1 m/s
               _s(0.4, (0, 0), (9.0, 9.0), phase="land")]  # across phases: not a speed
    assert fg.true_speeds(samples) == pytest.approx([5.0, 1.0])
    # linear interpolation between 1 and 5 at the 99th percentile: 1 + 0.99 * 4
    assert fg.percentile(fg.true_speeds(samples), 99.0) == pytest.approx(4.96)
    assert math.isnan(fg.percentile([], 99.0))


def test_confident_while_wrong_needs_the_abs_flag_without_const_pos_mode_and_3_m():
    far = (3.0, 4.0)  # 5 m from the truth at the origin
    assert fg.claims_absolute(ABS) and not fg.claims_absolute(ABS | 128) and not fg.claims_absolute(1 | 2)
    assert fg.confident_while_wrong([_s(0, far, (0.0, 0.0))])
    assert not fg.confident_while_wrong([_s(0, far, (0.0, 0.0), flags=ABS | 128)])
    assert not fg.confident_while_wrong([_s(0, far, (0.0, 0.0), flags=ABS & ~16)])
    assert not fg.confident_while_wrong([_s(0, (3.0, 0.0), (0.0, 0.0))])  # exactly 3 m: not more than 3
    assert fg.confident_while_wrong([_s(0, (3.0, 0.0), (0.0, 0.0))], limit_m=2.9)


def test_safety_figures_by_hand():
    samples = [
        _s(0.0, (0.0, 0.0), (0.0, 0.0), phase="takeoff"),
        _s(1.0, (1.0, 0.0), (1.0, 0.3), silent=0),  # error 0.3, 0.3 off the path
        _s(2.0, (2.0, 0.0), (2.0, 0.4), silent=1),  # error 0.4 in the outage
        _s(3.0, (2.5, 0.0), (2.5, 1.2), silent=1),  # error 1.2 in the outage, 1.2 off the path (1.5 off side 2)
        _s(4.0, (4.0, 0.0), (4.0, 0.0), silent=0),
        _s(5.0, (4.0, 0.0), (4.0, 0.4), phase="land"),  # error 0.4 with beacons
    ]
    f = fg.safety_figures(samples, PATH, [0.1, 0.6, math.nan])
    assert f["max_path_deviation_m"] == pytest.approx(1.2)
    # square speeds: hypot(1, 0.1), hypot(0.5, 0.8), hypot(1.5, 1.2) m in 1 s each
    speeds = sorted([math.hypot(1, 0.1), math.hypot(0.5, 0.8), math.hypot(1.5, 1.2)])
    assert f["p99_true_speed_mps"] == pytest.approx(speeds[1] + 0.98 * (speeds[2] - speeds[1]))
    assert f["confident_while_wrong"] is False
    # with beacons: errors 0, 0.3, 0, 0.4 -> sqrt(0.25 / 4)
    assert f["ekf_h_rms_beacons_m"] == pytest.approx(0.25)
    assert f["ekf_h_max_outage_m"] == pytest.approx(1.2)
    assert (f["corners_within"], f["corners_planned"]) == (1, 4)
    assert math.isnan(fg.safety_figures(samples[:1], PATH, [])["ekf_h_max_outage_m"])


def test_phase_stats_and_rms():
    samples = [_s(0, (0.3, 0.0), (0.0, 0.0), phase="takeoff"), _s(1, (0.0, 0.4), (0.0, 0.0), phase="takeoff"),
               _s(2, (0.0, 0.0), (0.0, 0.0))]
    st = fg.fc_phase_stats(samples)
    assert set(st) == {"takeoff", "square"}
    assert st["takeoff"]["n"] == 2
    assert st["takeoff"]["h_rms"] == pytest.approx(math.sqrt((0.09 + 0.16) / 2))
    assert st["takeoff"]["h_max"] == pytest.approx(0.4)
    assert st["square"]["v_max"] == pytest.approx(0.1)
    assert math.isnan(fg.rms([]))


def test_samples_csv_round_trip(tmp_path):
    samples = [_s(0.123456, (1.0, 2.0), (1.01, 2.02), silent=1), _s(0.2, (1.0, 2.0), (1.0, 2.0), phase="land")]
    path = tmp_path / "s.csv"
    fg.write_samples(path, samples)
    lines = path.read_text(encoding="ascii").splitlines()
    assert lines[0] == "t,fc_n,fc_e,fc_d,truth_n,truth_e,truth_d,ekf_flags,beacons_silent,phase"
    assert lines[1] == "0.1235,1.0000,2.0000,-1.5000,1.0100,2.0200,-1.4000,63,1,square"
    back = fg.read_samples(path)
    assert back[1] == samples[1] and back[0].t == pytest.approx(0.1235)
