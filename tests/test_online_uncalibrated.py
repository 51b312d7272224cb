"""An online mode on a magnetometer with an iron on the board from the start and no calibration
given (sim:thesis, 30 µT hard iron; profile real). The rest's field holds the iron, so neither the
disturbance supervisor nor the Earth-referenced online calibration can tell; the online calibration
with the Earth's field unknown (graph/iron_online.OnlineIron: a sphere fit of the calibrated norm, the
attitudes' tilt tying the dip) calibrates it once the board has turned enough, and the heading
follows the calibrated field from then on — before it the iron is not observable causally (the
first ~33 s of sim:thesis rest or roll about the iron's own axis: the raw field is then an Earth
field of its own). Where no calibration pays the run says so (offline at its end, live from what
has arrived)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from fgfusion import datasets, estimators, metrics
from fgfusion.bench import cut_sequence

TRUE_IRON = np.array([30.0, 0.0, 0.0])


def _run(method, seq, caplog):
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        r = estimators.run(method, seq, full=True, profile="real")
    return r, [rec.getMessage() for rec in caplog.records if "calibrate --mag" in rec.getMessage()]


@pytest.fixture(scope="module")
def iron_seq():
    return datasets.load("sim:thesis", mag_hard_iron_uT=tuple(TRUE_IRON))[0]


@pytest.fixture(scope="module")
def batch(iron_seq):
    return estimators.run("fg-batch", iron_seq, full=True, profile="real")


@pytest.mark.parametrize("method", ["fg-isam2", "fg-fixed-lag"])
def test_an_iron_on_the_board_from_the_start_is_calibrated_online(iron_seq, batch, method, caplog):
    """On the old code the online modes were 65.6° / ~63° off throughout (the raw field's heading)
    and said so; now the iron is found at ~49 s (50 keyframes of rows, σ of the hard iron ≤ 1 µT)
    and from 2 s later the estimate is within a degree of fg-batch's."""
    seq = iron_seq
    r, warned = _run(method, seq, caplog)
    cal = r.mag_calibration
    assert cal["applied"] == "estimated online" and cal["from_start"], cal
    assert not warned and "warning" not in cal
    np.testing.assert_allclose(cal["hard_iron_uT"], TRUE_IRON, atol=1.0)
    m_true = seq.meta["sim"]["mag_field_nav_uT"]
    assert cal["field_uT"] == pytest.approx(np.linalg.norm(m_true), rel=0.01)
    assert cal["dip_deg"] == pytest.approx(np.degrees(np.arcsin(m_true[2] / np.linalg.norm(m_true))), abs=0.5)
    t = seq.truth.t - seq.truth.t[0]
    assert cal["in_use_from_s"] < 52.0
    after = t >= cal["in_use_from_s"] + 2.0
    online = metrics.score(r.track, seq.truth, mask=after).total_rmse_deg
    offline = metrics.score(batch.track, seq.truth, mask=after).total_rmse_deg
    assert online < offline + 1.0, (online, offline)
    # the graph kept its heading frame (the raw field's at the start): the records are turned back by it
    assert abs(cal["heading_turn_deg"]) > 30.0


def test_a_hard_and_soft_iron_from_the_start_is_calibrated_online(caplog):
    """A soft iron (±4 % scales, 2 % cross terms) with the hard iron: the heading after the calibration
    within a couple of degrees of fg-batch's (the old code: tens of degrees off)."""
    S = (1.04, 0.02, 0.0, 0.02, 0.96, 0.01, 0.0, 0.01, 1.0)
    seq = datasets.load("sim:thesis", mag_hard_iron_uT=(20.0, -10.0, 15.0), mag_soft_iron=S)[0]
    r, _ = _run("fg-isam2", seq, caplog)
    b = estimators.run("fg-batch", seq, full=True, profile="real")
    cal = r.mag_calibration
    assert cal["applied"] == "estimated online" and cal["from_start"], cal
    t = seq.truth.t - seq.truth.t[0]
    after = t >= cal["in_use_from_s"] + 2.0
    online = metrics.score(r.track, seq.truth, mask=after).total_rmse_deg
    offline = metrics.score(b.track, seq.truth, mask=after).total_rmse_deg
    assert online < offline + 2.0, (online, offline)


def test_an_iron_not_yet_observable_online_is_said(iron_seq, caplog):
    """Cut at 42 s the board has turned too little (the hard iron's σ ~2 µT): no calibration pays,
    the heading is the raw field's (tens of degrees off) and the run says so, naming the remedies;
    fg-batch, which the warning names, estimates the iron jointly on the same samples."""
    seq = cut_sequence(iron_seq, 42.0)
    r, warned = _run("fg-isam2", seq, caplog)
    assert r.mag_calibration["applied"] == "none"
    assert len(warned) == 1 and "norm varies by" in warned[0]
    assert r.mag_calibration["warning"] == warned[0]
    assert r.mag_calibration["raw_norm_spread_pct"] > 3.0
    assert metrics.score(r.track, seq.truth).total_rmse_deg > 20.0


def test_a_clean_magnetometer_online_is_not_warned(caplog):
    seq = datasets.load("sim:thesis")[0]
    r, warned = _run("fg-isam2", seq, caplog)
    assert not warned and "warning" not in r.mag_calibration
    assert r.mag_calibration["applied"] == "none"  # (nothing to calibrate: not worth trying)
    assert metrics.score(r.track, seq.truth).total_rmse_deg < 2.0


def test_the_warning_says_when_the_online_calibration_was_off(iron_seq, caplog):
    """With ``online_mag_calibration="off"`` nothing could calibrate the iron: the warning says that,
    not "too little turning" (the old text said "an iron on the board from the start, which it
    cannot see" in every case)."""
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        r = estimators.run("fg-isam2", iron_seq, full=True, profile="real", online_mag_calibration="off")
    assert "online calibration is off" in r.mag_calibration["warning"]


@pytest.mark.parametrize("method", ["fg-isam2"])
def test_the_calibration_from_the_start_reads_no_future_sample(iron_seq, method):
    """Cut 3 s after the iron is found (at 46 s): the estimates up to the cut are those of the whole
    recording — the fit, the frame turn and the records that carry it are causal (1.9e-13°).
    (fg-fixed-lag on this cut fails in GTSAM, on the old code too: an indeterminate system at the
    SLAM mount's key c0.)"""
    from dataclasses import replace

    from fgfusion.bench import future_cut_change

    def real(s):  # (profile "auto" reads a recording without the simulator's meta as "real")
        return replace(s, meta={k: v for k, v in s.meta.items() if k != "sim"})
    change, full = future_cut_change(method, iron_seq, 46.0, prep=real)
    assert full.mag_calibration["from_start"]
    assert change < 1e-6, change


def test_the_final_re_linearisation_keeps_the_online_calibrations_field(iron_seq):
    """``isam2_final_relinearize``: every linearised factor swapped for one at the final estimate
    (as the batch's outer loop). Where the run used the online calibration's field (here from 43 s:
    the iron on the board from the start, the raw field never used after), the old code rebuilt
    the heading factors on the raw field, the iron's, at the batch's gate: the final keyframes
    after it 0.53 -> 0.63° RMS against the truth. Now the factors the calibration decided are
    re-linearised as they were built (their field, their σ, the run's refusals): 0.555° (the rest
    are the batch's as before — final = batch, tests/test_graph_smoother.py — here the raw field's
    before 43 s at the batch's gate, not the supervisor's)."""
    from fgfusion.alignment import TrackInterpolator
    seq = iron_seq
    t0 = seq.truth.t[0]
    out = {}
    for relin in (False, True):
        r = estimators.run("fg-isam2", seq, full=True, profile="real", isam2_final_relinearize=relin)
        after = r.keyframe_t - t0 >= r.mag_calibration["in_use_from_s"] + 2.0
        err = np.degrees(metrics.total_error(r.final_keyframe_quat_wxyz, TrackInterpolator(seq.truth)(r.keyframe_t)))
        out[relin] = float(np.sqrt(np.mean(err[after] ** 2)))
    assert out[True] < out[False] + 0.05, out  # (old: 0.63 against 0.53; now 0.555)
