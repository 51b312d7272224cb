/* The compiled implementation of the thesis's AHRS EKF and fusion models (C, loaded by
 * kalman_baseline/kernels.py through ctypes; built by pip at install, or at first use from a
 * source tree: kernels.py says which).
 *
 * Each function is the scalar transcription of one piece of the numpy reference, named in its
 * comment: kalman_baseline.ahrs_ekf.AhrsEkf (3.37-3.42) and the reference path of
 * kalman_baseline.fusion.run_fusion (4.3-4.12). The reference stays the readable statement of
 * the equations; tests/test_kernels.py and tests/test_fusion_fast.py hold the two equal on
 * non-uniform time steps, gaps, missing components and every option.
 *
 * Conventions: every matrix is row-major double with a leading dimension of 7 (a 7x7 buffer
 * serves every size up to 7x7) unless its parameter says otherwise (the 3x3 noise matrices and
 * rotation covariances: ld 3); norm_mode 0 project, 1 renormalize, 2 none (ahrs_ekf.NORM_MODES).
 * A singular innovation covariance makes the entry points return FGK_SINGULAR (the reference's
 * np.linalg.solve raises LinAlgError there: kernels.py raises it too).
 *
 * No FMA contraction (-ffp-contract=off at build time): the sums are those of the reference's
 * order, so that the two agree to rounding.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define FGK_OK 0
#define FGK_SINGULAR 1

#define PI 3.141592653589793238462643383279502884 /* np.pi, rounded to the same double */
#define DEG2RAD (PI / 180.0) /* the thesis's k: deg/s -> rad/s */
#define E7(A, i, j) ((A)[(i) * 7 + (j)])
/* the fixed-size algebra inlined where its sizes are constants, so that its loops unroll */
#if defined(__GNUC__)
#define FGK_INLINE static inline __attribute__((always_inline))
#else
#define FGK_INLINE static inline
#endif

/* scratch matrices of one workspace (12 of 7x7) and vectors (6 of 7): kernels.WORK_SIZE */
enum { W_A, W_J, W_T, W_T2, W_PHT, W_S, W_KG, W_HU, W_RU, W_A1, W_A2, W_P12, N_WORK };
enum { V_H, V_ZU, V_HU, V_NU, V_WRAP, V_Y, N_VEC };

typedef struct {
    double m[N_WORK][49];
    double v[N_VEC][7];
} Work;

/* ============================================================================================
 * small dense algebra */

static void mm(const double *A, const double *B, double *C, int n, int k, int m)
{ /* C[:n, :m] = A[:n, :k] @ B[:k, :m] */
    for (int a = 0; a < n; a++)
        for (int b = 0; b < m; b++) {
            double acc = 0.0;
            for (int c = 0; c < k; c++) acc += E7(A, a, c) * E7(B, c, b);
            E7(C, a, b) = acc;
        }
}

static void mmt(const double *A, const double *B, double *C, int n, int k, int m)
{ /* C[:n, :m] = A[:n, :k] @ B[:m, :k]^T */
    for (int a = 0; a < n; a++)
        for (int b = 0; b < m; b++) {
            double acc = 0.0;
            for (int c = 0; c < k; c++) acc += E7(A, a, c) * E7(B, b, c);
            E7(C, a, b) = acc;
        }
}

static void sandwich(const double *A, const double *P, double *T, double *out, int n, int k)
{ /* out[:n, :n] = A[:n, :k] P[:k, :k] A[:n, :k]^T (T scratch, n x k) */
    mm(A, P, T, n, k, k);
    mmt(T, A, out, n, k, n);
}

static void sandwich2(const double *A, const double *P, const double *B, double *T, double *out,
                      int n, int k, int m)
{ /* out[:n, :m] = A[:n, :k] P[:k, :k] B[:m, :k]^T */
    mm(A, P, T, n, k, k);
    mmt(T, B, out, n, k, m);
}

static void symmetrize(double *P, int n)
{
    for (int a = 0; a < n; a++)
        for (int b = a + 1; b < n; b++) {
            double v = 0.5 * (E7(P, a, b) + E7(P, b, a));
            E7(P, a, b) = v;
            E7(P, b, a) = v;
        }
}

static void copy_mat(const double *src, double *dst, int n, int m)
{
    for (int a = 0; a < n; a++)
        for (int b = 0; b < m; b++) E7(dst, a, b) = E7(src, a, b);
}

static void eye(double *M, int n)
{
    for (int a = 0; a < n; a++)
        for (int b = 0; b < n; b++) E7(M, a, b) = a == b ? 1.0 : 0.0;
}

FGK_INLINE int cholesky(const double *S, double *L, int n)
{ /* L (lower) with L L^T = S[:n, :n] from its lower triangle; 0 when S is not > 0 */
    for (int j = 0; j < n; j++) {
        double d = E7(S, j, j);
        for (int k = 0; k < j; k++) d -= E7(L, j, k) * E7(L, j, k);
        if (!(d > 0.0)) return 0;
        E7(L, j, j) = sqrt(d);
        double inv = 1.0 / E7(L, j, j);
        for (int i = j + 1; i < n; i++) {
            double v = E7(S, i, j);
            for (int k = 0; k < j; k++) v -= E7(L, i, k) * E7(L, j, k);
            E7(L, i, j) = v * inv;
        }
        for (int i = 0; i < j; i++) E7(L, i, j) = 0.0;
    }
    return 1;
}

FGK_INLINE void chol_solve_rows(const double *L, double *B, int n, int m)
{ /* B[:m, :n] <- B[:m, :n] S^-1 (S = L L^T), row by row: the gain P H^T S^-1 (n divisions,
   * not 2 n m: a division costs ~10 multiplications) */
    double inv[7];
    for (int i = 0; i < n; i++) inv[i] = 1.0 / E7(L, i, i);
    for (int r = 0; r < m; r++) {
        for (int i = 0; i < n; i++) { /* forward: L y = b */
            double v = E7(B, r, i);
            for (int k = 0; k < i; k++) v -= E7(L, i, k) * E7(B, r, k);
            E7(B, r, i) = v * inv[i];
        }
        for (int i = n - 1; i >= 0; i--) { /* back: L^T x = y */
            double v = E7(B, r, i);
            for (int k = i + 1; k < n; k++) v -= E7(L, k, i) * E7(B, r, k);
            E7(B, r, i) = v * inv[i];
        }
    }
}

static int gauss_solve_rows(const double *S, double *B, int n, int m)
{ /* B[r, :n] <- (S^-1 B[r, :n]^T)^T for the m rows, Gaussian elimination with partial pivoting
   * (LAPACK's getrf/getrs, what the reference's np.linalg.solve calls): the path for an S that
   * is not positive definite. FGK_SINGULAR on a singular S, where np.linalg.solve raises. */
    double A[49], X[49];
    for (int a = 0; a < n; a++) {
        for (int b = 0; b < n; b++) E7(A, a, b) = E7(S, a, b);
        for (int r = 0; r < m; r++) E7(X, a, r) = E7(B, r, a);
    }
    for (int j = 0; j < n; j++) {
        int p = j;
        double big = fabs(E7(A, j, j));
        for (int i = j + 1; i < n; i++)
            if (fabs(E7(A, i, j)) > big) {
                big = fabs(E7(A, i, j));
                p = i;
            }
        if (E7(A, p, j) == 0.0) return FGK_SINGULAR;
        if (p != j) {
            for (int b = 0; b < n; b++) {
                double t = E7(A, j, b);
                E7(A, j, b) = E7(A, p, b);
                E7(A, p, b) = t;
            }
            for (int r = 0; r < m; r++) {
                double t = E7(X, j, r);
                E7(X, j, r) = E7(X, p, r);
                E7(X, p, r) = t;
            }
        }
        for (int i = j + 1; i < n; i++) {
            double f = E7(A, i, j) / E7(A, j, j);
            for (int b = j + 1; b < n; b++) E7(A, i, b) -= f * E7(A, j, b);
            for (int r = 0; r < m; r++) E7(X, i, r) -= f * E7(X, j, r);
        }
    }
    for (int r = 0; r < m; r++) {
        for (int i = n - 1; i >= 0; i--) {
            double v = E7(X, i, r);
            for (int k = i + 1; k < n; k++) v -= E7(A, i, k) * E7(X, k, r);
            E7(X, i, r) = v / E7(A, i, i);
        }
        for (int a = 0; a < n; a++) E7(B, r, a) = E7(X, a, r);
    }
    return FGK_OK;
}

FGK_INLINE int solve_rows(const double *S, const double *L, int have_l, double *B, int n, int m)
{ /* chol_solve_rows with the factor L when the Cholesky succeeded, else gauss_solve_rows on S */
    if (have_l) {
        chol_solve_rows(L, B, n, m);
        return FGK_OK;
    }
    return gauss_solve_rows(S, B, n, m);
}

