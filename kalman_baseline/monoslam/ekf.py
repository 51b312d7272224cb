"""EKF MonoSLAM with inverse-depth features and 1-point RANSAC (thesis ch. 1; Davison et al.,
"MonoSLAM", IEEE T-PAMI 29(6), 2007; Civera, Davison & Montiel, T-RO 2008; Civera, Grasa,
Davison & Montiel, "1-point RANSAC for EKF filtering", J. Field Robotics 27(5), 2010).

State (1.7): ``x = [r, q, v, ω, y_1 … y_n]`` — camera centre ``r`` and orientation ``q`` (camera
-> world) in the SLAM world frame (the first camera frame), linear velocity ``v`` (world) and
angular velocity ``ω`` (camera frame), then features, each either inverse depth
``(x, y, z, θ, φ, ρ)`` (1.16) or, once its depth is certain (linearity index), a point
``(X, Y, Z)``. ``P`` is the full covariance (1.9).

Per image: predict with the constant-velocity (1.12–1.13) or constant-position (1.11) model;
predict every feature's pixel and its 2×2 innovation covariance ``S``; search each visible
feature's patch — warped by the affine map the predicted camera motion induces on a plane through
the feature facing its first camera — by normalised cross-correlation (``cv2.matchTemplate``)
inside its 95 % ellipse; reject outliers by 1-point RANSAC: every match in turn proposes a state
(one-measurement EKF mean update), the proposal with the most matches within a pixel threshold
wins, its inliers update the EKF, then the remaining matches whose innovation is χ²-compatible
with the updated state ("high-innovation inliers") update it again; manage the map (delete
features that keep failing, convert certain ones to XYZ, add Shi-Tomasi corners by undelayed
initialisation (1.21–1.23) to keep enough visible).
Civera draws hypotheses at random with an adaptive count; here every match is tried once (at most
a few dozen, vectorised), which contains the random draws and is deterministic.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from . import geometry as g

log = logging.getLogger(__name__)

_CHI2_2_95 = 5.991
_CHI2_2_99 = 9.210


@dataclass
class MonoSLAMParams:
    """Parameters (SI units; pixels where named)."""

    motion_model: str = "constant_velocity"  # or "constant_position" (1.11)
    # m/s² linear acceleration impulses (1.13; m/s for constant position). Real hand-held motion
    # near a scene a metre or two away (EuRoC MH_01's first 16 s) needs 2–4: at 0.6 (tuned on the
    # rendered thesis experiment, which is mostly rotation) the translation cannot follow, the
    # parallax is explained by rotation and the filter diverged after 9 s (73° RMSE; 1.5: 7.9°,
    # 3: 0.62° at 376×240). The rendered experiment does as well at 3 as at 0.6 (0.052° vs
    # 0.060° RMSE, 40 s, seed 0). benchmarks/bench_monoslam.py
    sigma_a: float = 3.0
    sigma_alpha: float = 2.0  # rad/s² angular acceleration impulses (1.13); rad/s for constant position
    sigma_pixel: float = 1.0  # measurement noise, px
    min_depth_m: float = 1.0  # ρ0 = 1/(2 d_min), σρ = 1/(4 d_min): ρ ∈ [0, 1/d_min] at 95 % (1.21)
    patch_half: int = 6  # matched template (2h+1)²
    source_half: int = 12  # stored patch the template is warped from
    ncc_threshold: float = 0.8
    target_visible: int = 20  # add features while fewer are predicted in view
    max_new_per_frame: int = 6
    max_features: int = 60  # map cap; the least recently seen go first
    max_search_half_px: float = 60.0  # features whose ellipse is larger are not searched
    ransac_threshold_px: float = 2.0
    delete_min_searches: int = 10
    delete_match_ratio: float = 0.5
    linearity_threshold: float = 0.1
    sigma_v0: float = 0.025  # initial velocity std, m/s
    sigma_w0: float = 0.025  # initial angular velocity std, rad/s
    min_corner_distance_px: float = 0.0  # 0: width / 16
    corner_quality: float = 0.01
    grid: tuple[int, int] = (4, 3)  # new features go to the emptiest cells of this grid; (1, 1): strongest corners
    # what real images need (each switch exists to measure the error it removes on EuRoC MH_01:
    # benchmarks/bench_monoslam.py --real): the calibrated radial-tangential distortion in the
    # measurement model (False: a plain pinhole on the raw images); new patches initialised while
    # features leave the view (False: only the first image's); the match score, "zncc" (zero-mean
    # NCC: invariant to the gain and offset of an exposure change) or "ssd" (raw grey levels)
    use_distortion: bool = True
    reinit_features: bool = True
    match_score: str = "zncc"
    ssd_max_rms: float = 12.0  # "ssd": accept a match whose RMS grey-level difference is below this
    record: bool = False  # keep per-image feature details in FrameResult.extras["features"]

    @property
    def rho0(self) -> float:
        return 1.0 / (2.0 * self.min_depth_m)

    @property
    def sigma_rho(self) -> float:
        return 1.0 / (4.0 * self.min_depth_m)


@dataclass
class Feature:
    kind: str  # "id" or "xyz"
    patch: np.ndarray  # (2s+1)² source patch from the first image
    r0: np.ndarray  # camera centre when first seen
    rays: np.ndarray  # (3, 3) world rays of the first pixel and of its +x, +y neighbours
    uid: int
    born: int
    n_search: int = 0
    n_match: int = 0
    last_seen: int = 0
    last_searched: int = -1

    @property
    def size(self) -> int:
        return 6 if self.kind == "id" else 3


@dataclass
class FrameResult:
    t: float
    q_wc: np.ndarray
    cov_rot: np.ndarray
    r: np.ndarray
    n_features: int
    n_visible: int
    n_searched: int
    n_matched: int
    n_inliers: int
    n_added: int
    seconds: float
    extras: dict = field(default_factory=dict)


class MonoSLAM:
    """The filter. ``step(image, t)`` processes one grey uint8 image and returns a
    :class:`FrameResult`."""

    def __init__(self, camera: g.Camera, params: MonoSLAMParams | None = None):
        self.p = params or MonoSLAMParams()
        if not self.p.use_distortion and camera.has_dist:
            camera = g.Camera(camera.K, None, camera.width, camera.height)
        self.cam = camera
        if self.p.motion_model not in ("constant_velocity", "constant_position"):
            raise ValueError(f"MonoSLAMParams.motion_model: {self.p.motion_model!r}")
        if self.p.match_score not in ("zncc", "ssd"):
            raise ValueError(f"MonoSLAMParams.match_score: {self.p.match_score!r}; expected 'zncc' or 'ssd'")
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.features: list[Feature] = []
        self.frame_index = -1
        self.t_prev = None
        self._uid = 0
        self._offs: np.ndarray | None = None

    # -------------------------------------------------------------------------------- state
    def _offsets(self) -> np.ndarray:
        """State index of each feature's first parameter (cached until the map changes)."""
        if self._offs is None or len(self._offs) != len(self.features):
            sizes = np.array([f.size for f in self.features], int)
            self._offs = (13 + np.concatenate([[0], np.cumsum(sizes)[:-1]]) if len(sizes)
                          else np.zeros(0, int))
        return self._offs

    def _gather(self, x: np.ndarray, idx: list[int], offs: np.ndarray):
        """Parameter arrays of features ``idx`` split by kind, and the order they come back in."""
        ids = [i for i in idx if self.features[i].kind == "id"]
        xyz = [i for i in idx if self.features[i].kind == "xyz"]
        y_id = x[..., offs[ids, None] + np.arange(6)] if ids else np.zeros(x.shape[:-1] + (0, 6))
        y_xyz = x[..., offs[xyz, None] + np.arange(3)] if xyz else np.zeros(x.shape[:-1] + (0, 3))
        return ids, xyz, y_id, y_xyz

    def _measure(self, idx: list[int], jac: bool = True):
        """Predictions for features ``idx`` (in that order) at the current state; with ``jac``
        also the dense Jacobian H (2m × N)."""
        offs = self._offsets()
        ids, xyz, y_id, y_xyz = self._gather(self.x, idx, offs)
        order = ids + xyz
        r, q = self.x[0:3], self.x[3:7]
        if not jac:
            uv, hz = g.measure(self.cam, r, q, y_id, y_xyz, jac=False)
        else:
            uv, hz, Jc, Jid, Jxyz = g.measure(self.cam, r, q, y_id, y_xyz)
        # back to the order asked for
        pos = {f: k for k, f in enumerate(order)}
        perm = np.array([pos[i] for i in idx], int) if idx else np.zeros(0, int)
        uv, hz = uv[perm], hz[perm]
        if not jac:
            return uv, hz, None
        m = len(idx)
        H = np.zeros((2 * m, self.x.shape[0]))
        if m:
            H[:, 0:7] = Jc[perm].reshape(2 * m, 7)
            where = {f: k for k, f in enumerate(idx)}
            for lst, J, size in ((ids, Jid, 6), (xyz, Jxyz, 3)):
                if not lst:
                    continue
                # position of each of these features in the requested order
                kpos = np.array([where[i] for i in lst], int)
                rows = (2 * kpos[:, None] + np.arange(2))[:, :, None]
                cols = (offs[lst][:, None] + np.arange(size))[:, None, :]
                H[rows, cols] = J
        return uv, hz, H

    def _innovation(self, H: np.ndarray):
        """``P Hᵀ`` and ``S = H P Hᵀ + R``, using only H's non-zero columns (camera + the
        measured features: the rest of the map does not enter)."""
        cols = np.flatnonzero(np.any(H != 0, axis=0))
        Hc = H[:, cols]
        PHt = self.P[:, cols] @ Hc.T
        S = Hc @ PHt[cols] + self.p.sigma_pixel**2 * np.eye(H.shape[0])
        return PHt, 0.5 * (S + S.T)

    def _normalise_q(self) -> None:
        q = self.x[3:7]
        Jn = g.dnormalize(q)
        self.x[3:7] = q / np.linalg.norm(q)
        self.P[3:7, :] = Jn @ self.P[3:7, :]
        self.P[:, 3:7] = self.P[:, 3:7] @ Jn.T

    def _update(self, idx: list[int], z: np.ndarray) -> None:
        """EKF update with measurements ``z`` (m, 2) of features ``idx``."""
        if not idx:
            return
        h, _, H = self._measure(idx)
        PHt, S = self._innovation(H)
        K = np.linalg.solve(S, PHt.T).T
        self.x = self.x + K @ (z - h).ravel()
        self.P = self.P - K @ PHt.T
        self.P = 0.5 * (self.P + self.P.T)
        self._normalise_q()

    # -------------------------------------------------------------------------------- map
    def _add_features(self, img: np.ndarray, n_new: int, avoid_uv: np.ndarray) -> int:
        import cv2

        if n_new <= 0:
            return 0
        h, w = img.shape
        s = self.p.source_half + 1
        mask = np.zeros_like(img, np.uint8)
        mask[s:h - s, s:w - s] = 255
        md = self.p.min_corner_distance_px or max(8.0, w / 16.0)
        for u, v in np.round(avoid_uv).astype(int):
            cv2.circle(mask, (int(u), int(v)), int(md), 0, -1)
        pts = cv2.goodFeaturesToTrack(img, maxCorners=max(8 * n_new, 64), qualityLevel=self.p.corner_quality,
                                      minDistance=md, mask=mask, blockSize=5)
        if pts is None:
            return 0
        uv = self._spread(np.round(pts.reshape(-1, 2)).astype(float), avoid_uv, n_new, w, h)
        r, q = self.x[0:3], self.x[3:7]
        y, Jr, Jq, Juv, Jrho = g.init_feature(self.cam, r, q, uv, self.p.rho0)
        n = uv.shape[0]
        N = self.x.shape[0]
        Jx = np.concatenate([Jr, Jq], axis=2).reshape(6 * n, 7)  # ∂y/∂[r, q]
        P_rq = self.P[0:7, :]
        P_new_old = Jx @ P_rq
        P_new_new = Jx @ self.P[0:7, 0:7] @ Jx.T
        Rpix = self.p.sigma_pixel**2
        for k in range(n):
            blk = slice(6 * k, 6 * k + 6)
            P_new_new[blk, blk] += Rpix * Juv[k] @ Juv[k].T + self.p.sigma_rho**2 * np.outer(Jrho, Jrho)
        Pn = np.zeros((N + 6 * n, N + 6 * n))
        Pn[:N, :N] = self.P
        Pn[N:, :N] = P_new_old
        Pn[:N, N:] = P_new_old.T
        Pn[N:, N:] = P_new_new
        self.P = 0.5 * (Pn + Pn.T)
        self.x = np.concatenate([self.x, y.ravel()])
        R = g.rotmat(q)
        s0 = self.p.source_half
        offs = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
        for k in range(n):
            u, v = int(uv[k, 0]), int(uv[k, 1])
            rays_c, _ = self.cam.pixel_to_ray(uv[k] + offs)
            self.features.append(Feature(
                "id", img[v - s0:v + s0 + 1, u - s0:u + s0 + 1].copy(), r.copy(), rays_c @ R.T,
                self._uid, self.frame_index, last_seen=self.frame_index))
            self._uid += 1
        return n

    def _spread(self, cand: np.ndarray, occupied: np.ndarray, n_new: int, w: int, h: int) -> np.ndarray:
        """Pick ``n_new`` of the corners ``cand`` (strongest first) spread over the image: a
        ``grid`` of cells, the emptiest cells first (Davison and Civera initialise features in
        image regions that hold none, which keeps rotation and translation separable and every
        axis observed)."""
        gx, gy = self.p.grid
        cell = lambda uv: (np.minimum((uv[:, 0] * gx / w).astype(int), gx - 1)  # noqa: E731
                           + gx * np.minimum((uv[:, 1] * gy / h).astype(int), gy - 1))
        count = np.bincount(cell(occupied), minlength=gx * gy) if len(occupied) else np.zeros(gx * gy, int)
        c_cand = cell(cand)
        taken = np.zeros(len(cand), bool)
        chosen = []
        while len(chosen) < n_new:
            free = [c for c in np.unique(c_cand[~taken])]
            if not free:
                break
            c = min(free, key=lambda c: count[c])
            k = int(np.flatnonzero((c_cand == c) & ~taken)[0])  # the strongest corner there
            taken[k] = True
            chosen.append(k)
            count[c] += 1
        return cand[chosen]

    def _delete(self, which: list[int]) -> None:
        if not which:
            return
        offs = self._offsets()
        drop = np.concatenate([offs[i] + np.arange(self.features[i].size) for i in which])
        keep = np.setdiff1d(np.arange(self.x.shape[0]), drop)
        self.x = self.x[keep]
        self.P = self.P[np.ix_(keep, keep)]
        ws = set(which)
        self.features = [f for i, f in enumerate(self.features) if i not in ws]
        self._offs = None

    def _convert_certain(self) -> int:
        """Inverse depth -> XYZ where the linearity index says the depth is certain (Civera et al.
        2008: ``L = 4 σ_d |cos α| / d1`` below the threshold); the covariance is transported by
        the conversion's Jacobian (1.17), block-wise (O(N²) per conversion)."""
        ids = [i for i, f in enumerate(self.features) if f.kind == "id"]
        if not ids:
            return 0
        offs = self._offsets()
        oi = offs[ids]
        y = self.x[oi[:, None] + np.arange(6)]
        rho = y[:, 5]
        s_rho = np.sqrt(np.maximum(self.P[oi + 5, oi + 5], 0.0))
        u = g.ray_u(y[:, 3], y[:, 4])
        with np.errstate(divide="ignore", invalid="ignore"):
            hw = y[:, 0:3] + u / rho[:, None] - self.x[0:3]
            d1 = np.linalg.norm(hw, axis=1)
            cos_a = np.einsum("ij,ij->i", u, hw) / d1
            L = 4.0 * (s_rho / rho**2) * np.abs(cos_a) / d1
        L = np.where(rho > 0, L, np.inf)
        conv = [i for i, li in zip(ids, L, strict=True) if li < self.p.linearity_threshold]
        for i in sorted(conv, reverse=True):  # from the back: earlier offsets stay valid
            off = int(offs[i])
            p, J = g.id_to_xyz(self.x[off:off + 6])
            N = self.x.shape[0]
            other = np.r_[0:off, off + 6:N]
            onew = np.r_[0:off, off + 3:N - 3]
            A = self.P[np.ix_(other, np.arange(off, off + 6))] @ J.T
            Pn = np.empty((N - 3, N - 3))
            Pn[np.ix_(onew, onew)] = self.P[np.ix_(other, other)]
            Pn[onew, off:off + 3] = A
            Pn[off:off + 3, onew] = A.T
            Pn[off:off + 3, off:off + 3] = J @ self.P[off:off + 6, off:off + 6] @ J.T
            self.P = Pn
            self.x = np.concatenate([self.x[:off], p, self.x[off + 6:]])
            self.features[i].kind = "xyz"
            self._offs = None
        return len(conv)

    # -------------------------------------------------------------------------------- matching
    def _templates(self, idx: list[int], uv_pred: np.ndarray) -> list[np.ndarray | None]:
        """Predicted appearance of each feature: its source patch warped by the local affine
        map of the plane through the feature (normal = its first viewing ray) from the first
        camera to the predicted one."""
        import cv2

        offs = self._offsets()
        feats = [self.features[i] for i in idx]
        ids, xyz, y_id, y_xyz = self._gather(self.x, idx, offs)
        pts = {}
        for i, y in zip(ids, y_id, strict=True):
            rho = max(y[5], 1e-2)
            pts[i] = y[0:3] + g.ray_u(np.array([y[3]]), np.array([y[4]]))[0] / rho
        for i, y in zip(xyz, y_xyz, strict=True):
            pts[i] = y
        m = np.array([pts[i] for i in idx])  # (k, 3)
        r0 = np.array([f.r0 for f in feats])
        rays = np.array([f.rays for f in feats])  # (k, 3, 3)
        nrm = m - r0
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        depth = np.einsum("ki,ki->k", nrm, m - r0)
        t = depth[:, None] / np.einsum("ki,kji->kj", nrm, rays)  # (k, 3)
        P3 = r0[:, None, :] + t[:, :, None] * rays  # first pixel and its neighbours on the plane
        R = g.rotmat(self.x[3:7])
        hc = (P3 - self.x[0:3]) @ R
        uv3 = self.cam.project(hc.reshape(-1, 3)).reshape(-1, 3, 2)
        A = np.stack([uv3[:, 1] - uv3[:, 0], uv3[:, 2] - uv3[:, 0]], axis=2)  # (k, 2, 2)
        ph, s0 = self.p.patch_half, self.p.source_half
        out = []
        for k, f in enumerate(feats):
            det = np.linalg.det(A[k])
            if not np.all(np.isfinite(A[k])) or not 0.4 < abs(det) < 2.5 or np.any(hc[k, :, 2] <= 0):
                out.append(None)
                continue
            M = np.hstack([A[k], (np.array([ph, ph]) - A[k] @ np.array([s0, s0]))[:, None]])
            out.append(cv2.warpAffine(f.patch, M, (2 * ph + 1, 2 * ph + 1), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REPLICATE))
        return out

    def _match(self, i: int, img: np.ndarray, tmpl: np.ndarray, uv: np.ndarray, S: np.ndarray):
        """Measurement of feature ``i`` (a seam for tests that inject outliers)."""
        return self._search(img, tmpl, uv, S)

    def _search(self, img: np.ndarray, tmpl: np.ndarray, uv: np.ndarray, S: np.ndarray):
        """Best NCC match of ``tmpl`` inside the 95 % ellipse (uv, S); None if none passes."""
        import cv2

        ph = self.p.patch_half
        h, w = img.shape
        ax = np.sqrt(_CHI2_2_95 * np.diag(S))
        u0 = int(np.floor(uv[0] - ax[0])) - ph
        u1 = int(np.ceil(uv[0] + ax[0])) + ph + 1
        v0 = int(np.floor(uv[1] - ax[1])) - ph
        v1 = int(np.ceil(uv[1] + ax[1])) + ph + 1
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w), min(v1, h)
        if u1 - u0 < 2 * ph + 1 or v1 - v0 < 2 * ph + 1:
            return None
        if self.p.match_score == "zncc":
            res = cv2.matchTemplate(img[v0:v1, u0:u1], tmpl, cv2.TM_CCOEFF_NORMED)
            thr = self.p.ncc_threshold
        else:  # "ssd": 1 − RMS difference / 255, so that larger is better as for NCC
            n_px = float(tmpl.size)
            res = 1.0 - np.sqrt(cv2.matchTemplate(img[v0:v1, u0:u1], tmpl, cv2.TM_SQDIFF) / n_px) / 255.0
            thr = 1.0 - self.p.ssd_max_rms / 255.0
        # centres of the result cells, gated by the ellipse
        cu = u0 + ph + np.arange(res.shape[1]) - uv[0]
        cv = v0 + ph + np.arange(res.shape[0]) - uv[1]
        Si = np.linalg.inv(S)
        d2 = Si[0, 0] * cu[None, :] ** 2 + 2 * Si[0, 1] * cu[None, :] * cv[:, None] + Si[1, 1] * cv[:, None] ** 2
        res = np.where(d2 <= _CHI2_2_95, res, -1.0)
        iy, ix = np.unravel_index(int(np.argmax(res)), res.shape)
        best = res[iy, ix]
        if not best >= thr:
            return None
        du = dv = 0.0
        if 0 < ix < res.shape[1] - 1 and res[iy, ix - 1] > -1 and res[iy, ix + 1] > -1:
            a, b, c = res[iy, ix - 1], best, res[iy, ix + 1]
            den = a - 2 * b + c
            du = 0.5 * (a - c) / den if den < 0 else 0.0
        if 0 < iy < res.shape[0] - 1 and res[iy - 1, ix] > -1 and res[iy + 1, ix] > -1:
            a, b, c = res[iy - 1, ix], best, res[iy + 1, ix]
            den = a - 2 * b + c
            dv = 0.5 * (a - c) / den if den < 0 else 0.0
        return np.array([u0 + ph + ix + du, v0 + ph + iy + dv])

    # -------------------------------------------------------------------------------- RANSAC
    def _ransac(self, idx: list[int], z: np.ndarray, h: np.ndarray, H: np.ndarray, PHt: np.ndarray,
                S: np.ndarray) -> np.ndarray:
        """1-point RANSAC (Civera et al. 2010): boolean inlier mask of the matches."""
        m = len(idx)
        if m == 0:
            return np.zeros(0, bool)
        if m == 1:
            return np.ones(1, bool)
        nu = z - h
        offs = self._offsets()
        # one-measurement mean updates: dx_i = P H_iᵀ S_i⁻¹ ν_i, only on [r, q] and the matched features
        rows = [np.arange(7)]
        for i in idx:
            rows.append(offs[i] + np.arange(self.features[i].size))
        rows = np.concatenate(rows)
        dx = np.empty((m, rows.size))
        for k in range(m):
            blk = slice(2 * k, 2 * k + 2)
            dx[k] = PHt[rows, blk] @ np.linalg.solve(S[blk, blk], nu[k])
        xs = np.broadcast_to(self.x, (m, self.x.shape[0])).copy()
        xs[:, rows] += dx
        q = xs[:, 3:7] / np.linalg.norm(xs[:, 3:7], axis=1, keepdims=True)
        r = xs[:, 0:3]
        ids, xyz, y_id, y_xyz = self._gather(xs, idx, offs)
        order = ids + xyz
        R = g.rotmat(q)  # (m, 3, 3)
        hw_id = (y_id[:, :, 5:6] * (y_id[:, :, 0:3] - r[:, None, :])
                 + g.ray_u(y_id[:, :, 3], y_id[:, :, 4])) if ids else np.zeros((m, 0, 3))
        hw_xyz = y_xyz - r[:, None, :] if xyz else np.zeros((m, 0, 3))
        hc = np.einsum("bnk,bkl->bnl", np.concatenate([hw_id, hw_xyz], axis=1), R)
        uv = self.cam.project(hc.reshape(-1, 3)).reshape(m, len(order), 2)
        pos = {f: k for k, f in enumerate(order)}
        perm = np.array([pos[i] for i in idx], int)
        uv = uv[:, perm]
        err = np.linalg.norm(uv - z[None], axis=2)  # (hyp, match)
        ok = (err < self.p.ransac_threshold_px) & (hc[:, perm, 2] > 0)
        count = ok.sum(axis=1)
        best = int(np.argmax(count - 1e-6 * np.where(ok, err, 0).sum(axis=1)))
        return ok[best]

    # -------------------------------------------------------------------------------- main
    def _start(self, img: np.ndarray, t: float) -> FrameResult:
        self.x = np.zeros(13)
        self.x[3] = 1.0
        p = self.p
        self.P = np.diag(np.concatenate([np.full(7, 1e-16), np.full(3, p.sigma_v0**2),
                                         np.full(3, p.sigma_w0**2)]))
        if p.motion_model == "constant_position":
            self.P[7:13, 7:13] = 0.0
        added = self._add_features(img, p.target_visible, np.zeros((0, 2)))
        res = self._result(t, 0, 0, 0, 0, added, 0.0)
        if p.record:
            res.extras["features"] = {"uid": np.zeros(0, int), "uv_pred": np.zeros((0, 2)),
                                      "S": np.zeros((0, 2, 2)), "searched": np.zeros(0, bool),
                                      "matched_uid": np.zeros(0, int), "z": np.zeros((0, 2)),
                                      "inlier": np.zeros(0, bool), **self.map_points()}
        return res

    def step(self, img: np.ndarray, t: float) -> FrameResult:
        tic = time.perf_counter()
        if img.ndim != 2 or img.dtype != np.uint8:
            raise ValueError(f"MonoSLAM.step: expected a grey uint8 image, got {img.dtype} {img.shape}")
        self.frame_index += 1
        if self.x is None:
            self.t_prev = t
            res = self._start(img, t)
            res.seconds = time.perf_counter() - tic
            return res
        dt = float(t - self.t_prev)
        if not dt > 0:
            raise ValueError(f"MonoSLAM.step: time must increase (got {self.t_prev!r} -> {t!r})")
        self.t_prev = t
        p = self.p
        # prediction (1.11–1.13): only the camera block and its cross-covariances change
        xv, F, Q = g.predict_camera(self.x[0:13], dt, p.sigma_a, p.sigma_alpha, p.motion_model)
        self.x[0:13] = xv
        self.P[0:13, :] = F @ self.P[0:13, :]
        self.P[:, 0:13] = self.P[:, 0:13] @ F.T
        self.P[0:13, 0:13] += Q
        self.P = 0.5 * (self.P + self.P.T)
        self._normalise_q()

        n_feat = len(self.features)
        allidx = list(range(n_feat))
        uv_all, hz_all, _ = self._measure(allidx, jac=False) if n_feat else (np.zeros((0, 2)), np.zeros(0), None)
        h_img, w_img = img.shape
        mrg = p.patch_half + 1
        vis = ((hz_all > 0) & (uv_all[:, 0] >= mrg) & (uv_all[:, 0] < w_img - mrg)
               & (uv_all[:, 1] >= mrg) & (uv_all[:, 1] < h_img - mrg)) if n_feat else np.zeros(0, bool)
        cand = [i for i in allidx if vis[i]]
        n_searched = 0
        matched, zs = [], []
        inliers: list[int] = []
        rec = {"uid": [], "uv_pred": [], "S": [], "searched": []} if p.record else None
        if cand:
            h, _, H = self._measure(cand)
            PHt, S = self._innovation(H)
            tmpls = self._templates(cand, h)
            keep_rows = []
            for k, i in enumerate(cand):
                Sk = S[2 * k:2 * k + 2, 2 * k:2 * k + 2]
                searchable = not (tmpls[k] is None
                                  or np.sqrt(_CHI2_2_95 * Sk.diagonal().max()) > p.max_search_half_px)
                if rec is not None:
                    for key, v in (("uid", self.features[i].uid), ("uv_pred", h[k]), ("S", Sk),
                                   ("searched", searchable)):
                        rec[key].append(v)
                if not searchable:
                    continue
                n_searched += 1
                self.features[i].n_search += 1
                self.features[i].last_searched = self.frame_index
                zk = self._match(i, img, tmpls[k], h[k], Sk)
                if zk is not None:
                    matched.append(i)
                    zs.append(zk)
                    keep_rows.append(k)
            n_inl = 0
            if matched:
                z = np.array(zs)
                rows = np.concatenate([[2 * k, 2 * k + 1] for k in keep_rows])
                inl = self._ransac(matched, z, h[keep_rows], H[rows], PHt[:, rows], S[np.ix_(rows, rows)])
                low = [i for i, ok in zip(matched, inl, strict=True) if ok]
                self._update(low, z[inl])
                # rescue the high-innovation inliers against the updated state
                rest = [k for k, ok in enumerate(inl) if not ok]
                high = []
                if rest:
                    ridx = [matched[k] for k in rest]
                    h2, hz2, H2 = self._measure(ridx)
                    S2 = H2 @ self.P @ H2.T + p.sigma_pixel**2 * np.eye(2 * len(ridx))
                    for j, k in enumerate(rest):
                        nu = z[k] - h2[j]
                        Sj = S2[2 * j:2 * j + 2, 2 * j:2 * j + 2]
                        if hz2[j] > 0 and nu @ np.linalg.solve(Sj, nu) < _CHI2_2_99:
                            high.append(k)
                    self._update([matched[k] for k in high], z[high])
                inliers = low + [matched[k] for k in high]
                n_inl = len(inliers)
                for i in inliers:
                    self.features[i].n_match += 1
                    self.features[i].last_seen = self.frame_index
        else:
            n_inl = 0
        if rec is not None:
            uid = np.array([f.uid for f in self.features], int)
            inl_set = set(inliers)
            rec = {"uid": np.array(rec["uid"], int), "uv_pred": np.array(rec["uv_pred"]).reshape(-1, 2),
                   "S": np.array(rec["S"]).reshape(-1, 2, 2), "searched": np.array(rec["searched"], bool),
                   "matched_uid": uid[matched] if matched else np.zeros(0, int),
                   "z": np.array(zs).reshape(-1, 2),
                   "inlier": np.array([i in inl_set for i in matched], bool)}

        # map management: delete the ones that keep failing, convert certain ones, add, cap
        bad = [i for i, f in enumerate(self.features)
               if f.n_search >= p.delete_min_searches and f.n_match < p.delete_match_ratio * f.n_search]
        self._delete(bad)
        self._convert_certain()
        n_vis = 0
        avoid = np.zeros((0, 2))
        inview = np.zeros(0, bool)
        if self.features:
            uv_c, hz_c, _ = self._measure(list(range(len(self.features))), jac=False)
            inview = ((hz_c > 0) & (uv_c[:, 0] >= mrg) & (uv_c[:, 0] < w_img - mrg)
                      & (uv_c[:, 1] >= mrg) & (uv_c[:, 1] < h_img - mrg))
            # only features that could be searched now count as visible (one whose patch cannot
            # be warped or whose ellipse is too wide gives no measurement); all block new corners
            searchable = np.array([f.last_searched == self.frame_index for f in self.features])
            n_vis = int((inview & searchable).sum())
            avoid = uv_c[inview]
        added = 0
        if n_vis < p.target_visible and p.reinit_features:
            added = self._add_features(img, min(p.target_visible - n_vis, p.max_new_per_frame), avoid)
        if len(self.features) > p.max_features:
            # the least recently seen go first; features in view and the new ones last
            age = np.array([self.frame_index - f.last_seen for f in self.features], float)
            age[: len(inview)][inview] = -1.0
            age[len(inview):] = -2.0
            n_drop = len(self.features) - p.max_features
            self._delete(sorted(np.argsort(-age, kind="stable")[:n_drop].tolist()))
        res = self._result(t, len(cand), n_searched, len(matched), n_inl, added, time.perf_counter() - tic)
        if rec is not None:
            rec.update(self.map_points())
            res.extras["features"] = rec
        return res

    def map_points(self) -> dict:
        """The map now: ``uid`` (k,), ``xyz`` (k, 3) world points (an inverse-depth feature's at
        its current depth estimate ``p0 + u/ρ``, ρ clipped at 1e-3), ``kind`` (k,) "id"/"xyz"."""
        if not self.features:
            return {"map_uid": np.zeros(0, int), "map_xyz": np.zeros((0, 3)), "map_kind": np.zeros(0, "<U3")}
        offs = self._offsets()
        pts = []
        for f, o in zip(self.features, offs, strict=True):
            y = self.x[o:o + f.size]
            if f.kind == "id":
                pts.append(y[0:3] + g.ray_u(np.array([y[3]]), np.array([y[4]]))[0] / max(y[5], 1e-3))
            else:
                pts.append(y)
        return {"map_uid": np.array([f.uid for f in self.features], int), "map_xyz": np.array(pts),
                "map_kind": np.array([f.kind for f in self.features])}

    def _result(self, t, n_vis, n_searched, n_matched, n_inl, added, seconds) -> FrameResult:
        q = self.x[3:7] / np.linalg.norm(self.x[3:7])
        cov = g.rot_cov_from_quat_cov(q, self.P[3:7, 3:7])
        cov = 0.5 * (cov + cov.T)
        return FrameResult(t=float(t), q_wc=q.copy(), cov_rot=cov, r=self.x[0:3].copy(),
                           n_features=len(self.features), n_visible=n_vis, n_searched=n_searched,
                           n_matched=n_matched, n_inliers=n_inl, n_added=added, seconds=seconds)


def run(frames, times, camera: g.Camera, params: MonoSLAMParams | None = None) -> list[FrameResult]:
    """Run the filter over an iterable of images with their time stamps."""
    slam = MonoSLAM(camera, params)
    return [slam.step(img, float(t)) for img, t in zip(frames, times, strict=True)]
