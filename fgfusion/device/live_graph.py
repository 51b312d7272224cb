"""The factor graph live (``record --live fg-isam2`` / ``fg-fixed-lag``): :class:`LiveGraph`.

The online graph of :mod:`fgfusion.graph.online` is built from a whole :class:`~fgfusion.graph.problem.Problem`
(every keyframe's measurements prepared at once, vectorised); a board streams one sample at a time.
This adapter keeps its own incremental GTSAM solver (iSAM2, or the incremental fixed-lag smoother
with its lag) and adds, keyframe by keyframe, the IMU-only factors of the same model with the same
parameters (:class:`~fgfusion.graph.params.SmootherParams`, the "real" profile): the gyro
preintegration (GTSAM's ``AHRSFactor``, per sample), the bias random walk, the gravity direction
(the specific force over the keyframe interval in X_k's frame, Cauchy, σ from the accelerometer
noise, the floor, ``|‖f‖ − g|`` and ``|ω|``), the heading from the magnetometer linearised at the
prediction and gated by the online modes' disturbance supervisor
(:class:`~fgfusion.magnetometer.supervisor.MagSupervisor`). The characterisation is the graph's
(:func:`~fgfusion.graph.params.characterise`) of the first ``rest_s`` seconds (hold the board still:
the preparation). Not here (yet): the 2 s gravity window, the rest factors, the magnetometer delay
and the SLAM — an IMU-only live estimate.

Each sample gets an estimate: iSAM2 — the last solved keyframe propagated with the bias-corrected
gyro to the sample (causal, at once); fixed-lag — the samples of a keyframe interval once it
leaves the lag (``lag_s`` late), from the smoothed keyframe. ``update_ms`` holds the solver's
per-update cost.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, X
from scipy.spatial.transform import Rotation

from .. import rotations as rot
from ..graph import factors as fx
from ..graph.params import SmootherParams, characterise
from ..magnetometer.supervisor import MagSupervisor
from ..sequence_setup import G
from ..types import ImuData, Sequence
from .samples import Estimate, LiveSample


class LiveGraph:
    """``mode``: "isam2" or "fixed_lag" (module doc). ``rest_s``: the initial rest characterised
    (the preparation: no estimate before it ends, then the rest's samples at once)."""

    def __init__(self, mode: str = "isam2", *, rest_s: float = 5.0, lag_s: float = 3.0, use_mag: bool = True,
                 declination_deg: float = 0.0, rate_hz: float = 400.0, **options):
        if mode not in ("isam2", "fixed_lag"):
            raise ValueError(f"live graph: mode must be 'isam2' or 'fixed_lag', got {mode!r}")
        self.mode = mode
        self.name = "fg-isam2" if mode == "isam2" else "fg-fixed-lag"
        self.rest_s, self.use_mag = float(rest_s), bool(use_mag)
        self.p = SmootherParams(lag_s=float(lag_s), mag_declination_rad=float(np.radians(declination_deg)),
                                profile="real", **options)
        self.rate_hz = float(rate_hz)
        self.lookahead_s = 0.0 if mode == "isam2" else float(lag_s) + 2.0 / self.p.keyframe_rate_hz
        self._buf: list[LiveSample] = []
        self.ready = False
        self.update_ms: list[float] = []

    # ---- preparation ----------------------------------------------------------------------------
    def _setup(self) -> list[Estimate]:
        buf = self._buf
        mag = None if (not self.use_mag or buf[0].mag is None) else np.array([s.mag for s in buf])
        imu = ImuData(np.array([s.t for s in buf]), np.array([s.gyr for s in buf]), np.array([s.acc for s in buf]),
                      mag, frame="FRD")
        seq = Sequence(imu, name="live", nav_frame="NED", meta={"rest_s": self.rest_s})
        p = self.p.resolved(seq)
        self.p = p
        c = characterise(seq, p)
        self.bias0 = c.gyro_bias_rad_s.copy()
        self.bias = self.bias0.copy()
        gs = c.gyro_sigma_rad_s if p.gyro_sigma_rad_s is None else np.full(3, p.gyro_sigma_rad_s)
        dt = 1.0 / self.rate_hz
        self.gyro_cov_ct = np.diag(gs**2 * dt)
        self.var_a = c.acc_sigma_m_s2**2
        self.mag_var = None if c.mag_sigma is None else c.mag_sigma**2
        self.up = fx.up_vector("NED")
        self.psi_ref = fx.heading_reference("NED", float(p.mag_declination_rad or 0.0))
        self.nref = gtsam.Unit3(self.up)
        self.cauchy = gtsam.noiseModel.mEstimator.Cauchy.Create(p.gravity_huber_k)
        self.pre_params = gtsam.PreintegratedRotationParams()
        self.pre_params.setGyroscopeCovariance(self.gyro_cov_ct)
        # TRIAD from the rest's mean specific force (up) and field (north, horizontal)
        f = imu.acc.mean(0)
        u_b = f / np.linalg.norm(f)
        vecs_b, vecs_n = [u_b], [self.up]
        if mag is not None:
            m = mag.mean(0)
            h = m - (m @ u_b) * u_b
            vecs_b.append(h / np.linalg.norm(h))
            vecs_n.append(np.array([np.cos(self.psi_ref), np.sin(self.psi_ref), 0.0]))
        else:
            vecs_b.append(np.cross(u_b, [0.0, 1.0, 0.0]) if abs(u_b[1]) < 0.9 else np.cross(u_b, [1.0, 0.0, 0.0]))
            vecs_n.append(np.cross(self.up, [0.0, 1.0, 0.0]))
        R0 = Rotation.align_vectors(np.array(vecs_n), np.array(vecs_b), weights=[1e6, 1.0])[0].as_matrix()
        self.sup = None
        if mag is not None and (p.mag_gate_norm or p.mag_gate_dip_rad):
            hn = R0 @ mag.mean(0)
            dip = float(np.arcsin(np.clip(hn @ (-self.up) / np.linalg.norm(hn), -1, 1)))
            self.sup = MagSupervisor(p, float(np.median(np.linalg.norm(mag, axis=1))), dip)
        ip = gtsam.ISAM2Params()
        thr = gtsam.ISAM2ThresholdMap()
        thr.insert(("x", np.full(3, p.isam2_relinearize_threshold)))
        thr.insert(("b", np.full(3, p.isam2_relinearize_threshold * 0.1)))
        ip.setRelinearizeThreshold(thr)
        ip.relinearizeSkip = int(p.isam2_relinearize_skip)
        ip.setFactorization(str(p.isam2_factorization).upper())
        ip.findUnusedFactorSlots = self.mode == "fixed_lag"
        self.solver = (gtsam.IncrementalFixedLagSmoother(p.lag_s, ip) if self.mode == "fixed_lag"
                       else gtsam.ISAM2(ip))
        self.t0 = buf[0].t
        self.k = 0
        self.bias_key = 0
        self.R_kf = R0          # the last solved keyframe (iSAM2) / the prediction's start
        self.R_pred = R0        # the gyro prediction at the current sample
        self.R_out = R0         # iSAM2's output: the solved keyframe propagated
        nf, nv = gtsam.NonlinearFactorGraph(), gtsam.Values()
        nv.insert(X(0), fx.rot3(R0))
        nv.insert(B(0), self.bias0)
        nf.add(gtsam.PriorFactorPoint3(B(0), self.bias0,
                                       gtsam.noiseModel.Isotropic.Sigma(3, p.bias_prior_sigma_rad_s)))
        # the rest's TRIAD holds X_0 (its tilt from the mean specific force; its heading from the
        # field, or fixed: without a magnetometer the heading is free)
        nf.add(gtsam.PriorFactorRot3(X(0), fx.rot3(R0), gtsam.noiseModel.Isotropic.Sigma(
            3, float(p.gravity_floor_rad) if mag is not None else 1e-3)))
        # the first keyframe's gravity (and heading) from the rest
        self._kf_t = [buf[0].t]
        self._kf_R: dict[int, np.ndarray] = {}
        self._update(nf, nv, {X(0): 0.0, B(0): 0.0}, 0)
        self._new_interval()
        self._pending_kf: dict[int, list[tuple[float, np.ndarray]]] = {}
        self.ready = True
        pending, self._buf = buf[1:], []
        out = [Estimate(buf[0].t, rot.from_matrix(R0), extras={"preparation": True})]
        for s in pending:
            out.extend(self._step(s, prev_t=None))
        return out

    def _new_interval(self):
        self.pim = gtsam.PreintegratedAhrsMeasurements(self.pre_params, self.bias0)
        self.R_rel = np.eye(3)
        self.f_sum = np.zeros(3)
        self.m_sum = np.zeros(3)
        self.fn_sum = self.fd_sum = self.w_sum = 0.0
        self.n = 0
        self._interval: list[tuple[float, np.ndarray]] = []

    # ---- one sample -------------------------------------------------------------------------------
    def _step(self, s: LiveSample, prev_t) -> list[Estimate]:
        last = self._last_t if hasattr(self, "_last_t") else self.t0
        dt = s.t - last
        self._last_t = s.t
        if dt <= 0:
            return []
        # the sample's rate covers (t_{i-1}, t_i] (the real profile's "backward" interval)
        w = s.gyr - self.bias
        dR = rot.exp_matrix(w * dt)
        self.pim.integrateMeasurement(s.gyr, dt)
        self.R_rel = self.R_rel @ dR
        self.R_out = self.R_out @ dR
        self.f_sum += self.R_rel @ s.acc
        fn = float(np.linalg.norm(s.acc))
        self.fn_sum += fn
        self.fd_sum += abs(fn - G)
        self.w_sum += float(np.linalg.norm(s.gyr - self.bias0))
        if s.mag is not None and self.use_mag:
            self.m_sum += self.R_rel @ s.mag
        self.n += 1
        self._interval.append((s.t, s.gyr))
        out = []
        if self.mode == "isam2":
            out.append(Estimate(s.t, rot.from_matrix(self.R_out), extras={"gyro_bias": self.bias.copy()}))
        if s.t - self._kf_t[-1] >= 1.0 / self.p.keyframe_rate_hz - 0.25 * dt:
            out.extend(self._keyframe(s.t))
        return out

    def _keyframe(self, t: float) -> list[Estimate]:
        p = self.p
        k = self.k + 1
        nf, nv = gtsam.NonlinearFactorGraph(), gtsam.Values()
        R_pred = self.R_kf @ self.R_rel
        nv.insert(X(k), fx.rot3(R_pred))
        stamps = {X(k): t - self.t0}
        j = int(np.floor((t - self.t0) / p.bias_every_s + 1e-9))
        if j != self.bias_key:
            nv.insert(B(j), self.bias)
            sb = p.bias_walk_rad_s_per_sqrt_s * np.sqrt(max(j - self.bias_key, 1) * p.bias_every_s)
            nf.add(gtsam.BetweenFactorPoint3(B(self.bias_key), B(j), np.zeros(3),
                                             gtsam.noiseModel.Isotropic.Sigma(3, sb)))
        stamps[B(j)] = t - self.t0
        nf.add(gtsam.AHRSFactor(X(self.k), X(k), B(self.bias_key), self.pim))
        n = self.n
        # gravity: the interval's specific force in X_k's frame (problem.py's _keyframe_measurements)
        fk = self.R_rel.T @ (self.f_sum / n)
        u = fk / np.linalg.norm(fk)
        var_perp = 0.5 * (self.var_a.sum() - (u**2) @ self.var_a)
        var_par = (u**2) @ self.var_a
        dev = max(self.fd_sum / n - np.sqrt(2 / np.pi * var_par), abs(self.fn_sum / n - G)) / G
        sig = (np.sqrt(var_perp / G**2 / n + p.gravity_floor_rad**2) + p.gravity_dyn_gain * dev
               + p.gravity_gyro_gain * self.w_sum / n)
        model = gtsam.noiseModel.Robust.Create(self.cauchy, gtsam.noiseModel.Isotropic.Sigma(2, float(sig)))
        nf.add(gtsam.AttitudeFactorRot3(X(k), self.nref, model, gtsam.Unit3(fk)))
        if self.use_mag and self.mag_var is not None and np.any(self.m_sum):
            mk = self.R_rel.T @ (self.m_sum / n)
            h = R_pred @ mk
            ok = True
            s_dist = 0.0
            if self.sup is not None:
                dip = float(np.arcsin(np.clip(h @ (-self.up) / max(np.linalg.norm(h), 1e-12), -1, 1)))
                s_dist = self.sup.heading_sigma(float(np.linalg.norm(mk)), dip, float(p.mag_disturbance_gain or 0.0))
                ok = self.sup.step(t - self.t0, float(np.linalg.norm(mk)), dip, self.w_sum / n)
            r0, J = fx.heading_residual_jacobian(R_pred[None], mk[None], self.psi_ref)
            wv = np.cross(self.up, h)
            hxy = max(float(np.linalg.norm(wv)), 1e-12)
            wb = R_pred.T @ (wv / hxy)
            sm = (np.sqrt((wb**2) @ self.mag_var / hxy**2 / n + p.mag_floor_rad**2)
                  + float(p.mag_gyro_gain_online or 0.0) * self.w_sum / n + s_dist)
            wt = fx.cauchy_weight(np.abs(r0) / sm, p.mag_huber_k) if ok else np.full(1, 1e-12)
            v = gtsam.Values()
            v.insert(X(k), fx.rot3(R_pred))
            keys = np.array([[X(k)]], dtype=np.uint64)
            nf.add(fx.whitened_linear_factors(keys, [J], r0[:, None], (np.sqrt(wt) / sm)[:, None, None], v)[0])
        interval = self._interval
        self._kf_t.append(t)
        self.k, self.bias_key = k, j
        self._update(nf, nv, stamps, k)
        out = []
        if self.mode == "fixed_lag":
            self._pending_kf[k - 1] = interval
            out = self._release(t)
        self._new_interval()
        return out

    def _update(self, nf, nv, stamps, k):
        t0 = time.perf_counter()
        if self.mode == "fixed_lag":
            st = {key: float(v) for key, v in stamps.items()}
            self.solver.update(nf, nv, st)
        else:
            self.solver.update(nf, nv)
        self.R_kf = self.solver.calculateEstimateRot3(X(k)).matrix()
        self._kf_R[k] = self.R_kf
        self.bias = np.asarray(self.solver.calculateEstimatePoint3(B(self.bias_key)))
        self.update_ms.append((time.perf_counter() - t0) * 1e3)
        self.R_out = self.R_kf

    def _release(self, t_now: float, all_: bool = False) -> list[Estimate]:
        """Fixed-lag: the samples of the keyframe intervals about to leave the window, propagated
        from their smoothed keyframe."""
        out = []
        for i in sorted(self._pending_kf):
            if not all_ and self._kf_t[i] >= t_now - self.p.lag_s + 1.0 / self.p.keyframe_rate_hz:
                break
            try:
                R = self.solver.calculateEstimateRot3(X(i)).matrix()
            except (RuntimeError, IndexError):  # already marginalised (a late keyframe): its last estimate
                R = self._kf_R.get(i, self.R_kf)
            b = self.bias
            t_prev = self._kf_t[i]
            for ts, g in self._pending_kf.pop(i):
                R = R @ rot.exp_matrix((g - b) * (ts - t_prev))
                t_prev = ts
                out.append(Estimate(ts, rot.from_matrix(R)))
        return out

    # ---- the interface ----------------------------------------------------------------------------
    def push(self, sample: LiveSample) -> list[Estimate]:
        if self.ready:
            return self._step(sample, None)
        self._buf.append(sample)
        if sample.t - self._buf[0].t >= self.rest_s and len(self._buf) >= 10:
            return self._setup()
        return []

    def finish(self) -> list[Estimate]:
        if not self.ready:
            return self._setup() if len(self._buf) >= 10 else []
        if self.mode == "fixed_lag":
            self._pending_kf[self.k] = self._interval
            return self._release(np.inf, all_=True)
        return []
