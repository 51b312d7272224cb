"""Validated containers shared by every part of fgfusion (see docs/conventions.md).

Conventions (the contract between loaders, estimators, metrics and viewers):

* time ``t``: seconds, float64, strictly increasing;
* quaternions: Hamilton, scalar first ``[w, x, y, z]``, ``q_nb`` maps body vectors into the
  navigation frame; arrays carry their order in the name (``quat_wxyz``);
* ``ImuData.acc`` is specific force in m/s² (at rest it reads +g along the body's up axis),
  ``gyr`` rad/s, ``mag`` µT (or unit-free when normalised);
* ``OrientationTrack.cov``: 3×3 rotation-error covariance, right perturbation
  ``R = R̂·Exp(δθ)`` (GTSAM's), rad².

Validation happens at construction. Bad input raises ``ValueError`` naming the field and the
first bad index; nothing is ever dropped or reordered silently.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["ImuData", "OrientationTrack", "CameraStream", "Sequence", "validate_time", "validate_array"]

# unit quaternions must be unit to this tolerance; loaders normalise and report before this
_QUAT_NORM_TOL = 1e-6
# a norm this close to 1 is unit to round-off: the quaternion is kept as given (4 ulps of 1)
_QUAT_ROUNDOFF = 4 * np.finfo(float).eps


def _first_bad_row(mask: np.ndarray) -> int:
    rows = mask.reshape(mask.shape[0], -1).any(axis=1) if mask.ndim > 1 else mask
    return int(np.flatnonzero(rows)[0])


def validate_array(name: str, value: Any, shape_tail: tuple[int, ...], n: int | None = None,
                   allow_nan: bool = False) -> np.ndarray:
    """Return ``value`` as a float64 array of shape ``(n, *shape_tail)``.

    Raises ``ValueError`` naming ``name`` and, for non-finite values, the first bad index.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot be read as a float array ({exc})") from None
    expected = "(N, " + ", ".join(str(s) for s in shape_tail) + ")" if shape_tail else "(N,)"
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != tuple(shape_tail):
        raise ValueError(f"{name}: expected shape {expected}, got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} rows (one per time stamp), got {arr.shape[0]}")
    bad = ~np.isfinite(arr)
    if allow_nan:
        bad &= ~np.isnan(arr)
    if bad.any():
        i = _first_bad_row(bad)
        raise ValueError(f"{name}: non-finite value at index {i}: {arr[i].tolist()}")
    return arr


def validate_time(name: str, t: Any) -> np.ndarray:
    """Time stamps: 1-D, finite, strictly increasing (no repeats, never backwards)."""
    t = validate_array(name, t, ())
    if t.shape[0] == 0:
        raise ValueError(f"{name}: empty (at least one sample is required)")
    d = np.diff(t)
    if (d <= 0).any():
        i = int(np.flatnonzero(d <= 0)[0]) + 1
        what = "repeats" if d[i - 1] == 0 else "goes backwards"
        raise ValueError(
            f"{name}: time stamp {what} at index {i} ({float(t[i - 1])!r} -> {float(t[i])!r}); "
            "time must be strictly increasing")
    return t


@dataclass(eq=False)
class ImuData:
    """Synchronous IMU samples.

    ``t`` (N,) s; ``gyr`` (N, 3) rad/s; ``acc`` (N, 3) m/s² specific force; ``mag`` (N, 3) µT or
    ``None``. ``frame`` names the body frame the axes are expressed in (e.g. ``"FRD"``).
    ``mask`` (N,) bool or ``None``: ``False`` where the sample was not measured but filled in by
    the loader (a short NaN run bridged, see :mod:`fgfusion.io.repair`); the values there are
    finite (gyro interpolated) and estimators use no accelerometer/magnetometer update there.
    ``mag_mask`` (N,) bool or ``None``: ``False`` where the magnetometer alone was not measured (a
    slower magnetometer between its samples, a dropout): its values there are resampled between
    the measured ones, and estimators that can skip a magnetometer update do so there.
    """

    t: np.ndarray
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray | None = None
    frame: str = "body"
    mag_unit: str = "uT"
    mask: np.ndarray | None = None
    mag_mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.t = validate_time("imu.t", self.t)
        n = self.t.shape[0]
        self.gyr = validate_array("imu.gyr", self.gyr, (3,), n)
        self.acc = validate_array("imu.acc", self.acc, (3,), n)
        if self.mag is not None:
            self.mag = validate_array("imu.mag", self.mag, (3,), n)
        if self.mask is not None:
            m = np.asarray(self.mask)
            if m.shape != (n,) or m.dtype != bool:
                raise ValueError(f"imu.mask: expected a bool array of shape ({n},), got {m.dtype} {m.shape}")
            self.mask = None if m.all() else m
        if self.mag_mask is not None:
            m = np.asarray(self.mag_mask)
            if self.mag is None or m.shape != (n,) or m.dtype != bool:
                raise ValueError(f"imu.mag_mask: expected a bool array of shape ({n},) with imu.mag given, "
                                 f"got {m.dtype} {m.shape}" + (" and no mag" if self.mag is None else ""))
            self.mag_mask = None if m.all() else m

    def __len__(self) -> int:
        return self.t.shape[0]

    @property
    def rate_hz(self) -> float:
        """Median sampling rate."""
        return float(1.0 / np.median(np.diff(self.t))) if len(self) > 1 else float("nan")

    def slice(self, start: int, stop: int) -> ImuData:
        return ImuData(self.t[start:stop], self.gyr[start:stop], self.acc[start:stop],
                       None if self.mag is None else self.mag[start:stop], self.frame, self.mag_unit,
                       None if self.mask is None else self.mask[start:stop],
                       None if self.mag_mask is None else self.mag_mask[start:stop])


