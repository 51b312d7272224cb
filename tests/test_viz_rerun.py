"""rerun logging: read the .rrd back with rerun's own reader and compare with the inputs.

Oracles: scipy's Rotation (xyzw order, ZYX Euler angles, rotation magnitudes) and plain numpy,
never fgfusion.viz itself.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from fgfusion.types import ImuData, OrientationTrack, Sequence  # noqa: E402
from fgfusion.viz import rerun_bridge  # noqa: E402
from fgfusion.viz._common import truth_at  # noqa: E402


@pytest.fixture(autouse=True)
def _strict():
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


def _rot_wxyz(r: Rotation) -> np.ndarray:
    q = r.as_quat()  # scipy: xyzw
    return np.column_stack([q[:, 3], q[:, :3]])


def make_run(n=600, rate=100.0, methods=("ahrs-ekf", "fuse-t2t:rho=0.3", "fg-batch"), seed=1):
    rng = np.random.default_rng(seed)
    t = 3.0 + np.arange(n) / rate
    eul = np.column_stack([0.6 * np.sin(0.7 * t), 0.4 * np.sin(0.5 * t + 1), 2.8 * np.sin(0.2 * t)])
    r_true = Rotation.from_euler("ZYX", eul[:, ::-1])  # yaw, pitch, roll
    tvalid = np.ones(n, bool)
    tvalid[300:320] = False  # motion capture lost the body: no truth there
    truth = OrientationTrack(t, _rot_wxyz(r_true), frame="NED", name="truth", valid=tvalid)
    tracks = {}
    for k, m in enumerate(methods):
        noise = Rotation.from_rotvec(rng.normal(0, 0.02 * (k + 1), (n, 3)))
        ex = {}
        cov = None
        if k != 2:
            cov = np.tile(np.diag([1.0, 2.0, 3.0]) * (0.02 * (k + 1)) ** 2, (n, 1, 1))
        if k == 0:
            ex["gyro_bias"] = rng.normal(0, 1e-3, (n, 3))
            inn = rng.normal(0, 0.01, (n, 3))
            inn[1::2] = np.nan  # updates on every other sample only
            ex["innovation"] = inn
            ex["nis"] = np.where(np.isnan(inn[:, 0]), np.nan, rng.chisquare(3, n))
        valid = None
        if k == 2:  # e.g. a SLAM-based track that lost tracking: those samples are not shown
            valid = np.ones(n, bool)
            valid[100:150] = False
        tracks[m] = OrientationTrack(t, _rot_wxyz(r_true * noise), cov=cov, frame="NED", extras=ex, name=m,
                                     valid=valid)
    ts = t[::4]
    slam = OrientationTrack(ts, _rot_wxyz(r_true[::4]), cov=np.tile(np.eye(3) * 1e-4, (len(ts), 1, 1)),
                            frame="slam", name="slam")
    imu = ImuData(t, np.zeros((n, 3)), np.tile([0.0, 0.0, -9.81], (n, 1)), frame="FRD")
    meta = {"sim": {"gyro_bias_rad_s": np.array([0.01, -0.02, 0.003]),
                    "q_nav_slam_wxyz": np.array([1.0, 0, 0, 0]), "q_imu_cam_wxyz": np.array([1.0, 0, 0, 0])}}
    return Sequence(imu, "synthetic", "NED", slam=slam, truth=truth, meta=meta), tracks


def read_rrd(path):
    """entity -> {component: (t_seconds, values)} for the temporal data, plus static components."""
    temporal = defaultdict(lambda: defaultdict(list))
    static = defaultdict(dict)
    for ch in RrdReader(str(path)).stream():
        rb = ch.to_record_batch()
        ts = None
        if not ch.is_static:
            ts = rb.column("time").cast(pa.int64()).to_numpy() / 1e9
        for col in rb.schema.names:
            if (rb.schema.field(col).metadata or {}).get(b"rerun:kind") != b"data":
                continue  # row ids and time lines (log_time, log_tick, time)
            vals = rb.column(col).to_pylist()
            if ch.is_static:
                static[ch.entity_path][col] = vals
            else:
                temporal[ch.entity_path][col].append((ts, vals))
    out = {}
    for ent, cols in temporal.items():
        out[ent] = {}
        for col, parts in cols.items():
            ts = np.concatenate([p[0] for p in parts])
            vals = np.array([np.asarray(v[0], dtype=float) for p in parts for v in p[1]])
            o = np.argsort(ts, kind="stable")
            out[ent][col] = (ts[o], vals[o])
    return out, static


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    rr.set_strict_mode(True)
    seq, tracks = make_run()
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    rerun_bridge.log_run(str(path), seq, tracks)
    data, static = read_rrd(path)
    return seq, tracks, path, data, static


def esc(name):
    return name.replace(":", "\\:").replace("=", "\\=")


def test_entity_paths_and_sample_counts(logged):
    seq, tracks, _, data, static = logged
    n = len(seq.imu)
    parts = [esc(m) for m in tracks]
    expected_world = {f"/world/{p}/body" for p in parts + ["truth", "slam_stream"]}
    assert expected_world <= set(data)
    for p, tr in zip(parts + ["truth"], list(tracks.values()) + [seq.truth], strict=True):
        nv = int(tr.valid.sum())
        assert nv == (n - 50 if p == parts[2] else n - 20 if p == "truth" else n)
        for ang in ("roll", "pitch", "yaw"):
            assert len(data[f"/plots/euler/{ang}/{p}"]["Scalars:scalars"][0]) == nv
        t, q = data[f"/world/{p}/body"]["Transform3D:quaternion"]
        assert q.shape == (nv, 4)
        if p != "truth":
            assert len(data[f"/plots/error/{p}"]["Scalars:scalars"][0]) == int((tr.valid & seq.truth.valid).sum())
    # covariance: methods 0 and 1 have one, method 2 (no cov) gets no trace and no NEES
    for p in parts[:2]:
        assert len(data[f"/plots/cov_trace/{p}"]["Scalars:scalars"][0]) == n
        assert len(data[f"/plots/nees/{p}"]["Scalars:scalars"][0]) == n - 20
    assert f"/plots/cov_trace/{parts[2]}" not in data and f"/plots/nees/{parts[2]}" not in data
    # bias and innovations exist only for the track that carries them; NaN rows skipped
    for ax in "xyz":
        assert len(data[f"/plots/gyro_bias/{ax}/{parts[0]}"]["Scalars:scalars"][0]) == n
        assert f"/plots/gyro_bias/{ax}/{parts[1]}" not in data
    for i in range(3):
        assert len(data[f"/plots/innovation/{parts[0]}/{i}"]["Scalars:scalars"][0]) == n // 2
    t_nis, nis = data[f"/plots/nis/{parts[0]}"]["Scalars:scalars"]
    nis_ref = tracks[list(tracks)[0]].extras["nis"]
    np.testing.assert_allclose(nis, nis_ref[~np.isnan(nis_ref)])
    np.testing.assert_allclose(t_nis, seq.imu.t[::2], atol=1e-9)
    assert len(data["/world/slam_stream/body"]["Transform3D:quaternion"][0]) == len(seq.slam)
    assert len(data["/plots/cov_trace/slam_stream"]["Scalars:scalars"][0]) == len(seq.slam)
    # the bodies stand side by side: distinct static translations
    trans = [tuple(static[f"/world/{p}"]["Transform3D:translation"][0][0]) for p in parts + ["truth"]]
    assert len(set(trans)) == len(trans)
    assert "ViewCoordinates:xyz" in static["/world"]


def test_quaternions_equal_estimates_xyzw(logged):
    seq, tracks, _, data, _ = logged
    for name, tr in list(tracks.items()) + [("truth", seq.truth), ("slam_stream", seq.slam)]:
        t, q_xyzw = data[f"/world/{esc(name)}/body"]["Transform3D:quaternion"]
        v = tr.valid
        np.testing.assert_allclose(t, tr.t[v], atol=1e-9)
        # rerun stores xyzw, float32; compare through scipy (which is xyzw too)
        np.testing.assert_allclose(q_xyzw, Rotation.from_quat(tr.quat_wxyz[v][:, [1, 2, 3, 0]]).as_quat(canonical=False),
                                   atol=2e-7)
        assert not np.allclose(q_xyzw, tr.quat_wxyz[v], atol=1e-3)  # a wxyz mix-up would be caught


def test_plain_yaw_pin(tmp_path):
    # +90° about the nav z axis: xyzw = [0, 0, sin 45°, cos 45°]
    t = np.array([0.0, 1.0])
    s = np.sqrt(0.5)
    q = np.array([[s, 0, 0, s], [s, 0, 0, s]])
    tr = OrientationTrack(t, q, frame="NED")
    seq = Sequence(ImuData(t, np.zeros((2, 3)), np.zeros((2, 3))), "pin", "NED")
    path = tmp_path / "pin.rrd"
    rerun_bridge.log_run(str(path), seq, {"m": tr})
    data, _ = read_rrd(path)
    np.testing.assert_allclose(data["/world/m/body"]["Transform3D:quaternion"][1], [[0, 0, s, s]] * 2, atol=1e-7)
    np.testing.assert_allclose(data["/plots/euler/yaw/m"]["Scalars:scalars"][1], [90.0, 90.0], atol=1e-5)


def test_series_values_against_scipy(logged):
    seq, tracks, _, data, _ = logged
    for name, tr in tracks.items():
        p = esc(name)
        v = tracks[name].valid
        tr = tr.subset(v)
        r = Rotation.from_quat(tr.quat_wxyz[:, [1, 2, 3, 0]])
        yaw_pitch_roll = np.degrees(r.as_euler("ZYX"))
        for i, ang in enumerate(("roll", "pitch", "yaw")):
            np.testing.assert_allclose(data[f"/plots/euler/{ang}/{p}"]["Scalars:scalars"][1],
                                       yaw_pitch_roll[:, 2 - i], atol=1e-9)
        both = seq.truth.valid[v]  # same stamps here
        rt = Rotation.from_quat(seq.truth.quat_wxyz[v][both][:, [1, 2, 3, 0]])
        r = r[both]
        err = np.degrees((r * rt.inv()).magnitude())
        np.testing.assert_allclose(data[f"/plots/error/{p}"]["Scalars:scalars"][1], err, atol=1e-6)
        if tr.cov is not None:
            np.testing.assert_allclose(data[f"/plots/cov_trace/{p}"]["Scalars:scalars"][1],
                                       np.trace(tr.cov, axis1=1, axis2=2) / 4, rtol=1e-12)
            np.testing.assert_allclose(10 ** data[f"/plots/cov_trace_log10/{p}"]["Scalars:scalars"][1],
                                       np.trace(tr.cov, axis1=1, axis2=2) / 4, rtol=1e-12)
            # NEES with the right perturbation: q_true = q_est ⊗ Exp(d)
            d = (r.inv() * rt).as_rotvec()
            ne = np.einsum("ni,nij,nj->n", d, np.linalg.inv(tr.cov[both]), d)
            np.testing.assert_allclose(data[f"/plots/nees/{p}"]["Scalars:scalars"][1], ne, rtol=1e-6)
    name0 = next(iter(tracks))
    np.testing.assert_allclose(data[f"/plots/gyro_bias/y/{esc(name0)}"]["Scalars:scalars"][1],
                               np.degrees(tracks[name0].extras["gyro_bias"][:, 1]), atol=1e-12)
    np.testing.assert_allclose(data["/plots/gyro_bias/y/truth"]["Scalars:scalars"][1],
                               np.degrees(-0.02), atol=1e-12)


def test_blueprint_optional(logged, tmp_path):
    _, _, path, _, _ = logged
    assert len(RrdReader(str(path)).blueprints()) == 1
    seq, tracks = make_run(n=20)
    p2 = tmp_path / "nobp.rrd"
    rerun_bridge.log_run(str(p2), seq, tracks, blueprint=False)
    assert RrdReader(str(p2)).blueprints() == []
    assert len(RrdReader(str(p2)).recordings()) == 1


def test_rejects_track_in_wrong_frame(tmp_path):
    seq, tracks = make_run(n=10)
    bad = next(iter(tracks.values()))
    bad.frame = "ENU"
    with pytest.raises(ValueError, match="frame 'ENU'"):
        rerun_bridge.log_run(str(tmp_path / "x.rrd"), seq, tracks)


def test_live_logger_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    r = Rotation.random(50, random_state=rng)
    q = _rot_wxyz(r)
    path = tmp_path / "live.rrd"
    with rerun_bridge.LiveLogger(str(path)) as lg:
        for i in range(50):
            lg.log(0.02 * i, "ahrs-ekf", q[i], cov=np.eye(3) * 1e-4)
            if i % 5 == 0:
                lg.log(0.02 * i, "truth", q[i])
    data, _ = read_rrd(path)
    assert len(RrdReader(str(path)).blueprints()) == 1
    t, qx = data["/world/ahrs-ekf/body"]["Transform3D:quaternion"]
    np.testing.assert_allclose(t, 0.02 * np.arange(50), atol=1e-9)
    np.testing.assert_allclose(qx, r.as_quat(canonical=False), atol=2e-7)
    assert len(data["/world/truth/body"]["Transform3D:quaternion"][0]) == 10
    np.testing.assert_allclose(data["/plots/cov_trace/ahrs-ekf"]["Scalars:scalars"][1], 0.75e-4)
    with pytest.raises(ValueError, match="unit quaternion"):
        rerun_bridge.LiveLogger(str(tmp_path / "b.rrd")).log(0.0, "m", [1.0, 1.0, 0, 0])


def test_truth_interpolated_only_between_valid_samples():
    t = np.arange(4.0)
    q = _rot_wxyz(Rotation.from_euler("z", [[0.0], [10.0], [20.0], [30.0]], degrees=True))
    truth = OrientationTrack(t, q, frame="NED", valid=np.array([True, True, False, True]))
    q_at, ok = truth_at(truth, np.array([0.5, 1.5, 2.5, 3.0, 3.5]))
    assert ok.tolist() == [True, False, False, True, False]
    np.testing.assert_allclose(Rotation.from_quat(q_at[0][[1, 2, 3, 0]]).as_euler("ZYX", degrees=True)[0], 5.0)


def test_live_logger_spawn_without_display_says_how(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    with pytest.raises(ValueError, match="no display"):
        rerun_bridge.LiveLogger("spawn")


def test_blueprint_views_point_at_logged_data(logged):
    _, _, path, data, _ = logged
    reader = RrdReader(str(path))
    views = {}
    for ch in reader.stream(store=reader.blueprints()[0]):
        rb = ch.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            origin = rb.column("ViewBlueprint:space_origin").to_pylist()[0][0]
            views[origin] = rb.column("ViewBlueprint:class_identifier").to_pylist()[0][0]
    assert views["/world"] == "3D"
    expected = {"/plots/error", "/plots/euler/roll", "/plots/euler/pitch", "/plots/euler/yaw",
                "/plots/cov_trace", "/plots/cov_trace_log10", "/plots/gyro_bias/x", "/plots/innovation",
                "/plots/nis", "/plots/nees"}
    assert expected <= set(views)
    for origin in views:  # no view of an empty subtree
        assert any(e.startswith(origin + "/") for e in data), origin


def test_live_logger_spawns_a_viewer_bound_to_loopback(monkeypatch):
    """``record --live --rerun spawn``: the viewer it starts listens for the SDK on 127.0.0.1 only
    (as ``fgfusion view`` starts it), and the logger connects there. rerun's ``spawn()`` takes no
    bind address (its gRPC port listened beyond this machine): failed before the fix."""
    import subprocess

    started, connected = [], []
    monkeypatch.setattr("fgfusion.viz.rerun_bridge.has_display", lambda: True)
    monkeypatch.setattr("fgfusion.viz._common.viewer_command", lambda: ["rerun"], raising=False)
    monkeypatch.setattr("fgfusion.viz.rerun_bridge._listening", lambda port: False, raising=False)
    monkeypatch.delenv("FGFUSION_RERUN_ANALYTICS", raising=False)
    monkeypatch.setattr(subprocess, "Popen", lambda cmd, **kw: started.append((cmd, kw)))
    monkeypatch.setattr(rr.RecordingStream, "spawn", lambda self, **kw: started.append((["rr.spawn()"], kw)))
    monkeypatch.setattr(rr.RecordingStream, "connect_grpc", lambda self, url=None, **kw: connected.append(url))
    rerun_bridge.LiveLogger("spawn")
    (cmd, kw), = started
    assert cmd[0] == "rerun" and cmd[cmd.index("--bind") + 1] == "127.0.0.1", cmd
    port = cmd[cmd.index("--port") + 1]
    assert kw["env"]["CI"] == "1"  # the viewer environment: rerun's analytics off
    assert connected == [f"rerun+http://127.0.0.1:{port}/proxy"]
