"""Helpers shared by the rerun bridge and the figures (no rerun, no matplotlib here)."""

from __future__ import annotations

import importlib.util
import logging
import os
import shutil
import subprocess
import sys
from collections.abc import Mapping

import numpy as np

from .. import metrics
from .. import rotations as rot
from ..types import OrientationTrack, Sequence

log = logging.getLogger(__name__)


def cov_trace(track: OrientationTrack) -> np.ndarray | None:
    """Trace of the 4×4 quaternion covariance per sample (the thesis's metric, rad²): the exact
    ``extras["quat_cov_trace"]`` when the method gives it, else ``trace(Σ)/4``."""
    if "quat_cov_trace" in track.extras:
        return np.asarray(track.extras["quat_cov_trace"], dtype=float)
    if track.cov is not None:
        return metrics.quat_trace_from_rotcov(track.cov)
    return None


def valid_only(tracks: Mapping[str, OrientationTrack]) -> dict[str, OrientationTrack]:
    """Each track restricted to its valid samples; tracks with none are left out (logged)."""
    out = {}
    for name, tr in tracks.items():
        if tr.valid.all():
            out[name] = tr
        elif tr.valid.any():
            out[name] = tr.subset(tr.valid)
        else:
            log.warning("%s: no valid sample; not shown", name)
    return out


def truth_at(truth: OrientationTrack, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Truth slerped at times ``t`` and where that is meaningful (inside its span, both
    neighbouring truth samples valid, or an exact valid stamp)."""
    q, _, inside = metrics.resample(truth, t)
    n = len(truth)
    i0 = np.clip(np.searchsorted(truth.t, t, side="right") - 1, 0, n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    exact = truth.t[i0] == t
    ok = inside & truth.valid[i0] & (exact | truth.valid[i1])
    return q, ok


def aligned_slam(sequence: Sequence) -> np.ndarray | None:
    """The SLAM stream mapped to the IMU body in nav with the simulator's TRUE alignment
    (``q_nb = q_nav_slam ⊗ q_slam_cam ⊗ q_imu_cam⁻¹``), for display only; None when unknown."""
    sim = sequence.meta.get("sim") if isinstance(sequence.meta, dict) else None
    if sequence.slam is None or not isinstance(sim, Mapping):
        return None
    if "q_nav_slam_wxyz" not in sim or "q_imu_cam_wxyz" not in sim:
        return None
    a = np.asarray(sim["q_nav_slam_wxyz"], dtype=float)
    c = np.asarray(sim["q_imu_cam_wxyz"], dtype=float)
    return rot.normalize(rot.mul(rot.mul(a[None], sequence.slam.quat_wxyz), rot.conj(c)[None]))


def true_bias_deg_s(sequence: Sequence) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, (n, 3) deg/s): the simulator's true gyro bias series, or its constant value at the
    first and last IMU stamps; None when not a simulation."""
    sim = sequence.meta.get("sim") if isinstance(sequence.meta, dict) else None
    if not isinstance(sim, Mapping):
        return None
    series = sim.get("gyro_bias_series_rad_s")
    if series is not None and np.shape(series) == (len(sequence.imu), 3):
        return sequence.imu.t, np.degrees(np.asarray(series, dtype=float))
    if "gyro_bias_rad_s" in sim:
        b = np.degrees(np.asarray(sim["gyro_bias_rad_s"], dtype=float).reshape(3))
        return sequence.imu.t[[0, -1]], np.vstack([b, b])
    return None


def has_display() -> bool:
    """Whether a native viewer window can open here (macOS/Windows, or X11/Wayland set)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


# rerun's viewer sends anonymous usage data unless told not to (`rerun analytics disable`, stored in
# the user's rerun config); it stays off on CI (re_analytics checks the CI variable, overridden by
# FORCE_RERUN_ANALYTICS). The viewers fgfusion starts get CI=1 unless the user opts in to rerun's
# analytics by setting FGFUSION_RERUN_ANALYTICS=1. rerun's SDK (writing .rrd files) sends nothing.
ANALYTICS_OPT_IN = "FGFUSION_RERUN_ANALYTICS"


def viewer_command() -> list[str] | None:
    """How to start the rerun viewer here (its ``rerun`` executable, or rerun-sdk's CLI module), or
    None when it is not installed."""
    exe = shutil.which("rerun")
    if exe:
        return [exe]
    if importlib.util.find_spec("rerun_cli") is not None:
        return [sys.executable, "-m", "rerun_cli"]
    return None


def start_viewer(args: list[str]):
    """Start a rerun viewer process with ``args``: detached, in the viewer environment
    (:func:`viewer_env`), listening for SDK connections on this machine only (``--bind 127.0.0.1``,
    the one place fgfusion starts a viewer). ValueError when the viewer is not installed."""
    cmd = viewer_command()
    if cmd is None:
        raise ValueError("the rerun viewer is not installed (pip install 'fgfusion[viz]')")
    return subprocess.Popen(cmd + ["--bind", "127.0.0.1", *args], stdin=subprocess.DEVNULL,
                            start_new_session=True, env=viewer_env())


def analytics_opted_in(environ: Mapping[str, str] | None = None) -> bool:
    env = os.environ if environ is None else environ
    return env.get(ANALYTICS_OPT_IN, "").strip().lower() in ("1", "true", "yes", "on")


def viewer_env(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment for a rerun viewer process fgfusion starts: its analytics off unless opted in."""
    env = dict(os.environ if environ is None else environ)
    if not analytics_opted_in(env):
        env["CI"] = "1"
        env.pop("FORCE_RERUN_ANALYTICS", None)
    return env
