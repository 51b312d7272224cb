"""Rendered camera images for simulated sequences: a camera rigidly attached to the IMU inside a
textured room.

The renderer is a per-pixel ray caster written with numpy plus one ``cv2.remap``: the camera's
pixel rays (undistorted once with ``cv2.undistortPoints``, so radial-tangential distortion is
exact) are rotated into the navigation frame, intersected with an axis-aligned box (a room seen
from inside is convex, so each ray hits exactly one wall and no depth test is needed), and the hit
points are looked up in a texture atlas holding one procedural texture per wall. Images are made
lazily, one per ``CameraStream.frame(i)`` call, from the sequence's TRUE orientation:

* ``R_nav_cam = R_nav_imu(t) · R_imu_cam`` with ``q_imu_cam`` from ``meta["sim"]["q_imu_cam_wxyz"]``
  (camera vectors into the IMU body); camera frame = OpenCV's (x right, y down, z forward);
* camera centre ``p_nav_cam = p_nav_imu(t) + R_nav_imu(t) · p_imu_cam``, where ``p_nav_imu`` is
  ``meta["sim"]["position_m"]`` (at the IMU stamps) when the simulator gives it, else a small smooth
  seeded translation synthesised here (the thesis experiment was hand-held: mostly rotation).

The true camera poses at the image stamps are stored in ``meta["camera_truth"]`` (``t``,
``q_nav_cam_wxyz``, ``p_nav_cam_m``) so tests can check the SLAM against them directly.
"""

from __future__ import annotations

import dataclasses
import logging
from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .. import rotations as rot
from ..types import CameraStream, ImuData, OrientationTrack, Sequence

__all__ = ["add_camera", "Room", "render_view", "make_rotation_sequence", "default_q_imu_cam",
           "intrinsics"]

log = logging.getLogger(__name__)

# camera z (optical axis) -> IMU x (forward), camera x (right) -> IMU y (right), camera y (down)
# -> IMU z (down): the camera looks where the FRD body points. Columns = camera axes in IMU.
_R_IMU_CAM_DEFAULT = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def default_q_imu_cam() -> np.ndarray:
    """Camera -> FRD IMU body rotation used when the simulator does not provide one."""
    return rot.from_matrix(_R_IMU_CAM_DEFAULT)


def intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """Pinhole K with square pixels, horizontal field of view ``fov_deg``, centred principal point
    (OpenCV's pixel-centre convention: pixel (0, 0) is centred at coordinate (0, 0))."""
    f = 0.5 * width / np.tan(0.5 * np.radians(fov_deg))
    return np.array([[f, 0.0, 0.5 * (width - 1)], [0.0, f, 0.5 * (height - 1)], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------
# scene: an axis-aligned textured room in the navigation frame


@dataclasses.dataclass(frozen=True)
class Room:
    """Axis-aligned box ``lo <= p <= hi`` (m, navigation frame) seen from inside.

    Walls are numbered ``2·axis + (0 for the lo face, 1 for the hi face)``. Each wall's texture
    covers it with ``texel_m`` metres per texel.
    """

    lo: tuple[float, float, float] = (-3.0, -3.5, -1.8)
    hi: tuple[float, float, float] = (3.0, 3.5, 1.3)
    texel_m: float = 0.006
    seed: int = 0

    def wall_axes(self, wall: int) -> tuple[int, int]:
        """The two in-plane axes (texture u, v) of a wall."""
        a = wall // 2
        return {0: (1, 2), 1: (0, 2), 2: (0, 1)}[a]


def _procedural_texture(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Grey texture with structure at several scales: smooth noise + random filled shapes +
    glyphs, so that corners are plentiful and patches are distinctive (NCC matching)."""
    import cv2

    base = np.zeros((h, w), np.float32)
    for scale, amp in ((64, 40.0), (16, 25.0), (4, 12.0)):
        sh, sw = max(2, h // scale), max(2, w // scale)
        noise = rng.standard_normal((sh, sw)).astype(np.float32)
        base += amp * cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    img = np.clip(128.0 + base, 0, 255).astype(np.uint8)
    n_shapes = int(h * w / 900)
    for _ in range(n_shapes):
        kind = rng.integers(0, 4)
        c = int(rng.integers(0, 256))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        s = int(rng.integers(4, 40))
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + s, y + int(rng.integers(4, 40))), c, -1)
        elif kind == 1:
            cv2.circle(img, (x, y), s // 2, c, -1)
        elif kind == 2:
            pts = np.stack([x + rng.integers(-s, s, 3), y + rng.integers(-s, s, 3)], 1).astype(np.int32)
            cv2.fillPoly(img, [pts], c)
        else:
            txt = "".join(chr(int(v)) for v in rng.integers(65, 91, 2))
            cv2.putText(img, txt, (x, y), cv2.FONT_HERSHEY_SIMPLEX, s / 25.0, c, 2)
    # slight pre-filter against aliasing when a wall is seen at a grazing angle
    return cv2.GaussianBlur(img, (0, 0), 0.8)


@lru_cache(maxsize=4)
def _atlas(room: Room) -> tuple[np.ndarray, np.ndarray]:
    """Texture atlas (all walls stacked vertically) and per-wall (row offset, rows, cols)."""
    lo, hi = np.array(room.lo), np.array(room.hi)
    rng = np.random.default_rng(room.seed)
    tiles, layout, row = [], [], 0
    # per-wall brightness so walls differ like lit surfaces do
    gains = rng.uniform(0.7, 1.15, 6)
    for wall in range(6):
        ua, va = room.wall_axes(wall)
        cols = int(np.ceil((hi[ua] - lo[ua]) / room.texel_m)) + 2
        rows = int(np.ceil((hi[va] - lo[va]) / room.texel_m)) + 2
        tex = _procedural_texture(rows, cols, rng).astype(np.float32) * gains[wall]
        tiles.append(np.clip(tex, 0, 255).astype(np.uint8))
        layout.append((row, rows, cols))
        row += rows
    width = max(t.shape[1] for t in tiles)
    atlas = np.zeros((row, width), np.uint8)
    for t, (r0, rows, cols) in zip(tiles, layout, strict=True):
        atlas[r0:r0 + rows, :cols] = t
    return atlas, np.array(layout, float)


@lru_cache(maxsize=8)
def _pixel_rays(width: int, height: int, K_bytes: bytes, dist_bytes: bytes) -> np.ndarray:
    """Unit-z camera rays (3, H·W) of every pixel centre, distortion removed."""
    import cv2

    K = np.frombuffer(K_bytes).reshape(3, 3)
    dist = np.frombuffer(dist_bytes)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], 1)[:, None, :]
    if np.any(dist != 0):
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        xn = cv2.undistortPoints(pts, K, dist, criteria=crit)[:, 0, :]
    else:
        xn = np.stack([(pts[:, 0, 0] - K[0, 2]) / K[0, 0], (pts[:, 0, 1] - K[1, 2]) / K[1, 1]], 1)
    return np.vstack([xn.T, np.ones(xn.shape[0])])


def render_view(room: Room, R_nav_cam: np.ndarray, p_nav_cam: np.ndarray, K: np.ndarray,
                width: int, height: int, dist: np.ndarray | None = None) -> np.ndarray:
    """Noise-free float32 image (H, W) of ``room`` from camera pose (R_nav_cam, p_nav_cam)."""
    import cv2

    dist = np.zeros(4) if dist is None else np.asarray(dist, float)
    rays = _pixel_rays(width, height, np.ascontiguousarray(K, float).tobytes(),
                       np.ascontiguousarray(dist, float).tobytes())
    d = R_nav_cam @ rays  # (3, P) ray directions in nav
    lo, hi = np.array(room.lo), np.array(room.hi)
    c = np.asarray(p_nav_cam, float)
    if np.any(c <= lo) or np.any(c >= hi):
        raise ValueError(f"render: camera centre {c.tolist()} is outside the room {room.lo}..{room.hi}")
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(d > 0, hi[:, None], lo[:, None])
        tk = (bound - c[:, None]) / d
    tk[~np.isfinite(tk) | (tk <= 0)] = np.inf
    axis = np.argmin(tk, axis=0)
    t = tk[axis, np.arange(tk.shape[1])]
    p = c[:, None] + t * d
    wall = 2 * axis + (d[axis, np.arange(d.shape[1])] > 0)
    atlas, layout = _atlas(room)
    # in-plane texture coordinates of each hit point
    ua = np.array([room.wall_axes(w)[0] for w in range(6)])[wall]
    va = np.array([room.wall_axes(w)[1] for w in range(6)])[wall]
    idx = np.arange(p.shape[1])
    mapx = (p[ua, idx] - lo[ua]) / room.texel_m
    mapy = (p[va, idx] - lo[va]) / room.texel_m + layout[wall, 0]
    img = cv2.remap(atlas, mapx.reshape(height, width).astype(np.float32),
                    mapy.reshape(height, width).astype(np.float32), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REFLECT)
    return img.astype(np.float32)


# --------------------------------------------------------------------------------------------
# camera on a sequence


def _smooth_translation(t: np.ndarray, seed: int, amplitude_m: float) -> np.ndarray:
    """Small smooth hand-held translation: a few seeded sinusoids per axis (0.05–0.5 Hz)."""
    rng = np.random.default_rng(seed + 7919)
    out = np.zeros((t.shape[0], 3))
    tt = t - t[0]
    for k in range(3):
        for _ in range(3):
            f = rng.uniform(0.05, 0.5)
            out[:, k] += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * f * tt + rng.uniform(0, 2 * np.pi))
    out -= out[0]
    scale = np.abs(out).max()
    return out * (amplitude_m / scale) if scale > 0 else out


def add_camera(sequence: Sequence, *, width: int = 320, height: int = 240, rate_hz: float = 20.0,
               fov_deg: float = 60.0, dist=None, noise_sigma: float = 1.0, blur: float = 0.5,
               seed: int = 0, scene: str = "room", p_imu_cam=(0.05, 0.0, -0.03),
               translation_m: float = 0.02) -> Sequence:
    """Return ``sequence`` with ``camera`` set to a lazily rendered image stream.

    ``width``/``height`` pixels, ``rate_hz`` images per second over the truth's span, ``fov_deg``
    horizontal field of view, ``dist`` (k1, k2, p1, p2) radial-tangential distortion (None: none),
    ``noise_sigma`` grey levels of white Gaussian noise (seeded per frame), ``blur`` Gaussian blur
    σ in pixels (0: none), ``scene`` "room", ``p_imu_cam`` camera centre in the IMU frame (m),
    ``translation_m`` the largest excursion of the synthesised hand-held translation when the
    simulator gives no ``meta["sim"]["position_m"]``.
    """
    if sequence.truth is None:
        raise ValueError(f"{sequence.name}: add_camera needs the sequence's truth orientation")
    if sequence.nav_frame != "NED":
        raise ValueError(f"{sequence.name}: add_camera renders in NED; got nav_frame {sequence.nav_frame!r}")
    if scene != "room":
        raise ValueError(f"add_camera: unknown scene {scene!r}; known: room")
    if width < 16 or height < 16:
        raise ValueError(f"add_camera: width/height too small ({width}x{height})")
    sim = sequence.meta.get("sim", {})
    q_imu_cam = np.asarray(sim.get("q_imu_cam_wxyz", default_q_imu_cam()), float)
    q_imu_cam = q_imu_cam / np.linalg.norm(q_imu_cam)
    p_imu_cam = np.asarray(p_imu_cam, float).reshape(3)
    dist_arr = np.zeros(4) if dist is None else np.asarray(dist, float).reshape(-1)
    if dist_arr.shape != (4,):
        raise ValueError(f"add_camera: dist must be (k1, k2, p1, p2), got {dist_arr.shape}")
    K = intrinsics(width, height, fov_deg)

    truth = sequence.truth
    t_cam = np.arange(truth.t[0], truth.t[-1] + 1e-9, 1.0 / rate_hz)
    slerp = Slerp(truth.t, Rotation.from_quat(rot.wxyz_to_xyzw(truth.quat_wxyz)))
    q_nav_imu = rot.xyzw_to_wxyz(slerp(t_cam).as_quat())
    if "position_m" in sim:
        pos = np.asarray(sim["position_m"], float)
        if pos.shape != (len(truth), 3):
            raise ValueError(f"meta['sim']['position_m']: expected shape ({len(truth)}, 3), got {pos.shape}")
        p_nav_imu = np.stack([np.interp(t_cam, truth.t, pos[:, k]) for k in range(3)], 1)
        p_nav_imu = p_nav_imu - pos[0]  # the room is centred on the start position
    else:
        p_nav_imu = _smooth_translation(t_cam, seed, translation_m)
    q_nav_cam = rot.canonical(rot.mul(q_nav_imu, q_imu_cam))
    p_nav_cam = p_nav_imu + rot.rotate(q_nav_imu, p_imu_cam)
    R_nav_cam = rot.to_matrix(q_nav_cam)
    room = Room(seed=seed, texel_m=_texel_for(K[0, 0]))

    def frame(i: int) -> np.ndarray:
        import cv2

        if not 0 <= i < len(t_cam):
            raise IndexError(f"camera frame {i} out of range 0..{len(t_cam) - 1}")
        img = render_view(room, R_nav_cam[i], p_nav_cam[i], K, width, height, dist_arr)
        if blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur)
        if noise_sigma > 0:
            img = img + np.random.default_rng([seed, i]).normal(0.0, noise_sigma, img.shape)
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)

    cam = CameraStream(t=t_cam, frame=frame, K=K, width=width, height=height, dist=dist_arr,
                       q_imu_cam_wxyz=q_imu_cam, p_imu_cam=p_imu_cam, name="cam0")
    meta = dict(sequence.meta)
    meta["camera_truth"] = {"t": t_cam, "q_nav_cam_wxyz": q_nav_cam, "p_nav_cam_m": p_nav_cam,
                            "room_lo": room.lo, "room_hi": room.hi}
    meta["camera_render"] = {"width": width, "height": height, "rate_hz": rate_hz, "fov_deg": fov_deg,
                             "noise_sigma": noise_sigma, "blur": blur, "seed": seed, "scene": scene}
    return dataclasses.replace(sequence, camera=cam, meta=meta)


def _texel_for(f_px: float) -> float:
    # about one texel per pixel at 2 m: finer walls alias, coarser ones look blocky
    return float(np.clip(2.0 / f_px, 0.003, 0.012))


# --------------------------------------------------------------------------------------------
# a simple motion for tests and benchmarks (the thesis experiment lives in fgfusion.sim.thesis)


def make_rotation_sequence(duration_s: float = 6.0, rate_hz: float = 100.0, seed: int = 0,
                           amplitude_deg: tuple[float, float, float] = (20.0, 15.0, 30.0),
                           rest_s: float = 1.0, name: str = "rotation") -> Sequence:
    """Hand-held-like smooth rotation (roll, pitch, yaw sinusoids after ``rest_s`` at rest) in NED
    with an FRD body, noise-free IMU derived from the truth (gyro = body rate, acc = specific force
    of gravity only, mag = a fixed field) — enough to exercise the camera and the SLAM."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    s = np.clip((t - rest_s) / 1.0, 0.0, 1.0)
    ramp = s * s * (3 - 2 * s)  # smooth start after the rest
    ang = []
    for amp in amplitude_deg:
        f = rng.uniform(0.15, 0.35)
        ph = rng.uniform(0, 2 * np.pi)
        a = np.radians(amp) * ramp * (np.sin(2 * np.pi * f * (t - rest_s) + ph) - np.sin(ph))
        ang.append(a)
    q = rot.from_euler_zyx(ang[0], ang[1], ang[2])
    # make the sign continuous (canonical() may flip) for the finite-difference rate
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    dq = rot.mul(rot.conj(q[:-1]), q[1:])
    w = rot.log(dq) * rate_hz
    gyr = np.vstack([w, w[-1:]])
    g_n = np.array([0.0, 0.0, 9.81])
    acc = -rot.rotate(rot.conj(q), np.broadcast_to(g_n, (len(t), 3)))
    m_n = np.array([27.0, 0.0, 40.0])
    mag = rot.rotate(rot.conj(q), np.broadcast_to(m_n, (len(t), 3)))
    imu = ImuData(t, gyr, acc, mag, frame="FRD")
    truth = OrientationTrack(t, rot.canonical(q), frame="NED", name="truth")
    meta = {"sim": {"q_imu_cam_wxyz": default_q_imu_cam(), "rest_s": rest_s}}
    return Sequence(imu=imu, name=name, nav_frame="NED", truth=truth, meta=meta)
