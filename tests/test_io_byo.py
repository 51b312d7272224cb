"""Bring your own data: the csv and rosbag kinds against the native loaders, and --out.

Bags are written with rosbags' own writers (into tmp dirs) from slices of shared recordings: a
BROAD trial as ROS 1 and ROS 2 (mcap), EuRoC V1_01 with a real VI-SLAM run as PoseStamped (ROS 2
sqlite3). The loaders must give the native loaders' data, and the estimators the same estimates.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgfusion import cli, datapath, datasets, estimators
from fgfusion import rotations as rot
from fgfusion.io import broad, csvfile, estimate, euroc, trajectory
from fgfusion.types import Sequence

pytest.importorskip("rosbags")
from fgfusion.io import rosbag  # noqa: E402

DATA = datapath.data_root()
BROAD_TRIAL = DATA / "broad" / "07_undisturbed_fast_rotation_B.hdf5"
EUROC = DATA / "euroc_v101_micro"
VISLAM = DATA / "trajectories" / "rpg_euroc_v101_vislam_ba" / "stamped_ba_estimate0.txt"
XIO = DATA / "no_groundtruth_samples" / "xio_fusion" / "sensor_data.csv"

pytestmark = pytest.mark.needs_data("broad/07_undisturbed_fast_rotation_B.hdf5", "euroc_v101_micro/mav0/imu0/data.csv",
                                    "trajectories/rpg_euroc_v101_vislam_ba/stamped_ba_estimate0.txt",
                                    "no_groundtruth_samples/xio_fusion/sensor_data.csv")


def _max_angle_deg(a, b) -> float:
    return float(np.degrees(rot.angle_between(a.quat_wxyz, b.quat_wxyz)).max())


@pytest.fixture(scope="module")
def broad_slice():
    return rosbag.head(broad.load_trial(BROAD_TRIAL), 32.0)  # 26 s of rest + 6 s of fast rotation


@pytest.fixture(scope="module")
def euroc_native():
    native = euroc.load(EUROC)[0]
    native.slam = trajectory.read_trajectory(VISLAM, frame="slam", name="slam", on_duplicate="drop")
    return native


@pytest.fixture(scope="module")
def broad_bags(broad_slice, tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    # receive times 3 ms after the stamps: the loader must use the header stamps
    b1 = rosbag.write_sequence(d / "broad.bag", broad_slice, version=1, receive_delay_s=0.003)
    b2 = rosbag.write_sequence(d / "broad_ros2", broad_slice, version=2, storage="mcap", receive_delay_s=0.003)
    return b1, b2


@pytest.mark.parametrize("which", [0, 1], ids=["ros1", "ros2-mcap"])
def test_broad_bag_same_data_and_estimates_as_native(broad_slice, broad_bags, which):
    bag = datasets.load(f"rosbag:{broad_bags[which]}")[0]
    ref = broad_slice
    assert bag.nav_frame == "ENU" and bag.imu.frame == "broad_imu" and "REP 103" in bag.meta["frames"]
    assert bag.meta["topics"]["truth"] == "/ground_truth/pose" and bag.meta["topics"]["slam"] is None
    np.testing.assert_allclose(bag.imu.t, ref.imu.t, atol=1e-9, rtol=0)  # stamps, not receive times
    np.testing.assert_array_equal(bag.imu.gyr, ref.imu.gyr)
    np.testing.assert_allclose(bag.imu.mag, ref.imu.mag, rtol=1e-12)  # tesla on the wire, µT back
    np.testing.assert_array_equal(bag.truth.valid, ref.truth.valid)
    assert _max_angle_deg(bag.truth, ref.truth) < 1e-4  # acos noise of identical unit quaternions is ~1e-6 deg
    ref.meta["rest_s"] = bag.meta["rest_s"]  # same characterisation window for both
    for method in ("vqf", "fg-batch") if which == 0 else ("vqf",):
        a, b = estimators.run(method, ref), estimators.run(method, bag)
        assert _max_angle_deg(a, b) < 0.01, method


def test_euroc_bag_with_vislam_same_as_native(euroc_native, tmp_path):
    ref = rosbag.head(euroc_native, 30.0)
    path = rosbag.write_sequence(tmp_path / "euroc_ros2", ref, version=2, storage="sqlite3",
                                 truth_topic="/vicon/pose", slam_topic="/vislam/pose")
    bag = datasets.load(f"rosbag:{path}")[0]
    assert bag.meta["topics"]["slam"] == "/vislam/pose" and bag.meta["topics"]["truth"] == "/vicon/pose"
    assert bag.imu.mag is None
    np.testing.assert_allclose(bag.imu.t, ref.imu.t, atol=1e-9, rtol=0)
    np.testing.assert_allclose(bag.slam.t, ref.slam.t, atol=1e-9, rtol=0)
    assert _max_angle_deg(bag.slam, ref.slam) < 1e-4  # acos noise of identical unit quaternions is ~1e-6 deg
    np.testing.assert_allclose(bag.slam.extras["position"], ref.slam.extras["position"], atol=1e-12)
    ref.meta.update(rest_s=bag.meta["rest_s"], rest_mask=bag.meta["rest_mask"])
    for method in ("vqf", "fg-batch"):
        a, b = estimators.run(method, ref), estimators.run(method, bag)
        assert _max_angle_deg(a, b) < 0.01, method


def test_topics_by_type_or_one_line_error(broad_slice, tmp_path):
    from fgfusion.types import OrientationTrack

    tr = broad_slice.truth.subset(np.arange(5000, 5050))
    short = Sequence(broad_slice.imu.slice(5000, 5050), "s", "ENU", truth=tr,
                     slam=OrientationTrack(tr.t, tr.quat_wxyz, frame="slam", name="slam"), meta={})
    p = rosbag.write_sequence(tmp_path / "two.bag", short, version=1, truth_topic="/odom_a", slam_topic="/odom_b")
    with pytest.raises(ValueError, match=r"several slam topics: /odom_a, /odom_b; name one with slam=TOPIC"):
        datasets.load(f"rosbag:{p}")
    s = datasets.load(f"rosbag:{p}:truth=/odom_a,slam=/odom_b")[0]
    assert s.meta["topics"]["truth"] == "/odom_a" and len(s.slam) == 50
    ned = datasets.load(f"rosbag:{p}:truth=/odom_a,slam=/odom_b,nav=NED")[0]
    assert ned.nav_frame == ned.truth.frame == "NED" and "world/navigation frame NED" in ned.meta["frames"]
    assert cli.main(["run", "--dataset", f"rosbag:{p}", "--method", "vqf"]) == 2  # one line, no traceback
    with pytest.raises(ValueError, match=r"imu=/nope is not a topic of the bag; topics: /imu/data \(sensor_msgs"):
        datasets.load(f"rosbag:{p}:imu=/nope")
    with pytest.raises(ValueError, match=r"imu topic /odom_a is a geometry_msgs/msg/PoseStamped"):
        datasets.load(f"rosbag:{p}:imu=/odom_a")
    rows = rosbag.inspect(p)
    assert [(r["topic"], r["count"]) for r in rows] == [("/imu/data", 50), ("/imu/mag", 50), ("/odom_a", 50),
                                                         ("/odom_b", 50)]
    assert abs(rows[0]["rate_hz"] - broad_slice.imu.rate_hz) < 1e-3


def test_csv_recognises_xio_and_euroc_headers():
    s = datasets.load(f"csv:{XIO}")[0]
    assert s.meta["units"] == {"time": "s (header)", "gyr": "deg/s (header)", "acc": "g (header)",
                               "mag": "uT (header)"}
    raw = np.genfromtxt(XIO, delimiter=",", skip_header=1)
    np.testing.assert_allclose(s.imu.gyr, np.radians(raw[:, 1:4]), rtol=1e-12)
    np.testing.assert_allclose(s.imu.acc, raw[:, 4:7] * 9.80665, rtol=1e-12)
    assert s.meta["unit_warnings"] == []
    e = datasets.load(f"csv:{EUROC}/mav0/imu0/data.csv")[0]
    ref = euroc.read_imu_csv(EUROC / "mav0" / "imu0" / "data.csv")
    np.testing.assert_array_equal(e.imu.t, ref.t)  # integer ns split exactly, as the EuRoC loader does
    np.testing.assert_array_equal(e.imu.acc, ref.acc)


def test_csv_column_map_units_and_warnings(tmp_path):
    raw = np.genfromtxt(XIO, delimiter=",", skip_header=1)[:2000]
    f = tmp_path / "log.csv"
    # ms time stamps, gyro in deg/s, acc in g, mag in gauss, under names the recogniser does not know
    body = np.column_stack([raw[:, 0] * 1e3, raw[:, 1:7], raw[:, 7:10] / 100.0])
    np.savetxt(f, body, delimiter=";", header="stamp_ms;p;q;r;u;v;w;h1;h2;h3", comments="")
    # stamp_ms is a time in ms (a unit as the name's last token); the others are unknown names
    with pytest.raises(ValueError, match="no column recognised for gyr x/y/z, acc x/y/z; name them with columns="):
        csvfile.load(f)
    cols = "stamp_ms+p+q+r+u+v+w+h1+h2+h3"
    s = datasets.load(f"csv:{f}:columns={cols},time=ms,gyr=deg/s,acc=g,mag=gauss")[0]
    np.testing.assert_allclose(s.imu.t, raw[:, 0], atol=1e-12)
    np.testing.assert_allclose(s.imu.mag, raw[:, 7:10], rtol=1e-12)
    assert s.meta["unit_warnings"] == []
    # wrong units stated: the data say so
    w = datasets.load(f"csv:{f}:columns={cols},time=ms,gyr=rad/s,acc=m/s2,mag=uT")[0].meta["unit_warnings"]
    assert any("about 1 g" in x for x in w) and any("gauss" in x for x in w)
    # a deg/s gyro read as rad/s
    fast = body.copy()
    fast[:, 1:4] = 600.0 * np.sign(np.sin(np.arange(len(fast))))[:, None]
    np.savetxt(f, fast, delimiter=";", header="stamp_ms;p;q;r;u;v;w;h1;h2;h3", comments="")
    w = datasets.load(f"csv:{f}:columns={cols},time=ms,gyr=rad/s,acc=g,mag=gauss")[0].meta["unit_warnings"]
    assert any("deg/s read as rad/s" in x for x in w)
    # auto time unit: ms stamps at 100 Hz are recognised as ms
    assert datasets.load(f"csv:{f}:columns={cols}")[0].meta["units"]["time"] == "ms (data)"


def test_out_tum_csv_and_bag_round_trip(broad_slice, tmp_path, capsys):
    src = rosbag.write_sequence(tmp_path / "in.bag", Sequence(broad_slice.imu.slice(0, 1000), "x", "ENU", meta={}),
                                version=1)
    outs = {}
    for name in ("est.txt", "est.csv", "est.bag", "est_ros2"):
        assert cli.main(["run", "--dataset", f"rosbag:{src}", "--method", "vqf", "--out", str(tmp_path / name)]) == 0
        outs[name] = tmp_path / name
    track = estimators.run("vqf", datasets.load(f"rosbag:{src}")[0])
    tum = trajectory.read_tum(outs["est.txt"])
    assert _max_angle_deg(tum, track) < 1e-4  # acos noise of identical unit quaternions is ~1e-6 deg
    back = estimate.read_estimate_csv(outs["est.csv"])
    assert _max_angle_deg(back, track) < 1e-4 and back.frame == "ENU"
    np.testing.assert_allclose(back.extras["gyro_bias"], track.extras["gyro_bias"], rtol=1e-8, atol=1e-12)
    assert (tmp_path / "est.csv").read_text().splitlines()[2] == estimate.CSV_HEADER
    # the bags: PoseWithCovarianceStamped with the header stamps of the estimate
    for name in ("est.bag", "est_ros2"):
        rows = rosbag.inspect(outs[name])
        assert rows[0]["type"] == "geometry_msgs/msg/PoseWithCovarianceStamped" and rows[0]["count"] == len(track)


def test_bag_covariance_is_turned_to_fixed_axes(tmp_path):
    """Our right-perturbation covariance Σ_b becomes R Σ_b Rᵀ on the wire (the message's fixed axes)
    and back: checked with scipy's rotation matrices."""
    from fgfusion.types import OrientationTrack

    rng = np.random.default_rng(3)
    q = rot.from_rotation(Rotation.random(5, random_state=4))
    A = rng.normal(size=(5, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) * 1e-4
    track = OrientationTrack(np.arange(5) * 0.1 + 10.0, q, cov, frame="ENU")
    p = rosbag.write_track(tmp_path / "c.bag", track, version=1)
    reader = rosbag.open_reader(p)
    try:
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
    finally:
        reader.close()
    for i, m in enumerate(msgs):
        c6 = np.asarray(m.pose.covariance).reshape(6, 6)
        R = Rotation.from_quat(rot.wxyz_to_xyzw(q[i])).as_matrix()
        np.testing.assert_allclose(c6[3:, 3:], R @ cov[i] @ R.T, rtol=1e-9, atol=1e-15)
        assert c6[0, 0] == -1.0


def test_inspect_cli(broad_slice, tmp_path, capsys):
    p = rosbag.write_sequence(tmp_path / "i.bag", Sequence(broad_slice.imu.slice(0, 500), "x", "ENU", meta={}),
                              version=1)
    assert cli.main(["datasets", "--inspect", str(p)]) == 0
    out = capsys.readouterr().out
    assert "/imu/data" in out and "sensor_msgs/msg/Imu" in out and "285.71" in out
    assert cli.main(["datasets", "--inspect", str(XIO)]) == 0
    assert "deg/s (header)" in capsys.readouterr().out


def test_camera_images_and_a_slower_magnetometer(broad_slice, euroc_native, tmp_path):
    native = euroc_native
    seq = rosbag.head(native, 6.0)
    seq.camera = native.camera
    p = rosbag.write_sequence(tmp_path / "cam", seq, version=2, max_images=5)
    bag = datasets.load(f"rosbag:{p}")[0]
    assert bag.meta["topics"]["camera"] == "/cam0/image_raw" and len(bag.camera) == 5
    np.testing.assert_allclose(bag.camera.t, native.camera.t[:5], atol=1e-9, rtol=0)
    np.testing.assert_array_equal(bag.camera.K, native.camera.K)
    np.testing.assert_array_equal(bag.camera.dist, native.camera.dist[:4])
    for i in (0, 4):
        np.testing.assert_array_equal(bag.camera.frame(i), native.camera.frame(i))
    # a magnetometer at a third of the IMU rate: linearly interpolated onto the IMU stamps
    short = Sequence(broad_slice.imu.slice(0, 2000), "x", "ENU", meta={})
    q = rosbag.write_sequence(tmp_path / "mag3.bag", short, version=1, mag_every=3)
    m = datasets.load(f"rosbag:{q}")[0]
    assert m.meta["mag_resampled"]
    t, mag = short.imu.t, short.imu.mag
    want = np.stack([np.interp(t, t[::3], mag[::3, j]) for j in range(3)], axis=1)
    np.testing.assert_allclose(m.imu.mag, want, rtol=1e-12, atol=1e-9)


def test_slam_with_covariance_and_odometry_truth(broad_slice, tmp_path):
    """SLAM as PoseWithCovarianceStamped: its covariance comes back as our right-perturbation 3×3
    (the wire holds R Σ Rᵀ, checked with scipy); the truth as nav_msgs/Odometry."""
    from fgfusion.types import OrientationTrack

    sl = broad_slice.truth.subset(np.arange(8000, 8100))
    rng = np.random.default_rng(1)
    A = rng.normal(size=(100, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) * 1e-4
    slam = OrientationTrack(sl.t, sl.quat_wxyz, cov, frame="slam", name="slam")
    seq = Sequence(broad_slice.imu.slice(8000, 8100), "x", "ENU", slam=slam, truth=sl, meta={})
    p = rosbag.write_sequence(tmp_path / "cov.bag", seq, version=1, slam_type="PoseWithCovarianceStamped",
                              truth_type="Odometry", truth_topic="/mocap/odom", slam_topic="/orb/pose")
    bag = datasets.load(f"rosbag:{p}")[0]
    np.testing.assert_allclose(bag.slam.cov, cov, rtol=1e-9, atol=1e-15)
    assert _max_angle_deg(bag.truth, sl) < 1e-4 and bag.meta["topics"]["truth"] == "/mocap/odom"
    reader = rosbag.open_reader(p)
    try:
        c = [x for x in reader.connections if x.topic == "/orb/pose"]
        m = reader.deserialize(next(reader.messages(connections=c))[2], c[0].msgtype)
    finally:
        reader.close()
    R = Rotation.from_quat(rot.wxyz_to_xyzw(sl.quat_wxyz[0])).as_matrix()
    np.testing.assert_allclose(np.asarray(m.pose.covariance).reshape(6, 6)[3:, 3:], R @ cov[0] @ R.T, rtol=1e-9)


def test_zero_header_stamps_fall_back_to_receive_times(broad_slice, tmp_path):
    short = Sequence(broad_slice.imu.slice(0, 300), "x", "ENU", meta={})
    t_real = short.imu.t.copy() + 100.0
    short.imu.t = np.zeros(300)  # a driver that never fills header.stamp (set after validation)
    short.imu.mag = None
    p = rosbag.write_sequence(tmp_path / "z.bag", short, version=1, receive_t=t_real)
    s = datasets.load(f"rosbag:{p}")[0]
    np.testing.assert_allclose(s.imu.t, t_real, atol=1e-9, rtol=0)
    assert s.meta["stamp_source"]["/imu/data"].startswith("bag receive time")