FGK_INLINE int jacobi_angle(const double *M, int p, int q, double *c_out, double *s_out)
{ /* eigh_jacobi's rotation of (p, q): 0 when M_pq is zero (no rotation) */
    double apq = E7(M, p, q);
    if (apq == 0.0) return 0;
    double theta = (E7(M, q, q) - E7(M, p, p)) / (2.0 * apq);
    /* a small rotation (|theta| > 1e8, the sweeps after the first from a nearby basis):
     * sqrt(theta^2 + 1) is |theta| and c = 1/sqrt(t^2 + 1) is 1 in double, so two
     * square roots and a division fewer */
    double t = fabs(theta) > 1e8 ? 0.5 / theta
                                 : (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
    double c = fabs(t) < 1e-8 ? 1.0 : 1.0 / sqrt(t * t + 1.0);
    *c_out = c, *s_out = t * c;
    return 1;
}

FGK_INLINE void jacobi_rotate(double *M, double *V, int p, int q, double c, double s, int n)
{ /* eigh_jacobi's update of M (columns, then rows p, q) and V (columns p, q) */
    for (int k = 0; k < n; k++) {
        double mkp = E7(M, k, p), mkq = E7(M, k, q);
        E7(M, k, p) = c * mkp - s * mkq;
        E7(M, k, q) = s * mkp + c * mkq;
    }
    for (int k = 0; k < n; k++) {
        double mpk = E7(M, p, k), mqk = E7(M, q, k);
        E7(M, p, k) = c * mpk - s * mqk;
        E7(M, q, k) = s * mpk + c * mqk;
    }
    for (int k = 0; k < n; k++) {
        double vkp = E7(V, k, p), vkq = E7(V, k, q);
        E7(V, k, p) = c * vkp - s * vkq;
        E7(V, k, q) = s * vkp + c * vkq;
    }
}

FGK_INLINE int jacobi_converged(const double *M, int n)
{ /* eigh_jacobi's stopping rule */
    double off = 0.0, scale = 0.0;
    for (int a = 0; a < n; a++) {
        scale += E7(M, a, a) * E7(M, a, a);
        for (int b = a + 1; b < n; b++) off += E7(M, a, b) * E7(M, a, b);
    }
    return off <= 1e-36 * scale || off == 0.0;
}

static void eigh_jacobi(double *M, double *w, double *V, int n)
{ /* M[:n, :n] (overwritten) = V diag(w) V^T by cyclic Jacobi rotations (np.linalg.eigh) */
    eye(V, n);
    for (int it = 0; it < 100; it++) {
        if (jacobi_converged(M, n)) break;
        for (int p = 0; p < n - 1; p++)
            for (int q = p + 1; q < n; q++) {
                double c, s;
                if (jacobi_angle(M, p, q, &c, &s)) jacobi_rotate(M, V, p, q, c, s, n);
            }
    }
    for (int a = 0; a < n; a++) w[a] = E7(M, a, a);
}

static void eigh_jacobi_pair(double *M1, double *w1, double *V1, double *M2, double *w2, double *V2)
{ /* eigh_jacobi of two independent 6x6 matrices in lockstep (each matrix's rotations and sums
   * its own call's): a rotation's angle is a dependent chain of divisions and square roots, and
   * the two chains overlap. V1, V2 (in) the bases M1, M2 are expressed in, (out) rotated by the
   * same rotations: V M V^T on the way in is V' diag(w) V'^T on the way out */
    const int n = 6;
    int done1 = 0, done2 = 0;
    for (int it = 0; it < 100; it++) {
        done1 = done1 || jacobi_converged(M1, n);
        done2 = done2 || jacobi_converged(M2, n);
        if (done1 && done2) break;
        for (int p = 0; p < n - 1; p++)
            for (int q = p + 1; q < n; q++) {
                double c1 = 1.0, s1 = 0.0, c2 = 1.0, s2 = 0.0;
                int r1 = !done1 && jacobi_angle(M1, p, q, &c1, &s1);
                int r2 = !done2 && jacobi_angle(M2, p, q, &c2, &s2);
                if (r1) jacobi_rotate(M1, V1, p, q, c1, s1, n);
                if (r2) jacobi_rotate(M2, V2, p, q, c2, s2, n);
            }
    }
    for (int a = 0; a < n; a++) w1[a] = E7(M1, a, a), w2[a] = E7(M2, a, a);
}

static void from_eig(const double *V, const double *f, double *out, int n)
{ /* out = V diag(f) V^T */
    for (int a = 0; a < n; a++)
        for (int b = 0; b < n; b++) {
            double acc = 0.0;
            for (int k = 0; k < n; k++) acc += E7(V, a, k) * f[k] * E7(V, b, k);
            E7(out, a, b) = acc;
        }
}

static double py_mod(double x, double y)
{ /* Python's float %: the sign of the divisor */
    double r = fmod(x, y);
    if (r != 0.0) {
        if ((y < 0) != (r < 0)) r += y;
    } else {
        r = copysign(0.0, y);
    }
    return r;
}

static double wrap(double a)
{ /* to (-pi, pi] (ahrs_ekf._wrap), bit for bit; the modulo only when it changes something */
    double b = -a + PI;
    if (b >= 0.0 && b < 2.0 * PI) return -(b - PI);
    return -(py_mod(b, 2.0 * PI) - PI);
}

static double fmax_py(double a, double b) { return b > a ? b : a; } /* Python's max(a, b) */
static double fmin_py(double a, double b) { return b < a ? b : a; } /* Python's min(a, b) */

/* ============================================================================================
 * quaternions (kalman_baseline.quaternion) */

static void qmul(const double *p, const double *q, double *out)
{ /* out = p (x) q (3.10); out may not alias p or q */
    out[0] = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3];
    out[1] = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2];
    out[2] = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1];
    out[3] = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0];
}

static void xi_into(const double *q, double *X, int r0, int c0, double f)
{ /* X[r0:r0+4, c0:c0+3] = f Xi(q) (ahrs_ekf.xi_matrix: Omega(u) q = Xi(q) u) */
    double qs = q[0], qx = q[1], qy = q[2], qz = q[3];
    E7(X, r0, c0) = -f * qx, E7(X, r0, c0 + 1) = -f * qy, E7(X, r0, c0 + 2) = -f * qz;
    E7(X, r0 + 1, c0) = f * qs, E7(X, r0 + 1, c0 + 1) = -f * qz, E7(X, r0 + 1, c0 + 2) = f * qy;
    E7(X, r0 + 2, c0) = f * qz, E7(X, r0 + 2, c0 + 1) = f * qs, E7(X, r0 + 2, c0 + 2) = -f * qx;
    E7(X, r0 + 3, c0) = -f * qy, E7(X, r0 + 3, c0 + 1) = f * qx, E7(X, r0 + 3, c0 + 2) = f * qs;
}

static void qlog(const double *q, double *out)
{ /* rotation vector of q/|q| (quaternion.log, the shorter way round) */
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    double sg = q[0] >= 0 ? 1.0 : -1.0;
    double w = sg * q[0] / n, x = sg * q[1] / n, y = sg * q[2] / n, z = sg * q[3] / n;
    double s = sqrt(x * x + y * y + z * z);
    double k = s > 1e-12 ? 2.0 * atan2(s, w) / s : 2.0 / fmax_py(w, 1e-300);
    out[0] = k * x, out[1] = k * y, out[2] = k * z;
}

static void qexp(const double *v, double *out)
{ /* quaternion.exp_rotvec (3.25-3.28), the series of sin(s/2)/s below 1e-6 */
    double s = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    double a = s > 1e-6 ? sin(0.5 * s) / s : 0.5 - s * s / 48.0;
    out[0] = cos(0.5 * s);
    out[1] = a * v[0], out[2] = a * v[1], out[3] = a * v[2];
}

/* ============================================================================================
 * the EKF (kalman_baseline.ahrs_ekf: AhrsEkf.predict / update / update_general / normalize) */

static void normalize(double *x, double *P, int norm_mode, double *J)
{ /* AhrsEkf.normalize in place. "project": q <- q/|q|, P <- J P J^T with J = blkdiag(I3, M),
   * M = (I - q q^T)/|q| (q the normalised quaternion) written out by its structure: with
   * v = P_bq q, u = P_qq q, s = q^T u, P_bq <- (P_bq - v q^T)/|q| and
   * P_qq <- (P_qq - q u^T - u q^T + s q q^T)/|q|^2, symmetric by construction (P symmetric in,
   * as the filter keeps it). J (when not NULL) <- that Jacobian, the identity for the other modes. */
    if (J) eye(J, 7);
    if (norm_mode == 2) return;
    double n = sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6]);
    for (int a = 3; a < 7; a++) x[a] /= n;
    if (norm_mode == 1) return;
    const double *q = x + 3, inv_n = 1.0 / n;
    if (J)
        for (int a = 0; a < 4; a++)
            for (int b = 0; b < 4; b++) E7(J, 3 + a, 3 + b) = ((a == b ? 1.0 : 0.0) - q[a] * q[b]) / n;
    for (int i = 0; i < 3; i++) {
        double *r = P + 7 * i + 3;
        double v = r[0] * q[0] + r[1] * q[1] + r[2] * q[2] + r[3] * q[3];
        for (int b = 0; b < 4; b++) {
            double e = (r[b] - v * q[b]) * inv_n;
            r[b] = e;
            E7(P, 3 + b, i) = e;
        }
    }
    double u[4];
    for (int a = 0; a < 4; a++)
        u[a] = E7(P, 3 + a, 3) * q[0] + E7(P, 3 + a, 4) * q[1] + E7(P, 3 + a, 5) * q[2] + E7(P, 3 + a, 6) * q[3];
    double s = q[0] * u[0] + q[1] * u[1] + q[2] * u[2] + q[3] * u[3];
    double inv_n2 = inv_n * inv_n;
    for (int a = 0; a < 4; a++)
        for (int b = a; b < 4; b++) {
            double e = (E7(P, 3 + a, 3 + b) - q[a] * u[b] - u[a] * q[b] + s * q[a] * q[b]) * inv_n2;
            E7(P, 3 + a, 3 + b) = e;
            E7(P, 3 + b, 3 + a) = e;
        }
}

