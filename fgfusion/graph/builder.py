"""Factors of the attitude graph (:class:`GraphBuilder`) and the variables' keys, shared by the
batch and the online solvers."""

from __future__ import annotations

import logging
import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, X

from .. import rotations as rot
from . import factors as fx
from .problem import G, Problem

log = logging.getLogger(__name__)
KEY_A = gtsam.symbol("a", 0)
KEY_C = gtsam.symbol("c", 0)  # the camera-to-IMU mount (C_0); later C_m carry the SLAM drift
# the σ (rad) of a drift link whose walk is 0: rigid for the estimate (0.0006°), finite for the solver
STIFF_LINK_RAD = 1e-5
FEW_MAG_FACTORS = 8  # mag_factors for up to this many keyframes: plain floats (GraphBuilder._mag_factors_few)
FEW_SLAM_SAMPLES = 6  # slam_factors for up to this many samples: plain floats (factors.slam_whitened_rows_few; iSAM2 updates hold 3-6 on sim:thesis, fixed-lag ~9: there numpy costs fewer instructions)


def ckey(m: int) -> int:
    """C_m: the camera-to-IMU mount, one key per mount key m (``Problem.slam_mount_key``: one
    without a drift chain, else one per drift slot; the same across SLAM re-initialisations)."""
    return gtsam.symbol("c", int(m))


