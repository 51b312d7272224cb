"""The attitude factor graph and its three solvers behind one call, :func:`smooth`.

Variables: ``X_k`` (Rot3, IMU body -> nav) at keyframes every ``keyframe_every`` IMU samples;
gyro bias keys ``B_j`` (a random walk, one key per ``bias_every_s``, or one constant key);
``A = R_nav_slam`` and ``C = R_imu_cam`` (Rot3) when a SLAM stream is used.
Factors: ``AHRSFactor`` (gyro preintegration) between consecutive keyframes; bias
``BetweenFactorPoint3``; gravity direction ``AttitudeFactorRot3`` (Huber; σ grows with ||f| − g|);
heading-only magnetometer and SLAM orientation factors, linearised (factors.py) and re-linearised
by the batch solver's outer loop; loose priors on the first bias (the rest-window mean) and on
A and C (their hand-eye initial guesses); a heading prior on X_0 when nothing else observes
heading (no magnetometer: the heading is then *free*, fixed by that prior, and reported so).

Measurements that arrive between keyframes are moved to the keyframe with the gyro: the
accelerometer and magnetometer samples of the interval (t_{k-1}, t_k] are rotated into X_k's
frame and averaged (causal), a SLAM sample at t_s in [t_k, t_{k+1}) is attached to X_k through
the gyro rotation δR from t_k to t_s.

Output at the IMU rate: between keyframes the bias-corrected gyro is integrated from the keyframe
(exact step, thesis 3.24–3.30); the 3×3 covariance (right perturbation, rad²) is the keyframe's,
propagated with the gyro noise.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, X

from .. import rotations as rot
from ..types import OrientationTrack, Sequence
from . import factors as fx
from .params import Characterisation, SmootherParams, characterise, declination_rad

log = logging.getLogger(__name__)

KEY_A = gtsam.symbol("a", 0)
KEY_C = gtsam.symbol("c", 0)  # the camera-to-IMU mount (C_0); later C_j carry the SLAM drift


def ckey(j: int) -> int:
    return gtsam.symbol("c", int(j))


def akey(j: int) -> int:
    """A_j: the SLAM-world -> nav rotation, one key per drift segment linked by a very stiff walk,
    so that no variable touches every SLAM factor (a global key made iSAM2's per-update cost
    grow with the history)."""
    return gtsam.symbol("a", int(j))
G = 9.80665


@dataclass
class SmootherResult:
    """Everything :func:`smooth` estimated. ``track`` is what the bench methods return."""

    track: OrientationTrack
    mode: str
    keyframe_t: np.ndarray
    keyframe_quat_wxyz: np.ndarray          # as reported by the mode (batch: smoothed; online: causal)
    keyframe_cov: np.ndarray | None
    keyframe_bias_rad_s: np.ndarray
    final_keyframe_quat_wxyz: np.ndarray    # the solver's final estimate of every keyframe
    final_bias_rad_s: np.ndarray            # final estimate per keyframe
    q_nav_slam_wxyz: np.ndarray | None      # final estimates of the alignment rotations
    q_imu_cam_wxyz: np.ndarray | None
    align_cov: dict = field(default_factory=dict)
    mag_inclination_rad: float | None = None
    mag_declination_rad: float | None = None
    heading_free: bool = False
    characterisation: Characterisation | None = None
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- preprocessing

class Problem:
    """Everything about a sequence that every solver shares (vectorised numpy)."""

    def __init__(self, seq: Sequence, p: SmootherParams, causal: bool = False):
        self.causal = bool(causal)  # online modes: measurements use no sample after t_k
        p = p.resolved(seq)  # the profile's defaults ("auto": "real" unless meta holds "sim")
        self.seq, self.p = seq, p
        imu = seq.imu
        self.t, self.gyr = imu.t, imu.gyr
        if p.gyro_interval == "backward":
            # sample i's rate covers (t_{i-1}, t_i] (as VQF and BROAD's example code integrate it:
            # q_i includes ω_i); the integrator steps [t_i, t_{i+1}] with self.gyr[i], so shift
            self.gyr = np.vstack([imu.gyr[1:], imu.gyr[-1:]])
        n_imu = len(imu)
        if n_imu < 2:
            raise ValueError(f"{seq.name}: imu has {n_imu} sample(s); the smoother needs at least 2")
        self.char = characterise(seq, p)
        self.acc = imu.acc - self.char.acc_offset_m_s2
        self.use_mag = bool(p.use_mag and imu.mag is not None)
        self.use_slam = bool(p.use_slam and seq.slam is not None and len(seq.slam) > 0)
        self.up = fx.up_vector(seq.nav_frame)
        self.decl = declination_rad(seq, p) if self.use_mag else None
        self.psi_ref = fx.heading_reference(seq.nav_frame, self.decl) if self.use_mag else 0.0
        dt = np.diff(self.t)
        self.dt = np.append(dt, np.median(dt))
        self.b0 = self.char.gyro_bias_rad_s.copy()
        gs = self.char.gyro_sigma_rad_s if p.gyro_sigma_rad_s is None else np.full(3, p.gyro_sigma_rad_s)
        self.gyro_cov_ct = np.diag(gs**2 * float(np.median(dt)))  # continuous time, rad²/s
        n = int(p.keyframe_every)
        self.n = n
        self.kf = np.arange(0, n_imu, n)
        self.K = len(self.kf)
        self.tk = self.t[self.kf]
        self._segments(self.b0)
        self._keyframe_measurements()
        # bias keys
        if p.bias_model == "constant":
            self.bias_of_kf = np.zeros(self.K, int)
        else:
            self.bias_of_kf = np.floor((self.tk - self.tk[0]) / p.bias_every_s + 1e-9).astype(int)
        if self.use_slam:
            self._slam_measurements()

    # the rotation from keyframe k to each sample of its segment, with bias b (3,) or (K, 3)
    def segment_rotations(self, bias: np.ndarray) -> np.ndarray:
        n, K, N = self.n, self.K, len(self.t)
        bias = np.broadcast_to(np.asarray(bias, float), (K, 3))
        Q = np.zeros((K, n + 1, 4))
        Q[:, 0, 0] = 1.0
        for j in range(n):
            idx = self.kf + j
            ok = idx < N
            idx_c = np.minimum(idx, N - 1)
            step = rot.exp((self.gyr[idx_c] - bias) * self.dt[idx_c][:, None])
            nxt = rot.mul(Q[:, j], step)
            Q[:, j + 1] = np.where(ok[:, None], nxt, Q[:, j])
        return Q

    def _segments(self, bias):
        self.Q = self.segment_rotations(bias)
        self.dRk = self.Q[:, -1]  # keyframe k -> k+1 (the last one is unused)

    def _keyframe_measurements(self):
        """Average acc (and mag) over (t_{k-1}, t_k] in X_k's frame (causal)."""
        n, K, N = self.n, self.K, len(self.t)
        acc_sum = np.zeros((K, 3))
        mag_sum = np.zeros((K, 3))
        cnt = np.zeros(K)
        accn_sum = np.zeros(K)
        accd_sum = np.zeros(K)  # Σ ||f_i| − g|
        gyrn_sum = np.zeros(K)  # Σ |ω_i − b0|
        mag = self.seq.imu.mag
        acc_sum[0] = self.acc[0]
        accn_sum[0] = np.linalg.norm(self.acc[0])
        accd_sum[0] = abs(accn_sum[0] - G)
        gyrn_sum[0] = np.linalg.norm(self.gyr[0] - self.b0)
        cnt[0] = 1
        if mag is not None:
            mag_sum[0] = mag[0]
        # sample kf[k-1] + j (j = 1..n) lies in (t_{k-1}, t_k]; its rotation into X_k's frame is
        # dR_{k-1}ᵀ · Q[k-1, j]
        dRinv = rot.conj(self.Q[:-1, -1])
        for j in range(1, n + 1):
            idx = self.kf[:-1] + j
            ok = idx < N
            if not ok.any():
                continue
            rq = rot.mul(dRinv, self.Q[:-1, j])
            ic = np.minimum(idx, N - 1)
            a = rot.rotate(rq, self.acc[ic])
            acc_sum[1:][ok] += a[ok]
            an = np.linalg.norm(self.acc[ic], axis=1)
            accn_sum[1:][ok] += an[ok]
            accd_sum[1:][ok] += np.abs(an - G)[ok]
            gyrn_sum[1:][ok] += np.linalg.norm(self.gyr[ic] - self.b0, axis=1)[ok]
            if mag is not None:
                mag_sum[1:][ok] += rot.rotate(rq, mag[ic])[ok]
            cnt[1:][ok] += 1
        # aiding keyframes (accelerometer and magnetometer factors) at ~10 Hz whatever the keyframe
        # rate: each one averages the samples of its last `m` keyframe intervals, moved into its
        # frame by the gyro (fewer, equally informative factors when keyframes are dense)
        dt_kf = float(np.median(np.diff(self.tk))) if K > 1 else 0.1
        m = int(self.p.aiding_every) if self.p.aiding_every else max(1, int(round(0.1 / max(dt_kf, 1e-9))))
        self.aid_every = m
        if m > 1:
            dR = fx.mat(self.Q[:, -1])
            sums = [acc_sum.copy(), mag_sum.copy()]
            cnt0, accn0, accd0, gyrn0 = cnt.copy(), accn_sum.copy(), accd_sum.copy(), gyrn_sum.copy()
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
            acc_sum, mag_sum = sums
        self.aid = (np.arange(K) % m) == 0
        self.kf_count = cnt
        self.kf_acc = acc_sum / cnt[:, None]
        self.kf_acc_norm = accn_sum / cnt
        self.kf_acc_absdev = accd_sum / cnt
        self.kf_gyr_norm = gyrn_sum / cnt
        self.kf_mag = mag_sum / cnt[:, None] if mag is not None else None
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
            self.mag_norm_ref = float(np.median(self.mag_norm[self.aid]))
            self.mag_dip_ref = None  # set from the tilt-only initial guess (initial_guess)

    def _gravity_window(self, var_perp: np.ndarray) -> None:
        """Gravity directions from a long centred window (``gravity_window_s``): the specific force
        rotated by the gyro into X_k's frame and integrated, ``F_k = Σ_i δR_ki f_i Δt_i``. In the
        navigation frame ``X_k F_k = T·up_g + (v(t_b) − v(t_a))``: the linear accelerations
        integrate to a velocity change, bounded for a hand-held or walking sensor, whereas over a
        short window (or one sample) they may be several g. σ: the accelerometer noise, the floor,
        the velocity change (√2·σ_v / (g·T)) and the gyro's scale error over the rotation from t_k."""
        p, n, N = self.p, self.n, len(self.t)
        K = self.K
        dR = fx.mat(self.dRk)
        P = np.empty((K, 3, 3))
        P[0] = np.eye(3)
        for k in range(1, K):
            P[k] = P[k - 1] @ dR[k - 1]
        i = np.arange(N)
        k_of = np.minimum(i // n, K - 1)
        W = P[k_of] @ fx.mat(self.Q[k_of, i - self.kf[k_of]])
        f = np.einsum("nij,nj->ni", W, self.acc * self.dt[:, None])
        S = np.vstack([np.zeros(3), np.cumsum(f, axis=0)])
        wsum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(self.gyr - self.b0, axis=1) * self.dt)])
        Tw = float(p.gravity_window_s)
        if self.causal:  # online modes: the window ends at t_k (no sample from the future)
            a = np.searchsorted(self.t, self.tk - Tw, side="left")
            b = np.searchsorted(self.t, self.tk, side="right")
        else:
            a = np.searchsorted(self.t, self.tk - 0.5 * Tw, side="left")
            b = np.searchsorted(self.t, self.tk + 0.5 * Tw, side="right")
        F = np.einsum("kji,kj->ki", P, S[b] - S[a])
        T = np.maximum(self.t[b - 1] - self.t[a] + self.dt[b - 1], 1e-9)
        ns = (b - a).astype(float)
        self.kf_grav = F / T[:, None]
        # mean rotation between t_k and the window's samples ≈ a quarter (centred) or half
        # (trailing) of the window's turn
        turn = (0.5 if self.causal else 0.25) * (wsum[b] - wsum[a])
        sv = float(p.gravity_velocity_sigma_m_s or 0.0)
        self.grav_sigma = (np.sqrt(var_perp / G**2 / ns + p.gravity_floor_rad**2 + (np.sqrt(2) * sv / (G * T)) ** 2)
                           + float(p.gyro_scale_sigma or 0.0) * turn)

    def mag_dip(self, R: np.ndarray, ks) -> np.ndarray:
        """The measured field's angle below the horizontal (rad) at orientations R of keyframes ks."""
        h = np.einsum("kij,kj->ki", R, self.kf_mag[ks])
        return np.arcsin(np.clip(h @ (-self.up) / np.maximum(np.linalg.norm(h, axis=1), 1e-12), -1, 1))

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

    def mag_sigma_at(self, R: np.ndarray, ks=None) -> np.ndarray:
        """Heading σ (rad) at orientations R of keyframes ks: the field's noise across its
        horizontal direction over its horizontal magnitude."""
        ks = np.arange(self.K) if ks is None else np.asarray(ks)
        h = np.einsum("kij,kj->ki", R, self.kf_mag[ks])
        w = np.cross(self.up, h)
        hxy = np.linalg.norm(w, axis=1)
        wb = np.einsum("kji,kj->ki", R, w / np.maximum(hxy, 1e-12)[:, None])
        var = (wb**2) @ self.mag_var
        return (np.sqrt(var / np.maximum(hxy, 1e-12) ** 2 / self.kf_count[ks] + self.p.mag_floor_rad**2)
                + float(self.p.mag_gyro_gain or 0.0) * self.kf_gyr_norm[ks])

    def _slam_measurements(self):
        slam = self.seq.slam
        ts = slam.t
        ok = (ts >= self.t[0]) & (ts <= self.t[-1])
        if slam.valid is not None:
            ok &= slam.valid
        self.slam_idx = np.flatnonzero(ok)
        ts = ts[ok]
        j = np.clip(np.searchsorted(self.t, ts, side="right") - 1, 0, len(self.t) - 1)
        k = np.minimum(j // self.n, self.K - 1)
        jj = j - self.kf[k]
        self.slam_t = ts
        self.slam_kf = k
        p = self.p
        if p.slam_drift_rad_per_sqrt_s > 0 and len(ts):
            self.slam_cseg = np.floor((ts - ts[0]) / p.slam_drift_every_s + 1e-9).astype(int)
        else:
            self.slam_cseg = np.zeros(len(ts), int)
        self._slam_j, self._slam_jj = j, jj
        self.slam_Z = fx.mat(slam.quat_wxyz[ok])
        if self.p.slam_cov == "reported" and slam.cov is not None:
            cov = slam.cov[ok].copy()
        else:
            # jitter at rest: the spread of the SLAM's relative rotation over the rest window
            rest = ts <= self.t[0] + self.char.window_s
            if rest.sum() >= 5:
                q = slam.quat_wxyz[ok][rest]
                d = rot.log(rot.mul(rot.conj(rot.average(q)), q))
                var = np.maximum(d.var(axis=0), self.p.slam_floor_rad**2)
            else:
                var = np.full(3, (0.5 * np.pi / 180) ** 2)
            cov = np.broadcast_to(np.diag(var), (len(ts), 3, 3)).copy()
        cov += np.eye(3) * self.p.slam_floor_rad**2
        L = np.linalg.cholesky(cov)
        self.slam_W = np.linalg.inv(L)  # whitening: W Σ Wᵀ = I
        self.slam_dR_from_bias(self.b0)

    def slam_dR_from_bias(self, bias):
        """δR from the keyframe to each SLAM time with bias (3,) or (K, 3)."""
        bias = np.broadcast_to(np.asarray(bias, float), (self.K, 3))
        Q = self.segment_rotations(bias) if not np.allclose(bias, self.b0) else self.Q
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
            R = _rz(self.psi_ref - psi) @ R
        return R

    def initial_guess(self) -> np.ndarray:
        """Keyframe orientations (K, 3, 3): gyro propagation with small accelerometer and
        magnetometer corrections (a complementary filter over the keyframes; causal). With the
        magnetometer gate on, a tilt-only pass first gives the reference dip (the median over the
        sequence) and the gate of each keyframe's field."""
        gate = None
        if self.use_mag and (self.p.mag_gate_norm or self.p.mag_gate_dip_rad):
            R1 = self._initial_guess(False, None)
            ka = np.flatnonzero(self.aid)
            self.mag_dip_ref = float(np.median(self.mag_dip(R1[ka], ka)))
            gate = np.zeros(self.K, bool)
            gate[ka] = self.mag_gate(R1[ka], ka)
        return self._initial_guess(self.use_mag, gate)

    def _initial_guess(self, use_mag: bool, gate) -> np.ndarray:
        K, g = self.K, self.p.init_gain
        dR = fx.mat(self.dRk)
        out = np.empty((K, 3, 3))
        mag = self.kf_mag if use_mag else None
        R = self.initial_orientation(self.kf_grav[0], None if mag is None else mag[0])
        out[0] = R
        up = self.up
        acc_ok = np.abs(self.kf_acc_norm - G) < 0.1 * G
        acc_u = self.kf_grav / np.linalg.norm(self.kf_grav, axis=1, keepdims=True)
        psi_ref = self.psi_ref
        # corrections at the aiding keyframes (~10 Hz; the gain is per correction)
        every = self.aid_every
        for k in range(1, K):
            R = R @ dR[k - 1]
            if k % every:
                out[k] = R
                continue
            if acc_ok[k]:
                a = R @ acc_u[k]
                ax = np.array([a[1] * up[2] - a[2] * up[1], a[2] * up[0] - a[0] * up[2], a[0] * up[1] - a[1] * up[0]])
                s = math.sqrt(ax @ ax)
                if s > 1e-12:
                    R = rot.exp_matrix(ax * (g * math.atan2(s, a @ up) / s)) @ R
            if mag is not None and (gate is None or gate[k]):
                h = R @ mag[k]
                e = (psi_ref - math.atan2(h[1], h[0]) + math.pi) % (2 * math.pi) - math.pi
                c, s_ = math.cos(g * e), math.sin(g * e)
                R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]) @ R
            out[k] = R
        return out

    def slam_rotated(self, s0: int, s1: int) -> bool:
        """Has the camera turned enough between SLAM samples s0..s1 for a hand-eye solution?"""
        Z = self.slam_Z[s0:s1 + 1]
        ang = np.arccos(np.clip(0.5 * (np.einsum("ji,kji->k", Z[0], Z) - 1.0), -1.0, 1.0))
        return bool(ang.max() > 2 * self.p.handeye_min_rotation_rad)

    def slam_imu_at(self, Xk: np.ndarray, sel=slice(None)) -> np.ndarray:
        return Xk[self.slam_kf[sel]] @ self.slam_dR[sel]

    def handeye(self, Xk: np.ndarray, upto_t: float | None = None):
        """Initial C (camera -> IMU) by Kabsch on rotation axes of relative rotations
        (``a_imu = C a_cam``), then A as the average of ``X C Z⁻¹``. Returns (A, C, ok)."""
        p = self.p
        sel = np.ones(len(self.slam_t), bool) if upto_t is None else self.slam_t <= upto_t
        idx = np.flatnonzero(sel)
        if len(idx) < 4:
            return None, None, False
        Rb = self.slam_imu_at(Xk, idx)
        Zc = self.slam_Z[idx]
        ts = self.slam_t[idx]
        ab, ac = [], []
        for lag_s in (0.5, 1.0, 2.0, 4.0):
            jn = np.searchsorted(ts, ts + lag_s)
            ok = jn < len(ts)
            i0, i1 = np.flatnonzero(ok), jn[ok]
            if len(i0) == 0:
                continue
            rb = fx._log(np.swapaxes(Rb[i0], 1, 2) @ Rb[i1])
            rc = fx._log(np.swapaxes(Zc[i0], 1, 2) @ Zc[i1])
            ang = np.linalg.norm(rb, axis=1)
            good = (ang > p.handeye_min_rotation_rad) & (ang < 2.5)
            ab.append(rb[good])
            ac.append(rc[good])
        if not ab:
            return None, None, False
        ab, ac = np.concatenate(ab), np.concatenate(ac)
        if len(ab) < 5:
            return None, None, False
        H = ac.T @ ab
        U, S, Vt = np.linalg.svd(H)
        if S[1] < 0.05 * S[0]:  # one rotation axis only: C is not determined
            return None, None, False
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        C = Vt.T @ D @ U.T
        qa = rot.from_matrix(Rb @ C @ np.swapaxes(Zc, 1, 2))
        A = fx.mat(rot.average(qa))
        return A, C, True


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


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


