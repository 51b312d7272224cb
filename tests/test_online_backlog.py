"""Full-history iSAM2's SLAM backlog at the join (``online_slam_backlog_s``): the samples that
arrived before the alignment was known, of keyframes estimated more than that long before the
join, enter as factors on A_j and C_m alone with their keyframes held at the solver's estimate
(``GraphBuilder.slam_alignment_factors``), so the join's update does not re-eliminate the history.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X
from scipy.spatial.transform import Rotation

from fgfusion import datasets, estimators
from fgfusion.graph import builder
from fgfusion.graph.params import SmootherParams
from fgfusion.graph.problem import Problem
from fgfusion.sim.thesis import simulate_thesis

RNG = np.random.default_rng(7)


def _rand_R(n, scale=np.pi):
    v = RNG.normal(size=(n, 3))
    v *= scale / np.linalg.norm(v, axis=-1, keepdims=True) * RNG.uniform(0.1, 1.0, size=(n, 1))
    return Rotation.from_rotvec(v).as_matrix()


def _angle(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Rotation angle between unit quaternions (rad), exact near 0 (no arccos)."""
    return 2.0 * np.minimum(np.linalg.norm(qa - qb, axis=-1), np.linalg.norm(qa + qb, axis=-1))


def _residual(A, C, Xs, dR, Zs, W, ac, w):
    """√w·W·Log(Zᵀ (A Exp α)ᵀ X dR (C Exp γ)) per sample, ``ac`` = (α, γ): the SLAM factor's
    whitened, weighted residual (docs/smoother.md) with X held."""
    Ra, Rc = Rotation.from_rotvec(ac[:3]).as_matrix(), Rotation.from_rotvec(ac[3:]).as_matrix()
    E = np.swapaxes(Zs, 1, 2) @ (A @ Ra).T @ Xs @ dR @ (C @ Rc)
    return np.sqrt(w)[:, None] * np.einsum("mij,mj->mi", W, Rotation.from_matrix(E).as_rotvec())


def test_alignment_factors_are_the_slam_factors_with_their_keyframes_held():
    """slam_alignment_factors(ss, X, A, C): one factor per drift key on (A_j, C_m) whose rows are
    slam_factors' A and C blocks and right-hand side at the same point (the X block dropped); its
    Jacobian is the finite-difference one of the whitened, Huber-weighted residual
    √w·W·Log(Zᵀ (A Exp α)ᵀ X dR (C Exp γ)) with X held, and its error away from the point is the
    per-sample factors' error there with every X at its point."""
    prob = Problem(simulate_thesis(0), SmootherParams(mag_delay_s=0.0, slam_drift_rad_per_sqrt_s=1e-3), lookahead_s=0.0)
    gb = builder.GraphBuilder(prob)
    kf, dk, mk = prob.slam_kf, prob.slam_drift_key, prob.slam_mount_key
    j = int(np.flatnonzero(np.diff(dk) > 0)[2])
    ss = np.arange(j - 15, j + 15)  # (across a drift segment's end: two factors)
    segs, mounts = np.unique(dk[ss]).tolist(), np.unique(mk[ss]).tolist()
    assert len(segs) == 2
    Xk = _rand_R(len(ss))[np.searchsorted(kf[ss], kf[ss])]  # one orientation per keyframe
    As, Cs = dict(zip(segs, _rand_R(len(segs)))), dict(zip(mounts, _rand_R(len(mounts))))
    # (the SLAM poses near the point, a few of them far: both sides of the Huber kernel)
    Z = np.swapaxes(np.array([As[int(d)] for d in dk[ss]]), 1, 2) @ Xk @ prob.slam_dR[ss] @ np.array([Cs[int(m)] for m in mk[ss]])
    Z = Z @ Rotation.from_rotvec(RNG.normal(scale=0.01, size=(len(ss), 3)) * RNG.choice([1.0, 30.0], size=(len(ss), 1))).as_matrix()
    prob.slam_Z = prob.slam_Z.copy()
    prob.slam_Z[ss] = Z
    lin = gtsam.Values()
    for i in np.unique(kf[ss], return_index=True)[1]:
        lin.insert(X(int(kf[ss][i])), gtsam.Rot3(Xk[i]))
    for d in segs:
        lin.insert(builder.akey(d), gtsam.Rot3(As[d]))
    for m in mounts:
        lin.insert(builder.ckey(m), gtsam.Rot3(Cs[m]))
    held = gb.slam_alignment_factors(ss, Xk, As, Cs, lin)
    full = gb.slam_factors(ss, Xk, As, Cs, lin_values=lin)
    assert len(held) == len(segs) and len(full) == len(ss)
    runs = np.r_[gb.slam_alignment_runs(ss), len(ss)]
    w_any = []
    for f, s0, s1 in zip(held, runs[:-1], runs[1:]):
        d, m = int(dk[ss[s0]]), int(mk[ss[s0]])
        assert list(f.keys()) == [builder.akey(d), builder.ckey(m)]
        got = f.toJacobian().augmentedJacobian()
        want = np.vstack([full[i].toJacobian().augmentedJacobian()[:, 3:] for i in range(s0, s1)])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
        # finite differences of the whitened, weighted residual in A_j's and C_m's right perturbations
        sel = ss[s0:s1]
        Xs, dR, Zs, W = Xk[s0:s1], prob.slam_dR[sel], prob.slam_Z[sel], prob.slam_W[sel]

        pt = (As[d], Cs[m], Xs, dR, Zs, W)
        r0 = _residual(*pt, np.zeros(6), np.ones(len(sel)))
        w = np.minimum(1.0, prob.p.slam_huber_k / np.linalg.norm(r0, axis=1))  # Huber's weight at the point
        w_any.append(w)
        h, J = 1e-6, np.zeros((len(sel) * 3, 6))
        for c in range(6):
            e = np.zeros(6)
            e[c] = h
            J[:, c] = ((_residual(*pt, e, w) - _residual(*pt, -e, w)) / (2 * h)).reshape(-1)
        np.testing.assert_allclose(got[:, :6], J, rtol=0, atol=1e-6 * np.abs(J).max())
        np.testing.assert_allclose(got[:, 6], -_residual(*pt, np.zeros(6), w).reshape(-1), rtol=0, atol=1e-9)
    w_all = np.concatenate(w_any)
    assert (w_all < 1).any() and (w_all == 1).any()  # (the kernel's both sides were checked)
    away = gtsam.Values(lin)  # A and C moved, the keyframes at their points
    for key in [builder.akey(d) for d in segs] + [builder.ckey(m) for m in mounts]:
        away.update(key, lin.atRot3(key).compose(gtsam.Rot3.Expmap(RNG.normal(scale=0.05, size=3))))
    assert sum(f.error(away) for f in held) == pytest.approx(sum(f.error(away) for f in full), rel=1e-10)


