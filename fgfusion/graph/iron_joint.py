"""The batch joint calibration: hard and soft iron as variables of the batch graph, estimated with
the attitudes and the gyro bias in one nonlinear solve (``mag_calibration``, fg-batch); the online
modes' causal recursive calibration is :mod:`.iron_online` (its episodes) and
:mod:`.iron_from_start` (an iron on the board from the start, the Earth's field unknown), on the
same θ, defined here.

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
    ks = prob.rest_mag_keyframes()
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
                       lookahead_s=prob.lookahead_s, char=prob.char, cache=prob.cache, mode=prob.mode)  # (prepared once)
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
        # the plain gate's share over the start regime's iron keyframes (the one rule's, model.pays):
        # below MIN_GATE_PASSED the calibration cannot pay whatever the joint solve finds — the plain
        # graph bridged the iron on the gyro — so the solve is skipped (BROAD 32/33: the plain result)
        k0 = np.flatnonzero(prob.mag_aiding & iron.regime)
        passed0 = float(np.mean(prob.mag_gate(R[k0], k0))) if len(k0) else 1.0
        if p.mag_calibration == "auto" and len(k0) >= MIN_IRON_KEYFRAMES and passed0 < model.MIN_GATE_PASSED:
            info.update(field_nav_uT=m_n.tolist(), iron_fraction=float(len(k0) / max(len(ka), 1)),
                        iron_keyframes=int(len(k0)), start_hard_iron_uT=theta_to_calibration(theta0)[0].tolist(),
                        raw_gate_passed_fraction=passed0, joint_solve="skipped",
                        reason=(f"does not pay: the plain graph's gate refused the raw field at {1.0 - passed0:.1%} of "
                                f"the {len(k0)} iron keyframes (let through {passed0:.1%}, at least "
                                f"{model.MIN_GATE_PASSED:.0%} needed): it bridged the iron on the gyro (the start "
                                "regime's keyframes; the joint solve skipped)"))
            return plain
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
