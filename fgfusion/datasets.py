"""Dataset specs ``KIND:PATH[:key=value,...]`` -> list of :class:`~fgfusion.types.Sequence`.

``sim:thesis``, ``sim:thesis:seed=3``, ``sim:thesis:seeds=0-4``, ``broad:../shared/data/broad``,
``euroc:PATH``, ``repoimu:FILE``, ``slamfile:SLAM.txt:truth=GT.txt``, ``inemo:LOG``,
``csv:FILE[:columns=...,time=ms,gyr=deg/s,...]``, ``rosbag:BAG[:imu=TOPIC,truth=TOPIC,...]``.
Each kind's loader is ``load(path, **options) -> list[Sequence]``. Every kind also takes
``mag_calib=FILE``: the magnetometer calibration written by ``fgfusion calibrate --mag``, applied
to the loaded sequences (:mod:`fgfusion.magnetometer.model`: the model and its file, not the
calibrators), so every method sees the calibrated field.
"""

from __future__ import annotations

from .registry import Entry, check_keywords, parse_options
from .types import Sequence

_K = [
    Entry("sim", "fgfusion.sim:load", "simulated scenarios with ground truth (sim:thesis, ...)"),
    Entry("broad", "fgfusion.io.broad:load", "BROAD trials (HDF5 or MAT): one file or a folder"),
    Entry("euroc", "fgfusion.io.euroc:load", "EuRoC MAV / ASL folder layout (no magnetometer; cam0-only folders too)"),
    Entry("repoimu", "fgfusion.io.repoimu:load", "RepoIMU pendulum / TStick trial"),
    Entry("slamfile", "fgfusion.io.slamfile:load",
          "a SLAM trajectory file + its ground truth, with an IMU synthesised from the truth"),
    Entry("inemo", "fgfusion.io.inemo_log:load", "a log written by `fgfusion record`"),
    Entry("csv", "fgfusion.io.csvfile:load",
          "an IMU CSV file: header recognised or columns=T+GX+GY+GZ+AX+AY+AZ[+MX+MY+MZ]; units options"),
    Entry("rosbag", "fgfusion.io.rosbag:load",
          "a ROS 1 .bag or ROS 2 bag (sqlite3/mcap): Imu, MagneticField, poses, images", extra="rosbag"),
]

KINDS: dict[str, Entry] = {e.name: e for e in _K}

DEFAULT_SPEC = "sim:thesis"


def parse_spec(spec: str) -> tuple[str, str, dict]:
    """Split ``KIND:PATH[:key=value,...]``; the options part is recognised by its ``=``."""
    kind, sep, rest = spec.partition(":")
    if not sep:
        raise ValueError(f"dataset spec {spec!r}: expected KIND:PATH[:key=value,...] "
                         f"with KIND one of {', '.join(KINDS)}")
    if kind not in KINDS:
        raise ValueError(f"dataset spec {spec!r}: unknown kind {kind!r}; known: {', '.join(KINDS)}")
    path, opts = rest, {}
    head, sep2, tail = rest.rpartition(":")
    if sep2 and "=" in tail and "=" not in head.rpartition(":")[2]:
        path, opts = head, parse_options(tail)
    elif sep2 and "=" in tail:
        # options may follow several ':' (e.g. Windows paths are not supported in specs)
        first = rest.find(":")
        path, opts = rest[:first], parse_options(rest[first + 1:].replace(":", ","))
    if not path:
        raise ValueError(f"dataset spec {spec!r}: empty path")
    return kind, path, opts


def load(spec: str, **extra_options) -> list[Sequence]:
    """Load every sequence a spec names."""
    kind, path, opts = parse_spec(spec)
    opts.update(extra_options)
    mag_calib = opts.pop("mag_calib", None)
    loader = KINDS[kind].load()
    check_keywords(loader, opts, f"dataset kind {kind}", "option")
    seqs = loader(path, **opts)
    if isinstance(seqs, Sequence):
        seqs = [seqs]
    if mag_calib:
        from .magnetometer import model as mag_model
        cal = mag_model.load(str(mag_calib))
        for s in seqs:
            if not s.has_mag:
                raise ValueError(f"mag_calib: {s.name} has no magnetometer to calibrate")
        seqs = [mag_model.apply_to_sequence(s, cal, file=str(mag_calib)) for s in seqs]
    return list(seqs)


def with_option(spec: str, key: str, value) -> str:
    """``spec`` with ``key=value`` added to its options (``KIND:PATH:key=value``)."""
    kind, path, opts = parse_spec(spec)
    opts[key] = value
    return f"{kind}:{path}:" + ",".join(f"{k}={v}" for k, v in opts.items())
