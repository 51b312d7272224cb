"""The per-sequence facts every estimator starts from, resolved in one place.

A bench row compares estimators on one sequence; the comparison is fair only if they all start
from the same facts. Each is resolved here, with the same precedence for every method:

* the initial rest window (s): the method's ``rest_s`` option, else ``meta["rest_s"]`` (the
  loader's), else detected from the IMU (:func:`fgfusion.rest.detect_rest`); for an online method
  (:func:`rest_preparation`) the part of it known as it comes: it ends where the sensor is first
  seen to leave it (gyro, accelerometer or magnetometer), and the time that is decided is the
  method's preparation time (``OrientationTrack.preparation_s``);
* the magnetic declination (east positive): the method's option, else ``meta["mag_declination_deg"]``,
  else a simulation scenario's ``field_declination_deg``, else 0 (e.g. BROAD's ENU is magnetic);
* the accelerometer offset (the thesis's T2.5): ``"level"`` (the rest mean minus level gravity is
  an offset) only when the rest is known to be level (``meta["rest_level"]``), else ``"none"`` — at
  an unknown tilt an offset cannot be told from a tilt;
* the rest calibration of the inputs (:func:`rest_calibration_mode`): ``"rest"`` — the gyro bias
  (and, at a level rest, the accelerometer offset) measured over the initial rest is subtracted
  before a method sees the samples — where the recording's protocol characterises the sensor at
  rest (``meta["rest_calibration"]``: the thesis's protocol, ``sim:thesis``, iNEMO recordings),
  else ``"raw"`` (e.g. BROAD, whose protocol runs the filters on the raw samples);
* the gyro's interval convention (:func:`gyro_interval`): which interval a gyro sample's rate
  covers — the simulator's [t_k, t_k+1), a recording's (t_k−1, t_k] (the graph's profiles agree) —
  and the samples as each integrator must get them (:func:`gyro_rates`: every method that
  integrates the gyro takes them from there);
* the gravity constant :data:`G` (standard gravity, m/s²), the one every part uses.

Used by ``ahrs-ekf`` (and the fusion models through it), the peers and the smoother's parameters
(:mod:`fgfusion.graph.params`).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import numpy as np

from kalman_baseline.sensors import G  # 9.80665 m/s², standard gravity (the thesis's constant too)

from .rest import causal_rest, detect_rest, rest_mask
from .types import Sequence

log = logging.getLogger(__name__)

__all__ = ["G", "SequenceSetup", "acc_offset_mode", "rest_calibration_mode", "declination_deg", "declination_rad",
           "gyro_interval", "gyro_rates", "resolve", "rest_preparation", "rest_window_s"]

ACC_OFFSET_MODES = ("auto", "level", "none")


def rest_window_s(sequence: Sequence, rest_s: float | None = None) -> float:
    """The initial rest (s): ``rest_s``, else ``meta["rest_s"]``, else detected (logged)."""
    if rest_s is not None:
        return float(rest_s)
    if sequence.meta.get("rest_s") is not None:
        return float(sequence.meta["rest_s"])
    rest = detect_rest(sequence.imu)
    log.info("%s: no rest window in meta; detected an initial rest of %.2f s", sequence.name, rest)
    return rest


MIN_REST_S = 2.0  # a shorter initial rest is not characterised (too few samples for a bias)
MIN_REST_SAMPLES = 10
SHORT_REST = "raw: rest too short"  # the protocol calibrates at the rest, but this one is too short


def measured_rest(sequence: Sequence, causal: bool = False) -> tuple[float, np.ndarray]:
    """The initial rest and its measured samples (``ImuData.mask`` True): the protocol's
    (:func:`rest_window_s`), or for an online method (``causal``) the part of it known as it comes
    (:func:`rest_preparation`: it ends where the sensor is first seen to leave it)."""
    imu = sequence.imu
    rest = rest_preparation(sequence)[0] if causal else rest_window_s(sequence)
    measured = np.ones(len(imu), bool) if imu.mask is None else imu.mask
    return rest, measured & rest_mask(imu.t, rest)


def rest_inputs(sequence: Sequence, rest_calibration: str | None = "auto", causal: bool = False) -> str:
    """What a method taking the protocol's rest calibration runs on (the bench row's ``inputs``):
    ``"rest"`` (the rest's gyro bias and acc offset subtracted), ``"raw"`` (:func:`rest_calibration_mode`
    says raw), or :data:`SHORT_REST` (it says rest, but the rest is shorter than :data:`MIN_REST_S`
    or holds fewer than :data:`MIN_REST_SAMPLES` measured samples: the method runs raw).
    ``causal``: the rest an online method knows (:func:`measured_rest`)."""
    if rest_calibration_mode(sequence, rest_calibration) == "raw":
        return "raw"
    rest, in_rest = measured_rest(sequence, causal)
    return "rest" if rest >= MIN_REST_S and in_rest.sum() >= MIN_REST_SAMPLES else SHORT_REST


def rest_preparation(sequence: Sequence, rest_s: float | None = None) -> tuple[float, float]:
    """The initial rest for an online (causal) method and when it is known: ``(rest, known_at)``,
    s from the first sample. ``rest_s`` (the method's option) as given, known at its end; else
    :func:`fgfusion.rest.causal_rest` within ``meta["rest_s"]`` (the protocol's rest, which a
    loader may take from an annotation of the whole recording: BROAD 33's 45.6 s hold the magnet
    brought to the board at ~40.5 s) or, without one, from the samples alone."""
    if rest_s is not None:
        return float(rest_s), float(rest_s)
    rest, known = causal_rest(sequence.imu, sequence.meta.get("rest_s"))
    if sequence.meta.get("rest_s") is not None and rest < float(sequence.meta["rest_s"]) - 1e-9:
        log.info("%s: the sensor leaves its rest at %.2f s (seen at %.2f s), before the protocol's %.2f s: "
                 "an online method's rest ends there", sequence.name, rest, known, float(sequence.meta["rest_s"]))
    return rest, known


def declination_deg(sequence: Sequence, declination: float | None = None) -> float:
    """Magnetic declination (°, east positive): ``declination`` (°), else ``meta["mag_declination_deg"]``,
    else the scenario's ``field_declination_deg``, else 0."""
    if declination is not None:
        return float(declination)
    meta = sequence.meta
    if "mag_declination_deg" in meta:
        return float(meta["mag_declination_deg"])
    sc = meta.get("scenario")
    if isinstance(sc, dict) and "field_declination_deg" in sc:
        return float(sc["field_declination_deg"])
    return 0.0


def declination_rad(sequence: Sequence, declination: float | None = None) -> float:
    """:func:`declination_deg` in radians; ``declination`` given in radians."""
    return float(declination) if declination is not None else float(np.radians(declination_deg(sequence)))


def acc_offset_mode(sequence: Sequence, acc_offset: str | None = "auto") -> str:
    """``"level"`` or ``"none"``: as given, or for ``"auto"``/None from ``meta["rest_level"]``."""
    if acc_offset not in (*ACC_OFFSET_MODES, None):
        raise ValueError(f"acc_offset: expected 'auto', 'level' or 'none', got {acc_offset!r}")
    if acc_offset in ("auto", None):
        return "level" if sequence.meta.get("rest_level") else "none"
    return acc_offset


REST_CALIBRATION_MODES = ("auto", "rest", "raw")


def rest_calibration_mode(sequence: Sequence, rest_calibration: str | None = "auto") -> str:
    """``"rest"`` or ``"raw"``: as given, or for ``"auto"``/None the recording protocol's
    (``meta["rest_calibration"]``)."""
    if rest_calibration not in (*REST_CALIBRATION_MODES, None):
        raise ValueError(f"rest_calibration: expected 'auto', 'rest' or 'raw', got {rest_calibration!r}")
    if rest_calibration in ("auto", None):
        return "rest" if sequence.meta.get("rest_calibration") else "raw"
    return rest_calibration


def gyro_interval(sequence: Sequence, interval: str | None = None) -> str:
    """``"forward"`` (sample k is the rate over [t_k, t_k+1): the simulator's) or ``"backward"``
    ((t_k−1, t_k]: recordings, as VQF and BROAD's code integrate them): ``interval``, else
    ``meta["gyro_interval"]``, else by the source (the graph's "sim"/"real" profiles use the same)."""
    interval = interval or sequence.meta.get("gyro_interval")
    if interval is None:
        return "forward" if "sim" in sequence.meta else "backward"
    if interval not in ("forward", "backward"):
        raise ValueError(f"gyro_interval: expected 'forward' or 'backward', got {interval!r}")
    return interval


def gyro_rates(sequence: Sequence, integrator: str, interval: str | None = None) -> np.ndarray:
    """The gyro samples (rad/s, (N, 3)) as an integrator of the ``integrator`` convention must get
    them so that it integrates the sequence's (:func:`gyro_interval`; ``interval`` overrides it) —
    the one place the convention is applied (docs/conventions.md, time):

    * ``"forward"`` integrators step [t_k, t_k+1] with sample k (the thesis's EKF, 3.37; the
      fusion models; the graph's preintegration);
    * ``"backward"`` integrators step (t_k−1, t_k] with sample k: q_k includes ω_k (VQF, Madgwick
      and Mahony as BROAD's code, x-io Fusion, the ``ahrs`` package).

    The same convention: the samples as they are. Backward data to a forward integrator: sample
    k+1 drives step k (the last repeated); forward data to a backward integrator: sample k−1
    drives step k (the first repeated). Fed unshifted, the estimate runs one IMU period late (or
    early), which a clock-offset search against it absorbs: the fuse-* filters met the SLAM's poses
    one period late on recordings."""
    if integrator not in ("forward", "backward"):
        raise ValueError(f"gyro_rates integrator: expected 'forward' or 'backward', got {integrator!r}")
    gyr = sequence.imu.gyr
    data = gyro_interval(sequence, interval)
    if data == integrator or len(gyr) < 2:
        return gyr
    if integrator == "forward":  # backward data: step [t_k, t_k+1] is sample k+1's interval
        return np.vstack([gyr[1:], gyr[-1:]])
    return np.vstack([gyr[:1], gyr[:-1]])  # forward data, backward integrator


@dataclass(frozen=True)
class SequenceSetup:
    """The resolved facts of one sequence (see the module doc)."""

    rest_s: float
    declination_deg: float
    acc_offset: str          # "level" | "none"
    gravity_m_s2: float = G
    rest_calibration: str = "raw"  # "rest" | "raw": the inputs the peers get

    @property
    def declination_rad(self) -> float:
        return float(np.radians(self.declination_deg))

    def as_dict(self) -> dict:
        return asdict(self)


def resolve(sequence: Sequence, *, rest_s: float | None = None, declination: float | None = None,
            acc_offset: str | None = "auto") -> SequenceSetup:
    """Every fact at once (``declination`` in degrees), e.g. for a bench row's record."""
    return SequenceSetup(rest_window_s(sequence, rest_s), declination_deg(sequence, declination),
                         acc_offset_mode(sequence, acc_offset), rest_calibration=rest_calibration_mode(sequence))
