"""RecordingDecoder's per-message rules (duplicate readings, the preferred IMU type) and the CSV row."""

from __future__ import annotations

import io
import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.core.events import BaroEvent, ImuEvent
from quadlocd.core.outputs import Mode, NavSolution
from quadlocd.pipeline.decode import DecoderSettings, RecordingDecoder
from quadlocd.pipeline.sinks import ESTIMATE_COLUMNS, EstimateCsvWriter


def _pressure(t_ms: int, hpa: float) -> object:
    return mavlink2.MAVLink_scaled_pressure_message(t_ms, hpa, 0.0, 2000)


def test_repeated_pressure_is_a_duplicate_and_non_finite_pressure_a_decode_error() -> None:
    dec = RecordingDecoder(DecoderSettings())
    readings = [1000.0, 1000.0, 1000.5, math.nan, 1000.5, 1000.0, -1.0, 1000.0]
    events = []
    for k, hpa in enumerate(readings):
        events += dec.feed(1.7e9 + 0.01 * k, _pressure(10 * k, hpa))
    assert [e.pressure_pa for e in events if isinstance(e, BaroEvent)] == [100000.0, 100050.0, 100000.0]
    assert dec.counters.duplicates["baro"] == 3  # the repeats, also right after a bad reading
    assert dec.counters.decode_errors["baro"] == 2  # NaN and a negative pressure
    assert dec.counters.events["baro"] == 3


def _scaled_imu(t_ms: int) -> object:
    return mavlink2.MAVLink_scaled_imu_message(t_ms, 0, 0, -1000, 1, 2, 3, 0, 0, 0)


def _raw_imu(t_us: int) -> object:
    return mavlink2.MAVLink_raw_imu_message(t_us, 0, 0, -1000, 1, 2, 3, 0, 0, 0)


def test_the_most_preferred_imu_type_seen_is_followed() -> None:
    dec = RecordingDecoder(DecoderSettings())
    kinds = []
    for k in range(6):
        t = 1.7e9 + 0.01 * k
        msgs = [_scaled_imu(10 * k)] + ([_raw_imu(10_000 * k)] if k >= 2 else [])
        for msg in msgs:
            if any(isinstance(e, ImuEvent) for e in dec.feed(t, msg)):
                kinds.append(msg.get_type())
    # SCALED_IMU until the first RAW_IMU (preferred) arrives; SCALED_IMU is ignored after that.
    assert kinds == ["SCALED_IMU"] * 3 + ["RAW_IMU"] * 4


def test_csv_row_values_and_nan_for_a_negative_variance() -> None:
    P = np.diag([0.01, 0.04, 0.09, 1e-4, 4e-4, 9e-4, 0.0, 0.0, 0.0025, 0, 0, 0, 0, 0, 0])
    sol = NavSolution(t=1234.5, p_n=np.array([1.0, -2.0, 3.0]), v_n=np.array([0.1, 0.2, -0.3]),
                      q_nb=np.array([1.0, 0.0, 0.0, 0.0]), euler=(0.1, -0.2, 3.0), P=P, mode=Mode.AIDED,
                      since_position_s=math.inf, reset_counter=2)
    out = io.StringIO()
    writer = EstimateCsvWriter(out)
    writer.write(sol, True)
    P2 = P.copy()
    P2[1, 1] = -1.0
    writer.write(NavSolution(1234.6, sol.p_n, sol.v_n, sol.q_nb, sol.euler, P2, Mode.DEAD_RECKONING, 0.25, 2), False)
    header, row, row2 = out.getvalue().splitlines()
    assert header == ESTIMATE_COLUMNS
    assert row == ("1234.500000,1.00000,-2.00000,3.00000,0.10000,0.20000,-0.30000,0.100000,-0.200000,3.000000,"
                   "0.10000,0.20000,0.30000,1,0.01000,0.02000,0.03000,0.050000,aided,-1.000,2")
    assert row2.split(",")[11] == "nan" and row2.split(",")[18:] == ["dead_reckoning", "0.250", "2"]
    assert writer.rows == 2
