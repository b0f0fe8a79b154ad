"""The parameter codec against pymavlink's own packing and parsing (real MAVLink 2 bytes)."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.protocols import mavlink_params as mp
from quadlocd.protocols.mavlink import new_mav


def _wire(msg):
    """Pack and parse ``msg``: what the other end of a link decodes."""
    packet = msg.pack(new_mav(1, 1))
    (decoded,) = new_mav(0, 0).parse_buffer(packet)
    return decoded


def test_param_id_is_nul_padded_to_16_bytes_and_a_16_character_name_has_no_nul():
    assert mp.param_id("VISO_TYPE") == b"VISO_TYPE" + b"\0" * 7
    assert mp.param_id("EK3_SRC1_POSXY12") == b"EK3_SRC1_POSXY12"
    with pytest.raises(ValueError):
        mp.param_id("A_NAME_OF_17_CHRS")
    msg = _wire(mp.build_param_request_read(1, 1, "EK3_SRC1_POSXY12"))
    assert mp.param_name(msg.param_id) == "EK3_SRC1_POSXY12" and msg.param_index == -1


def test_int32_values_travel_as_c_cast_floats_not_bytewise():
    msg = _wire(mp.build_param_value("ARMING_CHECK", 1043958, mavlink2.MAV_PARAM_TYPE_INT32, 900, 12))
    assert msg.param_value == 1043958.0  # bytewise (PX4) would be a denormal float
    assert mp.decode_value(msg.param_value, msg.param_type) == 1043958
    real = _wire(mp.build_param_value("VISO_POS_M_NSE", 0.05, mavlink2.MAV_PARAM_TYPE_REAL32, 900, 13))
    assert mp.decode_value(real.param_value, real.param_type) == pytest.approx(0.05, rel=1e-7)


def test_param_set_carries_name_value_and_type():
    msg = _wire(mp.build_param_set(1, 1, "VISO_TYPE", 1, mavlink2.MAV_PARAM_TYPE_INT8))
    assert (mp.param_name(msg.param_id), msg.param_value) == ("VISO_TYPE", 1.0)
    assert msg.param_type == mavlink2.MAV_PARAM_TYPE_INT8
    assert (msg.target_system, msg.target_component) == (1, 1)
