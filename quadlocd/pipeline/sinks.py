"""Consumers of estimator outputs: the estimate CSV (interfaces.md section 3)."""

from __future__ import annotations

import math
from typing import TextIO

from quadlocd.core.outputs import NavSolution

ESTIMATE_COLUMNS = (
    "t,north,east,down,vn,ve,vd,roll,pitch,yaw,std_north,std_east,std_down,in_outage,"
    "std_vn,std_ve,std_vd,std_yaw,mode,since_position_s,reset_counter"
)
"""The leading columns are the contract; the rest are quadlocd's extensions (appended only)."""

_ROW = "%.6f,%.5f,%.5f,%.5f,%.5f,%.5f,%.5f,%.6f,%.6f,%.6f,%.5f,%.5f,%.5f,%d,%.5f,%.5f,%.5f,%.6f,%s,%.3f,%d\n"
"""One row of ESTIMATE_COLUMNS (units: s, m, m/s, rad; the std_* columns from the diagonal of P)."""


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
        d = sol.P.diagonal().tolist()
        # Standard deviations as np.sqrt gives them: NaN for a negative or NaN variance.
        s_n, s_e, s_d, s_vn, s_ve, s_vd, s_yaw = [
            math.sqrt(x) if x >= 0.0 else math.nan for x in (d[0], d[1], d[2], d[3], d[4], d[5], d[8])]
        since = sol.since_position_s if math.isfinite(sol.since_position_s) else -1.0
        self.stream.write(_ROW % (sol.t, pn, pe, pd, vn, ve, vd, roll, pitch, yaw, s_n, s_e, s_d, in_outage,
                                  s_vn, s_ve, s_vd, s_yaw, sol.mode, since, sol.reset_counter))
        self.rows += 1
