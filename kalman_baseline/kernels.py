"""The compiled implementation of the thesis's AHRS EKF and fusion models (numba).

Each function here is the scalar transcription of one piece of the numpy reference, named in
its doc: :class:`kalman_baseline.ahrs_ekf.AhrsEkf` (3.37–3.42) and the reference path of
:func:`kalman_baseline.fusion.run_fusion` (4.3–4.12). The reference stays the readable
statement of the equations; ``tests/test_kernels.py`` holds the two equal on non-uniform time
steps, gaps, missing components and every option.

Why scalar loops on preallocated arrays rather than numpy expressions: numba compiles an
array expression or an ``np.linalg`` call in seconds each (``np.linalg.solve`` ≈ 9 s, ``eigh``
≈ 2.5 s, ``A @ P @ A.T + Q`` ≈ 3 s measured), a loop over floats in a fraction of a second, and
runs it without temporaries. The small dense algebra (products, Cholesky, symmetric
eigendecomposition by Jacobi rotations) is written once below and shared.

Conventions: every array float64, C-contiguous and writable (the Python wrappers in
``ahrs_ekf``/``fusion`` make them so — numba compiles once per argument type); flags are ints
(0/1); ``norm_mode`` 0 project, 1 renormalize, 2 none (``ahrs_ekf.NORM_MODES``). Dense helpers
take explicit sizes so that one scratch buffer serves every measurement size.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

log = logging.getLogger(__name__)

DEG2RAD = np.pi / 180.0  # the thesis's k: °/s -> rad/s (not a gain: K is the Kalman gain)

# scratch matrices of one workspace (n, 7, 7): row-major views, sizes up to 7×7
W_A, W_J, W_T, W_T2, W_PHT, W_S, W_KG, W_HU, W_RU, W_A1, W_A2, W_P12 = range(12)
N_WORK = 12
# scratch vectors (n, 7)
V_H, V_ZU, V_HU, V_NU, V_WRAP, V_Y = range(6)
N_VEC = 6


def workspace():
    """(matrices, vectors) scratch for one filter loop."""
    return np.zeros((N_WORK, 7, 7)), np.zeros((N_VEC, 7))


# ================================================================================================
# small dense algebra


def mm(A, B, C, n, k, m):  # pragma: no cover - compiled
    """C[:n, :m] = A[:n, :k] @ B[:k, :m]."""
    for a in range(n):
        for b in range(m):
            acc = 0.0
            for c in range(k):
                acc += A[a, c] * B[c, b]
            C[a, b] = acc


def mmt(A, B, C, n, k, m):  # pragma: no cover - compiled
    """C[:n, :m] = A[:n, :k] @ B[:m, :k]ᵀ."""
    for a in range(n):
        for b in range(m):
            acc = 0.0
            for c in range(k):
                acc += A[a, c] * B[b, c]
            C[a, b] = acc


def sandwich(A, P, T, out, n, k):  # pragma: no cover - compiled
    """out[:n, :n] = A[:n, :k] P[:k, :k] A[:n, :k]ᵀ (T scratch, n×k)."""
    mm(A, P, T, n, k, k)
    mmt(T, A, out, n, k, n)


def sandwich2(A, P, B, T, out, n, k, m):  # pragma: no cover - compiled
    """out[:n, :m] = A[:n, :k] P[:k, :k] B[:m, :k]ᵀ."""
    mm(A, P, T, n, k, k)
    mmt(T, B, out, n, k, m)


def symmetrize(P, n):  # pragma: no cover - compiled
    """P ← ½ (P + Pᵀ)."""
    for a in range(n):
        for b in range(a + 1, n):
            v = 0.5 * (P[a, b] + P[b, a])
            P[a, b] = v
            P[b, a] = v


def copy_mat(src, dst, n, m):  # pragma: no cover - compiled
    for a in range(n):
        for b in range(m):
            dst[a, b] = src[a, b]


def eye(M, n):  # pragma: no cover - compiled
    for a in range(n):
        for b in range(n):
            M[a, b] = 1.0 if a == b else 0.0


def cholesky(S, L, n):  # pragma: no cover - compiled
    """L (lower) with L Lᵀ = S[:n, :n] from its lower triangle; False when S is not ≻ 0."""
    for j in range(n):
        d = S[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        L[j, j] = np.sqrt(d)
        for i in range(j + 1, n):
            v = S[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / L[j, j]
        for i in range(j):
            L[i, j] = 0.0
    return True


def chol_solve_rows(L, B, n, m):  # pragma: no cover - compiled
    """B[:m, :n] ← B[:m, :n] S⁻¹ (S = L Lᵀ symmetric), row by row: the gain ``P Hᵀ S⁻¹``."""
    for r in range(m):
        for i in range(n):  # forward: L y = b
            v = B[r, i]
            for k in range(i):
                v -= L[i, k] * B[r, k]
            B[r, i] = v / L[i, i]
        for i in range(n - 1, -1, -1):  # back: Lᵀ x = y
            v = B[r, i]
            for k in range(i + 1, n):
                v -= L[k, i] * B[r, k]
            B[r, i] = v / L[i, i]


def gauss_solve_rows(S, B, n, m):  # pragma: no cover - compiled
    """B[r, :n] ← (S[:n, :n]⁻¹ B[r, :n]ᵀ)ᵀ for the m rows, by Gaussian elimination with partial
    pivoting (LAPACK's getrf/getrs, what the reference's ``np.linalg.solve`` calls): the path for an
    S that is not positive definite, where the Cholesky factor does not exist. Raises
    ``LinAlgError`` on a singular S, as ``np.linalg.solve`` does."""
    A = np.empty((n, n))
    X = np.empty((n, m))
    for a in range(n):
        for b in range(n):
            A[a, b] = S[a, b]
        for r in range(m):
            X[a, r] = B[r, a]
    for j in range(n):
        p = j
        big = abs(A[j, j])
        for i in range(j + 1, n):
            if abs(A[i, j]) > big:
                big = abs(A[i, j])
                p = i
        if A[p, j] == 0.0:
            raise np.linalg.LinAlgError("Singular matrix")
        if p != j:
            for b in range(n):
                A[j, b], A[p, b] = A[p, b], A[j, b]
            for r in range(m):
                X[j, r], X[p, r] = X[p, r], X[j, r]
        for i in range(j + 1, n):
            f = A[i, j] / A[j, j]
            for b in range(j + 1, n):
                A[i, b] -= f * A[j, b]
            for r in range(m):
                X[i, r] -= f * X[j, r]
    for r in range(m):
        for i in range(n - 1, -1, -1):
            v = X[i, r]
            for k in range(i + 1, n):
                v -= A[i, k] * X[k, r]
            X[i, r] = v / A[i, i]
        for a in range(n):
            B[r, a] = X[a, r]


def solve_rows(S, L, have_l, B, n, m):  # pragma: no cover - compiled
    """B ← rows solved with S (``chol_solve_rows`` with its factor L when ``have_l``, the
    Cholesky having succeeded; otherwise ``gauss_solve_rows`` on S itself)."""
    if have_l:
        chol_solve_rows(L, B, n, m)
    else:
        gauss_solve_rows(S, B, n, m)


def eigh_jacobi(M, w, V, n):  # pragma: no cover - compiled
    """Symmetric eigendecomposition of M[:n, :n] (overwritten) by cyclic Jacobi rotations:
    ``M = V diag(w) Vᵀ``, the columns of V orthonormal. Accurate to rounding for the 6×6/7×7
    covariances here (np.linalg.eigh in the reference)."""
    eye(V, n)
    for _ in range(100):
        off = 0.0
        scale = 0.0
        for a in range(n):
            scale += M[a, a] * M[a, a]
            for b in range(a + 1, n):
                off += M[a, b] * M[a, b]
        if off <= 1e-36 * scale or off == 0.0:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = M[p, q]
                if apq == 0.0:
                    continue
                theta = (M[q, q] - M[p, p]) / (2.0 * apq)
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    mkp, mkq = M[k, p], M[k, q]
                    M[k, p] = c * mkp - s * mkq
                    M[k, q] = s * mkp + c * mkq
                for k in range(n):
                    mpk, mqk = M[p, k], M[q, k]
                    M[p, k] = c * mpk - s * mqk
                    M[q, k] = s * mpk + c * mqk
                for k in range(n):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
    for a in range(n):
        w[a] = M[a, a]


def from_eig(V, f, out, n):  # pragma: no cover - compiled
    """out = V diag(f) Vᵀ."""
    for a in range(n):
        for b in range(n):
            acc = 0.0
            for k in range(n):
                acc += V[a, k] * f[k] * V[b, k]
            out[a, b] = acc


def wrap(a):  # pragma: no cover - compiled
    """To (−π, π] (ahrs_ekf._wrap)."""
    return -((-a + np.pi) % (2.0 * np.pi) - np.pi)


# ================================================================================================
# quaternions (kalman_baseline.quaternion)


def qmul(p, q, out):  # pragma: no cover - compiled
    """out = p ⊗ q (3.10); out may not alias p or q."""
    out[0] = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3]
    out[1] = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2]
    out[2] = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1]
    out[3] = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0]


def xi_into(q, X, r0, c0, f):  # pragma: no cover - compiled
    """X[r0:r0+4, c0:c0+3] = f Ξ(q) (ahrs_ekf.xi_matrix: Ω(u) q = Ξ(q) u)."""
    qs, qx, qy, qz = q[0], q[1], q[2], q[3]
    X[r0, c0], X[r0, c0 + 1], X[r0, c0 + 2] = -f * qx, -f * qy, -f * qz
    X[r0 + 1, c0], X[r0 + 1, c0 + 1], X[r0 + 1, c0 + 2] = f * qs, -f * qz, f * qy
    X[r0 + 2, c0], X[r0 + 2, c0 + 1], X[r0 + 2, c0 + 2] = f * qz, f * qs, -f * qx
    X[r0 + 3, c0], X[r0 + 3, c0 + 1], X[r0 + 3, c0 + 2] = -f * qy, f * qx, f * qs


def qlog(q, out):  # pragma: no cover - compiled
    """Rotation vector of q/|q| (quaternion.log, the shorter way round)."""
    n = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sg = 1.0 if q[0] >= 0 else -1.0
    w, x, y, z = sg * q[0] / n, sg * q[1] / n, sg * q[2] / n, sg * q[3] / n
    s = np.sqrt(x * x + y * y + z * z)
    k = 2.0 * np.arctan2(s, w) / s if s > 1e-12 else 2.0 / max(w, 1e-300)
    out[0], out[1], out[2] = k * x, k * y, k * z


def qexp(v, out):  # pragma: no cover - compiled
    """quaternion.exp_rotvec (3.25–3.28), the series of sin(σ/2)/σ below 1e-6."""
    s = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    a = np.sin(0.5 * s) / s if s > 1e-6 else 0.5 - s * s / 48.0
    out[0] = np.cos(0.5 * s)
    out[1], out[2], out[3] = a * v[0], a * v[1], a * v[2]


# ================================================================================================
# the EKF (kalman_baseline.ahrs_ekf: AhrsEkf.predict / update / update_general / normalize)


def normalize(x, P, norm_mode, J, T):  # pragma: no cover - compiled
    """AhrsEkf.normalize in place; J ← its Jacobian ``blkdiag(I₃, (I − q̂q̂ᵀ)/|q|)`` ("project"),
    the identity otherwise."""
    eye(J, 7)
    if norm_mode == 2:
        return
    n = np.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6])
    for a in range(3, 7):
        x[a] /= n
    if norm_mode == 1:
        return
    for a in range(4):
        for b in range(4):
            J[3 + a, 3 + b] = ((1.0 if a == b else 0.0) - x[3 + a] * x[3 + b]) / n
    # P ← J P Jᵀ with J = blkdiag(I₃, M), M symmetric: P_bq M, M P_qb, M P_qq M (the products
    # by J's identity and zero blocks skipped; the same sums as the reference's)
    for a in range(4):  # T[:4] = M P[3:7, :]
        for c in range(7):
            acc = 0.0
            for b in range(4):
                acc += J[3 + a, 3 + b] * P[3 + b, c]
            T[a, c] = acc
    for i in range(3):  # P_bq ← P_bq M
        r0, r1, r2, r3 = P[i, 3], P[i, 4], P[i, 5], P[i, 6]
        for a in range(4):
            P[i, 3 + a] = r0 * J[3, 3 + a] + r1 * J[4, 3 + a] + r2 * J[5, 3 + a] + r3 * J[6, 3 + a]
    for a in range(4):
        for i in range(3):
            P[3 + a, i] = T[a, i]
        for b in range(4):
            acc = 0.0
            for c in range(4):
                acc += T[a, 3 + c] * J[3 + b, 3 + c]
            P[3 + a, 3 + b] = acc


def predict(x, P, gyr, dt, Q0, exact, norm_mode, qgyro, gvar, ws):  # pragma: no cover - compiled
    """AhrsEkf.predict in place: f and A of (3.37) (or the exact step 3.24 with A from
    exp_jacobian), P ← A P Aᵀ + Q (Q once per step, 3.39; its quaternion block G Σ_w Gᵀ,
    G = ½kΔt Ξ(q), when ``qgyro``), then the normalisation. Leaves A in ws[W_A] and the
    normalisation Jacobian in ws[W_J] (the fusion's cross-covariance follows both)."""
    A, T, T2 = ws[W_A], ws[W_T], ws[W_T2]
    wx, wy, wz = DEG2RAD * (gyr[0] - x[0]), DEG2RAD * (gyr[1] - x[1]), DEG2RAD * (gyr[2] - x[2])
    qs, qx, qy, qz = x[3], x[4], x[5], x[6]
    eye(A, 7)
    if exact:
        sx, sy, sz = wx * dt, wy * dt, wz * dt
        sg = np.sqrt(sx * sx + sy * sy + sz * sz)
        as_r = np.sin(0.5 * sg) / sg if sg > 1e-6 else 0.5 - sg * sg / 48.0  # exp_rotvec
        r0, r1, r2, r3 = np.cos(0.5 * sg), as_r * sx, as_r * sy, as_r * sz
        x[3] = qs * r0 - qx * r1 - qy * r2 - qz * r3
        x[4] = qs * r1 + qx * r0 + qy * r3 - qz * r2
        x[5] = qs * r2 - qx * r3 + qy * r0 + qz * r1
        x[6] = qs * r3 + qx * r2 - qy * r1 + qz * r0
        # ∂q/∂q = P(r), the right-product matrix
        A[3, 3], A[3, 4], A[3, 5], A[3, 6] = r0, -r1, -r2, -r3
        A[4, 3], A[4, 4], A[4, 5], A[4, 6] = r1, r0, r3, -r2
        A[5, 3], A[5, 4], A[5, 5], A[5, 6] = r2, -r3, r0, r1
        A[6, 3], A[6, 4], A[6, 5], A[6, 6] = r3, r2, -r1, r0
        # ∂q/∂b = −kΔt Q(q) ∂r/∂σ (exp_jacobian, its series below 1e-4)
        if sg > 1e-4:
            a = np.sin(0.5 * sg) / sg
            das = (0.5 * np.cos(0.5 * sg) * sg - np.sin(0.5 * sg)) / (sg * sg * sg)
        else:
            a = 0.5 - sg * sg / 48.0
            das = -1.0 / 24.0 + sg * sg / 960.0
        sv = (sx, sy, sz)
        for c in range(3):
            d0 = -0.5 * a * sv[c]
            d1 = das * sx * sv[c] + (a if c == 0 else 0.0)
            d2 = das * sy * sv[c] + (a if c == 1 else 0.0)
            d3 = das * sz * sv[c] + (a if c == 2 else 0.0)
            f = -DEG2RAD * dt
            A[3, c] = f * (qs * d0 - qx * d1 - qy * d2 - qz * d3)
            A[4, c] = f * (qx * d0 + qs * d1 - qz * d2 + qy * d3)
            A[5, c] = f * (qy * d0 + qz * d1 + qs * d2 - qx * d3)
            A[6, c] = f * (qz * d0 - qy * d1 + qx * d2 + qs * d3)
    else:
        # (3.37): q + ½Δt Ω(w) q, Ω of (3.20); ∂q/∂q = I + ½Δt Ω(w); ∂q/∂b = −½kΔt Ξ(q)
        hx, hy, hz = 0.5 * dt * wx, 0.5 * dt * wy, 0.5 * dt * wz
        x[3] = qs - hx * qx - hy * qy - hz * qz
        x[4] = qx + hx * qs + hz * qy - hy * qz
        x[5] = qy + hy * qs - hz * qx + hx * qz
        x[6] = qz + hz * qs + hy * qx - hx * qy
        A[3, 4], A[3, 5], A[3, 6] = -hx, -hy, -hz
        A[4, 3], A[4, 5], A[4, 6] = hx, hz, -hy
        A[5, 3], A[5, 4], A[5, 6] = hy, -hz, hx
        A[6, 3], A[6, 4], A[6, 5] = hz, hy, -hx
        f = -0.5 * DEG2RAD * dt
        A[3, 0], A[3, 1], A[3, 2] = -f * qx, -f * qy, -f * qz
        A[4, 0], A[4, 1], A[4, 2] = f * qs, -f * qz, f * qy
        A[5, 0], A[5, 1], A[5, 2] = f * qz, f * qs, -f * qx
        A[6, 0], A[6, 1], A[6, 2] = -f * qy, f * qx, f * qs
    # P ← A P Aᵀ + Q with A = [[I₃, 0], [A_qb, A_qq]]: U = A[3:] P (4×7), then the blocks
    for a in range(4):
        for c in range(7):
            acc = 0.0
            for k in range(7):
                acc += A[3 + a, k] * P[k, c]
            T[a, c] = acc
    for i in range(3):
        for a in range(4):
            acc = 0.0
            for k in range(7):
                acc += P[i, k] * A[3 + a, k]
            T2[i, a] = acc
    for a in range(4):
        for b in range(4):
            acc = 0.0
            for k in range(7):
                acc += T[a, k] * A[3 + b, k]
            P[3 + a, 3 + b] = acc
        for i in range(3):
            P[3 + a, i] = T[a, i]
    for i in range(3):
        for a in range(4):
            P[i, 3 + a] = T2[i, a]
    for a in range(7):
        for b in range(7):
            if not (qgyro and a >= 3 and b >= 3):  # that block of Q is G Σ_w Gᵀ, below
                P[a, b] += Q0[a, b]
    if qgyro:  # Q's quaternion block replaced by G Σ_w Gᵀ at the prior quaternion
        f = 0.5 * DEG2RAD * dt
        Xi = ((-qx, -qy, -qz), (qs, -qz, qy), (qz, qs, -qx), (-qy, qx, qs))
        for a in range(4):
            for b in range(4):
                acc = 0.0
                for m in range(3):
                    acc += Xi[a][m] * gvar[m] * Xi[b][m]
                P[3 + a, 3 + b] += f * f * acc
    normalize(x, P, norm_mode, ws[W_J], T)


def measure(x, inv_pitch, h, H):  # pragma: no cover - compiled
    """h (3.40) and H (3.41, the ∂ψ/∂qx erratum corrected) at x: ahrs_ekf.measurement and
    measurement_jacobian. H's bias columns are zero."""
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
    for a in range(3):
        for b in range(7):
            H[a, b] = 0.0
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
    H[2, 4] = (2 * x6 * c11 - 2 * x5 * c21) / d3  # corrected (erratum)
    H[2, 5] = (2 * x5 * c11 + 2 * x6 * c21) / d3
    H[2, 6] = (2 * x4 * c11 + 2 * x7 * c21) / d3


def select_rows(x, z, R, inv_pitch, row0, ws, wv):  # pragma: no cover - compiled
    """fusion._ekf_pair_gain: the finite components of z, with h, H, R at x, appended at row
    ``row0`` of the stacked (zu, hu, Hu, Ru, wrap) in the workspace; R's cross terms with earlier
    rows left zero (blkdiag, 4.4). Returns the new row count. Roll and yaw (atan2) are wrapped."""
    Hu, Ru = ws[W_HU], ws[W_RU]
    h, zu, hu, wrapf = wv[V_H], wv[V_ZU], wv[V_HU], wv[V_WRAP]
    H = ws[W_T2]
    measure(x, inv_pitch, h, H)
    m = row0
    for i in range(3):
        if np.isfinite(z[i]):
            zu[m], hu[m] = z[i], h[i]
            wrapf[m] = 1.0 if i != 1 else 0.0
            for b in range(7):
                Hu[m, b] = H[i, b]
            mj = row0
            for j in range(3):
                if np.isfinite(z[j]):
                    Ru[m, mj] = R[i, j]
                    mj += 1
            for b in range(row0):
                Ru[m, b] = 0.0
                Ru[b, m] = 0.0
            m += 1
    return m


def update_rows(x, P, m, norm_mode, gate, inflate, reset, rejects, want_a, ws, wv):  # pragma: no cover - compiled
    """AhrsEkf.update_general on the m stacked rows in the workspace (select_rows), in place:
    ν = z − h (wrapped), S = H P Hᵀ + R, NIS = νᵀS⁻¹ν, the NIS gate (``gate`` < 0: none;
    ``inflate``: R scaled by NIS/(gate·m), else skipped unless ``reset`` ≥ 0 consecutive rejects
    were reached), K = P Hᵀ S⁻¹, x ← x + K ν, P ← sym((I − K H) P) (appendix A), normalisation.
    ``want_a``: ws[W_A1] ← J (I − K H) (the error-covariance map of 4.9; identity if nothing applied).
    Returns (NIS, applied, consecutive rejections); ν in wv[V_NU]."""
    Hu, Ru, PHt, S, Kg, T, A1 = ws[W_HU], ws[W_RU], ws[W_PHT], ws[W_S], ws[W_KG], ws[W_T], ws[W_A1]
    zu, hu, wrapf, nu, y = wv[V_ZU], wv[V_HU], wv[V_WRAP], wv[V_NU], wv[V_Y]
    eye(A1, 7)
    if m == 0:
        return np.nan, False, rejects
    for a in range(m):
        d = zu[a] - hu[a]
        nu[a] = wrap(d) if wrapf[a] != 0.0 else d
    # P Hᵀ (7×m) and S = H P Hᵀ + R over H's quaternion columns (3.41: zero on the biases)
    for a in range(7):
        for b in range(m):
            PHt[a, b] = P[a, 3] * Hu[b, 3] + P[a, 4] * Hu[b, 4] + P[a, 5] * Hu[b, 5] + P[a, 6] * Hu[b, 6]
    for a in range(m):
        for b in range(m):
            S[a, b] = Hu[a, 3] * PHt[3, b] + Hu[a, 4] * PHt[4, b] + Hu[a, 5] * PHt[5, b] + Hu[a, 6] * PHt[6, b]
    for a in range(m):
        for b in range(m):
            S[a, b] += Ru[a, b]
    L = ws[W_T2]
    # S ≻ 0 in a consistent filter: Cholesky; otherwise (an indefinite R, a P gone indefinite)
    # the reference's np.linalg.solve still solves or raises, and so does gauss_solve_rows
    have_l = cholesky(S, L, m)
    Y = ws[W_T]  # S⁻¹ν as a row
    for a in range(m):
        Y[0, a] = nu[a]
    solve_rows(S, L, have_l, Y, m, 1)
    for a in range(m):
        y[a] = Y[0, a]
    nis = 0.0
    for a in range(m):
        nis += nu[a] * y[a]
    if gate >= 0.0 and nis > gate * m:
        if inflate:
            f = nis / (gate * m)
            for a in range(m):
                for b in range(m):
                    S[a, b] += Ru[a, b] * (f - 1.0)
            have_l = cholesky(S, L, m)
        elif reset < 0 or rejects < reset:
            return nis, False, rejects + 1
    # K = P Hᵀ S⁻¹, row by row (S symmetric)
    copy_mat(PHt, Kg, 7, m)
    solve_rows(S, L, have_l, Kg, m, 7)
    for a in range(7):
        acc = 0.0
        for b in range(m):
            acc += Kg[a, b] * nu[b]
        x[a] += acc
    # P ← (I − K H) P = P − K (P Hᵀ)ᵀ (P symmetric), symmetrised
    for a in range(7):
        for b in range(7):
            acc = 0.0
            for c in range(m):
                acc += Kg[a, c] * PHt[b, c]
            T[a, b] = P[a, b] - acc
    for a in range(7):
        for b in range(7):
            P[a, b] = 0.5 * (T[a, b] + T[b, a])
    J = ws[W_J]
    normalize(x, P, norm_mode, J, T)
    if want_a:
        mm(Kg, Hu, T, 7, m, 7)
        for a in range(7):
            for b in range(7):
                T[a, b] = (1.0 if a == b else 0.0) - T[a, b]
        mm(J, T, A1, 7, 7, 7)
    return nis, True, 0


def ekf_update(x, P, z, R, inv_pitch, norm_mode, gate, inflate, reset, rejects, innov, ws, wv):  # pragma: no cover - compiled
    """AhrsEkf.update: the finite components of z = [θ, φ, ψ] with R, gated. innov (3,) ← ν
    (NaN where not measured). Returns (NIS, applied, consecutive rejections)."""
    m = select_rows(x, z, R, inv_pitch, 0, ws, wv)
    nis, applied, rejects = update_rows(x, P, m, norm_mode, gate, inflate, reset, rejects, 0, ws, wv)
    nu = wv[V_NU]
    k = 0
    for i in range(3):
        if np.isfinite(z[i]):
            innov[i] = nu[k]
            k += 1
        else:
            innov[i] = np.nan
    return nis, applied, rejects


def rotation_cov(x, P, out):  # pragma: no cover - compiled
    """AhrsEkf.rotation_cov: G P_q Gᵀ at the normalised q, G = 2 [−q_v, qs I − [q_v]×]."""
    n = np.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6])
    qs, qx, qy, qz = x[3] / n, x[4] / n, x[5] / n, x[6] / n
    G = ((-2 * qx, 2 * qs, 2 * qz, -2 * qy), (-2 * qy, -2 * qz, 2 * qs, 2 * qx),
         (-2 * qz, 2 * qy, -2 * qx, 2 * qs))
    for a in range(3):
        for b in range(3):
            acc = 0.0
            for c1 in range(4):
                for c2 in range(4):
                    acc += G[a][c1] * P[3 + c1, 3 + c2] * G[b][c2]
            out[a, b] = acc


