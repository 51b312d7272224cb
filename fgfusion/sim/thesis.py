"""The thesis's chapter-5 experiment, simulated with ground truth (``sim:thesis``).

A hand-held iNEMO V2 board rigidly attached to a camera: a rest (for characterisation), then roll,
pitch and yaw motions in turn with the amplitudes of the thesis's figures 5.2–5.5, sensed by
iNEMO-like sensors with the noise and offsets of tables 2.4–2.6, and a monocular-SLAM orientation
stream at a variable 10–30 Hz with the jitter of table 5.1, its own world frame, short tracking
losses, a slow drift and a reported covariance as large as the thesis's SLAM's (table 5.2).

Frames: navigation NED; body FRD (x forward, y right, z down), the one sensor-axis convention of
the project (docs/conventions.md). Camera: OpenCV (x right, y down, z forward). Every parameter is
in :class:`ThesisScenario` (units in the names); the dataset card is ``datasets/sim_thesis.md``.

Sampling model: gyro sample k is the mean body rate over [t_k, t_k+1] (``Log(q_k⁻¹ q_k+1)/Δt``),
so the exact quaternion step (3.24) with noise-free, bias-free samples reproduces the truth.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .. import rotations as rot
from ..registry import check_fields
from ..sequence_setup import G  # m/s², standard gravity (the one constant)
from ..types import ImuData, OrientationTrack, Sequence

MG = G * 1e-3  # one milli-g in m/s²
DEG = np.pi / 180.0

# Thesis tables 2.4–2.6 (iNEMO V2 at rest, 20 s) and 5.1 (SLAM angles at rest)
GYRO_MEAN_DEG_S = (0.0930, -3.9590, 4.8400)
GYRO_SIGMA_DEG_S = (0.3006, 0.6319, 0.4386)
ACC_MEAN_MG = (15.3690, -22.8380, 16.9750)  # z was taken with the board vertical (a 1 g axis)
ACC_SIGMA_MG = (2.6448, 2.2104, 3.6952)
MAG_SIGMA_MGAUSS = (3.3718, 3.5446, 4.0485)
SLAM_SIGMA_DEG = (0.1788, 0.1247, 0.0427)
SLAM_MEAN_QUAT_COV_TRACE = 3.2344e-4  # rad², table 5.2


@dataclass
class ThesisScenario:
    """Parameters of the simulated thesis experiment (defaults documented in datasets/sim_thesis.md)."""

    seed: int = 0
    rate_hz: float = 50.0
    rest_s: float = 20.0
    # motion: roll, pitch, yaw in turn (fig. 5.2–5.5 amplitudes), each segment's duration in s
    segment_s: float = 15.0
    roll_min_deg: float = -35.0
    pitch_range_deg: tuple[float, float] = (-25.0, 35.0)
    yaw_swing_deg: float = -130.0
    initial_yaw_deg: float = -120.0  # the board's heading in the room (T3.1 mean yaw ≈ −120°)
    # "thesis": roll, pitch, yaw in turn; "random": all three axes at once, smooth and seeded
    motion: str = "thesis"
    duration_s: float | None = None  # None: rest + 3 segments; longer: the motion repeats
    # hand-held motion: small translations (sum of sinusoids), amplitude in m
    hand_translation_m: float = 0.02
    # gyro (T2.4): white noise σ and bias; the bias is T2.4's mean plus a per-seed offset, and walks
    gyro_sigma_deg_s: tuple[float, float, float] = GYRO_SIGMA_DEG_S
    gyro_bias_mean_deg_s: tuple[float, float, float] = GYRO_MEAN_DEG_S
    gyro_bias_spread_deg_s: float = 0.3
    gyro_bias_walk_deg_s_per_sqrt_s: float = 5e-4
    # accelerometer (T2.5): white noise σ and a constant offset (x, y of T2.5; z: the mean of x, y's size)
    acc_sigma_mg: tuple[float, float, float] = ACC_SIGMA_MG
    acc_offset_mg: tuple[float, float, float] = (15.3690, -22.8380, 16.9750)
    # magnetometer (T2.6): white noise σ; the local field near Puebla, Mexico (approximate IGRF, 2012)
    mag_sigma_mgauss: tuple[float, float, float] = MAG_SIGMA_MGAUSS
    field_total_uT: float = 41.0
    field_inclination_deg: float = 46.5
    field_declination_deg: float = 4.5
    mag_hard_iron_uT: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # soft iron S (row-major 3×3): the sensor reads S·m_body + hard iron (fgfusion.magnetometer.model's model)
    mag_soft_iron: tuple = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    # camera mounting: nominal camera axes (z forward = body x) plus a small misalignment
    camera_misalignment_deg: float = 2.0
    # SLAM stream
    slam_rate_hz: tuple[float, float] = (10.0, 30.0)
    slam_sigma_deg: tuple[float, float, float] = SLAM_SIGMA_DEG
    slam_drift_rate_deg_s: float = 0.01  # σ of a constant drift rate per axis
    slam_drift_walk_deg_per_sqrt_s: float = 0.03
    slam_losses: int = 2
    slam_loss_s: tuple[float, float] = (0.5, 1.5)
    slam_mean_quat_cov_trace: float = SLAM_MEAN_QUAT_COV_TRACE
    slam_start_s: float = 0.0
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_options(cls, **options) -> ThesisScenario:
        check_fields(cls, options, "sim:thesis", "option", hidden=("extra",))
        defaults = cls()
        for key, value in options.items():
            ref = getattr(defaults, key)
            if isinstance(ref, (int, float)) or (key == "duration_s"):
                ok = isinstance(value, (int, float)) and not isinstance(value, bool)
                if key == "seed":
                    ok = isinstance(value, int) and not isinstance(value, bool) and value >= 0
                if key == "duration_s" and value is None:
                    ok = True
                if not ok:
                    raise ValueError(f"sim:thesis: option {key}={value!r}: expected "
                                     f"{'a non-negative integer' if key == 'seed' else 'a number'}")
            elif isinstance(ref, str) and not isinstance(value, str):
                raise ValueError(f"sim:thesis: option {key}={value!r}: expected a name")
            elif isinstance(ref, tuple):
                if len(np.atleast_1d(value)) != len(ref):
                    raise ValueError(f"sim:thesis: option {key}: expected {len(ref)} numbers, got {value!r}")
                options[key] = tuple(float(v) for v in np.atleast_1d(value))
        sc = cls(**options)
        if sc.rate_hz <= 0 or sc.rest_s < 0 or sc.segment_s <= 0:
            raise ValueError("sim:thesis: rate_hz and segment_s must be positive, rest_s non-negative")
        return sc


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """Minimum-jerk 0 -> 1 over x in [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x**2)


