"""Ranges from a body point (the Marvelmind antenna) to beacons at known NED positions.

``h = |r|`` with ``r = p_n + C_nb l_b - beacon_n``; with ``u = r / |r|``:
``H_DP = u^T``, ``H_PSI = u^T [(C_nb l_b) x]`` (see :mod:`.position`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from quadlocd.core.frames import dcm_from_quat, skew
from quadlocd.estimation.measurements import Measurement
from quadlocd.estimation.state import DP, N_STATES, PSI, Array, NominalState


def beacon_range(state: NominalState, range_meas_m: float, beacon_n: Array, lever_b: Array,
                 sigma_m: float) -> Measurement:
    """Innovation of a measured range (m) to ``beacon_n`` (m, NED) from lever arm ``lever_b`` (m, FRD)."""
    return beacon_ranges(state, [range_meas_m], np.asarray(beacon_n, dtype=float).reshape(1, 3), lever_b, sigma_m)


def beacon_ranges(state: NominalState, ranges_m: Sequence[float], beacons_n: Array, lever_b: Array,
                  sigma_m: float) -> Measurement:
    """k ranges at once: measured ranges (m) to the beacons ``beacons_n`` (k, 3; m, NED), each with std ``sigma_m``.

    Row i is :func:`beacon_range` of ``ranges_m[i]`` and ``beacons_n[i]``; ``R = sigma_m^2 I``.
    """
    arm_n = dcm_from_quat(state.q_nb) @ lever_b
    r = (state.p_n + arm_n) - beacons_n
    dist = np.sqrt(np.einsum("ij,ij->i", r, r))
    u = r / dist[:, None]
    H = np.zeros((len(dist), N_STATES))
    H[:, DP] = u
    H[:, PSI] = u @ skew(arm_n)
    return Measurement(dist - np.asarray(ranges_m, dtype=float), H, np.eye(len(dist)) * (sigma_m * sigma_m))