static void propagate_cov(double *P, const double B[4][3], const double F[4][4])
{ /* P <- A P A^T for A = [[I3, 0], [B, F]] (3.39's A: the bias rows are the identity): with
   * T = A[3:] P (4x7), P_qb <- T[:, :3], P_qq <- T[:, :3] B^T + T[:, 3:] F^T (its upper triangle,
   * mirrored), P_bb unchanged */
    double T[4][7];
    for (int a = 0; a < 4; a++)
        for (int c = 0; c < 7; c++)
            T[a][c] = B[a][0] * E7(P, 0, c) + B[a][1] * E7(P, 1, c) + B[a][2] * E7(P, 2, c)
                      + F[a][0] * E7(P, 3, c) + F[a][1] * E7(P, 4, c) + F[a][2] * E7(P, 5, c)
                      + F[a][3] * E7(P, 6, c);
    for (int a = 0; a < 4; a++) {
        for (int b = a; b < 4; b++) {
            double e = T[a][0] * B[b][0] + T[a][1] * B[b][1] + T[a][2] * B[b][2] + T[a][3] * F[b][0]
                       + T[a][4] * F[b][1] + T[a][5] * F[b][2] + T[a][6] * F[b][3];
            E7(P, 3 + a, 3 + b) = e;
            E7(P, 3 + b, 3 + a) = e;
        }
        for (int i = 0; i < 3; i++) {
            E7(P, 3 + a, i) = T[a][i];
            E7(P, i, 3 + a) = T[a][i];
        }
    }
}

static void predict(double *x, double *P, const double *gyr, double dt, const double *Q0, int exact,
                    int norm_mode, int qgyro, const double *gvar, Work *w, int want_maps)
{ /* AhrsEkf.predict in place: f and A of (3.37) (or the exact step 3.24 with A from
   * exp_jacobian), P <- A P A^T + Q (3.39; its quaternion block G Sigma_w G^T, G = 1/2 k dt Xi(q),
   * when qgyro), then the normalisation. A = [[I3, 0], [B, F]] is kept as its two blocks;
   * want_maps: A in W_A and the normalisation Jacobian in W_J (fusion.py's 4.9). */
    double B[4][3], F[4][4];
    double wx = DEG2RAD * (gyr[0] - x[0]), wy = DEG2RAD * (gyr[1] - x[1]), wz = DEG2RAD * (gyr[2] - x[2]);
    double qs = x[3], qx = x[4], qy = x[5], qz = x[6];
    if (exact) {
        double sx = wx * dt, sy = wy * dt, sz = wz * dt;
        double sg = sqrt(sx * sx + sy * sy + sz * sz);
        double as_r = sg > 1e-6 ? sin(0.5 * sg) / sg : 0.5 - sg * sg / 48.0; /* exp_rotvec */
        double r0 = cos(0.5 * sg), r1 = as_r * sx, r2 = as_r * sy, r3 = as_r * sz;
        x[3] = qs * r0 - qx * r1 - qy * r2 - qz * r3;
        x[4] = qs * r1 + qx * r0 + qy * r3 - qz * r2;
        x[5] = qs * r2 - qx * r3 + qy * r0 + qz * r1;
        x[6] = qs * r3 + qx * r2 - qy * r1 + qz * r0;
        /* dq/dq = P(r), the right-product matrix */
        F[0][0] = r0, F[0][1] = -r1, F[0][2] = -r2, F[0][3] = -r3;
        F[1][0] = r1, F[1][1] = r0, F[1][2] = r3, F[1][3] = -r2;
        F[2][0] = r2, F[2][1] = -r3, F[2][2] = r0, F[2][3] = r1;
        F[3][0] = r3, F[3][1] = r2, F[3][2] = -r1, F[3][3] = r0;
        /* dq/db = -k dt Q(q) dr/dsigma (exp_jacobian, its series below 1e-4) */
        double a, das;
        if (sg > 1e-4) {
            a = sin(0.5 * sg) / sg;
            das = (0.5 * cos(0.5 * sg) * sg - sin(0.5 * sg)) / (sg * sg * sg);
        } else {
            a = 0.5 - sg * sg / 48.0;
            das = -1.0 / 24.0 + sg * sg / 960.0;
        }
        double sv[3] = {sx, sy, sz};
        for (int c = 0; c < 3; c++) {
            double d0 = -0.5 * a * sv[c];
            double d1 = das * sx * sv[c] + (c == 0 ? a : 0.0);
            double d2 = das * sy * sv[c] + (c == 1 ? a : 0.0);
            double d3 = das * sz * sv[c] + (c == 2 ? a : 0.0);
            double f = -DEG2RAD * dt;
            B[0][c] = f * (qs * d0 - qx * d1 - qy * d2 - qz * d3);
            B[1][c] = f * (qx * d0 + qs * d1 - qz * d2 + qy * d3);
            B[2][c] = f * (qy * d0 + qz * d1 + qs * d2 - qx * d3);
            B[3][c] = f * (qz * d0 - qy * d1 + qx * d2 + qs * d3);
        }
    } else {
        /* (3.37): q + 1/2 dt Omega(w) q, Omega of (3.20); dq/dq = I + 1/2 dt Omega(w); dq/db = -1/2 k dt Xi(q) */
        double hx = 0.5 * dt * wx, hy = 0.5 * dt * wy, hz = 0.5 * dt * wz;
        x[3] = qs - hx * qx - hy * qy - hz * qz;
        x[4] = qx + hx * qs + hz * qy - hy * qz;
        x[5] = qy + hy * qs - hz * qx + hx * qz;
        x[6] = qz + hz * qs + hy * qx - hx * qy;
        F[0][0] = 1.0, F[0][1] = -hx, F[0][2] = -hy, F[0][3] = -hz;
        F[1][0] = hx, F[1][1] = 1.0, F[1][2] = hz, F[1][3] = -hy;
        F[2][0] = hy, F[2][1] = -hz, F[2][2] = 1.0, F[2][3] = hx;
        F[3][0] = hz, F[3][1] = hy, F[3][2] = -hx, F[3][3] = 1.0;
        double f = -0.5 * DEG2RAD * dt;
        B[0][0] = -f * qx, B[0][1] = -f * qy, B[0][2] = -f * qz;
        B[1][0] = f * qs, B[1][1] = -f * qz, B[1][2] = f * qy;
        B[2][0] = f * qz, B[2][1] = f * qs, B[2][2] = -f * qx;
        B[3][0] = -f * qy, B[3][1] = f * qx, B[3][2] = f * qs;
    }
    if (want_maps) {
        double *A = w->m[W_A];
        eye(A, 7);
        for (int a = 0; a < 4; a++) {
            for (int c = 0; c < 3; c++) E7(A, 3 + a, c) = B[a][c];
            for (int c = 0; c < 4; c++) E7(A, 3 + a, 3 + c) = F[a][c];
        }
    }
    propagate_cov(P, B, F);
    for (int a = 0; a < 7; a++)
        for (int b = 0; b < 7; b++)
            if (!(qgyro && a >= 3 && b >= 3)) E7(P, a, b) += E7(Q0, a, b); /* that block: G Sigma G^T */
    if (qgyro) { /* Q's quaternion block replaced by G Sigma_w G^T at the prior quaternion */
        double f = 0.5 * DEG2RAD * dt;
        double Xi[4][3] = {{-qx, -qy, -qz}, {qs, -qz, qy}, {qz, qs, -qx}, {-qy, qx, qs}};
        for (int a = 0; a < 4; a++)
            for (int b = a; b < 4; b++) {
                double acc = 0.0;
                for (int m = 0; m < 3; m++) acc += Xi[a][m] * gvar[m] * Xi[b][m];
                E7(P, 3 + a, 3 + b) += f * f * acc;
                if (b != a) E7(P, 3 + b, 3 + a) += f * f * acc;
            }
    }
    normalize(x, P, norm_mode, want_maps ? w->m[W_J] : NULL);
}

static void measure(const double *x, int inv_pitch, double *h, double *H)
{ /* h (3.40) and H (3.41, the dpsi/dqx erratum corrected) at x: ahrs_ekf.measurement and
   * measurement_jacobian. H's bias columns are zero. */
    double x4 = x[3], x5 = x[4], x6 = x[5], x7 = x[6];
    double c33 = x4 * x4 - x5 * x5 - x6 * x6 + x7 * x7;
    double c32 = 2.0 * (x6 * x7 + x4 * x5);
    double c11 = x4 * x4 + x5 * x5 - x6 * x6 - x7 * x7;
    double c21 = 2.0 * (x5 * x6 + x4 * x7);
    double s = 2.0 * (x4 * x6 - x5 * x7);
    double n2 = x4 * x4 + x5 * x5 + x6 * x6 + x7 * x7;
    double u = inv_pitch ? s / n2 : s;
    h[0] = atan2(c32, c33);
    h[1] = asin(fmin_py(1.0, fmax_py(-1.0, u)));
    h[2] = atan2(c21, c11);
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 7; b++) E7(H, a, b) = 0.0;
    /* one reciprocal per row instead of four divisions (a division costs ~10 multiplications) */
    double d1 = 1.0 / (c33 * c33 + c32 * c32);
    E7(H, 0, 3) = (2 * x5 * c33 - 2 * x4 * c32) * d1;
    E7(H, 0, 4) = (2 * x4 * c33 + 2 * x5 * c32) * d1;
    E7(H, 0, 5) = (2 * x7 * c33 + 2 * x6 * c32) * d1;
    E7(H, 0, 6) = (2 * x6 * c33 - 2 * x7 * c32) * d1;
    double rt = 1.0 / sqrt(fmax_py(1e-300, 1.0 - u * u)), n4 = 1.0 / (n2 * n2);
    double ds0 = 2 * x6, ds1 = -2 * x7, ds2 = 2 * x4, ds3 = -2 * x5;
    if (inv_pitch) {
        E7(H, 1, 3) = (ds0 * n2 - s * 2 * x4) * n4 * rt;
        E7(H, 1, 4) = (ds1 * n2 - s * 2 * x5) * n4 * rt;
        E7(H, 1, 5) = (ds2 * n2 - s * 2 * x6) * n4 * rt;
        E7(H, 1, 6) = (ds3 * n2 - s * 2 * x7) * n4 * rt;
    } else {
        E7(H, 1, 3) = ds0 * rt, E7(H, 1, 4) = ds1 * rt, E7(H, 1, 5) = ds2 * rt, E7(H, 1, 6) = ds3 * rt;
    }
    double d3 = 1.0 / (c11 * c11 + c21 * c21);
    E7(H, 2, 3) = (2 * x7 * c11 - 2 * x4 * c21) * d3;
    E7(H, 2, 4) = (2 * x6 * c11 - 2 * x5 * c21) * d3; /* corrected (erratum) */
    E7(H, 2, 5) = (2 * x5 * c11 + 2 * x6 * c21) * d3;
    E7(H, 2, 6) = (2 * x4 * c11 + 2 * x7 * c21) * d3;
}

