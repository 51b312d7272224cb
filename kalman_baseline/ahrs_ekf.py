"""The thesis's 7-state quaternion AHRS EKF (ch. 3.4.4, equations 3.36–3.42), faithfully.

State (3.36) ``x = [b_x, b_y, b_z, qs, qx, qy, qz]``: gyro biases in **°/s** (the thesis's unit),
the body-to-NED quaternion (scalar first). Inputs: gyro rates in **°/s**, the time step in s, and
the measurement ``z = [θ, φ, ψ]`` (roll, pitch, yaw; rad) of the inclinometer and compass
(:func:`kalman_baseline.sensors.measure_angles`).

* Process (3.37): bias constant; ``q_k = (I + ½ k Δt Ω(w − b)) q_k−1`` with k = π/180;
  optionally the exact step ``q_k = q_k−1 ⊗ r(k (w − b) Δt)`` (3.24–3.28) (``exact_step``).
* A (3.39 text): I₃ on the biases; ``∂q/∂q = I + ½kΔt Ω(w − b)``; ``∂q/∂b = −½kΔt Ξ(q)`` with
  ``Ω(u) q = Ξ(q) u`` (rows qs, qx, qy, qz: ½kΔt·[x5, x6, x7], [−x4, x7, −x6], [−x7, −x4, x5],
  [x6, −x5, −x4], as printed). For the exact step ``∂q/∂q = P(r)`` (the right-product matrix) and
  ``∂q/∂b = −kΔt Q(q) ∂r/∂σ`` (:func:`exp_jacobian`, the derivative of 3.25–3.28).
* Q (3.38–3.39) added once per step, not scaled by Δt, as the thesis: ``diag(σ²wx, σ²wy, σ²wz,
  σ²g ×4)``; W = I. ``AhrsEkfParams.thesis(bias_walk="characterised")`` replaces the bias terms
  (the thesis's per-step random walk equal to the gyro's white-noise variance) by ``K² Δt`` with K
  a characterised bias random walk (°/s/√s), thousands of times smaller. Not in the thesis either:
  ``quat_noise="gyro"`` replaces the quaternion block σ²g·I₄ by the gyro's white noise carried
  through the process, ``G Σ_w Gᵀ`` with ``G = ½kΔt Ξ(q)`` (Σ_w = ``gyro_var_deg2_s2``, (°/s)²):
  the noise model that the simulated (and a real) gyro actually has.
* h (3.40) = 3.15–3.17 on x4..x7; H (3.41) analytic, zero on the bias columns. **Erratum**: the
  printed ∂ψ/∂qx, ``(2x5·c11 − 2x6·c21)/(c11² + c21²)``, is corrected to
  ``(2x6·c11 − 2x5·c21)/(c11² + c21²)``. All Jacobians are checked by finite differences in
  ``tests/test_kb_ahrs_ekf.py``. R (3.42), V = I. The yaw innovation is wrapped to (−π, π], and so
  is roll's (atan2: ±π for a body mounted upside down relative to FRD, e.g. z up).
* The quaternion's norm — the thesis does not say what it did. θ and ψ (atan2 of quadratics) are
  invariant to scaling q; its φ = asin(2(x4x6 − x5x7)) is not, so the direction along q is only
  spuriously observed, and Q keeps adding σ²g along it. Choices (``norm``):
  ``"project"`` (default): after every predict and update, ``q ← q/|q|`` and
  ``P ← J P Jᵀ`` with ``J = blkdiag(I₃, (I − q̂q̂ᵀ)/|q|)`` (the Jacobian of the normalisation),
  so P lives on the unit sphere's tangent and ``trace(P_q)`` is the 3-DoF attitude uncertainty;
  ``"renormalize"``: q only, P untouched (the variance along q then grows by σ²g per step and
  inflates the trace metric); ``"none"``: the thesis literally. Independently,
  ``invariant_pitch=True`` uses the scale-invariant pitch ``φ = asin(2(x4x6 − x5x7)/|q|²)``.
* Covariances reported: ``quat_cov_trace()`` = trace of the 4×4 quaternion block (the thesis's
  metric, rad² — quaternion units, no conversion); ``rotation_cov()`` = the 3×3 right-perturbation
  rotation-error covariance (``R = R̂ Exp(δθ)``, rad²) mapped by ``δθ = G δq``,
  ``G = 2 [−q_v, qs I − [q_v]×]`` (first order of ``2·vec(q̂* ⊗ (q̂ + δq))``). On the tangent,
  ``trace(Σ_δθ) = 4 trace(P_q)`` exactly.

Not in the thesis, for real motion (off by default): ``nis_gate`` down-weights (``nis_mode=
"inflate"``: R scaled by NIS/(gate·m)) or skips (``"reject"``) an update whose normalised
innovation is implausible; the thesis's own advice is to give the inclinometer less weight in
motion (3.4.2). NaN components of z are simply not measured (the adapter's gates use that).

The batch runner :func:`run` uses a numba-compiled loop when numba is importable (cached on disk;
≈10× faster) and otherwise the same algorithm on numpy, step by step (slower, identical output).
:class:`AhrsEkf` (``backend="auto"``) steps through the compiled ``_k_predict``/``_k_ekf_update``
(≈15× faster per call than its numpy methods, ``backend="python"``, which stay the readable
transcription of 3.37–3.42; ``tests/test_kb_ahrs_ekf.py`` holds the two equal). The ``_k*``
functions are also the EKF steps of :mod:`kalman_baseline.fusion`'s compiled loop.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

from . import quaternion as qm
from . import sensors

__all__ = [
    "K", "measurement", "measurement_jacobian", "process_jacobian", "predict_state", "xi_matrix",
    "exp_jacobian", "initial_state",
    "rotation_error_jacobian", "AhrsEkfParams", "AhrsEkf", "run", "numba_available",
]

log = logging.getLogger(__name__)

K = np.pi / 180.0  # the thesis's k: °/s -> rad/s
NORM_MODES = ("project", "renormalize", "none")


def _wrap(a):
    return -((-a + np.pi) % (2.0 * np.pi) - np.pi)


def xi_matrix(q) -> np.ndarray:
    """Ξ(q) (4×3) with ``Ω(u) q = q ⊗ (0, u) = Ξ(q) u``."""
    qs, qx, qy, qz = q
    return np.array([[-qx, -qy, -qz], [qs, -qz, qy], [qz, qs, -qx], [-qy, qx, qs]])


def exp_jacobian(sigma) -> np.ndarray:
    """∂r/∂σ (4×3) of ``r = [cos(s/2), σ sin(s/2)/s]``, s = |σ| (3.25–3.28)."""
    sigma = np.asarray(sigma, dtype=float)
    s = float(np.linalg.norm(sigma))
    if s > 1e-4:
        a = np.sin(0.5 * s) / s
        da_over_s = (0.5 * np.cos(0.5 * s) * s - np.sin(0.5 * s)) / s**3
    else:  # series: a = ½ − s²/48, (da/ds)/s = −1/24 + s²/960
        a = 0.5 - s * s / 48.0
        da_over_s = -1.0 / 24.0 + s * s / 960.0
    top = -0.5 * a * sigma  # ∂cos(s/2)/∂σ = −½ sin(s/2) σ/s = −½ a σ
    return np.vstack([top, a * np.eye(3) + da_over_s * np.outer(sigma, sigma)])


def measurement(x, invariant_pitch: bool = False) -> np.ndarray:
    """h(x) of (3.40): ``[θ, φ, ψ]`` (rad) from x4..x7 (3.15–3.17)."""
    x4, x5, x6, x7 = x[3], x[4], x[5], x[6]
    c33 = x4 * x4 - x5 * x5 - x6 * x6 + x7 * x7
    c32 = 2.0 * (x6 * x7 + x4 * x5)
    s = 2.0 * (x4 * x6 - x5 * x7)
    if invariant_pitch:
        s = s / (x4 * x4 + x5 * x5 + x6 * x6 + x7 * x7)
    c11 = x4 * x4 + x5 * x5 - x6 * x6 - x7 * x7
    c21 = 2.0 * (x5 * x6 + x4 * x7)
    return np.array([np.arctan2(c32, c33), np.arcsin(min(1.0, max(-1.0, s))), np.arctan2(c21, c11)])


def measurement_jacobian(x, invariant_pitch: bool = False) -> np.ndarray:
    """H = ∂h/∂x (3×7) of (3.41), with the ∂ψ/∂qx typo corrected; zero on the bias columns."""
    x4, x5, x6, x7 = x[3], x[4], x[5], x[6]
    c33 = x4 * x4 - x5 * x5 - x6 * x6 + x7 * x7
    c32 = 2.0 * (x6 * x7 + x4 * x5)
    c11 = x4 * x4 + x5 * x5 - x6 * x6 - x7 * x7
    c21 = 2.0 * (x5 * x6 + x4 * x7)
    s = 2.0 * (x4 * x6 - x5 * x7)
    H = np.zeros((3, 7))
    d1 = c33 * c33 + c32 * c32
    H[0, 3:] = np.array([2 * x5 * c33 - 2 * x4 * c32, 2 * x4 * c33 + 2 * x5 * c32,
                         2 * x7 * c33 + 2 * x6 * c32, 2 * x6 * c33 - 2 * x7 * c32]) / d1
    ds = np.array([2 * x6, -2 * x7, 2 * x4, -2 * x5])
    if invariant_pitch:
        n2 = x4 * x4 + x5 * x5 + x6 * x6 + x7 * x7
        u = s / n2
        du = (ds * n2 - s * 2.0 * np.array([x4, x5, x6, x7])) / (n2 * n2)
        H[1, 3:] = du / np.sqrt(max(1e-300, 1.0 - u * u))
    else:
        H[1, 3:] = ds / np.sqrt(max(1e-300, 1.0 - s * s))
    d3 = c11 * c11 + c21 * c21
    H[2, 3:] = np.array([2 * x7 * c11 - 2 * x4 * c21, 2 * x6 * c11 - 2 * x5 * c21,  # corrected
                         2 * x5 * c11 + 2 * x6 * c21, 2 * x4 * c11 + 2 * x7 * c21]) / d3
    return H


def predict_state(x, gyr_deg_s, dt: float, exact: bool = False) -> np.ndarray:
    """f(x, u): biases constant; quaternion by (3.37), or (3.24) when ``exact``; gyro in °/s."""
    x = np.asarray(x, dtype=float)
    w = K * (np.asarray(gyr_deg_s, dtype=float) - x[:3])
    out = x.copy()
    if exact:
        out[3:] = qm.mul(x[3:], qm.exp_rotvec(w * dt))
    else:
        out[3:] = x[3:] + 0.5 * dt * (qm.omega(w) @ x[3:])
    return out


def process_jacobian(x, gyr_deg_s, dt: float, exact: bool = False) -> np.ndarray:
    """A = ∂f/∂x (7×7) of the process (module doc)."""
    x = np.asarray(x, dtype=float)
    w = K * (np.asarray(gyr_deg_s, dtype=float) - x[:3])
    A = np.eye(7)
    if exact:
        r = qm.exp_rotvec(w * dt)
        A[3:, 3:] = qm.right_matrix(r)
        A[3:, :3] = -K * dt * qm.left_matrix(x[3:]) @ exp_jacobian(w * dt)
    else:
        A[3:, 3:] += 0.5 * dt * qm.omega(w)
        A[3:, :3] = -0.5 * K * dt * xi_matrix(x[3:])
    return A


def rotation_error_jacobian(q) -> np.ndarray:
    """G (3×4): δθ = G δq for the right perturbation, ``G = 2 [−q_v, qs I − [q_v]×]``."""
    qs, qx, qy, qz = q
    return 2.0 * np.array([[-qx, qs, qz, -qy], [-qy, -qz, qs, qx], [-qz, qy, -qx, qs]])


@dataclass
class AhrsEkfParams:
    """Parameters of :class:`AhrsEkf` (thesis units).

    ``Q`` (7×7): per-step process noise, bias block (°/s)², quaternion block rad² (3.39);
    ``R`` (3×3): roll/pitch/yaw measurement noise, rad² (3.42); ``x0`` (7,): initial
    ``[b (°/s), q]``; ``P0`` (7×7): initial covariance in the same units (the thesis gives none:
    default bias σ 10 °/s, quaternion σ 0.03 per component); ``exact_step``: use (3.24) instead of
    (3.37); ``norm``: ``"project"`` | ``"renormalize"`` | ``"none"`` (module doc);
    ``invariant_pitch``: scale-invariant pitch in h. ``quat_noise``: ``"thesis"`` (Q's quaternion
    block, σ²g·I₄ per step) or ``"gyro"`` (``G Σ_w Gᵀ``, G = ½kΔt Ξ(q), with
    ``gyro_var_deg2_s2`` (3,) the gyro's white-noise variances in (°/s)², module doc).
    ``nis_gate`` (not the thesis's): an update whose NIS per measured component (νᵀS⁻¹ν / m)
    exceeds it (e.g. 5 ≈ χ²₃ at 99.8 %) is, with ``nis_mode="inflate"`` (default), applied with R
    scaled by NIS/(gate·m) (a Huber-like down-weighting that lets a persistent offset pull the
    estimate back slowly while an outlier barely moves it), or with ``nis_mode="reject"`` skipped;
    ``nis_gate_reset_samples``: in reject mode, after that many consecutive rejections the next
    update is applied anyway (None = never).
    """

    Q: np.ndarray
    R: np.ndarray
    x0: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    P0: np.ndarray = field(default_factory=lambda: np.diag([100.0] * 3 + [1e-3] * 4))
    exact_step: bool = False
    norm: str = "project"
    invariant_pitch: bool = False
    quat_noise: str = "thesis"
    gyro_var_deg2_s2: np.ndarray = field(
        default_factory=lambda: np.array(sensors.THESIS_GYRO_SIGMA_DEG_S, dtype=float) ** 2)
    nis_gate: float | None = None
    nis_mode: str = "inflate"
    nis_gate_reset_samples: int | None = None

    def __post_init__(self) -> None:
        self.gyro_var_deg2_s2 = np.array(self.gyro_var_deg2_s2, dtype=float).reshape(3)
        if self.nis_mode not in ("inflate", "reject"):
            raise ValueError(f"AhrsEkfParams.nis_mode: expected 'inflate' or 'reject', got {self.nis_mode!r}")
        if self.quat_noise not in ("thesis", "gyro"):
            raise ValueError(f"AhrsEkfParams.quat_noise: expected 'thesis' or 'gyro', got {self.quat_noise!r}")
        self.Q = np.array(self.Q, dtype=float)
        self.R = np.array(self.R, dtype=float)
        self.x0 = np.array(self.x0, dtype=float)
        self.P0 = np.array(self.P0, dtype=float)
        for name, shape in (("Q", (7, 7)), ("R", (3, 3)), ("x0", (7,)), ("P0", (7, 7))):
            arr = getattr(self, name)
            if arr.shape != shape:
                raise ValueError(f"AhrsEkfParams.{name}: expected shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"AhrsEkfParams.{name}: non-finite entries")
        if self.norm not in NORM_MODES:
            raise ValueError(f"AhrsEkfParams.norm: expected one of {NORM_MODES}, got {self.norm!r}")
        if np.linalg.norm(self.x0[3:]) == 0:
            raise ValueError("AhrsEkfParams.x0: the quaternion part is zero")

    @classmethod
    def thesis(cls, *, bias_walk: str = "thesis", bias_walk_deg_s_sqrt_s=0.02, dt: float = 0.02,
               **options) -> AhrsEkfParams:
        """Q and R as printed in the thesis (3.39, 3.42).

        ``bias_walk="characterised"`` replaces Q's bias terms by ``K² Δt`` (K in °/s/√s, scalar or
        per axis; default 0.02, the bound a 20 s rest gives, see
        :func:`kalman_baseline.sensors.bias_walk_bound`; ``dt`` the step in s)."""
        q = np.array(sensors.THESIS_Q_DIAG, dtype=float)
        q = _bias_walk(q, bias_walk, bias_walk_deg_s_sqrt_s, dt)
        return cls(Q=np.diag(q), R=np.diag(sensors.THESIS_R_DIAG), **options)

    @classmethod
    def from_characterisation(cls, char: dict, *, bias_walk: str = "thesis", dt: float | None = None,
                              R_yaw_rad2: float | None = None, **options) -> AhrsEkfParams:
        """Q and R from :func:`kalman_baseline.sensors.characterise_rest` output (``Q_diag``,
        ``R_diag``, and ``bias_walk_deg_s_sqrt_s`` + ``dt_s`` for ``bias_walk="characterised"``).
        A NaN yaw variance (no magnetometer) is replaced by ``R_yaw_rad2`` or the thesis's."""
        q = np.array(char["Q_diag"], dtype=float)
        if bias_walk == "characterised":
            kw = char.get("bias_walk_deg_s_sqrt_s")
            if kw is None:
                raise ValueError("from_characterisation: bias_walk='characterised' needs "
                                 "'bias_walk_deg_s_sqrt_s' in the characterisation (give dt to characterise_rest)")
            step = dt if dt is not None else char.get("dt_s")
            if step is None:
                raise ValueError("from_characterisation: bias_walk='characterised' needs dt")
            q = _bias_walk(q, bias_walk, kw, step)
        else:
            q = _bias_walk(q, bias_walk, None, dt or 0.0)
        r = np.array(char["R_diag"], dtype=float)
        if not np.isfinite(r[2]):
            r[2] = R_yaw_rad2 if R_yaw_rad2 is not None else sensors.THESIS_R_DIAG[2]
        options.setdefault("gyro_var_deg2_s2", np.asarray(char["gyro_sigma_deg_s"], dtype=float) ** 2)
        return cls(Q=np.diag(q), R=np.diag(r), **options)

    def replace(self, **changes) -> AhrsEkfParams:
        return replace(self, **changes)


def _bias_walk(q_diag: np.ndarray, mode: str, k_deg_s_sqrt_s, dt: float) -> np.ndarray:
    q = np.array(q_diag, dtype=float)
    if mode == "thesis":
        return q
    if mode == "characterised":
        k = np.broadcast_to(np.asarray(k_deg_s_sqrt_s, dtype=float), (3,))
        if dt <= 0 or not np.isfinite(dt):
            raise ValueError(f"bias_walk='characterised' needs a positive dt, got {dt!r}")
        q[:3] = k**2 * dt
        return q
    raise ValueError(f"bias_walk must be 'thesis' or 'characterised', got {mode!r}")


class AhrsEkf:
    """The EKF, step by step (numpy). ``x`` (7,), ``P`` (7×7) are public and writable."""

    def __init__(self, params: AhrsEkfParams, *, backend: str = "auto"):
        if backend not in ("auto", "numba", "python"):
            raise ValueError(f"AhrsEkf: backend must be 'auto', 'numba' or 'python', got {backend!r}")
        self.params = params
        self.backend = ("numba" if numba_available() else "python") if backend == "auto" else backend
        self.x = params.x0.copy()
        self.P = params.P0.copy()
        self.last_innovation = np.full(3, np.nan)
        self.last_nis = np.nan
        self.last_accepted = False
        self._rejects = 0
        self.normalize()

    # -- the filter ---------------------------------------------------------------------------
    def predict(self, gyr_deg_s, dt: float) -> None:
        """Propagate with a gyro sample (°/s) over ``dt`` (s); Q added once (3.39)."""
        p = self.params
        if self.backend == "numba":  # the same step compiled (_k_predict)
            x, P = np.array(self.x, dtype=float), np.array(self.P, dtype=float)
            _compiled_helpers()["_k_predict"](x, P, np.asarray(gyr_deg_s, dtype=float), float(dt), p.Q,
                                              bool(p.exact_step), NORM_MODES.index(p.norm),
                                              p.quat_noise == "gyro", p.gyro_var_deg2_s2)
            self.x, self.P = x, P
            return
        A = process_jacobian(self.x, gyr_deg_s, dt, p.exact_step)
        Q = p.Q
        if p.quat_noise == "gyro":
            Gw = 0.5 * K * dt * xi_matrix(self.x[3:])
            Q = Q.copy()
            Q[3:, 3:] = Gw @ np.diag(p.gyro_var_deg2_s2) @ Gw.T
        self.x = predict_state(self.x, gyr_deg_s, dt, p.exact_step)
        self.P = A @ self.P @ A.T + Q
        self.normalize()

    def update(self, z, R=None) -> np.ndarray:
        """Correct with z = [θ, φ, ψ] (rad); NaN entries (e.g. no compass) are skipped.
        Returns the innovation (roll and yaw wrapped); R defaults to the parameters' R."""
        z = np.asarray(z, dtype=float)
        R = self.params.R if R is None else np.asarray(R, dtype=float)
        p = self.params
        if self.backend == "numba":  # the same step compiled (_k_ekf_update)
            x, P = np.array(self.x, dtype=float), np.array(self.P, dtype=float)
            nu, nis, acc, self._rejects = _compiled_helpers()["_k_ekf_update"](
                x, P, z, R, bool(p.invariant_pitch), NORM_MODES.index(p.norm),
                -1.0 if p.nis_gate is None else float(p.nis_gate), p.nis_mode == "inflate",
                -1 if p.nis_gate_reset_samples is None else int(p.nis_gate_reset_samples), self._rejects)
            self.x, self.P = x, P
            self.last_innovation, self.last_nis, self.last_accepted = nu, float(nis), bool(acc)
            return nu
        use = np.flatnonzero(np.isfinite(z))
        inv = self.params.invariant_pitch
        h = measurement(self.x, inv)
        H = measurement_jacobian(self.x, inv)
        nu = np.full(3, np.nan)
        if use.size == 0:
            self.last_innovation, self.last_nis, self.last_accepted = nu, np.nan, False
            return nu
        wrap = [k for k, i in enumerate(use) if i != 1]  # roll and yaw are atan2 angles
        nu_used = self.update_general(z[use], h[use], H[use], R[np.ix_(use, use)], wrap,
                                      gate=self.params.nis_gate)
        nu[use] = nu_used
        self.last_innovation = nu
        return nu

    def update_general(self, z, h, H, R, wrap_indices=(), gate: float | None = None) -> np.ndarray:
        """Generic EKF update with a stacked measurement: ``z``, ``h`` (m,), ``H`` (m×7), ``R``
        (m×m); innovations at ``wrap_indices`` are wrapped to (−π, π] (angles). Returns the
        innovation; ``last_nis`` holds νᵀS⁻¹ν, ``last_accepted`` whether it was applied (``gate``:
        reject when νᵀS⁻¹ν/m exceeds it, with the parameters' reset rule). (The fusion models use
        H = [H_AHRS; H_AHRS].)"""
        z = np.asarray(z, dtype=float)
        h = np.asarray(h, dtype=float)
        H = np.asarray(H, dtype=float)
        R = np.asarray(R, dtype=float)
        nu = z - h
        for i in wrap_indices:
            nu[i] = _wrap(nu[i])
        PHt = self.P @ H.T
        S = H @ PHt + R
        self.last_nis = float(nu @ np.linalg.solve(S, nu))
        if gate is not None and self.last_nis > gate * len(nu):
            if self.params.nis_mode == "inflate":
                R = R * (self.last_nis / (gate * len(nu)))
                S = H @ PHt + R
            else:
                reset = self.params.nis_gate_reset_samples
                if reset is None or self._rejects < reset:
                    self._rejects += 1
                    self.last_accepted = False
                    return nu
        self._rejects = 0
        self.last_accepted = True
        Kg = np.linalg.solve(S, PHt.T).T
        self.x = self.x + Kg @ nu
        IKH = np.eye(7) - Kg @ H
        self.P = IKH @ self.P  # the thesis's (I − KH)P⁻ (appendix A)
        self.P = 0.5 * (self.P + self.P.T)
        self.normalize()
        return nu

    def step(self, gyr_deg_s, dt: float, z) -> np.ndarray:
        self.predict(gyr_deg_s, dt)
        return self.update(z)

    def normalize(self) -> None:
        """Apply the parameters' norm treatment (module doc); ``"none"`` does nothing."""
        mode = self.params.norm
        if mode == "none":
            return
        q = self.x[3:]
        n = np.linalg.norm(q)
        qh = q / n
        self.x[3:] = qh
        if mode == "project":
            J = np.eye(7)
            J[3:, 3:] = (np.eye(4) - np.outer(qh, qh)) / n
            self.P = J @ self.P @ J.T

    # -- read-outs ----------------------------------------------------------------------------
    @property
    def quaternion(self) -> np.ndarray:
        q = self.x[3:]
        return q / np.linalg.norm(q)

    @property
    def bias_deg_s(self) -> np.ndarray:
        return self.x[:3].copy()

    def bias_sigma_deg_s(self) -> np.ndarray:
        return np.sqrt(np.diag(self.P)[:3])

    def quat_cov_trace(self) -> float:
        """Trace of the 4×4 quaternion covariance block (rad² in the thesis's sense)."""
        return float(np.trace(self.P[3:, 3:]))

    def rotation_cov(self) -> np.ndarray:
        """3×3 right-perturbation rotation-error covariance (rad²): ``G P_q Gᵀ`` (module doc)."""
        G = rotation_error_jacobian(self.quaternion)
        return G @ self.P[3:, 3:] @ G.T

    def euler(self) -> np.ndarray:
        return measurement(self.x)


# -- batch runner -----------------------------------------------------------------------------
def initial_state(z0, bias_deg_s=(0.0, 0.0, 0.0)) -> np.ndarray:
    """x0 from a first measurement [θ, φ, ψ] (a NaN yaw starts at 0)."""
    z0 = np.asarray(z0, dtype=float)
    yaw = z0[2] if np.isfinite(z0[2]) else 0.0
    q = qm.from_euler(z0[0], z0[1], yaw)
    return np.concatenate([np.asarray(bias_deg_s, dtype=float), q])


def numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def warm_up() -> None:
    """Compile the numba kernels of :func:`run` now (no-op without numba): a one-time cost after a
    fresh install (then cached on disk), paid here rather than inside a timed or real-time call."""
    if numba_available():
        with compiling("the thesis EKF's loop"):
            run(np.zeros((2, 3)), 0.01, np.zeros((2, 3)), AhrsEkfParams.thesis(), backend="numba")


class compiling:
    """Context manager for a step that may compile numba code: if it lasts longer than
    ``notice_s``, the user is told (a log warning) what is happening and roughly how long."""

    def __init__(self, what: str, expect_s: str = "10-30 s", notice_s: float = 2.0):
        self.what, self.expect_s, self.notice_s = what, expect_s, notice_s

    def __enter__(self):
        import threading
        self._timer = threading.Timer(self.notice_s, log.warning, (
            "compiling %s with numba: one time after a fresh install, about %s on a quiet machine "
            "(cached on disk afterwards)", self.what, self.expect_s))
        self._timer.daemon = True
        self._timer.start()
        return self

    def __exit__(self, *exc):
        self._timer.cancel()
        return False


def run(gyr_deg_s, dt, z_meas, params: AhrsEkfParams, *, backend: str = "auto") -> dict[str, np.ndarray]:
    """Run the EKF over a recording.

    ``gyr_deg_s`` (N, 3) °/s, ``dt`` scalar or (N−1,) s (``dt[k−1] = t_k − t_k−1``), ``z_meas``
    (N, 3) rad (NaN yaw = no compass). Sample k: predict with ``gyr[k−1]`` over ``dt[k−1]`` (the
    gyro sample holds the mean rate over the interval that follows it), then update with
    ``z[k]``; sample 0 is the update of ``params.x0``.
    ``backend``: ``"numba"``, ``"python"`` or ``"auto"`` (numba when importable).

    Returns arrays: ``x`` (N, 7), ``quat`` (N, 4) unit, ``bias_deg_s`` (N, 3), ``bias_var`` (N, 3)
    (°/s)², ``quat_cov_trace`` (N,), ``rot_cov`` (N, 3, 3) rad², ``innovation`` (N, 3) rad,
    ``nis`` (N,), ``accepted`` (N,) bool (the update was applied).
    """
    gyr = np.ascontiguousarray(gyr_deg_s, dtype=float)
    z = np.ascontiguousarray(z_meas, dtype=float)
    n = gyr.shape[0]
    if gyr.ndim != 2 or gyr.shape[1] != 3:
        raise ValueError(f"run: gyr_deg_s must be (N, 3), got {gyr.shape}")
    if z.shape != (n, 3):
        raise ValueError(f"run: z_meas must be ({n}, 3), got {z.shape}")
    dts = np.broadcast_to(np.asarray(dt, dtype=float), (max(n - 1, 0),)).copy() if np.ndim(dt) == 0 \
        else np.ascontiguousarray(dt, dtype=float)
    if dts.shape != (max(n - 1, 0),):
        raise ValueError(f"run: dt must be a scalar or ({n - 1},), got {dts.shape}")
    if not np.all(np.isfinite(gyr)):
        i = int(np.flatnonzero(~np.isfinite(gyr).all(axis=1))[0])
        raise ValueError(f"run: gyr_deg_s non-finite at sample {i}")
    if (dts <= 0).any() or not np.all(np.isfinite(dts)):
        i = int(np.flatnonzero(~(dts > 0))[0])
        raise ValueError(f"run: dt must be positive and finite; bad at interval {i}")
    if backend == "auto":
        backend = "numba" if numba_available() else "python"
    if backend == "numba":
        out = _run_numba(gyr, dts, z, params)
    elif backend == "python":
        out = _run_python(gyr, dts, z, params)
    else:
        raise ValueError(f"run: backend must be 'auto', 'numba' or 'python', got {backend!r}")
    x = out["x"]
    qn = x[:, 3:] / np.linalg.norm(x[:, 3:], axis=1, keepdims=True)
    out["quat"] = qn
    out["bias_deg_s"] = x[:, :3].copy()
    return out


def _run_python(gyr, dts, z, params: AhrsEkfParams) -> dict[str, np.ndarray]:
    n = gyr.shape[0]
    ekf = AhrsEkf(params, backend="python")  # the numpy reference steps
    xs = np.empty((n, 7))
    bias_var = np.empty((n, 3))
    tr = np.empty(n)
    rc = np.empty((n, 3, 3))
    innov = np.full((n, 3), np.nan)
    nis = np.full(n, np.nan)
    accepted = np.zeros(n, bool)
    for k in range(n):
        if k > 0:
            ekf.predict(gyr[k - 1], dts[k - 1])
        innov[k] = ekf.update(z[k])
        nis[k] = ekf.last_nis
        accepted[k] = ekf.last_accepted
        xs[k] = ekf.x
        bias_var[k] = np.diag(ekf.P)[:3]
        tr[k] = ekf.quat_cov_trace()
        rc[k] = ekf.rotation_cov()
    return {"x": xs, "bias_var": bias_var, "quat_cov_trace": tr, "rot_cov": rc,
            "innovation": innov, "nis": nis, "accepted": accepted}


# -- the same loop, scalar code for numba -----------------------------------------------------
def _kernel(gyr, dts, z, Q0, R, x0, P0, exact, norm_mode, inv_pitch, qnoise_gyro, gvar,
            gate, gate_inflate, gate_reset, xs, bias_var, tr, rc, innov, nis, accepted):  # pragma: no cover - compiled
    """Scalar transcription of AhrsEkf's predict/update/normalize (identical algorithm).
    norm_mode: 0 project, 1 renormalize, 2 none."""
    n = gyr.shape[0]
    k = np.pi / 180.0
    Q = Q0.copy()
    x = x0.copy()
    P = P0.copy()
    A = np.zeros((7, 7))
    T = np.zeros((7, 7))
    J = np.zeros((7, 7))
    H = np.zeros((3, 7))
    h = np.zeros(3)
    PHt = np.zeros((7, 3))
    S = np.zeros((3, 3))
    Si = np.zeros((3, 3))
    Kg = np.zeros((7, 3))
    nu = np.zeros(3)
    idx = np.zeros(3, np.int64)
    qn = np.zeros(4)
    r = np.zeros(4)
    Dr = np.zeros((4, 3))
    rejects = 0
    _normalize_k(x, P, J, T, norm_mode)
    for i in range(n):
        if i > 0:
            dt = dts[i - 1]
            wx = k * (gyr[i - 1, 0] - x[0])
            wy = k * (gyr[i - 1, 1] - x[1])
            wz = k * (gyr[i - 1, 2] - x[2])
            qs, qx, qy, qz = x[3], x[4], x[5], x[6]
            if qnoise_gyro:
                # Q_qq = G Σ_w Gᵀ, G = ½kΔt Ξ(q)
                cg = 0.5 * k * dt
                Xi = np.empty((4, 3))
                Xi[0, 0], Xi[0, 1], Xi[0, 2] = -qx, -qy, -qz
                Xi[1, 0], Xi[1, 1], Xi[1, 2] = qs, -qz, qy
                Xi[2, 0], Xi[2, 1], Xi[2, 2] = qz, qs, -qx
                Xi[3, 0], Xi[3, 1], Xi[3, 2] = -qy, qx, qs
                for a in range(4):
                    for b in range(4):
                        acc = 0.0
                        for m in range(3):
                            acc += Xi[a, m] * gvar[m] * Xi[b, m]
                        Q[3 + a, 3 + b] = cg * cg * acc
            for a in range(7):
                for b in range(7):
                    A[a, b] = 1.0 if a == b else 0.0
            if exact:
                sx, sy, sz = wx * dt, wy * dt, wz * dt
                sg = np.sqrt(sx * sx + sy * sy + sz * sz)
                ac = np.cos(0.5 * sg)
                if sg > 1e-4:
                    as_ = np.sin(0.5 * sg) / sg
                    das = (0.5 * np.cos(0.5 * sg) * sg - np.sin(0.5 * sg)) / (sg * sg * sg)
                else:
                    as_ = 0.5 - sg * sg / 48.0
                    das = -1.0 / 24.0 + sg * sg / 960.0
                r[0], r[1], r[2], r[3] = ac, as_ * sx, as_ * sy, as_ * sz
                qn[0] = qs * r[0] - qx * r[1] - qy * r[2] - qz * r[3]
                qn[1] = qs * r[1] + qx * r[0] + qy * r[3] - qz * r[2]
                qn[2] = qs * r[2] - qx * r[3] + qy * r[0] + qz * r[1]
                qn[3] = qs * r[3] + qx * r[2] - qy * r[1] + qz * r[0]
                # right-product matrix P(r)
                A[3, 3], A[3, 4], A[3, 5], A[3, 6] = r[0], -r[1], -r[2], -r[3]
                A[4, 3], A[4, 4], A[4, 5], A[4, 6] = r[1], r[0], r[3], -r[2]
                A[5, 3], A[5, 4], A[5, 5], A[5, 6] = r[2], -r[3], r[0], r[1]
                A[6, 3], A[6, 4], A[6, 5], A[6, 6] = r[3], r[2], -r[1], r[0]
                # ∂q/∂b = −kΔt Q(q) ∂r/∂σ
                sv0, sv1, sv2 = sx, sy, sz
                for c1 in range(3):
                    sc = sx if c1 == 0 else (sy if c1 == 1 else sz)
                    Dr[0, c1] = -0.5 * as_ * sc
                    Dr[1, c1] = das * sv0 * sc
                    Dr[2, c1] = das * sv1 * sc
                    Dr[3, c1] = das * sv2 * sc
                    Dr[1 + c1, c1] += as_
                for c1 in range(3):
                    A[3, c1] = -k * dt * (qs * Dr[0, c1] - qx * Dr[1, c1] - qy * Dr[2, c1] - qz * Dr[3, c1])
                    A[4, c1] = -k * dt * (qx * Dr[0, c1] + qs * Dr[1, c1] - qz * Dr[2, c1] + qy * Dr[3, c1])
                    A[5, c1] = -k * dt * (qy * Dr[0, c1] + qz * Dr[1, c1] + qs * Dr[2, c1] - qx * Dr[3, c1])
                    A[6, c1] = -k * dt * (qz * Dr[0, c1] - qy * Dr[1, c1] + qx * Dr[2, c1] + qs * Dr[3, c1])
            else:
                hx, hy, hz = 0.5 * dt * wx, 0.5 * dt * wy, 0.5 * dt * wz
                qn[0] = qs - hx * qx - hy * qy - hz * qz
                qn[1] = qx + hx * qs + hz * qy - hy * qz
                qn[2] = qy + hy * qs - hz * qx + hx * qz
                qn[3] = qz + hz * qs + hy * qx - hx * qy
                A[3, 4], A[3, 5], A[3, 6] = -hx, -hy, -hz
                A[4, 3], A[4, 5], A[4, 6] = hx, hz, -hy
                A[5, 3], A[5, 4], A[5, 6] = hy, -hz, hx
                A[6, 3], A[6, 4], A[6, 5] = hz, hy, -hx
                c = -0.5 * k * dt
                # ∂q/∂b = −½kΔt Ξ(q)
                A[3, 0], A[3, 1], A[3, 2] = -c * qx, -c * qy, -c * qz
                A[4, 0], A[4, 1], A[4, 2] = c * qs, -c * qz, c * qy
                A[5, 0], A[5, 1], A[5, 2] = c * qz, c * qs, -c * qx
                A[6, 0], A[6, 1], A[6, 2] = -c * qy, c * qx, c * qs
            x[3], x[4], x[5], x[6] = qn[0], qn[1], qn[2], qn[3]
            # P = A P Aᵀ + Q
            for a in range(7):
                for b in range(7):
                    acc = 0.0
                    for m in range(7):
                        acc += A[a, m] * P[m, b]
                    T[a, b] = acc
            for a in range(7):
                for b in range(a, 7):
                    acc = 0.0
                    for m in range(7):
                        acc += T[a, m] * A[b, m]
                    P[a, b] = acc + Q[a, b]
                    P[b, a] = acc + Q[b, a]
            _normalize_k(x, P, J, T, norm_mode)
        # update
        _h_and_H(x, inv_pitch, h, H)
        m = 0
        for j in range(3):
            if np.isfinite(z[i, j]):
                idx[m] = j
                m += 1
        for j in range(3):
            innov[i, j] = np.nan
        if m > 0:
            for a in range(m):
                ja = idx[a]
                d = z[i, ja] - h[ja]
                if ja != 1:
                    d = -((-d + np.pi) % (2.0 * np.pi) - np.pi)
                nu[a] = d
                innov[i, ja] = d
            for a in range(7):
                for b in range(m):
                    acc = 0.0
                    for c2 in range(3, 7):
                        acc += P[a, c2] * H[idx[b], c2]
                    PHt[a, b] = acc
            for a in range(m):
                for b in range(m):
                    acc = R[idx[a], idx[b]]
                    for c2 in range(3, 7):
                        acc += H[idx[a], c2] * PHt[c2, b]
                    S[a, b] = acc
            _inv_small(S, Si, m)
            for a in range(7):
                for b in range(m):
                    acc = 0.0
                    for c2 in range(m):
                        acc += PHt[a, c2] * Si[c2, b]
                    Kg[a, b] = acc
            e = 0.0
            for a in range(m):
                for b in range(m):
                    e += nu[a] * Si[a, b] * nu[b]
            nis[i] = e
            apply = True
            if gate > 0.0 and e > gate * m:
                if gate_inflate:
                    # R scaled by NIS/(gate·m): recompute S, S⁻¹ and K
                    f = e / (gate * m)
                    for a in range(m):
                        for b in range(m):
                            acc = R[idx[a], idx[b]] * f
                            for c2 in range(3, 7):
                                acc += H[idx[a], c2] * PHt[c2, b]
                            S[a, b] = acc
                    _inv_small(S, Si, m)
                    for a in range(7):
                        for b in range(m):
                            acc = 0.0
                            for c2 in range(m):
                                acc += PHt[a, c2] * Si[c2, b]
                            Kg[a, b] = acc
                elif gate_reset < 0 or rejects < gate_reset:
                    rejects += 1
                    apply = False
        else:
            nis[i] = np.nan
            apply = False
        accepted[i] = apply
        if apply:
            rejects = 0
            for a in range(7):
                acc = 0.0
                for b in range(m):
                    acc += Kg[a, b] * nu[b]
                x[a] += acc
            # P = (I − K H) P = P − K (H P) = P − K PHtᵀ, then symmetrised
            for a in range(7):
                for b in range(7):
                    acc = 0.0
                    for c2 in range(m):
                        acc += Kg[a, c2] * PHt[b, c2]
                    T[a, b] = P[a, b] - acc
            for a in range(7):
                for b in range(7):
                    P[a, b] = 0.5 * (T[a, b] + T[b, a])
            _normalize_k(x, P, J, T, norm_mode)
        for a in range(7):
            xs[i, a] = x[a]
        for a in range(3):
            bias_var[i, a] = P[a, a]
        tr[i] = P[3, 3] + P[4, 4] + P[5, 5] + P[6, 6]
        # rotation-error covariance G P_q Gᵀ at the normalised quaternion
        nq = np.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6])
        qs, qx, qy, qz = x[3] / nq, x[4] / nq, x[5] / nq, x[6] / nq
        G = np.empty((3, 4))
        G[0, 0], G[0, 1], G[0, 2], G[0, 3] = -2 * qx, 2 * qs, 2 * qz, -2 * qy
        G[1, 0], G[1, 1], G[1, 2], G[1, 3] = -2 * qy, -2 * qz, 2 * qs, 2 * qx
        G[2, 0], G[2, 1], G[2, 2], G[2, 3] = -2 * qz, 2 * qy, -2 * qx, 2 * qs
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for c1 in range(4):
                    for c2 in range(4):
                        acc += G[a, c1] * P[3 + c1, 3 + c2] * G[b, c2]
                rc[i, a, b] = acc


