"""Per-sequence preprocessing shared by every solver of the attitude graph (:class:`Problem`).

Keyframes placed by time (``keyframe_rate_hz``, the sample nearest each grid time) or every
``keyframe_every`` IMU samples; the gyro rotations within each keyframe interval (``interval_q``);
the accelerometer and magnetometer moved to the keyframes with the gyro (averaged over
(t_{k-1}, t_k] in X_k's frame, or the gravity window); the magnetometer's gate and σ; the SLAM
samples attached to keyframes; the initial guesses.

Words (one meaning each): a keyframe *interval* is keyframe k's samples up to keyframe k+1; a
SLAM *segment* is the stream between two re-initialisations (each with its own world, so its own
A); a *drift key* j is one A_j of the SLAM drift chain (one per ``slam_drift_every_s``, never
straddling a segment); a *mount key* m is one C_m (one per ``slam_drift_every_s`` of the stream's
time, whatever the segment: the mount does not change when the SLAM re-initialises; one C without
a drift chain). The magnetometer's delay and disturbance supervisor live in
:mod:`fgfusion.magnetometer.supervisor`, the hand-eye initialisation of A and C in ``handeye.py``.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from .. import rotations as rot
from ..fingerprints import ContentCache, content_digest
from ..magnetometer.supervisor import MagDelayEstimate, MagSupervisor, delay_rotation, estimate_mag_delay
from ..rest import TIME_TOL_S, count_before, count_upto, samples_within, upto_mask
from ..sequence_setup import (
    G,  # standard gravity, defined once
    gyro_rates,
)
from ..types import Sequence
from . import factors as fx
from . import handeye
from .params import (
    Characterisation,
    SmootherParams,
    characterise,
    declination_rad,
    median_pose_interval_s,
    resolve_slam_regime,
    windowed_mode,
)
from .preintegration import Preintegrated, preintegrate

log = logging.getLogger(__name__)
FEW_KEYFRAMES = 8  # Problem.mag_dip in plain floats for up to this many keyframes (an online update's)


def keyframe_indices(t: np.ndarray, every: int | None, rate_hz: float, origin_t: float | None = None,
                     dt: float | None = None) -> np.ndarray:
    """Sample indices of the keyframes: every ``every``-th sample when given, else the sample
    nearest each time ``t_0 + j / rate_hz`` (placed by time: the graph's size follows the
    recording's duration, not its IMU rate; a gap in the data leaves a longer interval).
    ``origin_t``: the grid's t_0 when ``t`` is the end of a longer recording starting there (live,
    ``fgfusion.device.live_graph``; ``t[0]`` one of its keyframes); ``dt``: the nominal sample
    period (default the median of ``t``'s; the online modes give the rest window's, as known)."""
    n = len(t)
    if every:
        if origin_t is not None:
            raise ValueError("keyframe_every: keyframes by sample count need the whole recording (not origin_t)")
        return np.arange(0, n, int(every))
    dt = float(np.median(np.diff(t))) if dt is None else float(dt)
    t0 = t[0] if origin_t is None else float(origin_t)
    # the grid times whose nearest sample has arrived (up to t[-1] + dt/2: a keyframe's sample
    # may precede its grid time, and whether it is one must not wait for the time itself)
    grid = t0 + np.arange(int(np.floor((t[-1] + 0.5 * dt - t0) * rate_hz + 1e-9)) + 1) / rate_hz
    if origin_t is not None:
        grid = grid[grid >= t[0] - 0.5 * dt]
    idx = np.unique(np.searchsorted(t, grid - 0.5 * dt, side="left"))
    return idx[idx < n]


class GravitySums:
    """The gravity window's running sums over a recording (:meth:`Problem._gravity_window`): per
    sample Σ δR_i f_i Δt_i in the first keyframe's frame X_0 (S), Σ |ω_i − b0| Δt_i (W) and Σ Δt_i
    (T), with the stamps; per keyframe the chain X_0 → X_k (P). :meth:`of`: a whole recording's
    (offline); live (``fgfusion.device.live_graph``), one object per recording that each keyframe's
    problem on the recording's last seconds extends by its new samples and keyframes
    (:meth:`extend`), so a window reads the sums instead of its 2 s of samples again: one running
    sum from the first sample, one chain from the first keyframe — the offline arithmetic, in the
    same order (numpy's cumulative sums and products row by row), so the same numbers."""

    def __init__(self):
        self.n = 0    # samples summed
        self.n_kf = 0  # keyframes chained
        self._t, self._S, self._W, self._T = np.zeros(16), np.zeros((17, 3)), np.zeros(17), np.zeros(17)
        self._P = np.zeros((16, 3, 3))

    @staticmethod
    def _rows(prob: Problem, i: np.ndarray, P_of: np.ndarray):
        """Samples i's specific force into X_0 (its keyframe's frame, then by P_of (len(i), 3, 3)),
        each weighted by its own interval (t_{i-1}, t_i] (a window ending at t_k reads no stamp
        after it), and their |ω − b0| Δt and Δt: two matrix-vector products (a 3x3 matrix product
        per sample first cost 4x as much)."""
        k_of = prob.kf_of_sample[i]
        f = np.einsum("nij,nj->ni", fx.mat(prob.interval_q[k_of, i - prob.kf_idx[k_of]]),
                      prob.acc[i] * prob.dt_back[i, None])
        f = np.einsum("nij,nj->ni", P_of, f)
        return f, np.linalg.norm(prob.gyr_at[i] - prob.bias_rest, axis=1) * prob.dt_back[i], prob.dt_back[i]

    @staticmethod
    def _chain(P: np.ndarray, steps: np.ndarray, k0: int, k1: int) -> None:
        """P[k] = P[k − 1]·dR[k − 1] for k0 <= k < k1 (steps: the matrices of steps k0 − 1 .. k1 − 2)."""
        for k in range(max(k0, 1), k1):
            P[k] = P[k - 1] @ steps[k - 1 - (k0 - 1)]

    @classmethod
    def of(cls, prob: Problem):
        """(P, S, W, T, t) of ``prob``'s whole recording (S, W, T with a leading 0: S[b] − S[a] is
        the sum over samples a .. b − 1)."""
        K = prob.n_kf
        P = np.empty((K, 3, 3))
        P[0] = np.eye(3)
        cls._chain(P, fx.mat(prob.kf_step_q), 1, K)
        f, w, dt = cls._rows(prob, np.arange(len(prob.t)), P[prob.kf_of_sample])
        return (P, np.vstack([np.zeros(3), np.cumsum(f, axis=0)]), np.concatenate([[0.0], np.cumsum(w)]),
                np.concatenate([[0.0], np.cumsum(dt)]), prob.t)

    def extend(self, prob: Problem, sample0: int, kf0: int):
        """Add ``prob``'s samples and keyframes not summed yet (``prob``: the recording from its
        sample ``sample0``, whose keyframe ``kf0`` is its first; every earlier sample and keyframe
        summed already, its samples' stamps the recording's); (P of prob's keyframes, S, W, T, t)
        as :meth:`of` would give them on the whole recording."""
        N, K = len(prob.t), prob.n_kf
        if sample0 > self.n or (kf0 > 0 and kf0 >= self.n_kf):  # (its first keyframe's step from the one before: chained)
            raise RuntimeError("gravity sums: a problem must continue the samples and keyframes summed")

        def room(a, size):
            if len(a) >= size:
                return a
            out = np.zeros((max(2 * len(a), size),) + a.shape[1:])
            out[:len(a)] = a
            return out

        k1 = kf0 + K
        if k1 > self.n_kf:  # the chain to the new keyframes (their steps from the one before: complete)
            k0 = self.n_kf
            self._P = room(self._P, k1)
            if k0 == 0:
                self._P[0] = np.eye(3)
            self._chain(self._P, fx.mat(prob.kf_step_q[max(k0 - 1 - kf0, 0):K - 1]), max(k0, 1), k1)
            self.n_kf = k1
        n1 = sample0 + N
        if n1 > self.n:
            i = np.arange(self.n - sample0, N)
            f, w, dt = self._rows(prob, i, self._P[kf0 + prob.kf_of_sample[i]])
            n0 = self.n
            self._t, self._S, self._W, self._T = (room(self._t, n1), room(self._S, n1 + 1), room(self._W, n1 + 1),
                                                  room(self._T, n1 + 1))
            self._t[n0:n1] = prob.t[i]
            # (the running sums continued: the cumulative sum of the last total and the new rows is
            # the sequential sum the whole recording's cumsum makes)
            self._S[n0:n1 + 1] = np.cumsum(np.vstack([self._S[n0], f]), axis=0)
            self._W[n0:n1 + 1] = np.cumsum(np.concatenate([[self._W[n0]], w]))
            self._T[n0:n1 + 1] = np.cumsum(np.concatenate([[self._T[n0]], dt]))
            self.n = n1
        n = self.n
        return self._P[kf0:k1], self._S[:n + 1], self._W[:n + 1], self._T[:n + 1], self._t[:n]


class Problem:
    """Everything about a sequence that every solver shares (vectorised numpy)."""

    def __init__(self, seq: Sequence, p: SmootherParams, lookahead_s: float | None = None, *,
                 char: Characterisation | None = None, origin_t: float | None = None,
                 cache: ContentCache | None = None, mag_delay_track: np.ndarray | None = None,
                 known_interval_q: np.ndarray | None = None, prepare_from_t: float | None = None,
                 gravity_sums: GravitySums | None = None, offsets: tuple[int, int] = (0, 0),
                 mode: str | None = None):
        # how far past t_k the measurements of X_k's factors may reach: None (batch: the whole
        # sequence), 0 (iSAM2: causal, no sample after t_k), > 0 (fixed-lag: within its lag);
        # ``mode``: the solver's ("batch", "isam2", "fixed_lag"; None: the look-ahead's — None batch,
        # 0 iSAM2, > 0 fixed-lag), whether windowed decided from it (params.windowed_mode), the online
        # loop reads both;
        # ``cache``: the caller's, for what every mode computes alike per recording (the
        # magnetometer's running delay estimate)
        self.lookahead_s = None if lookahead_s is None else float(lookahead_s)
        # the SLAM preparation's memo: the caller's, else this Problem's own, so that a Problem made
        # from this one (graph/iron_joint's IMU-only graph: cache=prob.cache) prepares the stream once
        self.cache = cache if cache is not None else ContentCache(1)
        self._cache_given = cache is not None
        look = self.lookahead_s
        if mode is None:
            mode = "batch" if look is None else ("fixed_lag" if look > 0 else "isam2")
        elif mode not in ("batch", "isam2", "fixed_lag") or (mode == "batch") != (look is None):
            raise ValueError(f"{seq.name}: mode {mode!r} with lookahead_s {look}: batch reads the whole sequence "
                             "(lookahead_s None), the online modes 'isam2' and 'fixed_lag' a look-ahead ≥ 0")
        self.mode = mode
        # the profile's defaults ("auto": "real" unless meta holds "sim"), the online modes' where they
        # differ, the windowed modes' (the camera-rate regime reads it too)
        self.windowed = windowed_mode(mode, p)
        p = p.resolved(seq, online=look is not None, windowed=self.windowed)
        self.seq, self.p = seq, p
        imu = seq.imu
        # the integrator steps [t_i, t_{i+1}] with self.gyr[i] (forward); a backward recording's
        # sample i covers (t_{i-1}, t_i] (sequence_setup.gyro_rates shifts it: its self.gyr[i] is
        # sample i + 1, stamped after t_i). What is measured *at* t_i (a keyframe's |ω|, the rest
        # detection, the gravity window's turn) reads ``gyr_at``, the samples as stamped, so that
        # X_k's factors read no sample after t_k (causal; issue 30 item 1)
        self.t, self.gyr = imu.t, gyro_rates(seq, "forward", p.gyro_interval)
        self.gyr_at = imu.gyr
        n_imu = len(imu)
        if n_imu < 2:
            raise ValueError(f"{seq.name}: imu has {n_imu} sample(s); the smoother needs at least 2")
        # (live: the end of a longer recording, with its rest's characterisation, its start
        # ``origin_t`` (the keyframe grid's and the bias keys' origin), the magnetometer delay
        # per sample as known (``mag_delay_track``) and the interval rotations of its first
        # keyframes already computed (``known_interval_q``); the keyframes before ``prepare_from_t``
        # prepared before, so their measurements are not made again (NaN); the gravity window from
        # the recording's running sums (``gravity_sums``, extended here; ``offsets``: this problem's
        # first sample and keyframe in the recording): fgfusion.device.live_graph)
        self._gravity_sums, self._offsets = gravity_sums, (int(offsets[0]), int(offsets[1]))
        self.char = characterise(seq, p) if char is None else char
        self.acc = imu.acc - self.char.acc_offset_m_s2
        self.use_mag = bool(p.use_mag and imu.mag is not None)
        dt = np.diff(self.t)
        # the nominal period: the rest window's (known once the preparation is done; the whole
        # recording's median would be a read of its future)
        self.dt_nominal = dt_nom = float(self.char.dt_s) if self.char.dt_s else float(np.median(dt))
        self.dt = np.append(dt, dt_nom)
        # each sample's own interval (t_{i-1}, t_i] (the first: the nominal period), the weight of
        # a sample in means over windows that end at a keyframe
        self.dt_back = np.insert(dt, 0, dt_nom)
        self.mag = imu.mag
        self.mag_raw = imu.mag       # as measured (self.mag: turned to its time stamp, below)
        self.mag_delay_q = None      # that turn per sample (wxyz), None: none
        # True where the magnetometer measured (False: a slower magnetometer between its samples)
        self.mag_measured = (np.ones(n_imu, bool) if imu.mag_mask is None else imu.mag_mask.copy()) \
            if imu.mag is not None else None
        if imu.mag is not None and imu.mask is not None:
            self.mag_measured &= imu.mask
        self.mag_delay_s = None
        self.mag_delay_reused = None  # the delay estimate taken from ``cache`` (None: not estimated)
        # the SLAM preparation taken from ``cache`` (None: no cache or no SLAM) and its CPU s here
        self.slam_preparation_reused, self.slam_preparation_cpu_s = None, 0.0
        self.mag_gyro_gain = float((p.mag_gyro_gain if lookahead_s is None else p.mag_gyro_gain_online) or 0.0)
        # the camera-rate regime (params.resolve_slam_regime: the heading walk, the gyro bias walk, the SLAM
        # factors' follow): off without a SLAM stream, resolved again with it (_slam_measurements)
        self._resolve_slam_regime()
        if self.use_mag and (p.mag_delay_s or mag_delay_track is not None):
            if mag_delay_track is not None:  # (live: the running estimate as known, carried)
                tau = np.asarray(mag_delay_track, float)
            elif p.mag_delay_s == "estimate":
                run = self._mag_delay_estimate(cache)
                if self.lookahead_s is None:  # batch: the whole sequence's estimate
                    tau = np.full(len(run), run[-1])
                else:
                    # online: as known when the sample's factor is built (at t_i, or + look-ahead):
                    # sample j's estimate reads the gyro up to ``reach_s`` past t_j (a negative
                    # delay), so it is known from t_j + reach_s on (up to TIME_TOL_S: whatever the clock's
                    # start); 0 before any is
                    idx = count_upto(self.t, self.t + self.lookahead_s - MagDelayEstimate().reach_s) - 1
                    tau = np.where(idx >= 0, run[np.maximum(idx, 0)], 0.0)
            else:
                tau = np.full(n_imu, float(p.mag_delay_s))
            if self.lookahead_s is not None and np.any(tau < -self.lookahead_s):
                # a negative delay turns the field with the gyro after t_i: online, no further than
                # the look-ahead (iSAM2: no negative delay)
                log.info("%s: magnetometer delays below −%.1f ms (the look-ahead) held there online: a negative "
                         "delay reads the gyro after the sample", seq.name, 1e3 * self.lookahead_s)
                tau = np.maximum(tau, -self.lookahead_s)
            self.mag_delay_s = float(tau[-1])
            log.info("%s: magnetometer delay %.1f ms against the gyro", seq.name, 1e3 * self.mag_delay_s)
            if np.any(tau):  # (the turn kept: a calibration applies to the field as measured, iron_design)
                self.mag_delay_q = delay_rotation(self.t, self.gyr - self.char.gyro_bias_rad_s, self.dt, tau)
                self.mag = rot.rotate(self.mag_delay_q, imu.mag)
        self.use_slam = bool(p.use_slam and seq.slam is not None and len(seq.slam) > 0)
        self.up = fx.up_vector(seq.nav_frame)
        self._up_cross_t = rot.skew(self.up).T  # h @ this = up × h
        self.decl = declination_rad(seq, p) if self.use_mag else None
        self.psi_ref = fx.heading_reference(seq.nav_frame, self.decl) if self.use_mag else 0.0
        self.bias_rest = self.char.gyro_bias_rad_s.copy()
        gs = self.char.gyro_sigma_rad_s if p.gyro_sigma_rad_s is None else np.full(3, p.gyro_sigma_rad_s)
        self.gyro_cov_ct = np.diag(gs**2 * dt_nom)  # continuous time, rad²/s
        self.kf_idx = keyframe_indices(self.t, p.keyframe_every, p.keyframe_rate_hz, origin_t, dt=dt_nom)
        self.n_kf = len(self.kf_idx)
        self.kf_t = self.t[self.kf_idx]
        # keyframe k's interval: its samples kf_idx[k] .. kf_idx[k+1] − 1 (the last: to the end)
        self.interval_len = np.diff(np.append(self.kf_idx, n_imu))
        self.interval_max = int(self.interval_len.max())
        self.kf_of_sample = np.repeat(np.arange(self.n_kf), self.interval_len)
        self.interval_q = self._rest_interval_rotations(known_interval_q)
        self.kf_step_q = self.interval_q[np.arange(self.n_kf), self.interval_len]  # k -> k+1 (the last unused)
        self._keyframe_measurements(0 if prepare_from_t is None
                                    else count_before(self.kf_t, prepare_from_t))
        self.rest_kf = self._rest_detection() if p.rest_sigma_rad else np.zeros(self.n_kf, bool)
        # bias keys
        if p.bias_model == "constant":
            self.bias_of_kf = np.zeros(self.n_kf, int)
        else:
            t0 = self.kf_t[0] if origin_t is None else float(origin_t)
            # (a keyframe on a block's start up to TIME_TOL_S is in that block, whatever the clock's start)
            self.bias_of_kf = np.floor((self.kf_t - t0 + TIME_TOL_S) / p.bias_every_s).astype(int)
        if self.use_slam:
            self._slam_measurements(self.cache)

    def _rest_interval_rotations(self, known: np.ndarray | None) -> np.ndarray:
        """:attr:`interval_q` (the rest bias's); ``known`` (n, L' + 1, 4): its first n rows as
        computed before (live: a longer recording's keyframes whose intervals were complete; the
        same samples, so the same numbers), the others computed."""
        if known is None or not len(known):
            return self.interval_rotations(self.bias_rest)
        n = min(len(known), self.n_kf)
        new = self.interval_rotations(self.bias_rest, rows=np.arange(n, self.n_kf))
        Q = np.empty((self.n_kf, self.interval_max + 1, 4))
        for rows, part in ((slice(0, n), known[:n]), (slice(n, None), new)):
            c = min(part.shape[1], Q.shape[1])
            Q[rows, :c] = part[:, :c]
            Q[rows, c:] = part[:, c - 1:c]  # held at the interval's end
        return Q

    def _mag_delay_estimate(self, cache: ContentCache | None) -> np.ndarray:
        """The magnetometer's running delay estimate (:func:`estimate_mag_delay`; causal, so every
        mode indexes the same array): from ``cache`` when a mode has computed it on the same
        samples (the key: a digest of everything it reads), else computed (and put there)."""
        args = (self.t, self.gyr, self.dt, self.seq.imu.mag, self.mag_measured)
        key = None
        if cache is not None:
            key = content_digest(["graph.problem.estimate_mag_delay", *args], strict=True)
            run = cache.get(key)
            if run is not None:
                self.mag_delay_reused = True
                return run
        run = estimate_mag_delay(*args[:4], measured=args[4])
        self.mag_delay_reused = False
        if key is not None:
            run.flags.writeable = False  # shared: a caller that writes into it fails
            cache.put(key, run)
        return run

    def interval_rotations(self, bias: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Q (K, L + 1, 4): the gyro rotation (bias b (3,) or (K, 3)) from keyframe k to its
        interval's sample kf_idx[k] + j (j = 0..L, held at the interval's end past it; L the longest
        interval): Q[k, interval_len[k]] is the step k -> k+1. ``rows``: those keyframes only
        (Q (len(rows), L + 1, 4), L their longest interval; the same numbers as their rows of all)."""
        K, N = self.n_kf, len(self.t)
        bias = np.broadcast_to(np.asarray(bias, float), (K, 3))
        if rows is None:
            lens, L = self.interval_len, self.interval_max
            # every sample's step at once, with its own keyframe's bias; position j of each interval
            steps = rot.exp((self.gyr - bias[self.kf_of_sample]) * self.dt[:, None])
            S = steps[np.minimum(self.kf_idx[:, None] + np.arange(L), N - 1)]  # (K, L, 4)
        else:
            ks = np.asarray(rows, int)
            lens = self.interval_len[ks]
            L = int(lens.max()) if len(ks) else 0
            idx = np.minimum(self.kf_idx[ks][:, None] + np.arange(L), N - 1)  # (n, L) their samples
            S = rot.exp(((self.gyr[idx] - bias[ks][:, None]) * self.dt[idx][..., None]).reshape(-1, 3))
            S = S.reshape(len(ks), L, 4)
            if len(ks) <= 4:
                return self._few_interval_rotations(lens, S)
        # the identity past an interval's end (q ⊗ 1 = q exactly: the rotation is held there), the
        # components first: each Hamilton product (3.10, the formula of rot.mul in its order: the
        # same numbers) on contiguous rows of every interval, ~2x faster than on (K, 4) slices
        S[np.arange(L)[None, :] >= lens[:, None]] = (1.0, 0.0, 0.0, 0.0)
        S = np.ascontiguousarray(S.transpose(1, 2, 0))  # (L, 4, n)
        Q = np.empty((L + 1, 4, len(lens)))
        Q[0] = ((1.0,), (0.0,), (0.0,), (0.0,))
        for j in range(L):
            qs, qx, qy, qz = Q[j]
            ps, px, py, pz = S[j]
            out = Q[j + 1]
            out[0] = qs * ps - qx * px - qy * py - qz * pz
            out[1] = qs * px + qx * ps + qy * pz - qz * py
            out[2] = qs * py - qx * pz + qy * ps + qz * px
            out[3] = qs * pz + qx * py - qy * px + qz * ps
        return np.ascontiguousarray(Q.transpose(2, 0, 1))

    @staticmethod
    def _few_interval_rotations(lens: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """:meth:`interval_rotations` of a few rows (live: the new keyframes) in plain floats: a
        numpy call per quaternion costs more than its arithmetic (the same formula and order)."""
        Q = np.zeros((len(lens), steps.shape[1] + 1, 4))
        for r, (n_r, st) in enumerate(zip(lens.tolist(), steps.tolist())):
            qs, qx, qy, qz = 1.0, 0.0, 0.0, 0.0
            out = [(qs, qx, qy, qz)]
            for ps, px, py, pz in st[:n_r]:
                qs, qx, qy, qz = (qs * ps - qx * px - qy * py - qz * pz, qs * px + qx * ps + qy * pz - qz * py,
                                  qs * py - qx * pz + qy * ps + qz * px, qs * pz + qx * py - qy * px + qz * ps)
                out.append((qs, qx, qy, qz))
            Q[r, :n_r + 1] = out
            Q[r, n_r + 1:] = out[-1]
        return Q

    def preintegrated(self, rows: np.ndarray | None = None) -> tuple[np.ndarray, Preintegrated]:
        """(the gyro noise bin of each keyframe interval (K,), every interval k -> k+1 preintegrated
        at once (K − 1)) for the graph's AHRS factors (GraphBuilder); ``rows``: intervals
        ``rows`` (< K − 1) only (the bins still of every keyframe)."""
        p = self.p
        # gyro scale/misalignment error s·|ω|, correlated over ~1 s: added as the density
        # (s·|ω̄|)²·τ, τ = 1 s, over each keyframe interval (|ω̄| its mean rate), binned (2 %)
        if p.gyro_scale_sigma:
            w = np.add.reduceat(np.linalg.norm(self.gyr - self.bias_rest, axis=1), self.kf_idx)
            var_x = (p.gyro_scale_sigma * w / self.interval_len) ** 2
            v0 = float(np.max(np.diag(self.gyro_cov_ct)))
            pre_bin = np.round(np.log1p(var_x / v0) / 0.02).astype(int)
        else:
            pre_bin = np.zeros(self.n_kf, int)
        # GTSAM's recursion in numpy (the factor is still GTSAM's AHRSFactor, built from the arrays);
        # its running rotations are the interval rotations (the same samples and bias: the same numbers)
        ks = slice(0, self.n_kf - 1) if rows is None else np.asarray(rows, int)  # (a slice: no copy)
        return pre_bin, preintegrate(self.gyr, self.dt, self.kf_idx[ks], self.interval_len[ks], self.bias_rest,
                                     self.gyro_cov_ct, running_q=self.interval_q[ks],
                                     cov_scale=np.exp(0.02 * pre_bin[ks]))

    def _keyframe_measurements(self, from_k: int = 0):
        """Average acc (and mag) over (t_{k-1}, t_k] in X_k's frame (causal). ``from_k``: the
        keyframes before it left unprepared (NaN; live: prepared by an earlier problem)."""
        K = self.n_kf
        mag = self.mag
        # aiding keyframes (accelerometer and magnetometer factors) at ~10 Hz whatever the keyframe
        # rate: each one averages the samples of its last `m` keyframe intervals, moved into its
        # frame by the gyro (fewer, equally informative factors when keyframes are dense)
        dt_kf = float(np.median(np.diff(self.kf_t))) if K > 1 else 0.1
        m = int(self.p.aiding_every) if self.p.aiding_every else max(1, int(round(0.1 / max(dt_kf, 1e-9))))
        # sample i in (t_{k-1}, t_k] (i = kf[k-1] + j, j = 1..interval_len[k-1]) belongs to keyframe
        # k; its rotation into X_k's frame is dR_{k-1}ᵀ · Q[k-1, j]; keyframe 0 has sample 0 alone
        k_lo = max(int(from_k) - m + 1, 0)  # the first keyframe whose samples an aiding window reads
        i = np.arange(1 if k_lo == 0 else self.kf_idx[k_lo - 1] + 1, self.kf_idx[-1] + 1)
        k = np.searchsorted(self.kf_idx, i, side="left")
        rq = rot.mul(rot.conj(self.kf_step_q[k - 1]), self.interval_q[k - 1, i - self.kf_idx[k - 1]])
        if k_lo == 0:
            i = np.concatenate([[0], i])
            k = np.concatenate([[0], k])
            rq = np.vstack([[1.0, 0.0, 0.0, 0.0], rq])
        self._kf_samples = (i, k, rq)  # for iron_design

        def per_kf(x):  # Σ over each keyframe's samples, (n,) or (n, 3)
            if x.ndim == 1:
                return np.bincount(k, weights=x, minlength=K)
            return np.stack([np.bincount(k, weights=x[:, c], minlength=K) for c in range(x.shape[1])], 1)

        # the samples' rotations into their keyframe's frame as matrices once: two products with
        # them cost less than one rotation by quaternion (two Hamilton products each)
        Rq = fx.mat(rq)
        acc_sum = per_kf(np.einsum("nij,nj->ni", Rq, self.acc[i]))
        an = np.linalg.norm(self.acc[i], axis=1)
        accn_sum = per_kf(an)
        accd_sum = per_kf(np.abs(an - G))  # Σ ||f_i| − g|
        gyrn_sum = per_kf(np.linalg.norm(self.gyr_at[i] - self.bias_rest, axis=1))  # Σ |ω_i − b0|
        # the magnetometer's measured samples only (``ImuData.mag_mask``: a slower magnetometer's
        # rows between its samples hold the loader's interpolations, chords of the turning field)
        measured = self.mag_measured[i] if mag is not None else np.zeros(len(i), bool)
        mag_sum = per_kf(np.einsum("nij,nj->ni", Rq, mag[i]) * measured[:, None]) if mag is not None else np.zeros((K, 3))
        mag_cnt = per_kf(measured.astype(float))
        cnt = np.bincount(k, minlength=K).astype(float)
        if k_lo:
            cnt[:k_lo] = np.nan  # (unprepared: NaN, not a division by zero)
        self.aid_every = m
        if m > 1:
            dR = fx.mat(self.kf_step_q)
            sums = [acc_sum.copy(), mag_sum.copy()]
            cnt0, accn0, accd0, gyrn0, magc0 = cnt.copy(), accn_sum.copy(), accd_sum.copy(), gyrn_sum.copy(), mag_cnt.copy()
            P = np.broadcast_to(np.eye(3), (K, 3, 3)).copy()
            for q in range(1, m):
                # P: X_{k-q} -> X_k, i.e. X_k = X_{k-q} · P
                src = np.arange(K) - q
                ok = src >= 0
                P[ok] = dR[src[ok]] @ P[ok]
                for tot, part in zip(sums, (acc_sum, mag_sum)):
                    tot[ok] += np.einsum("kji,kj->ki", P[ok], part[src[ok]])
                cnt[ok] += cnt0[src[ok]]
                accn_sum[ok] += accn0[src[ok]]
                accd_sum[ok] += accd0[src[ok]]
                gyrn_sum[ok] += gyrn0[src[ok]]
                mag_cnt[ok] += magc0[src[ok]]
            acc_sum, mag_sum = sums
        self.aiding = (np.arange(K) % m) == 0
        self.kf_count = cnt
        self.kf_acc = acc_sum / cnt[:, None]
        self.kf_acc_norm = accn_sum / cnt
        self.kf_acc_absdev = accd_sum / cnt
        self.kf_gyr_norm = gyrn_sum / cnt
        self.kf_mag_count = mag_cnt
        self.kf_mag = mag_sum / np.maximum(mag_cnt, 1.0)[:, None] if mag is not None else None
        # the aiding keyframes with a magnetometer factor: those whose window holds a measured sample
        self.mag_aiding = self.aiding & (mag_cnt > 0)
        p, c = self.p, self.char
        # white noise of the direction: the accelerometer's noise across the measured direction
        var_a = c.acc_sigma_m_s2**2 if p.acc_sigma_m_s2 is None else np.full(3, p.acc_sigma_m_s2**2)
        u = self.kf_acc / np.linalg.norm(self.kf_acc, axis=1, keepdims=True)
        var_perp = 0.5 * (var_a.sum() - (u**2) @ var_a)
        # departure of |f| from g: the mean of the per-sample |‖f_i‖ − g| less what white noise alone
        # gives (√(2/π)·σ along f), and never below the departure of the mean norm (what the thesis
        # set-up uses); linear accelerations that oscillate within the window show in the first
        var_par = (u**2) @ var_a
        dev = np.maximum(self.kf_acc_absdev - np.sqrt(2 / np.pi * var_par), np.abs(self.kf_acc_norm - G)) / G
        self.grav_sigma = (np.sqrt(var_perp / G**2 / cnt + p.gravity_floor_rad**2) + p.gravity_dyn_gain * dev
                           + p.gravity_gyro_gain * self.kf_gyr_norm)
        self.kf_grav = self.kf_acc
        if p.gravity_window_s:
            self._gravity_window(var_perp)
        if self.use_mag:
            self.mag_var = c.mag_sigma**2 if p.mag_sigma is None else np.full(3, p.mag_sigma**2)
            self.mag_norm = np.linalg.norm(self.kf_mag, axis=1)
            self.mag_norm_ref = float(np.median(self.mag_norm[self.mag_aiding]))
            self.mag_dip_ref = None  # set from the tilt-only initial guess (initial_guess)

    def iron_design(self, rows: np.ndarray | None = None, turn_q: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(G (K, 3, 6), P (K, 3, 3)): the keyframe field calibrated by ``T = S⁻¹`` (six entries
        t) and ``c = S⁻¹·b`` is ``G_k·t − P_k·c`` — the average over the keyframe's window of the
        measured samples' ``T·m_i − c`` rotated into X_k's frame (as :attr:`kf_mag` averages
        ``m_i``: ``kf_mag = G_k·t(I)``); for the calibrated-field factor (factors.py). ``rows``:
        those keyframes only (live: the new ones; the same numbers as their rows of all). ``turn_q``
        (N, 4) wxyz: each sample's field turned by it first, instead of :attr:`mag_delay_q` (the
        batch calibration's fit turns the magnetometer's lag back: graph/iron_joint.lagged_design)."""
        i, k, rq = self._kf_samples
        lo, hi = 0, self.n_kf
        if rows is not None:
            rows = np.asarray(rows, int)
            if not len(rows):
                return np.zeros((0, 3, 6)), np.zeros((0, 3, 3))
            # the keyframes their aiding windows reach back to, and those windows' samples
            lo, hi = max(int(rows.min()) - self.aid_every + 1, 0), int(rows.max()) + 1
            sel = (k >= lo) & (k < hi)
            i, k, rq = i[sel], k[sel] - lo, rq[sel]
        K = hi - lo
        w = self.mag_measured[i].astype(float)
        Rq = fx.mat(rq) * w[:, None, None]
        turn = self.mag_delay_q if turn_q is None else turn_q
        if turn is not None:  # the calibrated field turned to its time stamp (the iron turns with the body)
            Rq = Rq @ fx.mat(turn[i])
        D = np.concatenate([Rq @ fx.soft_iron_design(self.mag_raw[i]), Rq], axis=2)  # (n, 3, 9)
        tot = np.zeros((K, 3, 9))
        np.add.at(tot, k, D)
        m = self.aid_every
        if m > 1:  # the aiding window: the last m keyframe intervals, moved into X_k's frame
            dR = fx.mat(self.kf_step_q[lo:hi])
            part, Pm = tot.copy(), np.broadcast_to(np.eye(3), (K, 3, 3)).copy()
            for q in range(1, m):
                src = np.arange(K) - q
                ok = src >= 0
                Pm[ok] = dR[src[ok]] @ Pm[ok]
                tot[ok] += np.swapaxes(Pm[ok], 1, 2) @ part[src[ok]]
        tot /= np.maximum(self.kf_mag_count[lo:hi], 1.0)[:, None, None]
        if rows is not None:
            tot = tot[rows - lo]
        return tot[:, :, :6], tot[:, :, 6:]

    def _gravity_window(self, var_perp: np.ndarray) -> None:
        """Gravity directions from a long centred window (``gravity_window_s``): the specific force
        rotated by the gyro into X_k's frame and integrated, ``F_k = Σ_i δR_ki f_i Δt_i``. In the
        navigation frame ``X_k F_k = T·up_g + (v(t_b) − v(t_a))``: the linear accelerations
        integrate to a velocity change, bounded for a hand-held or walking sensor, whereas over a
        short window (or one sample) they may be several g. σ: the accelerometer noise, the floor,
        the velocity change (√2·σ_v / (g·T)) and the gyro's scale error over the rotation from t_k."""
        p = self.p
        if self._gravity_sums is None:
            P, S, wsum, tsum, t = GravitySums.of(self)
        else:  # (live: the recording's sums, this problem's new samples added)
            P, S, wsum, tsum, t = self._gravity_sums.extend(self, *self._offsets)
        Tw = float(p.gravity_window_s)
        # centred, or reaching past t_k as far as the look-ahead allows (iSAM2: ends at t_k)
        h = 0.5 * Tw if self.lookahead_s is None else min(0.5 * Tw, self.lookahead_s)
        # both ends' samples in, up to TIME_TOL_S: the same window whatever the clock's start
        a, b = count_before(t, self.kf_t - (Tw - h)), count_upto(t, self.kf_t + h)
        F = np.einsum("kji,kj->ki", P, S[b] - S[a])
        T = np.maximum(tsum[b] - tsum[a], 1e-9)
        ns = (b - a).astype(float)
        self.kf_grav = F / T[:, None]
        # mean rotation between t_k and the window's samples ≈ the window's turn times the mean
        # |t_i − t_k| / Tw: a quarter (centred), a half (trailing)
        turn = ((Tw - h) ** 2 + h**2) / (2 * Tw**2) * (wsum[b] - wsum[a])
        sv = float(p.gravity_velocity_sigma_m_s or 0.0)
        self.grav_sigma = (np.sqrt(var_perp / G**2 / ns + p.gravity_floor_rad**2 + (np.sqrt(2) * sv / (G * T)) ** 2)
                           + float(p.gyro_scale_sigma or 0.0) * turn)

    def _rest_detection(self) -> np.ndarray:
        """Keyframes at rest (VQF's rule, Laidig & Seel 2022): over the last ``rest_min_s`` (centred
        where the look-ahead allows) every gyro sample within ``rest_gyr_rad_s`` of the window's
        mean, that mean within it of the rest bias, every accelerometer sample within
        ``rest_acc_m_s2`` of its mean (rms deviations, ×2, stand in for the maxima)."""
        p, t = self.p, self.t
        T = float(p.rest_min_s)
        h = 0.5 * T if self.lookahead_s is None else min(0.5 * T, self.lookahead_s)
        # both ends' samples in, up to TIME_TOL_S: the same verdicts whatever the clock's start
        a, b = count_before(t, self.kf_t - (T - h)), count_upto(t, self.kf_t + h)
        n = np.maximum(b - a, 1)[:, None]

        def mean_dev(x):
            c1 = np.vstack([np.zeros(3), np.cumsum(x, axis=0)])
            c2 = np.concatenate([[0.0], np.cumsum(np.sum(x**2, axis=1))])
            m = (c1[b] - c1[a]) / n
            var = (c2[b] - c2[a]) / n[:, 0] - np.sum(m**2, axis=1)
            return m, np.sqrt(np.maximum(var, 0.0))

        mg, sg = mean_dev(self.gyr_at)
        _, sa = mean_dev(self.acc)
        full = (t[np.maximum(b - 1, 0)] - t[a]) >= 0.9 * T  # a whole window (not at the start)
        return (full & (2 * sg < p.rest_gyr_rad_s) & (np.linalg.norm(mg - self.bias_rest, axis=1) < p.rest_gyr_rad_s)
                & (2 * sa < p.rest_acc_m_s2))

    def aiding_due(self) -> np.ndarray:
        """For each keyframe, the keyframe at which an online solver has the measurements of its
        aiding factors: itself (causal), or the first keyframe at or past t_k + look-ahead."""
        if not self.lookahead_s:
            return np.arange(self.n_kf)
        due = count_before(self.kf_t, self.kf_t + self.lookahead_s)  # (t_k + look-ahead up to TIME_TOL_S)
        return np.minimum(due, self.n_kf - 1)

    def mag_dip(self, R: np.ndarray, ks) -> np.ndarray:
        """The measured field's angle below the horizontal (rad) at orientations R of keyframes ks."""
        if len(ks) <= FEW_KEYFRAMES:  # the online modes' few keyframes per update: plain floats (~10x cheaper there)
            dx, dy, dz = (-self.up).tolist()
            out = []
            for Rj, (mx, my, mz) in zip(np.asarray(R, float).tolist(), self.kf_mag[ks].tolist()):
                (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = Rj
                hx, hy, hz = r00 * mx + r01 * my + r02 * mz, r10 * mx + r11 * my + r12 * mz, r20 * mx + r21 * my + r22 * mz
                s = (hx * dx + hy * dy + hz * dz) / max(math.sqrt(hx * hx + hy * hy + hz * hz), 1e-12)
                out.append(math.asin(min(max(s, -1.0), 1.0)))
            return np.array(out)
        h = np.einsum("kij,kj->ki", R, self.kf_mag[ks])
        # (np.minimum/maximum for np.clip and norm: the same numbers at a fraction of the per-call
        # cost; the online modes call this for the 1-3 keyframes of each update)
        s = h @ (-self.up) / np.maximum(np.sqrt(np.add.reduce(h * h, axis=1)), 1e-12)
        return np.arcsin(np.minimum(np.maximum(s, -1.0), 1.0))

    def mag_gate(self, R: np.ndarray, ks) -> np.ndarray:
        """True where keyframe ks's field agrees with the reference (norm and dip): a magnetic
        disturbance changes both (a nearby magnet distorts the local field; an attached one adds
        a body-fixed offset), so a disturbed field is not used for heading."""
        ks = np.asarray(ks)
        ok = np.ones(len(ks), bool)
        p = self.p
        if p.mag_gate_norm:
            ok &= np.abs(self.mag_norm[ks] / self.mag_norm_ref - 1.0) <= p.mag_gate_norm
        if p.mag_gate_dip_rad and self.mag_dip_ref is not None:
            ok &= np.abs(self.mag_dip(R, ks) - self.mag_dip_ref) <= p.mag_gate_dip_rad
        return ok

    def rest_mag_keyframes(self) -> np.ndarray:
        """The magnetometer-aided keyframes of the rest window (``char.window_s`` from the first), its
        end included up to :data:`fgfusion.rest.TIME_TOL_S` (:func:`fgfusion.rest.samples_within`:
        the same keyframes however the clock's counter started): the field's reference."""
        return np.flatnonzero(self.mag_aiding[:samples_within(self.kf_t, self.char.window_s)])

    def mag_supervisor(self, R_first: np.ndarray) -> MagSupervisor | None:
        """The online modes' disturbance state machine, its reference from the rest window (the
        keyframes in it, at the first keyframe's orientation: at rest the body does not turn)."""
        p = self.p
        if not (self.use_mag and (p.mag_gate_norm or p.mag_gate_dip_rad)):
            return None
        ks = self.rest_mag_keyframes()
        if len(ks) == 0:
            ks = np.array([0])
        dip = self.mag_dip(np.broadcast_to(R_first, (len(ks), 3, 3)), ks)
        return MagSupervisor(p, float(np.median(self.mag_norm[ks])), float(np.median(dip)))

    def mag_sigma_at(self, R: np.ndarray, ks=None, field=None) -> np.ndarray:
        """Heading σ (rad) at orientations R of keyframes ks: the field's noise across its
        horizontal direction over its horizontal magnitude (``field``: the body field used instead
        of the raw keyframe field)."""
        ks = np.arange(self.n_kf) if ks is None else np.asarray(ks)
        h = np.einsum("kij,kj->ki", R, self.kf_mag[ks] if field is None else field)
        # up × h as a product with up's cross matrix (np.cross's axis handling cost ~50 µs a call,
        # the online modes call this once per update; up = ±e_z: one term each, the same numbers)
        w = h @ self._up_cross_t
        hxy = np.maximum(np.sqrt(np.add.reduce(w * w, axis=1)), 1e-12)
        wb = np.einsum("kji,kj->ki", R, w / hxy[:, None])
        var = (wb**2) @ self.mag_var
        return (np.sqrt(var / hxy**2 / np.maximum(self.kf_mag_count[ks], 1.0) + self.p.mag_floor_rad**2)
                + self.mag_gyro_gain * self.kf_gyr_norm[ks])

    def _prepare_slam(self, cache: ContentCache | None = None):
        """The SLAM stream's camera-to-IMU rotation, clock offset, re-initialisations and bad poses
        (:func:`fgfusion.alignment.align` without the world fit, against the bias-corrected gyro;
        the same rules as the fusion methods). Online modes use
        :func:`fgfusion.alignment.align_causal`: each of these from the data that has arrived when
        a sample is used (``slam_known_t``). From ``cache`` when a mode has prepared the same
        stream alike (the key: a digest of everything the preparation reads; fg-isam2 and
        fg-fixed-lag prepare it alike: the same causal rules and rest-window bias), else prepared
        (and put there); ``slam_preparation_reused`` / ``slam_preparation_cpu_s`` say which, and
        what it cost here."""
        from ..alignment import align, align_causal, gyro_track, resolve_camera_to_imu, resolve_time_offset
        seq, p = self.seq, self.p
        c0 = time.process_time()
        q_ic, how, fallback = resolve_camera_to_imu(seq, p.camera_to_imu)
        offset = resolve_time_offset(seq, p.slam_time_offset)
        causal = self.lookahead_s is not None
        key = None
        if cache is not None:
            sl = seq.slam
            key = content_digest(["graph.problem.prepare_slam", causal, seq.imu.t, seq.imu.gyr, self.bias_rest,
                                  p.gyro_interval, sl.t, sl.quat_wxyz, sl.valid, q_ic, how, fallback, offset,
                                  bool(p.slam_failures), float(p.slam_offset_wait_s)], strict=True)
            hit = cache.get(key)
            if hit is not None:  # (an Alignment is deep-immutable, the track and poses read only: shared safely)
                al, self.gyro_dead_reckoning, self._slam_q_of_matrix = hit
                self.slam_preparation_reused = True if self._cache_given else None
                self.slam_preparation_cpu_s = time.process_time() - c0
                return al
        # the gyro's orientation (dead reckoning from identity, rest bias): the preparation's and
        # the SLAM heading walk's estimate's
        self.gyro_dead_reckoning = rel = gyro_track(seq.imu.t, seq.imu.gyr, self.bias_rest, "gyro",
                                                    interval=p.gyro_interval)
        if causal:
            al = align_causal(rel, seq.slam, q_imu_cam_wxyz=q_ic, camera_to_imu=how, time_offset=offset,
                              failures=bool(p.slam_failures), fallback_q_imu_cam_wxyz=fallback,
                              offset_wait_s=float(p.slam_offset_wait_s))
        else:
            al = align(rel, seq.slam, q_imu_cam_wxyz=q_ic, camera_to_imu=how, relative_ref=rel,
                       time_offset=offset, failures=bool(p.slam_failures), fallback_q_imu_cam_wxyz=fallback,
                       world=False)
        log.info("%s: SLAM %s", seq.name, al.summary())
        # each valid pose as the quaternion of its matrix (scipy's from_matrix: an SVD per pose, ~5 k
        # instructions; the hand-eye and the heading walk read the poses so): once per stream
        sl = seq.slam
        self._slam_q_of_matrix = q_sc = np.full(sl.quat_wxyz.shape, np.nan)
        if sl.valid.any():
            q_sc[sl.valid] = rot.from_matrix(fx.mat(sl.quat_wxyz[sl.valid]))
        if key is not None:
            cache.put(key, (al, rel, q_sc))
        self.slam_preparation_reused = False if key is not None and self._cache_given else None
        self.slam_preparation_cpu_s = time.process_time() - c0
        return al

    def _slam_measurements(self, cache: ContentCache | None = None):
        slam = self.seq.slam
        self.slam_alignment = al = self._prepare_slam(cache)
        # online: each sample with the running offset known at its stamp (alignment.align_causal)
        ts = slam.t + (al.time_offset_s if al.time_offset_track is None else al.time_offset_track)
        ok = (ts >= self.t[0]) & (ts <= self.t[-1]) & slam.valid & ~al.outlier & (al.segment >= 0)
        self.slam_idx = np.flatnonzero(ok)
        # online: the IMU time from which each sample may join (its arrival, its failure verdict)
        self.slam_known_t = (al.known_t[ok] if al.known_t is not None
                             else np.full(int(ok.sum()), -np.inf))
        ts = ts[ok]
        self.slam_reinit = al.segment[ok]
        j = np.clip(np.searchsorted(self.t, ts, side="right") - 1, 0, len(self.t) - 1)
        k = self.kf_of_sample[j]
        jj = j - self.kf_idx[k]
        self.slam_t = ts
        self.slam_kf = k
        p = self.p
        if p.slam_drift_rad_per_sqrt_s > 0 and len(ts):
            # non-decreasing in stream order (a running offset may move a stamp back)
            slot = np.maximum.accumulate(np.floor((ts - ts[0] + TIME_TOL_S) / p.slam_drift_every_s).astype(int))
        else:
            slot = np.zeros(len(ts), int)
        # a drift key (A_j: one per slam_drift_every_s) never straddles a re-initialisation (its A
        # is new): slot + segment number is distinct per (segment, slot) pair and increasing in
        # time (segments follow each other); the mount key (C_m) is the slot alone: a
        # re-initialised SLAM has a new world, not a new mount (no drift chain: one C)
        self.slam_drift_key = slot + self.slam_reinit
        self.slam_mount_key = slot
        keys = self.slam_drift_key.tolist()  # (Python ints: one conversion for the whole stream)
        self.drift_key_segment = dict(zip(keys, self.slam_reinit.tolist()))
        self.drift_key_mount = dict(zip(keys, slot.tolist()))
        self._slam_j, self._slam_jj = j, jj
        self.slam_Z = fx.mat(slam.quat_wxyz[ok])
        self.slam_q_sc = self._slam_q_of_matrix[ok]  # (rot.from_matrix(slam_Z), row by row, from the preparation)
        if self.p.slam_cov == "reported" and slam.cov is not None:
            cov = slam.cov[ok].copy()
        else:
            # jitter at rest: the spread of the SLAM's relative rotation over the rest window
            rest = upto_mask(ts, self.t[0] + self.char.window_s)  # (the pose on its end, whatever the clock's start)
            if rest.sum() >= 5:
                q = slam.quat_wxyz[ok][rest]
                d = rot.log(rot.mul(rot.conj(rot.average(q)), q))
                var = np.maximum(d.var(axis=0), self.p.slam_floor_rad**2)
            else:
                var = np.full(3, (0.5 * np.pi / 180) ** 2)
            cov = np.broadcast_to(np.diag(var), (len(ts), 3, 3)).copy()
        cov += np.eye(3) * self.p.slam_floor_rad**2
        if al.time_offset_sigma_track is not None:
            # the running offset's uncertainty σ_δ: a pose stamped δ off is the body's turned by ω·δ
            # (camera frame: Cᵀω·δ), so Σ += σ_δ² (Cᵀω)(Cᵀω)ᵀ — before the offset is known a pose
            # counts only where the camera turns slowly
            w = (self.gyr[j] - self.bias_rest) @ fx.mat(al.q_imu_cam_wxyz)  # rows: (Cᵀω)ᵀ
            sd = al.time_offset_sigma_track[ok]
            cov += (sd**2)[:, None, None] * np.einsum("ni,nj->nij", w, w)
        what = ("slam.cov (as reported)" if self.p.slam_cov == "reported" and slam.cov is not None
                else "the SLAM's jitter at rest (slam_cov)")
        self.slam_W = whitening(cov, label=f"{self.seq.name}: {what} + slam_floor_rad² ({self.p.slam_floor_rad:g} rad)"
                                + (" + the clock offset's" if al.time_offset_sigma_track is not None else ""),
                                index=self.slam_idx, t=slam.t[ok])
        self.slam_dR_from_bias(self.bias_rest)
        self._resolve_slam_regime(np.unique(self.slam_drift_key))
        self.slam_heading_walk = self._slam_heading_walk(np.asarray(al.q_imu_cam_wxyz, float))

    def _resolve_slam_regime(self, keys: np.ndarray | None = None) -> None:
        """``slam_regime`` (:func:`.params.resolve_slam_regime`, the one place that decides the camera-rate
        regime) and what it sets here: ``bias_walk`` (rad/s/√s) and ``slam_camera_rate``. ``keys``:
        the SLAM's drift keys (None: no SLAM stream). The A chain's links: consecutive keys of one
        segment (a re-initialised SLAM's world is a new A, not linked: the windowed modes, one key per
        segment, have none). The pose rate: the median interval of the poses known when the first
        link joins (online: ``slam_known_t``, causal; batch: the whole stream's), so that the walk
        holds from the first link."""
        interval, links = None, 0
        if keys is not None and len(keys) >= 2:
            seg = np.array([self.drift_key_segment[int(j)] for j in keys])
            linked = np.flatnonzero(seg[1:] == seg[:-1]) + 1  # keys with a link into them
            links = len(linked)
            if links and self.p.slam_heading_walk_rad_per_sqrt_s == "camera-rate":
                ts = self.slam_t
                if self.lookahead_s is None:
                    known = np.ones(len(ts), bool)
                else:
                    first = int(np.searchsorted(self.slam_drift_key, keys[linked[0]]))
                    known = self.slam_known_t <= self.slam_known_t[first]
                interval = median_pose_interval_s(ts[known])
        self.slam_regime = resolve_slam_regime(self.p, online=self.lookahead_s is not None, windowed=self.windowed,
                                               links=links, pose_interval_s=interval)
        self.slam_camera_rate = self.slam_regime.camera_rate
        self.bias_walk = self.slam_regime.bias_walk_rad_s_per_sqrt_s

    def _slam_heading_walk(self, q_imu_cam: np.ndarray) -> dict | None:
        """The A chain's heading walk (rad/√s) per drift key j (the link into j), or None (none).
        ``slam_heading_walk_rad_per_sqrt_s`` "estimate": the SLAM's heading error as a random walk
        measured against the gyro: over pairs of poses ~1 s and ~2 s apart, the relative rotation's
        component about the vertical (the keyframe's gravity direction) less the gyro's, its
        square's growth with the pair's span (a line fitted over both spans: the slope is the
        walk's density plus the gyro's noise, which is taken off; the intercept the poses' white
        part). Causal online: the link into key j takes the estimate from the pairs known when
        j's first sample is (``slam_known_t``), 0 (stiff) before 20 pairs of each span; batch:
        the whole stream's."""
        p = self.p
        spec = p.slam_heading_walk_rad_per_sqrt_s
        keys = np.unique(self.slam_drift_key)
        if spec is None or spec == 0 or len(keys) < 2:
            return None
        if spec == "camera-rate":  # (resolved: _resolve_slam_regime)
            walk = self.slam_regime.heading_walk_rad_per_sqrt_s
            return {int(j): walk for j in keys} if self.slam_regime.camera_rate else None
        if spec != "estimate":
            return {int(j): float(spec) for j in keys}
        from ..alignment.association import lag_pairs

        ts = self.slam_t
        # the gyro's orientation (the SLAM preparation's dead reckoning) and the SLAM's body orientation at each pose
        rel = self.gyro_dead_reckoning.quat_wxyz
        j = self._slam_j
        G = rot.mul(rel[j], rot.exp((self.gyr[j] - self.bias_rest) * (ts - self.t[j])[:, None]))
        Zb = rot.mul(self.slam_q_sc, rot.conj(q_imu_cam)[None])  # R_slam_imu
        up_b = self.kf_grav[self.slam_kf]
        up_b = up_b / np.maximum(np.linalg.norm(up_b, axis=1, keepdims=True), 1e-12)
        rows = []
        for span in (1.0, 2.0):
            i, k = lag_pairs(ts, span)  # (a pose span later up to TIME_TOL_S taken: whatever the clock's start)
            H = ts[k] - ts[i]
            keep = (H <= 1.5 * span) & (self.slam_reinit[i] == self.slam_reinit[k])
            i, k, H = i[keep], k[keep], H[keep]
            dg = rot.mul(rot.conj(G[i]), G[k])
            dz = rot.mul(rot.conj(Zb[i]), Zb[k])
            e = rot.log(rot.mul(rot.conj(dg), dz))  # body frame at k
            ez = np.einsum("ij,ij->i", e, up_b[k])
            ok = np.abs(ez) < np.radians(3.0)  # a failure the check missed is not the walk
            rows.append((i[ok], k[ok], H[ok], ez[ok] ** 2, np.full(int(ok.sum()), span)))
        i, k, H, e2, sp = (np.concatenate(c) for c in zip(*rows))
        # the gyro's noise about the vertical (rad²/s): its body-frame covariance along the poses' up
        q_gyro = float(np.mean(np.einsum("ni,ij,nj->n", up_b, self.gyro_cov_ct, up_b)))
        if self.lookahead_s is None:
            known = np.zeros(len(k))
            at = {int(jj): 1.0 for jj in keys}
        else:
            known = self.slam_known_t[k]
            first = np.searchsorted(self.slam_drift_key, keys)
            at = {int(jj): float(self.slam_known_t[f]) for jj, f in zip(keys, first)}
        order = np.argsort(known, kind="stable")
        known, H, e2, sp = known[order], H[order], e2[order], sp[order]
        c = {name: np.cumsum(v) for name, v in (("n1", sp == 1.0), ("n2", sp == 2.0), ("h", H), ("hh", H * H),
                                                 ("e", e2), ("he", H * e2))}
        out = {}
        for jj in keys.tolist():
            m = int(np.searchsorted(known, at[jj], side="right"))
            if m == 0 or c["n1"][m - 1] < 20 or c["n2"][m - 1] < 20:
                out[jj] = 0.0
                continue
            sh, shh, se, she = c["h"][m - 1], c["hh"][m - 1], c["e"][m - 1], c["he"][m - 1]
            slope = (m * she - sh * se) / max(m * shh - sh * sh, 1e-300)
            out[jj] = float(np.sqrt(max(slope - q_gyro, 0.0)))
        return out

    def slam_dR_from_bias(self, bias):
        """δR from the keyframe to each SLAM time with bias (3,) or (K, 3)."""
        bias = np.broadcast_to(np.asarray(bias, float), (self.n_kf, 3))
        Q = self.interval_rotations(bias) if not np.allclose(bias, self.bias_rest) else self.interval_q
        k, j, jj = self.slam_kf, self._slam_j, self._slam_jj
        frac = (self.slam_t - self.t[j])[:, None]
        q = rot.mul(Q[k, jj], rot.exp((self.gyr[j] - bias[k]) * frac))
        self.slam_dR = fx.mat(q)

    # ------------------------------------------------------------------ initial guesses
    def initial_orientation(self, a_b: np.ndarray, m_b: np.ndarray | None) -> np.ndarray:
        """TRIAD from the accelerometer (up) and the magnetometer's heading (or heading 0)."""
        up_b = a_b / np.linalg.norm(a_b)
        # rotation taking up_b to the nav up
        R = _align(up_b, self.up)
        if m_b is not None:
            psi = fx.heading_of(R, m_b)
            R = rot.z_rotation_matrix(self.psi_ref - psi) @ R
        return R

    def initial_guess(self) -> np.ndarray:
        """Keyframe orientations (K, 3, 3): gyro propagation with small accelerometer and
        magnetometer corrections (a complementary filter over the keyframes; causal). With the
        magnetometer gate on, the tilt-only pass gives the reference dip (the median over the
        sequence) and the gate of each keyframe's field.

        The magnetometer's corrections turn about the navigation vertical, which the tilt
        corrections commute with (a turn about the vertical leaves ``up`` and the tilt error in
        place), so the filter is ``Rz(ψ_k)·T_k``: T_k the tilt-only pass, ψ_k a scalar heading
        recursion on the headings of the fields ``T_k·m_k`` (the same values as the two corrections
        applied in turn, to rounding)."""
        T = self._tilt_pass()
        if not self.use_mag:
            return T
        ka = np.flatnonzero(self.mag_aiding)
        gate = None
        if self.p.mag_gate_norm or self.p.mag_gate_dip_rad:
            self.mag_dip_ref = float(np.median(self.mag_dip(T[ka], ka)))
            gate = np.zeros(self.n_kf, bool)
            gate[ka] = self.mag_gate(T[ka], ka)
        psi = self._heading_pass(T, gate)
        c, s = np.cos(psi), np.sin(psi)
        Rz = np.zeros((self.n_kf, 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        return Rz @ T

    def _tilt_pass(self) -> np.ndarray:
        """The filter without the magnetometer (heading 0 at the first keyframe): (K, 3, 3). Plain
        floats in the loop (quaternions): a numpy call per 3-vector costs more than its arithmetic."""
        K, g = self.n_kf, float(self.p.init_gain)
        q0 = rot.from_matrix(self.initial_orientation(self.kf_grav[0], None))
        acc_ok = (np.abs(self.kf_acc_norm - G) < 0.1 * G).tolist()
        acc_u = (self.kf_grav / np.linalg.norm(self.kf_grav, axis=1, keepdims=True)).tolist()
        steps = self.kf_step_q.tolist()
        ux, uy, uz = (float(v) for v in self.up)
        every = self.aid_every
        out = np.empty((K, 4))
        w, x, y, z = (float(v) for v in q0)
        out[0] = w, x, y, z
        rows = [None] * K
        for k in range(1, K):
            dw, dx, dy, dz = steps[k - 1]
            w, x, y, z = (w * dw - x * dx - y * dy - z * dz, w * dx + x * dw + y * dz - z * dy,
                          w * dy - x * dz + y * dw + z * dx, w * dz + x * dy - y * dx + z * dw)
            if k % every == 0 and acc_ok[k]:
                vx, vy, vz = acc_u[k]
                # a = R(q)·v: t = 2 (q_v × v), a = v + w t + q_v × t
                tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
                ax_, ay_, az_ = (vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz,
                                 vz + w * tz + x * ty - y * tx)
                # the turn taking a towards up by the gain's share of the angle between them
                cx, cy, cz = ay_ * uz - az_ * uy, az_ * ux - ax_ * uz, ax_ * uy - ay_ * ux
                sn = math.sqrt(cx * cx + cy * cy + cz * cz)
                if sn > 1e-12:
                    half = 0.5 * g * math.atan2(sn, ax_ * ux + ay_ * uy + az_ * uz)
                    cw, k_ = math.cos(half), math.sin(half) / sn
                    cx, cy, cz = k_ * cx, k_ * cy, k_ * cz
                    w, x, y, z = (cw * w - cx * x - cy * y - cz * z, cw * x + cx * w + cy * z - cz * y,
                                  cw * y - cx * z + cy * w + cz * x, cw * z + cx * y - cy * x + cz * w)
            rows[k] = (w, x, y, z)
        if K > 1:
            out[1:] = rows[1:]
        return fx.mat(out)

    def _heading_pass(self, T: np.ndarray, gate) -> np.ndarray:
        """ψ_k (K,): the heading corrections of the filter on the tilt-only pass ``T``: the first
        measured field sets ψ_0, each aiding keyframe (its field measured and passing the gate)
        turns it by the gain's share of the heading error ``ψ_ref − (ψ + heading of T_k·m_k)``."""
        K, g = self.n_kf, float(self.p.init_gain)
        phi = fx.heading_of(T, self.kf_mag).tolist()
        k_m = int(np.argmax(self.kf_mag_count > 0))
        # heading from the first measured field (at rest: the first keyframe's orientation)
        psi = float(self.psi_ref - fx.heading_of(T[0], self.kf_mag[k_m])) if self.kf_mag_count[k_m] else 0.0
        use = self.mag_aiding if gate is None else self.mag_aiding & gate  # (aiding: every aid_every-th)
        use = use.tolist()
        ref, two_pi = float(self.psi_ref), 2 * math.pi
        out = [psi] * K
        for k in range(1, K):
            if use[k]:
                psi += g * ((ref - psi - phi[k] + math.pi) % two_pi - math.pi)
            out[k] = psi
        return np.array(out)

    # the hand-eye initialisation (fgfusion/graph/handeye.py)
    def slam_imu_at(self, Xk: np.ndarray, sel=slice(None)) -> np.ndarray:
        return Xk[self.slam_kf[sel]] @ self.slam_dR[sel]

    def handeye(self, Xk: np.ndarray, upto_t: float | None = None, segments: dict | None = None,
                mount_required: bool = False, tilts: dict | None = None):
        return handeye.initial_alignment(self, Xk, upto_t, segments, mount_required, tilts)


def whitening(cov: np.ndarray, label: str = "covariance", index: np.ndarray | None = None,
              t: np.ndarray | None = None) -> np.ndarray:
    """W with W Σ Wᵀ = I for each Σ of ``cov`` (n, 3, 3): the inverse of its Cholesky factor.
    Where every Σ is diagonal (the rest's jitter with no clock-offset term: the simulator's poses)
    W = diag(1/√σ²), the numbers LAPACK's Cholesky and inverse give there, without their
    per-matrix calls (6 M instructions for sim:thesis's 954 poses). A Σ that is not positive
    definite (a variance of exactly 0: W would be infinite) is refused, naming ``label`` and the
    sample (``index``: each row's sample number, default the row; ``t``: each row's time, s)."""
    cov = np.asarray(cov, float)
    if (cov[:, [0, 0, 1, 1, 2, 2], [1, 2, 0, 2, 0, 1]] == 0.0).all():
        var = np.diagonal(cov, axis1=1, axis2=2)
        bad = ~(var > 0.0).all(axis=1)
        if bad.any():
            _not_positive_definite(cov, int(np.flatnonzero(bad)[0]), label, index, t)
        W = np.zeros_like(cov)
        for i in range(3):
            W[:, i, i] = 1.0 / np.sqrt(var[:, i])
        return W
    try:
        L = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        for r in range(len(cov)):  # (the error path only: which one)
            try:
                np.linalg.cholesky(cov[r])
            except np.linalg.LinAlgError:
                _not_positive_definite(cov, r, label, index, t)
        raise
    return np.linalg.inv(L)


def _not_positive_definite(cov: np.ndarray, r: int, label: str, index: np.ndarray | None,
                           t: np.ndarray | None) -> None:
    at = f"sample {r if index is None else int(index[r])}" + ("" if t is None else f" (t = {float(t[r]):.3f} s)")
    raise ValueError(f"{label}: not positive definite at {at}: variances {np.diagonal(cov[r]).tolist()} rad², "
                     f"eigenvalues {np.linalg.eigvalsh(cov[r]).tolist()}; a pose needs an uncertainty > 0 "
                     "about every axis")


def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    return rot.exp_matrix(np.asarray(axis) * angle)


def _align(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector u to unit vector v."""
    ax = np.cross(u, v)
    s, c = np.linalg.norm(ax), float(u @ v)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
        ax = np.cross(u, perp)
        return _rot_about(ax / np.linalg.norm(ax), np.pi)
    return _rot_about(ax / s, np.arctan2(s, c))
