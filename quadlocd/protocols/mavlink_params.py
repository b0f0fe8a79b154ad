"""MAVLink parameter protocol, sans I/O: names, ArduPilot's value encoding, and the message builders.

``param_id`` is a 16-byte field, NUL-padded (a 16-character name has no NUL). ``param_value`` is a
float. ArduPilot encodes every type by C cast (``AP_Param::cast_to_float``; it announces
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST), not bytewise as PX4 does: an INT32 of 1043958 is sent as
the float 1043958.0, exact for integers up to 2**24. ``param_type`` (MAV_PARAM_TYPE) says how to read it
back. An unknown name gets no answer at all (AP ``GCS_Param.cpp``, ``param_io_timer``), so a read that
times out after its retries means "absent on this firmware" (or a dead link). PARAM_SET is answered with
PARAM_VALUE carrying the value now held (the old one when the write was refused).
"""

from __future__ import annotations

import math
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.protocols.mavlink import MavMessage

PARAM_ID_LEN: Final = 16
"""Length of the ``param_id`` field, bytes."""
INT_TYPES: Final = frozenset({
    mavlink2.MAV_PARAM_TYPE_UINT8, mavlink2.MAV_PARAM_TYPE_INT8, mavlink2.MAV_PARAM_TYPE_UINT16,
    mavlink2.MAV_PARAM_TYPE_INT16, mavlink2.MAV_PARAM_TYPE_UINT32, mavlink2.MAV_PARAM_TYPE_INT32,
})
"""MAV_PARAM_TYPEs whose value is an integer (ArduPilot: AP_Int8, AP_Int16, AP_Int32)."""
NO_INDEX: Final = -1
"""``param_index`` of a read by name."""


def param_id(name: str) -> bytes:
    """The ``param_id`` field of ``name`` (ASCII, at most 16 characters), NUL-padded."""
    raw = name.encode("ascii")
    if not raw or len(raw) > PARAM_ID_LEN:
        raise ValueError(f"a parameter name is 1..{PARAM_ID_LEN} ASCII characters, got {name!r}")
    return raw.ljust(PARAM_ID_LEN, b"\0")


def param_name(field: bytes | str) -> str:
    """The name in a received ``param_id`` (pymavlink gives str or bytes): up to the first NUL."""
    text = field.decode("ascii", errors="replace") if isinstance(field, bytes) else field
    return text.split("\0", 1)[0]


def decode_value(value: float, param_type: int) -> float:
    """A received ``param_value`` as the parameter's value: integer types rounded (C-cast encoding)."""
    return float(round(value)) if param_type in INT_TYPES and math.isfinite(value) else float(value)


def build_param_request_read(target_system: int, target_component: int, name: str) -> MavMessage:
    """PARAM_REQUEST_READ by name (``param_index`` -1)."""
    return mavlink2.MAVLink_param_request_read_message(target_system, target_component, param_id(name), NO_INDEX)


def build_param_request_read_index(target_system: int, target_component: int, index: int) -> MavMessage:
    """PARAM_REQUEST_READ by index (``param_id`` empty)."""
    return mavlink2.MAVLink_param_request_read_message(target_system, target_component, b"\0" * PARAM_ID_LEN,
                                                       index)


def build_param_request_list(target_system: int, target_component: int) -> MavMessage:
    """PARAM_REQUEST_LIST: every parameter, one PARAM_VALUE each."""
    return mavlink2.MAVLink_param_request_list_message(target_system, target_component)


def build_param_set(target_system: int, target_component: int, name: str, value: float,
                    param_type: int) -> MavMessage:
    """PARAM_SET of ``name`` to ``value`` (C-cast float encoding; ``param_type`` as the FC reported it)."""
    return mavlink2.MAVLink_param_set_message(target_system, target_component, param_id(name), float(value),
                                              param_type)


def build_param_value(name: str, value: float, param_type: int, count: int, index: int) -> MavMessage:
    """PARAM_VALUE as ArduPilot sends it: the value C-cast to float; ``index`` 65535 answers a read by name."""
    return mavlink2.MAVLink_param_value_message(param_id(name), float(value), param_type, count, index & 0xFFFF)
