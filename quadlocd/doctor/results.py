"""One check's result, and the parameter facts shared by the checks and ``--fix``."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Final, Literal

Status = Literal["ok", "warn", "FAIL", "n/a"]

REBOOT_REQUIRED: Final = frozenset({"VISO_TYPE", "GPS1_TYPE", "GPS_TYPE", "EK3_ENABLE", "COMPASS_ENABLE",
                                    "AHRS_EKF_TYPE"})
"""Parameters that take effect at the next boot. ``@RebootRequired: True`` in ArduPilot (master of July 2025,
``AP_VisualOdom.cpp`` VISO_TYPE, ``AP_GPS.cpp`` GPS_TYPE/GPS1_TYPE, ``AP_NavEKF3.cpp`` EK3_ENABLE,
``AP_Compass.cpp`` COMPASS_ENABLE, ``AP_SerialManager.cpp`` SERIALn_PROTOCOL); and, not flagged there but only
read when the thing they configure starts: AHRS_EKF_TYPE (the EKF a boot starts with), SERIALn_BAUD (the port is
opened at boot) and EK3_SRCn_* (EKF3 reads them live, but initialises on the sources it booted with)."""
_REBOOT_PATTERN: Final = re.compile(r"SERIAL\d+_(PROTOCOL|BAUD)|EK3_SRC\d_\w+")


def needs_reboot(name: str) -> bool:
    """Whether a change of ``name`` takes effect only after the flight controller reboots."""
    return name in REBOOT_REQUIRED or _REBOOT_PATTERN.fullmatch(name) is not None


def shown(value: float) -> str:
    """A parameter value as ArduPilot's tools show it: integers without a decimal point."""
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


@dataclass(frozen=True, slots=True)
class Result:
    """One check: its ``status``, what was ``found``, what was ``expected``, the exact ``fix`` ("" when ok).

    ``set_param``: (name, value) that ``--fix`` sets with PARAM_SET, None where no parameter fixes it.
    ``brief``: the fix in a few words, for the daemon's 50-character STATUSTEXT ("" where ``set_param`` says it).
    """

    check: str
    status: Status
    found: str
    expected: str
    fix: str = ""
    set_param: tuple[str, float] | None = None
    brief: str = ""

    def as_dict(self) -> dict[str, object]:
        """The JSON form."""
        out: dict[str, object] = {"check": self.check, "status": self.status, "found": self.found,
                                  "expected": self.expected, "fix": self.fix}
        if self.set_param is not None:
            out["set_param"] = {"name": self.set_param[0], "value": self.set_param[1],
                                "reboot_required": needs_reboot(self.set_param[0])}
        return out


def param_fix(name: str, value: float) -> str:
    """The fix text of a parameter to set."""
    reboot = ", then reboot the flight controller" if needs_reboot(name) else ""
    return f"set {name} = {shown(value)} (quadlocd doctor --fix does){reboot}"
