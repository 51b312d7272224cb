"""The shared SLAM preparation (``fgfusion.methods.fusion.prepare``): computed once per sequence and
configuration, recomputed whenever an option or a sample it reads changes, and a reused result
equal to a fresh one."""

from dataclasses import replace

import numpy as np
import pytest

from fgfusion import estimators
from fgfusion.fingerprints import ContentCache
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
    return calls


@pytest.fixture
def cache():
    """The caller's cache, passed explicitly (as the bench owns one per run)."""
    return ContentCache()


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


def test_every_slam_method_shares_one_preparation(seq, counted, cache):
    for name in ("slam", "fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact", "fuse-convex",
                 "fuse-mtf"):
        estimators.run(name, seq, cache=cache)
    assert len(counted) == 1
    assert cache.stats()["hits"] == 6


def test_a_cached_preparation_equals_a_fresh_one(seq, counted, cache):
    first = mf.prepare(seq, slam_noise_meas="rest", cache=cache)
    again = mf.prepare(seq, slam_noise_meas="thesis", cache=cache)  # the noise model is not part of the shared step
    assert len(counted) == 1
    cache.clear()
    fresh = mf.prepare(seq, slam_noise_meas="thesis", cache=cache)
    assert len(counted) == 2
    _same_inputs(again, fresh)
    np.testing.assert_array_equal(first.slam.R_track, fresh.slam.R_track)
    # and the methods' outputs are the same, cached or not
    cache.clear()
    a = estimators.run("fuse-t2t", seq, cache=cache)
    b = estimators.run("fuse-t2t", seq, cache=cache)
    np.testing.assert_array_equal(a.quat_wxyz, b.quat_wxyz)
    np.testing.assert_array_equal(a.cov, b.cov)


@pytest.mark.parametrize("option", [{"gravity": "free"}, {"failures": False}, {"time_offset": 0.02},
                                    {"ahrs": "robust"}, {"align_world": False}, {"acc_offset": "none"}])
def test_a_changed_option_is_recomputed(seq, counted, cache, option):
    mf.prepare(seq, cache=cache)
    changed = mf.prepare(seq, **option, cache=cache)
    assert len(counted) == 2
    cache.clear()
    _same_inputs(changed, mf.prepare(seq, **option, cache=cache))


@pytest.mark.parametrize("where", ["gyr", "acc", "mag", "slam", "meta"])
def test_one_changed_sample_is_recomputed(seq, counted, cache, where):
    mf.prepare(seq, cache=cache)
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
    mf.prepare(s2, cache=cache)
    assert len(counted) == 2
    mf.prepare(s2, cache=cache)
    mf.prepare(seq, cache=cache)
    assert len(counted) == 2


def test_a_trajectory_file_is_keyed_by_its_content(seq, counted, cache, tmp_path):
    from fgfusion.io.trajectory import write_trajectory

    path = tmp_path / "slam.txt"
    write_trajectory(path, seq.slam, "tum")
    a = mf.prepare(seq, slam=str(path), cache=cache)
    mf.prepare(seq, slam=str(path), cache=cache)
    assert len(counted) == 1
    q = seq.slam.quat_wxyz.copy()
    q[5] = q[6]
    write_trajectory(path, replace(seq.slam, quat_wxyz=q), "tum")  # same name, one pose changed
    b = mf.prepare(seq, slam=str(path), cache=cache)
    assert len(counted) == 2
    assert not np.array_equal(a.slam_nav.quat_wxyz, b.slam_nav.quat_wxyz)


def test_a_caller_cannot_change_the_cached_result(seq, counted, cache):
    inp = mf.prepare(seq, cache=cache)
    with pytest.raises(ValueError):
        inp.ahrs["quat"][0, 0] = 2.0
    with pytest.raises(ValueError):
        inp.slam_nav.quat_wxyz[0, 0] = 2.0
    inp.alignment.info["note"] = "mine"
    assert "note" not in mf.prepare(seq, cache=cache).alignment.info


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


def test_one_caller_cannot_change_another_callers_alignment(seq, counted, cache):
    """Each caller owns its Alignment: arrays read-only, ``info`` (its lists too) a copy of its own.
    Before, a shallow replace shared the cached alignment's arrays and the lists inside ``info``:
    a method appending to ``info["breaks"]`` or writing ``segment`` changed what the next method got
    (failed before the fix)."""
    first = mf.prepare(seq, cache=cache).alignment
    seg0 = first.segment.copy()
    try:
        first.segment[:] = 7
    except ValueError:
        pass
    first.info["breaks"].append(-1.0)
    again = mf.prepare(seq, cache=cache).alignment
    assert len(counted) == 1  # the same cached preparation
    np.testing.assert_array_equal(again.segment, seg0)
    assert -1.0 not in again.info["breaks"]
    with pytest.raises(ValueError):
        again.outlier[0] = True


def test_two_callers_caches_do_not_see_each_other(seq, counted):
    """Two callers at once (threads, as a parallel worker's tasks), each with its own cache passed
    explicitly: each cache holds its own preparation and serves its own second call, none is
    shared through hidden state, and a call given no cache shares nothing. Before, the cache was a
    context variable set by ``with caching(cache):``: a call made from another thread (a pool the
    caller submits to) silently ran without it, and ``estimators.run`` had no way to be given one
    (failed before: ``cache`` was an unknown parameter)."""
    import threading

    caches = [ContentCache(), ContentCache()]
    both_first = threading.Barrier(2)
    errors = []

    def caller(cache):
        try:
            estimators.run("slam", seq, cache=cache)
            both_first.wait(timeout=120)  # the two first calls done before either second call
            estimators.run("fuse-t2t", seq, cache=cache)
        except Exception as exc:  # noqa: BLE001 - re-raised in the test's thread
            errors.append(exc)

    threads = [threading.Thread(target=caller, args=(c,)) for c in caches]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors
    assert len(counted) == 2  # one preparation per cache, not one for both
    for c in caches:
        assert c.stats() == {"hits": 1, "misses": 1, "entries": 1}
    estimators.run("slam", seq)
    estimators.run("slam", seq)
    assert len(counted) == 4  # no cache given: nothing shared
    assert all(c.stats()["hits"] == 1 for c in caches)
    with pytest.raises(TypeError, match="ContentCache"):
        estimators.run("slam", seq, cache={})


def test_the_measurements_are_kept_per_noise_and_sync_options(seq, cache, monkeypatch):
    """prepare's SLAM measurements (Euler angles, R_meas, R_track, the schedule) computed once per
    preparation and option set, equal to fresh ones, read-only; another option set computed anew."""
    calls = []
    real = mf._slam_measurements
    monkeypatch.setattr(mf, "_slam_measurements", lambda *a, **kw: (calls.append(a[4:]), real(*a, **kw))[1])
    first = mf.prepare(seq, cache=cache)
    again = mf.prepare(seq, cache=cache)
    assert len(calls) == 1
    _same_inputs(first, again)
    _same_inputs(again, mf.prepare(seq))  # no cache: computed (a second call)
    held = mf.prepare(seq, sync="own-time", slam_noise_meas="thesis", cache=cache)
    assert len(calls) == 3 and not np.array_equal(held.slam.R_meas, first.slam.R_meas)
    assert "own-time (given)" in held.alignment.summary() and "hold" in again.alignment.summary()
    for a in (again.slam.z, again.slam.R_meas, again.schedule.index):
        with pytest.raises(ValueError):
            a[0] = 0
