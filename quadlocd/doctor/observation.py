"""What the doctor observed on the flight-controller link: plain data, the input of the checks."""

from __future__ import annotations

from dataclasses import dataclass, field

from quadlocd.core.timebase import ClockQuality
from quadlocd.doctor.param_client import Param


@dataclass(frozen=True, slots=True)
class StreamStats:
    """One message stream: ``requested_hz`` (0: not requested), ``received`` in the window, first/last arrival (s)."""

    name: str
    msg_id: int
    requested_hz: float
    received: int
    first_s: float | None = None
    last_s: float | None = None
    result: int | None = None
    """MAV_RESULT of our SET_MESSAGE_INTERVAL (None: unacknowledged, or not requested)."""

    def achieved_hz(self, window_s: float) -> float:
        """Messages per second: over first..last arrival when that spans most of the window, else count / window."""
        if self.received >= 2 and self.first_s is not None and self.last_s is not None:
            span = self.last_s - self.first_s
            if span >= 0.5 * window_s:
                return (self.received - 1) / span
        return self.received / window_s if window_s > 0 else 0.0


@dataclass
class Observation:
    """Everything one doctor run saw. Times in seconds, positions NED metres from the FC's origin."""

    params: dict[str, Param | None] = field(default_factory=dict)
    """Name -> the FC's value, None where it never answered (absent on this firmware)."""
    fc_serial: int | None = None
    """The FC's SERIALn this link is on (``--fc-serial``), None: unknown."""
    serial_link: bool = False
    """The link is a serial device (its baud is ``[mavlink] baud``), not a network socket."""
    streams: list[StreamStats] = field(default_factory=list)
    window_s: float = 0.0
    """How long the streams were counted, s."""
    origin: tuple[int, int, int] | None = None
    """The FC's GPS_GLOBAL_ORIGIN (degE7, degE7, mm), None: no answer (no origin set yet)."""
    clock: ClockQuality | None = None
    """TIMESYNC evidence (:class:`~quadlocd.core.timebase.FcClock`)."""
    ekf_flags: int | None = None
    """The last EKF_STATUS_REPORT flags (EKF_STATUS_FLAGS), None: none received."""
    local_position: tuple[float, float, float] | None = None
    """The last LOCAL_POSITION_NED (x, y, z), m."""
    vision_position: tuple[float, float, float] | None = None
    """The last VISION_POSITION_ESTIMATE from our component seen on the link (x, y, z), m."""
    vision_received: int = 0
    """VISION_POSITION_ESTIMATEs from our component seen on the link (ArduPilot routes them between links)."""
    statustexts: list[str] = field(default_factory=list)
    """The FC's STATUSTEXTs during the observation."""

    def value(self, name: str) -> float | None:
        """``name``'s value, None if absent or not read."""
        param = self.params.get(name)
        return None if param is None else param.value