def ahrs_loop(gyr, dts, z, Q0, R, x0, P0, exact, norm_mode, inv_pitch, qgyro, gvar, gate, inflate,
              reset, xs, bias_var, tr, rc, innov, nis, accepted):  # pragma: no cover - compiled
    """ahrs_ekf._run_python: sample k predicts with gyr[k−1] over dts[k−1], then updates with z[k]."""
    ws, wv = workspace()
    x = x0.copy()
    P = P0.copy()
    normalize(x, P, norm_mode, ws[W_J], ws[W_T])
    rejects = 0
    for i in range(gyr.shape[0]):
        if i > 0:
            predict(x, P, gyr[i - 1], dts[i - 1], Q0, exact, norm_mode, qgyro, gvar, ws)
        e, ok, rejects = ekf_update(x, P, z[i], R, inv_pitch, norm_mode, gate, inflate, reset,
                                    rejects, innov[i], ws, wv)
        nis[i] = e
        accepted[i] = ok
        for a in range(7):
            xs[i, a] = x[a]
        for a in range(3):
            bias_var[i, a] = P[a, a]
        tr[i] = P[3, 3] + P[4, 4] + P[5, 5] + P[6, 6]
        rotation_cov(x, P, rc[i])


# ================================================================================================
# the fusion models (kalman_baseline.fusion's reference path of run_fusion)


