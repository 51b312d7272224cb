"""The shared SLAM preparation (``fgfusion.methods.fusion.prepare``): computed once per sequence and
configuration, recomputed whenever an option or a sample it reads changes, and a reused result
equal to a fresh one."""

from dataclasses import replace

import numpy as np
import pytest

from fgfusion import estimators
from fgfusion.fingerprints import ContentCache, caching
from fgfusion.methods import fusion as mf
from fgfusion.sim.thesis import simulate_thesis


@pytest.fixture(scope="module")
def seq():
    return simulate_thesis(2, rest_s=10.0, segment_s=6.0)


@pytest.fixture
def counted(monkeypatch):
    """The number of times the expensive preparation really ran."""
    calls = []
    real = mf._prepare_core

    def core(sequence, **kw):
        calls.append(kw)
        return real(sequence, **kw)

    monkeypatch.setattr(mf, "_prepare_core", core)
    with caching(ContentCache()):  # the caller's cache, as the bench owns one per run
        yield calls


def _same_inputs(a: mf.FusionInputs, b: mf.FusionInputs) -> None:
    np.testing.assert_array_equal(a.ahrs["quat"], b.ahrs["quat"])
    np.testing.assert_array_equal(a.ahrs["rot_cov"], b.ahrs["rot_cov"])
    np.testing.assert_array_equal(a.slam_nav.quat_wxyz, b.slam_nav.quat_wxyz)
    np.testing.assert_array_equal(a.alignment.q_imu_cam_wxyz, b.alignment.q_imu_cam_wxyz)
    np.testing.assert_array_equal(a.alignment.q_nav_slam_wxyz, b.alignment.q_nav_slam_wxyz)
    np.testing.assert_array_equal(a.slam.z, b.slam.z)
    np.testing.assert_array_equal(a.slam.R_meas, b.slam.R_meas)
    np.testing.assert_array_equal(a.slam.R_track, b.slam.R_track)
    np.testing.assert_array_equal(a.schedule.index, b.schedule.index)
    assert a.alignment.summary() == b.alignment.summary()


def test_every_slam_method_shares_one_preparation(seq, counted):
    for name in ("slam", "fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact", "fuse-convex",
                 "fuse-mtf"):
        estimators.run(name, seq)
    assert len(counted) == 1
    assert mf.prepare_cache_stats()["hits"] == 6


def test_a_cached_preparation_equals_a_fresh_one(seq, counted):
    first = mf.prepare(seq, slam_noise_meas="rest")
    again = mf.prepare(seq, slam_noise_meas="thesis")  # the noise model is not part of the shared step
    assert len(counted) == 1
    mf.clear_prepare_cache()
    fresh = mf.prepare(seq, slam_noise_meas="thesis")
    assert len(counted) == 2
    _same_inputs(again, fresh)
    np.testing.assert_array_equal(first.slam.R_track, fresh.slam.R_track)
    # and the methods' outputs are the same, cached or not
    mf.clear_prepare_cache()
    a = estimators.run("fuse-t2t", seq)
    b = estimators.run("fuse-t2t", seq)
    np.testing.assert_array_equal(a.quat_wxyz, b.quat_wxyz)
    np.testing.assert_array_equal(a.cov, b.cov)


@pytest.mark.parametrize("option", [{"gravity": "free"}, {"failures": False}, {"time_offset": 0.02},
                                    {"ahrs": "robust"}, {"align_world": False}, {"acc_offset": "none"}])
def test_a_changed_option_is_recomputed(seq, counted, option):
    mf.prepare(seq)
    changed = mf.prepare(seq, **option)
    assert len(counted) == 2
    mf.clear_prepare_cache()
    _same_inputs(changed, mf.prepare(seq, **option))


