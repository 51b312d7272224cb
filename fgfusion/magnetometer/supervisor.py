"""The magnetometer's time handling and disturbance decisions for the attitude graph: its delay
against the gyro (estimated from their consistency, causally) and the samples turned to their
time stamps with the gyro (:func:`delay_corrected_mag`), and the online modes' disturbance state
machine (:class:`MagSupervisor`, after VQF's). The per-keyframe gate of the batch solver and the
heading σ stay with the preprocessing (:class:`~fgfusion.graph.problem.Problem`)."""

from __future__ import annotations

import numpy as np

from .. import rotations as rot


def _gyro_integral(t, gyr, dt):
    """(knots, cumulative gyro rotation vector at them) for :func:`_rotation_between`."""
    return np.append(t, t[-1] + dt[-1]), np.vstack([np.zeros(3), np.cumsum(gyr * dt[:, None], axis=0)])


def _rotation_between(integral, t_from, t_to) -> np.ndarray:
    tt, c = integral
    a = np.stack([np.interp(t_from, tt, c[:, j]) for j in range(3)], axis=1)
    b = np.stack([np.interp(t_to, tt, c[:, j]) for j in range(3)], axis=1)
    return b - a


def _rotation_over(t, gyr, dt, t_from, t_to) -> np.ndarray:
    """Rotation vectors of the gyro (samples at ``t``, forward convention: rate ``gyr[i]`` over
    [t_i, t_i + dt_i]) integrated from ``t_from`` to ``t_to``, linear within a sample; short
    intervals (a few samples), so the increments are summed."""
    return _rotation_between(_gyro_integral(t, gyr, dt), t_from, t_to)


def _rotate_by(theta, v):
    """``Exp(θ) v`` by Rodrigues' formula, on components: ``theta``, ``v`` each a tuple of three
    (n,) arrays (contiguous rows: the (n, 3) layout's strided columns and np.cross's axis handling
    cost more than the arithmetic); returns the tuple of ``Exp(θ) v``'s components."""
    x, y, z = theta
    vx, vy, vz = v
    th2 = x * x + y * y + z * z
    th = np.sqrt(th2)
    small = th < 1e-8
    ts = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    cx, cy, cz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx  # θ × v
    dx, dy, dz = y * cz - z * cy, z * cx - x * cz, x * cy - y * cx  # θ × (θ × v)
    return vx + a * cx + b * dx, vy + a * cy + b * dy, vz + a * cz + b * dz


def delay_rotation(t, gyr, dt, delay_s) -> np.ndarray:
    """(N, 4) wxyz: ``Exp(−θ_i)``, θ_i the gyro's rotation over (t_i − τ_i, t_i] — what turns a
    body-frame vector measured at t_i − τ_i into the body frame at t_i
    (:func:`delay_corrected_mag`)."""
    return rot.exp(-_rotation_over(t, gyr, dt, t - delay_s, t))


def delay_corrected_mag(t, gyr, dt, mag, delay_s: float) -> np.ndarray:
    """The field in the body frame at t_i when sample i measured it at t_i − τ:
    ``R(t_i)ᵀ R(t_i − τ) m_i = Exp(−θ) m_i``, θ the gyro's rotation over (t_i − τ, t_i]. (The
    measured field: a body-fixed iron turns with the body, so a calibration applies to the
    samples as measured, before this turn — :meth:`Problem.iron_design`.)"""
    if not np.any(delay_s):
        return mag
    return rot.rotate(delay_rotation(t, gyr, dt, delay_s), mag)