static int select_rows(const double *x, const double *z, const double *R /* ld 3 */, int inv_pitch,
                       int row0, Work *w)
{ /* fusion._ekf_pair_gain: z's three components, with h, H, R at x, appended at rows row0..row0+2
   * of the stacked (zu, hu, Hu, Ru, wrap) in the workspace; R's cross terms with earlier rows
   * left zero (blkdiag, 4.4). Returns the new row count (row0 + 3). Roll and yaw (atan2) are
   * wrapped (wrap flag 1). A component that is not measured (not finite) is a padded row: H
   * and the innovation zero, R the identity on it and zero across (wrap flag -1), which the
   * update's algebra carries as exact zeros (Cholesky, solves, gain, P), so the result is the
   * update with that row left out, bit for bit, and every update has a fixed size the
   * compiler unrolls (3, or 6 stacked). */
    double *Hu = w->m[W_HU], *Ru = w->m[W_RU], *H = w->m[W_T2];
    double *h = w->v[V_H], *zu = w->v[V_ZU], *hu = w->v[V_HU], *wrapf = w->v[V_WRAP];
    measure(x, inv_pitch, h, H);
    for (int i = 0; i < 3; i++) {
        int m = row0 + i, used = isfinite(z[i]);
        zu[m] = used ? z[i] : 0.0, hu[m] = used ? h[i] : 0.0;
        wrapf[m] = !used ? -1.0 : i != 1 ? 1.0 : 0.0;
        for (int b = 0; b < 7; b++) E7(Hu, m, b) = used ? E7(H, i, b) : 0.0;
        for (int j = 0; j < 3; j++)
            E7(Ru, m, row0 + j) = used && isfinite(z[j]) ? R[i * 3 + j] : (i == j ? 1.0 : 0.0);
        for (int b = 0; b < row0; b++) {
            E7(Ru, m, b) = 0.0;
            E7(Ru, b, m) = 0.0;
        }
    }
    return row0 + 3;
}

FGK_INLINE int update_m(double *x, double *P, const int m, int norm_mode, double gate, int inflate, int reset,
                        int *rejects, int want_a, Work *w, double *nis_out, int *applied)
{ /* update_rows for m rows, inlined where m is a constant (3, 6) so that its loops unroll */
    double *Hu = w->m[W_HU], *Ru = w->m[W_RU], *PHt = w->m[W_PHT], *S = w->m[W_S], *Kg = w->m[W_KG];
    double *T = w->m[W_T], *A1 = w->m[W_A1], *L = w->m[W_T2];
    double *zu = w->v[V_ZU], *hu = w->v[V_HU], *wrapf = w->v[V_WRAP], *nu = w->v[V_NU], *y = w->v[V_Y];
    if (want_a) eye(A1, 7);
    *applied = 0;
    int used = 0;
    for (int a = 0; a < m; a++) used += wrapf[a] >= 0.0;
    if (used == 0) {
        *nis_out = NAN;
        return FGK_OK;
    }
    for (int a = 0; a < m; a++) {
        double d = zu[a] - hu[a];
        nu[a] = wrapf[a] > 0.0 ? wrap(d) : d;
    }
    /* P H^T (7 x m) and S = H P H^T + R over H's quaternion columns (3.41: zero on the biases) */
    for (int a = 0; a < 7; a++)
        for (int b = 0; b < m; b++)
            E7(PHt, a, b) = E7(P, a, 3) * E7(Hu, b, 3) + E7(P, a, 4) * E7(Hu, b, 4)
                            + E7(P, a, 5) * E7(Hu, b, 5) + E7(P, a, 6) * E7(Hu, b, 6);
    for (int a = 0; a < m; a++)
        for (int b = 0; b < m; b++)
            E7(S, a, b) = E7(Hu, a, 3) * E7(PHt, 3, b) + E7(Hu, a, 4) * E7(PHt, 4, b)
                          + E7(Hu, a, 5) * E7(PHt, 5, b) + E7(Hu, a, 6) * E7(PHt, 6, b) + E7(Ru, a, b);
    /* S > 0 in a consistent filter: Cholesky; otherwise the reference's np.linalg.solve still
     * solves or raises, and so does gauss_solve_rows */
    int have_l = cholesky(S, L, m);
    double *Y = T; /* S^-1 nu as a row */
    for (int a = 0; a < m; a++) E7(Y, 0, a) = nu[a];
    if (solve_rows(S, L, have_l, Y, m, 1)) return FGK_SINGULAR;
    for (int a = 0; a < m; a++) y[a] = E7(Y, 0, a);
    double nis = 0.0;
    for (int a = 0; a < m; a++) nis += nu[a] * y[a];
    *nis_out = nis;
    if (gate >= 0.0 && nis > gate * used) {
        if (inflate) {
            double f = nis / (gate * used);
            for (int a = 0; a < m; a++)
                for (int b = 0; b < m; b++) E7(S, a, b) += E7(Ru, a, b) * (f - 1.0);
            have_l = cholesky(S, L, m);
        } else if (reset < 0 || *rejects < reset) {
            *rejects += 1;
            return FGK_OK;
        }
    }
    /* K = P H^T S^-1, row by row (S symmetric) */
    copy_mat(PHt, Kg, 7, m);
    if (solve_rows(S, L, have_l, Kg, m, 7)) return FGK_SINGULAR;
    for (int a = 0; a < 7; a++) {
        double acc = 0.0;
        for (int b = 0; b < m; b++) acc += E7(Kg, a, b) * nu[b];
        x[a] += acc;
    }
    /* P <- sym((I - K H) P) = sym(P) - K (P H^T)^T: K (P H^T)^T = P H^T S^-1 H P is symmetric, so
     * its upper triangle, mirrored */
    for (int a = 0; a < 7; a++)
        for (int b = a; b < 7; b++) {
            double acc = 0.0;
            for (int c = 0; c < m; c++) acc += E7(Kg, a, c) * E7(PHt, b, c);
            double e = 0.5 * (E7(P, a, b) + E7(P, b, a)) - acc;
            E7(P, a, b) = e;
            E7(P, b, a) = e;
        }
    double *J = w->m[W_J];
    normalize(x, P, norm_mode, want_a ? J : NULL);
    if (want_a) {
        mm(Kg, Hu, T, 7, m, 7);
        for (int a = 0; a < 7; a++)
            for (int b = 0; b < 7; b++) E7(T, a, b) = (a == b ? 1.0 : 0.0) - E7(T, a, b);
        mm(J, T, A1, 7, 7, 7);
    }
    *applied = 1;
    *rejects = 0;
    return FGK_OK;
}

static int update_rows(double *x, double *P, int m, int norm_mode, double gate, int inflate, int reset,
                       int *rejects, int want_a, Work *w, double *nis_out, int *applied)
{ /* AhrsEkf.update_general on the m stacked rows (select_rows), in place: nu = z - h (wrapped),
   * S = H P H^T + R, NIS = nu^T S^-1 nu, the NIS gate on the rows measured (gate < 0: none;
   * inflate: R scaled by NIS/(gate m), else skipped unless reset >= 0 consecutive rejects were
   * reached), K = P H^T S^-1, x <- x + K nu, P <- sym((I - K H) P) (appendix A), normalisation.
   * want_a: W_A1 <- J (I - K H) (the error-covariance map of 4.9; identity if nothing applied).
   * nu in V_NU. */
    if (m == 3) return update_m(x, P, 3, norm_mode, gate, inflate, reset, rejects, want_a, w, nis_out, applied);
    if (m == 6) return update_m(x, P, 6, norm_mode, gate, inflate, reset, rejects, want_a, w, nis_out, applied);
    return update_m(x, P, m, norm_mode, gate, inflate, reset, rejects, want_a, w, nis_out, applied);
}

static void rotation_cov(const double *x, const double *P, double *out /* 3x3, ld 3 */)
{ /* AhrsEkf.rotation_cov: G P_q G^T at the normalised q, G = 2 [-q_v, qs I - [q_v]x] */
    double n = sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6]);
    double qs = x[3] / n, qx = x[4] / n, qy = x[5] / n, qz = x[6] / n;
    double G[3][4] = {{-2 * qx, 2 * qs, 2 * qz, -2 * qy},
                      {-2 * qy, -2 * qz, 2 * qs, 2 * qx},
                      {-2 * qz, 2 * qy, -2 * qx, 2 * qs}};
    double GP[3][4]; /* G P_q, then (G P_q) G^T's upper triangle, mirrored */
    for (int a = 0; a < 3; a++)
        for (int c = 0; c < 4; c++)
            GP[a][c] = G[a][0] * E7(P, 3, 3 + c) + G[a][1] * E7(P, 4, 3 + c) + G[a][2] * E7(P, 5, 3 + c)
                       + G[a][3] * E7(P, 6, 3 + c);
    for (int a = 0; a < 3; a++)
        for (int b = a; b < 3; b++) {
            double e = GP[a][0] * G[b][0] + GP[a][1] * G[b][1] + GP[a][2] * G[b][2] + GP[a][3] * G[b][3];
            out[a * 3 + b] = e;
            out[b * 3 + a] = e;
        }
}

/* ============================================================================================
 * the fusion models (kalman_baseline.fusion's reference path of run_fusion) */

