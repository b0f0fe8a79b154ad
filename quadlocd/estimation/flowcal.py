"""Mass-flow sensor calibration (paper eqs. 10-15, in the corrected form of paper-notes.md).

Model (eq. 10): ``v_ref = (v_f - b_f) / s_f``, i.e. ``v_f = s_f v_ref + b_f``, with ``v_f`` the
flow sensor's speed along the tube (m/s) and ``v_ref`` a reference speed along the same axis
(m/s: the EKF's velocity while ultrasonic updates are fused, or differentiated and low-passed
ultrasonic positions). The model is linear in ``(s_f, b_f)``, so (weighted) ordinary least
squares of ``v_f`` on ``v_ref`` solves it in closed form; the printed H_fc and z_fc of
eqs. 13-14 are not used.

Covariance: the weights are relative importances (selection, forgetting), the noise is taken
as equal for all samples, and its variance is estimated from the weighted residuals with
``n_eff - 2`` degrees of freedom, ``n_eff = (sum w)^2 / sum w^2`` (Kish). For equal weights this
is the textbook ``sigma^2 (X^T X)^-1``.

Noise in ``v_ref`` biases the scale towards zero by ``var(noise) / var(v_ref)`` (regression
dilution): low-pass the reference and fly a wide range of speeds. The fit is refused, with the
reason, when the data cannot separate scale from bias (``FlowCalParams``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
SpeedT = TypeVar("SpeedT", float, Array)


@dataclass(frozen=True)
class FlowCalibration:
    """Scale factor ``s_f`` (dimensionless) and bias ``b_f`` (m/s) of eq. 10 (config ``[flow]``)."""

    scale: float = 1.0
    bias_mps: float = 0.0

    def apply(self, v_f: SpeedT) -> SpeedT:
        """Calibrated speed ``(v_f - b_f) / s_f``, m/s (a float or an array)."""
        return (v_f - self.bias_mps) / self.scale


@dataclass(frozen=True)
class FlowCalParams:
    """Documented minimums below which a calibration is refused."""

    min_samples: float = 100.0
    """Smallest effective number of samples ``n_eff`` (1 s of flight at 100 Hz)."""
    min_speed_spread_mps: float = 0.3
    """Smallest weighted standard deviation of ``v_ref``, m/s: without it bias and scale are
    confounded (half the time at 0.5 m/s, half at 1.5 m/s gives 0.5)."""
    max_scale_sigma: float = 0.02
    """Largest accepted standard deviation of the scale factor (2 %)."""


@dataclass(frozen=True)
class FlowSelectParams:
    """Which samples are level, steady, forward flight (used by :func:`select_samples`)."""

    max_pitch_rad: float = math.radians(10.0)
    max_roll_rad: float = math.radians(10.0)
    max_accel_mps2: float = 0.5
    """Largest acceleration magnitude of the reference, m/s^2."""
    min_speed_mps: float = 0.3
    """Smallest forward reference speed along the tube axis, m/s."""
    max_lateral_mps: float = 0.3
    """Largest reference speed across the tube axis, m/s."""


@dataclass(frozen=True)
class FlowFit:
    """Outcome of a calibration; ``calibration`` is None when refused (see ``reason``)."""

    calibration: FlowCalibration | None
    cov: Array
    """(2, 2) covariance of ``(s_f, b_f)`` (units 1 and m/s); NaN when not computable."""
    residual_rms_mps: float
    """Weighted RMS of ``v_f - s_f v_ref - b_f``, m/s."""
    n_eff: float
    speed_spread_mps: float
    """Weighted standard deviation of ``v_ref``, m/s."""
    reason: str | None
    """Why the fit was refused; None when ``calibration`` is usable."""


def select_samples(pitch: ArrayLike, roll: ArrayLike, accel_mps2: ArrayLike, v_fwd_mps: ArrayLike,
                   v_lat_mps: ArrayLike, *, params: FlowSelectParams | None = None) -> NDArray[np.bool_]:
    """Mask of the samples usable for calibration: level, steady, forward flight.

    Arrays of equal length: pitch and roll (rad), the reference acceleration magnitude (m/s^2),
    the reference speed along the tube axis and across it (m/s).
    """
    p = params or FlowSelectParams()
    return np.asarray(
        (np.abs(np.asarray(pitch, dtype=float)) <= p.max_pitch_rad)
        & (np.abs(np.asarray(roll, dtype=float)) <= p.max_roll_rad)
        & (np.asarray(accel_mps2, dtype=float) <= p.max_accel_mps2)
        & (np.asarray(v_fwd_mps, dtype=float) >= p.min_speed_mps)
        & (np.abs(np.asarray(v_lat_mps, dtype=float)) <= p.max_lateral_mps),
        dtype=bool,
    )


def fit_flow_calibration(v_f: ArrayLike, v_ref: ArrayLike, weights: ArrayLike | None = None,
                         params: FlowCalParams | None = None) -> FlowFit:
    """Least-squares ``(s_f, b_f)`` from flow speeds and reference speeds (m/s, equal lengths)."""
    y = np.asarray(v_f, dtype=float)
    x = np.asarray(v_ref, dtype=float)
    w = np.ones_like(x) if weights is None else np.asarray(weights, dtype=float)
    if not x.shape == y.shape == w.shape or x.ndim != 1:
        raise ValueError(f"v_f, v_ref and weights must be 1-D of one length: {y.shape}, {x.shape}, {w.shape}")
    keep = np.isfinite(x) & np.isfinite(y) & np.isfinite(w) & (w > 0.0)
    x, y, w = x[keep], y[keep], w[keep]
    sw = float(w.sum())
    if sw == 0.0:
        return _solve(_Moments(), params or FlowCalParams())
    mx = float(w @ x) / sw
    my = float(w @ y) / sw
    dx, dy = x - mx, y - my
    m = _Moments(sw, float(w @ w), mx, my, float(w @ (dx * dx)), float(w @ (dx * dy)), float(w @ (dy * dy)))
    return _solve(m, params or FlowCalParams())


class OnlineFlowCalibration:
    """Running calibration: weighted least squares with exponential forgetting.

    ``forgetting`` (0 < lambda <= 1) multiplies all earlier weights at each :meth:`add`; the
    memory is about ``1 / (1 - lambda)`` samples (0.9998: 5000 samples, 50 s at 100 Hz); 1 keeps
    everything and equals :func:`fit_flow_calibration`. The sums are updated in the centred
    (Welford) form, so long runs do not lose precision.
    """

    def __init__(self, forgetting: float = 0.9998, params: FlowCalParams | None = None) -> None:
        if not 0.0 < forgetting <= 1.0:
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting}")
        self._lam = forgetting
        self._params = params or FlowCalParams()
        self._m = _Moments()
        self._fit: FlowFit | None = None  # estimate() of the current moments

    def add(self, v_f: float, v_ref: float, weight: float = 1.0) -> None:
        """Add one sample: flow speed and reference speed along the tube (m/s), relative weight."""
        if not (math.isfinite(v_f) and math.isfinite(v_ref) and math.isfinite(weight)) or weight <= 0.0:
            return
        m, lam = self._m, self._lam
        sw = lam * m.sw + weight
        dx, dy = v_ref - m.mx, v_f - m.my
        mx = m.mx + weight / sw * dx
        my = m.my + weight / sw * dy
        self._fit = None
        self._m = _Moments(
            sw, lam * lam * m.sw2 + weight * weight, mx, my,
            lam * m.sxx + weight * dx * (v_ref - mx),
            lam * m.sxy + weight * dx * (v_f - my),
            lam * m.syy + weight * dy * (v_f - my),
        )

    def estimate(self) -> FlowFit:
        """The calibration from the samples so far (refused, with the reason, until the minimums hold)."""
        if self._fit is None:
            self._fit = _solve(self._m, self._params)
        return self._fit


@dataclass(frozen=True)
class _Moments:
    """Weighted sums: ``sw = sum w``, ``sw2 = sum w^2``, means of x = v_ref and y = v_f, centred
    second moments ``sxx = sum w (x - mx)^2``, ``sxy``, ``syy``."""

    sw: float = 0.0
    sw2: float = 0.0
    mx: float = 0.0
    my: float = 0.0
    sxx: float = 0.0
    sxy: float = 0.0
    syy: float = 0.0


def _solve(m: _Moments, p: FlowCalParams) -> FlowFit:
    nan_cov = np.full((2, 2), math.nan)
    n_eff = m.sw * m.sw / m.sw2 if m.sw2 > 0.0 else 0.0
    spread = math.sqrt(max(m.sxx, 0.0) / m.sw) if m.sw > 0.0 else 0.0
    if n_eff < max(p.min_samples, 3.0):
        return FlowFit(None, nan_cov, math.nan, n_eff, spread,
                       f"{n_eff:.0f} effective samples, fewer than the minimum {max(p.min_samples, 3.0):.0f}")
    if spread < p.min_speed_spread_mps:
        return FlowFit(None, nan_cov, math.nan, n_eff, spread,
                       f"reference speed spread {spread:.3f} m/s below the minimum {p.min_speed_spread_mps} m/s: "
                       "bias and scale cannot be separated; fly at several speeds")
    scale = m.sxy / m.sxx
    bias = m.my - scale * m.mx
    rss = max(m.syy - scale * m.sxy, 0.0)
    # Noise variance sigma^2 = rss / sw * n_eff / (n_eff - 2); the covariance of the weighted
    # estimate with equal-noise samples is then sigma^2 (sw / n_eff) (X^T W X)^-1 (centred form).
    k = rss / (n_eff - 2.0)
    cov = k * np.array([[1.0 / m.sxx, -m.mx / m.sxx], [-m.mx / m.sxx, 1.0 / m.sw + m.mx * m.mx / m.sxx]])
    rms = math.sqrt(rss / m.sw)
    if scale <= 0.0:
        return FlowFit(None, cov, rms, n_eff, spread,
                       f"scale factor {scale:.3f} is not positive: is the tube axis reversed?")
    scale_sigma = math.sqrt(cov[0, 0])
    if scale_sigma > p.max_scale_sigma:
        return FlowFit(None, cov, rms, n_eff, spread,
                       f"scale factor uncertainty {scale_sigma:.3f} above the maximum {p.max_scale_sigma}")
    return FlowFit(FlowCalibration(scale, bias), cov, rms, n_eff, spread, None)
