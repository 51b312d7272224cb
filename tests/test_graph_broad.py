"""The smoother on real data (BROAD): accurate against the optical truth, next to VQF offline
measured in the same process, with an honest covariance, and the "real" profile chosen by itself.

Trials: 15 (fast translation: linear accelerations up to ~2 g) and 32 (a magnet attached 1 cm from
the sensor: a body-fixed disturbance of the field, |m| 23–66 µT). Before the real profile
fg-batch scored 13° and 178° on them (docs/smoother.md).
"""


import numpy as np
import pytest

from fgfusion import datasets, estimators, metrics
from fgfusion.datapath import data_path
from fgfusion.graph import SmootherParams

BROAD = data_path("broad")

pytestmark = pytest.mark.needs_data(BROAD / "trials.json")


@pytest.fixture(scope="module")
def trials():
    return datasets.load(f"broad:{BROAD}", trials="15+32")


def test_profile_auto_is_real_on_broad_and_sim_on_the_simulator(trials):
    assert SmootherParams().resolved(trials[0]).profile == "real"
    assert SmootherParams().resolved(trials[0]).acc_offset == "none"  # BROAD's rest is not level
    from fgfusion.sim.thesis import simulate_thesis

    sim = simulate_thesis(seed=0)
    assert SmootherParams().resolved(sim).profile == "sim"
    # an explicit value wins over the profile's
    assert SmootherParams(gravity_window_s=0.0).resolved(trials[0]).gravity_window_s == 0.0


@pytest.mark.parametrize("idx", [0, 1])
def test_fg_batch_on_broad_against_truth_and_vqf_offline(trials, idx):
    pytest.importorskip("vqf")
    s = trials[idx]
    mask = s.meta["score_mask"]
    fg = metrics.score(estimators.run("fg-batch", s), s.truth, mask)
    vq = metrics.score(estimators.run("vqf-offline", s), s.truth, mask)
    # measured: 15: 0.97° (VQF offline 2.80°), 32: 0.72° (1.71°); inclination 0.67°, 0.48°
    assert fg.total_rmse_deg < 1.5, (s.name, fg.total_rmse_deg)
    assert fg.total_rmse_deg < 0.8 * vq.total_rmse_deg, (s.name, fg.total_rmse_deg, vq.total_rmse_deg)
    assert fg.inclination_rmse_deg < 1.0
    # the covariance is honest within a factor of a few (was 6e5 with the rest-window noise;
    # measured 1.3, 1.1)
    assert 0.5 < fg.nees_mean < 6.0, (s.name, fg.nees_mean)
    assert fg.samples > 0.5 * int(np.sum(mask))
