"""An online mode on a magnetometer with an iron on the board from the start and no calibration:
the rest's reference field already holds the iron, so neither the disturbance supervisor nor the
online calibration (fitted against that reference) can tell, and the heading follows the raw field
(sim:thesis, 30 µT hard iron: fg-isam2 ~65° off, VQF ~61°). The run must say so; fg-batch, which the
warning names, estimates the iron jointly and tracks the truth."""

from __future__ import annotations

import logging

from fgfusion import datasets, estimators, metrics


def _run(method, seq, caplog):
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="fgfusion.graph.smoother"):
        r = estimators.run(method, seq, full=True, profile="real")
    return r, [rec.getMessage() for rec in caplog.records if "calibrate --mag" in rec.getMessage()]


def test_an_uncalibrated_iron_online_is_said_and_the_advice_holds(caplog):
    seq = datasets.load("sim:thesis", mag_hard_iron_uT=(30.0, 0.0, 0.0))[0]
    r, warned = _run("fg-isam2", seq, caplog)
    assert r.mag_calibration["applied"] == "none"
    assert len(warned) == 1 and "norm varies by" in warned[0]
    assert r.mag_calibration["warning"] == warned[0]
    assert r.mag_calibration["raw_norm_spread_pct"] > 5.0
    # what the warning says is true: the heading is tens of degrees off ...
    assert metrics.score(r.track, seq.truth).total_rmse_deg > 20.0
    # ... and the advice holds: fg-batch calibrates the iron jointly
    b, warned_b = _run("fg-batch", seq, caplog)
    assert not warned_b and b.mag_calibration["applied"] == "estimated"
    assert metrics.score(b.track, seq.truth).total_rmse_deg < 1.0


def test_a_clean_magnetometer_online_is_not_warned(caplog):
    seq = datasets.load("sim:thesis")[0]
    r, warned = _run("fg-isam2", seq, caplog)
    assert not warned and "warning" not in r.mag_calibration
    assert metrics.score(r.track, seq.truth).total_rmse_deg < 2.0