def _pulse(t: np.ndarray, t0: float, dur: float, amplitude: float) -> np.ndarray:
    """0 -> amplitude -> 0 within [t0, t0 + dur], minimum-jerk both ways, holding briefly."""
    rise = 0.4 * dur
    return amplitude * (_smoothstep((t - t0) / rise) - _smoothstep((t - t0 - dur + rise) / rise))


def euler_profile(t: np.ndarray, sc: ThesisScenario) -> np.ndarray:
    """(N, 3) roll, pitch, yaw (rad) of the experiment: rest, then roll, pitch and yaw in turn
    (``motion="thesis"``), or all three at once (``motion="random"``)."""
    if sc.motion == "random":
        return _random_profile(t, sc)
    if sc.motion != "thesis":
        raise ValueError(f"sim: motion={sc.motion!r}: expected 'thesis' or 'random'")
    roll = np.zeros_like(t)
    pitch = np.zeros_like(t)
    yaw = np.full_like(t, sc.initial_yaw_deg * DEG)
    cycle = 3 * sc.segment_s
    end = t[-1]
    start = sc.rest_s
    k = 0
    while start + k * cycle < end:
        c0 = start + k * cycle
        s = sc.segment_s
        roll += _pulse(t, c0, s, sc.roll_min_deg * DEG)
        lo, hi = sc.pitch_range_deg
        pitch += _pulse(t, c0 + s, s / 2, lo * DEG) + _pulse(t, c0 + 1.5 * s, s / 2, hi * DEG)
        yaw += _pulse(t, c0 + 2 * s, s, sc.yaw_swing_deg * DEG)
        k += 1
    return np.stack([roll, pitch, yaw], axis=-1)


