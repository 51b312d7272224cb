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
  (the thesis's per-step random walk equal to the gyro's white-noise variance) by ``σ_bw² Δt`` with σ_bw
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

This module is the readable reference: numpy, one method per equation. The implementation that
runs by default is its scalar transcription in C (:mod:`kalman_baseline.kernels`, built by pip
at install) — the same steps (``predict``, ``ekf_update``) drive :func:`run`'s loop,
:class:`AhrsEkf` (``backend="auto"``/``"compiled"``) and the fusion models' loop;
``tests/test_kernels.py`` holds them equal to the numpy methods (``backend="python"``) on
non-uniform time steps, gaps and every option.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

from . import kernels, sensors
from . import quaternion as qm

__all__ = [
    "DEG2RAD", "measurement", "measurement_jacobian", "process_jacobian", "predict_state", "xi_matrix",
    "exp_jacobian", "initial_state",
    "rotation_error_jacobian", "AhrsEkfParams", "AhrsEkf", "run", "BACKENDS", "resolve_backend",
]

log = logging.getLogger(__name__)

DEG2RAD = np.pi / 180.0  # the thesis's k: °/s -> rad/s (not a gain: K is the Kalman gain)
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
    w = DEG2RAD * (np.asarray(gyr_deg_s, dtype=float) - x[:3])
    out = x.copy()
    if exact:
        out[3:] = qm.mul(x[3:], qm.exp_rotvec(w * dt))
    else:
        out[3:] = x[3:] + 0.5 * dt * (qm.omega(w) @ x[3:])
    return out


def process_jacobian(x, gyr_deg_s, dt: float, exact: bool = False) -> np.ndarray:
    """A = ∂f/∂x (7×7) of the process (module doc)."""
    x = np.asarray(x, dtype=float)
    w = DEG2RAD * (np.asarray(gyr_deg_s, dtype=float) - x[:3])
    A = np.eye(7)
    if exact:
        r = qm.exp_rotvec(w * dt)
        A[3:, 3:] = qm.right_matrix(r)
        A[3:, :3] = -DEG2RAD * dt * qm.left_matrix(x[3:]) @ exp_jacobian(w * dt)
    else:
        A[3:, 3:] += 0.5 * dt * qm.omega(w)
        A[3:, :3] = -0.5 * DEG2RAD * dt * xi_matrix(x[3:])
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
        if self.nis_gate is not None and not self.nis_gate > 0:
            raise ValueError(f"AhrsEkfParams.nis_gate: expected a positive NIS per component or None, got {self.nis_gate!r}")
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

        ``bias_walk="characterised"`` replaces Q's bias terms by ``σ_bw² Δt`` (σ_bw in °/s/√s, scalar or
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
        self.params = params
        self.backend = resolve_backend(backend, "AhrsEkf")
        self.x = params.x0.copy()
        self.P = params.P0.copy()
        self.last_innovation = np.full(3, np.nan)
        self.last_nis = np.nan
        self.last_accepted = False
        self._rejects = 0
        self._work = kernels.workspace() if self.backend == "compiled" else None
        self.normalize()

    # -- the filter ---------------------------------------------------------------------------
    def predict(self, gyr_deg_s, dt: float) -> None:
        """Propagate with a gyro sample (°/s) over ``dt`` (s); Q added once (3.39)."""
        p = self.params
        if self.backend == "compiled":  # the same step compiled (kernels.predict)
            x, P = np.array(self.x, dtype=float), np.array(self.P, dtype=float)
            exact, mode, _, qgyro, *_ = _flags(p)
            kernels.predict(x, P, np.array(gyr_deg_s, dtype=float).reshape(3), float(dt),
                            kernels.as_arg(p.Q), exact, mode, qgyro, kernels.as_arg(p.gyro_var_deg2_s2),
                            self._work)
            self.x, self.P = x, P
            return
        A = process_jacobian(self.x, gyr_deg_s, dt, p.exact_step)
        Q = p.Q
        if p.quat_noise == "gyro":
            Gw = 0.5 * DEG2RAD * dt * xi_matrix(self.x[3:])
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
        if self.backend == "compiled":  # the same step compiled (kernels.ekf_update)
            x, P = np.array(self.x, dtype=float), np.array(self.P, dtype=float)
            _, mode, inv, _, gate, inflate, reset = _flags(p)
            nu = np.empty(3)
            nis, acc, self._rejects = kernels.ekf_update(
                x, P, np.array(z, dtype=float).reshape(3), np.array(R, dtype=float).reshape(3, 3), inv, mode,
                gate, inflate, reset, int(self._rejects), nu, self._work)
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