# ----------------------------------------------------------------------------- graph pieces

class GraphBuilder:
    """Creates the factors of the graph for keyframes and SLAM samples (shared by all solvers)."""

    def __init__(self, prob: Problem):
        self.prob = prob
        p = prob.p
        self.pre_params = gtsam.PreintegratedRotationParams()
        self.pre_params.setGyroscopeCovariance(prob.gyro_cov_ct)
        self.nref = gtsam.Unit3(prob.up)
        kern = gtsam.noiseModel.mEstimator.Cauchy if p.gravity_kernel == "cauchy" else gtsam.noiseModel.mEstimator.Huber
        self.huber_g = kern.Create(p.gravity_huber_k)
        self._pre_cache: dict = {}
        self.bias_keys = np.unique(prob.bias_of_kf)
        # gyro scale/misalignment error s·|ω|, correlated over ~1 s: added as the density
        # (s·|ω̄|)²·τ, τ = 1 s, over each keyframe interval (|ω̄| its mean rate), binned (2 %)
        if p.gyro_scale_sigma:
            n, N = prob.n, len(prob.t)
            w = np.zeros(prob.K)
            for j in range(n):
                idx = np.minimum(prob.kf + j, N - 1)
                w += np.linalg.norm(prob.gyr[idx] - prob.b0, axis=1)
            var_x = (p.gyro_scale_sigma * w / n) ** 2
            v0 = float(np.max(np.diag(prob.gyro_cov_ct)))
            self.pre_bin = np.round(np.log1p(var_x / v0) / 0.02).astype(int)
        else:
            self.pre_bin = np.zeros(prob.K, int)

    def _pre(self, b: int):
        if b == 0:
            return self.pre_params
        pp = self._pre_cache.get(b)
        if pp is None:
            pp = gtsam.PreintegratedRotationParams()
            pp.setGyroscopeCovariance(self.prob.gyro_cov_ct * float(np.exp(0.02 * b)))
            self._pre_cache[b] = pp
        return pp

    def ahrs(self, k: int) -> gtsam.AHRSFactor:
        """Gyro preintegration from keyframe k to k+1 (bias linearisation point: rest mean)."""
        prob = self.prob
        pim = gtsam.PreintegratedAhrsMeasurements(self._pre(int(self.pre_bin[k])), prob.b0)
        i0, i1 = prob.kf[k], prob.kf[k + 1]
        for i in range(i0, i1):
            pim.integrateMeasurement(prob.gyr[i], float(prob.dt[i]))
        return gtsam.AHRSFactor(X(k), X(k + 1), B(int(prob.bias_of_kf[k])), pim)

    def gravity(self, k: int) -> gtsam.AttitudeFactorRot3:
        prob = self.prob
        model = gtsam.noiseModel.Robust.Create(
            self.huber_g, gtsam.noiseModel.Isotropic.Sigma(2, float(prob.grav_sigma[k])))
        return gtsam.AttitudeFactorRot3(X(k), self.nref, model, gtsam.Unit3(prob.kf_grav[k]))

    def bias_prior(self, j: int) -> gtsam.PriorFactorPoint3:
        return gtsam.PriorFactorPoint3(B(j), self.prob.b0,
                                       gtsam.noiseModel.Isotropic.Sigma(3, self.prob.p.bias_prior_sigma_rad_s))

    def bias_between(self, j0: int, j1: int) -> gtsam.BetweenFactorPoint3:
        p = self.prob.p
        s = p.bias_walk_rad_s_per_sqrt_s * np.sqrt(max(j1 - j0, 1) * p.bias_every_s)
        return gtsam.BetweenFactorPoint3(B(j0), B(j1), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, s))

    def align_prior(self, key: int, R: np.ndarray) -> gtsam.PriorFactorRot3:
        return gtsam.PriorFactorRot3(key, fx.rot3(R), gtsam.noiseModel.Isotropic.Sigma(3, self.prob.p.align_prior_sigma_rad))

    def heading_prior(self, k: int, R: np.ndarray, sigma: float = 1e-3) -> gtsam.LinearContainerFactor:
        v = gtsam.Values()
        v.insert(X(k), fx.rot3(R))
        return fx.whitened_linear_factor([X(k)], [R[2, :][None, :]], np.zeros(1), np.array([[1.0 / sigma]]), v)

    def mag_factors(self, ks: np.ndarray, R: np.ndarray, weights: bool = True) -> list:
        """Linearised heading factors for keyframes ``ks`` at orientations R (len(ks), 3, 3)."""
        prob = self.prob
        r0, J = fx.heading_residual_jacobian(R, prob.kf_mag[ks], prob.psi_ref)
        sig = prob.mag_sigma_at(R, ks)
        p = prob.p
        if not weights:
            w = np.ones(len(ks))
        elif p.mag_kernel == "cauchy":
            w = fx.cauchy_weight(np.abs(r0) / sig, p.mag_huber_k)
        else:
            w = fx.huber_weight(np.abs(r0) / sig, p.mag_huber_k)
        if p.mag_gate_norm or p.mag_gate_dip_rad:
            w = np.where(prob.mag_gate(R, ks), w, 1e-12)
        out = []
        for i, k in enumerate(ks):
            v = gtsam.Values()
            v.insert(X(int(k)), fx.rot3(R[i]))
            out.append(fx.whitened_linear_factor([X(int(k))], [J[i]], r0[i:i + 1],
                                                 np.array([[np.sqrt(w[i]) / sig[i]]]), v))
        return out

    def slam_factors(self, ss: np.ndarray, Xk: np.ndarray, As: dict, Cs: dict) -> list:
        """Linearised SLAM factors for SLAM samples ``ss`` at keyframe orientations Xk (len(ss), 3, 3),
        and the alignment rotations ``As``, ``Cs`` {segment: (3, 3)}."""
        prob = self.prob
        cseg = prob.slam_cseg[ss]
        C = np.array([Cs[int(j)] for j in cseg])
        A = np.array([As[int(j)] for j in cseg])
        r0, JX, JA, JC = fx.slam_residual_jacobians(Xk, prob.slam_dR[ss], A, C, prob.slam_Z[ss])
        W = prob.slam_W[ss]
        e = np.linalg.norm(np.einsum("mij,mj->mi", W, r0), axis=1)
        w = np.sqrt(fx.huber_weight(e, prob.p.slam_huber_k))
        rA = {j: fx.rot3(a) for j, a in As.items()}
        rC = {j: fx.rot3(c) for j, c in Cs.items()}
        out = []
        for i, s in enumerate(ss):
            k = int(prob.slam_kf[s])
            j = int(cseg[i])
            v = gtsam.Values()
            v.insert(X(k), fx.rot3(Xk[i]))
            v.insert(akey(j), rA[j])
            v.insert(ckey(j), rC[j])
            out.append(fx.whitened_linear_factor([X(k), akey(j), ckey(j)], [JX[i], JA[i], JC[i]], r0[i],
                                                 w[i] * W[i], v))
        return out

    def drift_between(self, j0: int, j1: int) -> list:
        """The camera-side drift walk C_j0 -> C_j1 and the (stiff) A_j0 -> A_j1 link."""
        p = self.prob.p
        dt = max(j1 - j0, 1) * p.slam_drift_every_s
        sig_c = p.slam_drift_rad_per_sqrt_s * np.sqrt(dt)
        sig_a = p.nav_slam_walk_rad_per_sqrt_s * np.sqrt(dt)
        return [gtsam.BetweenFactorRot3(ckey(j0), ckey(j1), gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(3, sig_c)),
                gtsam.BetweenFactorRot3(akey(j0), akey(j1), gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(3, sig_a))]