def to_error_state(x, P, q_ref, e, P6, J6, T):  # pragma: no cover - compiled
    """fusion.to_error_state: e = [b, Log(q_ref* ⊗ q̂)], J = blkdiag(I₃, 2Ξ(q̂)ᵀ), P6 = J P Jᵀ."""
    n = np.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6])
    q = (x[3] / n, x[4] / n, x[5] / n, x[6] / n)
    cq = (q_ref[0], -q_ref[1], -q_ref[2], -q_ref[3])
    d = np.empty(4)
    qmul(cq, q, d)
    e[0], e[1], e[2] = x[0], x[1], x[2]
    qlog(d, e[3:6])
    for a in range(6):
        for b in range(7):
            J6[a, b] = 0.0
    J6[0, 0] = J6[1, 1] = J6[2, 2] = 1.0
    # 2 Ξ(q̂)ᵀ: rows of Ξ as columns
    Xi = ((-q[1], -q[2], -q[3]), (q[0], -q[3], q[2]), (q[3], q[0], -q[1]), (-q[2], q[1], q[0]))
    for a in range(3):
        for b in range(4):
            J6[3 + a, 3 + b] = 2.0 * Xi[b][a]
    sandwich(J6, P, T, P6, 6, 7)


def tangent_jac(q, Jp):  # pragma: no cover - compiled
    """J⁺ = blkdiag(I₃, ½ Ξ(q)) (7×6)."""
    for a in range(7):
        for b in range(6):
            Jp[a, b] = 0.0
    Jp[0, 0] = Jp[1, 1] = Jp[2, 2] = 1.0
    xi_into(q, Jp, 3, 3, 0.5)


