"""The bench and CLI: rows as documented, JSON shape, one-line errors on bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from fgfusion import bench, cli, estimators
from fgfusion.registry import Entry
from fgfusion.types import OrientationTrack

ROW_KEYS = {"sequence", "method", "total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg",
            "roll_rmse_deg", "pitch_rmse_deg", "yaw_rmse_deg", "mean_cov_trace_rad2", "nees_mean",
            "runtime_s", "setup_s", "samples"}


def run_truth_plus_noise(sequence, *, sigma_deg=1.0):
    """A reference 'estimator': the truth perturbed by known noise, with its true covariance."""
    from fgfusion import rotations as rot
    rng = np.random.default_rng(0)
    n = len(sequence.imu)
    s = np.radians(sigma_deg)
    q = rot.mul(sequence.truth.quat_wxyz, rot.exp(rng.normal(0, s, (n, 3))))
    return OrientationTrack(sequence.imu.t, q, cov=np.tile(np.eye(3) * s**2, (n, 1, 1)),
                            frame=sequence.nav_frame)


@pytest.fixture()
def oracle_method():
    estimators.register(Entry("oracle", f"{__name__}:run_truth_plus_noise", "truth + noise"))
    yield "oracle"
    estimators.METHODS.pop("oracle")


def test_output_files_get_their_folder_made_before_the_run(oracle_method, tmp_path, capsys):
    """--json / --out into a folder that does not exist yet: made (before the run, so a path that
    cannot be written fails at once); a folder where a file is expected: a one-line error. Before,
    `bench --json out/x.json` ran the whole bench and then failed on the missing out/ (failed
    before)."""
    out = tmp_path / "out" / "new" / "x.json"
    assert cli.main(["bench", "--dataset", "sim:thesis:duration_s=25", "--methods", "oracle",
                     "--json", str(out)]) == 0
    assert len(json.loads(out.read_text())["rows"]) == 1
    est = tmp_path / "other" / "est.tum"
    assert cli.main(["run", "--dataset", "sim:thesis:duration_s=25", "--method", "oracle", "--out", str(est)]) == 0
    assert est.stat().st_size > 0
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        cli.main(["bench", "--methods", "oracle", "--json", str(tmp_path)])
    assert exc.value.code == 2
    assert "is a folder" in capsys.readouterr().err


def test_bench_rows_metrics_and_json(oracle_method, tmp_path, capsys):
    out = tmp_path / "out.json"
    rc = cli.main(["bench", "--dataset", "sim:thesis:seeds=0-1,duration_s=25", "--methods",
                   "oracle;oracle:sigma_deg=2", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert set(data) == {"rows", "meta"} and len(data["rows"]) == 4
    for row in data["rows"]:
        assert ROW_KEYS <= set(row)
        sigma = row["params"].get("sigma_deg", 1.0)
        # total error of isotropic noise σ per axis: RMS angle = σ·√3; NEES = 3; trace/4 = 3σ²/4
        assert row["total_rmse_deg"] == pytest.approx(sigma * np.sqrt(3), rel=0.05)
        assert row["nees_mean"] == pytest.approx(3.0, rel=0.08)
        assert row["mean_cov_trace_rad2"] == pytest.approx(0.75 * np.radians(sigma) ** 2, rel=1e-9)
    text = capsys.readouterr().out
    assert "mean over sequences" in text and "oracle:sigma_deg=2" in text


_SETUP_CALLS: list[str] = []


def _setup_oracle():
    _SETUP_CALLS.append("setup")


def run_after_setup(sequence):
    if _SETUP_CALLS[:1] != ["setup"]:
        raise RuntimeError("the setup did not run first")
    _SETUP_CALLS.append("run")
    return run_truth_plus_noise(sequence)


def test_one_time_setup_runs_once_before_the_timed_call_and_is_reported_apart():
    estimators.register(Entry("with-setup", f"{__name__}:run_after_setup", "oracle with a setup",
                              setup=f"{__name__}:_setup_oracle"))
    try:
        _SETUP_CALLS.clear()
        seqs = bench.load_sequences(["sim:thesis:seeds=0-1,duration_s=22"])
        res = bench.run_bench(seqs, [("with-setup", {})], progress=False)
    finally:
        estimators.METHODS.pop("with-setup")
    # once, before the first timed call
    assert _SETUP_CALLS == ["setup", "run", "run"]
    assert [r["error"] for r in res.rows] == [None, None]
    assert res.rows[0]["setup_s"] > 0 and res.rows[1]["setup_s"] == 0.0
    assert set(res.meta["setup_s"]) == {"with-setup"}
    assert "setup s" in bench.format_report(res)


def test_every_declared_setup_runs():
    # the one-time setups (kernel loads, numba warm-ups) of the registered methods: they must run as declared
    for entry in estimators.METHODS.values():
        if entry.setup:
            entry.run_setup()


def test_failing_method_is_reported_and_others_run(oracle_method):
    seqs = bench.load_sequences(["sim:thesis:duration_s=22"])
    res = bench.run_bench(seqs, [("oracle", {}), ("oracle", {"bogus": 1})], progress=False)
    assert res.rows[0]["error"] is None
    assert "unknown parameter" in res.rows[1]["error"]


@pytest.mark.parametrize("argv, message", [
    (["bench", "--dataset", "nope:x"], "unknown kind 'nope'"),
    (["bench", "--dataset", "sim:thesis", "--methods", "no-such-method"], "unknown method"),
    (["bench", "--dataset", "sim:thesis:seed=x1"], "seed"),
    (["run", "--dataset", "sim:thesis:seeds=0-1"], "run takes one"),
])
def test_cli_errors_are_one_line(argv, message):
    proc = subprocess.run([sys.executable, "-m", "fgfusion.cli", *argv], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fgfusion: error:") and message in lines[0]


def test_methods_and_datasets_listings(capsys):
    assert cli.main(["methods"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in ("ahrs-ekf", "fuse-mtf", "fg-batch", "vqf"))
    assert cli.main(["datasets"]) == 0
    assert "broad" in capsys.readouterr().out


def test_rows_name_their_backend_and_a_shared_setup_is_paid_once():
    """Issue 32 item 5: each row says what computed it; the thesis filters' kernels (one setup for
    all of them) are loaded on the first row that needs them, and the report says who shared it."""
    from kalman_baseline import kernels
    seqs = bench.load_sequences(["sim:thesis:duration_s=22"])
    res = bench.run_bench(seqs, ["ahrs-ekf", "fuse-mtf", "fg-batch"], progress=False)
    by = {r["method"]: r for r in res.rows}
    label = "compiled C" if kernels.available() else "numpy reference"
    assert (by["ahrs-ekf"]["backend"], by["fuse-mtf"]["backend"], by["fg-batch"]["backend"]) == \
        (label, label, "GTSAM")
    assert res.meta["setup_shared"] == {"kalman_baseline.kernels:library": ["ahrs-ekf", "fuse-mtf"]}
    text = bench.format_report(res)
    assert "backend" in text and "paid on the first ahrs-ekf row" in text and "shared by fuse-mtf" in text
    ref = bench.run_bench(seqs, [("ahrs-ekf", {"backend": "python"})], progress=False)
    assert ref.rows[0]["backend"] == "numpy reference"