BACKENDS = ("auto", "compiled", "python")


# how a result names the backend that computed it (the bench rows' "backend")
BACKEND_LABELS = {"compiled": "compiled C", "python": "numpy reference"}


def resolve_backend(backend: str, who: str) -> str:
    """``"compiled"`` (the C kernels, :mod:`kalman_baseline.kernels`) or ``"python"`` (this numpy
    reference) for a ``backend`` option; ``"auto"``: compiled when the kernels are available in
    this process (built at install, or at first use from a source tree), else the reference."""
    if backend not in BACKENDS:
        hint = " ('numba' was replaced by 'compiled': the kernels are C now)" if backend == "numba" else ""
        raise ValueError(f"{who}: backend must be 'auto', 'compiled' or 'python', got {backend!r}{hint}")
    if backend == "auto":
        return "compiled" if kernels.available() else "python"
    return backend


def run(gyr_deg_s, dt, z_meas, params: AhrsEkfParams, *, backend: str = "auto") -> dict[str, np.ndarray]:
    """Run the EKF over a recording.

    ``gyr_deg_s`` (N, 3) °/s, ``dt`` scalar or (N−1,) s (``dt[k−1] = t_k − t_k−1``), ``z_meas``
    (N, 3) rad (NaN yaw = no compass). Sample k: predict with ``gyr[k−1]`` over ``dt[k−1]`` (the
    gyro sample holds the mean rate over the interval that follows it), then update with
    ``z[k]``; sample 0 is the update of ``params.x0``.
    ``backend``: ``"compiled"``, ``"python"`` or ``"auto"`` (:func:`resolve_backend`); the one that
    ran is ``out["backend"]``.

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
    backend = resolve_backend(backend, "run")
    out = _run_compiled(gyr, dts, z, params) if backend == "compiled" else _run_python(gyr, dts, z, params)
    x = out["x"]
    if "quat" not in out:  # the kernels' loop writes it
        q = x[:, 3:]
        out["quat"] = q / np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]  # np.linalg.norm(axis=1): 3x slower
    out["bias_deg_s"] = x[:, :3].copy()
    out["backend"] = backend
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


# -- the compiled path (kalman_baseline.kernels) ----------------------------------------------
def _flags(params: AhrsEkfParams) -> tuple:
    """The kernels' scalar options from the parameters (ints, as they are compiled for)."""
    return (int(bool(params.exact_step)), NORM_MODES.index(params.norm), int(bool(params.invariant_pitch)),
            int(params.quat_noise == "gyro"), -1.0 if params.nis_gate is None else float(params.nis_gate),
            int(params.nis_mode == "inflate"),
            -1 if params.nis_gate_reset_samples is None else int(params.nis_gate_reset_samples))


def _run_compiled(gyr, dts, z, params: AhrsEkfParams) -> dict[str, np.ndarray]:
    n = gyr.shape[0]
    out = {"x": np.empty((n, 7)), "quat": np.empty((n, 4)), "bias_var": np.empty((n, 3)), "quat_cov_trace": np.empty(n),
           "rot_cov": np.empty((n, 3, 3)), "innovation": np.empty((n, 3)), "nis": np.empty(n),
           "accepted": np.zeros(n, np.bool_)}
    exact, mode, inv, qgyro, gate, inflate, reset = _flags(params)
    a = kernels.as_arg
    kernels.ahrs_loop(
        a(gyr), a(dts), a(z), a(params.Q), a(params.R), a(params.x0), a(params.P0), exact, mode, inv,
        qgyro, a(params.gyro_var_deg2_s2), gate, inflate, reset, out["x"], out["quat"], out["bias_var"],
        out["quat_cov_trace"], out["rot_cov"], out["innovation"], out["nis"], out["accepted"])
    return out