def _rot_matrices(values: gtsam.Values, keys) -> np.ndarray:
    return np.array([values.atRot3(k).matrix() for k in keys])


def _bias_per_kf(values: gtsam.Values, prob: Problem) -> np.ndarray:
    uniq = np.unique(prob.bias_of_kf)
    vals = {int(j): np.asarray(values.atPoint3(B(int(j)))) for j in uniq}
    return np.array([vals[int(j)] for j in prob.bias_of_kf])


def _inclination(prob: Problem, R: np.ndarray) -> float | None:
    """Field inclination (rad, positive down) from the solution: the measured field's angle
    below the horizontal, averaged over quasi-static keyframes."""
    if not prob.use_mag:
        return None
    h = np.einsum("kij,kj->ki", R[prob.aid], prob.kf_mag[prob.aid])
    down = -prob.up
    inc = np.arctan2(h @ down, np.linalg.norm(h - np.outer(h @ down, down), axis=1))
    quiet = np.abs(prob.kf_acc_norm[prob.aid] - G) < 0.02 * G
    return float(np.median(inc[quiet] if quiet.sum() > 10 else inc))


# ----------------------------------------------------------------------------- batch

def _lm_params(p: SmootherParams) -> gtsam.LevenbergMarquardtParams:
    lm = gtsam.LevenbergMarquardtParams()
    lm.setOrderingType("METIS")  # the default ordering crashed near 100k states (DESIGN.md)
    lm.setMaxIterations(int(p.lm_max_iterations))
    lm.setRelativeErrorTol(1e-7)
    lm.setAbsoluteErrorTol(1e-9)
    return lm