def estimate_mag_delay(t, gyr, dt, mag, grid_s=None, measured=None, max_gap_s: float = 0.05) -> np.ndarray:
    """The magnetometer's delay against the gyro (s) from their consistency alone (no truth), as
    known at each sample (causal: from the samples up to it). A field constant in the navigation
    frame turns in the body by the gyro's rotation, so ``m(t_i) = Exp(−θ_{i−1,i}) m(t_{i−1})`` for
    the delayed samples when τ is right: τ minimises the squared residual summed over the samples
    turning faster than 30 °/s so far (a grid, refined by a parabola); 0 until 200 such samples
    have been seen (at rest the delay does not matter: the field does not turn). A hard iron b
    (a magnet on the board) turns with the body, so the residual is taken with the best constant
    b so far at each τ: ``min_b Σ |e_i − (I − Exp(−θ_i)) b|²``, to first order in θ ``Σ|e|² −
    vᵀA⁻¹v`` with ``A = Σ(|θ|²I − θθᵀ)``, ``v = Σ θ×e`` (without it BROAD 32's 58 µT magnet took
    the estimate from 9 ms to the grid's edge, −17.5 ms; 33's to 4 ms). ``measured`` (N,)
    bool: the magnetometer's own samples (``ImuData.mag_mask``); each is paired with the measured
    one before it, within ``max_gap_s`` (the gyro's rotation between them summed as increments).
    A growing recording: :class:`MagDelayEstimate` (this is its one call on the whole)."""
    return MagDelayEstimate(grid_s, max_gap_s).update(t, gyr, dt, mag, measured, len(t))


def _min_over_hard_iron(sums: np.ndarray, ridge: float = 1e-4) -> np.ndarray:
    """``Σ|e|² − vᵀ(A + ridge·I)⁻¹v`` for sums (..., 10, n) as :class:`MagDelayEstimate` keeps
    them (the 3×3 solve by its adjugate; the ridge, a fraction of one fast sample's A, keeps b
    bounded while the rotations have spanned too little to observe it)."""
    c, vx, vy, vz, axx, ayy, azz, axy, axz, ayz = (sums[:, j] for j in range(10))
    axx, ayy, azz = axx + ridge, ayy + ridge, azz + ridge
    # adjugate of the symmetric A
    cxx, cyy, czz = ayy * azz - ayz * ayz, axx * azz - axz * axz, axx * ayy - axy * axy
    cxy, cxz, cyz = axz * ayz - axy * azz, axy * ayz - axz * ayy, axy * axz - axx * ayz
    det = axx * cxx + axy * cxy + axz * cxz
    quad = (vx * (cxx * vx + cxy * vy + cxz * vz) + vy * (cxy * vx + cyy * vy + cyz * vz)
            + vz * (cxz * vx + cyz * vy + czz * vz))
    return c - quad / det