static void error_vec(const double *x, const double *q_ref, double *e)
{ /* fusion.to_error_state's e = [b, Log(q_ref* (x) q)], q = x's quaternion normalised */
    double n = sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6]);
    double q[4] = {x[3] / n, x[4] / n, x[5] / n, x[6] / n};
    double cq[4] = {q_ref[0], -q_ref[1], -q_ref[2], -q_ref[3]};
    double d[4];
    qmul(cq, q, d);
    e[0] = x[0], e[1] = x[1], e[2] = x[2];
    qlog(d, e + 3);
}

static void error_cov(const double *x, const double *P, double *P6, double *J6)
{ /* fusion.to_error_state's P6 = J P J^T, J = blkdiag(I3, 2 Xi(q)^T) (in J6, 6x7): the sandwich
   * over J's nonzero entries only, in the dense product's order (the same sums, bit for bit) */
    double n = sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6]);
    double q[4] = {x[3] / n, x[4] / n, x[5] / n, x[6] / n};
    for (int a = 0; a < 6; a++)
        for (int b = 0; b < 7; b++) E7(J6, a, b) = 0.0;
    E7(J6, 0, 0) = E7(J6, 1, 1) = E7(J6, 2, 2) = 1.0;
    double Xi[4][3] = {{-q[1], -q[2], -q[3]}, {q[0], -q[3], q[2]}, {q[3], q[0], -q[1]}, {-q[2], q[1], q[0]}};
    double Jq[3][4]; /* 2 Xi(q)^T: rows of Xi as columns */
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 4; b++) E7(J6, 3 + a, 3 + b) = Jq[a][b] = 2.0 * Xi[b][a];
    double T[3][7]; /* rows 3..5 of J P */
    for (int a = 0; a < 3; a++)
        for (int c = 0; c < 7; c++)
            T[a][c] = Jq[a][0] * E7(P, 3, c) + Jq[a][1] * E7(P, 4, c) + Jq[a][2] * E7(P, 5, c) + Jq[a][3] * E7(P, 6, c);
    for (int a = 0; a < 3; a++) {
        for (int b = 0; b < 3; b++) {
            E7(P6, a, b) = E7(P, a, b);
            E7(P6, a, 3 + b) = E7(P, a, 3) * Jq[b][0] + E7(P, a, 4) * Jq[b][1] + E7(P, a, 5) * Jq[b][2]
                               + E7(P, a, 6) * Jq[b][3];
            E7(P6, 3 + a, b) = T[a][b];
            E7(P6, 3 + a, 3 + b) = T[a][3] * Jq[b][0] + T[a][4] * Jq[b][1] + T[a][5] * Jq[b][2] + T[a][6] * Jq[b][3];
        }
    }
}

static void tangent_jac(const double *q, double *Jp)
{ /* J+ = blkdiag(I3, 1/2 Xi(q)) (7x6) */
    for (int a = 0; a < 7; a++)
        for (int b = 0; b < 6; b++) E7(Jp, a, b) = 0.0;
    E7(Jp, 0, 0) = E7(Jp, 1, 1) = E7(Jp, 2, 2) = 1.0;
    xi_into(q, Jp, 3, 3, 0.5);
}

static void from_error_state(const double *e, const double *P6, const double *q_ref, double *x, double *P,
                             double *Jp, double *T)
{ /* fusion.from_error_state: q = q_ref (x) Exp(dtheta) (unit, qs >= 0), P = sym(J+ P6 J+^T) */
    double r[4], q[4];
    qexp(e + 3, r);
    qmul(q_ref, r, q);
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    double sg = q[0] >= 0 ? 1.0 / n : -1.0 / n;
    for (int a = 0; a < 4; a++) q[a] *= sg;
    tangent_jac(q, Jp);
    x[0] = e[0], x[1] = e[1], x[2] = e[2];
    x[3] = q[0], x[4] = q[1], x[5] = q[2], x[6] = q[3];
    sandwich(Jp, P6, T, P, 7, 6);
    symmetrize(P, 7);
}

static void pinv_sym(double *M, int n, double rcond, double *out, double *V, double *w)
{ /* np.linalg.pinv(M, rcond, hermitian=True): sum over |l| > rcond max|l| of v v^T / l */
    eigh_jacobi(M, w, V, n);
    double cut = 0.0;
    for (int a = 0; a < n; a++) cut = fmax_py(cut, fabs(w[a]));
    cut *= rcond;
    for (int a = 0; a < n; a++) w[a] = fabs(w[a]) > cut ? 1.0 / w[a] : 0.0;
    from_eig(V, w, out, n);
}

static int inv_well_conditioned(const double *S, int n, double rcond, double *out, double *L)
{ /* out = S^-1 by Cholesky when that is what pinv_sym(S, rcond) gives: S > 0 and no eigenvalue
   * below rcond times the largest, shown without the eigendecomposition by
   * l_min >= 1/|S^-1|_F and l_max <= trace(S). 0 (out unset) when that is not shown. */
    if (!cholesky(S, L, n)) return 0;
    double Li[49] = {0}; /* L^-1, lower triangular */
    for (int j = 0; j < n; j++) {
        Li[j * 7 + j] = 1.0 / E7(L, j, j);
        for (int i = j + 1; i < n; i++) {
            double v = 0.0;
            for (int k = j; k < i; k++) v -= E7(L, i, k) * Li[k * 7 + j];
            Li[i * 7 + j] = v / E7(L, i, i);
        }
    }
    double f2 = 0.0, tr = 0.0;
    for (int a = 0; a < n; a++) {
        tr += E7(S, a, a);
        for (int b = a; b < n; b++) { /* S^-1 = L^-T L^-1 */
            double acc = 0.0;
            for (int k = b; k < n; k++) acc += Li[k * 7 + a] * Li[k * 7 + b];
            E7(out, a, b) = acc;
            E7(out, b, a) = acc;
            f2 += a == b ? acc * acc : 2.0 * acc * acc;
        }
    }
    return 1.0 / sqrt(f2) > rcond * tr;
}

static void t2t_fuse(const double *x1, const double *P1, const double *x2, const double *P2,
                     const double *P12, int n, double *x, double *P, Work *ws)
{ /* fusion.t2t_fuse (4.7-4.8) on n-D states, with its diagonally scaled pseudo-inverse:
   * x = x1 + W (x2 - x1), P = sym(P1 - W (P1 - P21)), W = (P1 - P12) (P1 + P2 - P12 - P21)^+ */
    double *S = ws->m[W_T], *Sinv = ws->m[W_T2], *V = ws->m[W_A], *W = ws->m[W_KG], *T = ws->m[W_S];
    double d[7], w[7];
    for (int a = 0; a < n; a++) {
        double dd = E7(P1, a, a) + E7(P2, a, a);
        d[a] = dd > 0 ? 1.0 / sqrt(dd) : 0.0;
    }
    for (int a = 0; a < n; a++)
        for (int b = 0; b < n; b++) {
            double sab = 0.5 * ((E7(P1, a, b) + E7(P2, a, b) - E7(P12, a, b) - E7(P12, b, a))
                                + (E7(P1, b, a) + E7(P2, b, a) - E7(P12, b, a) - E7(P12, a, b)));
            E7(S, a, b) = d[a] * sab * d[b];
        }
    if (!inv_well_conditioned(S, n, 1e-12, Sinv, V)) pinv_sym(S, n, 1e-12, Sinv, V, w);
    for (int a = 0; a < n; a++)
        for (int b = 0; b < n; b++) {
            E7(Sinv, a, b) *= d[a] * d[b];
            E7(T, a, b) = E7(P1, a, b) - E7(P12, a, b);
        }
    mm(T, Sinv, W, n, n, n);
    for (int a = 0; a < n; a++) {
        double acc = 0.0;
        for (int b = 0; b < n; b++) acc += E7(W, a, b) * (x2[b] - x1[b]);
        x[a] = x1[a] + acc;
    }
    for (int a = 0; a < n; a++)
        for (int b = 0; b < n; b++) E7(T, a, b) = E7(P1, a, b) - E7(P12, b, a);
    mm(W, T, S, n, n, n);
    for (int a = 0; a < n; a++)
        for (int b = 0; b < n; b++) E7(P, a, b) = E7(P1, a, b) - E7(S, a, b);
    symmetrize(P, n);
}

static int fuse_states(const double *x1, const double *P1, const double *x2, const double *P2, const double *C,
                       int have_c, const double *q_ref, double *x, double *P, Work *ws, double (*ws2)[49])
{ /* fusion._fuse_states: 4.7-4.8 in the 6-D error state around q_ref (no C when not have_c:
   * convex; have_c 2: the 6-D P61, P62 and P612 are in ws2[0..2] already, rho_cross's),
   * negative eigenvalues of the fused P6 clipped. Returns whether it clipped. */
    double e1[6], e2[6], e[6];
    double *P61 = ws2[0], *P62 = ws2[1], *P612 = ws2[2], *P6 = ws2[3], *J1 = ws2[4], *J2 = ws2[5], *T = ws2[6];
    error_vec(x1, q_ref, e1);
    error_vec(x2, q_ref, e2);
    if (have_c != 2) {
        error_cov(x1, P1, P61, J1);
        error_cov(x2, P2, P62, J2);
    }
    if (have_c == 1) {
        sandwich2(J1, C, J2, T, P612, 6, 7, 6);
    } else if (have_c == 0) {
        for (int a = 0; a < 6; a++)
            for (int b = 0; b < 6; b++) E7(P612, a, b) = 0.0;
    }
    t2t_fuse(e1, P61, e2, P62, P612, 6, e, P6, ws);
    int clipped = 0;
    if (!cholesky(P6, ws2[7], 6)) { /* only then the eigendecomposition and the reference's test */
        double *M = ws2[8], *V = ws2[9], w[6];
        copy_mat(P6, M, 6, 6);
        eigh_jacobi(M, w, V, 6);
        double wmin = w[0], wabs = 1e-300;
        for (int a = 0; a < 6; a++) {
            wmin = fmin_py(wmin, w[a]);
            wabs = fmax_py(wabs, fabs(w[a]));
        }
        if (wmin < 0) {
            clipped = wmin < -1e-8 * wabs; /* fusion._fuse_states: 4.8's rounding floored, not flagged */
            double floor_ = 1e-300;
            for (int a = 3; a < 6; a++) floor_ = fmax_py(floor_, E7(P6, a, a));
            floor_ *= 1e-12;
            for (int a = 0; a < 6; a++) w[a] = fmax_py(w[a], floor_);
            from_eig(V, w, P6, 6);
        }
    }
    from_error_state(e, P6, q_ref, x, P, ws2[10], T);
    return clipped;
}