def _batch(prob: Problem, timings: dict) -> dict:
    p = prob.p
    gb = GraphBuilder(prob)
    t0 = time.perf_counter()
    R0 = prob.initial_guess()
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(prob.K):
        values.insert(X(k), fx.rot3(R0[k]))
    for j in gb.bias_keys:
        values.insert(B(int(j)), prob.b0)
    for k in range(prob.K - 1):
        graph.add(gb.ahrs(k))
    for k in np.flatnonzero(prob.aid):
        graph.add(gb.gravity(int(k)))
    graph.add(gb.bias_prior(int(gb.bias_keys[0])))
    for j0, j1 in zip(gb.bias_keys[:-1], gb.bias_keys[1:]):
        graph.add(gb.bias_between(int(j0), int(j1)))
    A = C = None
    use_slam = prob.use_slam
    if use_slam:
        A, C, ok = prob.handeye(R0)
        if not ok:
            log.warning("%s: too little rotation to initialise the camera-to-IMU rotation; "
                        "SLAM factors dropped", prob.seq.name)
            use_slam = False
    heading_free = not prob.use_mag  # without a magnetometer the nav heading is a gauge freedom
    if heading_free:
        graph.add(gb.heading_prior(0, R0[0]))
    if use_slam:
        cks = np.unique(prob.slam_cseg)
        for j in cks:
            values.insert(akey(int(j)), fx.rot3(A))
            values.insert(ckey(int(j)), fx.rot3(C))
        graph.add(gb.align_prior(akey(int(cks[0])), A))
        graph.add(gb.align_prior(ckey(int(cks[0])), C))
        for j0, j1 in zip(cks[:-1], cks[1:]):
            for f in gb.drift_between(int(j0), int(j1)):
                graph.add(f)
    timings["build_s"] = time.perf_counter() - t0

    lin_start = graph.size()
    kall = np.arange(prob.K)
    sall = np.arange(len(prob.slam_t)) if use_slam else np.zeros(0, int)
    lm = _lm_params(p)
    t0 = time.perf_counter()
    iters = []
    for it in range(max(1, int(p.n_outer))):
        Rk = _rot_matrices(values, [X(int(k)) for k in kall])
        lin = []
        if prob.use_mag:
            ka = kall[prob.aid]
            lin += gb.mag_factors(ka, Rk[ka])
        if use_slam:
            bias_k = _bias_per_kf(values, prob)
            prob.slam_dR_from_bias(bias_k)
            segs = [int(j) for j in np.unique(prob.slam_cseg)]
            As = {j: values.atRot3(akey(j)).matrix() for j in segs}
            Cs = {j: values.atRot3(ckey(j)).matrix() for j in segs}
            lin += gb.slam_factors(sall, Rk[prob.slam_kf], As, Cs)
        if it == 0:
            for f in lin:
                graph.add(f)
        else:
            for i, f in enumerate(lin):
                graph.replace(lin_start + i, f)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
        new = opt.optimize()
        iters.append(opt.iterations())
        change = max(np.max(rot.angle_between(rot.from_matrix(Rk), rot.from_matrix(
            _rot_matrices(new, [X(int(k)) for k in kall])))), 0.0)
        values = new
        if change < 1e-6 and it > 0:
            break
    timings["solve_s"] = time.perf_counter() - t0
    return {"values": values, "graph": graph, "use_slam": use_slam, "heading_free": heading_free,
            "info": {"lm_iterations": iters, "outer": len(iters)}}


