"""Figures: the drawn data equal independent computations (scipy Rotation, numpy means)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")
from scipy.spatial.transform import Rotation  # noqa: E402

from fgfusion.types import ImuData, OrientationTrack, Sequence  # noqa: E402
from fgfusion.viz import figures  # noqa: E402


def _wxyz(r):
    q = r.as_quat()
    return np.column_stack([q[:, 3], q[:, :3]])


def make_run(n=400, rate=50.0, seed=2):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    # yaw sweeps through ±180° so the wrap handling is exercised
    eul = np.column_stack([0.3 * np.sin(t), 0.2 * np.cos(0.7 * t), -2.0 + 0.8 * t])
    r_true = Rotation.from_euler("ZYX", eul[:, ::-1])
    truth = OrientationTrack(t, _wxyz(r_true), frame="NED")
    tracks = {}
    for k, m in enumerate(["ahrs-ekf", "fuse-mtf", "fg-batch"]):
        r = r_true * Rotation.from_rotvec(rng.normal(0, 0.01 * (k + 1), (n, 3)))
        ex = {}
        if k == 0:
            ex["gyro_bias"] = np.tile([0.001, -0.07, 0.08], (n, 1)) * (1 - np.exp(-t / 2))[:, None]
            ex["innovation"] = rng.normal(0, 0.01, (n, 3))
        tracks[m] = OrientationTrack(t, _wxyz(r), cov=np.tile(np.eye(3) * (0.01 * (k + 1)) ** 2, (n, 1, 1)),
                                     frame="NED", extras=ex, name=m)
    ts = t[::3]
    slam = OrientationTrack(ts, _wxyz(r_true[::3]), cov=np.tile(np.eye(3) * 4e-4, (len(ts), 1, 1)), frame="slam")
    imu = ImuData(t, np.zeros((n, 3)), np.tile([0, 0, -9.81], (n, 1)))
    meta = {"rest_s": 4.0, "sim": {"gyro_bias_rad_s": np.array([0.001, -0.07, 0.08]),
                                   "q_nav_slam_wxyz": np.array([1.0, 0, 0, 0]),
                                   "q_imu_cam_wxyz": np.array([1.0, 0, 0, 0])}}
    return Sequence(imu, "synthetic", "NED", slam=slam, truth=truth, meta=meta), tracks


@pytest.fixture(scope="module")
def run_figs():
    seq, tracks = make_run()
    return seq, tracks, figures.make_figures(seq, tracks)


def _line(ax, label):
    lines = [ln for ln in ax.get_lines() if ln.get_label() == label or ln.get_label().startswith(label + " (")]
    assert len(lines) == 1, [ln.get_label() for ln in ax.get_lines()]
    x, y = lines[0].get_xdata(), lines[0].get_ydata()
    keep = np.isfinite(y)  # NaN breaks at ±180° wraps
    return np.asarray(x)[keep], np.asarray(y)[keep]


def test_figure_set(run_figs):
    _, _, figs = run_figs
    assert set(figs) == {"euler_all", "euler_fuse-mtf", "euler_fg-batch", "error", "cov_trace",
                         "bias_rest", "innovations"}


def test_euler_panels_equal_scipy(run_figs):
    seq, tracks, figs = run_figs
    axs = figs["euler_all"].axes
    assert [a.get_ylabel() for a in axs] == ["roll (deg)", "pitch (deg)", "yaw (deg)"]
    for label, tr in [("truth", seq.truth), ("AHRS", tracks["ahrs-ekf"]), ("fg-batch", tracks["fg-batch"]),
                      ("SLAM (true alignment)", seq.slam)]:
        ypr = np.degrees(Rotation.from_quat(tr.quat_wxyz[:, [1, 2, 3, 0]]).as_euler("ZYX"))
        for i in range(3):
            x, y = _line(axs[i], label)
            np.testing.assert_allclose(x, tr.t, atol=1e-12)
            np.testing.assert_allclose(y, ypr[:, 2 - i], atol=1e-9)
    # the yaw line is broken (NaN) where it wraps, not drawn across
    yaw_truth = [ln for ln in axs[2].get_lines() if ln.get_label() == "truth"][0].get_ydata()
    assert np.isnan(yaw_truth).sum() >= 1
    # per-method figure: that method next to truth, SLAM and AHRS only
    labels = {ln.get_label() for ln in figs["euler_fuse-mtf"].axes[0].get_lines()}
    assert labels == {"truth", "SLAM (true alignment)", "AHRS", "fuse-mtf"}


def test_error_and_cov_trace(run_figs):
    seq, tracks, figs = run_figs
    rt = Rotation.from_quat(seq.truth.quat_wxyz[:, [1, 2, 3, 0]])
    ax = figs["error"].axes[0]
    for name, tr in tracks.items():
        err = np.degrees((Rotation.from_quat(tr.quat_wxyz[:, [1, 2, 3, 0]]) * rt.inv()).magnitude())
        _, y = _line(ax, name)
        np.testing.assert_allclose(y, err, atol=1e-6)
        lab = [ln.get_label() for ln in ax.get_lines() if ln.get_label().startswith(name + " (")][0]
        assert f"{np.sqrt(np.mean(err**2)):.2f}°" in lab
    ax = figs["cov_trace"].axes[0]
    assert ax.get_yscale() == "log"
    _, y = _line(ax, "fuse-mtf")
    np.testing.assert_allclose(y, 3 * 0.02**2 / 4)
    _, y = _line(ax, "SLAM stream")
    np.testing.assert_allclose(y, 3 * 4e-4 / 4)


def test_bias_at_rest_only_and_true_bias(run_figs):
    seq, tracks, figs = run_figs
    axs = figs["bias_rest"].axes
    x, y = _line(axs[1], "ahrs-ekf")
    assert x.max() <= 4.0 and x.max() > 3.9
    sel = seq.imu.t <= 4.0
    np.testing.assert_allclose(y, np.degrees(tracks["ahrs-ekf"].extras["gyro_bias"][sel, 1]))
    _, yb = _line(axs[2], "true bias")
    np.testing.assert_allclose(yb, np.degrees(0.08))


def test_innovation_autocorrelation(run_figs):
    _, tracks, figs = run_figs
    axs = figs["innovations"].axes
    v = tracks["ahrs-ekf"].extras["innovation"][:, 1] - tracks["ahrs-ekf"].extras["innovation"][:, 1].mean()
    ac_ax = axs[3]  # row 1, column 1 (subplots are stored row-major)
    assert ac_ax.get_ylabel() == "autocorrelation"
    lags, ac = _line(ac_ax, "ahrs-ekf")
    ref = [np.corrcoef(v[: len(v) - L], v[L:])[0, 1] if L else 1.0 for L in lags.astype(int)]
    # the biased estimator (÷ N at every lag) vs Pearson's: equal to within (N-L)/N scaling
    np.testing.assert_allclose(ac[:5], np.array(ref[:5]) * (len(v) - lags[:5]) / len(v), atol=0.02)
    assert ac[0] == pytest.approx(1.0)


def test_plot_run_writes_png_and_pdf(tmp_path):
    seq, tracks = make_run(n=30)
    bare = Sequence(seq.imu, "bare", "NED")  # no truth, no SLAM: only the Euler figure
    tr = tracks["ahrs-ekf"]
    files = figures.plot_run(tmp_path / "figs", bare, {"ahrs-ekf": OrientationTrack(tr.t, tr.quat_wxyz, frame="NED")},
                             formats=("png", "pdf"))
    assert sorted(f.name for f in files) == ["euler_all.pdf", "euler_all.png"]
    for f in files:
        head = f.read_bytes()[:8]
        assert head.startswith(b"\x89PNG") if f.suffix == ".png" else head.startswith(b"%PDF")


def test_group_bars_heights_are_group_means(tmp_path):
    rng = np.random.default_rng(0)
    rows = []
    for i in range(5):
        groups = ["all_trials"] + (["undisturbed", "slow"] if i < 3 else ["disturbed"])
        for m in ["vqf", "madgwick"]:
            rows.append({"sequence": f"s{i}", "method": m, "params": {}, "groups": groups,
                         "total_rmse_deg": float(rng.uniform(1, 5)), "error": None})
    rows.append({"sequence": "s9", "method": "vqf", "params": {}, "groups": ["all_trials", "disturbed"],
                 "total_rmse_deg": None, "error": "RuntimeError: failed"})
    fig = figures.group_bar_figure(rows)
    ax = fig.axes[0]
    # "all_trials" holds every row: it would repeat "all"
    assert [t.get_text() for t in ax.get_xticklabels()] == ["all", "undisturbed", "slow", "disturbed"]
    bars = {c.get_label(): [p.get_height() for p in c.patches] for c in ax.containers
            if hasattr(c, "patches")}
    for m in ["vqf", "madgwick"]:
        vals = {g: [r["total_rmse_deg"] for r in rows if r["method"] == m and r["error"] is None
                    and (g == "all" or g in r["groups"])] for g in ["all", "undisturbed", "slow", "disturbed"]}
        np.testing.assert_allclose(bars[m], [np.mean(v) for v in vals.values()])
    files = figures.plot_group_bars(tmp_path, rows, formats=("png",))
    assert [f.name for f in files] == ["group_bars_total_rmse_deg.png"]
    with pytest.raises(ValueError, match="no row has a finite"):
        figures.group_bar_figure([rows[-1]])