def _normalize_k(x, P, J, T, norm_mode):  # pragma: no cover - compiled
    if norm_mode == 2:
        return
    n = np.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6])
    for a in range(3, 7):
        x[a] /= n
    if norm_mode == 1:
        return
    for a in range(7):
        for b in range(7):
            J[a, b] = 1.0 if a == b else 0.0
    for a in range(4):
        for b in range(4):
            J[3 + a, 3 + b] = ((1.0 if a == b else 0.0) - x[3 + a] * x[3 + b]) / n
    for a in range(7):
        for b in range(7):
            acc = 0.0
            for m in range(7):
                acc += J[a, m] * P[m, b]
            T[a, b] = acc
    for a in range(7):
        for b in range(a, 7):
            acc = 0.0
            for m in range(7):
                acc += T[a, m] * J[b, m]
            P[a, b] = acc
            P[b, a] = acc


def _h_and_H(x, inv_pitch, h, H):  # pragma: no cover - compiled
    x4, x5, x6, x7 = x[3], x[4], x[5], x[6]
    c33 = x4 * x4 - x5 * x5 - x6 * x6 + x7 * x7
    c32 = 2.0 * (x6 * x7 + x4 * x5)
    c11 = x4 * x4 + x5 * x5 - x6 * x6 - x7 * x7
    c21 = 2.0 * (x5 * x6 + x4 * x7)
    s = 2.0 * (x4 * x6 - x5 * x7)
    n2 = x4 * x4 + x5 * x5 + x6 * x6 + x7 * x7
    u = s / n2 if inv_pitch else s
    h[0] = np.arctan2(c32, c33)
    h[1] = np.arcsin(min(1.0, max(-1.0, u)))
    h[2] = np.arctan2(c21, c11)
    d1 = c33 * c33 + c32 * c32
    H[0, 3] = (2 * x5 * c33 - 2 * x4 * c32) / d1
    H[0, 4] = (2 * x4 * c33 + 2 * x5 * c32) / d1
    H[0, 5] = (2 * x7 * c33 + 2 * x6 * c32) / d1
    H[0, 6] = (2 * x6 * c33 - 2 * x7 * c32) / d1
    rt = np.sqrt(max(1e-300, 1.0 - u * u))
    ds0, ds1, ds2, ds3 = 2 * x6, -2 * x7, 2 * x4, -2 * x5
    if inv_pitch:
        H[1, 3] = (ds0 * n2 - s * 2 * x4) / (n2 * n2) / rt
        H[1, 4] = (ds1 * n2 - s * 2 * x5) / (n2 * n2) / rt
        H[1, 5] = (ds2 * n2 - s * 2 * x6) / (n2 * n2) / rt
        H[1, 6] = (ds3 * n2 - s * 2 * x7) / (n2 * n2) / rt
    else:
        H[1, 3], H[1, 4], H[1, 5], H[1, 6] = ds0 / rt, ds1 / rt, ds2 / rt, ds3 / rt
    d3 = c11 * c11 + c21 * c21
    H[2, 3] = (2 * x7 * c11 - 2 * x4 * c21) / d3
    H[2, 4] = (2 * x6 * c11 - 2 * x5 * c21) / d3
    H[2, 5] = (2 * x5 * c11 + 2 * x6 * c21) / d3
    H[2, 6] = (2 * x4 * c11 + 2 * x7 * c21) / d3