def from_error_state(e, P6, q_ref, x, P, Jp, T):  # pragma: no cover - compiled
    """fusion.from_error_state: q = q_ref ⊗ Exp(δθ) (unit, qs ≥ 0), P = sym(J⁺ P6 J⁺ᵀ)."""
    r = np.empty(4)
    qexp(e[3:6], r)
    q = np.empty(4)
    qmul(q_ref, r, q)
    n = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sg = 1.0 / n if q[0] >= 0 else -1.0 / n
    for a in range(4):
        q[a] *= sg
    tangent_jac(q, Jp)
    x[0], x[1], x[2] = e[0], e[1], e[2]
    x[3], x[4], x[5], x[6] = q[0], q[1], q[2], q[3]
    sandwich(Jp, P6, T, P, 7, 6)
    symmetrize(P, 7)


def pinv_sym(M, n, rcond, out, V, w):  # pragma: no cover - compiled
    """np.linalg.pinv(M, rcond, hermitian=True): Σ over |λ| > rcond·max|λ| of v vᵀ/λ (M overwritten)."""
    eigh_jacobi(M, w, V, n)
    cut = 0.0
    for a in range(n):
        cut = max(cut, abs(w[a]))
    cut *= rcond
    for a in range(n):
        w[a] = 1.0 / w[a] if abs(w[a]) > cut else 0.0
    from_eig(V, w, out, n)


