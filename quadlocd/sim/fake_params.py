"""An ArduPilot-like parameter store for the fake flight controllers, with the parameter protocol.

:class:`FakeParameters` holds the parameters of ArduCopter that quadlocd cares about, with ArduCopter's
defaults (``AP_*.cpp`` ``var_info`` tables, master of July 2025) for one of three firmware generations
(they name a few parameters differently):

| generation | GPS type | arming checks | stream rates of MAVLink channel k |
|---|---|---|---|
| ``"4.5"`` | GPS_TYPE | ARMING_CHECK | SRk_RAW_SENS, SRk_EXTRA1, ... |
| ``"4.6"`` | GPS1_TYPE | ARMING_CHECK | SRk_... |
| ``"4.7"`` | GPS1_TYPE | ARMING_SKIPCHK | MAV(k+1)_RAW_SENS, ... |

A ``.parm`` text (``NAME VALUE`` lines) loads as SITL's ``--defaults`` files do: it replaces defaults,
names the firmware lacks are skipped. :meth:`FakeParameters.handle` answers PARAM_REQUEST_READ (by name
or index), PARAM_REQUEST_LIST and PARAM_SET with PARAM_VALUE messages as ArduPilot does (C-cast float
values, nothing at all for an unknown name). A set value is saved at once (the "EEPROM") and survives
:meth:`FakeParameters.reboot`; what the vehicle *acts on* for the parameters that need a reboot is
:attr:`FakeParameters.boot`, the values of the last boot.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Final, Literal

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from quadlocd.protocols import mavlink_params
from quadlocd.protocols.mavlink import MavMessage

Firmware = Literal["4.5", "4.6", "4.7"]
INT8: Final = mavlink2.MAV_PARAM_TYPE_INT8
INT16: Final = mavlink2.MAV_PARAM_TYPE_INT16
INT32: Final = mavlink2.MAV_PARAM_TYPE_INT32
REAL32: Final = mavlink2.MAV_PARAM_TYPE_REAL32
SERIAL_PORTS: Final = 4
"""SERIAL0..SERIAL3 (USB, TELEM1, TELEM2, GPS)."""
_SERIAL_DEFAULTS: Final = ((2, 115), (2, 57), (2, 57), (5, 38))
"""(SERIALn_PROTOCOL, SERIALn_BAUD) defaults of ArduCopter: MAVLink 2 on 0-2, GPS on 3."""
_STREAM_GROUPS: Final = ("RAW_SENS", "EXT_STAT", "RC_CHAN", "POSITION", "EXTRA1", "EXTRA2", "EXTRA3", "PARAMS")

_COMMON: Final[dict[str, tuple[int, float]]] = {
    "SYSID_THISMAV": (INT16, 1), "SCHED_LOOP_RATE": (INT16, 400),
    "AHRS_EKF_TYPE": (INT8, 3), "EK2_ENABLE": (INT8, 0), "EK3_ENABLE": (INT8, 1),
    "EK3_SRC1_POSXY": (INT8, 3), "EK3_SRC1_VELXY": (INT8, 3), "EK3_SRC1_POSZ": (INT8, 1),
    "EK3_SRC1_VELZ": (INT8, 3), "EK3_SRC1_YAW": (INT8, 1),
    "VISO_TYPE": (INT8, 0), "VISO_POS_X": (REAL32, 0), "VISO_POS_Y": (REAL32, 0), "VISO_POS_Z": (REAL32, 0),
    "VISO_ORIENT": (INT8, 0), "VISO_SCALE": (REAL32, 1), "VISO_DELAY_MS": (INT16, 10),
    "VISO_VEL_M_NSE": (REAL32, 0.1), "VISO_POS_M_NSE": (REAL32, 0.2), "VISO_YAW_M_NSE": (REAL32, 0.2),
    "VISO_QUAL_MIN": (INT8, 0),
    "COMPASS_ENABLE": (INT8, 1), "COMPASS_USE": (INT8, 1), "COMPASS_USE2": (INT8, 1), "COMPASS_USE3": (INT8, 1),
    "FS_EKF_ACTION": (INT8, 1), "FS_EKF_THRESH": (REAL32, 0.8), "BRD_SER2_RTSCTS": (INT8, 2),
}


EXTERNALNAV_PARM: Final = """\
SERIAL2_PROTOCOL 2
SERIAL2_BAUD 921
BRD_SER2_RTSCTS 0
AHRS_EKF_TYPE 3
EK3_ENABLE 1
EK2_ENABLE 0
VISO_TYPE 1
VISO_POS_X 0
VISO_POS_Y 0
VISO_POS_Z 0
VISO_SCALE 1
VISO_DELAY_MS 10
VISO_POS_M_NSE 0.05
VISO_YAW_M_NSE 0.05
VISO_VEL_M_NSE 0.1
VISO_QUAL_MIN 0
EK3_SRC1_POSXY 6
EK3_SRC1_VELXY 6
EK3_SRC1_POSZ 1
EK3_SRC1_VELZ 6
EK3_SRC1_YAW 6
GPS1_TYPE 0
COMPASS_ENABLE 1
COMPASS_USE 0
COMPASS_USE2 0
COMPASS_USE3 0
ARMING_CHECK 1043958
FS_EKF_ACTION 1
FS_EKF_THRESH 0.8
"""
"""The values of ``configs/ardupilot-externalnav.parm`` (which an installed package does not have; a test keeps the
two equal): the simulated vehicle's FC is set up with them (:class:`quadlocd.sim.harness.Harness`)."""


