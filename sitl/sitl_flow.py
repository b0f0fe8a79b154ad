"""A live SFM3000 on the daemon's I2C bus for the SITL run, fed from SITL's latest truth.

:class:`LiveSfm3000Bus` answers the daemon's SFM3000 session at the level of
``smbus2.SMBus.i2c_rdwr`` as :class:`quadlocd.sim.fake_devices.FakeSfm3000Bus` does (soft reset,
serial number, start command, the invalid first read after a start), but each flow word is
made at the moment of the read from the latest :class:`FlowTruth`, through the project's own
sensor model :func:`quadlocd.sim.sensors.flow.simulate_flow` evaluated on a one-instant
:class:`~quadlocd.sim.truth.Truth`: scale factor, bias, zero offset, 0.5 % noise, propwash,
14-bit quantisation and saturation are the model's. The model's duct turbulence (a Gauss-Markov
process) is switched off in :data:`SITL_FLOW_MODEL`: SITL's wind is steady (``SIM_WIND_TURB 0``),
and a model evaluated one read at a time could not keep its correlation.

Faults (:class:`FlowFault`): ``stuck`` repeats the last word read before the fault, ``dead``
fails every transfer with EIO, from the fault's start to the end of the run.
"""

from __future__ import annotations

import dataclasses
import errno
import math
import time
from dataclasses import dataclass
from typing import Any, Final, Literal

import numpy as np
from numpy.typing import NDArray

from quadlocd.sim.fake_devices import Sfm3000Emulator
from quadlocd.sim.sensors.flow import FlowModel, simulate_flow
from quadlocd.sim.truth import Truth

Vec = NDArray[np.float64]

SITL_FLOW_MODEL: Final = dataclasses.replace(FlowModel(), turbulence_sigma_mps=0.0)
"""The project's flow model (tube along body x, s_f 1.1, b_f 0.05 m/s, ...) without duct turbulence."""
GRAVITY_MPS2: Final = 9.80665
"""Standard gravity, m/s^2 (the model scales the rotor wash by sqrt(|f_b| / g))."""
_READ_DT_S: Final = 0.01
"""Grid spacing of the one-instant truth, s (any value: the model's turbulence is off)."""

FaultKind = Literal["stuck", "dead"]


@dataclass(frozen=True)
class FlowTruth:
    """What the flow model needs of SITL's truth at one instant (SIM_STATE)."""

    v_n: Vec
    """Vehicle velocity, NED, m/s."""
    q_nb: Vec
    """Attitude quaternion body (FRD) -> NED, scalar first."""
    euler: tuple[float, float, float]
    """Roll, pitch, yaw (ZYX), rad."""
    f_b: Vec
    """Specific force in FRD, m/s^2."""
    motors_on: bool
    """The vehicle is armed (the rotors turn)."""


def wind_ned(speed_mps: float, from_deg: float) -> Vec:
    """SITL's horizontal wind as an air velocity in NED (m/s): ``SIM_WIND_SPD`` blowing from
    ``SIM_WIND_DIR`` degrees (SITL's ``Aircraft::update_wind``, level wind, no turbulence)."""
    a = math.radians(from_deg)
    return np.array([-speed_mps * math.cos(a), -speed_mps * math.sin(a), 0.0])


def flow_raw(state: FlowTruth, wind_n: Vec, model: FlowModel, rng: np.random.Generator) -> int:
    """One SFM3000 raw flow word for the truth ``state`` in the air moving at ``wind_n`` (NED m/s)."""
    two = np.ones((2, 1))
    truth = Truth(t=np.array([0.0, _READ_DT_S]), p_n=np.zeros((2, 3)), v_n=two * state.v_n, a_n=np.zeros((2, 3)),
                  q_nb=two * state.q_nb, euler=two * np.asarray(state.euler), omega_b=np.zeros((2, 3)),
                  f_b=two * state.f_b, wind_n=two * wind_n, gravity_mps2=GRAVITY_MPS2,
                  motors_on=np.array([state.motors_on] * 2))
    return int(simulate_flow(truth, model, 1.0 / _READ_DT_S, rng).raw[0])


def flow_config(model: FlowModel) -> dict[str, Any]:
    """The daemon's ``[flow]`` table matching ``model``: the nominal duct factor and conversion, and
    the installation's calibration (paper eq. 10). The daemon's ``v_f`` includes the sensor's
    zero offset, so the bias is ``b_f + offset_slm * mps_per_slm``."""
    return {"enabled": True, "offset": model.raw_offset, "scale": model.raw_scale, "mps_per_slm": model.mps_per_slm,
            "axis_body": list(model.axis_body), "scale_factor": model.scale_factor,
            "bias_mps": round(model.bias_mps + model.offset_slm * model.mps_per_slm, 6)}


class LiveSfm3000Bus(Sfm3000Emulator):
    """An I2C bus with a simulated SFM3000 at ``address``, fed with :attr:`latest` (module docstring).

    Transfers run in the daemon's I2C worker thread; :attr:`latest` is replaced whole by the
    event loop, and the fault is armed with :meth:`fail_at` (``time.monotonic`` s).
    """

    def __init__(self, wind_n: Vec, rng: np.random.Generator, *, model: FlowModel = SITL_FLOW_MODEL,
                 address: int = 0x40) -> None:
        super().__init__(address)
        self.wind_n = wind_n
        self.model = model
        self.latest: FlowTruth | None = None
        self._rng = rng
        self._last_raw: int | None = None
        self._fault: tuple[FaultKind, float] | None = None

    def fail_at(self, kind: FaultKind, t_monotonic: float) -> None:
        """From ``t_monotonic`` (``time.monotonic`` s) on, the sensor is ``stuck`` or ``dead``."""
        self._fault = (kind, t_monotonic)

    def fault_now(self) -> FaultKind | None:
        """The fault in effect now, if any."""
        if self._fault is None or time.monotonic() < self._fault[1]:
            return None
        return self._fault[0]

    def open(self) -> LiveSfm3000Bus:
        """The daemon's ``bus_factory``."""
        return self

    def _bus_error(self) -> bool:
        return self.fault_now() == "dead"

    def _measurement(self) -> int:
        state = self.latest
        if state is None:
            raise OSError(errno.EREMOTEIO, "Remote I/O error")  # no truth yet: no new result (NACK)
        if self.fault_now() != "stuck" or self._last_raw is None:
            self._last_raw = flow_raw(state, self.wind_n, self.model, self._rng)
        return self._last_raw
