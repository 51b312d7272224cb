"""Entry points catch misuse with one-line messages naming what is wrong; the CLI keeps one line
for any error (a bug's traceback only with --debug); the registry gives the
smoother's whole result; every method starts from the same per-sequence facts."""

from dataclasses import replace

import numpy as np
import pytest

from fgfusion import bench, cli, estimators, sequence_setup
from fgfusion.graph import SmootherParams
from fgfusion.sim.thesis import simulate_thesis
from fgfusion.types import ImuData, Sequence


@pytest.fixture(scope="module")
def seq():
    return simulate_thesis(seed=0, duration_s=12.0)


def test_run_with_swapped_arguments_says_so_in_one_line(seq):
    with pytest.raises(TypeError, match=r"name must be a method name \(str\), got Sequence \(arguments swapped"):
        estimators.run(seq, "ahrs-ekf")
    with pytest.raises(TypeError, match="sequence must be a fgfusion.types.Sequence, got str"):
        estimators.run("ahrs-ekf", "sim:thesis")
    try:
        estimators.run(seq, "ahrs-ekf")
    except TypeError as exc:
        assert len(str(exc).splitlines()) == 1 and len(str(exc)) < 200


def test_parameter_values_are_checked_naming_the_field(seq):
    with pytest.raises(ValueError, match=r"method ahrs-ekf: rest_s: expected a number"):
        estimators.run("ahrs-ekf", seq, rest_s="abc")
    with pytest.raises(ValueError, match=r"method ahrs-ekf-robust: init_bias"):
        estimators.run("ahrs-ekf-robust", seq, init_bias=3)
    with pytest.raises(ValueError, match=r"method fg-batch: keyframe_every: expected an integer or unset \(none\), got 'five'"):
        estimators.run("fg-batch", seq, keyframe_every="five")


@pytest.mark.parametrize("kw, field", [(dict(keyframe_every=0), "keyframe_every"),
                                       (dict(keyframe_every=2.5), "keyframe_every"),
                                       (dict(keyframe_every=True), "keyframe_every"),
                                       (dict(lag_s=-1.0), "lag_s"), (dict(bias_every_s=0.0), "bias_every_s"),
                                       (dict(use_mag="yes"), "use_mag"), (dict(rest_s=0.0), "rest_s"),
                                       (dict(gyro_sigma_rad_s="x"), "gyro_sigma_rad_s")])
def test_smoother_params_are_validated_at_construction(kw, field):
    with pytest.raises(ValueError, match=rf"^{field}: expected"):
        SmootherParams(**kw)


def test_smoother_params_accept_what_they_should():
    p = SmootherParams(keyframe_every=np.int64(3), lag_s=2, gyro_sigma_rad_s=np.float32(0.01))
    assert p.keyframe_every == 3 and p.lag_s == 2
    from dataclasses import replace
    with pytest.raises(ValueError, match="update_every"):
        replace(p, update_every=0)  # replace() builds a new one: validated too


def test_ignored_options_are_refused(seq):
    # rho is 4.10's, used by track-to-track fusion only
    for name in ("fuse-augmented", "fuse-mmse", "fuse-t2t-exact", "fuse-convex", "fuse-mtf"):
        with pytest.raises(ValueError, match=rf"method {name}: unknown parameter\(s\) rho"):
            estimators.run(name, seq, rho=0.3)


def test_run_bench_takes_names_pairs_or_a_list_string(seq):
    a = bench.run_bench([seq], ["slam", ("ahrs-ekf", {"noise": "thesis"})], progress=False)
    b = bench.run_bench(seq, "slam;ahrs-ekf:noise=thesis", progress=False)
    assert [r["method"] for r in a.rows] == [r["method"] for r in b.rows] == ["slam", "ahrs-ekf"]
    assert [r["total_rmse_deg"] for r in a.rows] == [r["total_rmse_deg"] for r in b.rows]
    # the per-sequence facts the methods started from are recorded with the run
    assert a.meta["setup"][seq.name] == {"rest_s": seq.meta["rest_s"], "acc_offset": "level",
                                         "declination_deg": seq.meta["mag_declination_deg"], "gravity_m_s2": 9.80665,
                                         "rest_calibration": "rest"}
    with pytest.raises(TypeError, match=r"methods\[0\]: expected a name or a \(name, params dict\) pair"):
        bench.run_bench([seq], [("ahrs-ekf", "noise=thesis")], progress=False)
    with pytest.raises(ValueError, match=r"methods\[1\]: unknown method 'ahrs_ekf'"):
        bench.run_bench([seq], ["slam", "ahrs_ekf"], progress=False)
    with pytest.raises(TypeError, match=r"sequences\[0\]: expected a Sequence, got str"):
        bench.run_bench(["sim:thesis"], ["slam"], progress=False)


