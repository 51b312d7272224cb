"""The benchmark's own numbers reproduced: BROAD's example-code Madgwick (re-implemented in
fgfusion.methods.peers), the project's BROAD loader and fgfusion.metrics.score must give the
per-trial RMSEs of ``reference_results/results_madgwick.mat`` at β = 0.12 to 0.05°.

This pins the loader (fields, movement mask, NaN truth), the frames (ENU earth, IMU body, the
quaternion order) and the metric (error in the earth frame, heading/inclination split) at once.
"""

import importlib.util

import numpy as np
import pytest

from fgfusion import estimators, metrics
from fgfusion.datapath import data_path
from fgfusion.io import broad

BROAD = data_path("broad")
REF = BROAD / "reference_results" / "results_madgwick.mat"
METRICS = ("total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg")

pytestmark = pytest.mark.needs_data(REF)

# a spread: .mat and .hdf5, undisturbed and disturbed, the best and the worst trials
SUBSET = "01+07+15+26+28+32"
HAVE_NUMBA = importlib.util.find_spec("numba") is not None


def _reference():
    import scipy.io as sio

    ref = sio.loadmat(REF, squeeze_me=True)
    betas = np.asarray(ref["param_values"]["beta"].item(), dtype=float)
    k = int(np.flatnonzero(np.isclose(betas, 0.12))[0])
    return {m: {name[len("trial_"):]: float(ref[m][name].item()[k]) for name in ref[m].dtype.names}
            for m in METRICS}


def _check(seqs, engine):
    ref = _reference()
    worst = 0.0
    for s in seqs:
        track = estimators.run("madgwick", s, beta=0.12, engine=engine)
        sc = metrics.score(track, s.truth, s.meta["score_mask"]).as_dict()
        for m in METRICS:
            d = abs(sc[m] - ref[m][s.name])
            worst = max(worst, d)
            assert d < 0.05, f"{s.name} {m}: {sc[m]:.4f} vs reference {ref[m][s.name]:.4f}"
    return worst


def test_madgwick_reproduces_reference_subset():
    seqs = broad.load(BROAD, trials=SUBSET)
    assert {s.meta["format"] for s in seqs} == {"mat", "hdf5"}
    _check(seqs, "numba" if HAVE_NUMBA else "python")


@pytest.mark.skipif(not HAVE_NUMBA, reason="all 22 trials only with the compiled loop (numba)")
def test_madgwick_reproduces_reference_all_trials():
    seqs = broad.load(BROAD)
    assert len(seqs) == 22
    worst = _check(seqs, "numba")
    assert worst < 0.05


def test_reference_check_is_sensitive():
    # the check must be able to fail: a wrong β, or a wrong frame turn, moves trials by >> 0.05°
    s = broad.load(BROAD, trials="07")[0]
    ref = _reference()
    engine = "numba" if HAVE_NUMBA else "python"
    other = metrics.score(estimators.run("madgwick", s, beta=0.06, engine=engine), s.truth, s.meta["score_mask"])
    assert abs(other.total_rmse_deg - ref["total_rmse_deg"][s.name]) > 0.2
    tr = estimators.run("madgwick", s, beta=0.12, engine=engine)
    # NWU taken for ENU (a 90° heading slip) must show up in heading, not in inclination
    from fgfusion import rotations as rot
    wrong = type(tr)(tr.t, rot.mul(rot.conj(np.array([np.sqrt(0.5), 0, 0, np.sqrt(0.5)])), tr.quat_wxyz),
                     frame=tr.frame)
    sw = metrics.score(wrong, s.truth, s.meta["score_mask"])
    assert sw.heading_rmse_deg > 80
    assert abs(sw.inclination_rmse_deg - ref["inclination_rmse_deg"][s.name]) < 0.05


# ----------------------------------------------------------------------------------------------
# Mahony (own implementation after BROAD's C code) against results_mahony.mat: a slice of the
# 100 x 41 grid here (the corners, the TAGP point, an interior point); the full grid on all
# trials is benchmarks/bench_tune_broad.py.

REF_MAHONY = BROAD / "reference_results" / "results_mahony.mat"


