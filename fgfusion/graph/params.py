"""Parameters of the attitude factor graph and the rest-window characterisation they default from.

Every field carries its unit in its name. ``None`` means "from the sequence": the rest-window
characterisation (:func:`characterise`, the same ``kalman_baseline.sensors.characterise_rest`` the
thesis EKF uses, so the comparison is fair) or the sequence's metadata.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields

import numpy as np

from .. import sequence_setup as setup
from ..registry import check_fields, check_value
from ..rest import rest_mask
from ..sequence_setup import G  # the one gravity constant

log = logging.getLogger(__name__)

DEG = np.pi / 180.0
# slam_drift_rad_per_sqrt_s when None (its one default; SmootherParams.resolved applies it), rad/√s:
# the camera-side drift chain in batch and full-history iSAM2; none in the windowed modes (fixed-lag,
# iSAM2 with isam2_history_s), which refuse one: GTSAM's IncrementalFixedLagSmoother fails on a
# marginalised drift chain (borglab/gtsam#1752)
SLAM_DRIFT_DEFAULT = {"full_history": 0.05 * DEG, "windowed": 0.0}
# slam_world_tilt_sigma_rad and slam_known_mount_sigma_rad when None (SmootherParams.resolved), rad:
# a gravity-aligned SLAM world's vertical is held at 0.03° (a VI-SLAM's gravity error is ~0.05°: EuRoC
# V1_01's camera-rate run 4, its world against the truth's; the accelerometer's world tilt is off by
# 0.3-0.5° there, a body-fixed error in flight, and its gravity factors, taken as independent, claim
# ~0.09° on the world's tilt together, so a looser σ leaves the tilt to them; the windowed modes hold it
# once the poses have filled the window) and, in batch and full-history iSAM2, a known mount (poses of
# the IMU body, or a calibration) at 1°; not in the windowed modes, whose C, constant without a drift
# chain, absorbs the SLAM's slow excursions (held at 1°, fixed-lag lost 0.4-0.7°: docs/smoother.md)
SLAM_WORLD_TILT_DEFAULT = {"full_history": 0.03 * DEG, "windowed": 0.03 * DEG}
SLAM_KNOWN_MOUNT_DEFAULT = {"full_history": 1.0 * DEG, "windowed": 0.0}
# slam_hand_eye_mount_sigma_rad when None, rad: an estimated mount's C_0 prior at the hand-eye on what
# is known at the join, in the windowed modes only — the poses before the join cannot be attached there
# (their keyframes are marginalised), so the prior carries what the hand-eye fitted on them; with the
# loose align_prior_sigma_rad alone, motion about one body axis after the join left C's component about
# it held only against A's heading (sim:thesis seed 2: fg-fixed-lag's C 16° off by the end, attitude
# unchanged). 5°: the hand-eye at the join is 0.8-2.4° off (sim:thesis, EuRoC camera run 1); seeds 0-4
# fg-fixed-lag 0.2005 -> 0.2005°, C at the end 6.0 -> 1.2° mean (2° / 1°: 0.2005 / 0.2004, C 1.0°);
# batch and full-history iSAM2 attach every pose: the loose prior (0)
SLAM_HAND_EYE_MOUNT_DEFAULT = {"full_history": 0.0, "windowed": 5.0 * DEG}


@dataclass
class SmootherParams:
    """Defaults (SI; see docs/smoother.md for the table and the reasons)."""

    # --- graph layout
    # keyframes placed by time, at the sample nearest each multiple of 1 / keyframe_rate_hz (the
    # aiding factors' ~10 Hz: denser keyframes between them bought no accuracy on BROAD's 22 trials
    # and cost 5.7x at 286 Hz, docs/smoother.md), or every keyframe_every IMU samples when given
    keyframe_rate_hz: float = 10.0
    keyframe_every: int | None = None
    bias_model: str = "random_walk"         # "random_walk" (bias keys + between factors) | "constant"
    bias_every_s: float = 1.0               # one bias key per this many seconds (random walk)
    bias_walk_rad_s_per_sqrt_s: float | None = None  # gyro bias random walk density (profile)
    # the same for the online modes (None: bias_walk_rad_s_per_sqrt_s): a filter cannot take back a
    # bias that walked to follow the field's fast-motion heading bias; BROAD at 3e-3 °/s/√s: 32/33/35/36
    # 1.369/1.138/0.982/1.201 -> 1.062/1.005/0.938/1.216°, but 04/11 +0.23/+0.25° (docs/magnetometer.md)
    bias_walk_online_rad_s_per_sqrt_s: float | None = None
    # the same where the SLAM's heading walks at a camera's rate (slam_heading_walk "camera-rate" on:
    # fg-isam2 on recordings): the gyro's vertical bias then holds the heading over tens of seconds,
    # and the real profile's walk (a consumer IMU's) let it follow the SLAM's excursions. None: as above
    bias_walk_camera_rate_rad_s_per_sqrt_s: float | None = 1e-3 * DEG
    bias_prior_sigma_rad_s: float = 0.5 * DEG        # prior on the first bias, around the rest mean
    # --- noise (None: from the rest-window characterisation)
    gyro_sigma_rad_s: float | None = None   # per-sample white noise σ (largest axis)
    acc_sigma_m_s2: float | None = None     # per-sample white noise σ (largest axis)
    mag_sigma: float | None = None          # per-sample σ in the magnetometer's unit (largest axis)
    acc_offset: str | None = None           # "level": rest mean − level gravity (thesis T2.5); "none";
                                            # None: the sequence's (meta["rest_level"]), as every method
    # which interval a gyro sample covers: "forward" [t_i, t_{i+1}) or "backward" (t_{i-1}, t_i]
    # (a one-sample shift: 3° at 900 °/s at BROAD's 286 Hz)
    gyro_interval: str | None = None
    gyro_scale_sigma: float | None = None   # relative gyro error (scale/misalignment): adds
                                            # (s·|ω|)² to the gyro noise of each keyframe interval
    aiding_every: int | None = None         # accelerometer/magnetometer factors every this many
                                            # keyframes (None: ~10 Hz), averaging the samples between
    # --- gravity direction factors (AttitudeFactorRot3, Huber)
    gravity_floor_rad: float | None = None  # unmodelled accelerations: σ never below this
    gravity_dyn_gain: float | None = None   # σ += gain · mean||f_i| − g| / g (rad per unit relative |f| error)
    gravity_gyro_gain: float | None = None  # σ += gain · mean|ω| (rad per rad/s: centripetal/tangential acc)
    gravity_kernel: str | None = None       # "huber" | "cauchy"
    # long centred window (s) for the gravity direction (0: the ~0.1 s causal average): over a
    # window the linear accelerations integrate to a bounded velocity change (problem.py)
    gravity_window_s: float | None = None
    gravity_velocity_sigma_m_s: float | None = None  # σ of the velocity change over the window
    gravity_huber_k: float | None = None    # the kernel's k (whitened units)
    # --- magnetometer heading factors (linearised, heading-only, Huber by re-weighting)
    use_mag: bool = True
    mag_declination_rad: float | None = None  # None: the sequence's (fgfusion.sequence_setup) or 0
    mag_floor_rad: float | None = None
    # σ += gain · mean|ω| (s): a magnetometer delayed or filtered against the gyro by τ errs by τ·|ω|
    mag_gyro_gain: float | None = None
    # the same for the online modes (profile): there no later rest phase smooths the heading back
    # after a long fast motion, so the field must be used during it (with its delay corrected)
    mag_gyro_gain_online: float | None = None
    # online modes: heading σ += gain · |seen disturbance| / |horizontal field|, the seen disturbance
    # the field's departure (µT) in norm and in dip from the nearest field the disturbance supervisor
    # has found homogeneous, short of the gate: a disturbance that moves the norm or dip by that much may turn the field's
    # horizontal direction by as much, unseen (MagSupervisor.heading_sigma; profile; 0: off)
    mag_disturbance_gain: float | None = None
    # the magnetometer's delay against the gyro (s; sample i measured the field at t_i − τ; it is
    # turned to t_i with the gyro), or "estimate": from the gyro/magnetometer consistency (causal
    # in iSAM2, within the look-ahead in fixed-lag, the whole sequence in batch). Both profiles: 0
    # (BROAD: the estimate, 12.7-13.0 ms, makes the raw field agree with the truth in fast motion,
    # but the online modes scored worse with it on both halves: the consistent field is then
    # weighted more and its remaining orientation-dependent error pulls the heading; docs/smoother.md)
    mag_delay_s: float | str | None = None
    mag_kernel: str | None = None           # "huber" | "cauchy" (IRLS weights on the heading residual)
    mag_huber_k: float | None = None
    # disturbance gate: a keyframe's field whose norm departs from the reference by more than this
    # fraction, or whose dip departs by more than mag_gate_dip_rad, is not used (reference: the
    # median norm and dip over the sequence; None/0 disables)
    mag_gate_norm: float | None = None
    mag_gate_dip_rad: float | None = None
    # hard and soft iron as variables of the batch graph, with the iron's regime decided by the graph
    # (fg-batch; graph/iron_joint.py): "auto" (where the field's norm varies, kept where it pays:
    # fgfusion.magnetometer.model.pays), "on", "off"
    mag_calibration: str = "auto"
    # the local Earth field's magnitude (µT, e.g. from a geomagnetic model at the site) for the joint
    # calibration (mag_calibration): fixes S's overall scale where the iron is on the board throughout
    # (no clean rest to take it from); None: the attitude fit's, whose scale is the prior's
    mag_field_uT: float | None = None
    # the heading σ floor of the calibrated field in the iron regime (rad, added to mag_floor_rad);
    # None: it informs the calibration and the regime only, the heading bridges on the gyro there
    # (with one θ for the whole recording every floor from 2 to 40 deg cost accuracy against None on
    # BROAD 32-36; with the slowly varying iron below, 0 pays: docs/magnetometer.md)
    mag_iron_heading_floor_rad: float | None = 0.0
    # a slowly varying iron (mag_calibration): one calibration per knot every mag_iron_segment_s
    # (s; None: one for the whole recording), linear between knots, successive knots joined by a
    # random walk of σ mag_iron_walk_t (T = S⁻¹'s entries, times the magnet's share of the field |b|/|m_n|
    # up to 1: a weak magnet barely moves the sensor's scales) and mag_iron_walk_c_uT (c = S⁻¹·b, µT) per √s
    # (loose: a taped magnet's field is re-fitted every few seconds from the rotation within them;
    # T's walk ~0 since the soft iron comes from the heading-free fit, graph/iron_joint.fit_heading_free:
    # 0.04 let each knot trade soft iron for heading — on the held-out synthetic magnets 0.0004 is
    # 0.79 / 0.79 / 1.49 / 1.47 deg against 0.92 / 0.90 / 1.70 / 1.68: docs/magnetometer.md)
    mag_iron_segment_s: float | None = 5.0
    mag_iron_walk_t: float = 0.0004
    mag_iron_walk_c_uT: float = 4.0
    # --- rest detection (online modes): X_k = X_{k+1} with σ = rest_sigma_rad·√Δt (rad/√s) where
    # the gyro and accelerometer stay within the thresholds for rest_min_s (VQF's rule); 0: off
    rest_sigma_rad: float = 0.0
    rest_min_s: float = 1.5
    rest_gyr_rad_s: float = 2 * DEG
    rest_acc_m_s2: float = 0.5
    # --- SLAM orientation factors (X_k, A = R_nav_slam, C = R_imu_cam; linearised, Huber)
    use_slam: bool = True
    slam_cov: str = "reported"              # "reported" (the SLAM's own) | "rest" (its jitter at rest)
    slam_floor_rad: float = 0.05 * DEG
    slam_huber_k: float = 2.0
    align_prior_sigma_rad: float = 0.5      # loose priors on A and C at their initial guesses
    # SLAM drift: the camera-side rotation C_j = C·Exp(d(t)) walks (Rot3 chain, one key per
    # slam_drift_every_s); C_0 (the SLAM's first frame, where a SLAM has no drift yet) is the mount.
    # 0 disables it (one constant C). None: SLAM_DRIFT_DEFAULT (in batch and full-history iSAM2 a
    # chain, 0 in the windowed modes: fixed-lag, iSAM2 with isam2_history_s, which refuse a value > 0)
    slam_drift_rad_per_sqrt_s: float | None = None
    slam_drift_every_s: float = 1.0
    # A_j links (with the drift chain): stiff, so A is constant in effect while no single key touches
    # every SLAM factor; 1e-4 rad/√s (0.34° over an hour): at 1e-5 the links were 1e9× stiffer than the mount's prior, and a
    # short yaw-only SLAM stream (EuRoC's first 30 s) made the marginals' Cholesky call it indeterminate
    nav_slam_walk_rad_per_sqrt_s: float = 1e-4
    # the A chain's walk about the nav vertical (rad/√s; needs the drift chain): the SLAM's heading
    # error wanders (camera-rate VI-SLAM: its relative heading over 1-2 s ~0.4°/√s worse than the
    # gyro's); "estimate": measured from the poses against the gyro (Problem._slam_heading_walk,
    # causal online); "camera-rate": SLAM_HEADING_WALK_CAMERA_RATE from the SLAM's first link where
    # its poses come at a camera's rate (>= SLAM_CAMERA_RATE_HZ: a frame-to-frame tracker's heading
    # walks), stiff on a keyframe-rate stream (bundle-adjusted: as good as the gyro's over seconds);
    # 0: stiff (off); None: SLAM_HEADING_WALK_DEFAULT (by profile, batch or online)
    slam_heading_walk_rad_per_sqrt_s: str | float | None = None
    handeye_min_rotation_rad: float = 10 * DEG  # online modes: camera rotation of the pairs for C's causal estimate
    # iSAM2 (full history), an estimated mount: all SLAM factors linearised again at the current
    # estimate once C has moved this far from where they were last linearised (rad; 0: never).
    # EuRoC V1_01 + keyframe-rate run 0, poses of unknown kind: 5.49 -> 3.39° over the SLAM span
    online_slam_relinearize_rad: float = 0.5 * DEG
    # full-history iSAM2 with a SLAM stream: every SLAM factor linearised again at the current
    # estimate every this many seconds of keyframes (0: only on the mount's move above). With
    # isam2_partial_relinearize_check=False and wildfire 0 the online solve is then consistent
    # (its X keys and the SLAM factors on them relinearised alike): EuRoC camera run 1 1.939 ->
    # 1.260 deg at 2 s, against the stale-factor default's 1.157 then (docs/smoother.md); ~2.5x the
    # CPU; online_slam_follow_rad (below) is the cheaper consistent path, 1.048 deg there
    online_slam_relinearize_every_s: float = 0.0
    # full-history iSAM2, the SLAM's backlog when it joins (the samples that arrived before the
    # alignment was known): those of keyframes within this many seconds before the join's (and any
    # not solved yet) on their keyframes; the older ones inform A and C only, their keyframes held
    # at the solver's estimate then (each on its keyframe, they made the join's update re-eliminate
    # the whole history, A and C in every separator: sim:thesis 13 of a run's 150 ms). None: every
    # one on its keyframe (the final re-linearisation, isam2_final_relinearize, puts them there)
    online_slam_backlog_s: float | None = 1.0
    # full-history iSAM2 with a SLAM stream: a SLAM factor linearised again at the current estimate
    # once one of its keys (X_k, A_j, C_m) that an update touched has moved this far (rad) from
    # where the factor was linearised, so that the SLAM factors follow the keys iSAM2 relinearises
    # (its AHRS and gravity factors are nonlinear: they follow by themselves). None: the keyframes'
    # isam2_relinearize_threshold where the "camera-rate" heading walk is on (EuRoC camera runs
    # 1/2*/4*: with the camera-rate walk and bias walk 0.810/0.960/0.946 -> 0.833/0.935/0.914 x the SLAM,
    # and no longer at the mercy of how the rows are grouped: docs/smoother.md), else 0 (off:
    # sim:thesis's SLAM, joining with a backlog, took 3.3x the time for it); 0: off
    online_slam_follow_rad: float | None = None
    # what the SLAM's poses are of and how its stream is prepared (fgfusion.alignment, shared with
    # the fusion methods): camera_to_imu "auto" | "estimate" | "known" | "identity"; the clock
    # offset "auto" (estimated on recordings in batch mode, 0 on the simulator and online) |
    # "estimate" | "none" | seconds; slam_failures: re-initialisations get their own A, single bad
    # poses are left out (batch mode: the check looks one sample ahead)
    camera_to_imu: str = "auto"
    slam_time_offset: str | float = "auto"
    # online: a pose stamped before the running clock offset's first estimate waits for it up to
    # this long (s) instead of joining with the prior's offset (0 ± 50 ms). 0 (off): camera-rate
    # iSAM2 1.350 -> 1.258° on run 1 at 3 s but 1.521 -> 1.736° and 1.052 -> 1.116° on runs 2 and 4
    slam_offset_wait_s: float = 0.0
    slam_failures: bool = True
    slam_gravity: str = "auto"  # the SLAM world: "aligned" | "free" | "auto" (by the source: alignment.resolve_gravity)
    # a gravity-aligned SLAM world (slam_gravity resolved "aligned": a VI-SLAM's, VIO's): each segment's
    # first A holds the SLAM world's vertical on the nav vertical with this σ (rad), a tilt-only factor
    # beside A's loose prior; 0: off (A's tilt free, as for a visual SLAM's world, whose vertical is its
    # first camera frame's); None: SLAM_WORLD_TILT_DEFAULT (by mode)
    slam_world_tilt_sigma_rad: float | None = None
    # a known mount (camera_to_imu resolved "identity" or "known": poses of the IMU body, a calibration):
    # C_0's prior σ (rad) instead of align_prior_sigma_rad's; 0: the loose prior; None:
    # SLAM_KNOWN_MOUNT_DEFAULT (by mode)
    slam_known_mount_sigma_rad: float | None = None
    # an estimated mount (camera_to_imu resolved "estimated"): C_0's prior σ (rad) at the mount the poses
    # join at (the hand-eye on what is known then, else the gyro's checked provisional mount), instead of
    # align_prior_sigma_rad's; 0: the loose prior; None:
    # SLAM_HAND_EYE_MOUNT_DEFAULT (by mode: 5° in the windowed modes, 0 elsewhere)
    slam_hand_eye_mount_sigma_rad: float | None = None
    # --- solvers
    n_outer: int = 3                        # batch: whole LM passes re-linearising the linearised factors (at most; after the single steps)
    # batch: no further re-linearisation once a pass moved no keyframe's rotation by more than this
    # (rad): the linearisation point has stopped moving (0: always n_outer passes)
    outer_tol_rad: float = 6e-3
    lm_max_iterations: int = 30
    lag_s: float = 3.0                      # fixed-lag smoother window
    # iSAM2 / fixed-lag: keyframes per solver update (None: 3 in iSAM2, the keyframes between its
    # updates predicted with the gyro from the last solved one: causal; in fixed-lag ~0.6 s of
    # keyframes: its states are reported lag_s late anyway, and one update per keyframe cost ~5x)
    update_every: int | None = None
    isam2_relinearize_threshold: float = 0.01   # rad; alignment/bias keys use 10× that
    isam2_relinearize_skip: int = 10        # GTSAM's default: relinearisation checked every 10 updates
    isam2_wildfire_threshold: float = 0.001  # GTSAM's default; back-substitution stops below it
    # iSAM2: check only the cliques an update touched for relinearisation (True, O(update)) or
    # every variable (False, O(history)); with the partial check the keys relinearised depend on
    # the Bayes tree's shape, i.e. on how the rows are grouped into factors: EuRoC camera run 1
    # stacked vs per-row SLAM rows 1.157 vs 1.233 deg; full check and wildfire 0: equal to 1e-11 deg
    isam2_partial_relinearize_check: bool = True
    isam2_history_s: float | None = None    # None: full history; else states older are marginalised
    isam2_factorization: str | None = None  # iSAM2/fixed-lag: "cholesky" | "qr" (profile)
    isam2_final_relinearize: bool = False   # re-linearise the linearised factors at the end (final = batch)
    # online modes: the SLAM samples of one keyframe and drift segment in one factor, and (iSAM2) the
    # heading rows of an update's three keyframes in one (the same Gaussian in fewer GTSAM objects);
    # False: a factor per row (the reference the stacked rows are tested against)
    online_stacked_rows: bool = True
    # online modes: the magnetometer factors linearised at the solver's estimate when they join the
    # graph ("estimate") or at the causal complementary-filter guess ("initial_guess")
    online_mag_linearize: str = "estimate"
    # online modes: hard and soft iron estimated causally where the raw field is refused and used
    # where the calibrated field passes its own supervisor (graph/iron_online.OnlineIron): "auto" (in use
    # once it is observed and pays: fgfusion.magnetometer.model.pays), "off"
    online_mag_calibration: str = "auto"
    # fixed-lag: how far past t_k the measurements of X_k's factors may reach (s; None:
    # default_lookahead_s(lag_s), 1 s); the gravity window is centred as far as this allows and the
    # factors join once it has passed
    lookahead_s: float | None = None
    # --- profile: "sim" (the thesis simulator's white-noise sensors), "real" (recordings: motion,
    # unmodelled accelerations, magnetic disturbances), "auto" ("sim" when meta holds "sim")
    profile: str = "auto"
    # --- misc
    rest_s: float | None = None             # characterisation window; None: meta["rest_s"], else detected
    covariance: bool = True
    # fixed-lag: the covariances of the keyframes leaving the window within this much time, all
    # computed at the first one's departure (a marginal at the window's old end cost 0.5 ms, a
    # quarter of the smoother's time on BROAD; those after it reuse the tree's cached marginals);
    # 0: each at its own departure
    covariance_every_s: float = 0.3
    init_gain: float = 0.05                 # initial-guess complementary filter gain per keyframe

    def __post_init__(self) -> None:
        self.validate()  # a SmootherParams that exists is a valid one (also after replace())

    @classmethod
    def from_options(cls, **options) -> SmootherParams:
        check_fields(cls, options, "smoother")
        return cls(**options)

    def resolved(self, sequence=None, online: bool = False, windowed: bool = False, **changes) -> SmootherParams:
        """A copy with every profile-dependent ``None`` field set from the profile
        (``profile="auto"``: "sim" if ``sequence.meta`` holds ``"sim"``, else "real");
        ``online``: for an online mode (a look-ahead: fg-isam2, fg-fixed-lag), whose defaults
        differ where SLAM_HEADING_WALK_DEFAULT says; ``windowed``: for a windowed mode (fixed-lag,
        iSAM2 with ``isam2_history_s``), where SLAM_DRIFT_DEFAULT says (``smoother.mode_params``
        passes both from the mode; a Problem from its look-ahead: > 0 fixed-lag, 0 iSAM2);
        ``changes``: other fields set in the same copy (one copy, one validation: the online
        modes' rest window, ``smoother.mode_params``)."""
        from dataclasses import replace
        prof = self.profile
        if prof == "auto":
            prof = "sim" if (sequence is None or "sim" in (sequence.meta or {})) else "real"
        vals = {k: v for k, v in PROFILES[prof].items() if getattr(self, k) is None}
        if self.acc_offset is None and sequence is not None:
            # the sequence's fact, as every method resolves it (a level rest is a loader's fact)
            vals["acc_offset"] = setup.acc_offset_mode(sequence, "auto")
        if self.slam_heading_walk_rad_per_sqrt_s is None:
            vals["slam_heading_walk_rad_per_sqrt_s"] = SLAM_HEADING_WALK_DEFAULT["online" if online else "batch"][prof]
        if self.slam_drift_rad_per_sqrt_s is None:
            vals["slam_drift_rad_per_sqrt_s"] = SLAM_DRIFT_DEFAULT["windowed" if windowed else "full_history"]
        for name, default in (("slam_world_tilt_sigma_rad", SLAM_WORLD_TILT_DEFAULT),
                              ("slam_known_mount_sigma_rad", SLAM_KNOWN_MOUNT_DEFAULT),
                              ("slam_hand_eye_mount_sigma_rad", SLAM_HAND_EYE_MOUNT_DEFAULT)):
            if getattr(self, name) is None:
                vals[name] = default["windowed" if windowed else "full_history"]
        vals.update(changes)
        if not vals and prof == self.profile:
            return self  # resolved already (live resolves once; a copy costs a validation, ~1 ms)
        out = replace(self, profile=prof, **vals)
        return out

    def validate(self) -> None:
        """ValueError naming the first field of the wrong type or outside its range."""
        for f in fields(self):
            check_value(f.name, str(f.type), getattr(self, f.name))
        for k in _POSITIVE:
            v = getattr(self, k)
            if v is not None and not v > 0:
                raise ValueError(f"{k}: expected > 0, got {v}")
        for k in _AT_LEAST_ONE:
            v = getattr(self, k)
            if v is not None and v < 1:
                raise ValueError(f"{k}: expected >= 1, got {v}")
        if self.online_slam_follow_rad is not None and not self.online_slam_follow_rad >= 0:
            raise ValueError(f"online_slam_follow_rad: expected None or >= 0 rad (0: off), got {self.online_slam_follow_rad}")
        if self.online_slam_relinearize_every_s < 0:
            raise ValueError(f"online_slam_relinearize_every_s: expected >= 0 (0: off), got {self.online_slam_relinearize_every_s}")
        if self.online_slam_backlog_s is not None and not self.online_slam_backlog_s >= 0:
            raise ValueError(f"online_slam_backlog_s: expected None or >= 0 s, got {self.online_slam_backlog_s}")
        if self.profile not in ("auto", "sim", "real"):
            raise ValueError(f"profile: expected 'auto', 'sim' or 'real', got {self.profile!r}")
        for k in ("gravity_kernel", "mag_kernel"):
            v = getattr(self, k)
            if v is not None and v not in ("huber", "cauchy"):
                raise ValueError(f"{k}: expected 'huber' or 'cauchy', got {v!r}")
        if self.bias_model not in ("random_walk", "constant"):
            raise ValueError(f"bias_model: expected 'random_walk' or 'constant', got {self.bias_model!r}")
        if self.slam_cov not in ("reported", "rest"):
            raise ValueError(f"slam_cov: expected 'reported' or 'rest', got {self.slam_cov!r}")
        if self.isam2_factorization is not None and str(self.isam2_factorization).lower() not in ("cholesky", "qr"):
            raise ValueError(f"isam2_factorization: expected 'cholesky' or 'qr', got {self.isam2_factorization!r}")
        if self.gyro_interval not in (None, "forward", "backward"):
            raise ValueError(f"gyro_interval: expected 'forward' or 'backward', got {self.gyro_interval!r}")
        if self.acc_offset not in (None, "level", "none"):
            raise ValueError(f"acc_offset: expected 'level' or 'none', got {self.acc_offset!r}")
        if self.mag_delay_s is not None and self.mag_delay_s != "estimate":
            try:
                float(self.mag_delay_s)
            except (TypeError, ValueError):
                raise ValueError(f"mag_delay_s: expected seconds or 'estimate', got {self.mag_delay_s!r}") from None
        if self.mag_calibration not in ("auto", "on", "off"):
            raise ValueError(f"mag_calibration: expected 'auto', 'on' or 'off', got {self.mag_calibration!r}")
        if self.online_mag_calibration not in ("auto", "off"):
            raise ValueError(f"online_mag_calibration: expected 'auto' or 'off', got {self.online_mag_calibration!r}")
        if self.online_mag_linearize not in ("estimate", "initial_guess"):
            raise ValueError(f"online_mag_linearize: expected 'estimate' or 'initial_guess', "
                             f"got {self.online_mag_linearize!r}")
        if self.lookahead_s is not None and not 0 <= self.lookahead_s < self.lag_s:
            raise ValueError(f"lookahead_s: expected 0 <= lookahead_s < lag_s ({self.lag_s}), got {self.lookahead_s}")
        if not self.outer_tol_rad >= 0:
            raise ValueError(f"outer_tol_rad: expected >= 0, got {self.outer_tol_rad}")
        if not self.covariance_every_s >= 0:
            raise ValueError(f"covariance_every_s: expected >= 0, got {self.covariance_every_s}")
        if not self.slam_offset_wait_s >= 0:
            raise ValueError(f"slam_offset_wait_s: expected >= 0 s, got {self.slam_offset_wait_s}")
        w = self.slam_heading_walk_rad_per_sqrt_s
        if w is not None and w not in HEADING_WALK_RULES and (isinstance(w, str) or not w >= 0):
            raise ValueError(f"slam_heading_walk_rad_per_sqrt_s: expected 'estimate', 'camera-rate' or >= 0 rad/√s, "
                             f"got {w!r}")
        for k in ("slam_world_tilt_sigma_rad", "slam_known_mount_sigma_rad", "slam_hand_eye_mount_sigma_rad"):
            v = getattr(self, k)
            if v is not None and not v >= 0:
                raise ValueError(f"{k}: expected >= 0 rad (0: off) or None (by mode), got {v}")
        if self.slam_drift_rad_per_sqrt_s is not None and not self.slam_drift_rad_per_sqrt_s >= 0:
            raise ValueError(f"slam_drift_rad_per_sqrt_s: expected >= 0, got {self.slam_drift_rad_per_sqrt_s}")


_POSITIVE = ("keyframe_rate_hz", "bias_every_s", "bias_walk_online_rad_s_per_sqrt_s", "bias_walk_camera_rate_rad_s_per_sqrt_s",
             "bias_prior_sigma_rad_s", "gyro_sigma_rad_s", "acc_sigma_m_s2", "mag_sigma",
             "mag_field_uT", "mag_iron_segment_s", "mag_iron_walk_t", "mag_iron_walk_c_uT",
             "align_prior_sigma_rad", "slam_drift_every_s", "lag_s", "rest_s")
_AT_LEAST_ONE = ("keyframe_every", "aiding_every", "update_every", "lm_max_iterations", "isam2_relinearize_skip")


# Profile-dependent defaults. "sim": the thesis simulator (white-noise sensors, level start, no
# disturbances). "real": recordings (BROAD, EuRoC, the device): the board need not be level at rest
# (so no "level" accelerometer offset: it would turn the start tilt into an offset), fast motions
# with linear accelerations of several g (a wider gravity σ that grows with |ω| and ||f| − g|, and a
# Cauchy kernel), gyro scale errors, a faster bias walk, and magnetic disturbances (gate + Cauchy).
PROFILES = {
    "sim": dict(acc_offset="level", gyro_interval="forward", bias_walk_rad_s_per_sqrt_s=1e-3 * DEG, gyro_scale_sigma=0.0,
                gravity_floor_rad=0.5 * DEG, gravity_dyn_gain=2.0, gravity_gyro_gain=0.0,
                gravity_kernel="huber", gravity_huber_k=1.345, mag_floor_rad=0.5 * DEG,
                mag_kernel="huber", mag_huber_k=2.0, mag_gate_norm=0.0, mag_gate_dip_rad=0.0,
                gravity_window_s=0.0, gravity_velocity_sigma_m_s=0.0, mag_gyro_gain=0.0,
                isam2_factorization="qr", mag_delay_s=0.0, mag_gyro_gain_online=0.0,
                mag_disturbance_gain=0.0),  # Cholesky: sim:thesis seed 1 indeterminate at x240
    "real": dict(acc_offset="none", gyro_interval="backward", bias_walk_rad_s_per_sqrt_s=1e-2 * DEG, gyro_scale_sigma=0.005,
                 gravity_floor_rad=2.0 * DEG, gravity_dyn_gain=2.0, gravity_gyro_gain=0.05,
                 gravity_kernel="cauchy", gravity_huber_k=2.0, mag_floor_rad=2.0 * DEG,
                 mag_kernel="cauchy", mag_huber_k=2.0, mag_gate_norm=0.1, mag_gate_dip_rad=10 * DEG,
                 gravity_window_s=2.0, gravity_velocity_sigma_m_s=0.5, mag_gyro_gain=1.0,
                 isam2_factorization="qr", mag_delay_s=0.0, mag_gyro_gain_online=0.2,
                 mag_disturbance_gain=2.0),
}


# slam_heading_walk_rad_per_sqrt_s when None (its one default; SmootherParams.resolved applies it):
# batch on recordings "estimate", the walk measured from the whole stream (camera-rate runs 1 / 2* / 4*
# 1.069 / 1.288 / 0.865 -> 0.919 / 0.908 / 0.783 deg, keyframe-rate mean 0.889 -> 0.871); off on the
# simulator, whose SLAM error is no walk by construction (sim:thesis's A 0.50 -> 0.53 deg with it);
# online on recordings "camera-rate" (fg-isam2; fg-fixed-lag has no A chain): the causal estimate's
# early values scatter the camera runs (a walk switched on mid-stream locks the heading at the SLAM's
# error of that moment), a fixed walk from the first link does not (docs/smoother.md)
SLAM_HEADING_WALK_DEFAULT = {"batch": {"real": "estimate", "sim": 0.0}, "online": {"real": "camera-rate", "sim": 0.0}}
HEADING_WALK_RULES = ("estimate", "camera-rate")
# "camera-rate": the walk (rad/√s) and the pose rate (Hz) from which a stream counts as camera-rate.
# 0.25 deg/√s chosen on camera-rate run 1 (dev) with the SLAM factors following their keys
# (online_slam_follow_rad) and the camera-rate bias walk, from 0.25-0.6 x bias walk 1e-3 / 2e-3 / the
# profile's (run 1: 0.82-0.96x the SLAM over that grid, both row groupings; 0.25 with 1e-3 the lowest
# on both, 0.833 / 0.824x); before (stale SLAM factors) 0.45 had been chosen from 0.15-0.6 at 0.979 /
# 0.979 / 1.064x on runs 1 / 2* / 4*, figures that moved by +-0.1 with the tree's shape. The streams'
# relative heading error against the truth grows ~0.4 deg/√s from 1 to 2 s. 10 Hz: EuRoC's
# camera-rate runs are 20 Hz, its keyframe-rate ones ~1.5 Hz
SLAM_HEADING_WALK_CAMERA_RATE = 0.25 * DEG
SLAM_CAMERA_RATE_HZ = 10.0


def median_pose_interval_s(t: np.ndarray) -> float | None:
    """The median interval of poses stamped ``t`` (s); None for fewer than three poses."""
    return float(np.median(np.diff(t))) if len(t) >= 3 else None


def at_camera_rate(pose_interval_s: float | None) -> bool:
    """Whether poses whose median interval is ``pose_interval_s`` come at a camera's rate (≥
    SLAM_CAMERA_RATE_HZ; None, too few poses: no) — the one rule (the camera-rate regime,
    :func:`resolve_slam_regime`, and the windowed modes' A heading at the join, online.py)."""
    return pose_interval_s is not None and bool(pose_interval_s <= 1.0 / SLAM_CAMERA_RATE_HZ)


@dataclass(frozen=True)
class SlamRegime:
    """The "camera-rate" regime as resolved for one run (:func:`resolve_slam_regime`, the one place that
    decides it): the A chain's heading walk, the gyro bias walk and the SLAM factors' follow go
    together. ``Problem`` reads ``heading_walk_rad_per_sqrt_s`` (the walk on every A link, 0:
    stiff; None: the rule is not "camera-rate", Problem's own: "estimate", a number) and
    ``bias_walk_rad_s_per_sqrt_s``; the online loop ``follow_rad`` (full-history iSAM2; 0: off).
    ``why`` says what decided it (``SmootherResult.info["slam_regime"]``)."""

    camera_rate: bool
    why: str
    heading_walk_rad_per_sqrt_s: float | None
    bias_walk_rad_s_per_sqrt_s: float
    follow_rad: float

    def as_params(self, online: bool) -> dict:
        """The fields of :class:`SmootherParams` that give this regime's values explicitly
        (``SmootherResult.params``: a run with them is the same run, the rule not applied again):
        the heading walk as a number (where the rule was "camera-rate"), the bias walk in the field
        the mode reads (``online``: the online modes' own), the camera-rate bias walk None (applied
        already), the follow threshold."""
        walk = "bias_walk_online_rad_s_per_sqrt_s" if online else "bias_walk_rad_s_per_sqrt_s"
        out = {walk: self.bias_walk_rad_s_per_sqrt_s, "bias_walk_camera_rate_rad_s_per_sqrt_s": None,
               "online_slam_follow_rad": self.follow_rad}
        if self.heading_walk_rad_per_sqrt_s is not None:
            out["slam_heading_walk_rad_per_sqrt_s"] = self.heading_walk_rad_per_sqrt_s
        return out


def windowed_mode(mode: str, p: SmootherParams) -> bool:
    """Whether ``mode`` ("batch", "isam2", "fixed_lag") runs windowed — a fixed-lag window that
    marginalises (fixed-lag; iSAM2 with ``isam2_history_s``): one constant camera mount, no drift
    chain, no full-history SLAM follow. The one place that decides it (smoother.mode_params, Problem,
    the online loop read it)."""
    return mode == "fixed_lag" or (mode == "isam2" and p.isam2_history_s is not None)


def resolve_slam_regime(p: SmootherParams, *, online: bool, windowed: bool, links: int = 0,
                        pose_interval_s: float | None = None) -> SlamRegime:
    """The camera-rate regime of a run with resolved parameters ``p`` (:meth:`SmootherParams.resolved`):
    on where ``slam_heading_walk_rad_per_sqrt_s`` is "camera-rate", the SLAM stream has an A chain
    (``links`` ≥ 1: two drift keys or more in one segment) and its poses come at a camera's rate (the median
    ``pose_interval_s`` of the poses known when the first link joins, ≤ 1 / SLAM_CAMERA_RATE_HZ;
    None: fewer than three such poses, or no SLAM stream). There the A chain's heading walks at
    SLAM_HEADING_WALK_CAMERA_RATE from the first link (switched on later, it locks the heading at the
    SLAM's error of that moment: docs/smoother.md), the gyro's vertical bias, which then holds the
    heading over tens of seconds, walks at ``bias_walk_camera_rate_rad_s_per_sqrt_s`` (None: the
    mode's walk), and, in full-history iSAM2 (``online`` and not ``windowed``), the SLAM factors
    follow the keys iSAM2 relinearises at ``isam2_relinearize_threshold``
    (``online_slam_follow_rad``, None: that where camera-rate, else 0)."""
    base = p.bias_walk_online_rad_s_per_sqrt_s if online else None
    bias_walk = float(p.bias_walk_rad_s_per_sqrt_s if base is None else base)
    rule = p.slam_heading_walk_rad_per_sqrt_s
    walk = None
    if rule != "camera-rate":
        on, why = False, f"slam_heading_walk_rad_per_sqrt_s {rule!r}, not the 'camera-rate' rule"
    elif links < 1:
        on, why, walk = False, "'camera-rate' rule: no A chain (no two SLAM drift keys in one segment)", 0.0
    elif pose_interval_s is None:
        on, why, walk = False, "'camera-rate' rule: fewer than three poses known when the first A link joins", 0.0
    else:
        rate = 1.0 / pose_interval_s if pose_interval_s > 0 else np.inf
        on = at_camera_rate(pose_interval_s)
        why = (f"'camera-rate' rule: poses at {rate:.1f} Hz (median interval of those known when the first A link "
               f"joins) {'>=' if on else '<'} {SLAM_CAMERA_RATE_HZ:g} Hz")
        walk = SLAM_HEADING_WALK_CAMERA_RATE if on else 0.0
    if on and p.bias_walk_camera_rate_rad_s_per_sqrt_s is not None:
        bias_walk = float(p.bias_walk_camera_rate_rad_s_per_sqrt_s)
    follow = p.online_slam_follow_rad
    if follow is None:
        follow = float(p.isam2_relinearize_threshold) if on else 0.0
    follow = float(follow) if online and not windowed else 0.0
    return SlamRegime(on, why, walk, bias_walk, follow)


@dataclass
class Characterisation:
    """Rest-window statistics in SI (gyro rad/s, acc m/s², mag in its own unit)."""

    gyro_bias_rad_s: np.ndarray
    gyro_sigma_rad_s: np.ndarray
    acc_offset_m_s2: np.ndarray
    acc_sigma_m_s2: np.ndarray
    mag_sigma: np.ndarray | None
    samples: int
    window_s: float
    # the rest window's median sample period (s): the nominal period an online mode knows once its
    # preparation is done (not the whole recording's median)
    dt_s: float | None = None


def default_lookahead_s(lag_s: float) -> float:
    """The fixed-lag mode's look-ahead when none is given: the reach of its measurements (the real
    profile's centred 2 s gravity window, 1 s past t_k; the magnetometer gate's 0.5 s), at most
    half the lag. A later join only leaves less of the window to smooth each factor in: BROAD's
    development half, lag 3 s, look-ahead 0.5 / 1.0 / 1.5 / 2.0 s: 2.076 / 1.998 / 2.056 / 2.110°
    (docs/smoother.md)."""
    return min(1.0, 0.5 * float(lag_s))


def rest_window_s(sequence, params: SmootherParams) -> float:
    """The rest window, resolved as for every method (:func:`fgfusion.sequence_setup.rest_window_s`)."""
    return setup.rest_window_s(sequence, params.rest_s)


def characterise(sequence, params: SmootherParams) -> Characterisation:
    """The thesis EKF's characterisation (``kalman_baseline.sensors.characterise_rest``) of the rest
    window, converted to SI; the accelerometer offset (``acc_offset="level"``) as the thesis's
    T2.5, for either sign of the body's z axis."""
    from kalman_baseline.sensors import characterise_rest

    imu = sequence.imu
    rest = rest_window_s(sequence, params)
    # the rest's samples, its end included whatever the clock's start (rest.samples_within)
    sel = rest_mask(imu.t, rest)
    if sel.sum() < 10:
        raise ValueError(f"{sequence.name}: rest window of {rest} s holds {int(sel.sum())} IMU samples; "
                         "need at least 10 (set rest_s)")
    dt = float(np.median(np.diff(imu.t[sel])))  # (the rest's: causal for the online modes)
    c = characterise_rest(imu.gyr[sel] / DEG, imu.acc[sel], None if imu.mag is None else imu.mag[sel],
                          dt, acc_offset="none", g=G)
    mag_sigma = None if c["mag_sigma"] is None else np.asarray(c["mag_sigma"])
    if mag_sigma is not None and imu.mag_mask is not None:
        # a slower magnetometer: its noise from its own samples (the loader's interpolations
        # between them average the noise down)
        ms = sel & imu.mag_mask
        if ms.sum() >= 5:
            mag_sigma = np.std(imu.mag[ms], axis=0)
    offset = np.zeros(3)
    if params.acc_offset == "level":
        # the thesis's T2.5 set-up: level at rest, so z reads ±g (−g with z down as in FRD, +g with
        # z up as in FLU) and every other reading is offset
        mean = imu.acc[sel].mean(axis=0)
        if abs(mean[2]) > 0.95 * G and np.hypot(mean[0], mean[1]) < 0.1 * G:
            offset = mean - np.array([0.0, 0.0, np.sign(mean[2]) * G])
        else:
            log.warning("%s: the board is not level at rest (mean acc %s m/s²); no accelerometer offset "
                        "is subtracted", sequence.name, np.round(mean, 3).tolist())
    return Characterisation(
        gyro_bias_rad_s=np.asarray(c["gyro_bias_deg_s"]) * DEG,
        gyro_sigma_rad_s=np.asarray(c["gyro_sigma_deg_s"]) * DEG,
        acc_offset_m_s2=offset,
        acc_sigma_m_s2=np.asarray(c["acc_sigma"]),
        mag_sigma=mag_sigma,
        samples=int(sel.sum()), window_s=rest, dt_s=dt)


def declination_rad(sequence, params: SmootherParams) -> float:
    """Magnetic declination (a known quantity, e.g. from a geomagnetic model at the site), resolved
    as for every method (:func:`fgfusion.sequence_setup.declination_rad`)."""
    return setup.declination_rad(sequence, params.mag_declination_rad)
