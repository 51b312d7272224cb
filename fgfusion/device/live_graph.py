"""The factor graph live (``record --live fg-isam2`` / ``fg-fixed-lag``): :class:`LiveGraph`.

A thin user of the online modes' loop (:class:`fgfusion.graph.online.OnlineGraph`): samples are
pushed as they arrive; at each keyframe the recording so far is prepared as the offline modes
prepare it (:class:`~fgfusion.graph.problem.Problem`, the parameters of
:func:`fgfusion.graph.smoother.mode_params`) and the graph is advanced by the new keyframes, so
live has the online modes' factors, σ rules, magnetometer supervisor and online iron
(``graph/iron_online.OnlineIron``), ``update_every``, rest factors, 2 s gravity window and (an option)
the magnetometer delay — and over the same samples gives the offline ``fg-isam2`` / ``fg-fixed-lag`` estimates
(``tests/test_device_live_graph.py``).

The cost stays bounded: each keyframe's Problem is built on the last ~1.4 s only (what a
keyframe's factors read: the aiding window, the rest detection when on, the look-ahead; the 2 s
gravity window from the recording's running sums, :class:`~fgfusion.graph.problem.GravitySums`,
which each problem extends: the offline numbers) with the initial
rest's characterisation and the recording's keyframe grid (``Problem(char=, origin_t=)``); the
keyframes' prepared values are kept in :class:`_Keyframes` (a Problem holding keyframes only, which
the loop reads), and the magnetometer's running delay estimate is carried
(:class:`~fgfusion.magnetometer.supervisor.MagDelayEstimate`). What a keyframe's Problem would
compute again for the keyframes before it is not: their interval rotations are taken from the
store (``Problem(known_interval_q=)``, complete intervals: the same samples, the same numbers), the
preintegration and the online iron's design rows are made for the new keyframes only, the output
for the samples to emit only (``imu_rate(samples=)``).

Each sample's estimate is the offline one (its keyframe's record propagated with the gyro),
emitted once its keyframe is recorded: iSAM2 — at the next keyframe (≤ 1 / ``keyframe_rate_hz``;
a keyframe is taken with its own sample: its factors read none after it, the magnetometer delay
estimate as known ``reach_s`` before each sample, as offline); fixed-lag — once it leaves the lag
(the ``lookahead_s`` named on the ``record`` line). Where live
may differ from offline, by what it cannot know yet: with ``mag_delay_s="estimate"``, fixed-lag's
magnetometer-delay estimate for the samples within the look-ahead
of an update (offline reads it up to ``lookahead_s`` later: the disturbance supervisor's look at
the field ahead; on BROAD 33 no difference shows). ``update_ms`` holds the solver's per-update
cost.
"""

from __future__ import annotations

import logging

import numpy as np

from ..graph.builder import imu_rate
from ..graph.online import OnlineGraph
from ..graph.params import SmootherParams
from ..graph.preintegration import Preintegrated
from ..graph.problem import GravitySums, Problem
from ..graph.smoother import estimate_lookahead_s, mode_params, uncalibrated_online_warning
from ..magnetometer.regimes import measured_mag
from ..magnetometer.supervisor import MagDelayEstimate
from ..rest import count_upto
from ..sequence_setup import gyro_rates
from ..types import ImuData, Sequence
from .samples import Estimate, LiveSample

log = logging.getLogger(__name__)

# how often (board seconds) the live graph checks what has arrived for a magnetometer that no online
# calibration pays for (LiveGraph.mag_warning)
MAG_CHECK_EVERY_S = 5.0

# per-keyframe arrays of a Problem about its own samples (indices, the intervals' rotations over them)
_SAMPLE_BOUND = ("kf_idx", "interval_len", "interval_q")