def _mahony_reference():
    import scipy.io as sio

    ref = sio.loadmat(REF_MAHONY, squeeze_me=True)
    kp = np.asarray(ref["param_values"]["Kp"].item(), dtype=float)
    ki = np.asarray(ref["param_values"]["Ki"].item(), dtype=float)
    grids = {m: {name[len("trial_"):]: np.asarray(ref[m][name].item(), dtype=float) for name in ref[m].dtype.names}
             for m in METRICS}
    return kp, ki, grids


@pytest.mark.skipif(not HAVE_NUMBA, reason="the Mahony grid slice needs the compiled loop (numba)")
def test_mahony_reproduces_reference_grid_slice():
    kp, ki, ref = _mahony_reference()
    assert ref["total_rmse_deg"]["07_undisturbed_fast_rotation_B"].shape == (len(kp), len(ki)) == (100, 41)
    seqs = broad.load(BROAD, trials=SUBSET)
    # (Kp index, Ki index): the four corners, the TAGP point (0.74, 0.0012) and one inside
    points = [(0, 0), (0, 40), (99, 0), (99, 40), (36, 12), (10, 30)]
    worst = 0.0
    for s in seqs:
        for a, b in points:
            track = estimators.run("mahony", s, k_p=kp[a], k_i=ki[b], engine="numba")
            sc = metrics.score(track, s.truth, s.meta["score_mask"]).as_dict()
            for m in METRICS:
                d = abs(sc[m] - ref[m][s.name][a, b])
                worst = max(worst, d)
                assert d < 0.05, f"{s.name} Kp={kp[a]} Ki={ki[b]} {m}: {sc[m]:.4f} vs {ref[m][s.name][a, b]:.4f}"


def test_mahony_python_loop_equals_compiled_and_check_is_sensitive():
    # the plain-Python loop is the reference of the compiled one; a doubled gain (Kp taken for
    # the C code's twoKp) must move a trial far beyond the 0.05° tolerance
    from fgfusion.methods import peers

    s = broad.load(BROAD, trials="07")[0]
    n = 3000
    args = (s.imu.gyr[:n], s.imu.acc[:n], s.imu.mag[:n], 1.0 / float(np.median(np.diff(s.imu.t))))
    py = peers.mahony_broad(*args, k_p=0.74, k_i=0.004, engine="python")
    if HAVE_NUMBA:
        nb = peers.mahony_broad(*args, k_p=0.74, k_i=0.004, engine="numba")
        np.testing.assert_allclose(nb, py, atol=1e-12)
    kp, ki, ref = _mahony_reference()
    engine = "numba" if HAVE_NUMBA else "python"
    doubled = metrics.score(estimators.run("mahony", s, k_p=2 * 0.74, k_i=2 * 0.0012, engine=engine), s.truth,
                            s.meta["score_mask"])
    assert abs(doubled.total_rmse_deg - ref["total_rmse_deg"][s.name][36, 12]) > 0.2


@pytest.mark.skipif(not HAVE_NUMBA, reason="needs the compiled loop (numba)")
def test_mahony_reproduces_reference_where_the_full_grid_differs_most():
    # the cells of the whole 100 x 41 grid on the 22 trials that differ most from the reference
    # (fgfusion tune, docs/cli.md; 90 200 runs): on the attached-magnet trial at large gains
    # (0.042° at Kp=1.8, Ki=0.0006) and, among the undisturbed trials, at the smallest gains on
    # the slow translation (0.0063° at Kp=0.02, Ki=0.0008)
    kp, ki, ref = _mahony_reference()
    cells = {"32": [(89, 6), (72, 8)], "11": [(0, 8), (1, 3)]}  # (Kp, Ki) indices of the reference
    assert (kp[89], ki[6], kp[72], kp[0], ki[8]) == pytest.approx((1.8, 0.0006, 1.46, 0.02, 0.0008))
    for trial, points in cells.items():
        s = broad.load(BROAD, trials=trial)[0]
        for a, b in points:
            track = estimators.run("mahony", s, k_p=kp[a], k_i=ki[b], engine="numba")
            sc = metrics.score(track, s.truth, s.meta["score_mask"]).as_dict()
            for m in METRICS:
                d = abs(sc[m] - ref[m][s.name][a, b])
                assert d < 0.05, f"{s.name} Kp={kp[a]} Ki={ki[b]} {m}: {sc[m]:.4f} vs {ref[m][s.name][a, b]:.4f}"
