"""The magnetometer's calibrators: hard and soft iron from a recording (``fgfusion calibrate --mag``).

The model (its file and its application: :mod:`fgfusion.magnetometer.model`): the sensor reads ``m_meas = S·m_true + b`` — ``b`` the hard-iron offset (µT, body-fixed:
a magnet on the board), ``S`` the soft-iron matrix (symmetric 3×3: scale errors and the
distortion of ferrous parts, principal axes possibly misaligned with the body's); the calibrated
field is ``S⁻¹(m_meas − b)``. Parameters, in this order everywhere (covariance, σ's, names):
``b_x, b_y, b_z, S_xx, S_yy, S_zz, S_xy, S_xz, S_yz``.

Two estimators, one solver (:func:`scipy.optimize.least_squares`, robust loss, weak priors):

* **ellipsoid** (no attitude): ``|S⁻¹(m_k − b)| = F`` for every sample — the classic fit: the
  measurements lie on an ellipsoid. Started from an algebraic quadric fit (SVD), refined.
* **attitude** (gyro + accelerometer attitude, e.g. the factor graph's IMU-only solution):
  ``m_k = S·R_kᵀ·Rz(−ω_ψ·τ_k)·m_n + b`` with ``R_k`` the body → nav rotation, ``m_n`` the field in
  the navigation frame (estimated: its inclination and the attitude's heading gauge are unknown)
  and ``ω_ψ`` the attitude's heading drift rate (an IMU-only heading drifts on the gyro bias
  left over). Each sample gives three equations instead of one, so it is far better posed when
  the motion covers few orientations (tilts of ±30°), and the field's direction is used, not
  only its norm.

What the data cannot tell is reported, not invented. The priors (``b ~ N(0, 100 µT)``,
``S ~ N(I, 0.5)`` per entry) are weak; a direction of the 9 parameters in which the data carry
less information than the prior is named in ``unobservable`` and stays at the prior (b = 0,
S = I there). Rotation about one axis only leaves the offset along it and that axis's scale
unobserved; without a reference field magnitude (``field_uT``) the overall scale of S is never
observed (``S·α`` and ``F/α`` fit alike) — it is fixed by the prior (S closest to I) and named.

Uncertainty: the Gauss–Newton covariance of the parameters, the residual variance inflated by
the residuals' integrated autocorrelation time (the samples are not independent: attitude errors
and disturbances are slow), the attitude taken as known (its errors show in the residuals).
Fit quality: the RMS residual (µT) and the spread of the field norm (std/mean, %) before and
after the calibration.

The attitude fit needs an attitude: :func:`calibrate` takes one (a track at the IMU stamps);
:func:`fgfusion.graph.imu_only.calibrate_sequence` calibrates with the IMU-only factor graph's
when none is given (the graph is a layer above this package: docs/architecture.md).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from scipy.optimize import least_squares

from .. import rotations as rot
from ..rest import count_before, count_upto
from ..types import OrientationTrack, Sequence
from .model import PARAM_NAMES, MagCalibration, soft_iron_matrix, soft_iron_params
from .regimes import measured_mag, moving_samples, norm_spread_pct, regimes, window_mean

log = logging.getLogger(__name__)

__all__ = ["fit_ellipsoid", "fit_attitude", "calibrate", "slice_sequence"]

PRIOR_HARD_IRON_UT = 100.0
PRIOR_SOFT_IRON = 0.5
# σ of the prior that holds the magnetometer-to-IMU misalignment rotation (rad, per axis; the
# attitude fit's ``misalignment``): a board's sensors are aligned to a few degrees, so it is
# well posed where the motion observes the rotation weakly (BROAD's aktos-t: ~1.2°, σ 0.1°)
PRIOR_MISALIGNMENT_RAD = np.radians(5.0)


# -- the shared solver ------------------------------------------------------------------------
def _inflation(res: np.ndarray) -> float:
    """Integrated autocorrelation time (in samples) of residual series (N, d), ≥ 1: the factor by
    which correlated residuals carry less information than as many independent ones."""
    res = np.atleast_2d(res.T).T
    taus = []
    for x in res.T:
        x = x - x.mean()
        n = len(x)
        if n < 8 or not np.any(x):
            continue
        f = np.fft.rfft(x, 2 * n)
        ac = np.fft.irfft(f * np.conj(f))[:n]
        ac = ac / ac[0]
        neg = np.flatnonzero(ac < 0.05)
        m = int(neg[0]) if len(neg) else n
        taus.append(1.0 + 2.0 * float(np.sum(ac[1:m])))
    return float(max(1.0, np.median(taus))) if taus else 1.0


def _names_of(v: np.ndarray) -> str:
    idx = np.argsort(-np.abs(v))
    keep = [i for i in idx if abs(v[i]) >= 0.3 * np.abs(v).max()][:4]
    return " + ".join(f"{v[i]:+.2f}·{PARAM_NAMES[i]}" for i in keep)


# the precision below which a direction of the 9 parameters counts as observed: 1 µT of hard
# iron, 1 % of soft iron (the accuracy a calibration is for; coarser is "not observed")
PRECISION = np.array([1.0] * 3 + [0.01] * 6)


def _solve(resid, x0: np.ndarray, n_data: int, prior_sigma: np.ndarray, prior_mean: np.ndarray,
           extra_prior=None, scale_dir=None):
    """Robust least squares of ``resid(x)`` (unwhitened data residuals, length n_data·d) with
    Gaussian priors on the first 9 parameters (the calibration); the rest are free nuisances.

    Observability: the data's information on the 9 parameters (the nuisances eliminated: Schur
    complement), in units of :data:`PRECISION`; a direction with less than one unit (its σ from
    the data alone above the precision) is *not observed*: it is named, and the solve is repeated
    with that direction held at the prior mean (b = 0, S = I along it), so nothing is invented
    there (a weak prior alone would let the estimate wander along a near-flat valley).
    Returns (x, cov (9×9, from data + prior: prior-sized along unobserved directions), names, info)."""
    x = np.asarray(x0, float)
    x_start = x.copy()
    r0 = resid(x)
    sig0 = max(1.4826 * float(np.median(np.abs(r0 - np.median(r0)))), 1e-3)
    held: list[np.ndarray] = []  # unit directions (precision-normalised) held at the prior

    def full(z, s):
        r = resid(z) / s
        pr = (z[:9] - prior_mean) / prior_sigma
        extra = [] if extra_prior is None else extra_prior(z)
        hold = [1e4 * (h @ ((z[:9] - prior_mean) / PRECISION)) for h in held]
        return np.concatenate([r, pr, extra, hold])

    names: list[str] = []
    for _attempt in range(4):
        for _ in range(2):  # fit, then refit with the noise level of the fitted residuals
            sol = least_squares(lambda z, s=sig0: full(z, s), x, loss="soft_l1", f_scale=3.0, x_scale="jac",
                                max_nfev=300)
            x = sol.x
            r = resid(x)
            sig0 = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-6)
        d = len(r) // n_data
        tau = _inflation(r.reshape(n_data, d))
        J = sol.jac  # robust-weighted (J'J ≈ the cost's Hessian)
        Jd = J[: len(r)]
        H_data = (Jd.T @ Jd) / tau
        H_nuis = np.zeros_like(H_data)
        if extra_prior is not None:
            ne = len(extra_prior(x))
            Je = J[len(r) + 9: len(r) + 9 + ne]
            H_nuis += Je.T @ Je
        Hc = H_data + H_nuis
        A, Bm, C = Hc[:9, :9], Hc[:9, 9:], Hc[9:, 9:]
        schur = A - (Bm @ np.linalg.pinv(C, rcond=1e-12) @ Bm.T if C.size else 0.0)
        Dp = np.diag(PRECISION)
        w, V = np.linalg.eigh(Dp @ schur @ Dp)
        new = []
        for k in np.flatnonzero(w < 1.0):
            v = V[:, k].copy()
            for h in held + new:  # what is not held yet
                v -= (h @ v) * h
            if np.linalg.norm(v) > 0.5:
                new.append(v / np.linalg.norm(v))
        if not new:
            break
        for v in new:
            vs = v * PRECISION / prior_sigma  # in the prior's normalisation, for the scale test
            if scale_dir is not None and abs(vs @ scale_dir) / np.linalg.norm(vs) > 0.9:
                names.append("overall scale of S (no reference field magnitude: give field_uT)")
            else:
                names.append(_names_of(v))
        held += new
        # restart from the initial guess with the held directions at the prior
        x = x_start.copy()
        y = (x[:9] - prior_mean) / PRECISION
        for h in held:
            y -= (h @ y) * h
        x[:9] = prior_mean + y * PRECISION
    H_prior = np.zeros_like(H_data)
    H_prior[:9, :9] = np.diag(1.0 / prior_sigma**2)
    cov_all = np.linalg.pinv(H_data + H_prior + H_nuis, rcond=1e-13)
    info = {"residual_sigma": sig0, "inflation": tau, "nfev": int(sol.nfev),
            "data_info_eigenvalues": w.tolist(), "held_directions": [h.tolist() for h in held],
            "cov_all": cov_all}
    return x, cov_all[:9, :9], names, info


def _select(n: int, max_samples: int) -> np.ndarray:
    step = max(1, int(np.ceil(n / max_samples)))
    return np.arange(0, n, step)


def _algebraic_ellipsoid(m: np.ndarray):
    """Initial guess: the quadric ``xᵀAx + 2vᵀx + c = 0`` through the samples (SVD, ‖p‖ = 1),
    centre ``b = −A⁻¹v``; S = (A/k)^(−1/2) with the radius fixed at 1 (scaled later). None when the
    quadric is not an ellipsoid (poor coverage)."""
    x, y, z = m.T
    D = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z, np.ones_like(x)])
    D = D / np.linalg.norm(D, axis=0).clip(1e-12)
    _, sv, Vt = np.linalg.svd(D, full_matrices=False)
    p = Vt[-1] / np.linalg.norm(np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z,
                                                 2 * x, 2 * y, 2 * z, np.ones_like(x)]), axis=0).clip(1e-12)
    A = np.array([[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]])
    v = p[6:9]
    if np.linalg.eigvalsh(A).max() < 0:
        A, v, p = -A, -v, -p
    ev = np.linalg.eigvalsh(A)
    if ev.min() <= 0 or sv[-1] > 0.1 * sv[-2]:
        return None
    b = -np.linalg.solve(A, v)
    k = b @ A @ b - p[9]
    if k <= 0:
        return None
    An = A / k  # (m − b)ᵀ An (m − b) = 1
    w, U = np.linalg.eigh(An)
    S = U @ np.diag(1.0 / np.sqrt(w)) @ U.T  # radius-1 units: S⁻² = An
    return b, S


def _fit_summary(m: np.ndarray, cal_S: np.ndarray, b: np.ndarray, res: np.ndarray, n: int, info: dict) -> dict:
    mc = np.linalg.solve(cal_S, (m - b).T).T
    return {"samples": int(n), "residual_rms_uT": float(np.sqrt(np.mean(res**2))),
            "norm_spread_raw_pct": norm_spread_pct(m), "norm_spread_cal_pct": norm_spread_pct(mc),
            "inflation": float(info["inflation"]), "excitation": _excitation(m, b, cal_S)}


def _excitation(m: np.ndarray, b: np.ndarray, S: np.ndarray) -> dict:
    """How the field's direction in the body frame spread: the eigenvalues of the directions'
    second moment about their mean (0 along an axis the sensor turned about, alone)."""
    u = np.linalg.solve(S, (m - b).T).T
    u = u / np.linalg.norm(u, axis=1, keepdims=True).clip(1e-12)
    C = np.cov(u.T)
    w, V = np.linalg.eigh(C)
    return {"direction_spread": w.tolist(), "least_axis_body": V[:, 0].tolist()}


def _prior(field_uT):
    sig = np.array([PRIOR_HARD_IRON_UT] * 3 + [PRIOR_SOFT_IRON] * 6)
    mean = np.concatenate([np.zeros(3), soft_iron_params(np.eye(3))])
    return sig, mean


def _scale_dir(s6: np.ndarray) -> np.ndarray:
    """The overall-scale direction (S·α) in the prior-normalised coordinates of :func:`_solve`."""
    v = np.concatenate([np.zeros(3), np.asarray(s6, float)]) / _prior(None)[0]
    return v / np.linalg.norm(v)


def fit_ellipsoid(mag: np.ndarray, *, field_uT: float | None = None, max_samples: int = 4000,
                  source: str = "") -> MagCalibration:
    """Calibrate from raw samples alone: ``|S⁻¹(m − b)| = F`` (``F = field_uT`` when given)."""
    m_all = _check_mag(mag)
    m = m_all[_select(len(m_all), max_samples)]
    init = _algebraic_ellipsoid(m)
    F0 = float(np.median(np.linalg.norm(m - np.median(m, axis=0), axis=1)))
    if init is None:
        b0, S0 = np.median(m, axis=0), np.eye(3)
    else:
        b0, S0 = init
        S0 = S0 / (F0 if field_uT is None else float(field_uT))  # radius 1 -> the field's
        # keep the prior's scale: S near I, the radius carries the size
        c = float(np.exp(np.mean(np.log(np.linalg.eigvalsh(S0))))) if field_uT is None else 1.0
        S0 = S0 / c
    F_init = F0 if field_uT is None else float(field_uT)
    if init is not None and field_uT is None:
        F_init = float(np.median(np.linalg.norm(np.linalg.solve(S0, (m - b0).T).T, axis=1)))
    x0 = np.concatenate([b0, soft_iron_params(S0), [F_init]])

    F_ref = F_init

    def resid(x):
        # relative to F, in µT at the initial radius: invariant along the unobservable (S·α, F/α)
        # (an absolute |u| − F would shrink as S grows, and pull S away from its prior)
        S = soft_iron_matrix(x[3:9])
        u = np.linalg.solve(S, (m - x[:3]).T).T
        F = float(field_uT) if field_uT is not None else x[9]
        return (np.linalg.norm(u, axis=1) / F - 1.0) * F_ref

    psig, pmean = _prior(field_uT)
    x, cov, unobs, info = _solve(resid, x0, len(m), psig, pmean,
                                 scale_dir=None if field_uT is not None else _scale_dir(x0[3:9]))
    S = soft_iron_matrix(x[3:9])
    res = resid(x)
    cal = MagCalibration(x[:3], S, cov, method="ellipsoid",
                         field_uT=float(field_uT) if field_uT is not None else float(x[9]),
                         scale="field" if field_uT is not None else "prior", unobservable=unobs,
                         fit=_fit_summary(m, S, x[:3], res, len(m), info), source=source)
    return cal


def fit_attitude(mag: np.ndarray, R_nb: np.ndarray, t: np.ndarray | None = None, *,
                 field_uT: float | None = None, heading_drift: bool = True, gyr: np.ndarray | None = None,
                 drift_knot_s: float = 20.0, max_samples: int = 3000, source: str = "",
                 attitude: str = "given", misalignment: bool = False) -> MagCalibration:
    """Calibrate with the attitude known: ``m_k = S·Exp(ω_k τ)·R_kᵀ·Rz(−ψ(t_k))·m_n + b``.

    ``R_nb`` (N, 3, 3) body -> nav at the samples. Its heading may be off by a constant (absorbed
    by the field ``m_n``) and, with ``heading_drift`` and ``t`` (N,) s, drift: ``ψ(t)`` piecewise
    linear with knots every ``drift_knot_s`` (an IMU-only heading drifts on the gyro's left-over
    bias and scale errors: BROAD's fast trials ~9°/min, not at a constant rate). With ``gyr`` (N, 3)
    rad/s the magnetometer's delay τ against the attitude is estimated too (the body field at
    t − τ is ``Exp(ω τ)`` times the one at t; BROAD's lags 13 ms: 5° at 400 °/s).

    ``misalignment``: the magnetometer's axes rotated against the attitude's (the IMU's) by a small
    ``Q = Exp(φ)`` estimated too, ``m_k = S·Q·Exp(ω_k τ)·R_kᵀ·… + b`` (with the symmetric S a
    general 3×3 as a polar decomposition; φ held by a prior of σ :data:`PRIOR_MISALIGNMENT_RAD`
    so it stays well posed). Observed from the field's angle to gravity (the dip) as the board
    tilts; about the vertical at the rests it is a heading offset, told apart from the field's
    heading only by tilted samples. Reported with its σ in ``fit["misalignment_deg"]`` /
    ``fit["misalignment_sigma_deg"]`` (φ, degrees, the body's x/y/z), like the delay: not part of
    the applied calibration (docs/magnetometer.md: on BROAD, applying it moves the heading away
    from the optical north)."""
    m_all = _check_mag(mag)
    R_all = np.asarray(R_nb, float)
    if R_all.shape != (len(m_all), 3, 3):
        raise ValueError(f"R_nb: expected shape ({len(m_all)}, 3, 3), got {R_all.shape}")
    sel = _select(len(m_all), max_samples)
    m, R = m_all[sel], R_all[sel]
    drift = heading_drift and t is not None
    n_knots = 0
    if drift:
        ts = np.asarray(t, float)[sel]
        span = float(ts[-1] - ts[0])
        n_knots = max(2, int(np.ceil(span / drift_knot_s)) + 1)
        knots = np.linspace(ts[0], ts[-1], n_knots)
        # hat functions of the knots 1..n-1 (knot 0's value is the constant, absorbed by m_n)
        Hk = np.stack([np.interp(ts, knots, np.eye(n_knots)[j]) for j in range(1, n_knots)], axis=1)
    w = None if gyr is None else np.asarray(gyr, float)[sel]
    # initial guess: b from the ellipsoid (or the median), then the field in nav, then S, b linear
    init = _algebraic_ellipsoid(m)
    b0 = init[0] if init is not None else np.median(m, axis=0)
    S0 = np.eye(3)
    for _ in range(3):
        mn = np.mean(np.einsum("kij,kj->ki", R, np.linalg.solve(S0, (m - b0).T).T), axis=0)
        u = np.einsum("kji,j->ki", R, mn)  # R_kᵀ m_n
        X = np.column_stack([u, np.ones(len(u))])
        coef, *_ = np.linalg.lstsq(X, m, rcond=None)
        S_full, b0 = coef[:3].T, coef[3]
        S0 = 0.5 * (S_full + S_full.T)
        if np.linalg.eigvalsh(S0).min() <= 0.05:
            S0, b0 = np.eye(3), (init[0] if init is not None else np.median(m, axis=0))
            break
    c = float(np.exp(np.mean(np.log(np.linalg.eigvalsh(S0))))) if field_uT is None else 1.0
    S0 = S0 / c
    mn = np.mean(np.einsum("kij,kj->ki", R, np.linalg.solve(S0, (m - b0).T).T), axis=0)
    if field_uT is not None:
        mn = mn / np.linalg.norm(mn) * float(field_uT)
    x0 = np.concatenate([b0, soft_iron_params(S0), mn, np.zeros(max(n_knots - 1, 0)),
                         [0.0] if w is not None else [], np.zeros(3) if misalignment else []])
    i_tau = 12 + max(n_knots - 1, 0)
    i_phi = i_tau + (1 if w is not None else 0)

    def resid(x):
        S = soft_iron_matrix(x[3:9])
        mn_ = x[9:12]
        if drift:
            v = np.einsum("kji,kj->ki", R, np.einsum("kij,j->ki", rot.z_rotation_matrix(-(Hk @ x[12:i_tau])), mn_))
        else:
            v = np.einsum("kji,j->ki", R, mn_)
        if w is not None:  # Exp(ω τ) v to second order (ωτ ≤ 0.1 rad)
            wv = np.cross(w * x[i_tau], v)
            v = v + wv + 0.5 * np.cross(w * x[i_tau], wv)
        if misalignment:
            v = v @ rot.exp_matrix(x[i_phi:i_phi + 3]).T
        return (m - x[:3] - v @ S.T).ravel()

    extra = None
    if field_uT is not None or misalignment:
        def extra(x):
            norm = [] if field_uT is None else [(np.linalg.norm(x[9:12]) - float(field_uT)) / (1e-4 * float(field_uT))]
            phi = x[i_phi:i_phi + 3] / PRIOR_MISALIGNMENT_RAD if misalignment else []
            return np.concatenate([norm, phi])
    psig, pmean = _prior(field_uT)
    x, cov, unobs, info = _solve(resid, x0, len(m), psig, pmean, extra_prior=extra,
                                 scale_dir=None if field_uT is not None else _scale_dir(x0[3:9]))
    S = soft_iron_matrix(x[3:9])
    res = resid(x)
    fit = _fit_summary(m, S, x[:3], res.reshape(-1, 3), len(m), info)
    fit["attitude"] = attitude
    if w is not None:
        fit["mag_delay_ms"] = float(1e3 * x[i_tau])
    if misalignment:
        fit["misalignment_deg"] = np.degrees(x[i_phi:i_phi + 3]).tolist()
        cphi = info["cov_all"][i_phi:i_phi + 3, i_phi:i_phi + 3]
        fit["misalignment_sigma_deg"] = np.degrees(np.sqrt(np.maximum(np.diag(cphi), 0.0))).tolist()
    rate = None
    if drift:
        psi = Hk @ x[12:i_tau]
        rate = float(np.degrees(psi[-1] - psi[0]) / max(ts[-1] - ts[0], 1e-9))
        fit["heading_drift_knots_deg"] = np.degrees(np.concatenate([[0.0], x[12:i_tau]])).tolist()
    return MagCalibration(x[:3], S, cov, method="attitude", field_uT=float(np.linalg.norm(x[9:12])),
                          field_nav_uT=x[9:12], heading_drift_deg_s=rate,
                          scale="field" if field_uT is not None else "prior", unobservable=unobs, fit=fit,
                          source=source)


def _check_mag(mag) -> np.ndarray:
    m = np.asarray(mag, float)
    if m.ndim != 2 or m.shape[1] != 3:
        raise ValueError(f"mag: expected shape (N, 3), got {m.shape}")
    if len(m) < 20:
        raise ValueError(f"mag: {len(m)} samples; a calibration needs at least 20 (and varied orientations)")
    bad = ~np.isfinite(m).all(axis=1)
    if bad.any():
        raise ValueError(f"mag: non-finite value at index {int(np.flatnonzero(bad)[0])}")
    return m



# -- sequences ---------------------------------------------------------------------------------
def slice_sequence(seq: Sequence, t_from: float | None = None, t_to: float | None = None) -> Sequence:
    """The part of ``seq`` with ``t_from <= t - t_0 <= t_to`` (s from the start; the IMU, truth and
    the per-sample meta masks). A slice that does not start at 0 loses the initial rest."""
    t = seq.imu.t - seq.imu.t[0]
    # (both ends' samples in up to TIME_TOL_S: the same span whatever the clock's start)
    a = 0 if t_from is None else count_before(t, float(t_from))
    b = len(t) if t_to is None else count_upto(t, float(t_to))
    if b - a < 20:
        raise ValueError(f"{seq.name}: the span {t_from}..{t_to} s holds {b - a} samples; need at least 20")
    imu = seq.imu.slice(a, b)
    meta = dict(seq.meta)
    n = len(seq.imu)
    for k, v in list(meta.items()):
        if isinstance(v, np.ndarray) and v.shape[:1] == (n,):
            meta[k] = v[a:b]
    if a > 0:
        meta.pop("rest_s", None)
        meta.pop("rest_mask", None)
    truth = None
    if seq.truth is not None and len(seq.truth) == n:
        truth = seq.truth.subset(np.arange(a, b))
    return dataclasses.replace(seq, imu=imu, truth=truth, slam=None, camera=None, meta=meta,
                               name=f"{seq.name}[{t[a]:.0f}-{t[b - 1]:.0f}s]")


def calibrate(seq: Sequence, *, method: str = "attitude", attitude: OrientationTrack | None = None,
              attitude_source: str = "given track", field_uT: float | None = None, t_from: float | None = None,
              t_to: float | None = None, heading_drift: bool = True, max_samples: int = 3000,
              moving_only: bool = True, delay: bool = True, misalignment: bool = False) -> MagCalibration:
    """Calibrate a sequence's magnetometer. ``method``: "attitude" (with ``attitude``, a track at
    the IMU stamps, named ``attitude_source`` in the fit), "ellipsoid" (the field samples alone).
    ``t_from``/``t_to``: the span used (s from the start). Samples the magnetometer did not measure
    (:func:`~fgfusion.magnetometer.regimes.measured_mag`) are left out, and
    with ``moving_only`` the rests (:func:`moving_samples`) unless fewer than 200 samples move;
    ``delay``: the magnetometer's delay against the attitude is estimated with the calibration;
    ``misalignment``: its axes' rotation against the attitude's too (:func:`fit_attitude`).
    Without an attitude, :func:`fgfusion.graph.imu_only.calibrate_sequence` takes the IMU-only
    factor graph's."""
    if method not in ("attitude", "ellipsoid"):
        raise ValueError(f"method: expected 'attitude' or 'ellipsoid', got {method!r}")
    if not seq.has_mag:
        raise ValueError(f"{seq.name}: no magnetometer samples to calibrate")
    part = seq if (t_from is None and t_to is None) else slice_sequence(seq, t_from, t_to)
    measured = measured_mag(part.imu)
    ok = measured.copy()
    if moving_only:
        mv = ok & moving_samples(part.imu)
        if mv.sum() >= 200:
            ok = mv
    if method == "ellipsoid":
        return fit_ellipsoid(part.imu.mag[ok], field_uT=field_uT, max_samples=max_samples, source=part.name)
    how = attitude_source
    if attitude is None:
        raise ValueError("attitude: the attitude fit needs a track at the sequence's IMU time stamps "
                         "(fgfusion.graph.imu_only.calibrate_sequence uses the IMU-only factor graph's), "
                         "or method='ellipsoid'")
    if len(attitude) != len(seq.imu) or not np.allclose(attitude.t, seq.imu.t):
        raise ValueError("attitude: expected a track at the sequence's IMU time stamps")
    elif part is not seq:
        t0 = seq.imu.t[0]
        keep = (attitude.t - t0 >= (t_from or 0) - 1e-12) & (attitude.t - t0 <= (np.inf if t_to is None else t_to) + 1e-12)
        attitude = attitude.subset(np.flatnonzero(keep))
    R = rot.to_matrix(attitude.quat_wxyz)
    imu = part.imu

    def fit(sel):
        return fit_attitude(imu.mag[sel], R[sel], imu.t[sel], field_uT=field_uT, heading_drift=heading_drift,
                            gyr=imu.gyr[sel] if delay else None, max_samples=max_samples, source=part.name,
                            attitude=how, misalignment=misalignment)
    # two regimes? the rests' raw norm as the clean reference: where the moving samples' raw norm
    # departs from it by > 5 % (over 1 s), iron is there; fit those, then refit on every moving
    # sample the calibration explains (its inliers)
    rest = ~moving_samples(imu) & measured
    norm = np.linalg.norm(imu.mag, axis=1)
    ref = float(np.median(norm[rest])) if rest.sum() >= 50 else None
    sel = ok
    if ref is not None:
        off = window_mean(np.abs(norm / ref - 1.0), imu.rate_hz) > 0.05
        if 0.2 < (off & ok).sum() / ok.sum() < 0.95:
            sel = ok & off
    cal = fit(sel)
    if sel is not ok or ref is not None:
        mc = np.linalg.solve(cal.soft_iron, (imu.mag - cal.hard_iron_uT).T).T
        dev = window_mean(np.abs(np.linalg.norm(mc, axis=1) / cal.field_uT - 1.0), imu.rate_hz)
        rest_fits = ref is None or float(np.median(dev[rest])) < 0.03
        if not rest_fits:
            inl = ok & regimes(imu.mag, mc, cal.field_uT, ref, imu.rate_hz)
            if inl.sum() >= 200:
                cal = fit(inl)
            cal.raw_norm_uT = ref
            cal.fit["calibrated_fraction"] = float(inl.sum() / ok.sum())
    return cal