static void sqrtm_start(const double *M0, const double *V, double *T, double *M, int n)
{ /* T = V^T sym(M0) V, its upper triangle mirrored (M scratch) */
    copy_mat(M0, T, n, n);
    symmetrize(T, n);
    mm(T, V, M, n, n, n);
    for (int a = 0; a < n; a++)
        for (int b = a; b < n; b++) {
            double acc = 0.0;
            for (int c = 0; c < n; c++) acc += E7(V, c, a) * E7(M, c, b);
            E7(T, a, b) = acc;
            E7(T, b, a) = acc;
        }
}

static void sqrtm_finish(double *out, const double *V, double *w, int n)
{ /* out = V sqrt(max(w, 0)) V^T */
    for (int a = 0; a < n; a++) w[a] = sqrt(fmax_py(w[a], 0.0));
    from_eig(V, w, out, n);
}

static void sqrtm_psd_pair(const double *A1, double *S1, double *V1, const double *A2, double *S2, double *V2,
                           double (*scratch)[49])
{ /* fusion._sqrtm_psd of the 6x6 A1 and A2: U sqrt(max(l, 0)) U^T of sym(A) = U diag(l) U^T. V1,
   * V2 (in) the eigenvectors of nearby matrices (the previous step's; the identity to start),
   * (out) these U: the Jacobi rotations start from V^T sym(A) V, nearly diagonal, so they converge
   * in two sweeps instead of ~6 (the square root is the same matrix whichever basis they start
   * in); the two decompositions in lockstep (eigh_jacobi_pair) */
    double *T1 = scratch[0], *T2 = scratch[1], *M = scratch[4];
    double w1[7], w2[7];
    sqrtm_start(A1, V1, T1, M, 6);
    sqrtm_start(A2, V2, T2, M, 6);
    eigh_jacobi_pair(T1, w1, V1, T2, w2, V2); /* the rotations applied to V itself: V <- V Vr */
    sqrtm_finish(S1, V1, w1, 6);
    sqrtm_finish(S2, V2, w2, 6);
}

static void rho_cross(const double *P1, const double *P2, const double *x1, const double *x2, double rho,
                      int mode, double (*ws2)[49], double *V1, double *V2)
{ /* fusion._rho_6d: 4.10 on the 6-D error-state covariances (mode 0 elementwise, 1 its
   * diagonal, 2 the matrix form rho P1^1/2 P2^1/2), left with them in ws2[0..2] (P61, P62,
   * P612) for fuse_states: the reference's round trip through 7-D (J+ then J, J J+ = I) is the
   * identity, to rounding. V1, V2: the two square roots' eigenvectors, carried over the steps */
    double *P61 = ws2[0], *P62 = ws2[1], *P612 = ws2[2], *J1 = ws2[4];
    double *S1 = ws2[9], *S2 = ws2[7];
    error_cov(x1, P1, P61, J1);
    error_cov(x2, P2, P62, J1);
    if (mode == 2) {
        sqrtm_psd_pair(P61, S1, V1, P62, S2, V2, ws2 + 10);
        mm(S1, S2, P612, 6, 6, 6);
        for (int a = 0; a < 6; a++)
            for (int b = 0; b < 6; b++) E7(P612, a, b) *= rho;
    } else {
        for (int a = 0; a < 6; a++)
            for (int b = 0; b < 6; b++) {
                double pr = E7(P61, a, b) * E7(P62, a, b);
                double sgn = isnan(pr) ? pr : (double)((pr > 0) - (pr < 0)); /* np.sign */
                double v = rho * sgn * sqrt(fabs(pr));
                E7(P612, a, b) = (mode == 0 || a == b) ? v : 0.0;
            }
    }
}

static void cross_q(const double *Q0, int qgyro, const double *gvar, const double *x1, const double *x2,
                    double dt, double *Q)
{ /* fusion._cross_process_noise: Q, or with qgyro its quaternion block G1 Sigma_w G2^T */
    copy_mat(Q0, Q, 7, 7);
    if (!qgyro) return;
    double f = 0.5 * DEG2RAD * dt;
    double X1[49], X2[49];
    xi_into(x1 + 3, X1, 0, 0, f);
    xi_into(x2 + 3, X2, 0, 0, f);
    for (int a = 0; a < 4; a++)
        for (int b = 0; b < 4; b++) {
            double acc = 0.0;
            for (int m = 0; m < 3; m++) acc += E7(X1, a, m) * gvar[m] * E7(X2, b, m);
            E7(Q, 3 + a, 3 + b) = acc;
        }
}

static int mmse_fuse(const double *z1, const double *R1, const double *z2, const double *R2, double *zf,
                     double *Rf, Work *w)
{ /* fusion.mmse_measurement (4.5-4.6) for the angle triple (roll and yaw wrapped), the
   * compass-less yaw (NaN in z1) taken from the SLAM alone, as the reference's caller does.
   * R1, R2, Rf: 3x3, ld 3. */
    double *L = w->m[W_T], *B = w->m[W_T2], *T = w->m[W_S];
    double z1p[3], d[49];
    for (int a = 0; a < 3; a++) z1p[a] = isfinite(z1[a]) ? z1[a] : z2[a];
    for (int a = 0; a < 3; a++) {
        double v = z2[a] - z1p[a];
        E7(d, 0, a) = a != 1 ? wrap(v) : v;
        for (int b = 0; b < 3; b++) E7(T, a, b) = R1[a * 3 + b] + R2[a * 3 + b];
    }
    int have_l = cholesky(T, L, 3);
    if (solve_rows(T, L, have_l, d, 3, 1)) return FGK_SINGULAR; /* (R1 + R2)^-1 d */
    for (int a = 0; a < 3; a++) {
        double acc = 0.0;
        for (int b = 0; b < 3; b++) acc += R1[a * 3 + b] * E7(d, 0, b);
        double v = z1p[a] + acc;
        zf[a] = a != 1 ? wrap(v) : v;
    }
    /* R1 (R1 + R2)^-1 R2: rows of R1 solved, then times R2 */
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) E7(B, a, b) = R1[a * 3 + b];
    if (solve_rows(T, L, have_l, B, 3, 3)) return FGK_SINGULAR; /* B = R1 (R1 + R2)^-1 */
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) {
            double acc = 0.0;
            for (int c = 0; c < 3; c++) acc += E7(B, a, c) * R2[c * 3 + b];
            Rf[a * 3 + b] = acc;
        }
    for (int a = 0; a < 3; a++) /* symmetrize */
        for (int b = a + 1; b < 3; b++) {
            double v = 0.5 * (Rf[a * 3 + b] + Rf[b * 3 + a]);
            Rf[a * 3 + b] = v;
            Rf[b * 3 + a] = v;
        }
    if (!isfinite(z1[2])) {
        zf[2] = z2[2];
        for (int a = 0; a < 3; a++) {
            Rf[2 * 3 + a] = R2[2 * 3 + a];
            Rf[a * 3 + 2] = R2[a * 3 + 2];
        }
    }
    return FGK_OK;
}

static int inv_masked_3(const double G[3][3], const double *R /* ld 3 */, const int *mask, double E[3][3],
                        Work *w)
{ /* E = (G + R)^-1 over the components in mask, zero elsewhere (fusion.mtf_correct_common_h's
   * E_m): the padded S of select_rows (identity off the mask) solved for the identity rows */
    double *S = w->m[W_S], *L = w->m[W_T2], *B = w->m[W_T];
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) {
            E7(S, a, b) = mask[a] && mask[b] ? G[a][b] + R[a * 3 + b] : (a == b ? 1.0 : 0.0);
            E7(B, a, b) = a == b ? 1.0 : 0.0;
        }
    int have_l = cholesky(S, L, 3);
    if (solve_rows(S, L, have_l, B, 3, 3)) return FGK_SINGULAR;
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) E[a][b] = mask[a] && mask[b] ? E7(B, a, b) : 0.0;
    return FGK_OK;
}

