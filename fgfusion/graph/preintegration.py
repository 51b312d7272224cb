"""Gyro preintegration of every keyframe interval at once (numpy), for GTSAM's ``AHRSFactor``.

GTSAM's ``PreintegratedAhrsMeasurements.integrateMeasurement`` is one Python call per IMU sample
(53 k calls per BROAD trial). The same recursion, vectorised over the intervals (one numpy step
per sample position j within an interval), gives the arrays from which GTSAM's own constructor
``PreintegratedAhrsMeasurements(params, biasHat, deltaTij, deltaRij, delRdelBiasOmega,
preintMeasCov)`` builds the identical measurement, so the factor stays GTSAM's built-in one.
Per sample (``PreintegratedRotation::integrateGyroMeasurement`` and the AHRS covariance update),
with ``φ = (ω − b̂)·Δt``, ``E = Exp(φ)`` (evaluated in closed form: :func:`preintegrate`):

    ΔR ← ΔR·E,   ∂ΔR/∂b ← Eᵀ·∂ΔR/∂b − J_r(φ)·Δt,   Σ ← Eᵀ·Σ·E + Σ_gyro·Δt,   ΔT ← ΔT + Δt

(``tests/test_graph_preintegration.py`` checks it against GTSAM's per-sample integration).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from .. import rotations as rot


@dataclass
class Preintegrated:
    """Per interval k: ``delta_t`` (K,), ``delta_R`` (K, 3, 3), ``dR_dbias`` (K, 3, 3), ``cov`` (K, 3, 3)."""

    delta_t: np.ndarray
    delta_R: np.ndarray
    dR_dbias: np.ndarray
    cov: np.ndarray

    def measurement(self, k: int, params: gtsam.PreintegratedRotationParams, bias_hat: np.ndarray
                    ) -> gtsam.PreintegratedAhrsMeasurements:
        """Interval k as GTSAM's measurement object (for ``gtsam.AHRSFactor``)."""
        return gtsam.PreintegratedAhrsMeasurements(params, bias_hat, float(self.delta_t[k]), gtsam.Rot3(self.delta_R[k]),
                                                   self.dR_dbias[k], self.cov[k])

    def measurements(self, ks, params: list, bias_hat: np.ndarray) -> list:
        """:meth:`measurement` for each interval of ``ks`` (``params`` one per interval): the
        arrays read as lists once, the rotation from nine floats (the same matrix: bit for bit)."""
        ks = np.asarray(ks, int)
        meas, rot3 = gtsam.PreintegratedAhrsMeasurements, gtsam.Rot3
        return [meas(pp, bias_hat, t, rot3(*r), d, c) for pp, t, r, d, c in
                zip(params, self.delta_t[ks].tolist(), self.delta_R[ks].reshape(-1, 9).tolist(), self.dR_dbias[ks],
                    self.cov[ks])]