@dataclass(eq=False)
class OrientationTrack:
    """Orientations over time.

    ``quat_wxyz`` (N, 4), unit, maps body to ``frame`` (the navigation frame's name).
    ``cov`` (N, 3, 3) rotation-error covariance (right perturbation, rad²) or ``None``.
    ``valid`` (N,) bool: samples to score (``False`` where e.g. motion capture lost tracking; the
    quaternion there is still finite, normally the last good one, and must not be used).
    ``extras`` holds named per-sample arrays (first dimension N), e.g. ``gyro_bias`` (N, 3) rad/s.
    ``backend``: the implementation that computed it, as its method says (e.g. ``"compiled C"`` or
    ``"numpy reference"`` for the thesis filters, ``"GTSAM"``; ``""`` when the method does not say).
    """

    t: np.ndarray
    quat_wxyz: np.ndarray
    cov: np.ndarray | None = None
    frame: str = "nav"
    valid: np.ndarray | None = None
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    name: str = ""
    backend: str = ""
    # what the estimate at time t was computed from (None: not declared): ``lookahead_s`` — the
    # samples up to t + this (0: causal; a fixed lag; inf: the whole recording, offline);
    # ``causal``: lookahead_s == 0; ``preparation_s`` — an online method's preparation (its
    # initial rest: bias, noise, field reference) was decided on the first this many seconds, so
    # its estimates before then read up to there (after it, only the look-ahead)
    causal: bool | None = None
    lookahead_s: float | None = None
    preparation_s: float | None = None

    def __post_init__(self) -> None:
        self.t = validate_time(f"{self._label}.t", self.t)
        n = self.t.shape[0]
        q = validate_array(f"{self._label}.quat_wxyz", self.quat_wxyz, (4,), n)
        norm = np.sqrt(np.einsum("ij,ij->i", q, q))  # np.linalg.norm(axis=1), 3x faster
        bad = np.abs(norm - 1.0) > _QUAT_NORM_TOL
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"{self._label}.quat_wxyz: not a unit quaternion at index {i} "
                             f"(norm {norm[i]:.6g}); normalise it or mark it invalid")
        # normalised where the norm is off 1 by more than round-off: dividing by a norm computed as
        # 1 ± 1 ulp moves a unit quaternion by an ulp (normalisation is not idempotent in floating
        # point), so a subset or a copy of a track would not hold its numbers (a cut stream's running
        # clock offset then differed from the uncut one's by 2.8e-15 s)
        off = np.abs(norm - 1.0) > _QUAT_ROUNDOFF
        self.quat_wxyz = np.where(off[:, None], q / norm[:, None], q) if off.any() else np.array(q, float)
        if self.cov is not None:
            c = validate_array(f"{self._label}.cov", self.cov, (3, 3), n)
            # |C − Cᵀ| is largest at one of the three off-diagonal pairs; the scale (the largest
            # |entry|) is needed only where they differ at all (numpy's max over two small trailing
            # axes costs ~30x these: it dominated the thesis filters' adapters, issue 32)
            asym = np.maximum(np.maximum(np.abs(c[:, 0, 1] - c[:, 1, 0]), np.abs(c[:, 0, 2] - c[:, 2, 0])),
                              np.abs(c[:, 1, 2] - c[:, 2, 1]))
            badsym = asym > 0
            if badsym.any():
                rows = np.flatnonzero(badsym)
                scale = np.maximum(np.abs(c[rows].reshape(len(rows), 9)).max(axis=1), 1e-300)
                badsym[rows] = asym[rows] > 1e-6 * scale
            if badsym.any():
                i = int(np.flatnonzero(badsym)[0])
                raise ValueError(f"{self._label}.cov: not symmetric at index {i}")
            diag = np.diagonal(c, axis1=1, axis2=2)
            if (diag < 0).any():
                i = _first_bad_row(diag < 0)
                raise ValueError(f"{self._label}.cov: negative variance at index {i}: {diag[i].tolist()}")
            self.cov = c
        if self.valid is None:
            self.valid = np.ones(n, dtype=bool)
        else:
            v = np.asarray(self.valid)
            if v.shape != (n,):
                raise ValueError(f"{self._label}.valid: expected shape ({n},), got {v.shape}")
            self.valid = v.astype(bool)
        for key, arr in list(self.extras.items()):
            a = np.asarray(arr)
            if a.shape[:1] != (n,):
                raise ValueError(f"{self._label}.extras[{key!r}]: expected first dimension {n}, "
                                 f"got shape {a.shape}")
            self.extras[key] = a

    @property
    def _label(self) -> str:
        return self.name or "track"

    def __len__(self) -> int:
        return self.t.shape[0]

    def subset(self, mask_or_index: np.ndarray) -> OrientationTrack:
        idx = np.asarray(mask_or_index)
        return OrientationTrack(
            self.t[idx], self.quat_wxyz[idx], None if self.cov is None else self.cov[idx],
            self.frame, self.valid[idx], {k: v[idx] for k, v in self.extras.items()}, self.name, self.backend,
            self.causal, self.lookahead_s, self.preparation_s)