def _marginals_bayes_tree(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys) -> list:
    """Marginal covariances from one METIS-ordered multifrontal elimination (scales to 100k keys,
    where ``gtsam.Marginals`` crashed — DESIGN.md)."""
    gfg = graph.linearize(values)
    bt = gfg.eliminateMultifrontal(gtsam.Ordering.MetisGaussianFactorGraph(gfg))
    return [bt.marginalCovariance(k) for k in keys]


# ----------------------------------------------------------------------------- online (iSAM2 / fixed-lag)

def _online(prob: Problem, mode: str, timings: dict) -> dict:
    """One keyframe at a time; the factors are the batch graph's, linearised causally (the
    magnetometer's at the causal initial guess, the SLAM's at the estimates when the sample
    arrives). Records each keyframe's estimate (iSAM2: when first solved; fixed-lag: when it
    leaves the window) and the per-update cost."""
    p = prob.p
    gb = GraphBuilder(prob)
    K = prob.K
    fixed_lag = mode == "fixed_lag"
    # iSAM2 with a bounded history: the fixed-lag smoother's marginalisation, but each state
    # reported when first solved (causal)
    windowed = fixed_lag or p.isam2_history_s is not None
    lag = float(p.lag_s if fixed_lag else (p.isam2_history_s or 0.0))
    thr = gtsam.ISAM2ThresholdMap()
    base = float(p.isam2_relinearize_threshold)
    thr.insert(("x", np.full(3, base)))
    thr.insert(("b", np.full(3, base * 0.1)))
    # A and C enter only linearised SLAM factors (exact quadratics in their local coordinates) and
    # weak priors/drift links: relinearising them buys nothing and would re-eliminate every SLAM
    # factor, i.e. the whole history
    thr.insert(("a", np.full(3, 1.0)))
    thr.insert(("c", np.full(3, 1.0)))
    ip = gtsam.ISAM2Params()
    ip.setRelinearizeThreshold(thr)
    ip.relinearizeSkip = int(p.isam2_relinearize_skip)
    # QR on real data: BROAD's gyro (0.1 °/s at 286 Hz) gives the AHRS factors ~1e6 times the
    # information of the priors, and iSAM2's undamped Cholesky then reported an "indeterminate
    # system" at the second keyframe (LM's damping hides it in batch)
    ip.setFactorization(str(p.isam2_factorization).upper())
    # slot reuse scans every factor slot on each update (O(history)); only the fixed-lag smoother
    # (which removes factors when it marginalises) needs it
    ip.findUnusedFactorSlots = windowed
    # check only the cliques the update touched for relinearisation (the full check is O(history))
    ip.enablePartialRelinearizationCheck = True
    gn = gtsam.ISAM2GaussNewtonParams()
    gn.setWildfireThreshold(float(p.isam2_wildfire_threshold))
    ip.setOptimizationParams(gn)
    solver = gtsam.IncrementalFixedLagSmoother(lag, ip) if windowed else gtsam.ISAM2(ip)
    view = _EstimateView(solver)

    t_start = time.perf_counter()
    # factors independent of the solver's state, built in bulk
    R0 = prob.initial_guess()
    ahrs = [gb.ahrs(k) for k in range(K - 1)]
    aid = np.flatnonzero(prob.aid)
    grav = dict(zip(aid.tolist(), (gb.gravity(int(k)) for k in aid)))
    mag = dict(zip(aid.tolist(), gb.mag_factors(aid, R0[aid]))) if prob.use_mag else None
    timings["online_build_s"] = time.perf_counter() - t_start

    rec_R = np.zeros((K, 3, 3))
    rec_cov = np.zeros((K, 3, 3))
    rec_b = np.zeros((K, 3))
    rec_A = np.full((K, 3, 3), np.nan)
    rec_C = np.full((K, 3, 3), np.nan)
    dR_all = fx.mat(prob.dRk)
    heading_free = not prob.use_mag
    use_slam = prob.use_slam
    aligned = False
    A = None
    Cs: dict = {}
    As: dict = {}
    c_first = c_last = 0
    last_attempt = -np.inf
    slam_next = 0
    slam_pending: list[int] = []
    lin_kinds: list[tuple[str, int]] = []
    lin_slots: list[int] = []
    update_ms = []
    window: dict[int, np.ndarray] = {}  # keyframes still in the solver -> latest estimate
    bias_cur = prob.b0.copy()
    last_bias_key = None
    nf, nv, stamps, new_kinds, batch = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, [], []
    R_last = R0[0]

    def x_lin(i):
        return window[i] if i in window else rec_R[i]

    def record(keys):
        for i in keys:
            rec_R[i] = view.atRot3(X(i)).matrix()
            rec_b[i] = np.asarray(view.atPoint3(B(int(prob.bias_of_kf[i]))))
        if aligned and view.exists(akey(c_first)):
            rec_A[keys] = view.atRot3(akey(c_first)).matrix()
            rec_C[keys] = view.atRot3(ckey(c_first)).matrix()
        if p.covariance:
            # one marginal per update, propagated with the gyro to the rest of the (consecutive) keys
            i0 = keys[0]
            rec_cov[i0] = solver.marginalCovariance(X(i0))
            for i in keys[1:]:
                D = dR_all[i - 1]
                rec_cov[i] = D.T @ rec_cov[i - 1] @ D + (prob.tk[i] - prob.tk[i - 1]) * prob.gyro_cov_ct

    for k in range(K):
        if k > 0:
            corr = rot.exp_matrix(-(bias_cur - prob.b0) * (prob.tk[k] - prob.tk[k - 1]))
            R_pred = R_last @ dR_all[k - 1] @ corr
            nf.add(ahrs[k - 1])
        else:
            R_pred = R0[0]
        R_last = R_pred
        nv.insert(X(k), fx.rot3(R_pred))
        stamps[X(k)] = float(prob.tk[k])
        window[k] = R_pred
        j = int(prob.bias_of_kf[k])
        if j != last_bias_key:
            nv.insert(B(j), bias_cur)
            nf.add(gb.bias_prior(j) if last_bias_key is None else gb.bias_between(last_bias_key, j))
            last_bias_key = j
        stamps[B(j)] = float(prob.tk[k])  # refreshed while in use (a future stamp would advance the clock)
        if k in grav:
            nf.add(grav[k])
        if mag is not None and k in mag:
            nf.add(mag[k])
            new_kinds.append(("m", k))
        if k == 0 and heading_free:
            nf.add(gb.heading_prior(0, R_pred))
        # SLAM samples of segment k-1 are complete now (t_s < t_k)
        if use_slam:
            while slam_next < len(prob.slam_t) and prob.slam_kf[slam_next] < k:
                slam_pending.append(slam_next)
                slam_next += 1
        batch.append(k)
        if len(batch) < int(p.update_every) and k < K - 1:
            continue
        # ---- SLAM factors of the samples now complete (built once per update: the numpy work
        # has a fixed cost per call)
        if use_slam:
            if (not aligned and slam_pending and prob.tk[k] - last_attempt >= 1.0
                    and prob.slam_rotated(slam_pending[0], slam_pending[-1])):
                last_attempt = prob.tk[k]
                hist = np.array([x_lin(i) for i in range(k + 1)])
                A, C0, ok = prob.handeye(hist, upto_t=prob.tk[k])
                if windowed:  # samples of keyframes already marginalised cannot be attached
                    slam_pending = [s_ for s_ in slam_pending if int(prob.slam_kf[s_]) in window]
                if ok and slam_pending:
                    aligned = True
                    c_first = c_last = int(prob.slam_cseg[slam_pending[0]])
                    Cs = {c_first: C0}
                    As = {c_first: A}
                    nv.insert(akey(c_first), fx.rot3(A))
                    nv.insert(ckey(c_first), fx.rot3(C0))
                    nf.add(gb.align_prior(akey(c_first), A))
                    nf.add(gb.align_prior(ckey(c_first), C0))
            if aligned and slam_pending:
                ss = np.array(slam_pending)
                for jc in np.unique(prob.slam_cseg[ss]):
                    jc = int(jc)
                    if jc > c_last:
                        Cs[jc], As[jc] = Cs[c_last], As[c_last]
                        nv.insert(ckey(jc), fx.rot3(Cs[jc]))
                        nv.insert(akey(jc), fx.rot3(As[jc]))
                        for f in gb.drift_between(c_last, jc):
                            nf.add(f)
                        c_last = jc
                Xs = np.array([x_lin(int(prob.slam_kf[s_])) for s_ in ss])
                for s_, f in zip(ss, gb.slam_factors(ss, Xs, As, Cs)):
                    nf.add(f)
                    new_kinds.append(("s", int(s_)))
                slam_pending = []
            if aligned:
                for key in {akey(c_first), ckey(c_first), akey(c_last), ckey(c_last)}:  # alive (DESIGN.md)
                    stamps[key] = float(prob.tk[k])
        # ---- solver update
        t0 = time.perf_counter()
        if fixed_lag:
            t_now = float(prob.tk[k])
            leaving = sorted(i for i in window if i < batch[0] and prob.tk[i] < t_now - p.lag_s)
            if leaving:
                record(leaving)  # their final estimates: this update marginalises them
                for i in leaving:
                    del window[i]
            solver.update(nf, nv, stamps)
        elif windowed:
            solver.update(nf, nv, stamps)
            for i in [i for i in window if prob.tk[i] < float(prob.tk[k]) - lag]:
                del window[i]
        else:
            res = solver.update(nf, nv)
            _track_linear_slots(nf, list(res.getNewFactorsIndices()), new_kinds, lin_kinds, lin_slots)
        if aligned:
            view.keys.update((akey(c_first), ckey(c_first), akey(c_last), ckey(c_last)))
        if not fixed_lag:
            record(batch)
            for i in [i for i in window if i < k - 1]:
                del window[i]
        R_last = view.atRot3(X(k)).matrix()
        window[k] = R_last
        bias_cur = np.asarray(view.atPoint3(B(last_bias_key)))
        if aligned:
            As = {jc: view.atRot3(akey(jc)).matrix() for jc in {c_first, c_last}}
            Cs = {jc: view.atRot3(ckey(jc)).matrix() for jc in {c_first, c_last}}
        update_ms.append((time.perf_counter() - t0) * 1e3)
        nf, nv, stamps, new_kinds, batch = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, [], []
    # ---- the end
    if fixed_lag:
        rest = sorted(window)
        step = max(1, int(p.update_every))
        for i in range(0, len(rest), step):  # as in the loop: one marginal per update's worth
            record(rest[i:i + step])
    est = solver.calculateEstimate()
    final_R, final_b = rec_R.copy(), rec_b.copy()
    if not windowed:
        if p.isam2_final_relinearize and lin_kinds:
            est = _isam2_relinearize(solver, gb, prob, est, lin_kinds, lin_slots, aligned, int(p.n_outer))
        final_R = _rot_matrices(est, [X(i) for i in range(K)])
        final_b = _bias_per_kf(est, prob)
    timings["online_s"] = time.perf_counter() - t_start
    um = np.array(update_ms)
    okA = ~np.isnan(rec_A[:, 0, 0])
    qA = np.full((K, 4), np.nan)
    qC = np.full((K, 4), np.nan)
    if okA.any():
        qA[okA] = rot.from_matrix(rec_A[okA])
        qC[okA] = rot.from_matrix(rec_C[okA])
    return {"rec_R": rec_R, "rec_cov": rec_cov if p.covariance else None, "rec_b": rec_b,
            "rec_A": qA, "rec_C": qC, "final_R": final_R, "final_b": final_b,
            "values": est, "use_slam": use_slam and aligned, "heading_free": heading_free,
            "c_first": c_first, "solver": solver,
            "info": {"update_ms": um, "update_ms_median": float(np.median(um)) if um.size else 0.0,
                     "update_ms_p99": float(np.percentile(um, 99)) if um.size else 0.0,
                     "updates": int(um.size)}}