class _Keyframes(Problem):
    """The keyframes prepared so far (a :class:`Problem` without its samples): what each
    keyframe's Problem gave for it (every per-keyframe array of a Problem: those of length
    ``n_kf``), its interval's preintegration and its online-iron design rows; the rest of a
    Problem's state (parameters, characterisation, references: one per recording) from the first."""

    def __init__(self, first: Problem):  # noqa: D107 - no Problem.__init__: keyframes only
        K, N = first.n_kf, len(first.t)
        if K == N:
            raise ValueError("live graph: a keyframe per sample (keyframe_rate_hz at the IMU's rate) is not supported")
        self.per_kf = []
        for name, v in vars(first).items():
            if name in _SAMPLE_BOUND:
                continue
            if isinstance(v, np.ndarray) and v.ndim and len(v) == K:
                self.per_kf.append(name)
                setattr(self, name, v[:0].copy())
            elif not (isinstance(v, np.ndarray) and v.ndim and len(v) == N) and not name.startswith("_kf_samples"):
                setattr(self, name, v)  # one per recording (per-sample arrays left out)
        self.use_slam = False
        self.n_kf = 0
        self.kf_sample = np.zeros(0, int)  # each keyframe's sample (the recording's index)
        self.pre_bin = np.zeros(0, int)
        self.pre = Preintegrated(np.zeros(0), np.zeros((0, 3, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3, 3)))
        self.iron_G, self.iron_P = np.zeros((0, 3, 6)), np.zeros((0, 3, 3))
        # keyframe g's interval rotations (its row of Problem.interval_q, to its interval's end) once
        # its interval is complete: the next problems' first keyframes take them (known_interval_q)
        self.interval_rows: list[np.ndarray | None] = []

    def known_interval_q(self, g0: int) -> np.ndarray | None:
        """The interval rotations of keyframes g0, g0 + 1, ... as far as they are complete
        (Problem's ``known_interval_q``, padded as its rows: held at the interval's end)."""
        rows = []
        for r in self.interval_rows[g0:]:
            if r is None:
                break
            rows.append(r)
        if not rows:
            return None
        L = max(len(r) for r in rows)
        out = np.empty((len(rows), L, 4))
        for j, r in enumerate(rows):
            out[j, :len(r)], out[j, len(r):] = r, r[-1]
        return out

    def put(self, prob: Problem, local: np.ndarray, glob: np.ndarray, samples: np.ndarray, iron: bool) -> None:
        """Keyframes ``local`` of ``prob`` are the recording's keyframes ``glob`` (consecutive, the
        first at most ``n_kf``), at its samples ``samples``."""
        if not len(local):
            return
        g0 = int(glob[0])
        if g0 > self.n_kf or np.any(np.diff(glob) != 1):
            raise RuntimeError("live graph: keyframes must be added in order")

        def put_rows(cur, new):
            """``cur`` (a view of its first rows into a store that doubles) with rows g0.. = new."""
            size = max(len(cur), g0 + len(new))
            base = cur.base if cur.base is not None else cur
            if len(base) < size or base.shape[1:] != cur.shape[1:]:
                grown = np.zeros((max(2 * len(base), size, 16),) + cur.shape[1:], cur.dtype)
                grown[:len(cur)] = cur
                base = grown
            base[g0:g0 + len(new)] = new
            return base[:size]

        for name in self.per_kf:
            setattr(self, name, put_rows(getattr(self, name), getattr(prob, name)[local]))
        self.kf_sample = put_rows(self.kf_sample, samples)
        whole = local[local < prob.n_kf - 1]  # interval k -> k+1: where keyframe k+1 is in prob
        pre_bin, pre = prob.preintegrated(rows=whole)  # (those intervals only)
        self.pre_bin = put_rows(self.pre_bin, pre_bin[local])
        self.pre = Preintegrated(*(put_rows(getattr(self.pre, f), getattr(pre, f))
                                   for f in ("delta_t", "delta_R", "dR_dbias", "cov")))
        if len(self.interval_rows) < g0 + len(local):
            self.interval_rows.extend([None] * (g0 + len(local) - len(self.interval_rows)))
        for k, g in zip(local.tolist(), glob.tolist()):
            self.interval_rows[g] = (prob.interval_q[k, :prob.interval_len[k] + 1].copy()
                                     if k < prob.n_kf - 1 else None)
        if iron:
            G, P = prob.iron_design(rows=local)  # (those keyframes only)
            self.iron_G, self.iron_P = put_rows(self.iron_G, G), put_rows(self.iron_P, P)
        self.n_kf = max(self.n_kf, g0 + len(local))

    def preintegrated(self, rows=None):
        if rows is None:
            return self.pre_bin, self.pre
        return self.pre_bin, Preintegrated(*(getattr(self.pre, f)[rows] for f in ("delta_t", "delta_R", "dR_dbias", "cov")))

    def iron_design(self, rows=None):
        return (self.iron_G, self.iron_P) if rows is None else (self.iron_G[rows], self.iron_P[rows])


