"""The immutable results of the alignment steps, and how an alignment is applied to a stream.

Each step returns its own frozen record (:class:`HandEye`, :class:`ClockOffset`,
:class:`Failures`, :class:`WorldFit`); :class:`Alignment` gathers them for a stream. A later step
(the world fit, the smoother's graph variables) returns a new :class:`Alignment`
(``dataclasses.replace``), never edits one. The records also read like the dicts they replaced
(``he["q_imu_cam_wxyz"]``).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, fields

import numpy as np

from .. import rotations as rot
from ..types import OrientationTrack

__all__ = ["HandEye", "ClockOffset", "Failures", "WorldFit", "Alignment", "apply_alignment",
           "WORLD_TO_NAV", "CAMERA_TO_IMU_LABELS", "WARN_RESIDUAL_DEG"]

# one threshold for "the aligned SLAM disagrees with its reference": the world fit's RMS residual
# above it is warned about, naming what to check (align(), fit_world() and the graph's hand-eye)
WARN_RESIDUAL_DEG = 5.0


class _Record:
    """Read access by key, for callers written against the old dict results."""

    def __getitem__(self, key):
        if key not in self.keys():
            raise KeyError(key)
        return getattr(self, key)

    def get(self, key, default=None):
        return getattr(self, key) if key in self.keys() else default

    def keys(self):
        return [f.name for f in fields(self)]

    def __contains__(self, key):
        return key in self.keys()


@dataclass(frozen=True)
class HandEye(_Record):
    """Camera-to-IMU rotation from relative rotations (:func:`.rotation_fit.estimate_camera_to_imu`)."""

    q_imu_cam_wxyz: np.ndarray
    rms_rad: float
    pairs: int
    conditioning: float
    dropped_pairs: int = 0


@dataclass(frozen=True)
class ClockOffset(_Record):
    """SLAM-to-IMU clock offset (:func:`.clock.estimate_time_offset`)."""

    offset_s: float
    sigma_s: float
    pairs: int
    residual_rad: float
    at_bound: bool = False   # the optimum is at ±max_offset_s (the true offset may lie beyond)


@dataclass(frozen=True)
class Failures(_Record):
    """Re-initialisations and bad poses (:func:`.failures.detect_slam_failures`). ``decided_t``:
    per sample, the latest SLAM stamp its verdict looked at (NaN: not decided, e.g. a bad pose at
    the end of the data); a causal consumer uses a sample only once that time has arrived."""

    segment: np.ndarray
    outlier: np.ndarray
    segments: int
    outliers: int
    gaps: int
    breaks: list
    decided_t: np.ndarray | None = None


@dataclass(frozen=True)
class WorldFit(_Record):
    """One segment's SLAM-world-to-nav rotation (:func:`.rotation_fit.estimate_world_to_nav`)."""

    q_nav_slam_wxyz: np.ndarray
    rms_rad: float
    samples: int
    tilt_rad: float
    gravity: str


# what Alignment.camera_to_imu may say, and how the summary line says it
CAMERA_TO_IMU_LABELS = {
    "identity": "poses of the IMU body (camera-to-IMU = identity)",
    "known": "camera poses, camera-to-IMU from the calibration",
    "estimated": "camera-to-IMU estimated (hand-eye)",
    "fallback-known": "camera-to-IMU undetermined by the motion: the calibration's used",
    "fallback-identity": "camera-to-IMU undetermined by the motion and no calibration: identity assumed",
}
# what Alignment.world_to_nav may say (None: nothing to add to the summary)
WORLD_TO_NAV = {
    "estimated": None,                       # fitted against the reference (summary: the fit)
    "identity": "world = nav (not aligned)",  # align=False: the thesis's set-up
    "not fitted": "world not fitted",        # align(world=False): a later step fits it
    "first frame": "world from the first frame",
    "graph variable": "world estimated (graph variable)",
    "not used": "SLAM not used (too few samples)",
}