def _table(firmware: Firmware) -> dict[str, tuple[int, float]]:
    """Name -> (MAV_PARAM_TYPE, default) for ``firmware``."""
    table = dict(_COMMON)
    table["GPS_TYPE" if firmware == "4.5" else "GPS1_TYPE"] = (INT8, 1)
    table["ARMING_SKIPCHK" if firmware == "4.7" else "ARMING_CHECK"] = (INT32, 0 if firmware == "4.7" else 1)
    for n, (protocol, baud) in enumerate(_SERIAL_DEFAULTS):
        table[f"SERIAL{n}_PROTOCOL"] = (INT8, protocol)
        table[f"SERIAL{n}_BAUD"] = (INT32, baud)
    for channel in range(SERIAL_PORTS - 1):
        prefix = f"MAV{channel + 1}_" if firmware == "4.7" else f"SR{channel}_"
        for group in _STREAM_GROUPS:
            table[prefix + group] = (INT16, 0)
    return table


def parse_parm(text: str) -> dict[str, float]:
    """``NAME VALUE`` lines (``#`` comments, blank lines; a comma also separates) -> name -> value."""
    values: dict[str, float] = {}
    for line in text.splitlines():
        words = line.split("#", 1)[0].replace(",", " ").split()
        if len(words) >= 2:
            values[words[0]] = float(words[1])
    return values


class FakeParameters:
    """The parameters of one fake ArduPilot (module docstring); ``parm_texts``: ``.parm`` files loaded as defaults."""

    def __init__(self, firmware: Firmware = "4.6", parm_texts: Iterable[str] = ()) -> None:
        self.firmware = firmware
        table = _table(firmware)
        self.types = {name: kind for name, (kind, _) in table.items()}
        self._defaults = {name: float(value) for name, (_, value) in table.items()}
        for text in parm_texts:
            self._defaults.update({k: v for k, v in parse_parm(text).items() if k in self.types})
        self._names = sorted(self.types)
        self.eeprom: dict[str, float] = {}
        """Saved values (what PARAM_SET wrote), loaded at every boot over the defaults."""
        self.values: dict[str, float] = {}
        """The values now (what PARAM_VALUE reports)."""
        self.boot: dict[str, float] = {}
        """The values at the last boot (what parameters that need a reboot act with)."""
        self.sets = 0
        """PARAM_SETs accepted."""
        self.reboot()

    def reboot(self) -> None:
        """Boot: defaults, then the EEPROM."""
        self.values = {**self._defaults, **self.eeprom}
        self.boot = dict(self.values)

    def store(self, name: str, value: float) -> None:
        """Set and save ``name`` (as a ground station did earlier); KeyError for a name this firmware lacks."""
        self.values[name] = self._cast(name, value)
        self.eeprom[name] = self.values[name]

    def _cast(self, name: str, value: float) -> float:
        """ArduPilot's ``set_float``: integer types keep the integer part (C cast)."""
        return float(math.trunc(value)) if self.types[name] in mavlink_params.INT_TYPES else float(value)

    def _value(self, name: str) -> MavMessage:
        return mavlink_params.build_param_value(name, self.values[name], self.types[name], len(self._names),
                                                self._names.index(name))

    def handle(self, msg: MavMessage) -> list[MavMessage]:
        """The PARAM_VALUE replies to one PARAM_* message (an empty list for an unknown name or other messages)."""
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            return [self._value(name) for name in self._names]
        if kind == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                return [self._value(self._names[msg.param_index])] if msg.param_index < len(self._names) else []
            name = mavlink_params.param_name(msg.param_id)
            if name not in self.values:
                return []
            reply = self._value(name)
            reply.param_index = 0xFFFF  # ArduPilot echoes the request's -1
            return [reply]
        if kind == "PARAM_SET":
            name = mavlink_params.param_name(msg.param_id)
            if name not in self.values or not math.isfinite(msg.param_value):
                return []
            self.store(name, msg.param_value)
            self.sets += 1
            return [self._value(name)]
        return []