static int mtf_fuse(double *x, double *P, const double *z1, const double *R1, const double *z2, const double *R2,
                    int inv_pitch, Work *w)
{ /* fusion.mtf_correct_common_h: the modified track-to-track fusion (4.1.2.2) of the two
   * corrections of the prior (x, P) (in place, before the normalisation), in the measurement
   * space: with U = P H^T, G = H P H^T, E_m = S_m^-1 on the components z_m has,
   * x1 = x + U E1 nu1, P1 = sym(P) - U E1 U^T, B = E1 + E2 - E1 G E2 - E2 G E1,
   * C = (I - E1 G) E2, c = E2 nu2 - E1 nu1: x = x1 + U C B^-1 c, P = P1 - U C B^-1 C^T U^T.
   * Equal to 4.7-4.8 on the two 7-D corrections (mtf_correct, its pseudo-inverse of the rank-3 S),
   * without an eigendecomposition. */
    double h[3], H[49], nu1[3], nu2[3], U[7][3], G[3][3], E1[3][3], E2[3][3], EG[3][3], B[3][3], C[3][3];
    int m1[3], m2[3], either[3];
    measure(x, inv_pitch, h, H);
    for (int i = 0; i < 3; i++) {
        m1[i] = isfinite(z1[i]), m2[i] = isfinite(z2[i]), either[i] = m1[i] || m2[i];
        double d1 = m1[i] ? z1[i] - h[i] : 0.0, d2 = m2[i] ? z2[i] - h[i] : 0.0;
        nu1[i] = i != 1 ? wrap(d1) : d1; /* roll and yaw (atan2) wrapped, as select_rows */
        nu2[i] = i != 1 ? wrap(d2) : d2;
    }
    /* U = P H^T and G = H U over H's quaternion columns (3.41: zero on the biases) */
    for (int a = 0; a < 7; a++)
        for (int b = 0; b < 3; b++)
            U[a][b] = either[b] ? E7(P, a, 3) * E7(H, b, 3) + E7(P, a, 4) * E7(H, b, 4) + E7(P, a, 5) * E7(H, b, 5)
                                      + E7(P, a, 6) * E7(H, b, 6)
                                : 0.0;
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++)
            G[a][b] = E7(H, a, 3) * U[3][b] + E7(H, a, 4) * U[4][b] + E7(H, a, 5) * U[5][b] + E7(H, a, 6) * U[6][b];
    if (inv_masked_3(G, R1, m1, E1, w) || inv_masked_3(G, R2, m2, E2, w)) return FGK_SINGULAR;
    double y1[3], c[3];
    for (int a = 0; a < 3; a++) {
        double v1 = 0.0, v2 = 0.0;
        for (int b = 0; b < 3; b++) v1 += E1[a][b] * nu1[b], v2 += E2[a][b] * nu2[b];
        y1[a] = v1, c[a] = v2 - v1;
    }
    /* E1 G, then B and C */
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) EG[a][b] = E1[a][0] * G[0][b] + E1[a][1] * G[1][b] + E1[a][2] * G[2][b];
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) C[a][b] = E2[a][b] - (EG[a][0] * E2[0][b] + EG[a][1] * E2[1][b] + EG[a][2] * E2[2][b]);
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) /* E1 G E2 = E1 - ... as C: B = E1 + C - (E2 G E1) = E1 + C - (E1 G E2)^T */
            B[a][b] = E1[a][b] + C[a][b] - (E2[b][a] - C[b][a]);
    double *Bm = w->m[W_S], *L = w->m[W_T2], *X = w->m[W_T];
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) {
            E7(Bm, a, b) = either[a] && either[b] ? 0.5 * (B[a][b] + B[b][a]) : (a == b ? 1.0 : 0.0);
            E7(X, a, b) = C[a][b];
        }
    /* X = C B^-1, row by row (B symmetric, > 0 over the components measured) */
    int have_l = cholesky(Bm, L, 3);
    if (have_l) {
        chol_solve_rows(L, X, 3, 3);
    } else if (gauss_solve_rows(Bm, X, 3, 3)) { /* the pseudo-inverse, as the 7-D form takes */
        double *Bi = w->m[W_KG], *V = w->m[W_A], wv[7];
        pinv_sym(Bm, 3, 1e-12, Bi, V, wv);
        for (int a = 0; a < 3; a++)
            for (int b = 0; b < 3; b++) E7(X, a, b) = C[a][0] * E7(Bi, 0, b) + C[a][1] * E7(Bi, 1, b) + C[a][2] * E7(Bi, 2, b);
    }
    double XU[7][3], M[3][3], v[3];
    for (int a = 0; a < 3; a++) {
        v[a] = y1[a] + (E7(X, a, 0) * c[0] + E7(X, a, 1) * c[1] + E7(X, a, 2) * c[2]);
        for (int b = 0; b < 3; b++) /* E1 + X C^T: P1's and the fusion's terms in one */
            M[a][b] = E1[a][b] + (E7(X, a, 0) * C[b][0] + E7(X, a, 1) * C[b][1] + E7(X, a, 2) * C[b][2]);
    }
    for (int a = 0; a < 3; a++)
        for (int b = a + 1; b < 3; b++) M[a][b] = M[b][a] = 0.5 * (M[a][b] + M[b][a]);
    for (int a = 0; a < 7; a++) {
        x[a] += U[a][0] * v[0] + U[a][1] * v[1] + U[a][2] * v[2];
        for (int b = 0; b < 3; b++) XU[a][b] = U[a][0] * M[0][b] + U[a][1] * M[1][b] + U[a][2] * M[2][b];
    }
    for (int a = 0; a < 7; a++)
        for (int b = a; b < 7; b++) {
            double e = 0.5 * (E7(P, a, b) + E7(P, b, a)) - (XU[a][0] * U[b][0] + XU[a][1] * U[b][1] + XU[a][2] * U[b][2]);
            E7(P, a, b) = e;
            E7(P, b, a) = e;
        }
    return FGK_OK;
}

/* ============================================================================================
 * entry points (ctypes: kernels.py declares their argument types) */

int fgk_work_size(void) { return (int)(sizeof(Work) / sizeof(double)); }

int fgk_predict(double *x, double *P, const double *gyr, double dt, const double *Q0, int exact, int norm_mode,
                int qgyro, const double *gvar, double *work)
{
    predict(x, P, gyr, dt, Q0, exact, norm_mode, qgyro, gvar, (Work *)work, 0);
    return FGK_OK;
}

int fgk_ekf_update(double *x, double *P, const double *z, const double *R, int inv_pitch, int norm_mode,
                   double gate, int inflate, int reset, int *rejects, double *innov, double *nis, int *applied,
                   double *work)
{ /* AhrsEkf.update: the finite components of z = [theta, phi, psi] with R (ld 3), gated.
   * innov (3,) <- nu (NaN where not measured). */
    Work *w = (Work *)work;
    int m = select_rows(x, z, R, inv_pitch, 0, w);
    if (update_rows(x, P, m, norm_mode, gate, inflate, reset, rejects, 0, w, nis, applied)) return FGK_SINGULAR;
    for (int i = 0; i < 3; i++) innov[i] = isfinite(z[i]) ? w->v[V_NU][i] : NAN;
    return FGK_OK;
}

int fgk_ahrs_loop(int64_t n, const double *gyr, const double *dts, const double *z, const double *Q0,
                  const double *R, const double *x0, const double *P0, int exact, int norm_mode, int inv_pitch,
                  int qgyro, const double *gvar, double gate, int inflate, int reset, double *xs,
                  double *quat, double *bias_var, double *tr, double *rc, double *innov, double *nis,
                  uint8_t *accepted)
{ /* ahrs_ekf._run_python: sample k predicts with gyr[k-1] over dts[k-1], then updates with z[k];
   * quat (n, 4): the unit quaternion of each state (ahrs_ekf.run's) */
    Work w;
    memset(&w, 0, sizeof w);
    double x[7], P[49];
    memcpy(x, x0, sizeof x);
    memcpy(P, P0, sizeof P);
    normalize(x, P, norm_mode, NULL);
    int rejects = 0;
    for (int64_t i = 0; i < n; i++) {
        if (i > 0) predict(x, P, gyr + 3 * (i - 1), dts[i - 1], Q0, exact, norm_mode, qgyro, gvar, &w, 0);
        int applied;
        if (fgk_ekf_update(x, P, z + 3 * i, R, inv_pitch, norm_mode, gate, inflate, reset, &rejects,
                           innov + 3 * i, nis + i, &applied, (double *)&w))
            return FGK_SINGULAR;
        accepted[i] = (uint8_t)applied;
        memcpy(xs + 7 * i, x, sizeof x);
        double nq = sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6]);
        for (int a = 0; a < 4; a++) quat[4 * i + a] = x[3 + a] / nq;
        for (int a = 0; a < 3; a++) bias_var[3 * i + a] = E7(P, a, a);
        tr[i] = E7(P, 3, 3) + E7(P, 4, 4) + E7(P, 5, 5) + E7(P, 6, 6);
        rotation_cov(x, P, rc + 9 * i);
    }
    return FGK_OK;
}

static void add_heading_noise(const double *x, double *P, double h)
{ /* fusion._add_heading_noise: P_q += h v v^T, v = 1/2 (0, e_z) (x) q */
    if (h <= 0.0) return;
    double n = sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6]);
    double v[4] = {-0.5 * x[6] / n, -0.5 * x[5] / n, 0.5 * x[4] / n, 0.5 * x[3] / n};
    for (int a = 0; a < 4; a++)
        for (int b = 0; b < 4; b++) E7(P, 3 + a, 3 + b) += h * v[a] * v[b];
}

#define CHECK(call) \
    do { \
        if (call) return FGK_SINGULAR; \
    } while (0)

static uint8_t t2t_step(int64_t k, const double *x1, const double *P1, const double *x2, const double *P2,
                        double rho, int rho_mode, double *V1, double *V2, double *xf, double *Pf, Work *w,
                        double (*ws2)[49])
{ /* run_fusion's t2t fusion of step k (4.7-4.8 with 4.10's rho) of the two filters' states; V1,
   * V2 the square roots' eigenvectors carried from step k - 1. Returns whether it clipped. */
    double qref[4];
    if (k % 256 == 0) { /* the carried eigenvectors restarted now and then: their rounding bounded */
        eye(V1, 6);
        eye(V2, 6);
    }
    rho_cross(P1, P2, x1, x2, rho, rho_mode, ws2, V1, V2);
    double n1 = sqrt(x1[3] * x1[3] + x1[4] * x1[4] + x1[5] * x1[5] + x1[6] * x1[6]);
    for (int a = 0; a < 4; a++) qref[a] = x1[3 + a] / n1;
    return (uint8_t)fuse_states(x1, P1, x2, P2, NULL, 2, qref, xf, Pf, w, ws2);
}

