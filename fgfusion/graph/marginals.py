"""Marginal covariances of a chain-like linear system in one pass (exact, no per-key elimination).

The batch graph over time is a chain: each keyframe touches its neighbours, its bias key and
its SLAM drift keys, all close in time; only a few variables reach far (a constant bias, the
hard/soft-iron variable, a constant camera mount). Ordered by reverse Cuthill–McKee (bandwidth
reducing: for a chain, time order) the information matrix ``H = JᵀJ`` of the chain's variables is
block tridiagonal, ``D_q`` on the diagonal and ``U_q`` above it, and the diagonal blocks of its
inverse follow from one forward and one backward sweep (the Rauch–Tung–Striebel recursion in
information form; Takahashi's selected inversion for a block-tridiagonal matrix):

    S_0 = D_0,  F_q = S_q⁻¹ U_q,  S_{q+1} = D_{q+1} − U_qᵀ F_q
    Σ_last = S_last⁻¹,  Σ_q = S_q⁻¹ + F_q Σ_{q+1} F_qᵀ

The far-reaching variables form a border, eliminated by its Schur complement:
``Σ_BB = (H_BB − WᵀT⁻¹W)⁻¹`` and each chain block gains ``Y_q Σ_BB Y_qᵀ``, ``Y = T⁻¹W`` (solved
with the same factorisation, T the chain's block of H and W its coupling to the border). Equal to
GTSAM's per-key ``marginalCovariance`` on the Bayes tree to rounding
(``tests/test_graph_marginals.py``); :func:`chain_marginals` returns ``None`` where the structure
is not a chain (a block or the border too large), and the caller eliminates as before.
"""

from __future__ import annotations

import bisect

import gtsam
import numpy as np
import scipy.sparse as sp
from scipy.linalg import lapack
from scipy.sparse.csgraph import reverse_cuthill_mckee

from ..blas import single_thread_blas

# a variable with more neighbours than this joins the border (a keyframe has ~6, a 1 s bias or
# SLAM drift key ~15–40, a constant bias or the iron variable every keyframe)
BORDER_DEGREE = 64
MAX_BORDER_DIM = 60
MAX_BLOCK_DIM = 240   # larger diagonal blocks: the per-key elimination is cheaper
MIN_BLOCK_DIM = 36    # merge small blocks (fewer Python steps; still exact)


def _spd_inverse(S: np.ndarray) -> np.ndarray:
    """S⁻¹ for symmetric positive-definite S by Cholesky (LAPACK potrf/potri); raises
    ``np.linalg.LinAlgError`` where S is not positive definite."""
    c, info = lapack.dpotrf(S, lower=0, clean=1)
    if info != 0:
        raise np.linalg.LinAlgError("not positive definite")
    inv, info = lapack.dpotri(c, lower=0)  # the upper triangle (the lower: potrf's cleaned zeros)
    if info != 0:
        raise np.linalg.LinAlgError("singular")
    full = inv + inv.T
    full.flat[::len(S) + 1] *= 0.5
    return full


def block_tridiagonal_marginals(D: np.ndarray, U: np.ndarray, size: list, pairs: bool = False):
    """The module's recursion (above) on padded blocks: the information matrix's diagonal blocks
    ``D`` (nb, M, M) and each one's right neighbour ``U`` (≥ nb − 1, M, M), block q's dimension
    ``size[q]`` ≤ M (its top-left corner; the padding is never read). Returns ``(Sinv, F, Sig,
    off)``: the Schur complements' inverses S_q⁻¹ and F_q = S_q⁻¹ U_q (lists of unpadded blocks,
    for a border's solve), the marginals' diagonal blocks Σ_q (nb, M, M, zero-padded) and, with
    ``pairs``, the neighbours' cross blocks Σ_{q,q+1} = −F_q Σ_{q+1} (nb − 1, M, M; else None).
    Raises ``np.linalg.LinAlgError`` where a Schur complement is not positive definite."""
    nb, M = len(size), D.shape[1]
    Sinv, F = [], []
    S = D[0, :size[0], :size[0]]
    for q in range(nb):
        mq = size[q]
        if q:
            S = D[q, :mq, :mq] - U[q - 1, :size[q - 1], :mq].T @ F[q - 1]
        Si = _spd_inverse(S)
        Sinv.append(Si)
        if q + 1 < nb:
            F.append(Si @ U[q, :mq, :size[q + 1]])
    Sig = np.zeros((nb, M, M))
    off = np.zeros((nb - 1, M, M)) if pairs else None
    Sig[-1, :size[-1], :size[-1]] = nxt_sig = Sinv[-1]
    for q in range(nb - 2, -1, -1):
        G = F[q] @ nxt_sig  # −Σ_{q,q+1}
        if pairs:
            off[q, :size[q], :size[q + 1]] = -G
        nxt_sig = Sinv[q] + G @ F[q].T
        Sig[q, :size[q], :size[q]] = nxt_sig
    return Sinv, F, Sig, off