def _inv_small(S, Si, m):  # pragma: no cover - compiled
    """Inverse of the leading m×m (m ≤ 3) block of S by cofactors."""
    if m == 1:
        Si[0, 0] = 1.0 / S[0, 0]
    elif m == 2:
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        Si[0, 0], Si[0, 1] = S[1, 1] / det, -S[0, 1] / det
        Si[1, 0], Si[1, 1] = -S[1, 0] / det, S[0, 0] / det
    else:
        a, b, c = S[0, 0], S[0, 1], S[0, 2]
        d, e, f = S[1, 0], S[1, 1], S[1, 2]
        g, hh, i = S[2, 0], S[2, 1], S[2, 2]
        A0 = e * i - f * hh
        B0 = -(d * i - f * g)
        C0 = d * hh - e * g
        det = a * A0 + b * B0 + c * C0
        Si[0, 0], Si[1, 0], Si[2, 0] = A0 / det, B0 / det, C0 / det
        Si[0, 1] = -(b * i - c * hh) / det
        Si[1, 1] = (a * i - c * g) / det
        Si[2, 1] = -(a * hh - b * g) / det
        Si[0, 2] = (b * f - c * e) / det
        Si[1, 2] = -(a * f - c * d) / det
        Si[2, 2] = (a * e - b * d) / det