class _EstimateView:
    """Per-key estimates from an incremental solver (``calculateEstimate()`` of all values on every
    update would cost O(history) and dominated the per-update time)."""

    def __init__(self, solver):
        self.solver = solver
        self.keys: set = set()  # alignment keys known to be in the solver

    def atRot3(self, key):
        return self.solver.calculateEstimateRot3(key)

    def atPoint3(self, key):
        return self.solver.calculateEstimatePoint3(key)

    def exists(self, key):
        return key in self.keys


def _track_linear_slots(nf, new_idx, new_kinds, lin_indices, lin_slots):
    """Remember the iSAM2 slots of the linearised factors (they are the LinearContainerFactors
    among the new factors, in insertion order)."""
    it = iter(new_kinds)
    for pos in range(nf.size()):
        f = nf.at(pos)
        if isinstance(f, gtsam.LinearContainerFactor):
            kind = next(it, None)
            if kind is None:
                continue
            lin_indices.append(kind)
            lin_slots.append(int(new_idx[pos]))


def _isam2_relinearize(solver, gb, prob, est, lin_indices, lin_slots, aligned, n_outer):
    """Swap every linearised factor for one linearised at the current estimate (as the batch
    solver's outer loop does), so that iSAM2's final estimate is the batch solution."""
    for _ in range(max(1, n_outer - 1)):
        K = prob.K
        Rk = _rot_matrices(est, [X(i) for i in range(K)])
        mk = np.array([s for kind, s in lin_indices if kind == "m"], int)
        sk = np.array([s for kind, s in lin_indices if kind == "s"], int)
        new_f = {}
        if mk.size:
            for s, f in zip(mk, gb.mag_factors(mk, Rk[mk])):
                new_f[("m", int(s))] = f
        if sk.size and aligned:
            prob.slam_dR_from_bias(_bias_per_kf(est, prob))
            segs = [int(j) for j in np.unique(prob.slam_cseg[sk])]
            As = {j: est.atRot3(akey(j)).matrix() for j in segs}
            Cs = {j: est.atRot3(ckey(j)).matrix() for j in segs}
            for s, f in zip(sk, gb.slam_factors(sk, Rk[prob.slam_kf[sk]], As, Cs)):
                new_f[("s", int(s))] = f
        nf = gtsam.NonlinearFactorGraph()
        for kind in lin_indices:
            nf.add(new_f[kind])
        res = solver.update(nf, gtsam.Values(), lin_slots)
        new_idx = list(res.getNewFactorsIndices())
        lin_slots[:] = new_idx
        for _ in range(2):
            solver.update()
        est = solver.calculateEstimate()
    return est


