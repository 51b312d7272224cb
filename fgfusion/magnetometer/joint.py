"""Hard and soft iron estimated with the attitude by an attitude smoother (the batch graph's ``mag_calibration``).

The joint problem — attitudes X_k and the calibration (b, S) — is solved by alternating two exact
sub-problems (block-coordinate descent), instead of a Python ``CustomFactor`` on (X_k, b, S)
(~100× slower on the batch path, docs/conventions.md, facts):

1. the attitude graph without the magnetometer (gyro + gravity, and SLAM when present): tilt
   exact, heading from the gyro up to a constant and a slow drift;
2. the calibration given those attitudes (:func:`fgfusion.magnetometer.estimators.fit_attitude`: least squares on
   ``m_k = S·R_kᵀ·m_n + b`` with the field ``m_n`` and the attitude's heading drift estimated,
   weak priors on b and S, its covariance);
3. the full graph on the calibrated field; then 2 again on its attitudes (now with the heading
   from the magnetometer), and 3 again: ``mag_calibration_iterations`` rounds of 2–3.

The magnetometer factors stay heading-only (docs/conventions.md, facts), so the field's 3-D
residual informs the calibration and never roll or pitch. The calibration's covariance is
conditional on the attitudes (their errors show in the residuals and the correlation-time
inflation; it does not include the attitudes' own covariance).

Where it pays (``mag_calibration="auto"``): only when the field's norm varies over the moving
samples by more than ``MIN_NORM_SPREAD_PCT`` (a clean magnetometer's norm is constant to its
noise: nothing is then estimated and the graph is the plain one, at no cost), and the calibration
then is kept only if it makes the norm markedly more constant. A magnet attached to the board for
part of the recording (BROAD 32–36: on during the first part of the motion only): each sample
takes the raw or the calibrated field, whichever agrees with its reference norm (the clean rest's /
the fit's), decided over 1 s windows (:meth:`fgfusion.magnetometer.model.MagCalibration.apply`).

The smoother is the caller's (``smooth``: :func:`fgfusion.graph.smoother.smooth` passes itself), so
this package stays below the graph.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from ..types import Sequence
from .estimators import calibrate
from .model import MagCalibration, apply_to_sequence
from .regimes import moving_samples, norm_spread_pct

log = logging.getLogger(__name__)

MIN_NORM_SPREAD_PCT = 3.0   # below: a clean magnetometer (BROAD's undisturbed trials: ~1 %)
MIN_IMPROVEMENT = 0.5       # the calibrated norm spread must be at most this fraction of the raw


def regime_calibrated(seq: Sequence, cal: MagCalibration) -> tuple[Sequence, float]:
    """``seq`` with the calibration applied (where it fits, with two regimes); and the fraction."""
    # the caller decided; the batch smoother reads the whole recording: the smoothed regimes
    out = apply_to_sequence(seq, cal, only_if_pays=False, decision="smoothed")
    frac = float(np.mean(np.any(out.imu.mag != seq.imu.mag, axis=1)))
    return out, frac


def smooth_calibrated(sequence: Sequence, params, mode: str, smooth):
    """:func:`fgfusion.graph.smoother.smooth` with the magnetometer calibrated jointly (module doc);
    the result's ``info["mag_calibration"]`` holds the estimate, its σ and covariance, and why it
    was or was not applied."""
    plain = replace(params, mag_calibration="off")
    moving = moving_samples(sequence.imu)
    spread = norm_spread_pct(sequence.imu.mag[moving] if moving.sum() > 200 else sequence.imu.mag)
    info = {"raw_norm_spread_pct": spread}
    if params.mag_calibration == "auto" and spread < MIN_NORM_SPREAD_PCT:
        res = smooth(sequence, plain, mode)
        res.info["mag_calibration"] = {**info, "applied": False,
                                       "reason": f"clean: the field's norm varies by {spread:.2f} % "
                                                 f"(< {MIN_NORM_SPREAD_PCT} %)"}
        return res
    att = smooth(sequence, replace(plain, use_mag=False, covariance=False), mode).track
    cal = calibrate(sequence, method="attitude", attitude=att)
    rounds = [cal.fit.get("residual_rms_uT")]
    if params.mag_calibration == "auto" and not (
            cal.fit["norm_spread_cal_pct"] <= MIN_IMPROVEMENT * cal.fit["norm_spread_raw_pct"]):
        res = smooth(sequence, plain, mode)
        res.info["mag_calibration"] = {**info, "applied": False, "estimate": cal.to_dict(),
                                       "reason": f"no better: the calibration leaves the norm spread at "
                                                 f"{cal.fit['norm_spread_cal_pct']:.2f} % (raw "
                                                 f"{cal.fit['norm_spread_raw_pct']:.2f} %)"}
        return res
    seq_cal, frac = regime_calibrated(sequence, cal)
    for _ in range(max(0, int(params.mag_calibration_iterations) - 1)):
        att = smooth(seq_cal, replace(plain, covariance=False), mode).track
        cal = calibrate(sequence, method="attitude", attitude=att)
        rounds.append(cal.fit.get("residual_rms_uT"))
        seq_cal, frac = regime_calibrated(sequence, cal)
    res = smooth(seq_cal, plain, mode)
    log.info("%s: magnetometer calibrated with the attitude: b = %s uT, %.0f %% of the samples",
             sequence.name, np.round(cal.hard_iron_uT, 2).tolist(), 100 * frac)
    res.info["mag_calibration"] = {**info, "applied": True, "estimate": cal.to_dict(),
                                   "hard_iron_uT": cal.hard_iron_uT.tolist(), "soft_iron": cal.soft_iron.tolist(),
                                   "sigma": cal.sigma.tolist(), "cov": cal.cov.tolist(),
                                   "calibrated_fraction": frac, "residual_rms_uT_per_round": rounds}
    return res