# -- the EKF's steps on plain arrays, for numba (AhrsEkf's fast path, kalman_baseline.fusion's loop)
def _k_wrap(a):  # pragma: no cover - compiled
    return -((-a + np.pi) % (2.0 * np.pi) - np.pi)


def _k_xi(q):  # pragma: no cover - compiled
    """xi_matrix."""
    X = np.empty((4, 3))
    X[0, 0], X[0, 1], X[0, 2] = -q[1], -q[2], -q[3]
    X[1, 0], X[1, 1], X[1, 2] = q[0], -q[3], q[2]
    X[2, 0], X[2, 1], X[2, 2] = q[3], q[0], -q[1]
    X[3, 0], X[3, 1], X[3, 2] = -q[2], q[1], q[0]
    return X


def _k_qmul(p, q):  # pragma: no cover - compiled
    out = np.empty(4)
    out[0] = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3]
    out[1] = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2]
    out[2] = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1]
    out[3] = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0]
    return out


def _k_norm(v):  # pragma: no cover - compiled
    return np.sqrt(np.sum(v * v))


def _k_qlog(q):  # pragma: no cover - compiled
    """_qlog."""
    q = q / _k_norm(q)
    if q[0] < 0:
        q = -q
    s = _k_norm(q[1:])
    if s < 1e-12:
        return 2.0 * q[1:]
    return 2.0 * np.arctan2(s, q[0]) * q[1:] / s