def _random_profile(t: np.ndarray, sc: ThesisScenario) -> np.ndarray:
    """Smooth motion about all axes at once after the rest: sums of sinusoids (0.05–0.4 Hz) with
    the thesis's amplitudes (roll and pitch within ±35°, yaw wandering ±130°). Its own random
    stream (seed + 10⁶), so the sensors' noise of a seed is the same for either motion."""
    rng = np.random.default_rng(sc.seed + 1_000_000)
    env = _smoothstep((t - sc.rest_s) / 3.0)
    out = []
    for amp in (sc.roll_min_deg, max(np.abs(sc.pitch_range_deg)), sc.yaw_swing_deg):
        f = rng.uniform(0.05, 0.4, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        w = rng.uniform(0.2, 1.0, 3)
        x = np.sum(w[:, None] * (np.sin(2 * np.pi * f[:, None] * (t - sc.rest_s) + ph[:, None])
                                 - np.sin(ph[:, None])), axis=0)
        out.append(abs(amp) * DEG * env * x / np.sum(w))
    roll, pitch, yaw = out
    return np.stack([roll, pitch, yaw + sc.initial_yaw_deg * DEG], axis=-1)


def _hand_translation(t: np.ndarray, sc: ThesisScenario, rng: np.random.Generator):
    """Small smooth translations during motion (m), with velocity and acceleration."""
    n_terms = 4
    freqs = rng.uniform(0.3, 1.2, size=(n_terms, 3))
    phases = rng.uniform(0, 2 * np.pi, size=(n_terms, 3))
    amps = sc.hand_translation_m / n_terms * rng.uniform(0.5, 1.0, size=(n_terms, 3))
    env = _smoothstep((t - sc.rest_s) / 2.0)[:, None]  # no motion at rest
    w = 2 * np.pi * freqs
    arg = w[None] * t[:, None, None] + phases[None]
    p = np.sum(amps * np.sin(arg), axis=1)
    # the envelope's own derivatives are small; the rest is exact for the sinusoids
    a = np.sum(-amps * w**2 * np.sin(arg), axis=1)
    return env * p, env * a


def _body_rates(q: np.ndarray, dt: float) -> np.ndarray:
    """Mean body rate over each interval: Log(q_k⁻¹ ⊗ q_k+1)/Δt; the last repeats."""
    w = rot.log(rot.mul(rot.conj(q[:-1]), q[1:])) / dt
    return np.vstack([w, w[-1:]])


def field_nav_uT(sc: ThesisScenario) -> np.ndarray:
    inc, dec = sc.field_inclination_deg * DEG, sc.field_declination_deg * DEG
    return sc.field_total_uT * np.array([np.cos(inc) * np.cos(dec), np.cos(inc) * np.sin(dec), np.sin(inc)])


def nominal_q_imu_cam() -> np.ndarray:
    """Camera (x right, y down, z forward) -> body FRD: cam z = body x, cam x = body y, cam y = body z."""
    m = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    return rot.from_matrix(m)


def simulate_thesis(seed: int = 0, **options) -> Sequence:
    """Simulate the thesis experiment; deterministic per seed. Options: :class:`ThesisScenario`."""
    sc = ThesisScenario.from_options(seed=seed, **options)
    rng = np.random.default_rng(sc.seed)
    dt = 1.0 / sc.rate_hz
    duration = sc.duration_s if sc.duration_s is not None else sc.rest_s + 3 * sc.segment_s
    n = int(round(duration * sc.rate_hz)) + 1
    t = np.arange(n) * dt

    eul = euler_profile(t, sc)
    q_nb = rot.from_euler_zyx(eul[:, 0], eul[:, 1], eul[:, 2])
    w_true = _body_rates(q_nb, dt)
    pos, acc_n = _hand_translation(t, sc, rng)

    # gyro (2.2): w_m = w + w_bias + v_w, the bias a slow random walk around its per-seed value
    bias0 = (np.array(sc.gyro_bias_mean_deg_s) + rng.normal(0, sc.gyro_bias_spread_deg_s, 3)) * DEG
    walk = np.cumsum(rng.normal(0, sc.gyro_bias_walk_deg_s_per_sqrt_s * DEG * np.sqrt(dt), (n, 3)), axis=0)
    bias = bias0 + walk - walk.mean(axis=0)  # bias0 is then the bias's mean over the run
    gyr = w_true + bias + rng.normal(0, 1, (n, 3)) * np.array(sc.gyro_sigma_deg_s) * DEG

    # accelerometer (2.1): specific force f = R_nbᵀ (a − g_n), g_n = [0, 0, +g] in NED, + offset + noise
    g_n = np.array([0.0, 0.0, G])
    f_b = rot.rotate(rot.conj(q_nb), acc_n - g_n)
    acc_offset = np.array(sc.acc_offset_mg) * MG
    acc = f_b + acc_offset + rng.normal(0, 1, (n, 3)) * np.array(sc.acc_sigma_mg) * MG

    # magnetometer (2.3): soft iron · field in body + hard iron + noise (1 mgauss = 0.1 µT)
    m_n = field_nav_uT(sc)
    S_mag = np.reshape(sc.mag_soft_iron, (3, 3))
    mag = (rot.rotate(rot.conj(q_nb), np.broadcast_to(m_n, (n, 3))) @ S_mag.T + np.array(sc.mag_hard_iron_uT)
           + rng.normal(0, 1, (n, 3)) * np.array(sc.mag_sigma_mgauss) * 0.1)

    imu = ImuData(t, gyr, acc, mag, frame="FRD", mag_unit="uT")
    truth = OrientationTrack(t, q_nb, frame="NED", name="truth")

    # camera mounting and the SLAM's world frame (the camera's pose at its first frame)
    mis = rng.normal(0, 1, 3)
    mis *= sc.camera_misalignment_deg * DEG / np.linalg.norm(mis)
    q_imu_cam = rot.mul(nominal_q_imu_cam(), rot.exp(mis))
    slam = _simulate_slam(t, q_nb, q_imu_cam, sc, rng)
    q_nav_slam = slam.pop("q_nav_slam")

    meta = {
        "sensor": "iNEMO V2 (simulated): LPR430AL/LY330ALH gyros, LSM303DLH acc+mag",
        "rate_hz": sc.rate_hz,
        "units": {"gyr": "rad/s", "acc": "m/s^2", "mag": "uT"},
        "licence": "generated (MIT, as the code)",
        "rest_s": sc.rest_s,
        # what the experimenter knows: the board rested level, and the local declination
        "rest_level": True,
        # the thesis's protocol characterises the board at that rest before its filters run:
        # every method gets that calibration (sequence_setup.rest_calibration_mode)
        "rest_calibration": True,
        "mag_declination_deg": sc.field_declination_deg,
        "body_frame": "FRD",
        "scenario": asdict(sc),
        "sim": {
            "gyro_bias_rad_s": bias0,
            "gyro_bias_series_rad_s": bias,
            "acc_offset_m_s2": acc_offset,
            "mag_field_nav_uT": m_n,
            "mag_hard_iron_uT": np.array(sc.mag_hard_iron_uT),
            "mag_soft_iron": S_mag,
            "q_nav_slam_wxyz": q_nav_slam,
            "q_imu_cam_wxyz": q_imu_cam,
            "position_m": pos,
            "slam_drift_rotvec": slam.pop("drift"),
            "slam_lost": slam.pop("lost"),
        },
    }
    return Sequence(imu=imu, name=f"sim:thesis:seed={sc.seed}", nav_frame="NED",
                    slam=slam.pop("track"), truth=truth, meta=meta)


def _simulate_slam(t, q_nb, q_imu_cam, sc: ThesisScenario, rng: np.random.Generator) -> dict:
    """The SLAM stream: q_slam_cam = q_slam_nav ⊗ q_nb ⊗ q_imu_cam ⊗ Exp(drift), jittered."""
    t_end = t[-1]
    lo, hi = sc.slam_rate_hz
    times = [sc.slam_start_s]
    while times[-1] < t_end:
        times.append(times[-1] + rng.uniform(1.0 / hi, 1.0 / lo))
    ts = np.array(times[:-1]) if times[-1] > t_end else np.array(times)

    # short tracking losses during the motion
    lost = []
    for _ in range(sc.slam_losses):
        start = rng.uniform(sc.rest_s + 2.0, max(sc.rest_s + 3.0, t_end - 3.0))
        lost.append((start, start + rng.uniform(*sc.slam_loss_s)))
    keep = np.ones(ts.shape, bool)
    for a, b in lost:
        keep &= ~((ts >= a) & (ts < b))
    ts = ts[keep]

    # true camera orientation at the SLAM's times (slerp of the truth)
    from scipy.spatial.transform import Rotation, Slerp
    r_nb = Slerp(t, Rotation.from_quat(rot.wxyz_to_xyzw(q_nb)))(ts)
    q_nc = rot.mul(rot.xyzw_to_wxyz(r_nb.as_quat()), q_imu_cam)
    q_nav_slam = q_nc[0].copy()  # the SLAM's world = the camera at its first frame
    q_slam_cam = rot.mul(rot.conj(q_nav_slam), q_nc)

    # slow drift (camera frame): a constant rate plus a random walk
    rate = rng.normal(0, sc.slam_drift_rate_deg_s * DEG, 3)
    dts = np.diff(ts, prepend=ts[0])
    walk = np.cumsum(rng.normal(0, 1, (len(ts), 3)) * np.sqrt(dts)[:, None], axis=0)
    drift = rate * (ts - ts[0])[:, None] + walk * sc.slam_drift_walk_deg_per_sqrt_s * DEG
    q_drift = rot.mul(q_slam_cam, rot.exp(drift))

    # jitter of table 5.1 on the SLAM's own Euler angles
    eul = rot.euler_zyx(q_drift) + rng.normal(0, 1, (len(ts), 3)) * np.array(sc.slam_sigma_deg) * DEG
    q_meas = rot.from_euler_zyx(eul[:, 0], eul[:, 1], eul[:, 2])

    # reported covariance: an EKF SLAM's uncertainty, not its jitter. It grows with the rotation
    # away from the first view (features lost, new ones uncertain) and after tracking losses, and
    # is scaled so that its mean quaternion-covariance trace matches table 5.2.
    angle_from_start = rot.angle_between(q_slam_cam, q_slam_cam[:1])
    since_loss = np.full(len(ts), np.inf)
    for _, b in lost:
        after = ts >= b
        since_loss[after] = np.minimum(since_loss[after], ts[after] - b)
    growth = 1.0 + 1.5 * angle_from_start / (np.pi / 2) + 2.0 * np.exp(-since_loss / 2.0)
    axis_ratio = np.array([1.0, 1.0, 0.8])
    cov = (growth[:, None] * axis_ratio**2)[:, :, None] * np.eye(3)[None]
    cov *= 4.0 * sc.slam_mean_quat_cov_trace / np.mean(np.trace(cov, axis1=1, axis2=2))

    track = OrientationTrack(ts, q_meas, cov=cov, frame="slam", name="slam")
    return {"track": track, "q_nav_slam": q_nav_slam, "drift": drift, "lost": np.array(lost)}
