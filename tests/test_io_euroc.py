"""EuRoC / ASL loader: layout, frames (z-up world, body = imu0), truth formats, camera, errors."""


import numpy as np
import pytest

from fgfusion import datasets, metrics
from fgfusion import rotations as rot
from fgfusion.datapath import data_path
from fgfusion.io import euroc, trajectory

ROOT = data_path("euroc_v101_micro")
MAV0 = ROOT / "mav0"
TUM = MAV0 / "state_groundtruth_estimate0" / "groundtruth_tum_openvins.txt"

pytestmark = pytest.mark.needs_data(MAV0)


@pytest.fixture(scope="module")
def seq():
    return datasets.load(f"euroc:{ROOT}")[0]


def test_imu_truth_and_frames(seq):
    assert seq.nav_frame == "ENU" and seq.imu.frame == euroc.BODY_FRAME
    assert seq.imu.mag is None and not seq.has_mag
    assert len(seq.imu) == 29120 and seq.imu.rate_hz == pytest.approx(200.0, rel=1e-3)
    first = np.loadtxt(MAV0 / "imu0" / "data.csv", delimiter=",", skiprows=1, max_rows=1)
    assert seq.imu.t[0] == pytest.approx(first[0] * 1e-9, abs=1e-6)
    np.testing.assert_allclose(seq.imu.gyr[0], first[1:4])
    np.testing.assert_allclose(seq.imu.acc[0], first[4:7])
    # truth from the TUM-order file: x-first in the file, w-first in the track
    row = np.loadtxt(TUM, skiprows=1, max_rows=1)
    q = row[[7, 4, 5, 6]]
    assert rot.angle_between(seq.truth.quat_wxyz[0], q / np.linalg.norm(q)) < 1e-6
    np.testing.assert_allclose(seq.truth.extras["position"][0], row[1:4])
    assert seq.meta["heading_observable"] is False


def test_rest_and_gravity_aligned_world(seq):
    # the MAV sits on the floor for ≈ 4.7 s (rotors running)
    assert 3.5 < seq.meta["rest_s"] < 5.5
    rest = seq.meta["rest_mask"]
    q, _, inside = metrics.resample(seq.truth, seq.imu.t[rest])
    assert inside.sum() > 400
    q = q[inside]
    assert np.degrees(rot.angle_between(q, q[0])).max() < 0.5
    # z-up world, body = imu0: the truth turns the specific force at rest close to +z
    # (a z-down world or a body mismatch would be ~180° or ~90° off; V1_01 shows a 2.8° offset)
    a = rot.rotate(q, seq.imu.acc[rest][inside]).mean(axis=0)
    tilt = np.degrees(np.arccos(a[2] / np.linalg.norm(a)))
    assert tilt < 4.0
    assert seq.meta["truth_rest_tilt_deg"] == pytest.approx(tilt, abs=0.3)


def test_truth_tilt_fix_aligns_rest():
    s = euroc.load(ROOT, camera=False, truth_tilt_fix=True)[0]
    rest = s.meta["rest_mask"]
    q, _, inside = metrics.resample(s.truth, s.imu.t[rest])
    a = rot.rotate(q[inside], s.imu.acc[rest][inside]).mean(axis=0)
    assert np.degrees(np.arccos(a[2] / np.linalg.norm(a))) < 0.3


def test_camera_stream(seq):
    cam = seq.camera
    assert cam is not None and len(cam) == 95 and (cam.width, cam.height) == (752, 480)
    np.testing.assert_allclose(cam.K, [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]])
    np.testing.assert_allclose(cam.dist, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    T = euroc.read_sensor_yaml(MAV0 / "cam0" / "sensor.yaml")["T_BS"]
    np.testing.assert_allclose(rot.to_matrix(cam.q_imu_cam_wxyz), T[:3, :3], atol=1e-6)
    np.testing.assert_allclose(cam.p_imu_cam, T[:3, 3])
    stamps = np.loadtxt(MAV0 / "cam0" / "data.csv", delimiter=",", usecols=0, dtype=np.int64)
    np.testing.assert_allclose(cam.t, stamps * 1e-9, atol=1e-6)
    img = cam.frame(3)
    assert img.shape == (480, 752) and img.dtype == np.uint8 and img.std() > 5


def _layout(tmp_path, with_gt=True):
    mav = tmp_path / "X" / "mav0"
    (mav / "imu0").mkdir(parents=True)
    for f in ("data.csv", "sensor.yaml"):
        (mav / "imu0" / f).symlink_to(MAV0 / "imu0" / f)
    if with_gt:
        (mav / "state_groundtruth_estimate0").mkdir()
    return mav


def test_groundtruth_in_euroc_csv(tmp_path, seq):
    mav = _layout(tmp_path)
    trajectory.write_euroc_csv(mav / "state_groundtruth_estimate0" / "data.csv", seq.truth)
    s = euroc.load(tmp_path / "X", camera=False)[0]
    assert s.camera is None and s.meta["groundtruth_file"].endswith("data.csv")
    assert np.degrees(rot.angle_between(s.truth.quat_wxyz, seq.truth.quat_wxyz)).max() < 1e-5
    np.testing.assert_allclose(s.truth.t, seq.truth.t, atol=1e-6)


def test_missing_image_reported(tmp_path):
    mav = _layout(tmp_path, with_gt=False)
    (mav / "cam0" / "data").mkdir(parents=True)
    (mav / "cam0" / "sensor.yaml").symlink_to(MAV0 / "cam0" / "sensor.yaml")
    lines = (MAV0 / "cam0" / "data.csv").read_text().splitlines()
    (mav / "cam0" / "data.csv").write_text("\n".join(lines[:4]) + "\n")
    for line in lines[1:3]:  # two of the three images present
        name = line.split(",")[1]
        (mav / "cam0" / "data" / name).symlink_to(MAV0 / "cam0" / "data" / name)
    s = euroc.load(tmp_path / "X")[0]
    assert s.truth is None
    assert len(s.camera) == 2 and s.meta["cam0_missing"] == 1


def test_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere"):
        euroc.load(tmp_path / "nothere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="imu0/data.csv"):
        euroc.load(tmp_path / "empty")
    mav = tmp_path / "T" / "mav0" / "imu0"
    mav.mkdir(parents=True)
    text = (MAV0 / "imu0" / "data.csv").read_text().splitlines()[:50]
    (mav / "data.csv").write_text("\n".join(text) + "\n" + text[-1][:30] + "\n")  # truncated last row
    with pytest.raises(ValueError, match=r"imu0/data.csv:51: expected 7 comma-separated columns"):
        euroc.load(tmp_path / "T", on_invalid="error")
    # by default the cut row is dropped (its stamp does not parse) and counted
    s = euroc.load(tmp_path / "T")[0]
    assert len(s.imu) == 49 and s.meta["repairs"]["imu"]["bad_stamps"] == 1
    assert s.meta["repairs"]["imu"]["rows"]["bad_stamps"] == [51]
