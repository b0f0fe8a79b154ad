"""Consumers of estimator outputs: the estimate CSV (interfaces.md section 3)."""

from __future__ import annotations

import math
from typing import TextIO

import numpy as np

from quadlocd.core.outputs import NavSolution

ESTIMATE_COLUMNS = (
    "t,north,east,down,vn,ve,vd,roll,pitch,yaw,std_north,std_east,std_down,in_outage,"
    "std_vn,std_ve,std_vd,std_yaw,mode,since_position_s,reset_counter"
)
"""The leading columns are the contract; the rest are quadlocd's extensions (appended only)."""

_STD_INDEX = np.array([0, 1, 2, 3, 4, 5, 8])
"""Diagonal entries of P written as standard deviations: position, velocity, yaw."""


class EstimateCsvWriter:
    """Writes one row per solution, optionally decimated to ``output_hz`` (0: every solution)."""

    def __init__(self, stream: TextIO, output_hz: float = 0.0) -> None:
        self.stream = stream
        self.period = 1.0 / output_hz if output_hz > 0.0 else 0.0
        self._next_t = -math.inf
        self.rows = 0
        stream.write(ESTIMATE_COLUMNS + "\n")

    def write(self, sol: NavSolution, in_outage: bool) -> None:
        """Append ``sol`` (if due) with its outage flag."""
        if sol.t < self._next_t:
            return
        self._next_t = sol.t + self.period if self.period else -math.inf
        pn, pe, pd = sol.p_n.tolist()
        vn, ve, vd = sol.v_n.tolist()
        roll, pitch, yaw = sol.euler
        s_n, s_e, s_d, s_vn, s_ve, s_vd, s_yaw = np.sqrt(sol.P.diagonal()[_STD_INDEX]).tolist()
        since = sol.since_position_s if math.isfinite(sol.since_position_s) else -1.0
        self.stream.write(
            f"{sol.t:.6f},{pn:.5f},{pe:.5f},{pd:.5f},{vn:.5f},{ve:.5f},{vd:.5f},"
            f"{roll:.6f},{pitch:.6f},{yaw:.6f},{s_n:.5f},{s_e:.5f},{s_d:.5f},{int(in_outage)},"
            f"{s_vn:.5f},{s_ve:.5f},{s_vd:.5f},{s_yaw:.6f},{sol.mode},{since:.3f},{sol.reset_counter}\n"
        )
        self.rows += 1
