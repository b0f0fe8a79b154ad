"""Kalman measurement update of the error state, with its own quality figures.

Measurements follow :mod:`quadlocd.estimation.state`: ``z = h(x_computed) - z_measured`` is
modelled as ``z = H dx + v``, ``v ~ N(0, R)``. The update returns the error estimate ``dx`` for
:func:`quadlocd.estimation.state.correct`; the updated covariance in the Joseph form
``(I - K H) P (I - K H)^T + K R K^T``, right for any gain, so rounding in K does not eat into
positive definiteness the way it does in ``(I - K H) P``; and the innovation statistics the
caller gates on: ``S = H P H^T + R``, the normalised innovations ``z_i / sqrt(S_ii)`` (paper
eq. 28) and the NIS ``z^T S^-1 z``. ``S`` is factored by Cholesky (LAPACK potrf/potrs/trtrs:
what ``scipy.linalg.cho_factor``/``solve_triangular`` wrap, without their per-call checks); it
is never inverted. The inputs are not modified.

:func:`update_sequential` is what the estimator fuses with: per-component gated scalar updates
(rank-two, exactly symmetric Joseph steps), done as one batch update when that is cheaper and
every component passes its gate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from quadlocd.core.errors import EstimatorDivergenceError
from quadlocd.estimation.state import Array


@dataclass(frozen=True, slots=True)
class UpdateResult:
    """Outcome of one update (m measurement components, n states)."""

    dx: Array
    """Error-state estimate (n,), to be applied with ``state.correct``."""
    P: Array
    """Updated covariance (n, n), symmetric."""
    innovation: Array
    """The innovation used (m,): ``z``, minus ``H dx_prior`` for a sequential scalar update."""
    S: Array
    """Innovation covariance ``H P H^T + R`` (m, m)."""
    normalized: Array
    """``innovation_i / sqrt(S_ii)`` (m,): N(0, 1) for a consistent filter."""
    nis: float
    """``innovation^T S^-1 innovation``: chi-square with m degrees of freedom if consistent."""


def update(P: Array, z: Array, H: Array, R: Array) -> UpdateResult:
    """Batch update with innovation ``z`` (m,), Jacobian ``H`` (m, n), noise covariance ``R`` (m, m).

    Raises :class:`EstimatorDivergenceError` if ``S`` is not positive definite or the NIS is
    not finite.
    """
    HP = H @ P  # (m, n); P symmetric, so (P H^T)^T
    S = HP @ H.T + R
    L, info = lapack.dpotrf(S, lower=1)
    if info != 0:
        raise EstimatorDivergenceError(f"innovation covariance not positive definite (potrf info {info})")
    Kt, info = lapack.dpotrs(L, HP, lower=1)  # K^T = S^-1 H P
    w, _ = lapack.dtrtrs(L, z, lower=1)
    nis = float(w @ w)
    if info != 0 or not math.isfinite(nis):
        raise EstimatorDivergenceError("non-finite innovation statistics")
    K = Kt.T
    AP = P - K @ HP  # (I - K H) P
    P_new = AP - (AP @ H.T) @ Kt + K @ R @ Kt
    return UpdateResult(K @ z, 0.5 * (P_new + P_new.T), z, S, z / np.sqrt(np.diag(S)), nis)


def _joseph_rank_one(P: Array, u: Array, s: float, k: Array) -> Array:
    """``(I - k h^T) P (I - k h^T)^T + r k k^T`` for ``u = P h``, ``s = h^T P h + r``, any gain ``k``.

    Expanded, it is ``P - k u^T - u k^T + s k k^T = P - (k w^T + w k^T)`` with ``w = u - (s/2) k``;
    ``kw + kw^T`` with ``kw = k w^T`` is exactly symmetric: a symmetric ``P`` stays exactly symmetric.
    """
    w = u - (0.5 * s) * k
    kw = k[:, None] * w
    return P - (kw + kw.T)


def update_scalar(P: Array, z: float, h_row: Array, r: float, dx_prior: Array | None = None) -> UpdateResult:
    """Update with one scalar component: innovation ``z``, Jacobian row ``h_row`` (n,), variance ``r``.

    For sequential processing of a measurement with diagonal R, pass the previous result's
    ``dx`` as ``dx_prior`` (the innovation becomes ``z - h_row . dx_prior`` and the returned
    ``dx`` includes ``dx_prior``) and its ``P``; the end result equals :func:`update` and the
    scalar NIS values add up to its NIS. O(n^2) flops (a rank-two Joseph update); for several
    components with per-component gates use :func:`update_sequential`.
    """
    Ph = P.dot(h_row)
    s = float(h_row.dot(Ph)) + r
    if not s > 0.0:
        raise EstimatorDivergenceError(f"innovation variance not positive ({s})")
    nu = z if dx_prior is None else z - float(h_row.dot(dx_prior))
    k = Ph / s
    dx = k * nu if dx_prior is None else dx_prior + k * nu
    nis = nu * nu / s
    if not math.isfinite(nis):
        raise EstimatorDivergenceError("non-finite innovation")
    return UpdateResult(dx, _symmetric(_joseph_rank_one(P, Ph, s, k)), np.array([nu]), np.array([[s]]),
                        np.array([nu / math.sqrt(s)]), nis)


@dataclass(slots=True)
class SequentialResult:
    """Outcome of :func:`update_sequential` (m components, n states)."""

    dx: Array
    """Error-state estimate (n,) of the accepted components (zero if none)."""
    P: Array
    """Covariance (n, n) after the accepted components (the input array itself if none)."""
    innovation: list[float]
    """Per component, ``z_i - h_i . dx`` with ``dx`` from the components before it."""
    variance: list[float]
    """Per component, ``s_i = h_i P h_i + r_i`` with ``P`` after the components before it."""
    ratio: list[float]
    """Per component, ``|innovation_i| / sqrt(variance_i) / gates_i``: above 1 it was refused."""
    fused: int
    """Number of accepted components."""


_BATCH_FROM = 3
"""From this many components one batch update is cheaper than the scalar steps (numpy's per-call cost)."""


def update_sequential(P: Array, z: Array, H: Array, r: Array, gates: Sequence[float]) -> SequentialResult:
    """Scalar updates with the components of ``z`` (m,) in order, rows of ``H`` (m, n), variances ``r`` (m,).

    Component i is refused (skipped) when its normalised innovation, given the components
    accepted before it, exceeds ``gates[i]``; each accepted one is a :func:`update_scalar` step.
    ``P`` must be exactly symmetric (the result then is); it is not modified. Raises
    :class:`EstimatorDivergenceError` for a non-positive innovation variance or a NaN innovation.

    With diagonal ``R`` the scalar steps equal one batch update, and their innovations and
    variances are the batch problem's whitened ones: with ``S = H P H^T + R = L L^T``,
    ``w = L^-1 z`` holds the normalised innovations ``innovation_i / sqrt(variance_i)`` and
    ``L_ii^2`` the variances. From :data:`_BATCH_FROM` components on, that batch update is done
    first and kept when every component passes its gate; otherwise the scalar steps are run.
    """
    if len(z) >= _BATCH_FROM:
        batch = _batch_if_all_pass(P, z, H, r, gates)
        if batch is not None:
            return batch
    dx = np.zeros(P.shape[0])
    innovations: list[float] = []
    variances: list[float] = []
    ratios: list[float] = []
    fused = 0
    for h, z_i, r_i, gate in zip(H, z.tolist(), r.tolist(), gates, strict=True):
        u = P.dot(h)
        s = float(h.dot(u)) + r_i
        if not s > 0.0:
            raise EstimatorDivergenceError(f"innovation variance not positive ({s})")
        nu = z_i - float(h.dot(dx))
        ratio = abs(nu) / math.sqrt(s) / gate
        innovations.append(nu)
        variances.append(s)
        ratios.append(ratio)
        if ratio > 1.0:
            continue
        if math.isnan(ratio):
            raise EstimatorDivergenceError("non-finite innovation")
        k = u / s
        dx += nu * k
        P = _joseph_rank_one(P, u, s, k)
        fused += 1
    return SequentialResult(dx, P, innovations, variances, ratios, fused)


def _batch_if_all_pass(P: Array, z: Array, H: Array, r: Array, gates: Sequence[float]) -> SequentialResult | None:
    """:func:`update_sequential` as one Joseph-form batch update, or None if a gate refuses a component
    (or ``S`` is not positive definite, or an innovation is NaN: the scalar steps then decide)."""
    HP = H.dot(P)
    S = HP.dot(H.T)
    S.flat[:: len(z) + 1] += r
    L, info = lapack.dpotrf(S, lower=1)
    if info != 0:
        return None
    w, info = lapack.dtrtrs(L, z, lower=1)
    if info != 0:
        return None
    sd = L.diagonal().tolist()
    ratios = [abs(w_i) / gate for w_i, gate in zip(w.tolist(), gates, strict=True)]
    if not all(ratio <= 1.0 for ratio in ratios):
        return None
    Kt, info = lapack.dpotrs(L, HP, lower=1)  # K^T = S^-1 H P
    if info != 0:
        return None
    K = Kt.T
    # Joseph form expanded, P - K H P - (K H P)^T + K S K^T, with K S K^T = (K L)(K L)^T: both corrections
    # are exactly symmetric (G.dot(G.T) is a BLAS syrk), so a symmetric P stays exactly symmetric.
    KHP = K.dot(HP)
    G = K.dot(L)  # L from dpotrf is lower triangular (its upper part zeroed)
    P_new = P - (KHP + KHP.T) + G.dot(G.T)
    return SequentialResult(K.dot(z), P_new, [w_i * d for w_i, d in zip(w.tolist(), sd, strict=True)],
                            [d * d for d in sd], ratios, len(z))


def _symmetric(P: Array) -> Array:
    """``(P + P^T) / 2``: exactly ``P`` when ``P`` is already exactly symmetric."""
    out = P + P.T
    out *= 0.5
    return out
