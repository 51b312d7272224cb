"""Gyro preintegration of every keyframe interval at once (numpy), for GTSAM's ``AHRSFactor``.

GTSAM's ``PreintegratedAhrsMeasurements.integrateMeasurement`` is one Python call per IMU sample
(53 k calls per BROAD trial). The same recursion, vectorised over the intervals (one numpy step
per sample position j within an interval), gives the arrays from which GTSAM's own constructor
``PreintegratedAhrsMeasurements(params, biasHat, deltaTij, deltaRij, delRdelBiasOmega,
preintMeasCov)`` builds the identical measurement, so the factor stays GTSAM's built-in one.
Per sample (``PreintegratedRotation::integrateGyroMeasurement`` and the AHRS covariance update),
with ``φ = (ω − b̂)·Δt``, ``E = Exp(φ)``:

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


def preintegrate(gyr: np.ndarray, dt: np.ndarray, start: np.ndarray, length: np.ndarray, bias_hat: np.ndarray,
                 gyro_cov_ct: np.ndarray) -> Preintegrated:
    """Preintegrate the intervals ``start[k] .. start[k] + length[k] − 1`` of samples ``gyr`` (N, 3)
    rad/s with steps ``dt`` (N,) s, bias linearisation point ``bias_hat`` (3,), gyro covariance
    density ``gyro_cov_ct`` (3, 3) or one per interval (K, 3, 3), rad²/s."""
    start = np.asarray(start, int)
    length = np.asarray(length, int)
    K, N = len(start), len(gyr)
    cov_ct = np.broadcast_to(np.asarray(gyro_cov_ct, float), (K, 3, 3))
    dR = np.broadcast_to(np.eye(3), (K, 3, 3)).copy()
    D = np.zeros((K, 3, 3))
    S = np.zeros((K, 3, 3))
    T = np.zeros(K)
    if K == 0:
        return Preintegrated(T, dR, D, S)
    # every sample's step at once (one vectorised Exp and J_r), then the recursion per position j
    phi_all = (gyr - bias_hat) * dt[:, None]
    E_all = rot.exp_matrix(phi_all)
    JrDt_all = rot.right_jacobian(phi_all) * dt[:, None, None]
    eye = np.eye(3)
    for j in range(int(length.max())):
        idx = np.minimum(start + j, N - 1)
        on = j < length  # past an interval's end: a zero step (E = I)
        h = np.where(on, dt[idx], 0.0)
        E = np.where(on[:, None, None], E_all[idx], eye)
        Et = np.swapaxes(E, 1, 2)
        D = Et @ D - np.where(on[:, None, None], JrDt_all[idx], 0.0)
        S = Et @ S @ E + cov_ct * h[:, None, None]
        dR = dR @ E
        T += h
    return Preintegrated(T, dR, D, S)