def chain_pair_marginals(D: np.ndarray, U: np.ndarray) -> np.ndarray:
    """The covariance blocks on each pair of neighbours (n − 1, 2m, 2m) of a block-tridiagonal
    information matrix (diagonal blocks D (n, m, m), D_j's right neighbour U (n − 1, m, m)):
    :func:`block_tridiagonal_marginals` with equal blocks, the neighbours' cross blocks too
    (graph/iron_joint.Iron.heading_sigma_uT's knots: a dense D, U already, where :func:`chain_marginals`
    starts from a factor graph and returns diagonal blocks)."""
    n, m = D.shape[0], D.shape[1]
    _, _, Sig, off = block_tridiagonal_marginals(D, U, [m] * n, pairs=True)
    out = np.empty((n - 1, 2 * m, 2 * m))
    out[:, :m, :m], out[:, :m, m:], out[:, m:, m:] = Sig[:-1], off, Sig[1:]
    out[:, m:, :m] = np.swapaxes(off, 1, 2)
    return out


def chain_marginals(gfg: gtsam.GaussianFactorGraph, values: gtsam.Values, keys) -> list | None:
    """The marginal covariance of each of ``keys`` under the linear system ``gfg`` (the graph
    linearised at ``values``, whose ``dims()`` give each key's dimension), or ``None`` where
    the system is not chain-like or not positive definite (then eliminate on the Bayes tree)."""
    with single_thread_blas():  # 36-wide blocks: OpenBLAS's threads only contend (fgfusion/blas.py)
        return _chain_marginals(gfg, values, keys)


