"""sitl/sitl_flow.py: the live SFM3000 fed from SITL's truth, against hand-computed words."""

from __future__ import annotations

import dataclasses
import errno
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from smbus2 import i2c_msg

from quadlocd.config import config_from_dict
from quadlocd.core.frames import quat_from_euler
from quadlocd.protocols.sfm3000 import decode_measurement
from quadlocd.sim.sensors.flow import FlowModel

SITL_DIR = Path(__file__).resolve().parents[3] / "sitl"
if str(SITL_DIR) not in sys.path:
    sys.path.insert(0, str(SITL_DIR))

import sitl_flow as sf  # noqa: E402

IDEAL = dataclasses.replace(FlowModel.ideal(), propwash_coeff=0.0)


def _state(v_n, yaw_deg=0.0, pitch=0.0, motors=True):
    euler = (0.0, pitch, math.radians(yaw_deg))
    return sf.FlowTruth(v_n=np.asarray(v_n, dtype=float), q_nb=quat_from_euler(*euler), euler=euler,
                        f_b=np.array([0.0, 0.0, -9.80665]), motors_on=motors)


def test_sitl_wind_is_the_air_velocity_blowing_from_its_direction():
    assert np.allclose(sf.wind_ned(0.2, 0.0), (-0.2, 0.0, 0.0))  # from the north: air moves south
    assert np.allclose(sf.wind_ned(1.0, 90.0), (0.0, -1.0, 0.0))  # from the east: air moves west


def test_ideal_word_for_1_m_s_along_the_tube():
    # facing east, flying east at 1 m/s in still air: 1 / 0.053 slm = 18.868 slm
    # raw = 32000 + 140 * 18.868 = 34641.5 -> multiple of 4: 34640
    rng = np.random.default_rng(0)
    assert sf.flow_raw(_state((0.0, 1.0, 0.0), yaw_deg=90.0), np.zeros(3), IDEAL, rng) == 34640
    # facing north, flying north at 1.5 m/s into a 0.2 m/s wind from the north: 1.7 m/s of air
    # 1.7 / 0.053 = 32.075 slm -> 32000 + 4490.6 = 36490.6 -> 36492
    assert sf.flow_raw(_state((1.5, 0.0, 0.0)), sf.wind_ned(0.2, 0.0), IDEAL, rng) == 36492
    # flying sideways (east while facing north): no flow along the tube
    assert sf.flow_raw(_state((0.0, 1.0, 0.0)), np.zeros(3), IDEAL, rng) == 32000


def test_the_sitl_model_is_the_project_model_without_turbulence_and_its_calibration_inverts_it():
    m = sf.SITL_FLOW_MODEL
    assert m.turbulence_sigma_mps == 0.0
    assert dataclasses.replace(m, turbulence_sigma_mps=FlowModel().turbulence_sigma_mps) == FlowModel()
    cfg = config_from_dict({"flow": sf.flow_config(m)}, "test").flow
    assert cfg.enabled and (cfg.offset, cfg.scale, cfg.mps_per_slm) == (32000, 140.0, 0.053)
    assert cfg.scale_factor == 1.1
    assert cfg.bias_mps == pytest.approx(0.05 + 0.05 * 0.053)
    # 1 m/s along the tube, level (no rotor wash): the daemon's calibrated speed is 1 m/s on average
    rng = np.random.default_rng(1)
    raws = [sf.flow_raw(_state((1.0, 0.0, 0.0)), np.zeros(3), m, rng) for _ in range(400)]
    v_f = (np.mean(raws) - cfg.offset) / cfg.scale * cfg.mps_per_slm
    assert (v_f - cfg.bias_mps) / cfg.scale_factor == pytest.approx(1.0, abs=0.01)
    assert np.std(raws) > 4  # the sensor's 0.5 % noise: ~15 counts


def _read(bus):
    m = i2c_msg.read(0x40, 3)
    bus.i2c_rdwr(m)
    return bytes(m)


def test_bus_start_first_read_words_stuck_and_dead():
    bus = sf.LiveSfm3000Bus(np.zeros(3), np.random.default_rng(0), model=IDEAL)
    assert bus.open() is bus
    bus.i2c_rdwr(i2c_msg.write(0x40, [0x10, 0x00]))  # start continuous measurement
    assert _read(bus) == b"\xff\xff\xff"  # the first read after a start is invalid
    with pytest.raises(OSError) as e:
        _read(bus)  # no truth yet
    assert e.value.errno == errno.EREMOTEIO
    bus.latest = _state((1.0, 0.0, 0.0))
    # 1 / 0.053 slm -> 34640 (as above)
    assert decode_measurement(_read(bus)) == 34640
    bus.fail_at("stuck", time.monotonic())
    bus.latest = _state((0.0, 0.0, 0.0))
    assert decode_measurement(_read(bus)) == 34640  # still the last word
    assert bus.fault_now() == "stuck"
    bus.fail_at("dead", time.monotonic())
    with pytest.raises(OSError) as e:
        _read(bus)
    assert e.value.errno == errno.EIO
    assert (bus.reads, bus.errors) == (2, 1)


def test_bus_serial_number_and_wrong_address():
    bus = sf.LiveSfm3000Bus(np.zeros(3), np.random.default_rng(0))
    bus.i2c_rdwr(i2c_msg.write(0x40, [0x31, 0xAE]))
    m = i2c_msg.read(0x40, 6)
    bus.i2c_rdwr(m)
    data = bytes(m)
    assert (decode_measurement(data[:3]) << 16) | decode_measurement(data[3:]) == 0x1234ABCD
    with pytest.raises(OSError):
        bus.i2c_rdwr(i2c_msg.write(0x41, [0x10, 0x00]))
    assert bus.fault_now() is None
    bus.fail_at("dead", time.monotonic() + 60.0)
    assert bus.fault_now() is None  # not yet
