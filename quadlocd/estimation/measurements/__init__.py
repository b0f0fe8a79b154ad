"""Measurement models: pure functions of the nominal state returning ``Measurement(z, H, R)``.

Each model computes ``z = h(x_computed) - z_measured`` (state.py's "INS minus measured"), its
Jacobian ``H = dz / d(dx)`` against the error vector (``quadlocd.estimation.state``) at the computed state (checked by
finite differences through ``state.inject_error``), and the noise covariance ``R``. Gating,
noise re-weighting and bookkeeping belong to the caller.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from quadlocd.estimation.state import Array


@dataclass(frozen=True, slots=True)
class Measurement:
    """Innovation ``z`` (m,), Jacobian ``H`` (m, N_STATES) and noise covariance ``R`` (m, m)."""

    z: Array
    H: Array
    R: Array

    def select(self, rows: Sequence[int] | NDArray[np.intp]) -> Measurement:
        """The measurement restricted to components ``rows`` (e.g. ``[0]``: forward velocity only)."""
        idx = np.asarray(rows, dtype=np.intp)
        return Measurement(self.z[idx], self.H[idx], self.R[idx[:, None], idx])