class MagDelayEstimate:
    """:func:`estimate_mag_delay` over a recording that grows (live): each :meth:`update` adds the
    samples up to ``upto`` to the running sums and returns their delays. A sample's residual
    reads the gyro up to ``−min(grid)`` (20 ms) past it (a negative delay), so a caller adds a
    sample once that much has arrived after it (:attr:`reach_s`)."""

    MIN_FAST = 200
    BLOCK = 8192  # fast samples per block (the sums' memory: 10 per delay and sample)

    def __init__(self, grid_s=None, max_gap_s: float = 0.05):
        self.grid = np.arange(-0.02, 0.0601, 0.0025) if grid_s is None else np.asarray(grid_s, float)
        self.reach_s = max(0.0, -float(self.grid.min()))
        self.back_s = max(0.0, float(self.grid.max())) + max_gap_s  # how far before a sample it reads
        self.max_gap_s = float(max_gap_s)
        # the residuals' sums over the fast samples so far, per delay: Σ|e|², v (3), A (6: xx yy zz xy xz yz)
        self.sums = np.zeros((len(self.grid), 10))
        self.n_fast = 0
        self.last = 0.0                       # the estimate at the last fast sample
        self.done = 0                          # samples added (the recording's index of the next)

    def update(self, t, gyr, dt, mag, measured=None, upto=None, first: int = 0) -> np.ndarray:
        """Samples ``first ..`` of the recording in ``t, gyr, dt, mag, measured`` (index 0 of the
        arrays is the recording's sample ``first``; they reach back :attr:`back_s` before sample
        :attr:`done`); adds samples :attr:`done` .. ``upto`` − 1 (``upto``: the recording's index,
        default the arrays' end) and returns their delays."""
        N = len(t)
        upto = first + N if upto is None else int(upto)
        lo, hi = self.done - first, upto - first  # the new samples, as indices into the arrays
        out = np.zeros(max(hi - lo, 0))
        if hi <= lo:
            return out
        fast = np.linalg.norm(gyr, axis=1) > np.radians(30)
        prev = np.arange(N) - 1
        if measured is not None and not np.all(measured):
            m_idx = np.flatnonzero(measured)
            prev = np.full(N, -1)
            prev[m_idx[1:]] = m_idx[:-1]
            fast &= measured
            fast &= (prev >= 0) & (t - t[np.maximum(prev, 0)] <= self.max_gap_s)
        if first == 0:
            fast[0] = False
        fast[:lo] = False
        fast[hi:] = False
        i = np.flatnonzero(fast)
        ip = prev[i]
        grid = self.grid
        est = np.empty(len(i))
        if len(i):
            tt, c = _gyro_integral(t, gyr, dt)  # once for the whole grid
            c = [np.ascontiguousarray(c[:, j]) for j in range(3)]
        for s0 in range(0, len(i), self.BLOCK):  # in blocks: ten running sums per delay and sample
            ib, ipb = i[s0:s0 + self.BLOCK], ip[s0:s0 + self.BLOCK]
            terms = np.empty((len(grid), 10, len(ib)))  # per delay: |e|², n×e, |n|²I − nnᵀ
            m_now = [np.ascontiguousarray(mag[ib, j]) for j in range(3)]
            m_prev = [np.ascontiguousarray(mag[ipb, j]) for j in range(3)]
            t_prev, t_now = t[ipb], t[ib]
            for g, tau in enumerate(grid):
                # n = −θ, θ the gyro's rotation from t_prev − τ to t_now − τ (np.interp per component)
                neg_th = [np.interp(t_prev - tau, tt, cj) - np.interp(t_now - tau, tt, cj) for cj in c]
                ex, ey, ez = (mn - mr for mn, mr in zip(m_now, _rotate_by(neg_th, m_prev)))
                nx, ny, nz = neg_th  # a hard iron's residual (I − Exp(n))·b ≈ −n × b
                q = nx * nx + ny * ny + nz * nz
                terms[g] = (ex * ex + ey * ey + ez * ez, ny * ez - nz * ey, nz * ex - nx * ez, nx * ey - ny * ex,
                            q - nx * nx, q - ny * ny, q - nz * nz, -nx * ny, -nx * nz, -ny * nz)
            sums = np.cumsum(terms, axis=2) + self.sums[:, :, None]
            cost = _min_over_hard_iron(sums).T  # (block, grid)
            j = np.clip(np.argmin(cost, axis=1), 1, len(grid) - 2)
            r = np.arange(len(ib))
            c0, c1, c2 = cost[r, j - 1], cost[r, j], cost[r, j + 1]
            den = c0 - 2 * c1 + c2
            off = np.where(den > 0, 0.5 * (c0 - c2) / np.where(den > 0, den, 1.0), 0.0)
            eb = grid[j] + np.clip(off, -1, 1) * (grid[1] - grid[0])
            eb[: max(self.MIN_FAST - 1 - self.n_fast, 0)] = 0.0  # 0 until MIN_FAST fast samples
            est[s0:s0 + len(ib)] = eb
            self.sums = sums[:, :, -1].copy()
            self.n_fast += len(ib)
        # each sample gets the estimate of the last fast sample at or before it
        out[:] = self.last
        if len(i):
            last = np.searchsorted(i, np.arange(lo, hi), side="right") - 1
            out[last >= 0] = est[last[last >= 0]]
            self.last = float(est[-1])
        self.done = upto
        return out


