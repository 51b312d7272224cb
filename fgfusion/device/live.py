"""Live estimation while recording: a small online-estimator interface and its adapters.

An :class:`OnlineEstimator` receives samples one by one (:meth:`push`) and returns the estimates
that became available (possibly none, possibly several: a filter answers every sample at once, a
smoother answers later, a windowed method in bursts); :meth:`finish` returns what is still held.

* ``ahrs-ekf`` (:class:`LiveAhrsEkf`): the thesis's EKF (:mod:`kalman_baseline.ahrs_ekf`) step by
  step, set up exactly as the batch method ``ahrs-ekf`` (:mod:`fgfusion.methods.baseline`) does:
  characterised from the first ``rest_s`` seconds (hold the board still) or a calibration file,
  or the thesis's Q and R (``noise="thesis"``). Over the same samples it gives the batch result.
* any registered method, windowed (:class:`WindowedMethod`, spec ``window:METHOD``), e.g.
  ``window:fg-fixed-lag``: re-runs the batch method on the last ``window_s`` seconds every
  ``every_s`` seconds and emits the estimates of the samples that arrived since. It is how the
  factor-graph smoothers plug in until they have an incremental ``push`` of their own.

Samples reach the estimators in the project's FRD body frame (the board's sensor axes remapped by
``(y, x, −z)``), SI units, on the board clock; estimates are ``q_nb`` body→NED.
:class:`LiveRunner` glues the recorder's ``on_sample`` callback to an estimator and to *sinks*
(callables ``sink(name, estimate)``), e.g. :func:`rerun_sink` (the viz package's ``LiveLogger``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from ..registry import parse_options
from ..types import ImuData, Sequence
from .emulator import R_FRD_SENSOR
from .samples import Estimate, LiveSample

log = logging.getLogger(__name__)


class OnlineEstimator(Protocol):
    name: str

    def push(self, sample: LiveSample) -> list[Estimate]: ...

    def finish(self) -> list[Estimate]: ...


# ---- the thesis EKF, live ------------------------------------------------------------------------
class LiveAhrsEkf:
    """The thesis's AHRS EKF on a live stream (module doc).

    ``rest_s``: seconds of initial rest to characterise (Q, R, the accelerometer offset if
    ``acc_offset="level"``) and to initialise from; shorter than 2 s, or ``noise="thesis"``,
    uses the thesis's Q and R. ``calibration``: a file written by ``fgfusion calibrate`` (then no
    rest is needed). A pause longer than ``max_dt_s`` (an unplug, a new session) re-initialises
    the attitude from the next measurement, keeping the bias. ``gyro_interval``: the interval a
    streamed gyro sample covers (docs/conventions.md, time): ``"backward"`` (the board's, a
    recording's: up to its stamp) or ``"forward"`` (a simulated stream's: the interval after it).
    """

    name = "ahrs-ekf"

    def __init__(self, *, rest_s: float = 20.0, noise: str = "characterised", calibration: str | None = None,
                 acc_offset: str = "none", declination_deg: float = 0.0, bias_walk: str = "thesis",
                 init_bias: str = "zero", max_dt_s: float = 1.0, rate_hz: float = 50.0,
                 gyro_interval: str = "backward"):
        if gyro_interval not in ("forward", "backward"):
            raise ValueError(f"gyro_interval: expected 'forward' or 'backward', got {gyro_interval!r}")
        self.gyro_interval = gyro_interval
        from kalman_baseline import ahrs_ekf as kb_ekf
        from kalman_baseline import sensors as kb_sensors
        self._kb, self._sensors = kb_ekf, kb_sensors
        self.rest_s = float(rest_s)
        self.noise = noise
        self.calibration = calibration
        self.acc_offset = acc_offset
        self.declination_deg = float(declination_deg)
        self.bias_walk = bias_walk
        self.init_bias = init_bias
        self.max_dt_s = float(max_dt_s)
        self.rate_hz = float(rate_hz)
        self._buf: list[LiveSample] = []
        self.ekf = None
        self._prev: LiveSample | None = None
        self._acc_off = np.zeros(3)
        # the filter's compiled kernels load (or, from an uninstalled source tree, build: ~1 s) at
        # their first call: here, before the board streams, not while the recorder waits
        warm = kb_ekf.AhrsEkf(kb_ekf.AhrsEkfParams.thesis())
        warm.predict(np.zeros(3), 1.0 / self.rate_hz)
        warm.update(np.zeros(3))

    def _z(self, s: LiveSample) -> np.ndarray:
        return self._sensors.measure_angles(s.acc - self._acc_off, s.mag, np.radians(self.declination_deg))

    def _setup(self) -> list[Estimate]:
        """Characterise and initialise from the buffered samples, as the batch method does."""
        from ..methods.baseline import characterise_for_ekf, ekf_params
        buf = self._buf
        imu = ImuData(np.array([s.t for s in buf]), np.array([s.gyr for s in buf]),
                      np.array([s.acc for s in buf]),
                      None if buf[0].mag is None else np.array([s.mag for s in buf]), frame="FRD")
        kb = self._kb
        ch = characterise_for_ekf(imu, calibration=self.calibration, rest_s=self.rest_s, noise=self.noise,
                                  init_bias=self.init_bias, acc_offset=self.acc_offset,
                                  declination_deg=self.declination_deg, source="live")
        cal = ch["calibration"]
        self._acc_off = ch["acc_offset_m_s2"]
        z = np.array([self._z(s) for s in buf])
        # live: the nominal rate's step; without a characterisation the bias starts at zero
        params = ekf_params(cal, z, ch["n_init"], 1.0 / self.rate_hz, noise=self.noise, bias_walk=self.bias_walk,
                            init_bias=self.init_bias if cal is not None else "zero")
        self.ekf = kb.AhrsEkf(params)
        out = []
        pending, self._buf = buf, []
        for s in pending:
            out.extend(self._step(s))
        return out

    def _step(self, s: LiveSample) -> list[Estimate]:
        ekf = self.ekf
        z = self._z(s)
        if self._prev is not None:
            dt = s.t - self._prev.t
            if dt <= 0 or dt > self.max_dt_s or s.session != self._prev.session:
                ekf.x[3:] = self._kb.initial_state(z, ekf.x[:3])[3:]
                log.info("live ahrs-ekf: pause of %.2f s: attitude re-initialised", dt)
            else:
                # the step to t_k, as the batch method feeds it (sequence_setup.gyro_rates): the
                # sample just arrived where it covers the interval up to it (the board's
                # "backward" convention, docs/conventions.md: time), else the one before
                w = s.gyr if self.gyro_interval == "backward" else self._prev.gyr
                ekf.predict(np.degrees(w), dt)
        ekf.update(z)
        self._prev = s
        return [Estimate(s.t, ekf.quaternion.copy(), ekf.rotation_cov(),
                         {"gyro_bias": np.radians(ekf.bias_deg_s), "quat_cov_trace": ekf.quat_cov_trace()})]

    def push(self, sample: LiveSample) -> list[Estimate]:
        if self.ekf is not None:
            return self._step(sample)
        self._buf.append(sample)
        need_rest = self.calibration is None and self.noise == "characterised" and self.rest_s > 0
        waited = sample.t - self._buf[0].t
        if (need_rest and waited >= self.rest_s) or (not need_rest and len(self._buf) >= 10):
            return self._setup()
        return []

    def finish(self) -> list[Estimate]:
        if self.ekf is None and self._buf:
            return self._setup()
        return []


# ---- any batch method over a sliding window ----------------------------------------------------
class WindowedMethod:
    """Re-run a registered batch method on the last ``window_s`` s every ``every_s`` s (module doc)."""

    def __init__(self, method: str, *, window_s: float = 30.0, every_s: float = 2.0, **method_options):
        from ..estimators import METHODS
        if method not in METHODS:
            raise ValueError(f"live window: unknown method {method!r}; known: {', '.join(METHODS)}")
        self.name = method
        self._run = METHODS[method].load()
        self.window_s, self.every_s = float(window_s), float(every_s)
        self.options = method_options
        self._buf: list[LiveSample] = []
        self._emitted_t = -np.inf
        self._last_run_t = -np.inf

    def _solve(self) -> list[Estimate]:
        buf = self._buf
        imu = ImuData(np.array([s.t for s in buf]), np.array([s.gyr for s in buf]),
                      np.array([s.acc for s in buf]),
                      None if buf[0].mag is None else np.array([s.mag for s in buf]), frame="FRD")
        track = self._run(Sequence(imu, name="live", nav_frame="NED"), **self.options)
        new = track.t > self._emitted_t
        out = [Estimate(float(t), q, None if track.cov is None else c)
               for t, q, c in zip(track.t[new], track.quat_wxyz[new],
                                  track.cov[new] if track.cov is not None else [None] * int(new.sum()),
                                  strict=True)]
        if out:
            self._emitted_t = out[-1].t
        return out

    def push(self, sample: LiveSample) -> list[Estimate]:
        if self._buf and (sample.session != self._buf[-1].session or sample.t <= self._buf[-1].t):
            self._buf = []
        self._buf.append(sample)
        while self._buf and sample.t - self._buf[0].t > self.window_s:
            self._buf.pop(0)
        if sample.t - self._last_run_t >= self.every_s and len(self._buf) >= 20:
            self._last_run_t = sample.t
            return self._solve()
        return []

    def finish(self) -> list[Estimate]:
        return self._solve() if len(self._buf) >= 20 else []


LIVE_METHODS = {"ahrs-ekf": LiveAhrsEkf}
# the factor graph live (fgfusion.device.live_graph.LiveGraph): name -> its mode
LIVE_GRAPH = {"fg-isam2": "isam2", "fg-fixed-lag": "fixed_lag"}


def make_estimator(spec: str, rate_hz: float = 50.0) -> OnlineEstimator:
    """``"ahrs-ekf"``, ``"ahrs-ekf:rest_s=5,noise=thesis"``, ``"window:fg-fixed-lag:window_s=20"``."""
    name, _, opts_text = spec.partition(":")
    if name == "window":
        method, _, opts_text = opts_text.partition(":")
        return WindowedMethod(method, **parse_options(opts_text))
    if name in LIVE_GRAPH:
        from .live_graph import LiveGraph  # GTSAM only when asked for
        opts = parse_options(opts_text)
        opts.setdefault("rate_hz", rate_hz)
        return LiveGraph(LIVE_GRAPH[name], **opts)
    if name not in LIVE_METHODS:
        raise ValueError(f"--live {spec!r}: unknown online estimator {name!r}; known: "
                         f"{', '.join([*LIVE_METHODS, *LIVE_GRAPH])}, window:METHOD (any registered method, windowed)")
    opts = parse_options(opts_text)
    if name == "ahrs-ekf":
        opts.setdefault("rate_hz", rate_hz)
    return LIVE_METHODS[name](**opts)


def rerun_sink(path: str):
    """A sink streaming estimates to rerun through the viz package (the only rerun importer).
    Returns ``(sink, close)``."""
    from ..viz.rerun_bridge import LiveLogger
    lg = LiveLogger(path, application_id="fgfusion-record", nav_frame="NED")

    def sink(name: str, est: Estimate) -> None:
        lg.log(est.t, name, est.quat_wxyz, est.cov)

    return sink, lg.close


class LiveRunner:
    """``recorder.on_sample`` -> FRD :class:`LiveSample` -> estimator -> sinks. Errors in the
    estimator are logged once and disable it: the recording must go on."""

    def __init__(self, estimator: OnlineEstimator, sinks: list[Callable] = ()):
        self.estimator = estimator
        self.sinks = list(sinks)
        self.estimates = 0
        self.samples = 0
        self.latency_ms: list[float] = []  # per sample: the estimator's push, its solver update included
        self.last: Estimate | None = None
        self.failed: str | None = None

    def on_sample(self, s) -> None:
        if self.failed or s.gyr is None or s.acc is None:
            return
        self.samples += 1
        ls = LiveSample(s.t, R_FRD_SENSOR @ s.gyr, R_FRD_SENSOR @ s.acc,
                        None if s.mag is None else R_FRD_SENSOR @ s.mag, s.session)
        try:
            t0 = time.perf_counter()
            ests = self.estimator.push(ls)
            self.latency_ms.append((time.perf_counter() - t0) * 1e3)
            self._emit(ests)
        except Exception as exc:  # noqa: BLE001 - never let live estimation stop the recorder
            self.failed = f"{type(exc).__name__}: {exc}"
            log.error("live estimation %s failed and is disabled: %s", self.estimator.name, self.failed)

    def _emit(self, ests: list[Estimate]) -> None:
        for e in ests:
            self.estimates += 1
            self.last = e
            for sink in self.sinks:
                sink(self.estimator.name, e)

    def figures(self) -> dict:
        """What the live run did: samples pushed, estimates emitted (and the share), the per-sample
        latency of the estimator (p50, p99, max, ms) and, for the graph, its per-update cost."""
        lat = np.array(self.latency_ms) if self.latency_ms else np.zeros(1)
        out = {"samples": self.samples, "estimates": self.estimates,
               "estimated_pct": 100.0 * min(self.estimates, self.samples) / max(self.samples, 1),
               "latency_ms_p50": float(np.percentile(lat, 50)), "latency_ms_p99": float(np.percentile(lat, 99)),
               "latency_ms_max": float(lat.max())}
        upd = getattr(self.estimator, "update_ms", None)
        if upd:
            out.update(update_ms_p50=float(np.percentile(upd, 50)), update_ms_p99=float(np.percentile(upd, 99)),
                       updates=len(upd))
        la = getattr(self.estimator, "lookahead_s", None)
        if la is not None:
            out["lookahead_s"] = float(la)
        return out

    def finish(self) -> None:
        if not self.failed:
            try:
                self._emit(self.estimator.finish())
            except Exception as exc:  # noqa: BLE001
                self.failed = f"{type(exc).__name__}: {exc}"
                log.error("live estimation %s failed at the end: %s", self.estimator.name, self.failed)
