"""The magnetometer's regime decisions: where the sensor moves (:func:`moving_samples`), how constant
the field's norm is (:func:`norm_spread_pct`), and which samples hold the calibrated regime (iron on
the board) or the raw one (:func:`regimes`, a two-state Viterbi segmentation). Pure functions of
arrays (numpy only): the model, the estimators and the joint calibration use them."""

from __future__ import annotations

import numpy as np

from ..types import ImuData

__all__ = ["DIP_SIGMA_RAD", "MISMATCH_CLIP", "NORM_SIGMA", "REGIME_DECISIONS", "field_mismatch", "moving_samples",
           "moving_norm_spread_pct", "norm_spread_pct", "regimes", "window_mean"]


def norm_spread_pct(m: np.ndarray) -> float:
    """The spread of the field's norm over samples (N, 3): its standard deviation, % of its mean."""
    n = np.linalg.norm(m, axis=1)
    return float(100.0 * np.std(n) / max(np.mean(n), 1e-12))


def moving_samples(imu: ImuData, *, min_rate_deg_s: float = 5.0, window_s: float = 1.0) -> np.ndarray:
    """True where the sensor turns (the gyro's rate, less its median, averaged over ``window_s``,
    above ``min_rate_deg_s``): a rest repeats one orientation many times and tells a calibration
    nothing more, while its count would weigh on a robust fit (e.g. BROAD's attached-magnet trials:
    the magnet is on the board during the motion only)."""
    w = np.linalg.norm(imu.gyr - np.median(imu.gyr, axis=0), axis=1)
    n = max(1, int(round(window_s * imu.rate_hz))) if len(imu) > 1 else 1
    c = np.concatenate([[0.0], np.cumsum(w)])
    i = np.arange(len(w))
    a, b = np.maximum(i - n // 2, 0), np.minimum(i + n // 2 + 1, len(w))
    return (c[b] - c[a]) / (b - a) > np.radians(min_rate_deg_s)


def moving_norm_spread_pct(imu: ImuData, measured: np.ndarray) -> float:
    """The field's norm spread (:func:`norm_spread_pct`) over the ``measured`` samples where the
    sensor turns (all measured ones when fewer than 200 turn): what the "worth trying" rule
    (:func:`fgfusion.magnetometer.model.worth_trying`) is judged on."""
    moving = moving_samples(imu) & measured
    return norm_spread_pct(imu.mag[moving] if moving.sum() > 200 else imu.mag[measured])


def measured_mag(imu: ImuData) -> np.ndarray:
    """True where the magnetometer measured: the sample measured (``mask``), the magnetometer too
    (``mag_mask``: a slower magnetometer's rows between its samples hold the loader's
    interpolations — chords of the turning field, shorter than it), and not a zero row."""
    ok = imu.mag.any(axis=1)
    if imu.mask is not None:
        ok &= imu.mask
    if imu.mag_mask is not None:
        ok &= imu.mag_mask
    return ok


REGIME_DECISIONS = ("forward", "smoothed")
NORM_SIGMA = 0.02                # a field's norm mismatch scale (relative)
DIP_SIGMA_RAD = np.radians(2.0)  # its dip mismatch scale
MISMATCH_CLIP = 25.0             # each term's cap: a passing disturbance fits neither regime


def field_mismatch(norm, ref_norm: float, dip_err_rad=None, sigma: float = NORM_SIGMA,
                   dip_sigma_rad: float = DIP_SIGMA_RAD):
    """A field's mismatch with a reference field (the regime decisions' cost: :func:`regimes`, and
    the online calibration's forward pass, :class:`fgfusion.graph.iron_online.OnlineIron`): its norm's
    ``((|m|/ref − 1)/σ)²`` and, where given, its dip error's ``(Δdip/dip_σ)²``, each clipped at
    :data:`MISMATCH_CLIP`. Scalars or arrays (elementwise)."""
    c = np.minimum(((norm / ref_norm - 1.0) / sigma) ** 2, MISMATCH_CLIP)
    if dip_err_rad is not None:
        c = c + np.minimum((dip_err_rad / dip_sigma_rad) ** 2, MISMATCH_CLIP)
    return c


def regimes(raw: np.ndarray, cal: np.ndarray, field_uT: float, raw_norm_uT: float, rate_hz: float | None,
            sigma: float = NORM_SIGMA, switch_s: float = 0.5, decision: str = "forward",
            dip_err_rad: tuple[np.ndarray, np.ndarray] | None = None, dip_sigma_rad: float = DIP_SIGMA_RAD) -> np.ndarray:
    """True where the calibrated regime holds (iron on the board), False where the raw one does:
    the two-state segmentation (Viterbi) of each sample's norm mismatch against either reference,
    ``((|m|/ref − 1)/σ)²`` clipped at 25 (a passing disturbance fits neither; :func:`field_mismatch`), with a switch
    costing ``switch_s`` seconds of a fully mismatched state — iron comes and goes rarely, and a
    per-sample choice would flip wherever the raw norm matches by chance (|m + b| = |m| for
    orientations with m·b = −|b|²/2).

    ``decision``: ``"forward"`` — each sample's regime as known when it arrives, the filtering
    pass (the state whose best path ends at the sample at the lower cost): causal, for what feeds
    an online method; a switch is taken once the new regime's evidence has paid for it (≤
    ``switch_s`` after it at a full mismatch). ``"smoothed"`` — the best path over the whole
    recording (a backtrack from the last sample: each sample decided from up to ~``switch_s``
    after it), for an offline use.

    ``dip_err_rad``: where the attitude is known (the graph), each sample's raw and calibrated
    field's dip less the Earth's (rad): their mismatch ``((dip err)/dip_sigma_rad)²``, clipped at
    25, adds to the norm's — the norm alone cannot tell the regimes apart where the raw norm
    matches by chance (BROAD 33 at the magnet's removal: the raw field passes, the calibrated
    one's norm still matches, its dip does not)."""
    if decision not in REGIME_DECISIONS:
        raise ValueError(f"decision: expected one of {', '.join(REGIME_DECISIONS)}, got {decision!r}")
    dip_raw, dip_cal = (None, None) if dip_err_rad is None else (np.asarray(d) for d in dip_err_rad)
    c_cal = field_mismatch(np.linalg.norm(cal, axis=1), field_uT, dip_cal, sigma, dip_sigma_rad)
    c_raw = field_mismatch(np.linalg.norm(raw, axis=1), raw_norm_uT, dip_raw, sigma, dip_sigma_rad)
    n = len(c_cal)
    pen = MISMATCH_CLIP * switch_s * (rate_hz or 1.0)
    back = np.zeros((n, 2), bool)  # True: came from the other state
    ahead = np.zeros(n, bool)      # the filtering decision: the calibrated path is the cheaper so far
    acc = np.array([c_raw[0], c_cal[0]])
    ahead[0] = acc[1] < acc[0]
    for i in range(1, n):  # 2 states: a short loop of scalars
        stay0, sw0 = acc[0], acc[1] + pen
        stay1, sw1 = acc[1], acc[0] + pen
        back[i, 0], back[i, 1] = sw0 < stay0, sw1 < stay1
        acc = np.array([min(stay0, sw0) + c_raw[i], min(stay1, sw1) + c_cal[i]])
        ahead[i] = acc[1] < acc[0]
    if decision == "forward":
        return ahead
    state = np.zeros(n, bool)
    s_ = int(acc[1] < acc[0])
    for i in range(n - 1, -1, -1):
        state[i] = bool(s_)
        if back[i, s_]:
            s_ = 1 - s_
    return state


def window_mean(x: np.ndarray, rate_hz: float, window_s: float = 1.0) -> np.ndarray:
    """The mean of ``x`` over a centred window of ``window_s`` (shortened at the ends)."""
    n = max(1, int(round(window_s * rate_hz)))
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(len(x))
    a, b = np.maximum(i - n // 2, 0), np.minimum(i + n // 2 + 1, len(x))
    return (c[b] - c[a]) / (b - a)
