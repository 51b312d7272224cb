"""``fgfusion tune``: grids as BROAD's example code spells them, TAGP/TOPT as its paper defines
them, checked against BROAD's own grid results (reference_results/results_*.mat) on slices."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.io as sio

from fgfusion import cli, tune
from fgfusion.datapath import data_path

DATA = data_path()
BROAD = DATA / "broad"
REFS = BROAD / "reference_results"
needs_broad = pytest.mark.needs_data(REFS / "results_mahony.mat")


def _ref(method):
    """The reference read with scipy alone (not through our reader)."""
    r = sio.loadmat(REFS / f"results_{method}.mat", squeeze_me=True)
    return r


def test_parse_grid_matches_broad_arange():
    g = tune.parse_grid("beta=0.01:0.30:0.01")
    assert g["beta"] == list(np.round(np.arange(0.01, 0.300001, 0.01), 8))
    g = tune.parse_grid("k_p=0.02:2:0.02,k_i=0:0.004:0.0001")
    assert len(g["k_p"]) == 100 and len(g["k_i"]) == 41
    assert g["k_p"] == list(np.round(np.arange(0.02, 2.000001, 0.02), 8))
    assert g["k_i"] == list(np.round(np.arange(0.0, 0.0040001, 0.0001), 8))
    assert tune.parse_grid("n=1:6:2") == {"n": [1, 3, 5]}  # integers stay integers, STOP off-grid
    assert tune.parse_grid("a=0.5,mode=qr/cholesky,flag=true/false") == {
        "a": [0.5], "mode": ["qr", "cholesky"], "flag": [True, False]}
    pts = tune.grid_points({"x": [1, 2], "y": [10, 20, 30]})
    assert pts[:4] == [{"x": 1, "y": 10}, {"x": 1, "y": 20}, {"x": 1, "y": 30}, {"x": 2, "y": 10}]


@needs_broad
def test_parse_grid_matches_the_reference_files_values():
    r = _ref("mahony")
    g = tune.parse_grid("k_p=0.02:2:0.02,k_i=0:0.004:0.0001")
    np.testing.assert_array_equal(g["k_p"], np.asarray(r["param_values"]["Kp"].item(), float))
    np.testing.assert_array_equal(g["k_i"], np.asarray(r["param_values"]["Ki"].item(), float))


@pytest.mark.parametrize("text, match", [
    ("beta=0.3:0.1:0.01", "beta.*STOP >= START"), ("beta=0.1:0.3", "beta.*START:STOP:STEP"),
    ("beta", "expected NAME="), ("beta=0.1:x:0.1", "beta.*numbers"), ("b=1,b=2", "'b' given twice"),
    ("beta=0:1:0", "STEP > 0"),
])
def test_parse_grid_errors_name_the_field(text, match):
    with pytest.raises(ValueError, match=match):
        tune.parse_grid(text)


def test_split_half_alternates_and_prefixes_select():
    names = ["07_b", "01_a", "15_d", "10_c", "24_e"]
    dev, held = tune.split_sequences(names, "half")
    assert dev == ["01_a", "10_c", "24_e"] and held == ["07_b", "15_d"]
    assert tune.split_sequences(names, "other-half") == (held, dev)
    assert tune.split_sequences(names, "01+15") == (["01_a", "15_d"], ["07_b", "10_c", "24_e"])
    with pytest.raises(ValueError, match="99 match no sequence"):
        tune.split_sequences(names, "01+99")
    with pytest.raises(ValueError, match="both parts"):
        tune.split_sequences(names, "0+1+2")


@needs_broad
def test_madgwick_grid_slice_reproduces_reference_and_its_tagp():
    trials = "07+15+28+32"
    grid = tune.parse_grid("beta=0.02:0.30:0.04")
    res = tune.tune("madgwick", [f"broad:{BROAD}:trials={trials}"], grid, progress=False)
    comp = tune.compare_reference(res, REFS / "results_madgwick.mat")
    assert comp["cells"] == 4 * 8 * 3 and comp["worst_abs_diff_deg"] < 0.05
    # TAGP and TOPT recomputed here from the reference file alone, restricted to these trials
    r = _ref("madgwick")
    betas = np.asarray(r["param_values"]["beta"].item(), float)
    cols = [int(np.flatnonzero(np.isclose(betas, b))[0]) for b in grid["beta"]]
    tot = np.array([np.asarray(r["total_rmse_deg"][f"trial_{n}"].item(), float)[cols] for n in res.sequences])
    assert res.tagp()["params"] == {"beta": grid["beta"][int(np.argmin(tot.mean(axis=0)))]}
    assert comp["same_tagp"]
    topt = res.topt()
    for i, n in enumerate(res.sequences):
        assert topt[n]["params"] == {"beta": grid["beta"][int(np.argmin(tot[i]))]}, n
        assert topt[n]["total_rmse_deg"] == pytest.approx(tot[i].min(), abs=0.05)


@needs_broad
def test_cli_tune_mahony_slice_json_and_split(tmp_path, capsys):
    out = tmp_path / "t.json"
    spec = f"broad:{BROAD}:trials=02+07+21+28"
    rc = cli.main(["tune", "mahony", "--dataset", spec, "--grid", "k_p=0.26:1.46:0.6,k_i=0:0.004:0.002",
                   "--split", "half", "--json", str(out), "--reference", str(REFS / "results_mahony.mat")])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "TAGP over the 2 development sequences" in text and "held out (2 sequences)" in text
    assert "worst |difference|" in text
    d = json.loads(out.read_text())
    assert len(d["grid"]) == 4 * 3 * 3
    assert set(d["grid"][0]) >= {"sequence", "params", "total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg"}
    assert set(d["grid"][0]["params"]) == {"k_p", "k_i"}
    assert d["reference_comparison"]["worst_abs_diff_deg"] < 0.05
    dev, held = d["split"]["development"], d["split"]["held_out"]
    assert dev == ["02_undisturbed_slow_rotation_B", "21_undisturbed_fast_combined"]
    # the TAGP is chosen on the development trials only, and scored on the held-out ones
    def mean_at(params, names):
        return np.mean([g["total_rmse_deg"] for g in d["grid"] if g["params"] == params and g["sequence"] in names])
    points = [dict(p) for p in {tuple(sorted(g["params"].items())) for g in d["grid"]}]
    best_dev = min(points, key=lambda p: mean_at(p, dev))
    assert d["tagp"]["params"] == best_dev
    assert d["tagp"]["mean_total_rmse_deg"] == pytest.approx(mean_at(best_dev, dev), abs=1e-9)
    assert d["split"]["held_out_mean_total_rmse_deg"] == pytest.approx(mean_at(best_dev, held), abs=1e-9)
    assert d["split"]["held_out_best"]["mean_total_rmse_deg"] <= d["split"]["held_out_mean_total_rmse_deg"]
    assert set(d["topt"]) == set(dev + held)


def test_cli_tune_bad_input_is_one_line(capsys):
    rc = cli.main(["tune", "madgwick", "--dataset", "sim:thesis", "--grid", "beta=0.3:0.1:0.1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "beta" in err
    rc = cli.main(["tune", "madgwick", "--dataset", "sim:thesis", "--grid", "gain=0.1:0.2:0.1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "unknown parameter(s) gain" in err and "beta" in err


@needs_broad
def test_mahony_tagp_on_all_22_trials_is_the_references():
    # BROAD's own TAGP restricted to the 22 trials here (from the reference file alone, over the
    # whole 100 x 41 grid) is k_p=0.64, k_i=0.0012, with neighbours within 0.003°: our grid must
    # pick the same point among it and its neighbours (198 runs; the whole grid, 90 200 runs,
    # is benchmarks/bench_tune_broad.py)
    r = _ref("mahony")
    kp = np.asarray(r["param_values"]["Kp"].item(), float)
    ki = np.asarray(r["param_values"]["Ki"].item(), float)
    grid = {"k_p": [0.62, 0.64, 0.66], "k_i": [0.0011, 0.0012, 0.0013]}
    res = tune.tune("mahony", [f"broad:{BROAD}"], grid, progress=False)
    assert len(res.sequences) == 22
    ref = np.array([np.asarray(r["total_rmse_deg"][f"trial_{n}"].item(), float) for n in res.sequences])
    a, b = np.unravel_index(np.argmin(ref.mean(axis=0)), ref.shape[1:])
    assert (kp[a], ki[b]) == pytest.approx((0.64, 0.0012))
    comp = tune.compare_reference(res, REFS / "results_mahony.mat")
    assert comp["cells"] == 22 * 9 * 3 and comp["worst_abs_diff_deg"] < 0.05
    t = res.tagp()
    assert t["params"] == pytest.approx({"k_p": 0.64, "k_i": 0.0012}) and comp["same_tagp"]
    assert t["mean_total_rmse_deg"] == pytest.approx(ref.mean(axis=0)[a, b], abs=0.005)