def akey(j: int) -> int:
    """A_j: the SLAM-world -> nav rotation, one key per drift segment linked by a very stiff walk,
    so that no variable touches every SLAM factor (a global key made iSAM2's per-update cost
    grow with the history)."""
    return gtsam.symbol("a", int(j))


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
        self._slam_keys = None  # (slam_keys: built on first use)
        self._world_aligned = None  # (world_aligned: resolved on first use)
        self._mag_lists = None  # (_mag_factors_few's per-keyframe numbers as Python floats: on first use)
        self.pre_bin, self.preint = prob.preintegrated()

    def _pre(self, b: int):
        if b == 0:
            return self.pre_params
        pp = self._pre_cache.get(b)
        if pp is None:
            pp = gtsam.PreintegratedRotationParams()
            pp.setGyroscopeCovariance(self.prob.gyro_cov_ct * float(np.exp(0.02 * b)))
            self._pre_cache[b] = pp
        return pp

    def ahrs_per_sample(self, k: int) -> gtsam.AHRSFactor:
        """:meth:`ahrs_factors`' factor of keyframe k from GTSAM's per-sample
        ``integrateMeasurement`` (the reference the vectorised preintegration is tested against)."""
        prob = self.prob
        pim = gtsam.PreintegratedAhrsMeasurements(self._pre(int(self.pre_bin[k])), prob.bias_rest)
        for i in range(prob.kf_idx[k], prob.kf_idx[k + 1]):
            pim.integrateMeasurement(prob.gyr[i], float(prob.dt[i]))
        return gtsam.AHRSFactor(X(k), X(k + 1), B(int(prob.bias_of_kf[k])), pim)

    def ahrs_factors(self, ks) -> list:
        """The gyro preintegration factors from keyframe k to k+1 for each k of ``ks`` (bias
        linearisation point: the rest mean), every solver's (the batch's every interval, the
        online modes' as keyframes arrive, built in bulk): the arrays read as lists once, the keys
        by arithmetic (a Symbol's index is its low bits), the rotation from nine floats."""
        prob = self.prob
        ks = np.asarray(ks, int)
        pims = self.preint.measurements(ks, [self._pre(b) for b in self.pre_bin[ks].tolist()], prob.bias_rest)
        xk = (np.uint64(X(0)) + ks.astype(np.uint64)).tolist()
        bk = (np.uint64(B(0)) + prob.bias_of_kf[ks].astype(np.uint64)).tolist()
        factor = gtsam.AHRSFactor
        return [factor(x, x + 1, b, pim) for x, b, pim in zip(xk, bk, pims)]

    def gravity_factors(self, ks, sigma_scale: float = 1.0) -> list:
        """The gravity direction factors of keyframes ``ks`` (σ ``grav_sigma`` times ``sigma_scale``,
        the robust kernel): the arrays read as lists once (pybind's per-call array conversions were a
        third of the cost)."""
        prob = self.prob
        ks = np.asarray(ks, int)
        keys = (np.uint64(X(0)) + ks.astype(np.uint64)).tolist()
        sig = prob.grav_sigma[ks] if sigma_scale == 1.0 else prob.grav_sigma[ks] * float(sigma_scale)
        return [self._gravity(key, s_, g) for key, s_, g in zip(keys, sig.tolist(), prob.kf_grav[ks].tolist())]

    def _gravity(self, key: int, sigma: float, g: list) -> gtsam.AttitudeFactorRot3:
        """The gravity direction factor on ``key``: measured direction ``g`` (x, y, z floats; Unit3
        normalises), σ ``sigma`` rad under the robust kernel."""
        model = gtsam.noiseModel.Robust.Create(self.huber_g, gtsam.noiseModel.Isotropic.Sigma(2, sigma))
        return gtsam.AttitudeFactorRot3(key, self.nref, model, gtsam.Unit3(*g))

    def rest(self, k: int) -> gtsam.BetweenFactorRot3:
        """X_k = X_{k+1} while at rest (a zero-rotation update: with the AHRS factor it pins
        the gyro bias on all three axes, as VQF's rest bias estimation does)."""
        dt = float(self.prob.kf_t[k + 1] - self.prob.kf_t[k])
        s = float(self.prob.p.rest_sigma_rad) * np.sqrt(dt)
        return gtsam.BetweenFactorRot3(X(k), X(k + 1), gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(3, s))

    def bias_prior(self, j: int) -> gtsam.PriorFactorPoint3:
        return gtsam.PriorFactorPoint3(B(j), self.prob.bias_rest,
                                       gtsam.noiseModel.Isotropic.Sigma(3, self.prob.p.bias_prior_sigma_rad_s))

    def bias_between(self, j0: int, j1: int, walk: float | None = None) -> gtsam.BetweenFactorPoint3:
        """The bias random walk from key j0 to j1 (``walk``: its density, rad/s/√s, instead of the problem's)."""
        p = self.prob.p
        s = (self.prob.bias_walk if walk is None else float(walk)) * np.sqrt(max(j1 - j0, 1) * p.bias_every_s)
        return gtsam.BetweenFactorPoint3(B(j0), B(j1), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, s))

    def align_prior(self, key: int, R: np.ndarray) -> gtsam.PriorFactorRot3:
        return gtsam.PriorFactorRot3(key, fx.rot3(R), gtsam.noiseModel.Isotropic.Sigma(3, self.prob.p.align_prior_sigma_rad))

    def mount_prior(self, key: int, R: np.ndarray) -> gtsam.PriorFactorRot3:
        """C_0's prior at ``R``: ``slam_known_mount_sigma_rad`` where the mount is known (the poses
        are of the IMU body, or the calibration's: ``camera_to_imu`` resolved "identity" / "known"),
        ``slam_hand_eye_mount_sigma_rad`` where it is estimated (the windowed modes: the hand-eye on
        the poses before the join, which they cannot attach), else (0) the loose
        ``align_prior_sigma_rad``. A loose C beside a level A leaves a near-null direction (C about
        the body's vertical against the heading) while the SLAM has turned little: at its join on
        EuRoC keyframe run 0 fg-isam2's C went 12° off; sim:thesis seed 2's fg-fixed-lag C 16°."""
        p, how = self.prob.p, self.prob.slam_alignment.camera_to_imu
        s = float((p.slam_known_mount_sigma_rad if how in ("identity", "known") else
                   p.slam_hand_eye_mount_sigma_rad if how == "estimated" else 0.0) or 0.0)
        if s > 0:
            return gtsam.PriorFactorRot3(key, fx.rot3(R), gtsam.noiseModel.Isotropic.Sigma(3, s))
        return self.align_prior(key, R)

    def world_tilt_prior(self, key: int, A: np.ndarray, free_tilt_rad: float) -> gtsam.AttitudeFactorRot3 | None:
        """A gravity-aligned SLAM world's vertical held on the nav vertical: A_j (R_nav_slam) maps the
        SLAM world's up (its ±z, the sign that A's initial guess gives it) onto the nav up, σ
        ``slam_world_tilt_sigma_rad`` (tilt only: A's heading stays with its loose prior). None where
        the source's world is not gravity-aligned (``alignment.resolve_gravity``: a visual SLAM's
        world is its first camera frame, tilted as that frame was), the σ is 0 (off), or the
        segment's free fit (``free_tilt_rad``, the hand-eye's) tilts it more than WARN_RESIDUAL_DEG
        from level: the data contradict the source's word (the hand-eye warned), so its tilt is left
        to the graph rather than held wrong."""
        sigma = float(self.prob.p.slam_world_tilt_sigma_rad or 0.0)
        if sigma <= 0 or not self.world_aligned:
            return None
        from ..alignment import WARN_RESIDUAL_DEG
        if not free_tilt_rad <= np.radians(WARN_RESIDUAL_DEG):
            log.warning("%s: the SLAM world is said to be gravity-aligned but tilts %.1f° from the vertical: "
                        "its tilt is estimated, not held level", self.prob.seq.name, np.degrees(free_tilt_rad))
            return None
        s_up = np.asarray(A, float).T @ self.prob.up  # the SLAM world's up, per A's initial guess
        z = np.array([0.0, 0.0, 1.0 if s_up[2] >= 0 else -1.0])
        return gtsam.AttitudeFactorRot3(key, self.nref, gtsam.noiseModel.Isotropic.Sigma(2, sigma), gtsam.Unit3(z))

    @property
    def world_aligned(self) -> bool:
        """Is the SLAM source's world gravity-aligned (:func:`fgfusion.alignment.resolve_gravity`)?"""
        if self._world_aligned is None:
            from ..alignment import resolve_gravity
            self._world_aligned = resolve_gravity(self.prob.seq, self.prob.p.slam_gravity) == "aligned"
        return self._world_aligned

    def heading_prior(self, k: int, R: np.ndarray, sigma: float = 1e-3, key: int | None = None) -> gtsam.LinearContainerFactor:
        """The heading gauge: X_k's (or ``key``'s) rotation about the nav vertical held at R's."""
        key = X(k) if key is None else key
        v = gtsam.Values()
        fx.insert_rot3(v, key, R)
        return fx.whitened_linear_factor([key], [R[2, :][None, :]], np.zeros(1), np.array([[1.0 / sigma]]), v)

    def mag_factors(self, ks: np.ndarray, R: np.ndarray, weights: bool = True, gate=None,
                    lin_values: gtsam.Values | None = None, extra_sigma=None, field=None,
                    stacked: bool = False, pairs: bool = False) -> list:
        """Linearised heading factors for keyframes ``ks`` at orientations R (len(ks), 3, 3);
        ``gate`` (bool per keyframe): the disturbance decisions, else the batch's gate;
        ``extra_sigma`` (rad per keyframe): added to the heading σ, linearly (the one σ rule:
        :meth:`MagSupervisor.heading_sigma`; the online modes' seen disturbance,
        or the online calibration's own error);
        ``lin_values``: Values already holding X_k = R (each factor copies its own keys);
        ``field`` (len(ks), 3): the body field to use instead of the raw keyframe field (the online
        calibration's, graph/iron_online.OnlineIron); ``stacked`` (at most FEW_MAG_FACTORS keyframes):
        the rows of each three consecutive keyframes in one factor (the same Gaussian, a third of
        the GTSAM objects: iSAM2's update of three keyframes); ``pairs`` (more keyframes: the
        batch's): the rows of consecutive keyframes two by two in one factor
        (:func:`~fgfusion.graph.factors.paired_rows_factors`: the same Gaussian, half the objects)."""
        if len(ks) <= FEW_MAG_FACTORS:
            return self._mag_factors_few(ks, R, weights, gate, lin_values, extra_sigma, field, stacked)
        if stacked:
            raise ValueError(f"mag_factors: stacked rows for at most {FEW_MAG_FACTORS} keyframes, got {len(ks)}")
        ks = np.asarray(ks, int)
        prob = self.prob
        m_b = prob.kf_mag[ks] if field is None else np.asarray(field, float)
        r0, J = fx.heading_residual_jacobian(R, m_b, prob.psi_ref)
        sig = prob.mag_sigma_at(R, ks, field=field)
        if extra_sigma is not None:
            sig = sig + np.asarray(extra_sigma, float)
        p = prob.p
        if not weights:
            w = np.ones(len(ks))
        elif p.mag_kernel == "cauchy":
            w = fx.cauchy_weight(np.abs(r0) / sig, p.mag_huber_k)
        else:
            w = fx.huber_weight(np.abs(r0) / sig, p.mag_huber_k)
        if gate is not None:
            w = np.where(gate, w, 1e-12)
        elif p.mag_gate_norm or p.mag_gate_dip_rad:
            w = np.where(prob.mag_gate(R, ks), w, 1e-12)
        W = (np.sqrt(w) / sig)[:, None, None]
        xk = (np.uint64(X(0)) + ks.astype(np.uint64)).tolist()
        if lin_values is None:
            lin_values = gtsam.Values()
            fx.insert_rot3s(lin_values, xk, R)
        if pairs:  # the whitening as whitened_linear_factors' (the same products)
            w1 = W[:, 0, 0]
            return fx.paired_rows_factors(xk, ks, w1[:, None] * J[:, 0, :], -(w1 * r0), lin_values)
        return fx.whitened_linear_factors([[k] for k in xk], [J], r0[:, None], W, lin_values)

    def _mag_factors_few(self, ks, R, weights, gate, lin_values, extra_sigma, field, stacked=False) -> list:
        """:meth:`mag_factors` in plain floats, keyframe by keyframe, for the few keyframes of an
        online update (numpy's per-call cost made the vectorised path ~6x dearer there): the same
        arithmetic as :func:`~fgfusion.graph.factors.heading_residual_jacobian`,
        :meth:`Problem.mag_sigma_at` and the kernels' weights (tests/test_graph_factors.py holds
        the two paths equal)."""
        prob = self.prob
        p = prob.p
        ks = ks if isinstance(ks, list) else np.atleast_1d(ks).astype(int).tolist()
        if gate is None and (p.mag_gate_norm or p.mag_gate_dip_rad):
            gate = prob.mag_gate(R, np.array(ks, int))
        if self._mag_lists is None:  # (the keyframes' fields, counts and gyro norms, read per call)
            self._mag_lists = (prob.up.tolist(), prob.mag_var.tolist(), prob.kf_mag.tolist(),
                               prob.kf_mag_count.tolist(), prob.kf_gyr_norm.tolist())
        (ux, uy, uz), (vx, vy, vz), kf_mag, kf_count, kf_gyr = self._mag_lists
        floor2 = p.mag_floor_rad**2
        gain, kern, psi = prob.mag_gyro_gain, p.mag_huber_k, prob.psi_ref
        m_b = [kf_mag[k] for k in ks] if field is None else np.asarray(field, float).tolist()
        count, gyr = [kf_count[k] for k in ks], [kf_gyr[k] for k in ks]
        keys = [X(k) for k in ks]
        if lin_values is None:
            lin_values = gtsam.Values()
            for j, key in enumerate(keys):
                fx.insert_rot3(lin_values, key, R[j])
        noise = fx.unit_noise(1)
        out = []
        rows = []  # stacked: (key, whitened Jacobian row, whitened right-hand side) per keyframe
        for j, (key, Rj) in enumerate(zip(keys, np.asarray(R, float).tolist())):
            (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = Rj
            mx, my, mz = m_b[j]
            hx, hy, hz = r00 * mx + r01 * my + r02 * mz, r10 * mx + r11 * my + r12 * mz, r20 * mx + r21 * my + r22 * mz
            r0 = -((-(math.atan2(hy, hx) - psi) + math.pi) % (2.0 * math.pi) - math.pi)  # rot.wrap_angle
            wx, wy, wz = uy * hz - uz * hy, uz * hx - ux * hz, ux * hy - uy * hx  # up × h
            hxy = max(math.sqrt(wx * wx + wy * wy + wz * wz), 1e-12)
            ax, ay, az = wx / hxy, wy / hxy, wz / hxy
            bx, by, bz = r00 * ax + r10 * ay + r20 * az, r01 * ax + r11 * ay + r21 * az, r02 * ax + r12 * ay + r22 * az
            var = bx * bx * vx + by * by * vy + bz * bz * vz
            sig = math.sqrt(var / (hxy * hxy) / max(count[j], 1.0) + floor2) + gain * gyr[j]
            if extra_sigma is not None:
                sig += float(extra_sigma[j])
            if not weights:
                w = 1.0
            elif p.mag_kernel == "cauchy":
                q = abs(r0) / sig / kern
                w = 1.0 / (1.0 + q * q)
            else:
                e = abs(r0) / sig
                w = 1.0 if e <= kern else kern / max(e, 1e-300)
            if gate is not None and not gate[j]:
                w = 1e-12
            W = math.sqrt(w) / sig
            if stacked:
                rows.append((key, (W * r20, W * r21, W * r22), -(W * r0)))
                continue
            jf = gtsam.JacobianFactor(key, np.array([[W * r20, W * r21, W * r22]]), np.array([-(W * r0)]), noise)
            out.append(gtsam.LinearContainerFactor(jf, lin_values))
        for c in range(0, len(rows), 3):
            out.append(gtsam.LinearContainerFactor(fx.block_rows_factor(rows[c:c + 3]), lin_values))
        return out

    def slam_factors(self, ss: np.ndarray, Xk: np.ndarray, As: dict, Cs: dict,
                     lin_values: gtsam.Values | None = None, runs=None) -> list:
        """Linearised SLAM factors for SLAM samples ``ss`` at keyframe orientations Xk (len(ss), 3, 3),
        and the alignment rotations ``As`` {drift key: (3, 3)}, ``Cs`` {mount key: (3, 3)}; ``lin_values``: Values
        already holding these (each factor copies its own keys). What does not depend on the
        linearisation point (each sample's keys, dR, Z, W) is the Problem's, per sample, built
        before any call; a call (the online modes': one per update, a few samples) computes the
        residuals, the Huber weights and the whitened blocks in one numpy pass
        (:func:`~fgfusion.graph.factors.slam_whitened_system`). ``runs``: None, a factor per
        sample; else where in ``ss`` each run of samples sharing their keys starts
        (:meth:`slam_runs`), a factor per run with its samples' rows stacked (the same Gaussian)."""
        prob = self.prob
        ss = np.asarray(ss, int)
        dkey = prob.slam_drift_key[ss]
        mkey = prob.slam_mount_key[ss]
        if (dkey == dkey[0]).all():  # (one drift key: the usual online update) one A and C for all
            uk, um = dkey[:1], mkey[:1]
            A, C = As[int(uk[0])], Cs[int(um[0])]
        else:
            uk, inv = np.unique(dkey, return_inverse=True)
            A = np.array([As[int(j)] for j in uk])[inv]
            um, inv = np.unique(mkey, return_inverse=True)
            C = np.array([Cs[int(m)] for m in um])[inv]
        few = None
        if len(ss) <= FEW_SLAM_SAMPLES:  # (an online update's few samples: plain floats)
            A9 = np.asarray(A, float).reshape(-1, 9).tolist()
            C9 = np.asarray(C, float).reshape(-1, 9).tolist()
            few = fx.slam_whitened_rows_few(np.asarray(Xk, float).reshape(-1, 9).tolist(),
                                            prob.slam_dR[ss].reshape(-1, 9).tolist(),
                                            A9 * len(ss) if len(A9) == 1 else A9, C9 * len(ss) if len(C9) == 1 else C9,
                                            prob.slam_Z[ss].reshape(-1, 9).tolist(), prob.slam_W[ss].reshape(-1, 9).tolist(),
                                            prob.p.slam_huber_k)
        if few is None:
            r0, blocks, b = fx.slam_whitened_system(Xk, prob.slam_dR[ss], A, C, prob.slam_Z[ss], prob.slam_W[ss],
                                                    prob.p.slam_huber_k)
        if lin_values is None:
            lin_values = gtsam.Values()
            kf = prob.slam_kf[ss]
            first = np.unique(kf, return_index=True)[1]  # (each keyframe's X once)
            fx.insert_rot3s(lin_values, (np.uint64(X(0)) + kf[first].astype(np.uint64)).tolist(), Xk[first])
            for j in uk.tolist():
                fx.insert_rot3(lin_values, akey(j), As[j])
            for m in um.tolist():
                fx.insert_rot3(lin_values, ckey(m), Cs[m])
        if few is not None:
            return fx.stacked_rows_factors(self.slam_keys[ss].tolist(), few, lin_values,
                                           range(len(ss)) if runs is None else runs)
        if runs is not None:
            return fx.stacked_linear_factors(self.slam_keys[ss], blocks, b, lin_values, runs)
        return fx.linear_factors(self.slam_keys[ss], blocks, b, lin_values)

    def slam_alignment_factors(self, ss: np.ndarray, Xk: np.ndarray, As: dict, Cs: dict,
                               lin_values: gtsam.Values, runs=None) -> list:
        """SLAM samples ``ss`` as factors on their alignment keys alone (A_j, C_m), each sample's
        keyframe held at ``Xk`` (len(ss), 3, 3): :meth:`slam_factors`' whitened, Huber-weighted rows
        at the same point without the X block (the residual's Jacobians in A and C do not depend
        on which keys are free). ``runs``: where in ``ss`` each factor's samples start (they share
        one drift key, hence one A_j and one C_m); None: a factor per run of one drift key.
        ``lin_values`` holds the A and C keys. Full-history iSAM2's backlog at the SLAM's join
        (online.py): the samples of keyframes estimated long before inform A and C without
        re-eliminating the history they lie on."""
        prob = self.prob
        ss = np.asarray(ss, int)
        dkey, mkey = prob.slam_drift_key[ss], prob.slam_mount_key[ss]
        uk, inv = np.unique(dkey, return_inverse=True)
        A = np.array([As[int(j)] for j in uk])[inv]
        um, inv = np.unique(mkey, return_inverse=True)
        C = np.array([Cs[int(m)] for m in um])[inv]
        _, blocks, b = fx.slam_whitened_system(Xk, prob.slam_dR[ss], A, C, prob.slam_Z[ss], prob.slam_W[ss],
                                               prob.p.slam_huber_k)
        if runs is None:
            runs = self.slam_alignment_runs(ss)
        bounds = np.append(np.asarray(runs, int), len(ss)).tolist()
        keys = self.slam_keys[ss][:, 1:].tolist()
        out = []
        for s0, s1 in zip(bounds[:-1], bounds[1:]):
            n = 3 * (s1 - s0)
            ka, kc = keys[s0]
            jf = gtsam.JacobianFactor(ka, blocks[1][s0:s1].reshape(n, 3), kc, blocks[2][s0:s1].reshape(n, 3),
                                      b[s0:s1].reshape(n), fx.unit_noise(n))
            out.append(gtsam.LinearContainerFactor(jf, lin_values))
        return out

    def slam_alignment_runs(self, ss: np.ndarray) -> np.ndarray:
        """Where in ``ss`` (SLAM samples in time order) each run of one drift key starts (one
        :meth:`slam_alignment_factors` factor's keys)."""
        dk = self.prob.slam_drift_key[np.asarray(ss, int)]
        return np.flatnonzero(np.r_[True, dk[1:] != dk[:-1]])

    def slam_runs(self, ss: np.ndarray) -> np.ndarray:
        """Where in ``ss`` (SLAM samples in time order) each run of samples of one keyframe and
        drift key (one factor's keys: a drift key has one mount key) starts."""
        kf, dk = self.prob.slam_kf[ss], self.prob.slam_drift_key[ss]
        return np.flatnonzero(np.r_[True, (kf[1:] != kf[:-1]) | (dk[1:] != dk[:-1])])

    @property
    def slam_keys(self) -> np.ndarray:
        """(n_slam, 3) the keys (X_k, A_j, C_m) of each SLAM sample's factor, for every sample at
        once (a Symbol is its character in the top byte and its index below: no per-key call)."""
        if self._slam_keys is None:
            prob = self.prob
            self._slam_keys = np.stack([np.uint64(X(0)) + prob.slam_kf.astype(np.uint64),
                                        np.uint64(akey(0)) + prob.slam_drift_key.astype(np.uint64),
                                        np.uint64(ckey(0)) + prob.slam_mount_key.astype(np.uint64)], axis=1)
        return self._slam_keys

    def drift_between(self, j0: int, j1: int, A: np.ndarray | None = None) -> list:
        """The links from drift key j0 to the next one in use, j1: the camera-side drift walk
        C_m0 -> C_m1 of their mount keys where those differ (a drift slot passed; none where only
        the SLAM re-initialised: the mount is the same), and the A_j0 -> A_j1 link within a
        segment (a re-initialised SLAM's world is a new A): stiff, but about the nav vertical a
        walk of ``slam_heading_walk_rad_per_sqrt_s`` when set (the SLAM's heading error wanders:
        its relative heading over seconds is worse than the gyro's), the vertical taken in A's
        local frame at ``A`` (R_nav_slam, the estimate known then)."""
        prob = self.prob
        p = prob.p
        out = []
        m0, m1 = prob.drift_key_mount[int(j0)], prob.drift_key_mount[int(j1)]
        if m1 != m0:
            # (no drift chain, one mount key: no link; a walk of 0 would be an infinite
            # information iSAM2 cannot eliminate, "indeterminate system")
            sig_c = max(p.slam_drift_rad_per_sqrt_s * np.sqrt((m1 - m0) * p.slam_drift_every_s), STIFF_LINK_RAD)
            out.append(gtsam.BetweenFactorRot3(ckey(m0), ckey(m1), gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(3, sig_c)))
        if prob.drift_key_segment[int(j0)] == prob.drift_key_segment[int(j1)]:
            dt = max(j1 - j0, 1) * p.slam_drift_every_s
            sig_a = max(p.nav_slam_walk_rad_per_sqrt_s * np.sqrt(dt), STIFF_LINK_RAD)
            walk_h = float((getattr(prob, "slam_heading_walk", None) or {}).get(int(j1), 0.0))
            if walk_h > 0 and A is not None:
                # Between's error is Log(A_j0⁻¹ A_j1), in A's local frame: the vertical there is Aᵀ·up
                u = np.asarray(A, float).T @ prob.up
                sig_h = walk_h * np.sqrt(dt)
                cov = sig_a**2 * np.eye(3) + (sig_h**2 - sig_a**2) * np.outer(u, u)
                model = gtsam.noiseModel.Gaussian.Covariance(cov)
            else:
                model = gtsam.noiseModel.Isotropic.Sigma(3, sig_a)
            out.append(gtsam.BetweenFactorRot3(akey(j0), akey(j1), gtsam.Rot3(), model))
        return out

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
    h = np.einsum("kij,kj->ki", R[prob.mag_aiding], prob.kf_mag[prob.mag_aiding])
    down = -prob.up
    inc = np.arctan2(h @ down, np.linalg.norm(h - np.outer(h @ down, down), axis=1))
    quiet = np.abs(prob.kf_acc_norm[prob.mag_aiding] - G) < 0.02 * G
    return float(np.median(inc[quiet] if quiet.sum() > 10 else inc))


def imu_rate(prob: Problem, Rk: np.ndarray, cov_k: np.ndarray | None, bias_k: np.ndarray,
             samples: np.ndarray | None = None):
    """Per-sample quaternions (bias-corrected gyro from the keyframe) and propagated covariance;
    ``Rk``: the keyframes' rotations, (K, 3, 3) matrices or (K, 4) quaternions wxyz (a caller that
    has converted them already: the same numbers); ``samples``: those samples only (live: the ones
    to emit; the same numbers as all's)."""
    if samples is None:
        i = np.arange(len(prob.t))
        k = prob.kf_of_sample
        Q, row = prob.interval_rotations(bias_k), k
    else:
        i = np.asarray(samples, int)
        k = prob.kf_of_sample[i]
        ks, row = np.unique(k, return_inverse=True)  # only their keyframes' rotations
        Q = prob.interval_rotations(bias_k, rows=ks)
    jj = i - prob.kf_idx[k]
    dq = Q[row, jj]
    qk = Rk if Rk.shape[-1] == 4 else rot.from_matrix(Rk)
    q = rot.normalize(rot.mul(qk[k], dq))
    cov = None
    if cov_k is not None:
        cov = _propagated_cov(fx.mat(dq), cov_k, k, prob.t[i] - prob.kf_t[k], prob.gyro_cov_ct)
    return q, cov, bias_k[k]


def _propagated_cov(D: np.ndarray, cov_k: np.ndarray, k: np.ndarray, dt: np.ndarray, gyro_cov_ct: np.ndarray) -> np.ndarray:
    """``Dᵀ·Σ_k·D + Δt·Σ_gyro`` per sample (D (N, 3, 3) the gyro rotation from its keyframe k,
    Σ_k = ``cov_k[k]``, Δt (N,) from the keyframe): on the entries' contiguous rows (N each, the
    products written out; numpy's stacked 3×3 matmul pays a call per matrix, ~3x slower), the six
    entries of the symmetric result once (equal to the products to round-off, symmetric exactly)."""
    Ds = np.ascontiguousarray(np.moveaxis(D, 0, -1))  # (3, 3, N)
    Cs = np.moveaxis(cov_k, 0, -1)[:, :, k]  # (3, 3, N)
    Mc = [[Cs[a, 0] * Ds[0, j] + Cs[a, 1] * Ds[1, j] + Cs[a, 2] * Ds[2, j] for j in range(3)] for a in range(3)]  # Σ_k·D
    G = 0.5 * (np.asarray(gyro_cov_ct, float) + np.asarray(gyro_cov_ct, float).T)
    out = np.empty((3, 3, len(dt)))
    for a in range(3):
        for b in range(a, 3):
            out[a, b] = Ds[0, a] * Mc[0][b] + Ds[1, a] * Mc[1][b] + Ds[2, a] * Mc[2][b] + dt * G[a, b]
            if b != a:
                out[b, a] = out[a, b]
    return np.ascontiguousarray(np.moveaxis(out, -1, 0))