class LiveGraph:
    """``mode``: "isam2" or "fixed_lag" (module doc). ``rest_s``: the initial rest characterised
    (the preparation: no estimate before it ends, then the rest's samples at once); ``lag_s``,
    ``declination_deg``, ``use_mag`` and any :class:`SmootherParams` field as options (the
    "real" profile's defaults)."""

    def __init__(self, mode: str = "isam2", *, rest_s: float = 5.0, lag_s: float = 3.0, use_mag: bool = True,
                 declination_deg: float = 0.0, rate_hz: float = 400.0, **options):
        if mode not in ("isam2", "fixed_lag"):
            raise ValueError(f"live graph: mode must be 'isam2' or 'fixed_lag', got {mode!r}")
        self.mode = mode
        self.name = "fg-isam2" if mode == "isam2" else "fg-fixed-lag"
        options.setdefault("profile", "real")
        self.params = SmootherParams.from_options(lag_s=float(lag_s), rest_s=float(rest_s), use_mag=bool(use_mag),
                                                  mag_declination_rad=float(np.radians(declination_deg)), **options)
        if self.params.online_mag_linearize == "initial_guess":
            raise ValueError("live graph: online_mag_linearize='initial_guess' needs the whole recording")
        self.rest_s = float(rest_s)
        self.rate_hz = float(rate_hz)
        cap = 1 << 12
        self._t, self._gyr, self._acc, self._mag = np.zeros(cap), np.zeros((cap, 3)), np.zeros((cap, 3)), np.zeros((cap, 3))
        self._stamp = np.zeros(cap)  # the samples' own stamps (the estimates carry them)
        self._has_mag: bool | None = None
        self.t0: float | None = None  # the first sample's time: the recording is held from 0 (as a loaded log)
        self.n = 0
        self.graph: OnlineGraph | None = None
        self.kf: _Keyframes | None = None
        self.ready = False
        self.lookahead_s = 0.0 if mode == "isam2" else None
        self.update_ms: list[float] = []
        self._emitted = 0    # samples emitted
        self._final = 0      # keyframes whose prepared values are final
        self._next_check = -np.inf
        # the offline modes' end-of-run warning (an uncalibrated magnetometer), said live from what has
        # arrived: its text once said (also in the log), else None
        self.mag_warning: str | None = None
        self.mag_warning_t: float | None = None
        self._next_mag_check = 0.0

    # ---- the recording so far ----------------------------------------------------------------
    def _append(self, s: LiveSample) -> None:
        if self.n == len(self._t):
            grow = len(self._t)
            self._t = np.concatenate([self._t, np.zeros(grow)])
            self._stamp = np.concatenate([self._stamp, np.zeros(grow)])
            for name in ("_gyr", "_acc", "_mag"):
                setattr(self, name, np.concatenate([getattr(self, name), np.zeros((grow, 3))]))
        if self.t0 is None:
            self.t0 = float(s.t)
            self._has_mag = s.mag is not None and self.params.use_mag
        i = self.n
        self._t[i], self._stamp[i], self._gyr[i], self._acc[i] = s.t - self.t0, s.t, s.gyr, s.acc
        if self._has_mag:
            if s.mag is None:
                raise ValueError(f"live graph: the sample at t = {s.t} s has no magnetometer field (the first had one)")
            self._mag[i] = s.mag
        self.n += 1

    def _seq(self, idx: np.ndarray, mag: np.ndarray | None) -> Sequence:
        imu = ImuData(self._t[idx], self._gyr[idx], self._acc[idx], mag, frame="FRD")
        return Sequence(imu, name="live", nav_frame="NED", meta={"rest_s": self.rest_s})

    # ---- preparation -------------------------------------------------------------------------
    def _setup(self, final: bool = False) -> None:
        idx = np.arange(self.n)
        seq = self._seq(idx, self._mag[idx] if self._has_mag else None)
        self.p, self.look, _ = mode_params(seq, self.params, self.mode)
        prob = Problem(seq, self.p, lookahead_s=self.look, mode=self.mode)  # the resolved profile and the characterisation
        self.pr, self.bias0, self.char = prob.p, prob.bias_rest.copy(), prob.char
        self._dt_nom = prob.dt_nominal  # the rest's median period (keyframe_indices' dt)
        if self.pr.keyframe_every:
            raise ValueError("live graph: keyframe_every (keyframes by sample count) is not supported live; "
                             "use keyframe_rate_hz")
        # the magnetometer's delay as Problem models it (mag_delay_s="estimate": its running estimate,
        # carried here and given to each keyframe's problem)
        self.delay = MagDelayEstimate() if self._has_mag and self.pr.mag_delay_s == "estimate" else None
        self.reach_s = self.delay.reach_s if self.delay is not None else 0.0
        self._tau_run = np.zeros(0)
        Tw, look = float(self.pr.gravity_window_s or 0.0), float(self.look or 0.0)
        # the gravity window from the recording's running sums, extended by each keyframe's problem
        # (the same numbers as offline): its 2 s are not read again each keyframe
        self.gravity_sums = GravitySums() if Tw else None
        h_r = min(0.5 * self.pr.rest_min_s, look)
        dt_kf = 1.0 / self.pr.keyframe_rate_hz
        # how far before a keyframe its factors read (the rest detection when on, the aiding window,
        # the magnetometer delay), with a margin
        self.back_s = max(self.pr.rest_min_s - h_r if self.pr.rest_sigma_rad else 0.0, 0.1) + 0.2 + 3 * dt_kf
        self.ready = True
        self._advance(final)

    def _delay_track(self, lo: int) -> np.ndarray | None:
        """The magnetometer's delay for samples lo .. n − 1 as Problem would have it (its running
        estimate, carried: known at t + look-ahead, at most what has arrived); None: Problem's own
        (a fixed delay, or none)."""
        n, t = self.n, self._t
        if self.delay is None:
            return None
        if self.delay.done < n:
            # the window it reads: back_s before the first sample not yet added, up to the newest
            w0 = int(np.searchsorted(t[:n], t[self.delay.done] - self.delay.back_s - 0.01, side="left"))
            w0 = max(min(w0, self.delay.done - 1), 0)
            idx = np.arange(w0, n)
            gyr = gyro_rates(self._seq(idx, None), "forward", self.pr.gyro_interval)
            tw = t[w0:n]
            dt = np.append(np.diff(tw), np.median(np.diff(tw)) if n - w0 > 1 else 0.0)
            if len(self._tau_run) < n:
                self._tau_run = np.concatenate([self._tau_run, np.zeros(len(self._t) - len(self._tau_run))])
            ready = count_upto(t[:n], t[n - 1] - self.reach_s)  # rows whose gyro is in
            if ready > self.delay.done:
                start = self.delay.done
                self._tau_run[start:ready] = self.delay.update(tw, gyr, dt, self._mag[w0:n], None, ready, first=w0)
        known = self.delay.done
        if not known:
            return np.zeros(n - lo)
        # (as Problem indexes the recording's run: sample j's estimate known from t_j + its reach on,
        # also at the end, where nothing more is waited for)
        j = count_upto(t[:known], t[lo:n] + float(self.look or 0.0) - self.delay.reach_s) - 1
        return np.where(j >= 0, self._tau_run[np.clip(j, 0, known - 1)], 0.0)

    # ---- each keyframe -----------------------------------------------------------------------
    def _advance(self, final: bool = False) -> None:
        """Prepare the keyframes that have arrived (a Problem on the last seconds, with the rest's
        characterisation) and add them to the graph (``final``: the recording ends with them)."""
        n, t, kf = self.n, self._t, self.kf
        t_end = t[n - 1]
        need = self.back_s + self._emit_back_s() + 0.5  # the tail each keyframe's problem is built on
        tail0 = 0
        if kf is not None and kf.n_kf and t_end - t[0] > need + 1.0:
            g = int(np.searchsorted(kf.kf_t[:kf.n_kf], t_end - need, side="right")) - 1
            g = max(g - g % max(int(kf.aid_every or 1), 1), 0)  # the aiding keyframes' phase kept
            tail0 = int(kf.kf_sample[g])
        idx = np.arange(tail0, n)
        # the rest's characterisation and the recording's start (the keyframe grid, the bias keys)
        # (the interval rotations of the keyframes already prepared with a complete interval: kept)
        known = kf.known_interval_q(g) if tail0 else None
        # (only the keyframes to be written below are measured: those not final yet and the last)
        first_written = float(kf.kf_t[min(self._final, kf.n_kf - 1)]) if tail0 else None
        prob = Problem(self._seq(idx, self._mag[idx] if self._has_mag else None), self.pr, lookahead_s=self.look,
                       mode=self.mode,
                       char=self.char, origin_t=0.0, mag_delay_track=self._delay_track(tail0),
                       known_interval_q=known, prepare_from_t=first_written,
                       gravity_sums=self.gravity_sums, offsets=(tail0, g if tail0 else 0))
        samples = idx[prob.kf_idx]
        # every keyframe whose sample has arrived (its factors read no sample after it: Problem's
        # ``gyr_at``; the delay estimate as known at its samples, ``_delay_track``)
        usable = np.ones(prob.n_kf, bool)
        if not final and self.look and usable.any():
            # fixed-lag: the newest keyframe waits for the next (were it the recording's last, the
            # aiding factors still waiting for their look-ahead would join at its update)
            usable[np.flatnonzero(usable)[-1]:] = False
        if tail0 == 0:
            glob = np.arange(prob.n_kf)
            valid = usable
        else:
            g0 = int(np.searchsorted(kf.kf_sample[:kf.n_kf], tail0))
            if samples[0] != tail0 or g0 >= kf.n_kf or kf.kf_sample[g0] != tail0:
                raise RuntimeError("live graph: the tail's keyframes do not continue the recording's")
            glob = g0 + np.arange(prob.n_kf)
            valid = usable & (prob.kf_t >= t[tail0] + self.back_s - 0.3)  # the factors' windows inside the tail
        if kf is None:
            kf = self.kf = _Keyframes(prob)
            self._iron = bool(prob.use_mag and self.pr.online_mag_calibration == "auto")
        # written: those whose values are not final yet, and the last one (its interval's gyro is complete now)
        write = valid & (glob >= min(self._final, max(kf.n_kf - 1, 0)))
        local = np.flatnonzero(write)
        if len(local):
            if glob[local[0]] > kf.n_kf:
                raise RuntimeError("live graph: a keyframe was skipped (the tail too short)")
            kf.put(prob, local, glob[local], samples[local], self._iron)
        self._final = count_upto(kf.kf_t[:kf.n_kf], t_end - float(self.look or 0.0))
        self._prob, self._idx = prob, idx
        if self.graph is None:
            self.graph = OnlineGraph(kf, self.mode)
        self.graph.advance(kf, final=final)
        # the next keyframe to use (fixed-lag: the one after the next) arrives with the first sample
        # at or after its grid time less half a period (keyframe_indices; the grid from t = 0)
        last = int(np.flatnonzero(usable)[-1]) if usable.any() else -1
        kfr = float(self.pr.keyframe_rate_hz)
        self._next_check = ((round(float(prob.kf_t[last]) * kfr) + (2 if self.look else 1)) / kfr
                            - 0.5 * self._dt_nom - 1e-9) if last >= 0 else t_end
        self.update_ms = self.graph.recorded.get("update_ms", [])
        self._check_mag_calibration(float(t_end), final)
        if self.lookahead_s is None:
            every = self.graph.recorded.get("update_every")
            self.lookahead_s = estimate_lookahead_s(kf, self.mode, int(every))

    def _check_mag_calibration(self, t_end: float, final: bool = False) -> None:
        """Every :data:`MAG_CHECK_EVERY_S` of board time: the warning the offline modes give at the
        end of a run (:func:`~fgfusion.graph.smoother.uncalibrated_online_warning`: the field's norm
        varies over the motion as an iron's does and no calibration pays), on the samples so far —
        once the online calibration has had its rows and could not pay (``iron_state``: none in use,
        a fit refused; with the online calibration off, at once), and at the end. Said once
        (``mag_warning``, ``mag_warning_t``: the board time; the log), and taken back (``mag_warning``
        None, said in the log) once a calibration pays — an iron on the board from the start is
        calibrated once the board has turned enough (graph/iron_online.OnlineIron)."""
        if not self._has_mag or self.graph is None or (t_end < self._next_mag_check and not final):
            return
        self._next_mag_check = t_end + MAG_CHECK_EVERY_S
        state = self.graph.recorded.get("iron_state")
        if self.mag_warning is not None:  # said: until a calibration pays
            if state is not None and state["paid"]:
                log.info("live: %s: the online calibration pays from t = %.1f s on (the warning at %.1f s no "
                         "longer holds)", self.name, t_end, self.mag_warning_t)
                self.mag_warning = None
            return
        if state is not None and (state["paid"] or not state["refused"]):
            return
        n = self.n
        imu = ImuData(self._t[:n], self._gyr[:n], self._acc[:n], self._mag[:n], frame="FRD")
        text, _ = uncalibrated_online_warning("live", self.name, imu, measured_mag(imu),
                                              self.pr.online_mag_calibration == "auto")
        if text is not None:
            log.warning(text)
            self.mag_warning, self.mag_warning_t = text, t_end

    def _emit_back_s(self) -> float:
        """How long ago the oldest sample not yet emitted arrived (the tail must hold its keyframe)."""
        if self.kf is None or self._emitted >= self.n:
            return 0.0
        return float(self._t[self.n - 1] - self._t[self._emitted]) + 2.0 / self.pr.keyframe_rate_hz

    def _emit(self) -> list[Estimate]:
        """The samples whose keyframe holds its record, as the offline modes give them (the
        keyframe's record propagated with the gyro: builder.imu_rate)."""
        if self.graph is None:
            return []
        rec = self.graph.recorded
        n_rec = int(rec["n_recorded"])
        prob, idx, kf = self._prob, self._idx, self.kf
        samples = idx[prob.kf_idx]
        g = np.minimum(np.searchsorted(kf.kf_sample[:kf.n_kf], samples), max(kf.n_kf - 1, 0))
        ok = (kf.kf_sample[g] == samples) & (g < n_rec)
        start = self._emitted
        # up to the first keyframe (at or after the first sample to emit) without its record
        waiting = samples[~ok & (samples >= start)]
        stop = int(waiting.min()) if len(waiting) else self.n
        if stop <= start:
            return []
        pos = np.searchsorted(idx, np.arange(start, stop))
        if pos[-1] >= len(idx) or not np.array_equal(idx[pos], np.arange(start, stop)):
            raise RuntimeError("live graph: the samples to emit are not in the keyframes' problem")
        L = prob.n_kf
        Rk = np.broadcast_to(np.eye(3), (L, 3, 3)).copy()
        bk = np.broadcast_to(self.bias0, (L, 3)).copy()
        Rk[ok], bk[ok] = rec["rec_R"][g[ok]], rec["rec_b"][g[ok]]
        ck = None
        if rec.get("rec_cov") is not None:
            ck = np.zeros((L, 3, 3))
            ck[ok] = rec["rec_cov"][g[ok]]
        if not np.all(ok[prob.kf_of_sample[pos]]):
            raise RuntimeError("live graph: a sample's keyframe has no record")
        q, cov, bias = imu_rate(prob, Rk, ck, bk, samples=pos)  # (those samples only)
        self._emitted = stop
        return [Estimate(float(self._stamp[i]), q[j], None if cov is None else cov[j], {"gyro_bias": bias[j]})
                for j, i in enumerate(range(start, stop))]

    # ---- the interface -----------------------------------------------------------------------
    def push(self, sample: LiveSample) -> list[Estimate]:
        """One sample in (board clock, FRD, SI); the estimates that became available out. A sample
        that does not follow the last (a new session: the board replugged) is refused (ValueError:
        the live runner then stops live estimation; the log loads as one recording)."""
        if self.n and sample.t - self.t0 <= self._t[self.n - 1]:
            raise ValueError(f"live graph: the sample at t = {sample.t} s does not follow the last "
                             f"({self._t[self.n - 1] + self.t0} s)")
        self._append(sample)
        t = self._t[self.n - 1]
        if not self.ready:
            # the rest's keyframes all in (the supervisor's reference), with the one after (fixed-lag
            # holds the newest back) and the delay's reach
            if t >= self.rest_s + 2.0 / self.params.keyframe_rate_hz + 0.05 and self.n >= 10:
                self._setup()
                return self._emit()
            return []
        if t < self._next_check:
            return []
        self._advance()
        if t >= self._next_check:  # no new keyframe (a time stamp on the grid's edge): the next sample
            self._next_check = t + 0.5 * self._dt_nom
        return self._emit()

    def finish(self) -> list[Estimate]:
        """The recording has ended: its last keyframes added (the last update done as offline) and
        every sample's estimate that is still held."""
        if not self.ready:
            if self.n < 10:
                return []
            self._setup(final=True)
        else:
            self.reach_s = 0.0  # nothing more to wait for
            self._advance(final=True)
        if self.graph.result is None:
            self.graph.finish()
        self.update_ms = self.graph.recorded.get("update_ms", [])
        return self._emit()