def t2t_fuse(x1, P1, x2, P2, P12, n, x, P, ws):  # pragma: no cover - compiled
    """fusion.t2t_fuse (4.7–4.8) on n-D states, with its diagonally scaled pseudo-inverse:
    x = x1 + W (x2 − x1), P = sym(P1 − W (P1 − P21)), W = (P1 − P12) (P1 + P2 − P12 − P21)⁺."""
    S, Sinv, V, W, T = ws[W_T], ws[W_T2], ws[W_A], ws[W_KG], ws[W_S]
    d = np.empty(7)
    w = np.empty(7)
    for a in range(n):
        dd = P1[a, a] + P2[a, a]
        d[a] = 1.0 / np.sqrt(dd) if dd > 0 else 0.0
    for a in range(n):
        for b in range(n):
            sab = 0.5 * ((P1[a, b] + P2[a, b] - P12[a, b] - P12[b, a])
                         + (P1[b, a] + P2[b, a] - P12[b, a] - P12[a, b]))
            S[a, b] = d[a] * sab * d[b]
    pinv_sym(S, n, 1e-12, Sinv, V, w)
    for a in range(n):
        for b in range(n):
            Sinv[a, b] *= d[a] * d[b]
            T[a, b] = P1[a, b] - P12[a, b]
    mm(T, Sinv, W, n, n, n)
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += W[a, b] * (x2[b] - x1[b])
        x[a] = x1[a] + acc
    for a in range(n):
        for b in range(n):
            T[a, b] = P1[a, b] - P12[b, a]
    mm(W, T, S, n, n, n)
    for a in range(n):
        for b in range(n):
            P[a, b] = P1[a, b] - S[a, b]
    symmetrize(P, n)


def fuse_states(x1, P1, x2, P2, C, have_c, q_ref, x, P, ws, ws2):  # pragma: no cover - compiled
    """fusion._fuse_states: 4.7–4.8 in the 6-D error state around q_ref (C = None when not
    ``have_c``: convex), negative eigenvalues of the fused P6 clipped. x, P ← fused; returns
    whether it clipped. ws2: a second workspace."""
    e1, e2, e = np.empty(6), np.empty(6), np.empty(6)
    P61, P62, P612, P6 = ws2[0], ws2[1], ws2[2], ws2[3]
    J1, J2, T = ws2[4], ws2[5], ws2[6]
    to_error_state(x1, P1, q_ref, e1, P61, J1, T)
    to_error_state(x2, P2, q_ref, e2, P62, J2, T)
    if have_c:
        sandwich2(J1, C, J2, T, P612, 6, 7, 6)
    else:
        for a in range(6):
            for b in range(6):
                P612[a, b] = 0.0
    t2t_fuse(e1, P61, e2, P62, P612, 6, e, P6, ws)
    clipped = False
    L = ws2[7]
    if not cholesky(P6, L, 6):  # only then the eigendecomposition and the reference's test
        M, V, w = ws2[8], ws2[9], np.empty(6)
        copy_mat(P6, M, 6, 6)
        eigh_jacobi(M, w, V, 6)
        wmin = w[0]
        for a in range(6):
            wmin = min(wmin, w[a])
        if wmin < 0:
            clipped = True
            floor = 1e-300
            for a in range(3, 6):
                floor = max(floor, P6[a, a])
            floor *= 1e-12
            for a in range(6):
                w[a] = max(w[a], floor)
            from_eig(V, w, P6, 6)
    from_error_state(e, P6, q_ref, x, P, ws2[10], T)
    return clipped


