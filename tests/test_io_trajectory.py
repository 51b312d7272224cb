"""Trajectory readers/writers: round trips, column-order pins against the real files, errors."""


import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgfusion import rotations as rot
from fgfusion.datapath import data_path
from fgfusion.io import trajectory as tj
from fgfusion.types import OrientationTrack

EVO = data_path("trajectories", "evo_testdata")


def _random_track(n=50, seed=0, with_cov=False):
    rng = np.random.default_rng(seed)
    q = rot.from_rotation(Rotation.random(n, random_state=seed))
    t = 1.4e9 + np.cumsum(rng.uniform(0.004, 0.02, n))
    cov = None
    if with_cov:
        a = rng.normal(size=(n, 3, 3)) * 1e-2
        cov = a @ np.swapaxes(a, 1, 2) + 1e-6 * np.eye(3)
    return OrientationTrack(t, q, cov=cov, frame="world", extras={"position": rng.normal(size=(n, 3))})


def _same_rotation(p, q, tol=1e-7):
    return np.max(np.degrees(rot.angle_between(p, q))) < tol


@pytest.mark.parametrize("fmt", ["tum", "euroc", "openvins", "kitti"])
def test_round_trip(tmp_path, fmt):
    tr = _random_track(with_cov=(fmt == "openvins"))
    f = tmp_path / f"traj.{fmt}"
    kw = {"times_path": tmp_path / "times.txt"} if fmt == "kitti" else {}
    tj.write_trajectory(f, tr, fmt, **kw)
    rkw = {"times": tmp_path / "times.txt"} if fmt == "kitti" else {}
    back = tj.read_trajectory(f, "auto", **rkw)
    assert tj.detect_format(f) == fmt
    assert len(back) == len(tr)
    # ns stamps for EuRoC, 1e-9 s printing elsewhere: both well below a microsecond
    np.testing.assert_allclose(back.t, tr.t, rtol=0, atol=1e-6)
    assert _same_rotation(back.quat_wxyz, tr.quat_wxyz, tol=1e-5)
    np.testing.assert_allclose(back.extras["position"], tr.extras["position"], atol=1e-8)
    if fmt == "openvins":
        np.testing.assert_allclose(back.cov, tr.cov, rtol=1e-8, atol=1e-15)


def test_tum_column_order_is_xyzw(tmp_path):
    # +90° yaw: w = cos45, z = sin45; TUM must store it as qx qy qz qw = 0 0 s c
    c = np.cos(np.pi / 4)
    tr = OrientationTrack(np.array([0.0, 1.0]), np.array([[c, 0, 0, c]] * 2), frame="world")
    f = tmp_path / "yaw.txt"
    tj.write_tum(f, tr, positions=np.array([[1.0, 2.0, 3.0]] * 2))
    row = np.loadtxt(f)[0]
    np.testing.assert_allclose(row, [0.0, 1, 2, 3, 0, 0, c, c], atol=1e-9)
    # and scipy (x-first) reading those columns agrees it is +90° about z
    assert np.isclose(Rotation.from_quat(row[4:8]).as_euler("ZYX")[0], np.pi / 2)


@pytest.mark.needs_data(EVO / "V102_groundtruth.csv")
def test_euroc_csv_is_w_first_real_file():
    tr = tj.read_euroc_csv(EVO / "V102_groundtruth.csv")
    # first row of the file: 1403715524907143168, p = 0.515356,1.996773,0.971104, q_w..z = 0.161996,0.789985,-0.205376,0.554528
    q0 = np.array([0.161996, 0.789985, -0.205376, 0.554528])
    assert _same_rotation(tr.quat_wxyz[0], q0 / np.linalg.norm(q0), tol=1e-6)
    np.testing.assert_allclose(tr.extras["position"][0], [0.515356, 1.996773, 0.971104])
    assert tr.t[0] == pytest.approx(1403715524.907143168, abs=1e-6)
    assert tr.extras["gyro_bias"].shape == (len(tr), 3)
    # 200 Hz
    assert np.median(np.diff(tr.t)) == pytest.approx(0.005, abs=1e-6)


@pytest.mark.needs_data(EVO / "KITTI_00_gt.txt", EVO / "KITTI_00_gt_times.txt")
def test_kitti_real_file_matches_matrix_rows():
    tr = tj.read_kitti(EVO / "KITTI_00_gt.txt", times=EVO / "KITTI_00_gt_times.txt")
    raw = np.loadtxt(EVO / "KITTI_00_gt.txt")
    k = 100
    R = raw[k].reshape(3, 4)[:, :3]
    np.testing.assert_allclose(rot.to_matrix(tr.quat_wxyz[k]), R, atol=1e-5)
    np.testing.assert_allclose(tr.extras["position"][k], raw[k].reshape(3, 4)[:, 3])
    assert tr.t[1] == pytest.approx(0.1037359)


def test_kitti_needs_time(tmp_path):
    f = tmp_path / "poses.txt"
    f.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ValueError, match="rate_hz"):
        tj.read_kitti(f)
    tr = tj.read_kitti(f, rate_hz=10.0)
    np.testing.assert_allclose(tr.t, [0.0, 0.1])


def test_missing_truncated_and_backwards(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        tj.read_trajectory(tmp_path / "nope.txt")
    tr = _random_track(5)
    f = tmp_path / "t.txt"
    tj.write_tum(f, tr)
    text = f.read_text().rstrip("\n")
    f.write_text(text[: text.rfind(" ")] + "\n")  # cut the last row short
    with pytest.raises(ValueError, match=r"t\.txt:\d+: expected 8 columns"):
        tj.read_tum(f)
    g = tmp_path / "back.txt"
    g.write_text("1.0 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="back.txt:2: .*backwards"):
        tj.read_tum(g)
    h = tmp_path / "norm.txt"
    h.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1.5\n")
    with pytest.raises(ValueError, match="norm.txt:2: quaternion norm"):
        tj.read_tum(h)


@pytest.mark.needs_data(EVO / "V102.txt")
def test_duplicates_real_file():
    f = EVO / "V102.txt"
    with pytest.raises(ValueError, match="repeats"):
        tj.read_tum(f)
    tr = tj.read_tum(f, on_duplicate="drop")
    raw = np.loadtxt(f)
    assert len(tr) == len(np.unique(raw[:, 0]))
