"""The online modes' hard and soft iron (issue 30 item 5; graph/iron.OnlineIron): a causal
recursive calibration where the raw field is refused, with its own regime decision, feeding
fg-isam2 / fg-fixed-lag's heading factors — no calibration given.

On BROAD's attached-magnet trials (the magnet comes at rest, ~40 s, and goes at ~100 s of the
motion) it recovers the magnet's offset found offline and cuts fg-isam2's error; it reads no
sample after the one it decides (the recording cut after it takes the calibration in use gives
the same estimates before the cut); a clean recording never takes one in use (the plain result)."""

from __future__ import annotations

import numpy as np
import pytest

from fgfusion import datasets, estimators, metrics
from fgfusion import rotations as rot
from fgfusion.bench import cut_sequence, future_cut_change

BROAD33 = ("broad", "33_disturbed_attached_magnet_2cm.hdf5")
BROAD35 = ("broad", "35_disturbed_attached_magnet_4cm.hdf5")


def _total(track, seq):
    return metrics.score(track, seq.truth, seq.meta["score_mask"]).total_rmse_deg


@pytest.fixture(scope="module")
def broad33(data):
    from fgfusion.io.broad import load
    return cut_sequence(load(data(*BROAD33))[0], 80.0)  # the rest, the magnet, 35 s of motion with it


@pytest.mark.parametrize("method", ["fg-isam2", "fg-fixed-lag"])
def test_the_online_calibration_reads_no_future_sample(broad33, method):
    seq = broad33
    whole = estimators.run(method, seq, full=True)
    mc = whole.track.mag_calibration
    assert mc["applied"] == "estimated online", mc
    t_use = mc["in_use_from_s"]
    assert 45.0 < t_use < 75.0  # found during the motion, before the cut below
    # cut right after the magnet comes (the episode starts) and right after the calibration is in use
    for t_cut in (40.7, t_use + 0.3):
        d, full = future_cut_change(method, seq, t_cut)
        # round-off only (iSAM2's elimination over a shorter graph: 1.7e-6° at 40.7 s, the plain
        # online graph's own; a look-ahead would be degrees: the calibration moves the heading by ~1°)
        assert d <= 1e-5, (method, t_cut, d)


def test_the_online_calibration_finds_the_magnet_and_pays(data):
    """BROAD 35 (a magnet 4 cm from the sensor): the hard iron within 1 µT of the offline attitude
    fit over the whole recording (fgfusion calibrate --mag: (0.76, 0.20, −8.59) µT), and fg-isam2's
    error against the truth (the motion capture) down by more than half (2.62° -> 0.90°)."""
    from fgfusion.graph.imu_only import calibrate_sequence
    from fgfusion.io.broad import load
    seq = load(data(*BROAD35))[0]
    res = estimators.run("fg-isam2", seq, full=True)
    off = estimators.run("fg-isam2", seq, online_mag_calibration="off")
    mc = res.mag_calibration
    assert mc["applied"] == "estimated online"
    offline = calibrate_sequence(seq)
    assert np.abs(np.array(mc["hard_iron_uT"]) - offline.hard_iron_uT).max() < 1.0, (mc["hard_iron_uT"],
                                                                                     offline.hard_iron_uT)
    e_on, e_off = _total(res.track, seq), _total(off, seq)
    assert e_on < 0.5 * e_off, (e_on, e_off)
    assert res.params.online_mag_calibration == "auto"


def test_a_clean_recording_takes_no_calibration_in_use():
    seq = datasets.load("sim:random", duration_s=60.0)[0]
    res = estimators.run("fg-isam2", seq, full=True)
    off = estimators.run("fg-isam2", seq, online_mag_calibration="off")
    assert res.mag_calibration["applied"] == "none"
    assert np.max(rot.angle_between(res.track.quat_wxyz, off.quat_wxyz)) < 1e-6  # rad: the plain result


def test_online_mag_calibration_is_checked():
    seq = datasets.load("sim:random", duration_s=5.0)[0]
    with pytest.raises(ValueError, match="online_mag_calibration"):
        estimators.run("fg-isam2", seq, online_mag_calibration="on")