def _k_qexp(v):  # pragma: no cover - compiled
    """_qexp."""
    a = _k_norm(v)
    q = np.empty(4)
    if a < 1e-12:
        q[0] = 1.0
        q[1:] = 0.5 * v
        return q / _k_norm(q)
    q[0] = np.cos(a / 2)
    q[1:] = np.sin(a / 2) * v / a
    return q


def _k_sym(P):  # pragma: no cover - compiled
    return 0.5 * (P + P.T)


def _k_process(x, gyr, dt, exact):  # pragma: no cover - compiled
    """ahrs_ekf.predict_state and process_jacobian: (x⁺, A) of (3.37) or (3.24)."""
    w = K * (gyr - x[:3])
    q = x[3:].copy()
    xn = x.copy()
    A = np.eye(7)
    if exact:
        sg = w * dt
        s = _k_norm(sg)
        # exp_rotvec (3.25–3.28), its series below 1e-6
        r = np.empty(4)
        r[0] = np.cos(0.5 * s)
        r[1:] = (np.sin(0.5 * s) / s if s > 1e-6 else 0.5 - s * s / 48.0) * sg
        xn[3:] = _k_qmul(q, r)
        # right-product matrix P(r)
        A[3, 3], A[3, 4], A[3, 5], A[3, 6] = r[0], -r[1], -r[2], -r[3]
        A[4, 3], A[4, 4], A[4, 5], A[4, 6] = r[1], r[0], r[3], -r[2]
        A[5, 3], A[5, 4], A[5, 5], A[5, 6] = r[2], -r[3], r[0], r[1]
        A[6, 3], A[6, 4], A[6, 5], A[6, 6] = r[3], r[2], -r[1], r[0]
        # ∂q/∂b = −kΔt Q(q) ∂r/∂σ (exp_jacobian, series below 1e-4)
        if s > 1e-4:
            a = np.sin(0.5 * s) / s
            das = (0.5 * np.cos(0.5 * s) * s - np.sin(0.5 * s)) / s**3
        else:
            a = 0.5 - s * s / 48.0
            das = -1.0 / 24.0 + s * s / 960.0
        Dr = np.empty((4, 3))
        Dr[0, :] = -0.5 * a * sg
        Dr[1:, :] = a * np.eye(3) + das * np.outer(sg, sg)
        Lq = np.empty((4, 4))
        Lq[0, 0], Lq[0, 1], Lq[0, 2], Lq[0, 3] = q[0], -q[1], -q[2], -q[3]
        Lq[1, 0], Lq[1, 1], Lq[1, 2], Lq[1, 3] = q[1], q[0], -q[3], q[2]
        Lq[2, 0], Lq[2, 1], Lq[2, 2], Lq[2, 3] = q[2], q[3], q[0], -q[1]
        Lq[3, 0], Lq[3, 1], Lq[3, 2], Lq[3, 3] = q[3], -q[2], q[1], q[0]
        A[3:, :3] = -K * dt * Lq @ Dr
    else:
        # (3.37): q + ½Δt Ω(w) q, Ω of (3.20)
        Om = np.zeros((4, 4))
        Om[0, 1], Om[0, 2], Om[0, 3] = -w[0], -w[1], -w[2]
        Om[1, 0], Om[1, 2], Om[1, 3] = w[0], w[2], -w[1]
        Om[2, 0], Om[2, 1], Om[2, 3] = w[1], -w[2], w[0]
        Om[3, 0], Om[3, 1], Om[3, 2] = w[2], w[1], -w[0]
        xn[3:] = q + 0.5 * dt * (Om @ q)
        A[3:, 3:] += 0.5 * dt * Om
        A[3:, :3] = -0.5 * K * dt * _k_xi(q)
    return xn, A