@dataclass(eq=False)
class CameraStream:
    """A monocular image stream with its calibration.

    ``t`` (M,) s strictly increasing; ``frame(i)`` returns image ``i`` as a uint8 (H, W) grey array
    (images are produced lazily: rendered or read from disk on demand). ``K`` (3, 3) pinhole
    intrinsics in pixels; ``dist`` radial-tangential coefficients ``(k1, k2, p1, p2)`` (OpenCV order)
    or zeros. ``q_imu_cam_wxyz`` maps camera vectors into the IMU body frame and ``p_imu_cam`` is the
    camera centre in the IMU frame (m), when known. The camera frame is OpenCV's: x right, y down,
    z forward (optical axis).
    """

    t: np.ndarray
    frame: Any  # Callable[[int], np.ndarray]
    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(4))
    q_imu_cam_wxyz: np.ndarray | None = None
    p_imu_cam: np.ndarray | None = None
    name: str = "cam0"

    def __post_init__(self) -> None:
        self.t = validate_time(f"{self.name}.t", self.t)
        self.K = validate_array(f"{self.name}.K", self.K, (3,))
        if self.K.shape != (3, 3):
            raise ValueError(f"{self.name}.K: expected shape (3, 3), got {self.K.shape}")
        self.dist = np.asarray(self.dist, dtype=float).ravel()
        if not callable(self.frame):
            raise ValueError(f"{self.name}.frame: expected a callable index -> image")

    def __len__(self) -> int:
        return self.t.shape[0]


@dataclass(eq=False)
class Sequence:
    """One recording: IMU, optional SLAM orientation stream, optional truth, and metadata.

    ``imu`` may be ``None`` for a camera-only recording (then ``camera`` is required); methods
    that need an IMU refuse such a sequence (:func:`fgfusion.estimators.run`).

    ``slam`` is in the SLAM's own world frame (``slam.frame``); its quaternion maps the *camera*
    frame to that world frame. ``truth`` maps the IMU body frame to ``nav_frame``.
    ``camera`` is an optional image stream (rendered or real) for the SLAM front-end.
    ``meta`` holds sensor, rate, units, licence, groups, and for simulations the true values of
    hidden parameters (``meta["sim"]``: biases, alignment rotations, …).
    """

    imu: ImuData | None
    name: str = "sequence"
    nav_frame: str = "NED"
    slam: OrientationTrack | None = None
    truth: OrientationTrack | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    camera: CameraStream | None = None

    def __post_init__(self) -> None:
        if self.imu is None:
            if not isinstance(self.camera, CameraStream):
                raise ValueError(f"{self.name}: imu is None and there is no camera stream; a sequence "
                                 "needs an IMU, a camera, or both")
        elif not isinstance(self.imu, ImuData):
            raise ValueError(f"{self.name}: imu must be an ImuData, got {type(self.imu).__name__}")
        for label in ("slam", "truth"):
            tr = getattr(self, label)
            if tr is not None and not isinstance(tr, OrientationTrack):
                raise ValueError(f"{self.name}: {label} must be an OrientationTrack, "
                                 f"got {type(tr).__name__}")
        if self.truth is not None and not (self.truth.name == "truth" or self.truth.name.endswith(":truth")):
            # the ground truth is named as such (metrics.score refuses it as the estimate)
            self.truth.name = f"{self.truth.name}:truth" if self.truth.name else "truth"
        if self.truth is not None and self.truth.frame != self.nav_frame:
            raise ValueError(f"{self.name}: truth is in frame {self.truth.frame!r} but the sequence's "
                             f"navigation frame is {self.nav_frame!r}")

    @property
    def has_mag(self) -> bool:
        return self.imu is not None and self.imu.mag is not None

    @property
    def duration_s(self) -> float:
        t = self.imu.t if self.imu is not None else self.camera.t
        return float(t[-1] - t[0])