def sqrtm_psd(M, out, V, w, n):  # pragma: no cover - compiled
    """fusion._sqrtm_psd: V √max(λ, 0) Vᵀ of sym(M) (M overwritten)."""
    symmetrize(M, n)
    eigh_jacobi(M, w, V, n)
    for a in range(n):
        w[a] = np.sqrt(max(w[a], 0.0))
    from_eig(V, w, out, n)


def rho_cross(P1, P2, x1, x2, rho, mode, C, ws2):  # pragma: no cover - compiled
    """fusion._rho_6d: the 7×7 cross-covariance whose 6-D image is 4.10 (mode 0 elementwise,
    1 its diagonal, 2 the matrix form ρ P1^½ P2^½)."""
    e = np.empty(6)
    w = np.empty(6)
    P61, P62, P612, J1, T, V, S1, S2, Jp1, Jp2 = (ws2[0], ws2[1], ws2[2], ws2[4], ws2[6], ws2[8],
                                                  ws2[9], ws2[7], ws2[10], ws2[11])
    q1 = np.empty(4)
    q2 = np.empty(4)
    n1 = np.sqrt(x1[3] * x1[3] + x1[4] * x1[4] + x1[5] * x1[5] + x1[6] * x1[6])
    n2 = np.sqrt(x2[3] * x2[3] + x2[4] * x2[4] + x2[5] * x2[5] + x2[6] * x2[6])
    for a in range(4):
        q1[a] = x1[3 + a]
        q2[a] = x2[3 + a]
    to_error_state(x1, P1, q1, e, P61, J1, T)
    to_error_state(x2, P2, q2, e, P62, J1, T)
    if mode == 2:
        sqrtm_psd(P61, S1, V, w, 6)
        sqrtm_psd(P62, S2, V, w, 6)
        mm(S1, S2, P612, 6, 6, 6)
        for a in range(6):
            for b in range(6):
                P612[a, b] *= rho
    else:
        for a in range(6):
            for b in range(6):
                pr = P61[a, b] * P62[a, b]
                v = rho * np.sign(pr) * np.sqrt(abs(pr))
                P612[a, b] = v if (mode == 0 or a == b) else 0.0
    for a in range(4):
        q1[a] /= n1
        q2[a] /= n2
    tangent_jac(q1, Jp1)
    tangent_jac(q2, Jp2)
    sandwich2(Jp1, P612, Jp2, T, C, 7, 6, 7)


def cross_q(Q0, qgyro, gvar, x1, x2, dt, Q):  # pragma: no cover - compiled
    """fusion._cross_process_noise: Q, or with qgyro its quaternion block G1 Σ_w G2ᵀ."""
    copy_mat(Q0, Q, 7, 7)
    if not qgyro:
        return
    f = 0.5 * DEG2RAD * dt
    X1 = np.empty((4, 3))
    X2 = np.empty((4, 3))
    xi_into(x1[3:7], X1, 0, 0, f)
    xi_into(x2[3:7], X2, 0, 0, f)
    for a in range(4):
        for b in range(4):
            acc = 0.0
            for m in range(3):
                acc += X1[a, m] * gvar[m] * X2[b, m]
            Q[3 + a, 3 + b] = acc


def kf_update_rows(x, P, m, xo, Po, Ao, ws, wv):  # pragma: no cover - compiled
    """fusion.kf_update on the m stacked rows (no normalisation): xo = x + Kν, Po = sym((I − KH)P),
    Ao = I − KH."""
    for a in range(7):
        xo[a] = x[a]
        for b in range(7):
            Po[a, b] = P[a, b]
    update_rows(xo, Po, m, 2, -1.0, 0, -1, 0, 1, ws, wv)  # norm "none": J = I, so A1 = I − KH
    copy_mat(ws[W_A1], Ao, 7, 7)


def mmse_fuse(z1, R1, z2, R2, zf, Rf, ws):  # pragma: no cover - compiled
    """fusion.mmse_measurement (4.5–4.6) for the angle triple (roll and yaw wrapped), the
    compass-less yaw (NaN in z1) taken from the SLAM alone, as the reference's caller does."""
    L, B, T = ws[W_T], ws[W_T2], ws[W_S]
    z1p = np.empty(3)
    d = np.empty((1, 3))
    for a in range(3):
        z1p[a] = z1[a] if np.isfinite(z1[a]) else z2[a]
    for a in range(3):
        v = z2[a] - z1p[a]
        d[0, a] = wrap(v) if a != 1 else v
        for b in range(3):
            T[a, b] = R1[a, b] + R2[a, b]
    have_l = cholesky(T, L, 3)
    solve_rows(T, L, have_l, d, 3, 1)  # (R1 + R2)⁻¹ d (symmetric)
    for a in range(3):
        acc = 0.0
        for b in range(3):
            acc += R1[a, b] * d[0, b]
        v = z1p[a] + acc
        zf[a] = wrap(v) if a != 1 else v
    # R1 (R1 + R2)⁻¹ R2 = (R2 (R1 + R2)⁻¹ R1)ᵀ: rows of R1 solved, then times R2
    copy_mat(R1, B, 3, 3)
    solve_rows(T, L, have_l, B, 3, 3)  # B = R1 (R1 + R2)⁻¹
    mm(B, R2, Rf, 3, 3, 3)
    symmetrize(Rf, 3)
    if not np.isfinite(z1[2]):
        zf[2] = z2[2]
        for a in range(3):
            Rf[2, a] = R2[2, a]
            Rf[a, 2] = R2[a, 2]