def preintegrate(gyr: np.ndarray, dt: np.ndarray, start: np.ndarray, length: np.ndarray, bias_hat: np.ndarray,
                 gyro_cov_ct: np.ndarray, running_q: np.ndarray | None = None,
                 cov_scale: np.ndarray | None = None) -> Preintegrated:
    """Preintegrate the intervals ``start[k] .. start[k] + length[k] − 1`` of samples ``gyr`` (N, 3)
    rad/s with steps ``dt`` (N,) s, bias linearisation point ``bias_hat`` (3,), gyro covariance
    density ``gyro_cov_ct`` (3, 3) or one per interval (K, 3, 3), rad²/s, times ``cov_scale[k]``
    (K,) when given (the gyro-scale bins); a diagonal (3, 3) density takes one product per sample
    (``P·diag(s)·Pᵀ`` from P's scaled columns) instead of two. ``running_q``
    (K, ≥ max(length) + 1, 4): the running rotations already computed from the same samples and
    bias (``Problem.interval_q``: ``running_q[k, j]`` after the interval's first j samples), else
    computed here.

    The recursion in closed form: with ``P_j = E_1···E_j`` (the rotation after the interval's
    j-th sample), ``P_j·∂ΔR_j/∂b = P_{j−1}·∂ΔR_{j−1}/∂b − P_j·J_r(φ_j)·Δt_j`` and
    ``P_j·Σ_j·P_jᵀ = P_{j−1}·Σ_{j−1}·P_{j−1}ᵀ + P_j·Σ_gyro·P_jᵀ·Δt_j``, so per interval
    ``∂ΔR/∂b = −P_Lᵀ·Σ_j P_j·J_r(φ_j)·Δt_j`` and ``Σ = P_Lᵀ·(Σ_j P_j·Σ_gyro·P_jᵀ·Δt_j)·P_L``: one
    product per sample and a sum per interval (only the rotations P_j are a running product)."""
    start = np.asarray(start, int)
    length = np.asarray(length, int)
    K = len(start)
    base = np.asarray(gyro_cov_ct, float)
    diagonal = base.shape == (3, 3) and not np.any(base - np.diag(np.diag(base)))
    cov_ct = np.broadcast_to(base, (K, 3, 3))
    dR = np.broadcast_to(np.eye(3), (K, 3, 3)).copy()
    D = np.zeros((K, 3, 3))
    S = np.zeros((K, 3, 3))
    T = np.zeros(K)
    full = np.flatnonzero(length > 0)  # an empty interval keeps the identity and zeros
    if len(full) == 0:
        return Preintegrated(T, dR, D, S)
    n = length[full]
    # the intervals' samples, flat and in order: interval full[m]'s at first[m] .. first[m] + n[m] − 1
    first = np.concatenate([[0], np.cumsum(n)[:-1]])
    m_of = np.repeat(np.arange(len(full)), n)
    i = start[full][m_of] + np.arange(len(m_of)) - first[m_of]
    h = dt[i]
    phi = (gyr[i] - bias_hat) * h[:, None]
    if running_q is not None:
        Pq = running_q[full[m_of], np.arange(len(m_of)) - first[m_of] + 1]
    else:
        step = rot.exp(phi)
        # P_j, the running product within each interval: one quaternion product per position j
        Pq = np.empty_like(step)
        Pq[first] = step[first]
        for j in range(1, int(n.max())):
            run = first[n > j]
            Pq[run + j] = rot.mul(Pq[run + j - 1], step[run + j])
    P = rot.to_matrix(Pq)
    last = first + n - 1
    PL = P[last]
    PLt = np.swapaxes(PL, 1, 2)
    # the per-sample products on the entries' contiguous rows (3, 3, N), written out: numpy's
    # stacked 3×3 matmul pays a call per matrix (~3x slower; the same sums to round-off)
    Ps = np.ascontiguousarray(np.moveaxis(P, 0, -1))
    Js = np.moveaxis(rot.right_jacobian(phi), 0, -1)
    PJ = np.empty((3, 3, len(h)))
    for a in range(3):
        for b in range(3):
            PJ[a, b] = (Ps[a, 0] * Js[0, b] + Ps[a, 1] * Js[1, b] + Ps[a, 2] * Js[2, b]) * h
    sum_J = np.moveaxis(np.add.reduceat(PJ, first, axis=2), -1, 0)
    if diagonal:  # P·diag(s·h)·Pᵀ: its six entries
        sh = [s_l * h for s_l in np.diag(base).tolist()]
        PS = np.empty((3, 3, len(h)))
        for a in range(3):
            Pa = [Ps[a, 0] * sh[0], Ps[a, 1] * sh[1], Ps[a, 2] * sh[2]]
            for b in range(a, 3):
                PS[a, b] = Pa[0] * Ps[b, 0] + Pa[1] * Ps[b, 1] + Pa[2] * Ps[b, 2]
                if b != a:
                    PS[b, a] = PS[a, b]
        sum_S = np.moveaxis(np.add.reduceat(PS, first, axis=2), -1, 0)
    else:
        Pt = np.ascontiguousarray(np.swapaxes(P, 1, 2))  # a strided operand takes numpy's slow matmul
        sum_S = np.add.reduceat((P @ cov_ct[full][m_of]) @ Pt * h[:, None, None], first, axis=0)
    if cov_scale is not None:
        sum_S *= np.asarray(cov_scale, float)[full][:, None, None]
    dR[full] = PL
    D[full] = -PLt @ sum_J
    S[full] = PLt @ sum_S @ PL
    T[full] = np.add.reduceat(h, first)
    return Preintegrated(T, dR, D, S)