@dataclass(frozen=True)
class Alignment:
    """The constant rotations between a SLAM stream and the navigation frame, how they were
    obtained, and what the stream needed on the way.

    ``q_nav_slam_wxyz`` is the first segment's world rotation; a SLAM that re-initialised has one
    per segment (``segment_q_nav_slam_wxyz``, ``segment`` per sample, −1 = not used).
    ``time_offset_s``: the SLAM's stamp t is the body's pose at IMU time t + δ. ``outlier``: the
    samples found to be bad poses (left out). ``known_t``: per sample, the IMU time from which
    what this alignment says about it is known (causal preparation; None: after the whole
    stream)."""

    q_nav_slam_wxyz: np.ndarray
    q_imu_cam_wxyz: np.ndarray
    window_s: tuple[float, float] = (float("nan"), float("nan"))
    camera_to_imu: str = "estimated"
    world_to_nav: str = "estimated"
    info: dict = field(default_factory=dict)
    time_offset_s: float = 0.0
    segment: np.ndarray | None = None
    segment_q_nav_slam_wxyz: np.ndarray | None = None
    outlier: np.ndarray | None = None
    known_t: np.ndarray | None = None
    # online: per sample, the clock offset it uses (the running estimate known at its stamp) and
    # that estimate's σ (None: ``time_offset_s`` for every sample)
    time_offset_track: np.ndarray | None = None
    time_offset_sigma_track: np.ndarray | None = None

    def __post_init__(self):
        # deep-immutable: every array a read-only copy of its own and ``info`` a deep copy, so a
        # replace() or a caller never shares (and never changes) another alignment's state
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v = np.array(v, copy=True)
                v.flags.writeable = False
                object.__setattr__(self, f.name, v)
        object.__setattr__(self, "info", copy.deepcopy(self.info))
        if self.camera_to_imu not in CAMERA_TO_IMU_LABELS:
            raise ValueError(f"Alignment.camera_to_imu: expected one of {', '.join(CAMERA_TO_IMU_LABELS)}, "
                             f"got {self.camera_to_imu!r}")
        if self.world_to_nav not in WORLD_TO_NAV:
            raise ValueError(f"Alignment.world_to_nav: expected one of {', '.join(WORLD_TO_NAV)}, "
                             f"got {self.world_to_nav!r}")

    @property
    def camera_to_imu_fallback(self) -> bool:
        return self.camera_to_imu.startswith("fallback-")

    def summary(self) -> str:
        """One line for the bench row and the log."""
        i = self.info
        parts = [CAMERA_TO_IMU_LABELS[self.camera_to_imu]]
        if self.camera_to_imu == "estimated" and "hand_eye_from_identity_deg" in i:
            parts[-1] += f", {i['hand_eye_from_identity_deg']:.2f}° from identity"
        if self.world_to_nav == "estimated":
            g = i.get("world_gravity")
            parts.append("world gravity-aligned: heading fitted" if g == "aligned" else "world fitted on 3 axes")
            parts.append(f"world residual {np.degrees(i.get('world_rms_rad', np.nan)):.2f}°")
        else:
            parts.append(WORLD_TO_NAV[self.world_to_nav])
        if "time_offset_sigma_s" in i:
            parts.append(f"time offset {1e3 * self.time_offset_s:+.1f} ± {1e3 * i['time_offset_sigma_s']:.1f} ms")
        elif self.time_offset_s:
            parts.append(f"time offset {1e3 * self.time_offset_s:+.1f} ms (given)")
        if self.segment_q_nav_slam_wxyz is not None and len(self.segment_q_nav_slam_wxyz) > 1:
            parts.append(f"{len(self.segment_q_nav_slam_wxyz)} segments (re-initialisations)")
        elif self.segment is not None and (self.segment >= 0).any() and self.segment.max() > 0:
            parts.append(f"{int(self.segment.max()) + 1} segments (re-initialisations)")
        if self.outlier is not None and self.outlier.any():
            parts.append(f"{int(self.outlier.sum())} outlier poses left out")
        if "ahrs" in i:  # the thesis's fusion models: which AHRS filter they ran (ahrs=auto's choice)
            parts.append(f"AHRS {i['ahrs']}")
        if "sync" in i:  # and how they were synchronised with the SLAM (sync=auto's choice)
            parts.append(f"sync {i['sync']}")
        if "heading" in i:  # the track-to-track models' AHRS heading (heading=auto's choice)
            parts.append(f"heading: {i['heading']}")
        if "rho" in i:  # fuse-t2t's 4.10 ρ (rho=auto's choice)
            parts.append(f"rho {i['rho']}")
        if "slam_noise" in i:  # the SLAM's measurement noise: rest statistics or estimated in motion
            parts.append(f"SLAM noise {i['slam_noise']}")
        return "; ".join(parts)


def apply_alignment(slam: OrientationTrack, alignment: Alignment, nav_frame: str) -> OrientationTrack:
    """The SLAM stream as a body→nav track: ``q_nb = q_nav_slam ⊗ q_slam_cam ⊗ q_imu_cam⁻¹``,
    with each segment's own ``q_nav_slam``, the stamps moved by the time offset, and outlier poses
    (and samples in no segment) marked invalid.

    The SLAM's covariance is a right perturbation of ``q_slam_cam`` (camera frame); with
    ``q_slam_cam ⊗ Exp(δc)``, ``q_nb ⊗ Exp(R_ic δc)`` follows, so ``Σ_body = R_ic Σ_cam R_icᵀ``
    (the alignment rotations themselves are treated as exact)."""
    q_ic = alignment.q_imu_cam_wxyz
    n = len(slam)
    valid = slam.valid.copy()
    if alignment.segment is not None and alignment.segment_q_nav_slam_wxyz is not None \
            and len(alignment.segment_q_nav_slam_wxyz):
        seg = alignment.segment
        q_ns = alignment.segment_q_nav_slam_wxyz[np.clip(seg, 0, None)]
        valid &= seg >= 0
    else:
        q_ns = np.broadcast_to(alignment.q_nav_slam_wxyz, (n, 4))
    if alignment.outlier is not None:
        valid &= ~alignment.outlier
    q = rot.mul(rot.mul(q_ns, slam.quat_wxyz), rot.conj(q_ic))
    cov = None
    if slam.cov is not None:
        R = rot.to_matrix(q_ic)
        cov = R @ slam.cov @ R.T
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    t = slam.t + alignment.time_offset_s
    return OrientationTrack(t, rot.normalize(q), cov, nav_frame, valid, dict(slam.extras), slam.name or "slam")
