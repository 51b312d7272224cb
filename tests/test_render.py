"""Rendered camera (fgfusion.sim.render): geometry checked against independent relations —
two views from one centre are related by the infinite homography K R₂ᵀ R₁ K⁻¹, OpenCV's own
undistortion of a distorted render gives the undistorted render — and the stream's conventions."""

import numpy as np
import pytest

from fgfusion import rotations as rot
from fgfusion.sim import render

cv2 = pytest.importorskip("cv2")

W, H = 320, 240


def _interior(mask, border=12):
    m = mask.copy()
    m[:border] = m[-border:] = False
    m[:, :border] = m[:, -border:] = False
    return m


def test_pure_rotation_views_are_related_by_the_infinite_homography():
    room = render.Room(seed=3, texel_m=0.007)
    K = render.intrinsics(W, H, 60.0)
    c = np.array([0.2, -0.1, 0.1])
    R1 = rot.to_matrix(rot.from_euler_zyx(0.05, -0.1, 0.3)) @ render._R_IMU_CAM_DEFAULT
    R2 = rot.to_matrix(rot.from_euler_zyx(0.12, -0.05, 0.38)) @ render._R_IMU_CAM_DEFAULT
    im1 = render.render_view(room, R1, c, K, W, H)
    im2 = render.render_view(room, R2, c, K, W, H)
    Hm = K @ R2.T @ R1 @ np.linalg.inv(K)
    pred = cv2.warpPerspective(im1, Hm, (W, H), flags=cv2.INTER_LINEAR)
    valid = cv2.warpPerspective(np.ones_like(im1), Hm, (W, H), flags=cv2.INTER_NEAREST) > 0.5
    m = _interior(valid)
    assert m.mean() > 0.5
    err = np.abs(pred - im2)[m].mean()
    # the wrong composition (a convention error) must look clearly worse
    Hbad = K @ R1.T @ R2 @ np.linalg.inv(K)
    bad = np.abs(cv2.warpPerspective(im1, Hbad, (W, H)) - im2)[m].mean()
    assert err < 4.0, err
    assert bad > 3 * err
    # a translated centre breaks the pure-rotation relation (the walls are 1–3 m away)
    im3 = render.render_view(room, R2, c + np.array([0.3, 0.0, 0.0]), K, W, H)
    assert np.abs(pred - im3)[m].mean() > 2 * err


def test_distorted_render_undistorts_to_the_pinhole_render():
    room = render.Room(seed=4, texel_m=0.007)
    K = render.intrinsics(W, H, 60.0)
    dist = np.array([-0.25, 0.06, 0.001, -0.001])
    R = render._R_IMU_CAM_DEFAULT
    c = np.zeros(3)
    pin = render.render_view(room, R, c, K, W, H)
    dis = render.render_view(room, R, c, K, W, H, dist)
    und = cv2.undistort(dis, K, dist)
    m = _interior(np.ones((H, W), bool), 40)
    err = np.abs(und - pin)[m].mean()
    assert err < 4.0, err
    assert np.abs(dis - pin)[m].mean() > 3 * err  # the distortion is really there


def test_camera_stream_conventions_and_determinism():
    seq = render.make_rotation_sequence(duration_s=2.0, rate_hz=50.0, seed=1)
    out = render.add_camera(seq, width=160, height=120, rate_hz=10.0, noise_sigma=2.0, seed=5)
    cam = out.camera
    assert cam.width == 160 and cam.height == 120 and len(cam) == 20
    np.testing.assert_allclose(np.diff(cam.t), 0.1, atol=1e-9)
    img = cam.frame(3)
    assert img.dtype == np.uint8 and img.shape == (120, 160)
    np.testing.assert_array_equal(img, cam.frame(3))
    other = render.add_camera(seq, width=160, height=120, rate_hz=10.0, noise_sigma=2.0, seed=6)
    assert np.abs(other.camera.frame(3).astype(float) - img).mean() > 0.5
    with pytest.raises(IndexError):
        cam.frame(20)
    ct = out.meta["camera_truth"]
    # q_nav_cam = q_nav_imu ⊗ q_imu_cam at the image stamps
    q_nb = seq.truth.quat_wxyz[np.abs(seq.truth.t[None, :] - cam.t[:, None]).argmin(axis=1)]
    np.testing.assert_allclose(rot.angle_between(ct["q_nav_cam_wxyz"], rot.mul(q_nb, cam.q_imu_cam_wxyz)),
                               0.0, atol=1e-6)
    # at rest, level, heading north: the optical axis (camera z) points north, image down = nav down
    R0 = rot.to_matrix(ct["q_nav_cam_wxyz"][0])
    np.testing.assert_allclose(R0 @ [0, 0, 1], [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(R0 @ [0, 1, 0], [0, 0, 1], atol=1e-9)
    # the camera centre is the IMU position plus the lever arm
    np.testing.assert_allclose(ct["p_nav_cam_m"][0], rot.rotate(q_nb[0], cam.p_imu_cam), atol=1e-9)


def test_simulator_position_is_used():
    seq = render.make_rotation_sequence(duration_s=1.0, rate_hz=50.0)
    pos = np.zeros((len(seq.imu), 3))
    pos[:, 0] = np.linspace(0.0, 0.4, len(pos))
    seq.meta["sim"]["position_m"] = pos
    out = render.add_camera(seq, width=64, height=48, rate_hz=10.0, p_imu_cam=(0, 0, 0))
    p = out.meta["camera_truth"]["p_nav_cam_m"]
    np.testing.assert_allclose(p[:, 0], np.interp(out.camera.t, seq.imu.t, pos[:, 0]), atol=1e-9)
    with pytest.raises(ValueError, match="position_m"):
        seq.meta["sim"]["position_m"] = pos[:5]
        render.add_camera(seq)


def test_thesis_dataset_with_camera_option():
    """`sim:thesis:camera=1,...` (the simulator's loader calls add_camera): the stream uses the
    simulator's true camera mount and position, and the options arrive."""
    from fgfusion import datasets

    seq = datasets.load("sim:thesis:camera=1,width=64,height=48,camera_rate_hz=10,k1=-0.1,duration_s=3")[0]
    cam = seq.camera
    assert (cam.width, cam.height) == (64, 48) and cam.dist[0] == -0.1
    np.testing.assert_allclose(np.diff(cam.t), 0.1, atol=1e-9)
    sim = seq.meta["sim"]
    assert np.degrees(rot.angle_between(cam.q_imu_cam_wxyz, sim["q_imu_cam_wxyz"])) < 1e-9
    ct = seq.meta["camera_truth"]
    i = len(cam) - 1
    k = int(np.abs(seq.truth.t - cam.t[i]).argmin())
    np.testing.assert_allclose(rot.angle_between(ct["q_nav_cam_wxyz"][i],
                                                 rot.mul(seq.truth.quat_wxyz[k], sim["q_imu_cam_wxyz"])), 0, atol=1e-6)
    pos = np.asarray(sim["position_m"])
    np.testing.assert_allclose(ct["p_nav_cam_m"][i], pos[k] - pos[0] + rot.rotate(seq.truth.quat_wxyz[k], cam.p_imu_cam),
                               atol=1e-6)
    assert cam.frame(i).shape == (48, 64)