int fgk_t2t_tracks(int64_t n, const double *x1s, const double *P1s, const double *x2s, const double *P2s,
                   const double *rho, int rho_mode, double *x_out, double *P_out, uint8_t *clipped)
{ /* the t2t model's fusion (fgk_fusion_loop's model 4) of its two filters' tracks, run before as
   * the ahrs and slam models (run_fusion with rho a function of those tracks, matched_rho) */
    Work w;
    double ws2[15][49], V1[49], V2[49];
    memset(&w, 0, sizeof w);
    memset(ws2, 0, sizeof ws2);
    for (int64_t k = 0; k < n; k++)
        clipped[k] = t2t_step(k, x1s + 7 * k, P1s + 49 * k, x2s + 7 * k, P2s + 49 * k, rho[k], rho_mode, V1, V2,
                              x_out + 7 * k, P_out + 49 * k, &w, ws2);
    return FGK_OK;
}

int fgk_fusion_loop(int model, int64_t n, const double *gyr, const double *dts, const double *z1s,
                    const double *R1, const double *Q0, const double *x0, const double *P0, int exact,
                    int norm_mode, int inv_pitch, int qgyro, const double *gvar, const double *slam_z,
                    const double *slam_Rm, const double *slam_Rt, const int64_t *idx, const double *rho, int rho_mode,
                    const double *hq, double *x_out, double *P_out, uint8_t *clipped)
{ /* fusion.run_fusion's reference loop; model = fusion.MODELS.index(name); hq (n,): the AHRS
   * filter's heading noise per predict (fusion._add_heading_noise; zero for the models whose
   * filter takes the SLAM's updates) */
    static const double NO_C[49] = {0};
    Work w;
    double ws2[15][49], V1[49], V2[49];
    memset(&w, 0, sizeof w);
    memset(ws2, 0, sizeof ws2);
    double x1[7], P1[49], x2[7], P2[49], P12[49];
    memcpy(x1, x0, sizeof x1);
    memcpy(P1, P0, sizeof P1);
    normalize(x1, P1, norm_mode, NULL);
    memcpy(x2, x1, sizeof x2);
    memcpy(P2, P1, sizeof P2);
    memcpy(P12, P1, sizeof P12);
    double xf[7], Pf[49], Pab[49], Fa[49], Ja[49], Fb[49], Jb[49];
    double A1[49], Qc[49], C[49] = {0}, x1p[7], x2p[7], qref[4], Rf[9], zf[3];
    double nis;
    int applied, rejects = 0;
    for (int64_t k = 0; k < n; k++) {
        int64_t j = idx[k];
        const double *z1 = z1s + 3 * k, *gk = k > 0 ? gyr + 3 * (k - 1) : gyr;
        if (model <= 3) { /* ahrs (0), slam (1), augmented (2), mmse (3): one filter */
            double *x = model == 1 ? x2 : x1, *P = model == 1 ? P2 : P1;
            if (k > 0) {
                predict(x, P, gk, dts[k - 1], Q0, exact, norm_mode, qgyro, gvar, &w, 0);
                if (model == 0) add_heading_noise(x, P, hq[k - 1]);
            }
            int m = -1;
            if (model == 0 || (j < 0 && model != 1)) {
                m = select_rows(x, z1, R1, inv_pitch, 0, &w);
            } else if (model == 1) {
                if (j >= 0) m = select_rows(x, slam_z + 3 * j, slam_Rt + 9 * j, inv_pitch, 0, &w);
            } else if (model == 2) { /* augmented (4.3-4.4): both rows stacked, R block-diagonal */
                m = select_rows(x, z1, R1, inv_pitch, 0, &w);
                m = select_rows(x, slam_z + 3 * j, slam_Rm + 9 * j, inv_pitch, m, &w);
            } else { /* mmse (4.5-4.6) */
                CHECK(mmse_fuse(z1, R1, slam_z + 3 * j, slam_Rm + 9 * j, zf, Rf, &w));
                m = select_rows(x, zf, Rf, inv_pitch, 0, &w);
            }
            if (m >= 0) CHECK(update_rows(x, P, m, norm_mode, -1.0, 0, -1, &rejects, 0, &w, &nis, &applied));
            memcpy(x_out + 7 * k, x, 7 * sizeof(double));
            memcpy(P_out + 49 * k, P, 49 * sizeof(double));
            continue;
        }
        if (model == 7) { /* mtf (4.1.2.2): two corrections of one prior, fused, fed back */
            if (k > 0) predict(x1, P1, gk, dts[k - 1], Q0, exact, norm_mode, qgyro, gvar, &w, 0);
            if (j < 0) {
                int m = select_rows(x1, z1, R1, inv_pitch, 0, &w);
                CHECK(update_rows(x1, P1, m, norm_mode, -1.0, 0, -1, &rejects, 0, &w, &nis, &applied));
            } else {
                CHECK(mtf_fuse(x1, P1, z1, R1, slam_z + 3 * j, slam_Rm + 9 * j, inv_pitch, &w));
                normalize(x1, P1, norm_mode, NULL);
            }
            memcpy(x_out + 7 * k, x1, sizeof x1);
            memcpy(P_out + 49 * k, P1, sizeof P1);
            continue;
        }
        /* t2t (4), t2t-exact (5), convex (6): two independent filters, fused every step */
        if (k > 0) {
            memcpy(x1p, x1, sizeof x1p);
            memcpy(x2p, x2, sizeof x2p);
            int maps = model == 5; /* 4.9's prediction maps each filter's error by J A */
            predict(x1, P1, gk, dts[k - 1], Q0, exact, norm_mode, qgyro, gvar, &w, maps);
            add_heading_noise(x1, P1, hq[k - 1]); /* filter 1's own noise: P12 (4.9) unchanged */
            if (maps) {
                mm(w.m[W_J], w.m[W_A], Fa, 7, 7, 7);
                copy_mat(w.m[W_J], Ja, 7, 7);
            }
            predict(x2, P2, gk, dts[k - 1], Q0, exact, norm_mode, qgyro, gvar, &w, maps);
            if (maps) {
                mm(w.m[W_J], w.m[W_A], Fb, 7, 7, 7);
                copy_mat(w.m[W_J], Jb, 7, 7);
            }
            if (model == 5) { /* 4.9's prediction with each filter's normalisation */
                cross_q(Q0, qgyro, gvar, x1p, x2p, dts[k - 1], Qc);
                sandwich2(Fa, P12, Fb, w.m[W_T], C, 7, 7, 7);
                sandwich2(Ja, Qc, Jb, w.m[W_T], Pab, 7, 7, 7);
                for (int a = 0; a < 49; a++) P12[a] = C[a] + Pab[a];
            }
        }
        int want_a = model == 5; /* 4.9's cross-covariance follows J (I - K H) */
        int m = select_rows(x1, z1, R1, inv_pitch, 0, &w);
        CHECK(update_rows(x1, P1, m, norm_mode, -1.0, 0, -1, &rejects, want_a, &w, &nis, &applied));
        copy_mat(w.m[W_A1], A1, 7, 7);
        if (j >= 0) {
            m = select_rows(x2, slam_z + 3 * j, slam_Rt + 9 * j, inv_pitch, 0, &w);
            CHECK(update_rows(x2, P2, m, norm_mode, -1.0, 0, -1, &rejects, want_a, &w, &nis, &applied));
        } else {
            eye(w.m[W_A1], 7);
        }
        if (model == 5) {
            sandwich2(A1, P12, w.m[W_A1], w.m[W_T], C, 7, 7, 7);
            copy_mat(C, P12, 7, 7);
        }
        if (model == 4) {
            clipped[k] = t2t_step(k, x1, P1, x2, P2, rho[k], rho_mode, V1, V2, xf, Pf, &w, ws2);
        } else {
            double n1 = sqrt(x1[3] * x1[3] + x1[4] * x1[4] + x1[5] * x1[5] + x1[6] * x1[6]);
            for (int a = 0; a < 4; a++) qref[a] = x1[3 + a] / n1;
            clipped[k] = (uint8_t)fuse_states(x1, P1, x2, P2, model != 6 ? C : NO_C, model != 6, qref, xf, Pf, &w,
                                              ws2);
        }
        memcpy(x_out + 7 * k, xf, sizeof xf);
        memcpy(P_out + 49 * k, Pf, sizeof Pf);
    }
    return FGK_OK;
}

void fgk_track_outputs(int64_t n, const double *xs, const double *Ps, double *quat, double *rc, double *tr)
{ /* fusion._fusion_outputs of the loop's states: the unit quaternion, G P_q G^T (rotation_cov)
   * and trace(P_q) per step */
    for (int64_t k = 0; k < n; k++) {
        const double *x = xs + 7 * k, *P = Ps + 49 * k;
        double nq = sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6]);
        for (int a = 0; a < 4; a++) quat[4 * k + a] = x[3 + a] / nq;
        rotation_cov(x, P, rc + 9 * k);
        tr[k] = E7(P, 3, 3) + E7(P, 4, 4) + E7(P, 5, 5) + E7(P, 6, 6);
    }
}

/* the dense algebra on its own, for tests/test_kernels.py (7x7 buffers) */
int fgk_cholesky(const double *S, double *L, int n) { return cholesky(S, L, n); }
void fgk_chol_solve_rows(const double *L, double *B, int n, int m) { chol_solve_rows(L, B, n, m); }
int fgk_gauss_solve_rows(const double *S, double *B, int n, int m) { return gauss_solve_rows(S, B, n, m); }
void fgk_eigh_jacobi(double *M, double *w, double *V, int n) { eigh_jacobi(M, w, V, n); }
void fgk_pinv_sym(double *M, int n, double rcond, double *out, double *V, double *w)
{
    pinv_sym(M, n, rcond, out, V, w);
}