def _chain_marginals(gfg: gtsam.GaussianFactorGraph, values: gtsam.Values, keys) -> list | None:
    all_keys = sorted(gfg.keys())
    dims_of = values.dims()
    dims = np.array([dims_of[k] for k in all_keys])
    nvar, n = len(all_keys), int(dims.sum())
    if nvar == 0:
        return None
    col0 = np.concatenate([[0], np.cumsum(dims)])
    # the whitened Jacobian as triplets, 1-indexed; GTSAM's columns: the keys in sorted order,
    # the right-hand side last (dropped); exact zeros are not listed
    rows, cols, vals = gfg.sparseJacobian_()
    keep = cols <= n
    rows, cols, vals = rows[keep].astype(np.int64) - 1, cols[keep].astype(np.int64) - 1, vals[keep]
    m = int(rows.max()) + 1 if len(rows) else 0
    A = sp.csc_matrix((vals, (rows, cols)), shape=(m, n))
    H = (A.T @ A).tocoo()
    var_of_col = np.repeat(np.arange(nvar), dims)
    # variable adjacency (which variables share a factor): H's pattern per variable; a variable
    # whose factors' entries are all exact zeros still neighbours itself
    vr, vc = var_of_col[H.row], var_of_col[H.col]
    adj = sp.csr_matrix((np.ones(len(vr) + nvar), (np.append(vr, np.arange(nvar)), np.append(vc, np.arange(nvar)))),
                        shape=(nvar, nvar))
    degree = np.diff(adj.indptr) - 1
    border = degree > BORDER_DEGREE
    if dims[border].sum() > MAX_BORDER_DIM:
        return None
    chain = np.flatnonzero(~border)
    n_chain = len(chain)
    if n_chain == 0:
        return None
    order = chain[reverse_cuthill_mckee(adj[chain][:, chain].tocsr(), symmetric_mode=True)]
    order = np.concatenate([order, np.flatnonzero(border)])
    pos = np.empty(nvar, np.int64)
    pos[order] = np.arange(nvar)
    # blocks over the chain's variables (in their new order): block q+1 reaches as far as any
    # variable of block q does, so that H is block tridiagonal
    pr, pc = pos[vr], pos[vc]
    inner = (pr < n_chain) & (pc < n_chain)
    reach = np.arange(n_chain)
    np.maximum.at(reach, pr[inner], pc[inner])
    reach = np.maximum.accumulate(reach).tolist()
    dims_o = dims[order]
    sc0 = np.concatenate([[0], np.cumsum(dims_o)])  # scalar offset of each variable, new order
    sc0_list = sc0.tolist()
    bounds = [0]
    while bounds[-1] < n_chain:
        s0 = bounds[-1]
        e = s0 + 1 if s0 == 0 else reach[s0 - 1] + 1
        e = max(e, bisect.bisect_left(sc0_list, sc0_list[s0] + MIN_BLOCK_DIM), s0 + 1)
        bounds.append(min(e, n_chain))
    vb = np.array(bounds)
    sb = sc0[vb]  # scalar bounds
    size = np.diff(sb)
    nb = len(size)
    if size.max() > MAX_BLOCK_DIM:
        return None
    n_t = int(sc0[n_chain])
    # H's entries at the new scalar positions
    new_col = sc0[pos[var_of_col]] + (np.arange(n) - col0[var_of_col])
    r, c, h = new_col[H.row], new_col[H.col], H.data
    blk = np.repeat(np.arange(nb), size)  # the block of each chain scalar
    M = int(size.max())
    Dp = np.zeros((nb, M, M))
    Up = np.zeros((nb, M, M))
    tt = (r < n_t) & (c < n_t)  # the chain part
    rt, ct, ht = r[tt], c[tt], h[tt]
    rq, cq = blk[rt], blk[ct]
    if np.any(np.abs(cq - rq) > 1):  # pragma: no cover - guaranteed by the blocks' construction
        return None
    ro = rt - sb[rq]
    same, nxt = cq == rq, cq == rq + 1  # (the blocks below the diagonal: Uᵀ, by symmetry)
    Dp[rq[same], ro[same], ct[same] - sb[rq[same]]] = ht[same]
    Up[rq[nxt], ro[nxt], ct[nxt] - sb[rq[nxt] + 1]] = ht[nxt]
    n_b = n - n_t
    if n_b:
        bt = (r < n_t) & (c >= n_t)
        W = np.zeros((n_t, n_b))
        W[r[bt], c[bt] - n_t] = h[bt]
        bb = (r >= n_t) & (c >= n_t)
        Hbb = np.zeros((n_b, n_b))
        Hbb[r[bb] - n_t, c[bb] - n_t] = h[bb]
    size_l = size.tolist()
    try:
        Sinv, F, Sig, _ = block_tridiagonal_marginals(Dp, Up, size_l)
        if n_b:
            # Y = T⁻¹W with the same factorisation: T = L·diag(S_q)·Lᵀ, L's sub-diagonal F_qᵀ
            Z = [W[sb[0]:sb[1]]]
            for q in range(1, nb):
                Z.append(W[sb[q]:sb[q + 1]] - F[q - 1].T @ Z[q - 1])
            Y = [None] * nb
            Y[-1] = Sinv[-1] @ Z[-1]
            for q in range(nb - 2, -1, -1):
                Y[q] = Sinv[q] @ Z[q] - F[q] @ Y[q + 1]
            Sbb = _spd_inverse(Hbb - W.T @ np.vstack(Y))
            for q in range(nb):
                Sig[q, :size_l[q], :size_l[q]] += Y[q] @ Sbb @ Y[q].T
    except np.linalg.LinAlgError:
        return None
    index = {k: i for i, k in enumerate(all_keys)}
    missing = [k for k in keys if k not in index]
    if missing:
        raise KeyError(f"key {gtsam.DefaultKeyFormatter(missing[0])} is not in the graph")
    v = pos[[index[k] for k in keys]]
    d = dims_o[v]
    out = [None] * len(v)
    in_chain = v < n_chain
    for dd in np.unique(d[in_chain]):  # the chain's keys of one dimension at once
        sel = np.flatnonzero(in_chain & (d == dd))
        q = blk[sc0[v[sel]]]
        o = sc0[v[sel]] - sb[q]
        a = o[:, None] + np.arange(dd)
        got = Sig[q[:, None, None], a[:, :, None], a[:, None, :]]
        for i, g in zip(sel.tolist(), got):
            out[i] = g
    for i in np.flatnonzero(~in_chain).tolist():
        o = int(sc0[v[i]] - n_t)
        out[i] = Sbb[o:o + d[i], o:o + d[i]].copy()
    return out