# ----------------------------------------------------------------------------- output

def _imu_rate(prob: Problem, Rk: np.ndarray, cov_k: np.ndarray | None, bias_k: np.ndarray):
    """Per-sample quaternions (bias-corrected gyro from the keyframe) and propagated covariance."""
    Q = prob.segment_rotations(bias_k)
    N = len(prob.t)
    i = np.arange(N)
    k = np.minimum(i // prob.n, prob.K - 1)
    jj = i - prob.kf[k]
    qk = rot.from_matrix(Rk)
    dq = Q[k, jj]
    q = rot.normalize(rot.mul(qk[k], dq))
    cov = None
    if cov_k is not None:
        D = fx.mat(dq)
        cov = np.swapaxes(D, 1, 2) @ cov_k[k] @ D + (prob.t - prob.tk[k])[:, None, None] * prob.gyro_cov_ct
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    return q, cov, bias_k[k]


MODES = ("batch", "isam2", "fixed_lag")


def smooth(sequence: Sequence, params: SmootherParams | dict | None = None, mode: str = "batch") -> SmootherResult:
    """Estimate the orientation of ``sequence`` with the attitude factor graph.

    ``mode``: ``"batch"`` (Levenberg–Marquardt over the whole sequence, METIS ordering, with the
    linearised factors re-linearised ``n_outer`` times), ``"isam2"`` (incremental, each keyframe as
    first solved: causal) or ``"fixed_lag"`` (each keyframe once it leaves the ``lag_s`` window).
    Returns a :class:`SmootherResult` whose ``track`` is at the IMU time stamps in the sequence's
    navigation frame, with covariance (right perturbation, rad²) and extras ``gyro_bias`` (rad/s),
    ``q_nav_slam_wxyz``, ``q_imu_cam_wxyz`` (per sample, the estimate as known then), and flags.
    """
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {mode!r}")
    if params is None:
        params = SmootherParams()
    elif isinstance(params, dict):
        params = SmootherParams.from_options(**params)
    timings: dict = {}
    t0 = time.perf_counter()
    if (mode == "fixed_lag" or (mode == "isam2" and params.isam2_history_s is not None)) \
            and params.slam_drift_rad_per_sqrt_s > 0:
        # GTSAM 4.3's IncrementalFixedLagSmoother fails on the marginalised drift chain
        # ("Requested to eliminate a key that is not in the factors", borglab/gtsam#1752): the
        # fixed-lag mode keeps one constant C, whose marginal prior then carries the drift
        from dataclasses import replace
        params = replace(params, slam_drift_rad_per_sqrt_s=0.0)
    prob = Problem(sequence, params, causal=mode != "batch")
    timings["prepare_s"] = time.perf_counter() - t0
    K = prob.K
    A_hist = C_hist = None
    if mode == "batch":
        out = _batch(prob, timings)
        values, graph = out["values"], out["graph"]
        Rk = _rot_matrices(values, [X(k) for k in range(K)])
        bias_k = _bias_per_kf(values, prob)
        cov_k = None
        align_cov = {}
        t1 = time.perf_counter()
        if params.covariance:
            keys = [X(k) for k in range(K)]
            extra = [KEY_A, KEY_C] if out["use_slam"] else []
            covs = _marginals_bayes_tree(graph, values, keys + extra + [B(int(prob.bias_of_kf[-1]))])
            cov_k = np.array(covs[:K])
            if extra:
                align_cov = {"q_nav_slam": covs[K], "q_imu_cam": covs[K + 1]}
            align_cov["gyro_bias_last"] = covs[-1]
        timings["covariance_s"] = time.perf_counter() - t1
        final_R, final_b = Rk, bias_k
        qA = rot.from_matrix(values.atRot3(KEY_A).matrix()) if out["use_slam"] else None
        qC = rot.from_matrix(values.atRot3(KEY_C).matrix()) if out["use_slam"] else None
        if qA is not None:
            A_hist, C_hist = np.tile(qA, (K, 1)), np.tile(qC, (K, 1))
    else:
        out = _online(prob, mode, timings)
        Rk, cov_k, bias_k = out["rec_R"], out["rec_cov"], out["rec_b"]
        final_R, final_b = out["final_R"], out["final_b"]
        values = out["values"]
        align_cov = {}
        qA = qC = None
        if out["use_slam"]:
            qA = rot.from_matrix(values.atRot3(akey(out["c_first"])).matrix())
            qC = rot.from_matrix(values.atRot3(ckey(out["c_first"])).matrix())
            A_hist, C_hist = out["rec_A"], out["rec_C"]
            try:
                align_cov = {"q_nav_slam": out["solver"].marginalCovariance(akey(out["c_first"])),
                             "q_imu_cam": out["solver"].marginalCovariance(ckey(out["c_first"]))}
            except RuntimeError:  # pragma: no cover - marginalised alignment keys
                align_cov = {}
    t1 = time.perf_counter()
    q, cov, bias = _imu_rate(prob, Rk, cov_k, bias_k)
    extras = {"gyro_bias": bias, "heading_free": np.full(len(q), out["heading_free"])}
    if A_hist is not None:
        k_of = np.minimum(np.arange(len(q)) // prob.n, K - 1)
        extras["q_nav_slam_wxyz"] = A_hist[k_of]
        extras["q_imu_cam_wxyz"] = C_hist[k_of]
    incl = _inclination(prob, final_R)
    if incl is not None:
        extras["mag_inclination_rad"] = np.full(len(q), incl)
    track = OrientationTrack(prob.t, q, cov=cov, frame=sequence.nav_frame, extras=extras,
                             name={"batch": "fg-batch", "isam2": "fg-isam2", "fixed_lag": "fg-fixed-lag"}[mode])
    timings["output_s"] = time.perf_counter() - t1
    timings["total_s"] = time.perf_counter() - t0
    return SmootherResult(
        track=track, mode=mode, keyframe_t=prob.tk, keyframe_quat_wxyz=rot.from_matrix(Rk),
        keyframe_cov=cov_k, keyframe_bias_rad_s=bias_k, final_keyframe_quat_wxyz=rot.from_matrix(final_R),
        final_bias_rad_s=final_b, q_nav_slam_wxyz=qA, q_imu_cam_wxyz=qC, align_cov=align_cov,
        mag_inclination_rad=incl, mag_declination_rad=prob.decl, heading_free=out["heading_free"],
        characterisation=prob.char, timings=timings, info=out["info"])
