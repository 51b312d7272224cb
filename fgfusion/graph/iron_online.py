"""The online modes' hard and soft iron (fg-isam2, fg-fixed-lag; ``online_mag_calibration``):
:class:`OnlineIron`, a causal recursive calibration beside the incremental graph — its
disturbance *episodes* (a fit on the rows where the raw field is refused, against the Earth's
field of the rest), the regime decision, the calibrated field's supervisor — on the batch's θ
(:mod:`.iron_joint`); an iron on the board from the start is :mod:`.iron_from_start`'s fit
(the Earth's field unknown). The records in the nav frame: :func:`to_nav_frame`.
"""

from __future__ import annotations

import numpy as np

from .. import rotations as rot
from ..magnetometer.regimes import MISMATCH_CLIP, field_mismatch
from . import factors as fx
from .iron_from_start import FromStartFit
from .iron_joint import LAG_S, MIN_IRON_KEYFRAMES, PRIOR_C_UT, PRIOR_T, THETA_IDENTITY, theta_to_calibration

# the online modes' gyro bias walk during a disturbance episode (rad/s/√s; OnlineIron.bias_walk): BROAD
# 32/33/35/36 fg-isam2 1.369/1.138/0.982/1.201 -> 1.157/1.042/0.945/1.204 (docs/magnetometer.md)
EPISODE_BIAS_WALK: float | None = np.radians(3e-3)
# and the gravity factors' σ times this during an episode, where the gravity window is trailing (iSAM2: no
# look-ahead; OnlineIron.gravity_sigma_scale). BROAD, fg-isam2, over 1 / 1.3 / 1.6 / 2.0 / 3.0 on the magnet trials:
# 32 (dev) 1.157 / 0.968 / 0.890 / 0.848 / 0.824, held out 33 1.042 / 0.962 / 0.936 / 0.927 / 0.923, 35 0.945 /
# 0.883 / 0.871 / 0.869 / 0.900, 36 1.204 / 1.205 / 1.233 / 1.266 / 1.359 (docs/magnetometer.md)
EPISODE_GRAVITY_SIGMA_SCALE = 1.6


class OnlineIron(FromStartFit):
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
