"""Hard and soft iron as variables of the batch graph, estimated with the attitudes and the gyro
bias in one nonlinear solve (``mag_calibration``, fg-batch); and the online modes' causal recursive calibration
(:class:`OnlineIron`, ``online_mag_calibration``, fg-isam2 / fg-fixed-lag).

The calibration is one variable ``θ = (t, c)`` (Vector 9): the correction ``T = S⁻¹`` (symmetric,
its six entries ``t``) and ``c = S⁻¹·b`` of the model ``m = S·m_true + b``, so the calibrated
field ``T·m − c`` is linear in θ (exact keyframe averages, :meth:`Problem.iron_design`). Each
keyframe with the iron on the board (the *iron regime*) gets the calibrated-field factor on
(X_k, θ) (factors.py: ``X_k·h_k(θ) − m_n``, its X Jacobian projected on heading); the keyframes
of the clean regime keep the plain heading factor on the raw field. Linearised, like the
heading and SLAM factors, and re-linearised in the batch's outer loop, where the regime of every
keyframe is decided again from the current calibration — the graph decides the regime with the
estimate (a two-state Viterbi on the norms and, at the current attitudes, the dips,
fgfusion.magnetometer.regimes).

Where a clean regime holds the heading (two regimes) the iron may vary slowly (``mag_iron_segment_s``):
one θ per knot, each keyframe's θ linear between its two knots, the knots joined by a random walk
(:class:`Iron`) — a magnet taped to the board shifts (BROAD 33); with the iron throughout, one θ.

``m_n``, the Earth's field in the navigation frame: its magnitude from the rest window's raw
field (the clean regime: BROAD's magnet trials rest without the magnet), its dip from the plain
solution's clean keyframes, its heading the declination's. Given the Earth's magnitude, S's
overall scale is observed (the calibrated field must have it).

Stages: (1) the plain graph (the iron regime's keyframes fail its norm and dip gate and are
bridged on the gyro); (2) the calibration given its attitudes (linear least squares, Cauchy
re-weighted) on the keyframes the gate refused, which starts the regimes; (2b) on the regime's
keyframes, the whole calibrated vector with each knot's heading a nuisance and the magnetometer's
lag turned back (:func:`fit_heading_free`), which starts the knots and gives the soft iron the
joint solve holds (``SOFT_IRON_HOLD``; the norm and dip alone, all the joint solve has at speed,
left S 1-2 % off on BROAD 35/36 and a synthetic magnet on clean trials worse than no calibration:
docs/magnetometer.md); (3) the joint solve. The calibration is kept where it pays (:func:`fgfusion.magnetometer.model.pays` over the iron
keyframes), else the plain solution is the result.
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np

from .. import rotations as rot
from ..magnetometer.regimes import MISMATCH_CLIP, field_mismatch
from . import factors as fx
from .marginals import chain_pair_marginals

log = logging.getLogger(__name__)

KEY_IRON = gtsam.symbol("m", 0)  # θ = (t, c): the magnetometer's correction (Vector 9)
THETA_IDENTITY = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
PRIOR_T = 0.5          # σ of T's entries (as the calibration's soft-iron prior)
PRIOR_C_UT = 100.0     # σ of c (µT; as the hard-iron prior)
MIN_IRON_KEYFRAMES = 50  # at 10 Hz aiding: 5 s of the iron regime (below: nothing to calibrate on)
# the heading-free fit's walk of c between successive knots (µT per knot; the start of the joint
# solve, which re-estimates c with its own walk): BROAD 35/36's magnet, fitted per 5 s at the
# truth's attitudes, wanders by ±0.3-0.5 µT
FIT_WALK_C_UT = 0.5
# σ of the prior that holds the soft iron (T's entries) at the heading-free fit in the joint solve:
# that fit's S from the plain graph's attitudes and from the truth's differ by <= 0.002 (BROAD 35/36)
SOFT_IRON_HOLD = 0.002
LAG_S = 0.015  # the magnetometer's lag behind the gyro (BROAD: 13-15 ms; fgfusion calibrate --mag estimates it)
# the online modes' gyro bias walk during a disturbance episode (rad/s/√s; OnlineIron.bias_walk): BROAD
# 32/33/35/36 fg-isam2 1.369/1.138/0.982/1.201 -> 1.157/1.042/0.945/1.204 (docs/magnetometer.md)
EPISODE_BIAS_WALK: float | None = np.radians(3e-3)
# and the gravity factors' σ times this during an episode, where the gravity window is trailing (iSAM2: no
# look-ahead; OnlineIron.gravity_sigma_scale). BROAD, fg-isam2, over 1 / 1.3 / 1.6 / 2.0 / 3.0 on the magnet trials:
# 32 (dev) 1.157 / 0.968 / 0.890 / 0.848 / 0.824, held out 33 1.042 / 0.962 / 0.936 / 0.927 / 0.923, 35 0.945 /
# 0.883 / 0.871 / 0.869 / 0.900, 36 1.204 / 1.205 / 1.233 / 1.266 / 1.359 (docs/magnetometer.md)
EPISODE_GRAVITY_SIGMA_SCALE = 1.6
# the online calibration with the Earth's field unknown (OnlineIron, an iron on the board from the start): its
# rows are the keyframes that turn faster than this (a rest repeats one orientation) ...
START_MIN_RATE_RAD_S = np.radians(5.0)
# ... and it is taken only where the calibrated field fits the fitted Earth field within this mean mismatch
# (regimes.field_mismatch: 1 = one NORM_SIGMA in norm, or one DIP_SIGMA_RAD in dip) over its rows — the calibrated
# field is an Earth field (BROAD 26, a phone on the board: 3.6, its field not a fixed iron's) — and over the rest
# window, there no worse than the raw rest field: the iron was on the board at the rest too (a magnet attached
# after a clean rest fails it). sim:thesis 30 µT hard iron: 0.1 (rows) and 0.07 (rest), the raw rest 1.4
START_MATCH = 1.0
# ... and observed: the hard iron's σ (µT) at most this — looser than an episode's max_sigma_c_uT (1 µT): the
# alternative is the raw field, whose heading the iron turns by up to |b| / H (sim:thesis, 30 µT: 66°), while 2 µT
# is ~4° of a 28 µT horizontal field, and the refits go on tightening it (sim:thesis, 30 µT hard iron: in use
# from 44.0 s instead of 49.3 s; with a ±4 % soft iron the motion never brings σ below 1.1 µT)
START_MAX_SIGMA_C_UT = 2.0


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
    """The iron variable's factors and regime decisions for one :class:`Problem`.

    ``segment_s`` (``mag_iron_segment_s``): θ may vary slowly — one θ per knot every ``segment_s``
    over the recording, each keyframe's θ linear between its two knots, successive knots joined by
    a random walk (GTSAM ``BetweenFactorVector``, σ ``walk`` per √s: T's entries, c in µT; a taped
    magnet shifts on the board, BROAD 33). None: one θ for the whole recording."""

    def __init__(self, prob, m_n: np.ndarray, theta0: np.ndarray, regime: np.ndarray, regimes_fn,
                 heading_from_iron: bool = False, segment_s: float | None = None,
                 walk: tuple[float, float] = (0.0, 0.0)):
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
        self.walk = (float(walk[0]), float(walk[1]))
        t = prob.kf_t - prob.kf_t[0]
        span = float(t[-1]) if len(t) else 0.0
        n_knots = 1 if not segment_s or span <= segment_s else int(np.ceil(span / segment_s)) + 1
        self.knot_t = np.arange(n_knots) * (float(segment_s) if n_knots > 1 else 0.0)
        self.keys = [gtsam.symbol("m", j) for j in range(n_knots)]
        if n_knots > 1:  # each keyframe between knots j0 and j0 + 1, at fraction alpha
            self.j0 = np.clip((t // segment_s).astype(int), 0, n_knots - 2)
            self.alpha = np.clip((t - self.knot_t[self.j0]) / float(segment_s), 0.0, 1.0)
        else:
            self.j0, self.alpha = np.zeros(len(t), int), np.zeros(len(t))
        self.key = self.keys[0]  # the knot whose θ (and marginal) the result reports (set after the solve)
        self.soft_iron_prior = None  # (T's six entries, σ): the first knot's prior on T, else PRIOR_T about I

    @property
    def n_knots(self) -> int:
        return len(self.keys)

    def insert(self, values: gtsam.Values, graph: gtsam.NonlinearFactorGraph) -> None:
        """The knots' start values, the prior on the first knot and the random walk between knots."""
        th0 = np.broadcast_to(self.theta0, (self.n_knots, 9)) if self.theta0.ndim == 1 else self.theta0
        for key, th in zip(self.keys, th0):
            values.insert(key, np.asarray(th, float))
        graph.add(self.prior())
        sig = np.array([self.walk[0]] * 6 + [self.walk[1]] * 3)
        for j in range(self.n_knots - 1):
            dt = float(self.knot_t[j + 1] - self.knot_t[j])
            graph.add(gtsam.BetweenFactorVector(self.keys[j], self.keys[j + 1], np.zeros(9),
                                                gtsam.noiseModel.Diagonal.Sigmas(sig * np.sqrt(dt))))

    def knots(self, values: gtsam.Values) -> np.ndarray:
        """The knots' θ (n_knots, 9) in ``values``."""
        return np.array([np.asarray(values.atVector(k)) for k in self.keys])

    def theta_per_keyframe(self, knots: np.ndarray) -> np.ndarray:
        """Each keyframe's θ (K, 9): linear between its knots."""
        knots = np.atleast_2d(knots)
        if len(knots) == 1:
            return np.broadcast_to(knots[0], (len(self.j0), 9))
        a = self.alpha[:, None]
        return (1.0 - a) * knots[self.j0] + a * knots[self.j0 + 1]

    def theta_of(self, values: gtsam.Values) -> np.ndarray:
        return self.theta_per_keyframe(self.knots(values))

    def calibrated(self, theta: np.ndarray, ks=None) -> np.ndarray:
        """The keyframes' calibrated field; ``theta`` one θ (9,) or each keyframe's (K, 9)."""
        ks = slice(None) if ks is None else ks
        theta = np.asarray(theta, float)
        if theta.ndim == 1:
            return np.einsum("kij,j->ki", self.G[ks], theta[:6]) - np.einsum("kij,j->ki", self.P[ks], theta[6:])
        th = theta[ks]
        return np.einsum("kij,kj->ki", self.G[ks], th[:, :6]) - np.einsum("kij,kj->ki", self.P[ks], th[:, 6:])

    def _dip_err(self, R: np.ndarray, h: np.ndarray) -> np.ndarray:
        hn = np.einsum("kij,kj->ki", R, h)
        n = np.maximum(np.linalg.norm(hn, axis=1), 1e-12)
        return np.arcsin(np.clip(hn @ (-self.prob.up) / n, -1, 1)) - self.dip_n

    def decide(self, theta: np.ndarray, R: np.ndarray | None = None) -> None:
        """Each measured keyframe's regime from its raw and calibrated norms and, given the
        keyframes' attitudes R (K, 3, 3), their dips (the Viterbi of fgfusion.magnetometer: iron
        comes and goes rarely; the dip is the tilt's, which gravity holds, not the heading's)."""
        prob = self.prob
        if self.fixed_regime:
            return
        ka = np.flatnonzero(prob.mag_aiding)
        rate = 1.0 / max(float(np.median(np.diff(prob.kf_t[ka]))), 1e-9)
        cal = self.calibrated(theta, ka)
        dip = None if R is None else (self._dip_err(R[ka], prob.kf_mag[ka]), self._dip_err(R[ka], cal))
        self.regime[:] = False
        self.regime[ka] = self._regimes(prob.kf_mag[ka], cal, self.F, self.F, rate, dip)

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
        B = self._basis(R, ks, theta)
        if floor is not None and self.n_knots > 1:  # the slowly varying iron: as well as its knots hold it
            s_perp = s_perp + self.heading_sigma_uT(R, ks, B, s_other)
        return B / np.stack([s_perp, s_other, s_other], axis=1)[:, :, None]

    def _basis(self, R: np.ndarray, ks, theta: np.ndarray) -> np.ndarray:
        """Per keyframe (M, 3, 3) the rows e_perp, e_par, e_z: across the horizontal calibrated
        field (what heading turns), along it and the vertical (norm and dip)."""
        hn = np.einsum("kij,kj->ki", R, self.calibrated(theta, ks))
        ez = np.array([0.0, 0.0, 1.0])
        e_perp = np.cross(ez, hn)
        e_perp[:, 2] = 0.0
        n = np.linalg.norm(e_perp, axis=1)
        e_perp = np.where(n[:, None] > 1e-9, e_perp / np.maximum(n, 1e-12)[:, None], np.array([1.0, 0.0, 0.0]))
        e_par = np.cross(e_perp, ez)
        return np.stack([e_perp, e_par, np.broadcast_to(ez, e_perp.shape)], axis=1)  # rows: the basis

    def heading_sigma_uT(self, R: np.ndarray, ks, B: np.ndarray, s_other: np.ndarray) -> np.ndarray:
        """Per keyframe of ``ks`` (the iron keyframes, at attitudes R; B: :meth:`_basis`) the σ (µT,
        across the horizontal field) its calibrated field has from its knots' uncertainty given
        what does not turn with heading: the norm and dip rows of the iron keyframes (σ
        ``s_other``), the knots' walk and the prior — the knots' joint marginal from the
        heading-free information, taken at the keyframe's interpolation. A knot held by few or
        little-turning keyframes (at a magnet's edges, in a fast motion whose lag inflates
        ``s_other``) gives its keyframes a weak heading; the heading factor's σ rule adds it
        (linearly, as every σ term: MagSupervisor.heading_sigma). Slowly varying iron only (with
        one θ over the whole recording it is held by every keyframe)."""
        nk = self.n_knots
        A = np.concatenate([np.einsum("kij,kjl->kil", R, self.G[ks]), -np.einsum("kij,kjl->kil", R, self.P[ks])],
                           axis=2)  # d(X_k·h_k)/dθ (M, 3, 9)
        j0, al = self.j0[ks], self.alpha[ks][:, None]
        Aw = np.einsum("kij,kjl->kil", B[:, 1:, :], A) / s_other[:, None, None]  # norm and dip rows (M, 2, 9)
        Jw = np.concatenate([(1.0 - al)[:, :, None] * Aw, al[:, :, None] * Aw], axis=2)  # on knots j0, j0+1
        pair = np.zeros((nk - 1, 18, 18))
        np.add.at(pair, j0, np.einsum("kia,kib->kab", Jw, Jw))
        walk = np.diag(1.0 / np.array([self.walk[0]] * 6 + [self.walk[1]] * 3) ** 2)
        dt = np.diff(self.knot_t)
        # the information is block tridiagonal along the knots: diagonal blocks D_j, D_j's right
        # neighbour U_j; the marginal's blocks on (j, j+1) by the two-sweep recursion (O(knots),
        # where the dense inverse is cubic: a 1 h recording has 720 knots)
        D = np.zeros((nk, 9, 9))
        D[:-1] += pair[:, :9, :9] + walk / dt[:, None, None]
        D[1:] += pair[:, 9:, 9:] + walk / dt[:, None, None]
        D[0] += np.diag(1.0 / np.array([PRIOR_T] * 6 + [PRIOR_C_UT] * 3) ** 2)
        U = pair[:, :9, 9:] - walk / dt[:, None, None]
        Cb = chain_pair_marginals(D, U)
        a_perp = np.einsum("ki,kil->kl", B[:, 0, :], A)  # the heading row (M, 9)
        v = np.concatenate([(1.0 - al) * a_perp, al * a_perp], axis=1)  # (M, 18)
        return np.sqrt(np.maximum(np.einsum("ka,kab,kb->k", v, Cb[j0], v), 0.0))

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
        th = np.asarray(theta, float)
        th = th if th.ndim == 1 else th[ks]
        r0, JX, Jt, Jc = fx.calibrated_field_residual_jacobians(R, self.G[ks], self.P[ks], th[..., :6], th[..., 6:],
                                                                self.m_n)
        W = self.whitening(R, ks, theta)
        e = np.linalg.norm(np.einsum("kij,kj->ki", W, r0), axis=1) / np.sqrt(3.0)
        w = fx.cauchy_weight(e, p.mag_huber_k) if p.mag_kernel == "cauchy" else fx.huber_weight(e, p.mag_huber_k)
        w = np.where(self.gate(R, ks, theta), w, 1e-12)
        W = np.sqrt(w)[:, None, None] * W
        Jth = np.concatenate([Jt, Jc], axis=2)
        if self.n_knots == 1:
            keys = np.array([[X(int(k)), self.keys[0]] for k in ks], dtype=np.uint64).reshape(-1, 2)
            return fx.whitened_linear_factors(keys, [JX, Jth], r0, W, lin_values)
        kk = np.asarray(self.keys, dtype=np.uint64)
        j0 = self.j0[ks]
        keys = np.stack([np.array([X(int(k)) for k in ks], dtype=np.uint64), kk[j0], kk[j0 + 1]], axis=1)
        a = self.alpha[ks][:, None, None]
        return fx.whitened_linear_factors(keys, [JX, (1.0 - a) * Jth, a * Jth], r0, W, lin_values)

    def prior(self) -> gtsam.PriorFactorVector:
        sig = np.array([PRIOR_T] * 6 + [PRIOR_C_UT] * 3)
        mean = THETA_IDENTITY
        if self.soft_iron_prior is not None:  # T where the heading-free fit put it (_joint_solve)
            mean = np.concatenate([self.soft_iron_prior[0], THETA_IDENTITY[6:]])
            sig = np.array([self.soft_iron_prior[1]] * 6 + [PRIOR_C_UT] * 3)
        return gtsam.PriorFactorVector(self.keys[0], mean, gtsam.noiseModel.Diagonal.Sigmas(sig))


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