@pytest.mark.parametrize("where", ["gyr", "acc", "mag", "slam", "meta"])
def test_one_changed_sample_is_recomputed(seq, counted, where):
    mf.prepare(seq)
    if where == "slam":
        q = seq.slam.quat_wxyz.copy()
        q[len(q) // 2] = [0.0, 1.0, 0.0, 0.0]
        s2 = replace(seq, slam=replace(seq.slam, quat_wxyz=q))
    elif where == "meta":
        s2 = replace(seq, meta=dict(seq.meta, rest_s=seq.meta["rest_s"] - 1.0))
    else:
        v = getattr(seq.imu, where).copy()
        v[len(v) // 2, 0] += 1e-3
        s2 = replace(seq, imu=replace(seq.imu, **{where: v}))
    mf.prepare(s2)
    assert len(counted) == 2
    mf.prepare(s2)
    mf.prepare(seq)
    assert len(counted) == 2


def test_a_trajectory_file_is_keyed_by_its_content(seq, counted, tmp_path):
    from fgfusion.io.trajectory import write_trajectory

    path = tmp_path / "slam.txt"
    write_trajectory(path, seq.slam, "tum")
    a = mf.prepare(seq, slam=str(path))
    mf.prepare(seq, slam=str(path))
    assert len(counted) == 1
    q = seq.slam.quat_wxyz.copy()
    q[5] = q[6]
    write_trajectory(path, replace(seq.slam, quat_wxyz=q), "tum")  # same name, one pose changed
    b = mf.prepare(seq, slam=str(path))
    assert len(counted) == 2
    assert not np.array_equal(a.slam_nav.quat_wxyz, b.slam_nav.quat_wxyz)


def test_a_caller_cannot_change_the_cached_result(seq, counted):
    inp = mf.prepare(seq)
    with pytest.raises(ValueError):
        inp.ahrs["quat"][0, 0] = 2.0
    with pytest.raises(ValueError):
        inp.slam_nav.quat_wxyz[0, 0] = 2.0
    inp.alignment.info["note"] = "mine"
    assert "note" not in mf.prepare(seq).alignment.info


def test_ahrs_auto_is_the_thesis_filter_with_a_magnetometer_and_robust_without(seq):
    """ahrs="auto" (the default): the thesis's filter where its sensors exist (the reproduction
    tables do not move), ahrs-ekf-robust's where there is no compass; named on the slam: line."""
    auto = estimators.run("fuse-mtf", seq)
    np.testing.assert_array_equal(auto.quat_wxyz, estimators.run("fuse-mtf", seq, ahrs="faithful").quat_wxyz)
    assert "AHRS faithful (auto: magnetometer)" in auto.alignment.summary()
    no_mag = replace(seq, imu=replace(seq.imu, mag=None))
    auto = estimators.run("fuse-mtf", no_mag)
    np.testing.assert_array_equal(auto.quat_wxyz, estimators.run("fuse-mtf", no_mag, ahrs="robust").quat_wxyz)
    assert "AHRS robust (auto: no magnetometer)" in auto.alignment.summary()
    assert "AHRS faithful (given)" in estimators.run("fuse-mtf", no_mag, ahrs="faithful").alignment.summary()


def test_sync_auto_holds_a_camera_rate_slam_and_uses_a_keyframe_rate_one_at_its_own_time(seq):
    """sync="auto" (the default of the fuse-* methods): the thesis's hold for its camera-rate SLAM
    (sim:thesis: unchanged), each sample once at its own time for a keyframe-rate stream (a held
    1 Hz keyframe is a stale pose for the next half second)."""
    auto = estimators.run("fuse-augmented", seq)
    np.testing.assert_array_equal(auto.quat_wxyz, estimators.run("fuse-augmented", seq, sync="hold").quat_wxyz)
    assert "sync hold (auto: SLAM every" in auto.alignment.summary()
    keep = np.zeros(len(seq.slam), bool)
    keep[::15] = True  # ~1 Hz
    s = seq.slam
    sparse = replace(seq, slam=replace(s, t=s.t[keep], quat_wxyz=s.quat_wxyz[keep],
                                       cov=None if s.cov is None else s.cov[keep], valid=s.valid[keep]))
    auto = estimators.run("fuse-augmented", sparse)
    np.testing.assert_array_equal(auto.quat_wxyz,
                                  estimators.run("fuse-augmented", sparse, sync="own-time").quat_wxyz)
    assert "sync own-time (auto: SLAM every" in auto.alignment.summary()


def test_one_caller_cannot_change_another_callers_alignment(seq, counted):
    """Each caller owns its Alignment: arrays read-only, ``info`` (its lists too) a copy of its own.
    Before, a shallow replace shared the cached alignment's arrays and the lists inside ``info``:
    a method appending to ``info["breaks"]`` or writing ``segment`` changed what the next method got
    (failed before the fix)."""
    first = mf.prepare(seq).alignment
    seg0 = first.segment.copy()
    try:
        first.segment[:] = 7
    except ValueError:
        pass
    first.info["breaks"].append(-1.0)
    again = mf.prepare(seq).alignment
    assert len(counted) == 1  # the same cached preparation
    np.testing.assert_array_equal(again.segment, seg0)
    assert -1.0 not in again.info["breaks"]
    with pytest.raises(ValueError):
        again.outlier[0] = True
