"""The online calibration with the Earth's field unknown (an iron on the board from the start:
in every raw sample, the rest's reference too): :func:`fit_field_unknown`, a sphere fit of the
calibrated norm on the keyframes that turn with the solver's tilt tying the vertical, and
:class:`FromStartFit`, the part of :class:`~fgfusion.graph.iron_online.OnlineIron` that collects
its rows and takes it in use (the batch's θ, :mod:`.iron_joint`).
"""

from __future__ import annotations

import numpy as np

from ..magnetometer.regimes import field_mismatch
from . import factors as fx
from .iron_joint import LAG_S, PRIOR_C_UT, PRIOR_T, THETA_IDENTITY, theta_to_calibration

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


class FromStartFit:
    """:class:`~fgfusion.graph.iron_online.OnlineIron`'s calibration with the Earth's field unknown
    (its rows, the fit, taking it in use): the online calibration's state is OnlineIron's."""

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