@pytest.fixture(scope="module")
def thesis_runs():
    seq = datasets.load("sim:thesis")[0]
    return seq, {s: estimators.run("fg-isam2", seq, full=True, online_slam_backlog_s=s) for s in (None, 1.0, 0.0)}


def test_the_join_holds_the_old_backlog_on_the_alignment(thesis_runs):
    """On sim:thesis the SLAM joins at 54 s with ~54 s of samples: each on its keyframe (None),
    the join's update re-eliminates every keyframe; held on A and C (1 s, the default; 0), only
    the last second's keyframes and the alignment keys, and the more samples held, the fewer. The
    records before the join are the same (what was known then); after it they and A, C stay
    within a tenth or two of a degree of the unheld run's, C no further from the truth."""
    seq, runs = thesis_runs
    K = len(runs[None].keyframe_t)
    q_true = np.asarray(seq.meta["sim"]["q_imu_cam_wxyz"], float)
    info = {s: r.info for s, r in runs.items()}
    assert info[None]["slam_backlog_held"] == 0 and info[None]["slam_join_reeliminated"] > K
    assert 0 < info[1.0]["slam_backlog_held"] < info[0.0]["slam_backlog_held"]
    assert info[0.0]["slam_join_reeliminated"] < info[1.0]["slam_join_reeliminated"] < K / 3
    tr = runs[None].track
    t_join = tr.t[np.flatnonzero(~np.isnan(tr.extras["q_nav_slam_wxyz"][:, 0]))[0]]
    before = runs[None].keyframe_t < t_join - 0.05
    assert t_join > 50.0 and before.sum() > 500
    for s in (1.0, 0.0):
        r = runs[s]
        assert np.array_equal(r.keyframe_quat_wxyz[before], runs[None].keyframe_quat_wxyz[before])
        # (an estimate change: the held keyframes no longer move with the alignment; 0.11° at most
        # on keyframes after the join, the seeds' RMSE ~0.24°: docs/smoother.md for the accuracy)
        assert np.degrees(_angle(r.keyframe_quat_wxyz, runs[None].keyframe_quat_wxyz)).max() < 0.2
        assert np.degrees(_angle(r.q_nav_slam_wxyz, runs[None].q_nav_slam_wxyz)) < 0.1
        # C within a tenth or two of the unheld run's, and no further from the simulator's mount (the
        # unheld run's C is the one that moves with the join: a5dc917's join at the gyro's choice took
        # it 0.313 -> 0.344° from the truth, the held runs' stayed at 0.249 / 0.253°)
        assert np.degrees(_angle(r.q_imu_cam_wxyz, runs[None].q_imu_cam_wxyz)) < 0.2
        assert _angle(r.q_imu_cam_wxyz, q_true) <= _angle(runs[None].q_imu_cam_wxyz, q_true) + np.radians(0.02)


def test_held_backlog_samples_return_to_their_keyframes_in_the_final_relinearisation():
    """isam2_final_relinearize puts the held samples back on their keyframes: the final estimate
    with the backlog held equals the one without (both the batch solution: test_graph_smoother)."""
    seq = simulate_thesis(1, rest_s=4.0, segment_s=4.0)
    opts = dict(isam2_final_relinearize=True, n_outer=5, isam2_relinearize_threshold=1e-5, slam_heading_walk_rad_per_sqrt_s=0.0,
                isam2_wildfire_threshold=0.0)
    a = estimators.run("fg-isam2", seq, full=True, online_slam_backlog_s=None, **opts)
    b = estimators.run("fg-isam2", seq, full=True, **opts)
    assert a.info["slam_backlog_held"] == 0 < b.info["slam_backlog_held"]
    assert a.info["factors"] == b.info["factors"]  # (the same factors in the end)
    assert np.degrees(_angle(a.final_keyframe_quat_wxyz, b.final_keyframe_quat_wxyz)).max() < 2e-3
    assert np.degrees(_angle(a.q_imu_cam_wxyz, b.q_imu_cam_wxyz)) < 2e-3


def test_a_negative_backlog_span_is_refused():
    with pytest.raises(ValueError, match="online_slam_backlog_s"):
        SmootherParams(online_slam_backlog_s=-1.0)