def fusion_loop(model, gyr, dts, z1s, R1, Q0, x0, P0, exact, norm_mode, inv_pitch, qgyro, gvar,
                slam_z, slam_Rm, slam_Rt, idx, rho, rho_mode, x_out, P_out, clipped):  # pragma: no cover - compiled
    """fusion.run_fusion's reference loop; ``model`` = fusion.MODELS.index(name)."""
    ws, wv = workspace()
    ws2 = np.zeros((12, 7, 7))
    x1 = x0.copy()
    P1 = P0.copy()
    normalize(x1, P1, norm_mode, ws[W_J], ws[W_T])
    x2 = x1.copy()
    P2 = P1.copy()
    P12 = P1.copy()
    xa, xb, xf = np.empty(7), np.empty(7), np.empty(7)
    Pa, Pb, Pf, Pab = np.empty((7, 7)), np.empty((7, 7)), np.empty((7, 7)), np.empty((7, 7))
    Fa, Ja, Fb, Jb = np.empty((7, 7)), np.empty((7, 7)), np.empty((7, 7)), np.empty((7, 7))
    A1, Qc, C = np.empty((7, 7)), np.empty((7, 7)), np.zeros((7, 7))
    x1p, x2p, qref = np.empty(7), np.empty(7), np.empty(4)
    Rf = np.empty((3, 3))
    zf = np.empty(3)
    for k in range(gyr.shape[0]):
        j = idx[k]
        z1 = z1s[k]
        if model <= 3:  # ahrs (0), slam (1), augmented (2), mmse (3): one filter
            x = x2 if model == 1 else x1
            P = P2 if model == 1 else P1
            if k > 0:
                predict(x, P, gyr[k - 1], dts[k - 1], Q0, exact, norm_mode, qgyro, gvar, ws)
            if model == 0 or (j < 0 and model != 1):
                m = select_rows(x, z1, R1, inv_pitch, 0, ws, wv)
                update_rows(x, P, m, norm_mode, -1.0, 0, -1, 0, 0, ws, wv)
            elif model == 1:
                if j >= 0:
                    m = select_rows(x, slam_z[j], slam_Rt[j], inv_pitch, 0, ws, wv)
                    update_rows(x, P, m, norm_mode, -1.0, 0, -1, 0, 0, ws, wv)
            elif model == 2:  # augmented (4.3–4.4): both rows stacked, R block-diagonal
                m = select_rows(x, z1, R1, inv_pitch, 0, ws, wv)
                m = select_rows(x, slam_z[j], slam_Rm[j], inv_pitch, m, ws, wv)
                update_rows(x, P, m, norm_mode, -1.0, 0, -1, 0, 0, ws, wv)
            else:  # mmse (4.5–4.6)
                mmse_fuse(z1, R1, slam_z[j], slam_Rm[j], zf, Rf, ws)
                m = select_rows(x, zf, Rf, inv_pitch, 0, ws, wv)
                update_rows(x, P, m, norm_mode, -1.0, 0, -1, 0, 0, ws, wv)
            x_out[k] = x
            P_out[k] = P
            continue
        if model == 7:  # mtf (4.1.2.2): two corrections of one prior, fused, fed back
            if k > 0:
                predict(x1, P1, gyr[k - 1], dts[k - 1], Q0, exact, norm_mode, qgyro, gvar, ws)
            if j < 0:
                m = select_rows(x1, z1, R1, inv_pitch, 0, ws, wv)
                update_rows(x1, P1, m, norm_mode, -1.0, 0, -1, 0, 0, ws, wv)
            else:
                m = select_rows(x1, z1, R1, inv_pitch, 0, ws, wv)
                kf_update_rows(x1, P1, m, xa, Pa, Fa, ws, wv)
                m = select_rows(x1, slam_z[j], slam_Rm[j], inv_pitch, 0, ws, wv)
                kf_update_rows(x1, P1, m, xb, Pb, Fb, ws, wv)
                sandwich2(Fa, P1, Fb, ws[W_T], Pab, 7, 7, 7)  # (I − K1H1) P⁻ (I − K2H2)ᵀ
                t2t_fuse(xa, Pa, xb, Pb, Pab, 7, xf, Pf, ws)
                x1[:] = xf
                P1[:, :] = Pf
                normalize(x1, P1, norm_mode, ws[W_J], ws[W_T])
            x_out[k] = x1
            P_out[k] = P1
            continue
        # t2t (4), t2t-exact (5), convex (6): two independent filters, fused every step
        if k > 0:
            x1p[:] = x1
            x2p[:] = x2
            predict(x1, P1, gyr[k - 1], dts[k - 1], Q0, exact, norm_mode, qgyro, gvar, ws)
            mm(ws[W_J], ws[W_A], Fa, 7, 7, 7)
            copy_mat(ws[W_J], Ja, 7, 7)
            predict(x2, P2, gyr[k - 1], dts[k - 1], Q0, exact, norm_mode, qgyro, gvar, ws)
            mm(ws[W_J], ws[W_A], Fb, 7, 7, 7)
            copy_mat(ws[W_J], Jb, 7, 7)
            if model == 5:  # 4.9's prediction with each filter's normalisation
                cross_q(Q0, qgyro, gvar, x1p, x2p, dts[k - 1], Qc)
                sandwich2(Fa, P12, Fb, ws[W_T], C, 7, 7, 7)
                sandwich2(Ja, Qc, Jb, ws[W_T], Pab, 7, 7, 7)
                for a in range(7):
                    for b in range(7):
                        P12[a, b] = C[a, b] + Pab[a, b]
        want_a = 1 if model == 5 else 0  # 4.9's cross-covariance follows J (I − K H)
        m = select_rows(x1, z1, R1, inv_pitch, 0, ws, wv)
        update_rows(x1, P1, m, norm_mode, -1.0, 0, -1, 0, want_a, ws, wv)
        copy_mat(ws[W_A1], A1, 7, 7)
        if j >= 0:
            m = select_rows(x2, slam_z[j], slam_Rt[j], inv_pitch, 0, ws, wv)
            update_rows(x2, P2, m, norm_mode, -1.0, 0, -1, 0, want_a, ws, wv)
        else:
            eye(ws[W_A1], 7)
        if model == 5:
            sandwich2(A1, P12, ws[W_A1], ws[W_T], C, 7, 7, 7)
            copy_mat(C, P12, 7, 7)
        elif model == 4:
            rho_cross(P1, P2, x1, x2, rho, rho_mode, C, ws2)
        n1 = np.sqrt(x1[3] * x1[3] + x1[4] * x1[4] + x1[5] * x1[5] + x1[6] * x1[6])
        for a in range(4):
            qref[a] = x1[3 + a] / n1
        clipped[k] = fuse_states(x1, P1, x2, P2, C, model != 6, qref, xf, Pf, ws, ws2)
        x_out[k] = xf
        P_out[k] = Pf


# ================================================================================================
# compilation: once per process, cached on disk (numba's cache=True) in $NUMBA_CACHE_DIR, else in
# the user's cache folder (~/.cache/fgfusion/numba): never next to this file, inside a checkout

