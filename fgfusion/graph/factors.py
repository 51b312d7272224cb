"""Factor math of the attitude graph.

Built-in GTSAM factors carry the IMU part (``AHRSFactor``, ``AttitudeFactorRot3``, bias
``BetweenFactorPoint3``). Two measurements have no built-in factor and a Python ``CustomFactor``
would be ~100× slow on the batch path (it receives a copy of all values on every call), so they are
*linearised* here in numpy and enter the graph as C++ ``LinearContainerFactor``s (a Gaussian factor
in the local coordinates of its linearisation point); the batch solver re-linearises them in an
outer loop, so its fixed point is the nonlinear optimum:

* the SLAM orientation factor on (X_k, A, C): residual ``r = Log(Z⁻¹ · A⁻¹ · X_k · δR · C)`` with
  ``X_k`` the keyframe's IMU orientation (body -> nav), ``δR`` the gyro rotation from the keyframe
  to the SLAM sample's time, ``A = R_nav_slam``, ``C = R_imu_cam`` and ``Z = R_slam_cam`` the SLAM
  measurement (so ``R_nav_imu = A · Z · C⁻¹``). Right perturbations ``X = X̂·Exp(ξ)`` etc. give
  ``r ≈ r0 + J_r⁻¹(r0)·(Qᵀξ − M̂ᵀα + γ)`` with ``Q = δR·Ĉ`` and ``M̂ = Â⁻¹X̂δRĈ``;
* the heading-only magnetometer factor on X_k: ``r = wrap(atan2(h_y, h_x) − ψ_ref)``, ``h = X·m``
  (m the measured field in the body frame), with its Jacobian projected on the rotation about the
  navigation frame's vertical, so the magnetometer informs heading only: an error in the field's
  assumed or actual inclination, or a disturbance, cannot leak into roll and pitch (docs/conventions.md, facts).
  The field's inclination is then not needed; it is estimated afterwards from the solution.

* the calibrated-field factor on (X_k, t, c) (hard and soft iron estimated with the attitude,
  graph/iron_joint.py): ``r = X·h(t, c) − m_n`` in the navigation frame, ``h = T·m − c``
  the calibrated field in the body frame — the correction ``T = S⁻¹`` (symmetric, its six
  entries ``t``) and ``c = S⁻¹·b`` of the model ``m = S·m_true + b`` — averaged over the keyframe's
  window like the heading factor's field, ``h_k = G_k·t − P_k·c`` (linear in the calibration:
  ``G_k``, ``P_k`` sums of the samples' rotations into X_k's frame, :func:`soft_iron_design`);
  ``m_n`` the Earth's field in the navigation frame (known from the clean regime). Its Jacobian
  on X_k is projected on the rotation about the vertical as the heading factor's, so the field's
  three components calibrate the iron and inform X_k's heading only.

Every Jacobian here is checked against finite differences in tests/test_graph_factors.py.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from .. import rotations as rot

__all__ = ["up_vector", "heading_reference", "heading_of", "slam_residual_jacobians",
           "heading_residual_jacobian", "soft_iron_design", "calibrated_field_residual_jacobians",
           "whitened_linear_factor", "huber_weight", "cauchy_weight", "mat", "rot3", "insert_rot3", "insert_rot3s"]


def up_vector(nav_frame: str) -> np.ndarray:
    """The navigation frame's up direction (the accelerometer's at-rest reading, normalised)."""
    if nav_frame.upper() == "NED":
        return np.array([0.0, 0.0, -1.0])
    if nav_frame.upper() == "ENU":
        return np.array([0.0, 0.0, 1.0])
    raise ValueError(f"nav_frame: expected 'NED' or 'ENU', got {nav_frame!r}")


def heading_reference(nav_frame: str, declination_rad: float) -> float:
    """atan2(y, x) of the horizontal magnetic field in the navigation frame (D positive east)."""
    if nav_frame.upper() == "NED":
        return float(declination_rad)
    if nav_frame.upper() == "ENU":  # north = +y, east = +x
        return float(np.arctan2(np.cos(declination_rad), np.sin(declination_rad)))
    raise ValueError(f"nav_frame: expected 'NED' or 'ENU', got {nav_frame!r}")


def mat(q_wxyz: np.ndarray) -> np.ndarray:
    return rot.to_matrix(q_wxyz)


def rot3(m: np.ndarray) -> gtsam.Rot3:
    return gtsam.Rot3(np.asarray(m, dtype=float))


def insert_rot3(values: gtsam.Values, key: int, m: np.ndarray) -> None:
    """``values.insert(key, Rot3(m))`` with the overload named (``rot3=``): pybind then skips the
    twelve overloads before ``Rot3``'s instead of trying each (17 -> 5 µs an insert; the online
    modes insert a key per keyframe); the key positional (pybind looks each overload's argument
    names up in the keywords given: 36.0 -> 34.2 k instructions an insert); the Rot3 from the
    matrix itself (its second overload; the same matrix: a float64 array 7.9 k instructions, the
    nine floats of ``np.asarray(m, dtype=float).ravel().tolist()`` 13.1 k)."""
    values.insert(key, rot3=gtsam.Rot3(m))


def insert_rot3s(values: gtsam.Values, keys, m: np.ndarray) -> None:
    """:func:`insert_rot3` for each of ``keys`` (ints) and rotation matrices ``m`` (len(keys), 3, 3)."""
    rot3 = gtsam.Rot3
    for key, r in zip(keys, np.asarray(m, dtype=float)):
        values.insert(key, rot3=rot3(r))


def _log(m: np.ndarray) -> np.ndarray:
    return rot.log_matrix(m)


def heading_of(R: np.ndarray, m_b: np.ndarray) -> np.ndarray:
    """atan2(h_y, h_x) of ``h = R·m_b`` (R (..., 3, 3), m_b (..., 3))."""
    h = np.einsum("...ij,...j->...i", R, m_b)
    return np.arctan2(h[..., 1], h[..., 0])


def heading_residual_jacobian(R: np.ndarray, m_b: np.ndarray, psi_ref: float):
    """Heading residual and its (projected) Jacobian w.r.t. the right perturbation of R.

    Returns ``r0`` (...,) rad and ``J`` (..., 1, 3). ``J`` is the exact derivative's component
    about the navigation vertical: ``J = (∂r/∂ξ · u) uᵀ`` with ``u = Rᵀ e_z`` (for which the exact
    derivative is 1); the tilt components are dropped on purpose (see the module's docstring)."""
    R = np.asarray(R, float)
    r0 = rot.wrap_angle(heading_of(R, m_b) - psi_ref)
    u = R[..., 2, :]  # Rᵀ e_z: the nav vertical in body coordinates
    return r0, u[..., None, :]


def heading_residual_jacobian_full(R: np.ndarray, m_b: np.ndarray, psi_ref: float):
    """The exact (unprojected) Jacobian, for tests and documentation: ``J = g·(−R[m]×)``,
    ``g = [−h_y, h_x, 0]/(h_x² + h_y²)``."""
    h = np.einsum("...ij,...j->...i", R, m_b)
    g = np.stack([-h[..., 1], h[..., 0], np.zeros(h.shape[:-1])], -1) / (h[..., 0] ** 2 + h[..., 1] ** 2)[..., None]
    J = np.einsum("...i,...ij->...j", g, -R @ rot.skew(m_b))
    return rot.wrap_angle(np.arctan2(h[..., 1], h[..., 0]) - psi_ref), J[..., None, :]


def soft_iron_design(m: np.ndarray) -> np.ndarray:
    """L(m) (..., 3, 6) with ``T·m = L(m)·t`` for the symmetric T of ``t = (T_xx, T_yy, T_zz,
    T_xy, T_xz, T_yz)`` (the order of fgfusion.magnetometer's soft-iron parameters)."""
    m = np.asarray(m, float)
    L = np.zeros(m.shape[:-1] + (3, 6))
    x, y, z = m[..., 0], m[..., 1], m[..., 2]
    L[..., 0, 0], L[..., 0, 3], L[..., 0, 4] = x, y, z
    L[..., 1, 1], L[..., 1, 3], L[..., 1, 5] = y, x, z
    L[..., 2, 2], L[..., 2, 4], L[..., 2, 5] = z, x, y
    return L


def calibrated_field_residual_jacobians(R: np.ndarray, G: np.ndarray, P: np.ndarray, t6: np.ndarray,
                                        c: np.ndarray, m_n: np.ndarray):
    """Calibrated-field residual ``r0 = R·(G·t − P·c) − m_n`` (M, 3) and its Jacobians w.r.t. the
    right perturbation of R (projected on the rotation about the nav vertical ``e_z``: (M, 3, 3)),
    t (M, 3, 6) and c (M, 3, 3). Shapes: R, P (M, 3, 3); G (M, 3, 6); t6 (6,) or, per row (a
    slowly varying calibration), (M, 6); c (3,) or (M, 3); m_n (3,)."""
    t6, c = np.asarray(t6, float), np.asarray(c, float)
    h = (np.einsum("kij,j->ki", G, t6) if t6.ndim == 1 else np.einsum("kij,kj->ki", G, t6)) \
        - (np.einsum("kij,j->ki", P, c) if c.ndim == 1 else np.einsum("kij,kj->ki", P, c))
    hn = np.einsum("kij,kj->ki", R, h)
    r0 = hn - m_n
    u = R[..., 2, :]  # Rᵀ e_z: the nav vertical in body coordinates
    # d(R·Exp(α u) h)/dα = R (u × h) = e_z × (R h)
    d = np.cross(np.array([0.0, 0.0, 1.0]), hn)
    JX = d[..., :, None] * u[..., None, :]
    return r0, JX, R @ G, -(R @ P)


def slam_residual_jacobians(X: np.ndarray, dR: np.ndarray, A: np.ndarray, C: np.ndarray, Z: np.ndarray):
    """SLAM factor residual ``r0 = Log(Zᵀ Aᵀ X dR C)`` (M, 3) and Jacobians (M, 3, 3) w.r.t. the
    right perturbations of X, A and C. Shapes: X, dR, Z (M, 3, 3); A, C (3, 3) or, per sample (the
    smoother's drift-chain segments), (M, 3, 3)."""
    Q = dR @ C
    Mh = np.swapaxes(A, -1, -2) @ X @ Q
    E = np.swapaxes(Z, -1, -2) @ Mh
    r0 = _log(E)
    Ji = rot.right_jacobian_inv(r0)
    JX = Ji @ np.swapaxes(Q, -1, -2)
    JA = -Ji @ np.swapaxes(Mh, -1, -2)
    JC = Ji
    return r0, JX, JA, np.broadcast_to(JC, JX.shape)


def slam_whitened_system(X: np.ndarray, dR: np.ndarray, A: np.ndarray, C: np.ndarray, Z: np.ndarray,
                         W: np.ndarray, huber_k: float):
    """The SLAM factors' linear system, whitened and Huber-weighted, in one pass: ``r0`` (M, 3)
    (:func:`slam_residual_jacobians`' residual), the blocks ``[WJ_X, WJ_A, WJ_C]`` (M, 3, 3) and
    ``b = −W r0`` (M, 3), with ``W`` the sample's whitening (M, 3, 3) times the square root of its
    Huber weight at ``‖W r0‖``. The same products as whitening :func:`slam_residual_jacobians`'
    Jacobians (``J_X = J_r⁻¹ Qᵀ``, ``J_A = −J_r⁻¹ M̂ᵀ``, ``J_C = J_r⁻¹``), associated as
    ``(W J_r⁻¹) Qᵀ``: one 3×3 product fewer per sample (equal to round-off, tests/test_graph_factors.py)."""
    Q = dR @ C
    Mh = np.swapaxes(A, -1, -2) @ X @ Q
    r0 = _log(np.swapaxes(Z, -1, -2) @ Mh)
    Wr = np.einsum("mij,mj->mi", W, r0)
    w = np.sqrt(huber_weight(np.sqrt(np.einsum("mi,mi->m", Wr, Wr)), huber_k))
    Ww = w[:, None, None] * W
    WJ = Ww @ rot.right_jacobian_inv(r0)
    return r0, [WJ @ np.swapaxes(Q, -1, -2), -(WJ @ np.swapaxes(Mh, -1, -2)), WJ], -(w[:, None] * Wr)


def _mul(a, b):
    """a·b of two 3×3 matrices given as nine row-major floats (lists)."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return [a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
            a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
            a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8]


def _transposed(a):
    """aᵀ (nine row-major floats): with :func:`_mul`, a·bᵀ and aᵀ·b as the same sums in the same order."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    return [a0, a3, a6, a1, a4, a7, a2, a5, a8]


def slam_whitened_rows_few(X, dR, A, C, Z, W, huber_k: float):
    """:func:`slam_whitened_system` in plain floats, sample by sample, for the few samples of an
    online update (numpy's per-call cost made the stacked 3×3 products ~3x dearer there): every
    argument a list with one nine-float row-major matrix per sample (A and C the sample's). The
    same arithmetic (the matrices associated alike, :func:`~fgfusion.rotations.log_matrix`,
    :func:`~fgfusion.rotations.right_jacobian_inv`, :func:`huber_weight`), equal to round-off
    (numpy's matrix products add in another order: tests/test_graph_factors.py). Returns per
    sample ``(WJ_X, WJ_A, WJ_C, b)`` as lists of rows, or None where a residual is within 1e-3 rad
    of π (the caller then takes the numpy path, whose log has scipy's branch there)."""
    out = []
    for x, d, a, c, z, w in zip(X, dR, A, C, Z, W):
        q = _mul(d, c)
        mh = _mul(_mul(_transposed(a), x), q)
        e = _mul(_transposed(z), mh)
        # the rotation vector of e (rotations.log_matrix)
        cth = min(max(0.5 * (e[0] + e[4] + e[8] - 1.0), -1.0), 1.0)
        th = math.acos(cth)
        if th > math.pi - 1e-3:
            return None
        k = th / math.sin(th) if th > 1e-6 else 1.0 + th * th / 6.0
        rx, ry, rz = k * (0.5 * (e[7] - e[5])), k * (0.5 * (e[2] - e[6])), k * (0.5 * (e[3] - e[1]))
        # whitened residual, its Huber weight
        w0, w1, w2, w3, w4, w5, w6, w7, w8 = w
        wr0, wr1, wr2 = w0 * rx + w1 * ry + w2 * rz, w3 * rx + w4 * ry + w5 * rz, w6 * rx + w7 * ry + w8 * rz
        nrm = math.sqrt(wr0 * wr0 + wr1 * wr1 + wr2 * wr2)
        hw = math.sqrt(1.0 if nrm <= huber_k else huber_k / max(nrm, 1e-300))
        ww = [hw * v for v in w]
        # J_r⁻¹ at r0 (rotations.right_jacobian_inv)
        th2 = rx * rx + ry * ry + rz * rz
        t = math.sqrt(th2)
        if t > 1e-5:
            cj = 1.0 / t**2 - (1.0 + math.cos(t)) / (2.0 * t * math.sin(t))
        else:
            cj = 1.0 / 12.0
        dd = 1.0 - cj * th2
        hx, hy, hz = 0.5 * rx, 0.5 * ry, 0.5 * rz
        cxy, cxz, cyz = cj * rx * ry, cj * rx * rz, cj * ry * rz
        ji = [dd + cj * rx * rx, -hz + cxy, hy + cxz,
              hz + cxy, dd + cj * ry * ry, -hx + cyz,
              -hy + cxz, hx + cyz, dd + cj * rz * rz]
        wj = _mul(ww, ji)
        bx = _mul(wj, _transposed(q))
        ba = [-v for v in _mul(wj, _transposed(mh))]
        out.append((bx, ba, wj, [-(hw * wr0), -(hw * wr1), -(hw * wr2)]))
    return out


def huber_weight(whitened_norm: np.ndarray, k: float) -> np.ndarray:
    """IRLS weight of the Huber kernel (1 inside k, k/|e| outside)."""
    e = np.asarray(whitened_norm, float)
    return np.where(e <= k, 1.0, k / np.maximum(e, 1e-300))


def cauchy_weight(whitened_norm: np.ndarray, k: float) -> np.ndarray:
    """IRLS weight of the Cauchy kernel, 1 / (1 + (e/k)²): large residuals (a magnetic
    disturbance the gate missed) lose their pull altogether, unlike Huber's."""
    e = np.asarray(whitened_norm, float)
    return 1.0 / (1.0 + (e / k) ** 2)


_UNIT_NOISE: dict = {}


def unit_noise(m: int):
    """GTSAM's unit noise model of dimension m, one per dimension (shared by the factors: every
    whitened system here, and the builder's, reads its noise model through this)."""
    noise = _UNIT_NOISE.get(m)
    if noise is None:
        noise = _UNIT_NOISE[m] = gtsam.noiseModel.Unit.Create(m)
    return noise


def whitened_linear_factor(keys, jacobians, r0, sqrt_info, lin_values: gtsam.Values) -> gtsam.LinearContainerFactor:
    """``LinearContainerFactor`` for the residual ``r0 + Σ J_i δ_i`` whitened by ``sqrt_info``
    (so its error is ½‖W(r0 + Σ J_i δ_i)‖²); δ_i are local coordinates at ``lin_values``."""
    W = np.asarray(sqrt_info, float)
    b = -W @ np.atleast_1d(r0)
    m = b.shape[0]
    As = [W @ J for J in jacobians]
    if len(keys) == 1:
        jf = gtsam.JacobianFactor(keys[0], As[0], b, unit_noise(m))
    elif len(keys) == 2:
        jf = gtsam.JacobianFactor(keys[0], As[0], keys[1], As[1], b, unit_noise(m))
    else:
        jf = gtsam.JacobianFactor(keys[0], As[0], keys[1], As[1], keys[2], As[2], b, unit_noise(m))
    return gtsam.LinearContainerFactor(jf, lin_values)


def block_diagonal_factors(keys, a, b) -> list:
    """JacobianFactors of P groups of n one-row whitened systems on n distinct keys, each group
    in one factor: group p's row j is ``a[j][p]·δ = b[p, j]`` on ``keys[p][j]``, zero in the
    group's other keys' blocks (unit noise): the same Gaussian as the rows' separate factors in
    1/n of the GTSAM objects. ``keys`` (P, n) (nested lists), ``a`` n arrays (P, 3) (the groups'
    j-th rows; (3,) for one group), ``b`` (P, n); n ≤ 3. The one builder of block-diagonal rows
    (:func:`block_rows_factor`: iSAM2's update; :func:`paired_rows_factors`: the batch's
    consecutive keyframes), vectorised over the groups."""
    n = len(a)
    if not 1 <= n <= 3:
        raise ValueError(f"block_diagonal_factors: 1 to 3 rows a factor, got {n}")
    b = np.asarray(b, float)
    blocks = np.zeros((n, b.shape[0], n, 3))  # blocks[j, p]: key j's (n, 3) block of group p, its row j
    for j in range(n):
        blocks[j, :, j] = a[j]
    noise, jf = unit_noise(n), gtsam.JacobianFactor
    if n == 1:
        B0 = blocks[0]
        return [jf(ks[0], B0[p], b[p], noise) for p, ks in enumerate(keys)]
    if n == 2:
        B0, B1 = blocks[0], blocks[1]
        return [jf(ks[0], B0[p], ks[1], B1[p], b[p], noise) for p, ks in enumerate(keys)]
    B0, B1, B2 = blocks[0], blocks[1], blocks[2]
    return [jf(ks[0], B0[p], ks[1], B1[p], ks[2], B2[p], b[p], noise) for p, ks in enumerate(keys)]


def block_rows_factor(rows) -> gtsam.JacobianFactor:
    """One JacobianFactor of up to three one-row systems on distinct keys, ``rows`` of
    ``(key, a (3,), b)`` (already whitened): :func:`block_diagonal_factors` for one group, its
    blocks in one array from a flat list of the rows' floats (iSAM2's heading rows, one factor an
    update: 80 -> 66 k instructions; numpy's conversion of nested sequences was the cost)."""
    n = len(rows)
    if not 1 <= n <= 3:
        raise ValueError(f"block_rows_factor: 1 to 3 rows a factor, got {n}")
    flat = []  # key j's (n, 3) block: its row j the row's a, zero elsewhere
    for j, r in enumerate(rows):
        flat.extend(_ZEROS[:3 * j])
        flat.extend(r[1])
        flat.extend(_ZEROS[:3 * (n - 1 - j)])
    blocks = np.array(flat, float).reshape(n, n, 3)
    b, noise = np.array([r[2] for r in rows], float), unit_noise(n)
    if n == 1:
        return gtsam.JacobianFactor(rows[0][0], blocks[0], b, noise)
    if n == 2:
        return gtsam.JacobianFactor(rows[0][0], blocks[0], rows[1][0], blocks[1], b, noise)
    return gtsam.JacobianFactor(rows[0][0], blocks[0], rows[1][0], blocks[1], rows[2][0], blocks[2], b, noise)


_ZEROS = [0.0] * 6


def paired_rows_factors(keys, ks: np.ndarray, a: np.ndarray, b: np.ndarray, lin_values: gtsam.Values) -> list:
    """``LinearContainerFactor``s of one-row whitened systems ``a_i·δ_i = b_i`` on ``keys[i]``
    (keyframe ``ks[i]``; ``a`` (M, 3), ``b`` (M,), unit noise), those of consecutive keyframes
    (``ks[i+1] = ks[i] + 1``) two by two in one factor (:func:`block_diagonal_factors`): the same
    Gaussian in half the GTSAM objects (the batch's heading rows), in the rows' order; consecutive
    keyframes already share their AHRS factor, so the pairs add no fill to the elimination."""
    M = len(ks)
    nxt = np.append(np.diff(np.asarray(ks, int)) == 1, False).tolist()
    first, i = [], 0
    while i < M:  # greedy: i with i + 1 where they are consecutive, else i alone
        first.append(i)
        i += 2 if nxt[i] else 1
    first = np.array(first, int)
    two = np.append(first[1:], M) - first == 2
    f, s = first[two], first[~two]
    a, b = np.asarray(a, float), np.asarray(b, float)
    pairs = iter(block_diagonal_factors([[keys[i], keys[i + 1]] for i in f.tolist()], [a[f], a[f + 1]],
                                        np.stack([b[f], b[f + 1]], axis=1)))
    singles = iter(block_diagonal_factors([[keys[i]] for i in s.tolist()], [a[s]], b[s, None]))
    lcf = gtsam.LinearContainerFactor  # in the rows' order
    return [lcf(next(pairs) if pair else next(singles), lin_values) for pair in two.tolist()]


def linear_factors(keys, blocks: list, b: np.ndarray, lin_values: gtsam.Values) -> list:
    """``LinearContainerFactor``s of already whitened systems ``Σ_i blocks_i δ_i = b`` (unit
    noise): ``keys`` (M, n) ints (an array or nested lists), ``blocks`` n arrays (M, m, d),
    ``b`` (M, m); ``lin_values`` holds every key (each factor copies its own)."""
    noise = unit_noise(b.shape[1])
    keys = keys.tolist() if isinstance(keys, np.ndarray) else keys
    out = []
    if len(blocks) == 1:
        for i, ks in enumerate(keys):
            out.append(gtsam.LinearContainerFactor(gtsam.JacobianFactor(ks[0], blocks[0][i], b[i], noise), lin_values))
    elif len(blocks) == 3:
        B0, B1, B2 = blocks
        for i, ks in enumerate(keys):
            jf = gtsam.JacobianFactor(ks[0], B0[i], ks[1], B1[i], ks[2], B2[i], b[i], noise)
            out.append(gtsam.LinearContainerFactor(jf, lin_values))
    else:
        out = [whitened_linear_factor(ks, [B[i] for B in blocks], -b[i], np.eye(b.shape[1]), lin_values)
               for i, ks in enumerate(keys)]
    return out


def stacked_linear_factors(keys, blocks: list, b: np.ndarray, lin_values: gtsam.Values, starts) -> list:
    """:func:`linear_factors` (three blocks) with the rows of each run of systems stacked into one
    factor: run r is systems ``starts[r]`` up to ``starts[r + 1]`` (the last up to M), which share
    their keys (``keys[starts[r]]``). The same Gaussian in fewer factors."""
    m = b.shape[1]
    keys = keys.tolist() if isinstance(keys, np.ndarray) else keys
    B0, B1, B2 = blocks
    bounds = np.append(np.asarray(starts, int), b.shape[0]).tolist()
    out = []
    for s0, s1 in zip(bounds[:-1], bounds[1:]):
        ks = keys[s0]
        if s1 - s0 == 1:
            jf = gtsam.JacobianFactor(ks[0], B0[s0], ks[1], B1[s0], ks[2], B2[s0], b[s0], unit_noise(m))
        else:
            n = (s1 - s0) * m
            jf = gtsam.JacobianFactor(ks[0], B0[s0:s1].reshape(n, -1), ks[1], B1[s0:s1].reshape(n, -1),
                                      ks[2], B2[s0:s1].reshape(n, -1), b[s0:s1].reshape(n), unit_noise(n))
        out.append(gtsam.LinearContainerFactor(jf, lin_values))
    return out


def stacked_rows_factors(keys, rows, lin_values: gtsam.Values, starts) -> list:
    """:func:`stacked_linear_factors` from :func:`slam_whitened_rows_few`'s per-system rows
    (``rows[i]`` = three nine-float blocks and three right-hand sides): run r is systems
    ``starts[r]`` up to ``starts[r + 1]`` (the last up to len(rows)), which share their keys."""
    bounds = list(starts) + [len(rows)]
    out = []
    jf, lcf = gtsam.JacobianFactor, gtsam.LinearContainerFactor
    for s0, s1 in zip(bounds[:-1], bounds[1:]):
        k0, k1, k2 = keys[s0]
        n = 3 * (s1 - s0)
        run = rows[s0:s1]
        blocks = [np.array([r[j] for r in run]).reshape(n, 3) for j in range(3)]
        b = np.array([r[3] for r in run]).reshape(n)
        out.append(lcf(jf(k0, blocks[0], k1, blocks[1], k2, blocks[2], b, unit_noise(n)), lin_values))
    return out


def whitened_linear_factors(keys: np.ndarray, jacobians: list, r0: np.ndarray, sqrt_info: np.ndarray,
                            lin_values: gtsam.Values) -> list:
    """:func:`whitened_linear_factor` for M factors at once (the whitening in one numpy pass):
    ``keys`` (M, n) ints (an array or nested lists), ``jacobians`` n arrays (M, m, d), ``r0`` (M, m), ``sqrt_info`` (M, m, m);
    ``lin_values`` holds every key (each factor copies its own)."""
    W = np.asarray(sqrt_info, float)
    if W.shape[1:] == (1, 1):  # a scalar whitening (the heading factor): the same products, fewer calls
        w1 = W[:, 0]
        b = -(w1 * np.asarray(r0, float).reshape(len(W), 1))
        As = [w1[:, :, None] * J for J in jacobians]
    else:
        b = -np.einsum("kij,kj->ki", W, np.asarray(r0, float).reshape(len(W), -1))
        As = [W @ J for J in jacobians]
    return linear_factors(keys, As, b, lin_values)
