"""Hard and soft iron as variables of the batch graph, estimated with the attitudes and the gyro
bias in one nonlinear solve (``mag_calibration``, fg-batch).

The calibration is one variable ``θ = (t, c)`` (Vector 9): the correction ``T = S⁻¹`` (symmetric,
its six entries ``t``) and ``c = S⁻¹·b`` of the model ``m = S·m_true + b``, so the calibrated
field ``T·m − c`` is linear in θ (exact keyframe averages, :meth:`Problem.iron_design`). Each
keyframe with the iron on the board (the *iron regime*) gets the calibrated-field factor on
(X_k, θ) (factors.py: ``X_k·h_k(θ) − m_n``, its X Jacobian projected on heading); the keyframes
of the clean regime keep the plain heading factor on the raw field. Linearised, like the
heading and SLAM factors, and re-linearised in the batch's outer loop, where the regime of every
keyframe is decided again from the current calibration — the graph decides the regime with the
estimate (a two-state Viterbi on the norms, fgfusion.magnetometer.regimes).

``m_n``, the Earth's field in the navigation frame: its magnitude from the rest window's raw
field (the clean regime: BROAD's magnet trials rest without the magnet), its dip from the plain
solution's clean keyframes, its heading the declination's. Given the Earth's magnitude, S's
overall scale is observed (the calibrated field must have it).

Stages: (1) the plain graph (the iron regime's keyframes fail its norm and dip gate and are
bridged on the gyro); (2) the calibration given its attitudes (linear least squares, Cauchy
re-weighted) on the keyframes the gate refused, which starts θ and the regimes; (3) the joint
solve. The calibration is kept where it pays (:func:`fgfusion.magnetometer.model.pays` over the iron
keyframes), else the plain solution is the result.
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np

from . import factors as fx

log = logging.getLogger(__name__)

KEY_IRON = gtsam.symbol("m", 0)  # θ = (t, c): the magnetometer's correction (Vector 9)
THETA_IDENTITY = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
PRIOR_T = 0.5          # σ of T's entries (as the calibration's soft-iron prior)
PRIOR_C_UT = 100.0     # σ of c (µT; as the hard-iron prior)
MIN_IRON_KEYFRAMES = 50  # at 10 Hz aiding: 5 s of the iron regime (below: nothing to calibrate on)
LAG_S = 0.015  # the magnetometer's lag behind the gyro (BROAD: 13-15 ms; fgfusion calibrate --mag estimates it)


def theta_to_calibration(theta: np.ndarray, cov: np.ndarray | None = None):
    """(b (3,), S (3, 3), cov over (b, S's six entries) (9, 9) or None) from θ (and its covariance,
    mapped by the delta method with a numerical Jacobian)."""
    def f(th):
        Tm = np.array([[th[0], th[3], th[4]], [th[3], th[1], th[5]], [th[4], th[5], th[2]]])
        S = np.linalg.inv(Tm)
        b = S @ th[6:9]
        return np.concatenate([b, [S[0, 0], S[1, 1], S[2, 2], S[0, 1], S[0, 2], S[1, 2]]])
    y = f(theta)
    out_cov = None
    if cov is not None:
        eps = 1e-6
        J = np.column_stack([(f(theta + eps * e) - y) / eps for e in np.eye(9)])
        out_cov = J @ cov @ J.T
    S = np.array([[y[3], y[6], y[7]], [y[6], y[4], y[8]], [y[7], y[8], y[5]]])
    return y[:3], S, out_cov


class Iron:
    """The iron variable's factors and regime decisions for one :class:`Problem`."""

    key = KEY_IRON  # the batch solver reads the variable through this (graph.batch imports nothing of here)

    def __init__(self, prob, m_n: np.ndarray, theta0: np.ndarray, regime: np.ndarray, regimes_fn,
                 heading_from_iron: bool = False):
        self.prob = prob
        # the calibrated field informs heading (iron throughout: no clean regime to hold it) or,
        # with a clean regime, as mag_iron_heading_floor_rad says
        self.heading_from_iron = heading_from_iron
        self.fixed_regime = False
        self.G, self.P = prob.iron_design()
        self.m_n = np.asarray(m_n, float)
        self.F = float(np.linalg.norm(self.m_n))
        self.theta0 = np.asarray(theta0, float)
        self.regime = np.asarray(regime, bool).copy()  # per keyframe: True = iron on the board
        self._regimes = regimes_fn
        up = prob.up
        self.H_n = float(np.linalg.norm(np.cross(up, self.m_n)))  # the horizontal field
        self.dip_n = float(np.arcsin(np.clip(self.m_n @ (-up) / self.F, -1, 1)))

    def calibrated(self, theta: np.ndarray, ks=None) -> np.ndarray:
        ks = slice(None) if ks is None else ks
        return np.einsum("kij,j->ki", self.G[ks], theta[:6]) - np.einsum("kij,j->ki", self.P[ks], theta[6:])

    def decide(self, theta: np.ndarray) -> None:
        """Each measured keyframe's regime from its raw and calibrated norms (the Viterbi of
        fgfusion.magnetometer: iron comes and goes rarely)."""
        prob = self.prob
        if self.fixed_regime:
            return
        ka = np.flatnonzero(prob.mag_aiding)
        rate = 1.0 / max(float(np.median(np.diff(prob.kf_t[ka]))), 1e-9)
        self.regime[:] = False
        self.regime[ka] = self._regimes(prob.kf_mag[ka], self.calibrated(theta, ka), self.F, self.F, rate)

    def whitening(self, R: np.ndarray, ks, theta: np.ndarray) -> np.ndarray:
        """Square-root information (M, 3, 3) of the calibrated field's residual at R and θ. Across the
        horizontal field (what heading turns): the heading factor's σ times the horizontal field —
        the samples' noise, the floor and the gyro-rate term (``mag_gyro_gain``: the field's lag
        and filtering at speed), so X_k's heading is held as by the heading factor. Along the
        horizontal field and the vertical (norm and dip: what heading does not turn, and what
        calibrates the iron): the noise, the floor times the whole field (the attitude's tilt
        error) and the magnetometer's lag (:data:`LAG_S`) at the gyro's rate."""
        prob = self.prob
        var = float(np.mean(prob.mag_var)) / np.maximum(prob.kf_mag_count[ks], 1.0)
        w = prob.kf_gyr_norm[ks]
        floor = 0.0 if self.heading_from_iron else prob.p.mag_iron_heading_floor_rad
        if floor is None:  # the calibrated field calibrates and decides; the heading bridges on the gyro
            s_perp = np.full(len(w), 1e9)
        else:
            s_perp = (np.sqrt(var + (self.H_n * prob.p.mag_floor_rad) ** 2 + (self.H_n * floor) ** 2)
                      + self.H_n * prob.mag_gyro_gain * w)
        s_other = np.sqrt(var + (self.F * prob.p.mag_floor_rad) ** 2) + self.F * LAG_S * w
        hn = np.einsum("kij,kj->ki", R, self.calibrated(theta, ks))
        ez = np.array([0.0, 0.0, 1.0])
        e_perp = np.cross(ez, hn)
        e_perp[:, 2] = 0.0
        n = np.linalg.norm(e_perp, axis=1)
        e_perp = np.where(n[:, None] > 1e-9, e_perp / np.maximum(n, 1e-12)[:, None], np.array([1.0, 0.0, 0.0]))
        e_par = np.cross(e_perp, ez)
        B = np.stack([e_perp, e_par, np.broadcast_to(ez, e_perp.shape)], axis=1)  # rows: the basis
        return B / np.stack([s_perp, s_other, s_other], axis=1)[:, :, None]

    def gate(self, R: np.ndarray, ks, theta: np.ndarray) -> np.ndarray:
        """The calibrated field's norm and dip against the Earth's (as the plain gate, prob.mag_gate)."""
        p = self.prob.p
        h = np.einsum("kij,kj->ki", R, self.calibrated(theta, ks))
        n = np.linalg.norm(h, axis=1)
        ok = np.ones(len(ks), bool)
        if p.mag_gate_norm:
            ok &= np.abs(n / self.F - 1.0) <= p.mag_gate_norm
        if p.mag_gate_dip_rad:
            dip = np.arcsin(np.clip(h @ (-self.prob.up) / np.maximum(n, 1e-12), -1, 1))
            ok &= np.abs(dip - self.dip_n) <= p.mag_gate_dip_rad
        return ok

    def factors(self, ks: np.ndarray, R: np.ndarray, theta: np.ndarray, lin_values: gtsam.Values) -> list:
        """Linearised calibrated-field factors on (X_k, θ) for keyframes ``ks`` at R and θ."""
        from gtsam.symbol_shorthand import X
        p = self.prob.p
        r0, JX, Jt, Jc = fx.calibrated_field_residual_jacobians(R, self.G[ks], self.P[ks], theta[:6], theta[6:],
                                                                self.m_n)
        W = self.whitening(R, ks, theta)
        e = np.linalg.norm(np.einsum("kij,kj->ki", W, r0), axis=1) / np.sqrt(3.0)
        w = fx.cauchy_weight(e, p.mag_huber_k) if p.mag_kernel == "cauchy" else fx.huber_weight(e, p.mag_huber_k)
        w = np.where(self.gate(R, ks, theta), w, 1e-12)
        W = np.sqrt(w)[:, None, None] * W
        keys = np.array([[X(int(k)), KEY_IRON] for k in ks], dtype=np.uint64).reshape(-1, 2)
        Jth = np.concatenate([Jt, Jc], axis=2)
        return fx.whitened_linear_factors(keys, [JX, Jth], r0, W, lin_values)

    def prior(self) -> gtsam.PriorFactorVector:
        sig = np.array([PRIOR_T] * 6 + [PRIOR_C_UT] * 3)
        return gtsam.PriorFactorVector(KEY_IRON, THETA_IDENTITY, gtsam.noiseModel.Diagonal.Sigmas(sig))


def fit_given_attitudes(iron: Iron, R: np.ndarray, ks: np.ndarray, iterations: int = 8,
                        start: np.ndarray | None = None) -> np.ndarray:
    """θ from keyframes ``ks`` at attitudes R: linear least squares with the factor's whitening
    (:meth:`Iron.whitening`) and the prior, Cauchy re-weighted — the start of the joint solve."""
    A = np.concatenate([np.einsum("kij,kjl->kil", R, iron.G[ks]), -np.einsum("kij,kjl->kil", R, iron.P[ks])], axis=2)
    prior_w = 1.0 / np.array([PRIOR_T] * 6 + [PRIOR_C_UT] * 3) ** 2
    theta = (np.linalg.lstsq(A.reshape(-1, 9), np.tile(iron.m_n, len(ks)), rcond=None)[0] if start is None
             else np.asarray(start, float))  # unweighted least squares, or the caller's start
    w = np.ones(len(ks))
    for _ in range(iterations):
        W = iron.whitening(R, ks, theta) * np.sqrt(w)[:, None, None]
        Aw = W @ A
        yw = np.einsum("kij,j->ki", W, iron.m_n)
        H = np.einsum("kia,kib->ab", Aw, Aw) + np.diag(prior_w)
        g = np.einsum("kia,ki->a", Aw, yw) + prior_w * THETA_IDENTITY
        theta = np.linalg.solve(H, g)
        e = np.linalg.norm(np.einsum("kij,kj->ki", iron.whitening(R, ks, theta),
                                     np.einsum("kia,a->ki", A, theta) - iron.m_n), axis=1) / np.sqrt(3.0)
        w = fx.cauchy_weight(e, 2.0)
    return theta


def _smoothed_regimes(raw, cal, field_uT, raw_norm_uT, rate_hz):
    """The batch graph's regime decision: the Viterbi's best path over the whole recording
    (offline; fgfusion.magnetometer.regimes)."""
    from ..magnetometer.regimes import regimes
    return regimes(raw, cal, field_uT, raw_norm_uT, rate_hz, decision="smoothed")


def _plain_track(prob, out: dict):
    from gtsam.symbol_shorthand import X

    from .builder import _bias_per_kf, _imu_rate, _rot_matrices
    R = _rot_matrices(out["values"], [X(k) for k in range(prob.n_kf)])
    return _imu_rate(prob, R, None, _bias_per_kf(out["values"], prob))


def nav_field(prob, R: np.ndarray, clean: np.ndarray) -> np.ndarray:
    """The Earth's field in the navigation frame: the rest window's raw magnitude, the dip of the
    clean keyframes (at the plain solution's attitudes R), the declination's heading."""
    ks = np.flatnonzero(prob.mag_aiding & (prob.kf_t <= prob.kf_t[0] + prob.char.window_s))
    F = float(np.median(prob.mag_norm[ks])) if len(ks) else float(prob.mag_norm_ref)
    dip = float(np.median(prob.mag_dip(R[clean], clean)))
    down = -prob.up
    # the horizontal direction at heading ψ_ref: atan2(y, x) = ψ_ref in the nav frame's axes
    horiz = np.array([np.cos(prob.psi_ref), np.sin(prob.psi_ref), 0.0])
    return F * (np.cos(dip) * horiz + np.sin(dip) * down)


def joint_solve(prob, plain: dict, timings: dict) -> dict:
    """The batch solution with the iron estimated (module doc), or ``plain`` where there is no
    iron regime or its calibration does not pay (``mag_calibration="auto"``); ``out["iron"]`` says
    which, and holds the estimate."""
    from gtsam.symbol_shorthand import X

    from ..magnetometer import estimators, model, regimes
    from .batch import _batch
    from .builder import _rot_matrices
    p = prob.p
    imu = prob.seq.imu
    measured = prob.mag_measured
    moving = regimes.moving_samples(imu) & measured
    spread = regimes.norm_spread_pct(imu.mag[moving] if moving.sum() > 200 else imu.mag[measured])
    info = {"raw_norm_spread_pct": spread, "applied": "none"}
    plain = dict(plain)
    plain["iron"] = info
    if p.mag_calibration == "auto" and not model.worth_trying(spread):
        info["reason"] = f"clean: the field's norm varies by {spread:.2f} % (< {model.MIN_NORM_SPREAD_PCT} %)"
        return plain
    K = prob.n_kf
    R = _rot_matrices(plain["values"], [X(k) for k in range(K)])
    ka = np.flatnonzero(prob.mag_aiding)
    # one regime or two? the calibration given the plain attitudes (fgfusion.magnetometer.estimators) says whether
    # the rests' raw field fits it (iron throughout) or not (iron on the board part of the time)
    # (its attitudes: the IMU-only graph's — heading from the gyro, which the fit's drift model
    # takes — not the plain graph's, whose heading the iron bent)
    from dataclasses import replace

    from ..types import OrientationTrack
    from .problem import Problem
    prob_imu = Problem(prob.seq, replace(p, use_mag=False), lookahead_s=prob.lookahead_s)
    q, _, _ = _plain_track(prob_imu, _batch(prob_imu, {}))
    pre = estimators.calibrate(prob.seq, attitude=OrientationTrack(prob.t, q, frame=prob.seq.nav_frame),
                               attitude_source="IMU-only factor graph")
    two = bool(pre.raw_norm_uT)
    log.info("%s: iron %s (the calibration given the IMU-only attitudes: b = %s uT)", prob.seq.name,
             "part of the time" if two else "throughout", np.round(pre.hard_iron_uT, 2).tolist())
    if two:
        clean = ka[prob.mag_gate(R[ka], ka)]
        m_n = nav_field(prob, R, clean)
        F = float(np.linalg.norm(m_n))
        gate_n = float(p.mag_gate_norm or 0.1)
        cand = ka[np.abs(prob.mag_norm[ka] / F - 1.0) > gate_n]
        if len(cand) < MIN_IRON_KEYFRAMES:
            info["reason"] = f"no iron regime: {len(cand)} keyframes' field departs from the Earth's by > {gate_n:.0%}"
            return plain
    else:  # the Earth's field as the calibration found it (magnitude; dip at the plain attitudes)
        cand = ka
        T0 = np.linalg.inv(pre.soft_iron)
        h = np.einsum("kij,kj->ki", R[ka], (prob.kf_mag[ka] - pre.hard_iron_uT) @ T0.T)
        dip = float(np.median(np.arcsin(np.clip(h @ (-prob.up) / np.linalg.norm(h, axis=1), -1, 1))))
        horiz = np.array([np.cos(prob.psi_ref), np.sin(prob.psi_ref), 0.0])
        m_n = float(pre.field_uT) * (np.cos(dip) * horiz + np.sin(dip) * (-prob.up))
    iron = Iron(prob, m_n, THETA_IDENTITY, np.zeros(K, bool), _smoothed_regimes, heading_from_iron=not two)
    # the start: the calibration given the plain attitudes, scaled to the Earth's magnitude
    T0 = np.linalg.inv(pre.soft_iron) * (float(np.linalg.norm(m_n)) / float(pre.field_uT))
    theta0 = np.concatenate([[T0[0, 0], T0[1, 1], T0[2, 2], T0[0, 1], T0[0, 2], T0[1, 2]], T0 @ pre.hard_iron_uT])
    if two:
        theta0 = fit_given_attitudes(iron, R[cand], cand, start=theta0)
    ev = np.linalg.eigvalsh(np.linalg.inv(theta_to_calibration(theta0)[1]))
    if not (0.5 < ev.min() and ev.max() < 2.0):
        info["reason"] = f"the calibration given the attitudes is implausible (scales {np.round(1 / ev, 3).tolist()})"
        return plain
    iron.theta0 = theta0
    if two:
        iron.decide(theta0)
    else:
        iron.regime[ka] = True
        iron.fixed_regime = True
    start = plain["values"]
    if not two:  # no clean heading: start from the graph on the field calibrated as found
        from .problem import Problem
        seq_c = model.apply_to_sequence(prob.seq, pre, only_if_pays=False, decision="smoothed")
        start = _batch(Problem(seq_c, prob.p, lookahead_s=prob.lookahead_s), {})["values"]
    tj: dict = {}
    out = _batch(prob, tj, iron=iron, start=start)
    timings["iron_solve_s"] = tj.get("solve_s", 0.0)
    theta = np.asarray(out["values"].atVector(KEY_IRON))
    ki = np.flatnonzero(prob.mag_aiding & iron.regime)
    mov = prob.kf_gyr_norm[ki] > np.radians(5.0)
    sel = ki[mov] if mov.sum() > 20 else ki
    raw_pct = regimes.norm_spread_pct(prob.kf_mag[sel]) if len(sel) else float("nan")
    cal_pct = regimes.norm_spread_pct(iron.calibrated(theta, sel)) if len(sel) else float("nan")
    b, S, _ = theta_to_calibration(theta)
    est = {"theta": theta.tolist(), "hard_iron_uT": b.tolist(), "soft_iron": S.tolist(),
           "field_nav_uT": m_n.tolist(), "iron_fraction": float(len(ki) / max(len(ka), 1)),
           "iron_keyframes": int(len(ki)), "norm_spread_raw_pct": raw_pct, "norm_spread_cal_pct": cal_pct,
           "start_hard_iron_uT": theta_to_calibration(theta0)[0].tolist()}
    pays = len(ki) >= MIN_IRON_KEYFRAMES and model.pays(raw_pct, cal_pct)
    if p.mag_calibration == "auto" and not pays:
        info.update(est, reason=f"does not pay: over the {len(ki)} iron keyframes the norm spread is "
                                f"{cal_pct:.2f} % calibrated against {raw_pct:.2f} % raw")
        return plain
    info.update(est, applied="estimated", reason="estimated with the attitudes (joint solve)")
    out["iron"] = info
    out["iron_model"] = iron
    out["info"] = {**out["info"], "plain_info": plain["info"]}
    return out
