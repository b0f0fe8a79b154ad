"""Error-state process model: continuous F (paper eq. 3), noise, discretisation, covariance step.

In the conventions of :mod:`quadlocd.estimation.state`, ``d(dx)/dt = F dx + G w`` with

    d(dp)/dt  = -[omega_en x] dp + dv
    d(dv)/dt  = g' e_D e_D^T dp - [(2 omega_ie + omega_en) x] dv + [f_n x] psi + C_nb db_a
    d(psi)/dt = -[omega_in x] psi - C_nb db_g
    d(db_g)/dt = -db_g / tau_g,   d(db_a)/dt = -db_a / tau_a

``g' = 2 g / a`` (1/s^2) is the free-air gravity gradient of the mechanization, the one entry
beyond the paper: the error of the computed gravity with the computed depth. Like the paper we
leave out the terms of order v/R and g/R elsewhere (the dependence of omega_en on v and h, the
horizontal gravity-position coupling): below 1e-6 1/s indoors. The nominal bias estimates are
held constant between corrections (:mod:`quadlocd.estimation.strapdown`); the ``-1/tau`` blocks
are the paper's Gauss-Markov model of the bias errors.

Noise ``w = [w_g, w_a, w_bg, w_ba]`` (12,): gyro and accelerometer white noise and the bias
driving noises, ``G = [[0, 0, 0, 0], [0, C_nb, 0, 0], [-C_nb, 0, 0, 0], [0, 0, I, 0], [0, 0, 0, I]]``
(rows DP, DV, PSI, BG, BA). ``Qc`` holds two-sided white-noise intensities (``E[w(t) w(s)] =
Qc delta(t - s)``), from the datasheet's one-sided noise densities ``N`` (unit/sqrt(Hz)) as
``N^2 / 2`` and from a first-order Gauss-Markov bias of steady-state std ``sigma`` and
correlation time ``tau`` as ``2 sigma^2 / tau``. As each sensor's noise is isotropic and C_nb
orthogonal, ``G Qc G^T`` is diagonal and independent of attitude: :func:`noise_diag`.

Discretisation over a step dt: ``Phi = I + F dt + (F dt)^2 / 2`` (the second-order term keeps
the position-attitude coupling ``[f_n x] dt^2 / 2`` that a first-order Phi drops) and the
trapezoidal ``Q_d = (Phi G Qc G^T Phi^T + G Qc G^T) dt / 2``.

The estimator runs this step at every IMU sample through :class:`CovariancePropagator`: F's
constant entries are written once and only its 42 state-dependent ones per step, and every
intermediate lives in preallocated 15x15 buffers (numpy's per-call cost, not the flops, is
what a 15-state filter pays for), with the same results as :func:`continuous_F` and
:func:`propagate_covariance`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from quadlocd.core.units import DEG, G0
from quadlocd.estimation.state import BA, BG, DP, DV, N_STATES, PSI, Array, NominalState
from quadlocd.estimation.strapdown import InsParams

N_NOISE = 12
_I15 = np.eye(N_STATES)
_I3 = np.eye(3)


@dataclass(frozen=True, slots=True)
class ProcessNoise:
    """IMU noise model. Defaults: an MPU-6000 class IMU (InvenSense PS-MPU-6000A rev 3.4).

    White-noise densities are one-sided, as datasheets quote them. The bias figures are
    assumptions (the datasheet gives none): Allan-variance measurements of this sensor family
    show an in-run bias instability near 0.001 deg/s (gyro) and 0.1 mg (accelerometer); the
    defaults are ten times that, to cover the thermal drift of a board warming up in flight
    (datasheet zero-rate and zero-g offsets move by tens of mdeg/s and ~0.5 mg per kelvin), with a
    correlation time of the order of that warm-up.
    """

    gyro_noise_density_radps_rthz: float = 0.005 * DEG
    """Rate noise spectral density, rad/s/sqrt(Hz) (datasheet 6.1: 0.005 deg/s/sqrt(Hz))."""
    accel_noise_density_mps2_rthz: float = 400e-6 * G0
    """Accelerometer noise spectral density, m/s^2/sqrt(Hz) (datasheet 6.2: 400 ug/sqrt(Hz))."""
    gyro_bias_sigma_radps: float = 0.01 * DEG
    """Steady-state std of the gyro bias Gauss-Markov process, rad/s (assumption, see above)."""
    gyro_bias_tau_s: float = 300.0
    """Correlation time of the gyro bias, s (assumption)."""
    accel_bias_sigma_mps2: float = 1e-3 * G0
    """Steady-state std of the accelerometer bias Gauss-Markov process, m/s^2 (assumption)."""
    accel_bias_tau_s: float = 300.0
    """Correlation time of the accelerometer bias, s (assumption)."""

    def __post_init__(self) -> None:
        for name in ("gyro_bias_tau_s", "accel_bias_tau_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive")


def noise_input(C_nb: Array) -> Array:
    """``G`` (N_STATES, 12): how ``w = [w_g, w_a, w_bg, w_ba]`` enters the error dynamics."""
    G = np.zeros((N_STATES, N_NOISE))
    G[DV, 3:6] = C_nb
    G[PSI, 0:3] = -C_nb
    G[BG, 6:9] = _I3
    G[BA, 9:12] = _I3
    return G


def noise_psd(noise: ProcessNoise) -> Array:
    """Diagonal of ``Qc`` (12,): two-sided intensities of ``w``.

    Units: (rad/s)^2/Hz, (m/s^2)^2/Hz, (rad/s)^2/s, (m/s^2)^2/s.
    """
    q = np.empty(N_NOISE)
    q[0:3] = 0.5 * noise.gyro_noise_density_radps_rthz**2
    q[3:6] = 0.5 * noise.accel_noise_density_mps2_rthz**2
    q[6:9] = 2.0 * noise.gyro_bias_sigma_radps**2 / noise.gyro_bias_tau_s
    q[9:12] = 2.0 * noise.accel_bias_sigma_mps2**2 / noise.accel_bias_tau_s
    return q


def noise_diag(noise: ProcessNoise) -> Array:
    """Diagonal of ``G Qc G^T`` (N_STATES,), the continuous process noise of the error state."""
    q = noise_psd(noise)
    out = np.zeros(N_STATES)
    out[DV] = q[3:6]
    out[PSI] = q[0:3]
    out[BG] = q[6:9]
    out[BA] = q[9:12]
    return out


def _flat_indices(entries: list[tuple[int, int]]) -> NDArray[np.intp]:
    return np.array([r * N_STATES + c for r, c in entries], dtype=np.intp)


def _skew_entries(r0: int, c0: int) -> list[tuple[int, int]]:
    """Positions of the six non-zero entries of a skew block, in the order of ``[-z, y, z, -x, -y, x]``."""
    return [(r0, c0 + 1), (r0, c0 + 2), (r0 + 1, c0), (r0 + 1, c0 + 2), (r0 + 2, c0), (r0 + 2, c0 + 1)]


def _block_entries(r0: int, c0: int) -> list[tuple[int, int]]:
    """Positions of a dense 3x3 block, row by row."""
    return [(r0 + i, c0 + j) for i in range(3) for j in range(3)]


# The entries of F that depend on the state, in the order _varying_F returns them: the four skew
# blocks (DP-DP, DV-DV, DV-PSI, PSI-PSI), then C_nb (DV-BA) and -C_nb (PSI-BG).
_F_VARYING = _flat_indices(
    _skew_entries(0, 0) + _skew_entries(3, 3) + _skew_entries(3, 6) + _skew_entries(6, 6)
    + _block_entries(3, 12) + _block_entries(6, 9)
)


def _constant_F(params: InsParams, noise: ProcessNoise) -> Array:
    """``F`` with only its state-independent entries: dp/dv = I, the gravity gradient, the bias decay."""
    F = np.zeros((N_STATES, N_STATES))
    F[DP, DV] = _I3
    F[5, 2] = params.gravity_gradient()
    F[BG, BG] = _I3 * (-1.0 / noise.gyro_bias_tau_s)
    F[BA, BA] = _I3 * (-1.0 / noise.accel_bias_tau_s)
    return F


def _varying_F(state: NominalState, f_b: Array, params: InsParams) -> list[float]:
    """Values of the :data:`_F_VARYING` entries at ``state`` for the raw specific force ``f_b`` (m/s^2, FRD)."""
    qw, qx, qy, qz = state.q_nb.tolist()
    # C_nb of q_nb (core.frames.dcm_from_quat written out).
    c00, c01, c02 = 1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy)
    c10, c11, c12 = 2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qw * qx)
    c20, c21, c22 = 2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
    fx, fy, fz = f_b.tolist()
    bx, by, bz = state.b_a.tolist()
    fx, fy, fz = fx - bx, fy - by, fz - bz
    fnx = c00 * fx + c01 * fy + c02 * fz
    fny = c10 * fx + c11 * fy + c12 * fz
    fnz = c20 * fx + c21 * fy + c22 * fz
    vn, ve, _ = state.v_n.tolist()
    h = params.alt_m - float(state.p_n[2])
    rn_h = params.r_n + h
    en_n, en_e, en_d = ve / rn_h, -vn / (params.r_m + h), -ve * params.tan_lat / rn_h
    in_n, in_d = params.we_north + en_n, params.we_down + en_d
    cn, cd = in_n + params.we_north, in_d + params.we_down  # 2 omega_ie + omega_en (east: en_e)
    return [
        en_d, -en_e, -en_d, en_n, en_e, -en_n,  # DP, DP: -[omega_en x]
        cd, -en_e, -cd, cn, en_e, -cn,  # DV, DV: -[(2 omega_ie + omega_en) x]
        -fnz, fny, fnz, -fnx, -fny, fnx,  # DV, PSI: [f_n x]
        in_d, -en_e, -in_d, in_n, en_e, -in_n,  # PSI, PSI: -[omega_in x]
        c00, c01, c02, c10, c11, c12, c20, c21, c22,  # DV, BA: C_nb
        -c00, -c01, -c02, -c10, -c11, -c12, -c20, -c21, -c22,  # PSI, BG: -C_nb
    ]


def continuous_F(state: NominalState, f_b: Array, params: InsParams, noise: ProcessNoise) -> Array:
    """``F`` (N_STATES, N_STATES) at ``state`` for the raw specific force ``f_b`` (m/s^2, FRD; ``b_a`` is removed here).

    Evaluate it with the state at the start of the step it discretises, with the step's mean
    specific force.
    """
    F = _constant_F(params, noise)
    F.reshape(-1)[_F_VARYING] = _varying_F(state, f_b, params)
    return F


def transition_matrix(F: Array, dt: float) -> Array:
    """``Phi = I + F dt + (F dt)^2 / 2`` (N_STATES, N_STATES)."""
    return _Workspace().transition(F, dt)


def propagate_covariance(P: Array, F: Array, dt: float, q_diag: Array) -> Array:
    """``Phi P Phi^T + Q_d`` over ``dt`` seconds, symmetric; ``q_diag`` from :func:`noise_diag`.

    Uses ``Phi P Phi^T + (Phi Qn Phi^T + Qn) dt/2 = Phi (P + Qn dt/2) Phi^T + Qn dt/2`` with
    ``Qn = diag(q_diag)``: one congruence instead of two.
    """
    ws = _Workspace()
    return ws.congruence(P, ws.transition(F, dt), (0.25 * dt) * q_diag)


def _diagonal_view(M: Array) -> Array:
    """A writable view of the diagonal of the square C-contiguous ``M``."""
    n = M.shape[0]
    return np.lib.stride_tricks.as_strided(M, shape=(n,), strides=((n + 1) * M.itemsize,))


class _Workspace:
    """Preallocated 15x15 buffers for :meth:`transition` and :meth:`congruence` (no allocation but the result)."""

    def __init__(self) -> None:
        self.A = np.empty((N_STATES, N_STATES))
        self.Phi = np.empty((N_STATES, N_STATES))
        self.T = np.empty((N_STATES, N_STATES))
        self.M = np.empty((N_STATES, N_STATES))
        self.out = np.empty((N_STATES, N_STATES))
        self._M_diag = _diagonal_view(self.M)
        self._out_diag = _diagonal_view(self.out)

    def transition(self, F: Array, dt: float) -> Array:
        """``Phi = (I + F dt) + (F dt)^2 / 2`` into the workspace (valid until the next call)."""
        A, Phi, T = self.A, self.Phi, self.T
        np.multiply(F, dt, out=A)
        np.add(A, _I15, out=Phi)
        np.dot(A, A, out=T)
        T *= 0.5
        Phi += T
        return Phi

    def congruence(self, P: Array, Phi: Array, quarter_q: Array) -> Array:
        """``Phi (P + D) Phi^T + D`` with ``D = diag(2 quarter_q)``, symmetrised, as a new array.

        The symmetrisation ``(X + X^T) / 2`` is done as ``X/2 + (X/2)^T`` with ``X/2`` computed from
        ``P/2 + D/2``: scaling by 1/2 is exact, so this is the same result with one pass less.
        """
        M, T, out = self.M, self.T, self.out
        np.multiply(P, 0.5, out=M)
        self._M_diag += quarter_q
        np.dot(Phi, M, out=T)
        np.dot(T, Phi.T, out=out)
        self._out_diag += quarter_q
        return out + out.T


class CovariancePropagator:
    """The covariance step of every IMU sample, :func:`continuous_F` then :func:`propagate_covariance`,
    with F's constant entries written once and every intermediate in preallocated buffers.

    The steps may also be gathered (:meth:`accumulate`) and taken as one (:meth:`flush`): over the
    interval ``T`` of ``n`` steps, F at the state of the interval's start with the ``dt``-weighted
    mean specific force, ``Phi = I + F T + (F T)^2 / 2`` and ``Q_d`` over ``T`` (the extra attitude
    noise as its ``dt``-weighted mean), which is how a filter runs its covariance at a lower rate
    than its IMU (PX4's ECL does the same). One gathered step is exactly :meth:`step`.
    """

    def __init__(self, params: InsParams, noise: ProcessNoise) -> None:
        self.params = params
        self.q_diag = noise_diag(noise)
        self._F = _constant_F(params, noise)
        self._F_flat = self._F.reshape(-1)
        self._quarter_q = np.empty(N_STATES)
        self._ws = _Workspace()
        self._steps = 0
        self._start = NominalState()
        self._f_b: Array = np.zeros(3)
        self._sums = [0.0] * 5  # dt, f_b * dt (3), extra_psi_psd * dt
        self._extra = 0.0

    @property
    def pending_s(self) -> float:
        """Length of the gathered interval not yet applied (s; 0 when none)."""
        return self._sums[0]

    def accumulate(self, state: NominalState, f_b: Array, dt: float, extra_psi_psd: float = 0.0) -> None:
        """Gather a step as :meth:`step` would take it (``state`` at its start: copied for the first step)."""
        sums = self._sums
        if self._steps == 0:
            self._start = state.copy()
            self._f_b = f_b
            self._extra = extra_psi_psd
        fx, fy, fz = f_b.tolist()
        sums[0] += dt
        sums[1] += fx * dt
        sums[2] += fy * dt
        sums[3] += fz * dt
        sums[4] += extra_psi_psd * dt
        self._steps += 1

    def flush(self, P: Array) -> Array:
        """``P`` propagated over the gathered interval as one step (a new array), or ``P`` itself if none."""
        n, sums = self._steps, self._sums
        if n == 0:
            return P
        T = sums[0]
        if n == 1:
            out = self.step(P, self._start, self._f_b, T, self._extra)
        else:
            out = self.step(P, self._start, np.array(sums[1:4]) / T, T, sums[4] / T)
        self.discard()
        return out

    def discard(self) -> None:
        """Forget the gathered steps (the covariance was reset)."""
        self._steps = 0
        self._sums = [0.0] * 5

    def step(self, P: Array, state: NominalState, f_b: Array, dt: float, extra_psi_psd: float = 0.0) -> Array:
        """``P`` (N_STATES, N_STATES) propagated over ``dt`` s from ``state`` (at the step's start) with the raw
        specific force ``f_b`` (m/s^2, FRD); ``extra_psi_psd`` ((rad/s)^2/Hz) is added to the attitude noise.
        Returns a new array; ``P`` is not modified.
        """
        self._F_flat[_F_VARYING] = _varying_F(state, f_b, self.params)
        quarter_q = self._quarter_q
        np.multiply(self.q_diag, 0.25 * dt, out=quarter_q)
        if extra_psi_psd:
            quarter_q[PSI] = (0.25 * dt) * (self.q_diag[PSI] + extra_psi_psd)
        ws = self._ws
        return ws.congruence(P, ws.transition(self._F, dt), quarter_q)
