"""The one registry of estimators: name -> ``run(sequence, **params) -> OrientationTrack``.

Every method returns an :class:`~fgfusion.types.OrientationTrack` in the sequence's navigation
frame (``sequence.nav_frame``), body = the IMU body frame, normally at the IMU time stamps.
Methods take keyword parameters; a method spec on the command line is ``NAME[:key=value,...]``.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import math

import numpy as np

from .fingerprints import ContentCache
from .registry import Entry, check_keywords, check_types, parse_options
from .types import ImuData, OrientationTrack, Sequence

log = logging.getLogger(__name__)

# one-time setup, run and timed apart from the estimate by the bench: loading the thesis filters'
# compiled kernels (building them first when a source tree was not installed), numba compilation
_KERNELS = "kalman_baseline.kernels:library"
_BROAD_FILTERS = "fgfusion.methods.peers:warm_up_broad_filters"

_FG_FULL = "fgfusion.graph.methods:result"  # the smoother's SmootherResult
# an offline method's estimate at t reads the whole recording; a SLAM stream aligned to the
# navigation frame by a fit over the recording (slam, the fusion models, monoslam) counts so too
_WHOLE = math.inf

# the thesis's fusion models (ch. 4; kalman_baseline.fusion), one bench method each
_FUSION_MODELS = [
    ("augmented", "augmented observation vector (4.3-4.4)"),
    ("mmse", "MMSE measurement fusion (4.5-4.6)"),
    ("t2t", "track-to-track fusion, rho-approximated cross-covariance (4.7-4.8, 4.10)"),
    ("t2t-exact", "track-to-track fusion, recursive cross-covariance (4.7-4.9)"),
    ("convex", "basic convex combination (4.11-4.12)"),
    ("mtf", "modified track-to-track fusion (4.1.2.2)"),
]

_M = [
    # the thesis baseline (kalman_baseline, ch. 3-5)
    Entry("ahrs-ekf", "fgfusion.methods.baseline:run_ahrs_ekf",
          "the thesis's 7-state quaternion AHRS EKF (3.36-3.42): gyro + inclinometer + compass",
          setup=_KERNELS, lookahead_s=0.0),
    Entry("ahrs-ekf-robust", "fgfusion.methods.baseline:run_ahrs_ekf_robust",
          "ahrs-ekf with settings for real motion (gyro-noise Q, R of degrees, NIS and acc/mag gates)",
          setup=_KERNELS, lookahead_s=0.0),
    Entry("slam", "fgfusion.methods.fusion:run_slam",
          "the SLAM orientation stream alone, aligned to the navigation frame", setup=_KERNELS, lookahead_s=_WHOLE),
    *(Entry(f"fuse-{model}", f"fgfusion.methods.fusion:run_fuse_{model.replace('-', '_')}", f"AHRS + SLAM, {how}",
            setup=_KERNELS, lookahead_s=_WHOLE) for model, how in _FUSION_MODELS),
    Entry("monoslam", "fgfusion.methods.monoslam:run_monoslam",
          "the thesis's monocular EKF SLAM (inverse depth) on the sequence's images", extra="camera", lookahead_s=_WHOLE),
    # the factor-graph smoother (GTSAM)
    Entry("fg-batch", "fgfusion.graph.methods:run_batch",
          "factor graph, Levenberg-Marquardt over the whole sequence (non-causal)", full=_FG_FULL, lookahead_s=_WHOLE),
    Entry("fg-isam2", "fgfusion.graph.methods:run_isam2",
          "factor graph, iSAM2 updated per keyframe; each state as first solved (causal)", full=_FG_FULL, lookahead_s=0.0),
    Entry("fg-fixed-lag", "fgfusion.graph.methods:run_fixed_lag",
          "factor graph, incremental fixed-lag smoother; each state once the lag has passed", full=_FG_FULL),
    # peers, as comparators
    Entry("vqf", "fgfusion.methods.peers:run_vqf", "VQF (Laidig & Seel 2023), causal", extra="peers", lookahead_s=0.0),
    Entry("vqf-offline", "fgfusion.methods.peers:run_vqf_offline", "VQF offline (non-causal)", extra="peers", lookahead_s=_WHOLE),
    Entry("madgwick", "fgfusion.methods.peers:run_madgwick",
          "Madgwick (2011) as BROAD's example code does it (own implementation)",
          setup=_BROAD_FILTERS, lookahead_s=0.0),
    Entry("madgwick-ahrs", "fgfusion.methods.peers:run_madgwick_ahrs", "Madgwick of the ahrs package",
          extra="peers", lookahead_s=0.0),
    Entry("mahony", "fgfusion.methods.peers:run_mahony",
          "Mahony (2008) as BROAD's example code does it (own implementation)", setup=_BROAD_FILTERS, lookahead_s=0.0),
    Entry("mahony-ahrs", "fgfusion.methods.peers:run_mahony_ahrs", "Mahony of the ahrs package",
          extra="peers", lookahead_s=0.0),
    Entry("fusion", "fgfusion.methods.peers:run_imufusion", "x-io Fusion (imufusion)", extra="peers", lookahead_s=0.0),
]

METHODS: dict[str, Entry] = {e.name: e for e in _M}

# methods that run on a camera-only sequence (``sequence.imu is None``); the others need an IMU
CAMERA_ONLY = {"monoslam"}

PRESETS: dict[str, list[str]] = {
    "thesis": ["slam", "ahrs-ekf", "fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact",
               "fuse-convex", "fuse-mtf"],
    # the main job: the thesis's filters next to the smoothers they are measured against
    "default": ["slam", "ahrs-ekf", "fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact",
                "fuse-convex", "fuse-mtf", "fg-batch", "fg-isam2", "fg-fixed-lag"],
    "smoothers": ["fg-batch", "fg-isam2", "fg-fixed-lag"],
    "peers": ["vqf", "vqf-offline", "madgwick", "mahony", "fusion"],
}


def register(entry: Entry) -> None:
    """Add a method (for plug-ins and tests)."""
    METHODS[entry.name] = entry


def parse_method_list(text: str) -> list[tuple[str, dict]]:
    """``"thesis,fuse-t2t:rho=0.3"`` -> [(name, params), ...] with presets expanded.

    Options after a method name are separated by ':' (``NAME:key=value,key=value`` works only
    for the last method of a list, so prefer one option per ``--method`` on the command line,
    or the ``;`` separator between methods: ``"fuse-t2t:rho=0.3;fg-batch"``)."""
    items = [s for s in (text.split(";") if ";" in text else _split_top(text)) if s]
    out: list[tuple[str, dict]] = []
    for item in items:
        name, _, opts = item.partition(":")
        name = name.strip()
        if name in PRESETS and not opts:
            out.extend((m, {}) for m in PRESETS[name])
            continue
        if name not in METHODS:
            raise ValueError(f"unknown method {name!r}; known: {', '.join(sorted(METHODS))}; "
                             f"presets: {', '.join(sorted(PRESETS))}")
        out.append((name, parse_options(opts)))
    return out


def _split_top(text: str) -> list[str]:
    # "a,b:x=1,y=2,c" -> a method list where options run until the next known method name
    parts = text.split(",")
    out: list[str] = []
    for p in parts:
        head = p.partition(":")[0].strip()
        if out and ":" in out[-1] and "=" in p and head not in METHODS and head not in PRESETS:
            out[-1] += "," + p
        else:
            out.append(p)
    return out


# Masked IMU samples (ImuData.mask False: filled in by the loader, fgfusion.io.repair). The loader
# interpolates the gyro across them, so every method integrates through; these methods skip an
# accelerometer/magnetometer update on a zero vector (VQF: vqf.cpp updateAcc/updateMag "ignore
# [0 0 0] samples", and offline VQF runs the same update; the ahrs package's Madgwick/Mahony and our
# madgwick: their `a_norm > 0` / zero-mag checks; x-io Fusion: its zero-vector check; ahrs-ekf-robust:
# its |acc| and |mag| gates), so they get zeros there: no acc/mag update at a masked sample. The others
# (the thesis EKF and the fusion models built on it, the factor graph) have no per-sample switch
# reachable from here and use the loader's interpolated acc/mag (logged; bridging inside those
# filters is left to their owners).
SKIPS_ZERO_AIDING = frozenset({"vqf", "vqf-offline", "madgwick", "madgwick-ahrs", "mahony", "fusion",
                               "ahrs-ekf-robust"})
# methods that read ``ImuData.mag_mask`` themselves (the factor graph: its magnetometer factors
# average the measured samples only, fgfusion.graph.problem)
READS_MAG_MASK = frozenset({"fg-batch", "fg-isam2", "fg-fixed-lag"})


def bridge_masked(name: str, sequence: Sequence) -> Sequence:
    """The sequence a method sees when its IMU has masked samples (see ``SKIPS_ZERO_AIDING``):
    no acc/mag update where the inertial sample was filled in (``ImuData.mask``), no magnetometer
    update where only the magnetometer was not measured (``ImuData.mag_mask``)."""
    imu = sequence.imu
    mask = None if imu is None else imu.mask
    mag_mask = None if imu is None else imu.mag_mask
    if mask is None and mag_mask is None:
        return sequence
    bad = np.zeros(len(imu), bool) if mask is None else ~mask
    mag_bad = bad if mag_mask is None else bad | ~mag_mask
    idx, midx = np.flatnonzero(bad), np.flatnonzero(mag_bad & ~bad)
    if name not in SKIPS_ZERO_AIDING:
        if idx.size:
            log.warning("%s on %s: %d masked IMU sample(s) (first %s): gyro interpolated by the loader; this "
                        "method uses the interpolated acc/mag there too", name, sequence.name, idx.size,
                        idx[:5].tolist())
        if midx.size and name not in READS_MAG_MASK:
            log.warning("%s on %s: the magnetometer was not measured at %d of %d samples (a slower "
                        "magnetometer or dropouts); this method uses the loader's resampled values there",
                        name, sequence.name, midx.size, len(imu))
        return sequence
    log.info("%s on %s: %d masked IMU sample(s) (first %s): gyro interpolated, no acc/mag update there; "
             "%d more without a magnetometer update", name, sequence.name, idx.size, idx[:5].tolist(), midx.size)
    acc = imu.acc.copy()
    acc[bad] = 0.0
    mag = None
    if imu.mag is not None:
        mag = imu.mag.copy()
        mag[mag_bad] = 0.0
    bridged = ImuData(imu.t, imu.gyr, acc, mag, imu.frame, imu.mag_unit, imu.mask, imu.mag_mask)
    return dataclasses.replace(sequence, imu=bridged)


def run(name: str, sequence: Sequence, *, full: bool = False, cache: ContentCache | None = None, **params):
    """Run method ``name`` on ``sequence`` and return its :class:`OrientationTrack`; unknown
    parameters, or values of the wrong kind, raise ``ValueError``. Masked IMU samples are bridged
    (:func:`bridge_masked`) and marked in ``track.extras["imu_masked"]``.

    ``cache``: the caller's :class:`~fgfusion.fingerprints.ContentCache` (the bench's one per run,
    a parallel worker's one per process), handed to the methods that share work through one (a
    ``cache`` parameter: the SLAM preparation of ``slam`` and ``fuse-*``); the others ignore it.
    None: nothing is shared.

    ``full=True`` returns the method's whole result instead, an object whose ``track`` is that
    track — for the smoothers (``fg-*``) the :class:`fgfusion.graph.SmootherResult` with the
    alignment, bias and inclination estimates; other methods refuse it."""
    if not isinstance(name, str):
        swapped = " (arguments swapped? the method name comes first)" if isinstance(name, Sequence) else ""
        raise TypeError(f"estimators.run(name, sequence): name must be a method name (str), "
                        f"got {type(name).__name__}{swapped}")
    if not isinstance(sequence, Sequence):
        raise TypeError(f"estimators.run({name!r}, sequence): sequence must be a fgfusion.types.Sequence, "
                        f"got {type(sequence).__name__}")
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(sorted(METHODS))}")
    if sequence.imu is None and name not in CAMERA_ONLY:
        raise ValueError(f"method {name} needs an IMU; {sequence.name} is a camera-only recording "
                         f"(methods for it: {', '.join(sorted(CAMERA_ONLY))})")
    if cache is not None and not isinstance(cache, ContentCache):
        raise TypeError(f"estimators.run({name!r}): cache must be a fgfusion.fingerprints.ContentCache or None, "
                        f"got {type(cache).__name__}")
    entry = METHODS[name]
    func = entry.load()
    check_keywords(func, params, f"method {name}")
    check_types(func, params, f"method {name}")
    if cache is not None and "cache" in inspect.signature(func).parameters:
        params = dict(params, cache=cache)
    if full and entry.full is None:
        have = ", ".join(n for n, e in METHODS.items() if e.full) or "none"
        raise ValueError(f"method {name}: no full result (full=True is for: {have})")
    seen = bridge_masked(name, sequence)
    out = entry.load_full()(seen, name, **params) if full else func(seen, **params)
    track = _check_track(name, getattr(out, "track", None) if full else out, sequence)
    if track.lookahead_s is None:
        track.lookahead_s = entry.lookahead_s
    if track.causal is None and track.lookahead_s is not None:
        track.causal = track.lookahead_s == 0.0
    if (sequence.imu is not None and sequence.imu.mask is not None and len(track) == len(sequence.imu)
            and "imu_masked" not in track.extras):
        track.extras["imu_masked"] = ~sequence.imu.mask
    return out


def _check_track(name: str, track, sequence: Sequence) -> OrientationTrack:
    if not isinstance(track, OrientationTrack):
        raise TypeError(f"method {name} returned {type(track).__name__}, not an OrientationTrack")
    if track.frame != sequence.nav_frame:
        raise ValueError(f"method {name} returned a track in frame {track.frame!r}; the sequence's "
                         f"navigation frame is {sequence.nav_frame!r}")
    track.name = track.name or name
    return track