def _k_normalize(x, P, norm_mode):  # pragma: no cover - compiled
    """AhrsEkf.normalize in place; returns its Jacobian J (identity unless "project")."""
    J = np.eye(7)
    if norm_mode == 2:
        return J
    n = _k_norm(x[3:])
    x[3:] = x[3:] / n
    if norm_mode == 0:
        J[3:, 3:] = (np.eye(4) - np.outer(x[3:], x[3:])) / n
        P[:, :] = J @ P @ J.T
    return J


def _k_predict(x, P, gyr, dt, Q0, exact, norm_mode, qgyro, gvar):  # pragma: no cover - compiled
    """AhrsEkf.predict in place (Q added once, 3.39); returns (A, |q⁺| before normalisation by
    the closed form of _predict, the normalisation Jacobian J)."""
    k = np.pi / 180.0
    xn, A = _k_process(x, gyr, dt, exact)
    Q = Q0
    if qgyro:
        Gw = 0.5 * k * dt * _k_xi(x[3:])
        Q = Q0.copy()
        Q[3:, 3:] = Gw @ np.diag(gvar) @ Gw.T
    w = k * (gyr - x[:3])
    n0 = _k_norm(x[3:])
    nrm = n0 if exact else n0 * np.sqrt(1.0 + (0.5 * dt * _k_norm(w)) ** 2)
    x[:] = xn
    P[:, :] = A @ P @ A.T + Q
    _k_normalize(x, P, norm_mode)
    J = np.eye(7)
    if norm_mode == 0:
        qh = x[3:] / _k_norm(x[3:])
        J[3:, 3:] = (np.eye(4) - np.outer(qh, qh)) / nrm
    return A, J