def lagged_design(prob) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`Problem.iron_design` with the field turned back by the gyro over the magnetometer's
    lag (:data:`LAG_S`; none further where the Problem turns a delay of its own, ``mag_delay_s``),
    for the calibration's fit only: at BROAD 36's ~230 °/s an unturned 15 ms lag moves the hard iron
    fitted at the truth's attitudes by 0.7 µT and S_xx by 0.01 (b_x 1.22 → 0.49 µT, S_xx 1.027 → 1.016)."""
    if prob.mag_delay_q is not None:
        return prob.iron_design()
    from ..magnetometer.supervisor import delay_rotation
    q = delay_rotation(prob.t, prob.gyr - prob.char.gyro_bias_rad_s, prob.dt, np.full(len(prob.t), LAG_S))
    return prob.iron_design(turn_q=q)


def fit_heading_free(iron: Iron, R: np.ndarray, ks: np.ndarray, G: np.ndarray, P: np.ndarray,
                     start: np.ndarray, walk_c_uT: float = FIT_WALK_C_UT, iterations: int = 12) -> np.ndarray:
    """The knots' θ (n_knots, 9) from keyframes ``ks`` at attitudes R whose heading is trusted only
    relative, within each knot's segment: the whole calibrated vector ``Rz(δ_j)·R_k·h_k(θ) − m_n``
    (all three rows with the norm and dip rows' σ) with one heading offset δ_j per segment as a
    nuisance; T (soft iron) one for the stay, c per knot (linear between knots as
    :meth:`Iron.theta_per_keyframe`) joined by a walk of ``walk_c_uT`` per segment; Cauchy
    re-weighted, alternating δ (closed form) and θ (linear). ``G``, ``P``: the keyframes' design
    (:func:`lagged_design`). Why: the joint solve's heading row is given up at speed (σ ∝ 1 s × |ω|),
    so its soft iron came from the norm and dip alone, 1-2 % off on BROAD 35/36 — at a 69° dip a
    1 % scale moves ~0.4 µT of the vertical field across a 16 µT horizontal one."""
    nk = iron.n_knots
    A = np.concatenate([np.einsum("kij,kjl->kil", R, G[ks]), -np.einsum("kij,kjl->kil", R, P[ks])], axis=2)
    j0, al = iron.j0[ks], iron.alpha[ks]
    seg = j0
    n_un = 6 + 3 * nk
    theta = np.asarray(start, float)
    delta = np.zeros(nk)
    mn = iron.m_n
    w = np.ones(len(ks))
    s_other = 1.0 / np.maximum(np.linalg.norm(iron.whitening(R, ks, theta)[:, 1, :], axis=1), 1e-12)
    prior = np.zeros(n_un)
    prior[:6] = 1.0 / PRIOR_T ** 2
    prior[6:9] = 1.0 / PRIOR_C_UT ** 2
    prior_mean = np.concatenate([THETA_IDENTITY[:6], np.tile(THETA_IDENTITY[6:], nk)])
    Hwalk = np.zeros((n_un, n_un))
    for j in range(nk - 1):
        a, b = 6 + 3 * j, 6 + 3 * (j + 1)
        wt = np.eye(3) / walk_c_uT ** 2
        Hwalk[a:a + 3, a:a + 3] += wt
        Hwalk[b:b + 3, b:b + 3] += wt
        Hwalk[a:a + 3, b:b + 3] -= wt
        Hwalk[b:b + 3, a:a + 3] -= wt
    x = prior_mean.copy()
    x[:6] = theta[:6]
    x[6:] = np.tile(theta[6:], nk)
    for _ in range(iterations):
        c, s = np.cos(delta[seg]), np.sin(delta[seg])
        Rz = np.zeros((len(ks), 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        Ad = Rz @ A
        M = np.zeros((len(ks), 3, n_un))
        M[:, :, :6] = Ad[:, :, :6]
        cols = 6 + 3 * j0[:, None] + np.arange(3)
        rows = np.arange(len(ks))[:, None]
        for i in range(3):  # the hard iron on the keyframe's two knots
            M[rows, i, cols] += (1.0 - al)[:, None] * Ad[:, i, 6:]
            if nk > 1:
                M[rows, i, cols + 3] += al[:, None] * Ad[:, i, 6:]
        sw = np.sqrt(w) / s_other
        Mw = M * sw[:, None, None]
        H = np.einsum("kia,kib->ab", Mw, Mw) + np.diag(prior) + Hwalk
        g = np.einsum("kia,ki->a", Mw, np.broadcast_to(mn, (len(ks), 3)) * sw[:, None]) + prior * prior_mean
        x = np.linalg.solve(H, g)
        th_k = np.concatenate([np.broadcast_to(x[:6], (len(ks), 6)),
                               (1.0 - al)[:, None] * x[6:].reshape(nk, 3)[j0]
                               + al[:, None] * x[6:].reshape(nk, 3)[np.minimum(j0 + 1, nk - 1)]], axis=1)
        h = np.einsum("kia,ka->ki", A, th_k)  # R_k·h_k before the offsets
        wh = w / s_other ** 2
        cross, dot = np.zeros(nk), np.zeros(nk)
        np.add.at(cross, seg, wh * (h[:, 0] * mn[1] - h[:, 1] * mn[0]))
        np.add.at(dot, seg, wh * (h[:, 0] * mn[0] + h[:, 1] * mn[1]))
        delta = np.arctan2(cross, np.maximum(dot, 1e-12))
        c, s = np.cos(delta[seg]), np.sin(delta[seg])
        r = np.stack([c * h[:, 0] - s * h[:, 1], s * h[:, 0] + c * h[:, 1], h[:, 2]], axis=1) - mn
        w = fx.cauchy_weight(np.linalg.norm(r, axis=1) / s_other / np.sqrt(3.0), 2.0)
    return np.concatenate([np.broadcast_to(x[:6], (nk, 6)), x[6:].reshape(nk, 3)], axis=1)


def fit_field_unknown(G: np.ndarray, P: np.ndarray, R: np.ndarray, m: np.ndarray, down: np.ndarray,
                      s_row: np.ndarray, soft: bool, iterations: int = 10):
    """θ with the Earth's field unknown — its norm ``F`` and its vertical (down) component ``v``
    estimated with it — from keyframes whose raw field is ``m`` (M, 3) at attitudes R (M, 3, 3),
    ``G``, ``P`` their design (:meth:`Problem.iron_design`): a sphere fit of the calibrated norm
    ``|h_k(θ)| = F`` (no reference needed) with the attitudes tying the directions through the
    vertical, ``down·R_k·h_k(θ) = v`` (the tilt only: gravity holds it; the heading, which the raw
    field bent, is not read). Gauss-Newton from the algebraic sphere fit ``|m|² = 2 m·b + d`` (T = I,
    c = b), Cauchy re-weighted; ``soft``: T estimated too, its mean scale held at 1 (trace(T) = 3 —
    the overall scale of S against F is not observed by the field alone), else T = I. ``s_row``: each
    keyframe's σ (µT) of both rows. Returns θ (9,), F, v, the covariance of (θ, F, v) (11, 11) scaled by
    the residuals' variance when above 1, and the rows' weights."""
    M = len(m)
    A0 = np.concatenate([2.0 * m, np.ones((M, 1))], axis=1)
    sol = np.linalg.lstsq(A0, np.einsum("ki,ki->k", m, m), rcond=None)[0]
    c0 = sol[:3]
    x = np.concatenate([THETA_IDENTITY[:6], c0, [np.sqrt(max(sol[3] + c0 @ c0, 1e-6)), 0.0]])
    J_h = np.concatenate([G, -P], axis=2)  # dh_k/dθ (M, 3, 9)
    J_v = np.einsum("kj,kjl->kl", np.einsum("i,kij->kj", down, R), J_h)  # d(down·R_k·h_k)/dθ (M, 9)
    x[10] = float(np.median(J_v @ x[:9]))
    prior_w = np.zeros(11)
    prior_w[:6] = 1.0 / (PRIOR_T if soft else 1e-5) ** 2
    prior_w[6:9] = 1.0 / PRIOR_C_UT ** 2
    prior_mean = np.concatenate([THETA_IDENTITY, [0.0, 0.0]])
    trace = np.zeros(11)
    trace[:3] = 1.0
    w = np.ones(M)
    for _ in range(iterations):
        h = np.einsum("kij,j->ki", J_h, x[:9])
        u = h / np.maximum(np.linalg.norm(h, axis=1), 1e-9)[:, None]
        rows = np.zeros((2 * M, 11))
        rows[:M, :9] = np.einsum("ki,kij->kj", u, J_h)
        rows[:M, 9] = -1.0
        rows[M:, :9] = J_v
        rows[M:, 10] = -1.0
        sw = np.tile(np.sqrt(w) / s_row, 2)
        Aw = rows * sw[:, None]
        H = Aw.T @ Aw + np.diag(prior_w) + 1e8 * np.outer(trace, trace)
        # (the rows are linear in x given u, their target 0: one least-squares solve a step)
        x = np.linalg.solve(H, prior_w * prior_mean + 1e8 * 3.0 * trace)
        r = (rows @ x).reshape(2, M) / s_row
        w = fx.cauchy_weight(np.hypot(r[0], r[1]) / np.sqrt(2.0), 2.0)
    h = np.einsum("kij,j->ki", J_h, x[:9])
    r = np.stack([np.linalg.norm(h, axis=1) - x[9], J_v @ x[:9] - x[10]]) * (np.sqrt(w) / s_row)
    cov = np.linalg.inv(H) * max(float(np.sum(r * r)) / max(2 * M - 11, 1), 1.0)
    return x[:9], float(x[9]), float(x[10]), cov, w


def _smoothed_regimes(raw, cal, field_uT, raw_norm_uT, rate_hz, dip_err_rad=None):
    """The batch graph's regime decision: the Viterbi's best path over the whole recording
    (offline; fgfusion.magnetometer.regimes), on the norms and, where given, the dips."""
    from ..magnetometer.regimes import regimes
    return regimes(raw, cal, field_uT, raw_norm_uT, rate_hz, decision="smoothed", dip_err_rad=dip_err_rad)


def _plain_track(prob, out: dict):
    from gtsam.symbol_shorthand import X

    from .builder import _bias_per_kf, _rot_matrices, imu_rate
    R = _rot_matrices(out["values"], [X(k) for k in range(prob.n_kf)])
    return imu_rate(prob, R, None, _bias_per_kf(out["values"], prob))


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
    from ..blas import single_thread_blas
    # one BLAS thread: the attitude fit's least squares factor a few thousand rows by ~20 columns
    # (an SVD per step), which OpenBLAS's threads made ~7x slower on the shared 2-core machine
    # (73 vs 10 ms; fgfusion/blas.py)
    with single_thread_blas():
        return _joint_solve(prob, plain, timings)


def _joint_solve(prob, plain: dict, timings: dict) -> dict:
    from gtsam.symbol_shorthand import X

    from ..magnetometer import estimators, model, regimes
    from .batch import _batch
    from .builder import _rot_matrices
    p = prob.p
    imu = prob.seq.imu
    measured = prob.mag_measured
    spread = regimes.moving_norm_spread_pct(imu, measured)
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
    # (one LM pass of at most 10 iterations: the fit estimates the heading's drift itself,
    # piecewise linear; the graph's further iterations crawl along its weakly held direction, the
    # vertical gyro bias — BROAD 36: heading up to 36 deg apart after 32 and 92 LM iterations, 59
    # after 12 — and changed no figure on 26/32/33/35/36 to 0.001 deg, at 1.5-3.5 s of the joint
    # path's cost)
    prob_imu = Problem(prob.seq, replace(p, use_mag=False, n_outer=1, lm_max_iterations=min(int(p.lm_max_iterations), 10)),
                       lookahead_s=prob.lookahead_s, char=prob.char, cache=prob.cache)  # (prepared once)
    q, _, _ = _plain_track(prob_imu, _batch(prob_imu, {}))
    pre = estimators.calibrate(prob.seq, attitude=OrientationTrack(prob.t, q, frame=prob.seq.nav_frame),
                               attitude_source="IMU-only factor graph", field_uT=p.mag_field_uT)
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
    # the slowly varying iron where a clean regime holds the heading (two regimes): with the iron
    # throughout, the calibrated field is the only heading reference and one θ keeps it (a loose
    # walk would trade the heading for the iron)
    # (T's walk in proportion to the magnet's field, |b| / |m_n| up to 1: what moves the sensor's
    # scales is the magnet's field; by default ~0 — the soft iron is the heading-free fit's, held by
    # SOFT_IRON_HOLD: a walk as loose as 0.04 per √s let each 5 s knot trade soft iron for heading)
    # (at least 1 % of it: a walk of zero would make the knots' information infinite)
    walk_t = p.mag_iron_walk_t * float(np.clip(np.linalg.norm(pre.hard_iron_uT) / np.linalg.norm(m_n), 0.01, 1.0))
    iron = Iron(prob, m_n, THETA_IDENTITY, np.zeros(K, bool), _smoothed_regimes, heading_from_iron=not two,
                segment_s=p.mag_iron_segment_s if two else None, walk=(walk_t, p.mag_iron_walk_c_uT))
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
        iron.decide(theta0, R)
        # the start and the soft iron: the whole calibrated vector with each knot's heading a
        # nuisance, at the plain attitudes with the lag turned back (fit_heading_free); the joint
        # solve keeps that S (SOFT_IRON_HOLD, the T walk ~0) and re-estimates the hard iron per knot
        kr = np.flatnonzero(prob.mag_aiding & iron.regime)
        if len(kr) >= MIN_IRON_KEYFRAMES:
            G_lag, P_lag = lagged_design(prob)
            knots0 = fit_heading_free(iron, R[kr], kr, G_lag, P_lag, theta0)
            iron.theta0 = knots0
            iron.soft_iron_prior = (knots0[0, :6].copy(), SOFT_IRON_HOLD)
    else:
        iron.regime[ka] = True
        iron.fixed_regime = True
    start = plain["values"]
    if not two:  # no clean heading: start from the graph on the field calibrated as found
        from .problem import Problem
        seq_c = model.apply_to_sequence(prob.seq, pre, only_if_pays=False, decision="smoothed")
        start = _batch(Problem(seq_c, prob.p, lookahead_s=prob.lookahead_s, cache=prob.cache), {})["values"]
    tj: dict = {}
    out = _batch(prob, tj, iron=iron, start=start)
    timings["iron_solve_s"] = tj.get("solve_s", 0.0)
    knots = iron.knots(out["values"])
    theta = iron.theta_per_keyframe(knots)
    ki = np.flatnonzero(prob.mag_aiding & iron.regime)
    # the knot the result reports (values and marginal σ): the one nearest the iron keyframes' middle
    if len(ki) and iron.n_knots > 1:
        iron.key = iron.keys[int(np.argmin(np.abs(iron.knot_t - np.median(prob.kf_t[ki] - prob.kf_t[0]))))]
    theta_rep = knots[iron.keys.index(iron.key)]
    mov = prob.kf_gyr_norm[ki] > np.radians(5.0)
    sel = ki[mov] if mov.sum() > 20 else ki
    raw_pct = regimes.norm_spread_pct(prob.kf_mag[sel]) if len(sel) else float("nan")
    cal_pct = regimes.norm_spread_pct(iron.calibrated(theta, sel)) if len(sel) else float("nan")
    b, S, _ = theta_to_calibration(theta_rep)
    est = {"theta": theta_rep.tolist(), "hard_iron_uT": b.tolist(), "soft_iron": S.tolist(),
           "field_nav_uT": m_n.tolist(), "iron_fraction": float(len(ki) / max(len(ka), 1)),
           "iron_keyframes": int(len(ki)), "norm_spread_raw_pct": raw_pct, "norm_spread_cal_pct": cal_pct,
           "start_hard_iron_uT": theta_to_calibration(theta0)[0].tolist()}
    if iron.n_knots > 1:  # the slowly varying calibration: each knot's time and hard iron
        est["segment_s"] = float(iron.knot_t[1])
        est["reported_knot_s"] = float(iron.knot_t[iron.keys.index(iron.key)])
        # (each knot's share of the iron keyframes: the keyframes either side of it, by their weights)
        share = np.zeros(iron.n_knots)
        np.add.at(share, iron.j0[ki], 1.0 - iron.alpha[ki])
        np.add.at(share, iron.j0[ki] + 1, iron.alpha[ki])
        est["knots"] = [{"t_s": float(tk), "hard_iron_uT": theta_to_calibration(th)[0].tolist(),
                         "iron_keyframes": float(w)} for tk, th, w in zip(iron.knot_t, knots, share)]
    # (two regimes: the share of the iron keyframes whose raw field the plain graph's gate let
    # through, at its attitudes — where it refused them all, it bridged the iron on the gyro)
    passed = float(np.mean(prob.mag_gate(R[ki], ki))) if two and len(ki) else None
    est["raw_gate_passed_fraction"] = passed
    pays = len(ki) >= MIN_IRON_KEYFRAMES and model.pays(raw_pct, cal_pct, gate_passed_fraction=passed)
    if p.mag_calibration == "auto" and not pays:
        if len(ki) >= MIN_IRON_KEYFRAMES and model.pays(raw_pct, cal_pct):
            why = (f"the plain graph's gate refused the raw field at {1.0 - passed:.1%} of the {len(ki)} iron "
                   f"keyframes (let through < {model.MIN_GATE_PASSED:.0%}): it bridged the iron on the gyro")
        else:
            why = (f"over the {len(ki)} iron keyframes the norm spread is {cal_pct:.2f} % calibrated against "
                   f"{raw_pct:.2f} % raw")
        info.update(est, reason=f"does not pay: {why}")
        return plain
    info.update(est, applied="estimated", reason="estimated with the attitudes (joint solve)")
    out["iron"] = info
    out["iron_model"] = iron
    out["info"] = {**out["info"], "plain_info": plain["info"]}
    return out


class OnlineIron:
    """The online modes' hard and soft iron (fg-isam2, fg-fixed-lag; ``online_mag_calibration``):
    a causal recursive calibration feeding the graph's heading factors, with its own disturbance
    decision — after the raw field's (:class:`~fgfusion.magnetometer.supervisor.MagSupervisor`).

    Where the raw field is not clean (its supervisor refuses it, or the regime below is the iron's),
    the keyframe joins the current *episode*: its row of the calibrated-field model
    ``X_k·(G_k·t − P_k·c) = m_n`` (the batch's, :meth:`Problem.iron_design`) at the orientation
    the solver holds for it when it arrives (tilt from gravity; heading from the gyro since the
    field was refused, then from the calibrated field: σ ``heading_sigma_rad`` across the
    horizontal field, the noise, floor and lag along it and vertically). Every ``refit_every``
    rows θ is fitted again on the episode's last ``max_rows`` rows (weighted least squares, Cauchy
    re-weighted, the batch variable's prior): hard and soft iron once both are observed (every
    σ below ``max_sigma_c_uT`` / ``max_sigma_t``), before that the hard iron alone (T held) once
    it is — a magnet's offset is observed after a few seconds of turning, its soft iron (~1 %)
    much later; either must be plausible and pay (the one rule,
    :func:`fgfusion.magnetometer.model.pays`, over the episode's keyframes) to be taken in use.

    With θ in use each keyframe's regime (iron on the board or not) is the forward pass of a
    two-state Viterbi on the raw and calibrated fields' norm and dip mismatch with the Earth's
    (:meth:`step`); the calibrated field ``T·m − c`` is used where the raw one is refused or the
    regime is the iron's, if a second supervisor — the same state machine, gated at
    ``cal_gate_norm`` / ``cal_gate_dip_rad``, on the calibrated field against ``m_n`` — accepts
    it; its heading σ adds the calibration's own misfit (:meth:`heading_sigma_extra`: what the
    model does not explain in the heading-free part of the field is taken to be as large across
    it; a taped magnet shifts on the board: BROAD 33 calibrated with the truth's attitudes on
    45-60 s and held fixed scores 1.37°, on 45-95 s 2.11°). Each keyframe is decided from the
    keyframes up to it (θ fitted before it arrives): causal.

    An episode ends when the raw field has been clean for ``episode_gap_s``; the next refusal
    starts a new one (its rows only), the last θ staying in use until the new one is.

    Why not θ as a variable of the incremental graph: its factors would be linearised at the θ
    known when they join (far from the truth at an onset: the hard iron is unknown then) and
    iSAM2 does not re-linearise linearised factors; the recursive fit re-fits on its rows (a
    bounded cost: ``max_rows``) and leaves the solver's update as it is."""

    def __init__(self, prob, m_n: np.ndarray, supervisor_cls, refit_every: int = 10,
                 min_keyframes: int = MIN_IRON_KEYFRAMES, heading_sigma_rad: float = np.radians(3.0),
                 max_sigma_c_uT: float = 1.0, max_sigma_t: float = 0.02, episode_gap_s: float = 30.0,
                 switch_s: float = 0.5, cal_gate_norm: float | None = 0.04,
                 cal_gate_dip_rad: float | None = np.radians(4.0), max_rows: int = 3000,
                 error_angle_rad: float = np.radians(20.0), error_max_s: float = 10.0):
        self.prob = prob
        self._design = None  # Problem.iron_design, made at the first refusal (a clean recording needs none)
        self.up = prob.up
        self._set_earth_field(m_n)
        self.sup_cls = supervisor_cls
        self.refit_every, self.min_kf = int(refit_every), int(min_keyframes)
        self.heading_sigma = float(heading_sigma_rad)
        self.max_sc, self.max_st = float(max_sigma_c_uT), float(max_sigma_t)
        self.gap = float(episode_gap_s)
        self.switch_s = float(switch_s)
        self.max_rows = int(max_rows)
        self.error_angle, self.error_max_s = float(error_angle_rad), float(error_max_s)
        ka = np.flatnonzero(prob.mag_aiding)
        self.dt_aid = float(np.median(np.diff(prob.kf_t[ka]))) if len(ka) > 1 else 0.1
        self.acc = (0.0, MISMATCH_CLIP * self.switch_s / max(self.dt_aid, 1e-9))  # starts in the raw regime
        self.rows: list[np.ndarray] = []   # the episode's (3, 9) rows R·[G, −P], whitened
        self.ys: list[np.ndarray] = []     # and their whitened m_n
        self.ks: list[int] = []
        self.Rs: list[np.ndarray] = []     # and the orientations they were made at
        self.theta = None                  # in use (None: none yet)
        self.kind = None                   # the θ in use: "hard and soft" | "hard"
        self.misfit_uT = 0.0               # the θ in use: its field's RMS departure from m_n (norm, dip)
        self.cal_gate = (cal_gate_norm, cal_gate_dip_rad)
        self.cal_sup = None                # the calibrated field's supervisor (from the first θ in use)
        self.t_clean = -np.inf             # since when the raw field is clean
        self.in_episode = False
        self.episodes: list[float] = []    # the episodes' start times
        self.history: list[dict] = []      # each θ taken in use: t, b, S, keyframes
        self.n_used = 0
        # the calibration with the Earth's field unknown (an iron on the board from the start: _fit_from_start)
        self.start_ks: list[int] = []      # its rows: the keyframes that turn
        self.start_Rs: list[np.ndarray] = []
        self.rest_ks: list[int] = []       # the rest window's keyframes, at their attitudes
        self.rest_Rs: list[np.ndarray] = []
        self.from_start = False            # an iron on the board from the start is in use: the raw field never is
        self.turn = 0.0                    # the graph's heading frame less the nav frame's (rad; heading_turn)
        self.start_fit: dict | None = None  # its last attempt (diagnostics)
        self.n_start_rows = 0
        self.next_start_fit = 0
        self.n_refused = 0                 # fits tried that did not pay (either calibration)

    def _set_earth_field(self, m_n: np.ndarray) -> None:
        """The Earth's field (nav frame) the calibrated field is held to, and what derives from it."""
        up = self.up
        self.m_n = np.asarray(m_n, float)
        self.F = float(np.linalg.norm(self.m_n))
        self.H_n = float(np.linalg.norm(np.cross(up, self.m_n)))
        self.dip_n = float(np.arcsin(np.clip(self.m_n @ (-up) / self.F, -1, 1)))
        h = self.m_n - (self.m_n @ up) * up  # its horizontal part
        self.e_par = h / max(np.linalg.norm(h), 1e-12)
        self.e_perp = np.cross(up, self.e_par)

    @property
    def raw_usable(self) -> bool:
        """Whether the raw field may still be used where its supervisor accepts it: not once an iron on
        the board from the start is known (it is in every raw sample, the rest's reference too)."""
        return not self.from_start

    def heading_turned(self, R: np.ndarray, h: np.ndarray) -> np.ndarray:
        """The body field ``h`` turned so that, at orientation R, its heading is ``turn`` less than
        ``h``'s: ``Rᵀ·Rz(−turn)·R·h`` — the heading factors then hold the graph's frame where it was
        when the calibration was found (its Earth field at ψ_ref + turn) instead of turning the
        whole history by ``turn`` (a jump that the heading kernel refuses and the past factors
        resist); the records are turned back to the nav frame (:func:`to_nav_frame`)."""
        return R.T @ (rot.z_rotation_matrix(-self.turn) @ (R @ h))

    def use_problem(self, prob) -> None:
        """Read the keyframes from ``prob`` from now on (live: the recording so far, grown; its
        keyframes before the same)."""
        self.prob, self._design = prob, None

    @property
    def G(self) -> np.ndarray:
        if self._design is None:
            self._design = self.prob.iron_design()
        return self._design[0]

    @property
    def P(self) -> np.ndarray:
        if self._design is None:
            self._design = self.prob.iron_design()
        return self._design[1]

    def _whiten(self, k: int) -> np.ndarray:
        """The row's square-root information: across the horizontal field the heading's σ (the
        orientation's heading is the gyro's since the raw field was refused), along it and
        vertically (norm and dip: heading-free) the noise, the floor and the lag at the gyro's rate."""
        prob = self.prob
        var = float(np.mean(prob.mag_var)) / max(float(prob.kf_mag_count[k]), 1.0)
        w = float(prob.kf_gyr_norm[k])
        s_other = np.sqrt(var + (self.F * prob.p.mag_floor_rad) ** 2) + self.F * LAG_S * w
        s_perp = np.hypot(s_other, self.H_n * self.heading_sigma)
        return np.stack([self.e_perp / s_perp, self.e_par / s_other, self.up / s_other])

    def bias_walk(self) -> float | None:
        """The gyro bias's walk density (rad/s/√s) for the bias key that starts now: while an episode
        is on (the raw field refused, or clean for less than ``episode_gap_s``) :data:`EPISODE_BIAS_WALK`
        (or the problem's, if slower), else None (the problem's). In an episode the heading factors
        read the calibrated field, whose error is the model's at each orientation, and the raw field
        after a magnet goes, in the same fast motion (BROAD's field lags the gyro by ~13 ms: −1…−2°
        at the truth on 32): a bias that walks to follow them is a filter's heading drift it cannot
        take back (BROAD 32: +2.4° through 60-120 s). Decided from the keyframes so far (causal)."""
        if EPISODE_BIAS_WALK is None or not self.in_episode:
            return None
        return min(float(EPISODE_BIAS_WALK), float(self.prob.bias_walk))

    def gravity_sigma_scale(self) -> float:
        """The gravity factors' σ scale for the keyframes whose factors join now: while an episode is on
        (:meth:`bias_walk`'s decision, from the keyframes so far) and the gravity window is trailing
        (iSAM2, no look-ahead: the window's velocity change over the 2 s before t_k is one-sided),
        :data:`EPISODE_GRAVITY_SIGMA_SCALE`, else 1. The episode's slower bias walk holds the gyro
        bias, so the gyro carries the tilt through the fast motion, and the trailing window's
        velocity change (at BROAD's ~200 °/s hand-held motion) pulls it more than the gyro drifts:
        fg-isam2 on BROAD's magnet trials 32/33/35/36 1.157 / 1.042 / 0.945 / 1.204 → 0.890 / 0.936 /
        0.871 / 1.233°, their inclination the larger part of the gap to fg-fixed-lag (0.71-0.88°
        against 0.55-0.63°), whose window is centred (within its look-ahead: unchanged)."""
        if not self.in_episode or float(self.prob.lookahead_s or 0.0) > 0.0:
            return 1.0
        return float(EPISODE_GRAVITY_SIGMA_SCALE)

    def heading_sigma_extra(self, gyr_norm: float | None = None) -> float:
        """The calibrated field's own heading error (rad): the misfit of the θ in use — the RMS
        departure (µT) of its calibrated field from the Earth's in norm and dip over the episode's
        rows, at the orientations they were made at (the heading-free part of the field, the
        part the orientation does not hide) — taken as large across the horizontal field, over
        it. A magnet that shifts on the board, or a model short of the truth, shows there.
        BROAD 32/33/35/36: 3.9 / 3.6 / 1.3 / 1.0 µT at the end of the episode; fg-isam2
        1.738 / 1.445 / 0.912 / 1.814° with the fixed 2 % of the hard iron this replaced, 1.428 /
        1.181 / 0.917 / 1.835° with the misfit (the clean trials unchanged).

        That error is the model's at the field's direction in the body, so keyframes that see one
        orientation repeat it (the raw clean field's noise, by contrast, is new each sample): with
        the keyframe's gyro rate ``gyr_norm`` (rad/s) the σ is of one keyframe among the ``n``
        consecutive aiding keyframes (every ``dt_aid`` s) that turn by less than
        ``error_angle_rad``, ``n = error_angle / (|ω|·dt_aid)`` within [1, ``error_max_s`` /
        ``dt_aid``], i.e. the misfit's σ times √n — so a slow phase or a rest in the iron regime
        holds the heading as one orientation does, not as n independent ones (BROAD 36 at 89 s:
        a pause whose calibrated field was 2° off at the truth's attitude turned the heading by
        3° within a second; on main 76ab280 fg-isam2 32/33/35/36 1.399 / 1.196 / 0.972 / 1.332 →
        1.369 / 1.138 / 0.986 / 1.201°, fg-fixed-lag 0.840 / 0.955 / 0.805 / 1.175 → 0.907 /
        0.967 / 0.782 / 1.067°; the angle chosen on them with both modes, means fg-isam2 /
        fg-fixed-lag: 15° 1.182 / 0.921, 20° 1.174 / 0.931, 30° 1.168 / 0.947; at most 10 s: 20 s
        the same). None: the σ per orientation (the result's ``heading_sigma_deg``)."""
        s = float(self.misfit_uT / max(self.H_n, 1e-9))
        if gyr_norm is None:
            return s
        n = max(min(self.error_angle / max(float(gyr_norm) * self.dt_aid, 1e-12), self.error_max_s / self.dt_aid), 1.0)
        return s * float(np.sqrt(n))

    def _misfit(self, theta: np.ndarray, ks: np.ndarray) -> float:
        """The RMS departure (µT) of θ's calibrated field on the episode's rows from m_n: norm and
        ``F·Δdip`` (the departure :meth:`MagSupervisor.heading_sigma` measures for the raw field)."""
        h = np.einsum("kij,kj->ki", np.array(self.Rs), self.calibrated_all(theta, ks))
        n = np.linalg.norm(h, axis=1)
        dip = np.arcsin(np.clip(h @ (-self.up) / np.maximum(n, 1e-12), -1, 1))
        return float(np.sqrt(np.mean((n - self.F) ** 2 + (self.F * (dip - self.dip_n)) ** 2)))

    def calibrated(self, theta: np.ndarray, k: int) -> np.ndarray:
        return self.G[k] @ theta[:6] - self.P[k] @ theta[6:]

    def calibrated_all(self, theta: np.ndarray, ks: np.ndarray) -> np.ndarray:
        return self.G[ks] @ theta[:6] - self.P[ks] @ theta[6:]

    def _solve(self, A, y, prior_t: float, t_prior: np.ndarray):
        """θ by weighted least squares with the prior (T's entries σ ``prior_t`` about ``t_prior``),
        Cauchy re-weighted; with its covariance (scaled by the residuals' variance when above 1)."""
        prior_w = 1.0 / np.array([prior_t] * 6 + [PRIOR_C_UT] * 3) ** 2
        mean = np.concatenate([t_prior, np.zeros(3)])
        w = np.ones(len(y))
        for _ in range(5):
            Aw = A * w[:, None]
            H = Aw.T @ A + np.diag(prior_w)
            theta = np.linalg.solve(H, Aw.T @ y + prior_w * mean)
            e_n = np.linalg.norm((A @ theta - y).reshape(-1, 3), axis=1) / np.sqrt(3.0)
            w = np.repeat(fx.cauchy_weight(e_n, 2.0), 3)
        r = (A @ theta - y) * np.sqrt(w)
        cov = np.linalg.inv(H) * max(float(r @ r) / max(len(y) - 9, 1), 1.0)
        return theta, cov

    def _fit(self) -> None:
        """θ on the episode's rows: hard and soft iron where both are observed, else the hard iron
        alone (T held where it is: the identity, or the soft iron found before) — a magnet's
        offset is observed after a few seconds of turning, its soft iron (~1 %) much later."""
        from ..magnetometer import model, regimes
        A = np.concatenate(self.rows)          # (3n, 9)
        y = np.concatenate(self.ys)
        ks = np.array(self.ks)
        raw_pct = regimes.norm_spread_pct(self.prob.kf_mag[ks])
        t_held = THETA_IDENTITY[:6] if self.theta is None else self.theta[:6]
        for kind, prior_t, t_prior in (("hard and soft", PRIOR_T, THETA_IDENTITY[:6]), ("hard", 1e-5, t_held)):
            if kind == "hard" and self.kind == "hard and soft":
                return  # (never back from a full calibration to an offset alone)
            theta, cov = self._solve(A, y, prior_t, t_prior)
            b, S, cov_bs = theta_to_calibration(theta, cov)
            sig = np.sqrt(np.maximum(np.diag(cov_bs), 0.0))
            cal_pct = regimes.norm_spread_pct(self.calibrated_all(theta, ks))
            ev = np.linalg.eigvalsh(S)
            ok = (sig[:3].max() <= self.max_sc and (kind == "hard" or sig[3:].max() <= self.max_st)
                  and 0.5 < ev.min() and ev.max() < 2.0 and model.pays(raw_pct, cal_pct))
            self.last_fit = dict(kind=kind, sig_c=float(sig[:3].max()), sig_t=float(sig[3:].max()),
                                 ev=ev.round(3).tolist(), raw_pct=raw_pct, cal_pct=cal_pct, b=b.round(2).tolist())
            if ok:
                self.theta, self.kind = theta, kind
                self.misfit_uT = self._misfit(theta, ks)
                self.history.append({"t_s": float(self.prob.kf_t[ks[-1]] - self.prob.kf_t[0]), "kind": kind,
                                     "episode": len(self.episodes), "keyframes": int(len(ks)),
                                     "hard_iron_uT": b.tolist(), "soft_iron": S.tolist(), "sigma": sig.tolist(),
                                     "norm_spread_raw_pct": raw_pct, "norm_spread_cal_pct": cal_pct,
                                     "misfit_uT": self.misfit_uT})
                return
        self.n_refused += 1

    def _norm_dip(self, hn: np.ndarray) -> tuple[float, float]:
        n = float(np.linalg.norm(hn))
        return n, float(np.arcsin(np.clip(hn @ (-self.up) / max(n, 1e-12), -1, 1)))

    def _mismatch(self, n: float, dip: float) -> float:
        """A field's (norm n, dip) mismatch with the Earth's: the regime decisions' one cost
        (:func:`fgfusion.magnetometer.regimes.field_mismatch`, as the offline regimes)."""
        return float(field_mismatch(n, self.F, dip - self.dip_n))

    def step(self, k: int, R: np.ndarray, raw_ok: bool, t: float, gyr_norm: float):
        """Keyframe k (in time order) at the solver's orientation R, its raw field accepted or not:
        the calibrated field to use for it (body frame), or None (the raw field's decision stands).

        The regime (iron on the board or not) is the forward pass of a two-state Viterbi on the raw
        and the calibrated field's mismatch with the Earth's (each keyframe's state as known when it
        arrives; a switch costs ``switch_s`` of full mismatch): in the iron regime the calibrated
        field is used where its supervisor accepts it, even where the raw one's accepts the raw
        field (a weak magnet's field passes the raw gate at some orientations)."""
        self._start_row(k, R, t, gyr_norm)
        if self.from_start:  # the iron throughout: the calibrated field where its supervisor accepts it
            h = self.calibrated(self.theta, k)
            n, dip = self._norm_dip(R @ h)
            if self.cal_sup is None:
                self.cal_sup = self._cal_supervisor()
            ok = self.cal_sup.step(t, n, dip, gyr_norm)
            if not ok:
                return None
            self.n_used += 1
            return self.heading_turned(R, h)
        iron = False
        h = None
        if self.theta is not None:
            h = self.calibrated(self.theta, k)
            n, dip = self._norm_dip(R @ h)
            c_cal = self._mismatch(n, dip)
            c_raw = self._mismatch(*self._norm_dip(R @ self.prob.kf_mag[k]))
            pen = MISMATCH_CLIP * self.switch_s / max(self.dt_aid, 1e-9)
            a0, a1 = self.acc
            self.acc = (min(a0, a1 + pen) + c_raw, min(a1, a0 + pen) + c_cal)
            m = min(self.acc)
            self.acc = (self.acc[0] - m, self.acc[1] - m)  # (only the difference matters)
            iron = self.acc[1] < self.acc[0]
            if self.cal_sup is None:
                self.cal_sup = self._cal_supervisor()
            cal_ok = self.cal_sup.step(t, n, dip, gyr_norm)
        clean = raw_ok and not iron
        if clean:
            if not np.isfinite(self.t_clean):
                self.t_clean = t
            if self.in_episode and t - self.t_clean >= self.gap:
                self.in_episode = False
        else:
            self.t_clean = -np.inf
            if not self.in_episode:  # a new episode: its own rows
                self.in_episode = True
                self.episodes.append(float(t - self.prob.kf_t[0]))
                self.rows, self.ys, self.ks, self.Rs = [], [], [], []
        out = None
        if h is not None and cal_ok and (iron or not raw_ok):
            out = h
            self.n_used += 1
        if not clean:
            W = self._whiten(k)
            A = np.concatenate([R @ self.G[k], -(R @ self.P[k])], axis=1)
            self.rows.append(W @ A)
            self.ys.append(W @ self.m_n)
            self.ks.append(int(k))
            self.Rs.append(R)
            if len(self.ks) > self.max_rows:
                del self.rows[0], self.ys[0], self.ks[0], self.Rs[0]
            if len(self.ks) >= self.min_kf and len(self.ks) % self.refit_every == 0:
                self._fit()
        return out

    def _cal_supervisor(self):
        """The calibrated field's supervisor: the raw one's state machine, gated at ``cal_gate_*``,
        against the Earth's field in use."""
        from dataclasses import replace
        gn, gd = self.cal_gate
        pp = replace(self.prob.p, **({} if gn is None else {"mag_gate_norm": gn}),
                     **({} if gd is None else {"mag_gate_dip_rad": gd}))
        return self.sup_cls(pp, self.F, self.dip_n)

    def _start_row(self, k: int, R: np.ndarray, t: float, gyr_norm: float) -> None:
        """Keyframe k for the calibration with the Earth's field unknown: a rest-window keyframe is
        kept for its check, a turning one (faster than :data:`START_MIN_RATE_RAD_S`) is a row; every
        ``refit_every`` rows the fit (:meth:`_fit_from_start`) — while no calibration is in use (a
        clean rest's episodes are the Earth-referenced fit's), and, once it is, to refine it."""
        if t - float(self.prob.kf_t[0]) <= float(self.prob.char.window_s):
            self.rest_ks.append(int(k))
            self.rest_Rs.append(R)
        if gyr_norm < START_MIN_RATE_RAD_S or (self.theta is not None and not self.from_start):
            return
        self.start_ks.append(int(k))
        self.start_Rs.append(R)
        self.n_start_rows += 1
        if len(self.start_ks) > self.max_rows:
            del self.start_ks[0], self.start_Rs[0]
        # (every refit_every rows, or once there are 10 % more: on a long recording whose field is worth
        # trying but never calibrates, BROAD 28's 1842 rows, 77 fits every 10 rows cost 1.0 s of its 2.0 s)
        if len(self.start_ks) >= self.min_kf and self.n_start_rows >= self.next_start_fit:
            self.next_start_fit = max(self.n_start_rows + self.refit_every, int(1.1 * self.n_start_rows))
            self._fit_from_start(float(t))

    def _fit_from_start(self, t: float) -> None:
        """The calibration with the Earth's field unknown (:func:`fit_field_unknown` on the turning
        keyframes so far), taken in use — the iron throughout from then on — where the field is
        worth calibrating and the calibration pays (the batch's rules,
        :func:`fgfusion.magnetometer.model.worth_trying` and ``pays``, over its rows), is plausible
        and observed (σ below ``max_sigma_*``), and explains the rest window's field at least as well
        as the raw field does, and is an Earth field over its rows (:data:`START_MATCH`: the iron was on the board then too). At the
        first, the graph's heading frame is found: the calibrated field's heading at the solver's
        attitudes over the last 3 s less ψ_ref (``turn``)."""
        from ..magnetometer import model, regimes
        prob = self.prob
        ks = np.array(self.start_ks)
        R = np.array(self.start_Rs)
        m = prob.kf_mag[ks]
        raw_pct = regimes.norm_spread_pct(m)
        if not model.worth_trying(raw_pct):
            self.start_fit = {"t_s": t - float(prob.kf_t[0]), "raw_pct": raw_pct, "reason": "not worth trying"}
            return
        var = float(np.mean(prob.mag_var)) / np.maximum(prob.kf_mag_count[ks], 1.0)
        F0 = float(np.median(np.linalg.norm(m, axis=1)))
        s_row = np.sqrt(var + (F0 * prob.p.mag_floor_rad) ** 2) + F0 * LAG_S * prob.kf_gyr_norm[ks]
        down = -self.up
        kr = np.array(self.rest_ks, int)
        Rr = np.array(self.rest_Rs).reshape(-1, 3, 3)
        for kind, soft in (("hard and soft", True), ("hard", False)):
            if kind == "hard" and self.kind == "hard and soft":
                return  # (never back from a full calibration to an offset alone)
            theta, F, v, cov, w = fit_field_unknown(self.G[ks], self.P[ks], R, m, down, s_row, soft)
            b, S, cov_bs = theta_to_calibration(theta, cov[:9, :9])
            sig = np.sqrt(np.maximum(np.diag(cov_bs), 0.0))
            h = self.calibrated_all(theta, ks)
            cal_pct = regimes.norm_spread_pct(h)
            ev = np.linalg.eigvalsh(S)
            dip = float(np.arcsin(np.clip(v / max(F, 1e-9), -1.0, 1.0)))
            c_rows = _mean_mismatch(R, h, F, dip, down, w)
            c_cal = _mean_mismatch(Rr, self.calibrated_all(theta, kr), F, dip, down) if len(kr) else 0.0
            c_raw = _mean_mismatch(Rr, prob.kf_mag[kr], F, dip, down) if len(kr) else 0.0
            ok = (sig[:3].max() <= START_MAX_SIGMA_C_UT and (kind == "hard" or sig[3:].max() <= self.max_st)
                  and 0.5 < ev.min() and ev.max() < 2.0 and model.pays(raw_pct, cal_pct)
                  and (self.from_start or (c_rows <= START_MATCH and c_cal <= START_MATCH and c_cal <= c_raw)))
            self.start_fit = dict(t_s=t - float(prob.kf_t[0]), kind=kind, sig_c=float(sig[:3].max()),
                                  sig_t=float(sig[3:].max()), ev=ev.round(3).tolist(), raw_pct=raw_pct,
                                  cal_pct=cal_pct, b=b.round(2).tolist(), field_uT=F, dip_deg=float(np.degrees(dip)),
                                  mismatch_rows=c_rows, rest_mismatch_cal=c_cal, rest_mismatch_raw=c_raw, ok=bool(ok))
            if not ok:
                continue
            horiz = np.array([np.cos(prob.psi_ref), np.sin(prob.psi_ref), 0.0])
            first = not self.from_start
            self.theta, self.kind = theta, kind
            self._set_earth_field(F * (np.cos(dip) * horiz + np.sin(dip) * down))
            hn, n, d = _nav_norm_dip(R, h, down)
            self.misfit_uT = float(np.sqrt(np.average((n - F) ** 2 + (F * (d - dip)) ** 2, weights=w)))
            if first:
                self.from_start, self.in_episode, self.cal_sup = True, False, None
                recent = prob.kf_t[ks] >= prob.kf_t[ks[-1]] - 3.0
                a = np.arctan2(hn[recent, 1], hn[recent, 0]) - prob.psi_ref
                self.turn = float(np.arctan2(np.sum(w[recent] * np.sin(a)), np.sum(w[recent] * np.cos(a))))
            self.history.append({"t_s": t - float(prob.kf_t[0]), "kind": kind, "from_start": True,
                                 "keyframes": int(len(ks)), "hard_iron_uT": b.tolist(), "soft_iron": S.tolist(),
                                 "sigma": sig.tolist(), "norm_spread_raw_pct": raw_pct, "norm_spread_cal_pct": cal_pct,
                                 "misfit_uT": self.misfit_uT, "field_uT": F, "dip_deg": float(np.degrees(dip))})
            return
        self.n_refused += 1

    def state(self) -> dict:
        """As known now: whether a calibration is in use (``paid``) and how many fits have been tried
        that did not pay (``refused``: the calibration has had its rows and could not pay yet)."""
        return {"paid": bool(self.history), "refused": int(self.n_refused)}

    def summary(self) -> dict:
        """What was estimated and used (the result's ``mag_calibration``)."""
        if not self.history:
            return {"applied": "none", "reason": "online: no disturbance episode gave a calibration that pays",
                    "episodes": len(self.episodes)}
        last = self.history[-1]
        return {"applied": "estimated online", "kind": last["kind"],
                "hard_iron_uT": last["hard_iron_uT"], "soft_iron": last["soft_iron"],
                "sigma": last["sigma"], "in_use_from_s": self.history[0]["t_s"], "keyframes_used": int(self.n_used),
                "episodes": len(self.episodes), "refits": len(self.history),
                "norm_spread_raw_pct": last["norm_spread_raw_pct"], "norm_spread_cal_pct": last["norm_spread_cal_pct"],
                "misfit_uT": last["misfit_uT"], "heading_sigma_deg": float(np.degrees(self.heading_sigma_extra())),
                **({"from_start": True, "field_uT": last["field_uT"], "dip_deg": last["dip_deg"],
                    "heading_turn_deg": float(np.degrees(self.turn))} if self.from_start else {})}


def _mean_mismatch(R: np.ndarray, field: np.ndarray, F: float, dip: float, down: np.ndarray,
                   weights: np.ndarray | None = None) -> float:
    """The mean (``weights``: weighted) mismatch (:func:`~fgfusion.magnetometer.regimes.field_mismatch`)
    of body fields (M, 3) at attitudes R (M, 3, 3) with an Earth field of norm F and dip ``dip`` (rad)."""
    _, n, d = _nav_norm_dip(R, field, down)
    return float(np.average(field_mismatch(n, F, d - dip), weights=weights))


def _nav_norm_dip(R: np.ndarray, field: np.ndarray, down: np.ndarray):
    """Body fields (M, 3) at attitudes R (M, 3, 3) in the nav frame: the fields (M, 3), their norms
    and their dips (rad, positive along ``down``)."""
    hn = np.einsum("kij,kj->ki", R, field)
    n = np.linalg.norm(hn, axis=1)
    return hn, n, np.arcsin(np.clip(hn @ down / np.maximum(n, 1e-12), -1, 1))


def to_nav_frame(R: np.ndarray, turn: np.ndarray) -> np.ndarray:
    """Orientations R (K, 3, 3) in the graph's heading frame, each turned by its ``turn`` (K,) (rad,
    :attr:`OnlineIron.turn` when it was recorded) into the nav frame: ``Rz(−turn)·R``. R itself
    where every turn is zero."""
    turn = np.asarray(turn, float)
    sel = np.flatnonzero(turn)
    if not len(sel):
        return R
    out = np.array(R, copy=True)
    out[sel] = rot.z_rotation_matrix(-turn[sel]) @ R[sel]
    return out


def online_iron(prob, sup) -> OnlineIron | None:
    """The online calibration for an online solve whose raw field is supervised by ``sup``: the
    Earth's field from the supervisor's reference (the rest window's norm and dip) at the
    declination's heading."""
    if sup is None or not prob.use_mag:
        return None
    horiz = np.array([np.cos(prob.psi_ref), np.sin(prob.psi_ref), 0.0])
    m_n = sup.ref_n * (np.cos(sup.ref_d) * horiz + np.sin(sup.ref_d) * (-prob.up))
    return OnlineIron(prob, m_n, type(sup))