def test_full_result_of_the_smoother_from_the_registry():
    seq = simulate_thesis(seed=0, duration_s=40.0)
    res = estimators.run("fg-batch", seq, full=True, keyframe_every=10, covariance=False)
    track = estimators.run("fg-batch", seq, keyframe_every=10, covariance=False)
    assert type(res).__name__ == "SmootherResult" and res.mode == "batch"
    np.testing.assert_array_equal(res.track.quat_wxyz, track.quat_wxyz)
    # what the track alone does not carry: the estimated mount against the simulator's true one
    from fgfusion import metrics
    from fgfusion.sim.thesis import nominal_q_imu_cam
    err = np.degrees(metrics.total_error(res.q_imu_cam_wxyz, nominal_q_imu_cam()))
    assert err < 2.0
    assert res.mag_declination_rad == pytest.approx(np.radians(seq.meta["mag_declination_deg"]))
    with pytest.raises(ValueError, match="method ahrs-ekf: no full result"):
        estimators.run("ahrs-ekf", seq, full=True)


def test_cli_one_line_for_user_mistakes(capsys, monkeypatch):
    assert cli.main(["run", "--dataset", "sim:thesis:duration_s=5", "--method", "fg-batch:keyframe_every=five"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "fgfusion: error: method fg-batch: keyframe_every: expected an integer or unset (none), got 'five'"



def test_cli_any_exception_is_one_line_traceback_only_with_debug(capsys, monkeypatch):
    def buggy(args):
        return {}["missing"]
    monkeypatch.setattr(cli, "cmd_methods", buggy)
    assert cli.main(["methods"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    # a bug says it is one (its type: "error: 'missing'" alone would read as the user's mistake)
    assert err.startswith("fgfusion: internal error: KeyError: 'missing'"), err
    with pytest.raises(KeyError):
        cli.main(["--debug", "methods"])


def test_cli_runs_the_thesis_setup_with_the_failure_check_off(capsys, tmp_path):
    # issue 23 item 11: this printed an UnboundLocalError traceback
    out = tmp_path / "mtf.txt"
    rc = cli.main(["run", "--dataset", "sim:thesis:duration_s=20", "--method",
                   "fuse-mtf:align=false,camera_to_imu=identity,time_offset=none,failures=false",
                   "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert len(out.read_text().splitlines()) > 100


def _plain(meta, n=400, rate=100.0):
    t = np.arange(n) / rate
    acc = np.tile([0.0, 0.0, -9.80665], (n, 1))
    acc[200:] += np.random.default_rng(0).normal(0, 2.0, (n - 200, 3))  # motion after 2 s
    gyr = np.zeros((n, 3))
    gyr[200:] = np.random.default_rng(1).normal(0, 0.5, (n - 200, 3))
    return Sequence(ImuData(t, gyr, acc, np.tile([0.2, 0.0, 0.4], (n, 1))), "plain", "NED", meta=meta)


def test_the_slam_heading_walk_default_is_one_per_profile_and_mode():
    # one default (params.SLAM_HEADING_WALK_DEFAULT), the same for smooth(), the live graph and a
    # Problem built directly: "estimate" in batch on recordings, "camera-rate" online (fg-fixed-lag
    # has no A chain to walk); a value given is kept
    from fgfusion.graph.problem import Problem
    from fgfusion.graph.smoother import mode_params
    real, sim = _plain({}), _plain({"sim": True})
    walk = "slam_heading_walk_rad_per_sqrt_s"
    assert getattr(SmootherParams().resolved(real), walk) == "estimate"
    assert getattr(SmootherParams().resolved(sim), walk) == 0.0
    assert getattr(SmootherParams().resolved(real, online=True), walk) == "camera-rate"
    assert getattr(SmootherParams().resolved(sim, online=True), walk) == 0.0
    for mode, want in (("batch", "estimate"), ("isam2", "camera-rate"), ("fixed_lag", "camera-rate")):
        p, look, _ = mode_params(real, SmootherParams(covariance=False), mode)
        assert getattr(Problem(real, p, lookahead_s=look).p, walk) == want, mode
        assert getattr(Problem(real, SmootherParams(covariance=False), lookahead_s=look).p, walk) == want, mode
        given = SmootherParams(covariance=False, slam_heading_walk_rad_per_sqrt_s=0.01)
        assert getattr(Problem(real, mode_params(real, given, mode)[0], lookahead_s=look).p, walk) == 0.01


def test_the_slam_drift_default_is_one_per_mode():
    # one default (params.SLAM_DRIFT_DEFAULT): a chain in batch and full-history iSAM2, none in the
    # windowed modes (fixed-lag, iSAM2 with isam2_history_s), for smooth() (mode_params) as for a
    # Problem built from its params; a value given is kept, and a windowed mode refuses one > 0
    from fgfusion.graph.params import DEG
    from fgfusion.graph.problem import Problem
    from fgfusion.graph.smoother import mode_params
    real, sim = _plain({}), _plain({"sim": True})
    drift = "slam_drift_rad_per_sqrt_s"
    for seq in (real, sim):
        assert getattr(SmootherParams().resolved(seq), drift) == 0.05 * DEG
        assert getattr(SmootherParams().resolved(seq, online=True), drift) == 0.05 * DEG
        assert getattr(SmootherParams().resolved(seq, online=True, windowed=True), drift) == 0.0
    cases = (("batch", {}, 0.05 * DEG), ("isam2", {}, 0.05 * DEG), ("isam2", {"isam2_history_s": 5.0}, 0.0),
             ("fixed_lag", {}, 0.0))
    for mode, kw, want in cases:
        p, look, _ = mode_params(real, SmootherParams(covariance=False, **kw), mode)
        assert getattr(p, drift) == want, (mode, kw)
        assert getattr(Problem(real, p, lookahead_s=look).p, drift) == want, (mode, kw)
        # a Problem built directly with the mode's look-ahead, from unresolved params: the same (it
        # gave fixed-lag and windowed iSAM2 the full-history chain, 0.05°/√s, before)
        assert getattr(Problem(real, SmootherParams(covariance=False, **kw), lookahead_s=look).p, drift) == want, (mode, kw)
        given = SmootherParams(covariance=False, slam_drift_rad_per_sqrt_s=0.0, **kw)
        assert getattr(mode_params(real, given, mode)[0], drift) == 0.0
        if want:
            assert getattr(mode_params(real, replace(given, slam_drift_rad_per_sqrt_s=0.01), mode)[0], drift) == 0.01
        else:
            with pytest.raises(ValueError, match=drift):
                mode_params(real, replace(given, slam_drift_rad_per_sqrt_s=0.01), mode)


def test_one_setup_resolver_gives_every_method_the_same_facts():
    s = _plain({"mag_declination_deg": 4.5, "rest_level": True})
    facts = sequence_setup.resolve(s)
    assert facts.declination_deg == 4.5 and facts.acc_offset == "level"
    assert 1.5 <= facts.rest_s <= 2.01  # detected: the motion starts at 2 s
    assert sequence_setup.resolve(s, rest_s=1.0, declination=-2.0, acc_offset="none").as_dict() == \
        {"rest_s": 1.0, "declination_deg": -2.0, "acc_offset": "none", "gravity_m_s2": 9.80665,
         "rest_calibration": "raw"}
    # the peers' inputs: the protocol's rest calibration only where the recording says it has one
    assert sequence_setup.resolve(_plain({"rest_calibration": True})).rest_calibration == "rest"
    with pytest.raises(ValueError, match="rest_calibration: expected 'auto', 'rest' or 'raw', got 'yes'"):
        sequence_setup.rest_calibration_mode(s, "yes")
    # the smoother resolves from the same place (it used a fixed 2 s without meta["rest_s"])
    from fgfusion.graph.params import declination_rad, rest_window_s
    p = SmootherParams().resolved(s)
    assert rest_window_s(s, p) == facts.rest_s
    assert declination_rad(s, p) == pytest.approx(np.radians(4.5), rel=1e-15)
    assert p.acc_offset == "level"
    assert SmootherParams().resolved(_plain({})).acc_offset == "none"  # a rest not known to be level
    # the peers and the thesis EKF take the declination from there too
    from fgfusion.methods import baseline, peers
    assert peers._declination_rad(s, None) == pytest.approx(np.radians(4.5), rel=1e-15)
    assert baseline.thesis_inputs(s)["declination_deg"] == 4.5
    assert baseline.thesis_inputs(s)["rest_s"] == facts.rest_s