def _k_hH(x, inv_pitch):  # pragma: no cover - compiled
    h = np.empty(3)
    H = np.zeros((3, 7))
    _h_and_H(x, inv_pitch, h, H)
    return h, H


def _k_rows(z):  # pragma: no cover - compiled
    """Indices of the finite components of z (the reference's np.flatnonzero(np.isfinite(z)))."""
    idx = np.empty(z.shape[0], np.int64)
    m = 0
    for i in range(z.shape[0]):
        if np.isfinite(z[i]):
            idx[m] = i
            m += 1
    return idx[:m]


def _k_pair(x, z, R, inv_pitch):  # pragma: no cover - compiled
    """_ekf_pair_gain: (z_u, h_u, H_u, R_u, wrap flags) of the finite rows."""
    h, H = _k_hH(x, inv_pitch)
    use = _k_rows(z)
    m = use.shape[0]
    zu, hu, Hu, Ru = np.empty(m), np.empty(m), np.empty((m, 7)), np.empty((m, m))
    wrap = np.empty(m, np.bool_)
    for a in range(m):
        zu[a], hu[a], Hu[a] = z[use[a]], h[use[a]], H[use[a]]
        wrap[a] = use[a] != 1  # roll and yaw are atan2 angles
        for b in range(m):
            Ru[a, b] = R[use[a], use[b]]
    return zu, hu, Hu, Ru, wrap