class MagSupervisor:
    """The online modes' magnetic-disturbance decisions, keyframe by keyframe in time order (after
    VQF's state machine, Laidig & Seel 2022): a field is used while its norm and dip agree with the
    reference (``mag_gate_norm``, ``mag_gate_dip_rad``) and have agreed for ``min_undisturbed_s``;
    the reference follows an undisturbed field slowly (τ = ``ref_tau_s``); a new field that stays
    consistent for ``new_field_s`` of motion faster than ``new_min_gyr_rad_s`` becomes the
    reference (a homogeneous field moved into; a body-fixed magnet's field changes with the
    orientation and never does). The reference starts from the rest window. With a look-ahead
    (fixed-lag), a keyframe is also refused when the norm leaves the gate within
    ``min_undisturbed_s`` after it (the onset of a disturbance, seen before it is reached)."""

    def __init__(self, p, ref_norm: float, ref_dip: float, min_undisturbed_s: float = 0.5,
                 ref_tau_s: float = 20.0, new_field_s: float = 20.0, new_min_gyr_rad_s: float = np.radians(20)):
        self.th_n, self.th_d = float(p.mag_gate_norm or np.inf), float(p.mag_gate_dip_rad or np.inf)
        self.ref_n, self.ref_d = float(ref_norm), float(ref_dip)
        self.ref_first = (self.ref_n, self.ref_d)  # the rest window's
        self.cand_n, self.cand_d, self.cand_T = self.ref_n, self.ref_d, 0.0
        self.undist_T = np.inf
        self.min_undist, self.tau, self.new_T, self.new_w = min_undisturbed_s, ref_tau_s, new_field_s, new_min_gyr_rad_s
        self.t_last = None
        self.accepted: list[tuple[float, float, float]] = []  # (t, norm, dip) of new references

    def _agrees(self, n, d, ref_n, ref_d) -> bool:
        return abs(n / ref_n - 1.0) <= self.th_n and abs(d - ref_d) <= self.th_d

    def heading_sigma(self, norm: float, dip: float, gain: float) -> float:
        """The heading σ (rad) of a disturbance the gate lets through: the field's departure from
        the nearest reference in norm and in dip (µT: ``|m|·Δdip`` for the dip), over the horizontal field,
        times ``gain`` — a disturbance that moves the norm or the dip by this much may turn the
        horizontal direction by as much, and that part is unseen. Call before :meth:`step` (the
        reference this sample is judged against).

        The one σ rule: this term, like the online calibration's own
        (:meth:`~fgfusion.graph.iron_online.OnlineIron.heading_sigma_extra`), is *added* to the factor's
        σ (:meth:`~fgfusion.graph.builder.GraphBuilder.mag_factors`), not in quadrature —
        measured on BROAD's 22 trials: fg-isam2 1.750° added vs 1.760° in quadrature, fg-fixed-lag
        1.573° vs 1.589° (each trial moves by up to 0.2° either way)."""
        if not gain:
            return 0.0
        # against every field found homogeneous so far (the rest's, each accepted new one): a field
        # back to one of them is not disturbed. Not the current reference: it creeps (τ ref_tau_s)
        # towards any field under the gates, so a different field met where the board is moved
        # (BROAD 10, 15: +8 %, its direction ~3° off) had its σ back to the floor within ~30 s and
        # pulled the heading (fg-fixed-lag 15: 2.69 -> 1.77°, docs/smoother.md)
        refs = [self.ref_first] + [(n, d) for _, n, d in self.accepted]
        seen = min(np.hypot(norm - n, norm * (dip - d)) for n, d in refs)
        return float(gain * seen / max(norm * np.cos(dip), 1e-12))

    def step(self, t: float, norm: float, dip: float, gyr_norm: float, ahead_norms=()) -> bool:
        dt = 0.0 if self.t_last is None else max(t - self.t_last, 0.0)
        self.t_last = t
        k = min(dt / self.tau, 1.0)
        if self._agrees(norm, dip, self.ref_n, self.ref_d):
            self.undist_T += dt
            if self.undist_T >= self.min_undist:
                self.ref_n += k * (norm - self.ref_n)
                self.ref_d += k * (dip - self.ref_d)
        else:
            self.undist_T = 0.0
        disturbed = self.undist_T < self.min_undist
        if self._agrees(norm, dip, self.cand_n, self.cand_d):
            if gyr_norm >= self.new_w:
                self.cand_T += dt
            self.cand_n += k * (norm - self.cand_n)
            self.cand_d += k * (dip - self.cand_d)
            if disturbed and self.cand_T >= self.new_T:
                self.ref_n, self.ref_d = self.cand_n, self.cand_d
                self.undist_T = self.min_undist
                disturbed = False
                self.accepted.append((t, self.ref_n, self.ref_d))
        else:
            self.cand_n, self.cand_d, self.cand_T = norm, dip, 0.0
        # (in plain floats: the online modes pass the few norms ahead, or their two extremes)
        if any(abs(float(n) / self.ref_n - 1.0) > self.th_n for n in ahead_norms):
            return False
        return not disturbed