_HELPERS = ("mm", "mmt", "sandwich", "sandwich2", "symmetrize", "copy_mat", "eye", "cholesky",
            "chol_solve_rows", "gauss_solve_rows", "solve_rows", "eigh_jacobi", "from_eig", "wrap", "qmul", "xi_into", "qlog", "qexp",
            "normalize", "predict", "measure", "select_rows", "update_rows", "ekf_update",
            "rotation_cov", "to_error_state", "tangent_jac", "from_error_state", "pinv_sym",
            "t2t_fuse", "fuse_states", "sqrtm_psd", "rho_cross", "cross_q", "kf_update_rows",
            "mmse_fuse", "workspace")
_LOOPS = ("ahrs_loop", "fusion_loop")
_CACHED = _LOOPS + ("predict", "ekf_update")  # called from Python: AhrsEkf's compiled steps
_compiled: dict | None = None
_lock = threading.Lock()


def available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def cache_dir() -> str:
    """Where the compiled kernels are cached: ``$NUMBA_CACHE_DIR`` when set, else
    ``$XDG_CACHE_HOME/fgfusion/numba`` (``~/.cache/fgfusion/numba``). numba's own default is the
    ``__pycache__`` beside the sources, which writes into a repository's tree."""
    import os
    if os.environ.get("NUMBA_CACHE_DIR"):
        return os.environ["NUMBA_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "fgfusion", "numba")


def use_cache_dir() -> str:
    """Point numba's on-disk cache at :func:`cache_dir` (read when a ``cache=True`` dispatcher is
    made: call it before making one; numba keeps a subfolder per source path). Returns the folder."""
    import numba
    numba.config.CACHE_DIR = path = cache_dir()
    return path


def compiled() -> dict:
    """name -> numba dispatcher of every function above (numba resolves a function's callees
    through this module's globals when it compiles it, so they are rebound here first)."""
    global _compiled
    with _lock:
        if _compiled is None:
            import numba
            use_cache_dir()
            out = {}
            # only the entry points are cached on disk: their cache holds the helpers they call
            # (serialising every helper as well cost an object-code emission each)
            for name in _HELPERS + _LOOPS:
                out[name] = numba.njit(cache=name in _CACHED)(globals()[name])
            globals().update(out)
            _compiled = out
    return _compiled


def is_cached(name: str) -> bool | None:
    """Whether entry point ``name`` has a valid on-disk cache for the current source (None: unknown)."""
    try:
        return bool(compiled()[name]._cache._cache_file._load_index())
    except Exception:  # noqa: BLE001 - numba internals; only decides whether to tell the user
        return None


# ------------------------------------------------------------------------------------------------
# the first run after a fresh install: the numpy reference on short recordings while the kernels
# compile in a background process (measured on this project's 2-core machine, quiet: the EKF's
# loop 25 s, the fusion models' 50 s of CPU; the reference on sim:thesis's 3 251 samples 1.4 s for
# the EKF, 1.6-9 s per fusion model, equal to the kernels to 1e-12°)

# below this many samples the reference costs less than the compilation (the slowest fusion
# model's reference, 2.8 ms per sample, × 20 000 ≈ the fusion loop's 50 s compile)
REFERENCE_MAX_SAMPLES = 20_000
EXPECT_COMPILE = "25 s for the EKF, 50 s for the fusion models"  # CPU, quiet 2-core machine
_ready: set[str] = set()
_background = None  # the compile process this process started
_told = False


def _compile_in_background() -> None:
    """Start (once per process) ``python -m kalman_baseline.compile_kernels``, which fills the on-disk
    cache of both loops at low priority and exits (another process already doing so: it exits at
    once); it outlives this process if it must, so that the next run finds the cache."""
    global _background
    if _background is not None:
        return
    import os
    import subprocess
    import sys
    env = dict(os.environ)  # the child imports this very package, wherever it was imported from
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in [env.get("PYTHONPATH")] if p])
    env["NUMBA_CACHE_DIR"] = cache_dir()  # the cache this process reads
    try:
        _background = subprocess.Popen([sys.executable, "-m", "kalman_baseline.compile_kernels"], env=env,
                                       stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL, start_new_session=True)
    except OSError as exc:  # no way to start it: the long runs compile in process as before
        log.debug("could not start the background compilation: %s", exc)
        _background = False


def _built(name: str) -> bool:
    """Entry point ``name`` is compiled in this process or (probably) cached on disk."""
    return bool(compiled()[name].signatures) or is_cached(name) is not False


def use_compiled(name: str, n_samples: int, what: str) -> bool:
    """``backend="auto"``'s choice for entry point ``name`` on a run of ``n_samples``: the kernel
    when it is compiled or cached on disk, or when the run is long (it compiles now, told by
    :class:`compiling`, or waits for the background compilation this process started); the numpy
    reference on a short run while there is no cache, with the compilation started in the
    background for the next runs (told once)."""
    global _told
    if not available():
        return False
    if name in _ready:
        return True
    if _built(name):
        _ready.add(name)
        return True
    if n_samples > REFERENCE_MAX_SAMPLES:
        if _background:  # ours is compiling the same thing: wait for it rather than compile twice
            with compiling(what, (name,)):
                _background.wait()
        return True
    with _lock:
        _compile_in_background()
        if not _told:
            _told = True
            log.warning("the compiled kernels are not built yet (one time after a fresh install): "
                        "recordings under %d samples run on the numpy reference meanwhile (the same "
                        "results, ~10-100x slower: seconds on the default dataset) while they compile "
                        "in a background process (about %s of CPU on a quiet 2-core machine); later "
                        "runs use them", REFERENCE_MAX_SAMPLES, EXPECT_COMPILE)
    return False


class compiling:
    """Context manager around the first call of entry points ``names``: when one of them has no
    disk cache (a fresh install, or the source changed), the user is told (a log warning) what is
    being compiled and roughly how long it takes; when that is unknown, after ``notice_s``."""

    def __init__(self, what: str, names: tuple[str, ...], expect: str = EXPECT_COMPILE,
                 notice_s: float = 3.0):
        self.what, self.names, self.expect, self.notice_s = what, names, expect, notice_s
        self._timer = None

    def _tell(self):
        log.warning("compiling %s with numba: one time after a fresh install (%s on a quiet "
                    "2-core machine; cached on disk afterwards)", self.what, self.expect)

    def __enter__(self):
        state = [is_cached(n) for n in self.names]
        if any(s is False for s in state):
            self._tell()
        elif any(s is None for s in state):
            self._timer = threading.Timer(self.notice_s, self._tell)
            self._timer.daemon = True
            self._timer.start()
        return self

    def __exit__(self, *exc):
        if self._timer is not None:
            self._timer.cancel()
        return False


def as_arg(a, dtype=np.float64):
    """An array argument as the kernels are compiled for: C-contiguous, writable, ``dtype``."""
    return np.require(a, dtype=dtype, requirements=("C", "W", "A"))