def _k_innov(zu, hu, wrap):  # pragma: no cover - compiled
    nu = zu - hu
    for a in range(nu.shape[0]):
        if wrap[a]:
            nu[a] = _k_wrap(nu[a])
    return nu


def _k_update_general(x, P, zu, hu, Hu, Ru, wrap, norm_mode):  # pragma: no cover - compiled
    """_update / AhrsEkf.update_general (no gate) in place; returns ``J (I − K H)``."""
    if zu.shape[0] == 0:
        return np.eye(7)
    nu = _k_innov(zu, hu, wrap)
    PHt = P @ Hu.T
    S = Hu @ PHt + Ru
    Kg = np.linalg.solve(S, PHt.T).T
    x[:] = x + Kg @ nu
    IKH = np.eye(7) - Kg @ Hu
    P[:, :] = _k_sym(IKH @ P)
    J = _k_normalize(x, P, norm_mode)
    return J @ IKH


def _k_update(x, P, z, R, inv_pitch, norm_mode):  # pragma: no cover - compiled
    zu, hu, Hu, Ru, wrap = _k_pair(x, z, R, inv_pitch)
    return _k_update_general(x, P, zu, hu, Hu, Ru, wrap, norm_mode)


def _k_ekf_update(x, P, z, R, inv_pitch, norm_mode, gate, inflate, reset, rejects):  # pragma: no cover - compiled
    """AhrsEkf.update with update_general's NIS gate, in place (gate < 0: none; reset < 0: never).
    Returns (innovation (3,), NaN where not measured; NIS; accepted; consecutive rejections)."""
    innov = np.full(3, np.nan)
    zu, hu, Hu, Ru, wrap = _k_pair(x, z, R, inv_pitch)
    use = _k_rows(z)
    m = zu.shape[0]
    if m == 0:
        return innov, np.nan, False, rejects
    nu = _k_innov(zu, hu, wrap)
    for a in range(m):
        innov[use[a]] = nu[a]
    PHt = P @ Hu.T
    S = Hu @ PHt + Ru
    nis = nu @ np.linalg.solve(S, nu)
    if gate >= 0.0 and nis > gate * m:
        if inflate:
            # R scaled by NIS/(gate·m)
            S = Hu @ PHt + Ru * (nis / (gate * m))
        elif reset < 0 or rejects < reset:
            return innov, nis, False, rejects + 1
    Kg = np.linalg.solve(S, PHt.T).T
    x[:] = x + Kg @ nu
    P[:, :] = _k_sym((np.eye(7) - Kg @ Hu) @ P)  # the thesis's (I − KH)P⁻ (appendix A)
    _k_normalize(x, P, norm_mode)
    return innov, nis, True, 0


_COMPILED = None
_HELPERS: dict | None = None
_STEP_HELPERS = ("_k_wrap", "_k_xi", "_k_qmul", "_k_norm", "_k_qlog", "_k_qexp", "_k_sym", "_k_process", "_k_normalize", "_k_predict", "_k_hH", "_k_rows", "_k_pair", "_k_innov", "_k_update_general", "_k_update", "_k_ekf_update")


def _compiled_helpers() -> dict:
    """The scalar helpers compiled (also used by :mod:`kalman_baseline.fusion`'s loop)."""
    global _HELPERS
    if _HELPERS is None:
        import numba
        helpers = {name: numba.njit(cache=True)(globals()[name])
                   for name in ("_normalize_k", "_h_and_H", "_inv_small") + _STEP_HELPERS}
        # the kernel resolves its helpers through its globals at compile time
        globals().update(helpers)
        _HELPERS = helpers
    return _HELPERS


def _compiled_kernel():
    global _COMPILED
    if _COMPILED is None:
        import numba
        _compiled_helpers()
        _COMPILED = numba.njit(cache=True)(_kernel)
    return _COMPILED


def _run_numba(gyr, dts, z, params: AhrsEkfParams) -> dict[str, np.ndarray]:
    n = gyr.shape[0]
    out = {"x": np.empty((n, 7)), "bias_var": np.empty((n, 3)), "quat_cov_trace": np.empty(n),
           "rot_cov": np.empty((n, 3, 3)), "innovation": np.empty((n, 3)), "nis": np.empty(n),
           "accepted": np.zeros(n, np.bool_)}
    gate = -1.0 if params.nis_gate is None else float(params.nis_gate)
    reset = -1 if params.nis_gate_reset_samples is None else int(params.nis_gate_reset_samples)
    mode = NORM_MODES.index(params.norm)
    _compiled_kernel()(gyr, dts, z, params.Q, params.R, params.x0, params.P0, bool(params.exact_step),
                       mode, bool(params.invariant_pitch), params.quat_noise == "gyro",
                       params.gyro_var_deg2_s2, gate, params.nis_mode == "inflate", reset, out["x"], out["bias_var"], out["quat_cov_trace"],
                       out["rot_cov"], out["innovation"], out["nis"], out["accepted"])
    return out
