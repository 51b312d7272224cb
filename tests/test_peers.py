"""Convention pins for the peers: each must return body -> the sequence's frame, ENU and NED alike.

Synthetic sequences with exact truth: a static attitude with yaw 90° (plus roll and pitch), and a
rotation at 60°/s about a known body axis. A wrong unit (deg vs rad, g vs m/s²), a wrong earth
frame (NWU taken for ENU = a 90° heading slip; NED vs ENU), a wrong quaternion order or a sign
flip each give errors of tens of degrees, far above the tolerances here.
"""

import numpy as np
import pytest

from fgfusion import estimators, metrics
from fgfusion import rotations as rot
from fgfusion.types import ImuData, OrientationTrack, Sequence

pytest.importorskip("vqf")
pytest.importorskip("ahrs")
pytest.importorskip("imufusion")

G = 9.81
INCL = np.radians(65.0)
B = 48.0  # µT


def _field(nav, decl=0.0):
    """Field (declination ``decl`` rad east of true north) and the up-pointing specific force."""
    h = B * np.cos(INCL)
    if nav == "ENU":
        return np.array([h * np.sin(decl), h * np.cos(decl), -B * np.sin(INCL)]), np.array([0.0, 0.0, G])
    return np.array([h * np.cos(decl), h * np.sin(decl), B * np.sin(INCL)]), np.array([0.0, 0.0, -G])


def _sequence(nav, q_true, rate, seed=0, mag=True, decl_deg=0.0):
    """IMU readings consistent with ``q_true`` (body -> nav): gyro from the right increments,
    specific force = −gravity (+g along up), the field rotated into the body; small noise."""
    rng = np.random.default_rng(seed)
    n = len(q_true)
    t = np.arange(n) / rate
    inc = rot.log(rot.mul(rot.conj(q_true[:-1]), q_true[1:])) * rate
    gyr = np.vstack([inc, inc[-1:]]) + rng.normal(0, 0.002, (n, 3))
    m_n, up = _field(nav, np.radians(decl_deg))
    qc = rot.conj(q_true)
    acc = rot.rotate(qc, np.broadcast_to(up, (n, 3))) + rng.normal(0, 0.02, (n, 3))
    m = rot.rotate(qc, np.broadcast_to(m_n, (n, 3))) + rng.normal(0, 0.2, (n, 3)) if mag else None
    truth = OrientationTrack(t, q_true, frame=nav)
    meta = {"mag_declination_deg": decl_deg} if decl_deg else {}
    return Sequence(ImuData(t, gyr, acc, m, frame="body"), name=f"pin-{nav}", nav_frame=nav, truth=truth,
                    meta=meta)


def _static(nav, seconds=20.0, rate=100.0):
    q = rot.from_euler_zyx(np.radians(20.0), np.radians(-10.0), np.radians(90.0))
    return np.repeat(q[None], int(seconds * rate), axis=0)


def _rotating(nav, rate=100.0):
    """10 s still at yaw 90°, then 60°/s about body x for 3 s (180°), then 3 s still."""
    q0 = rot.from_euler_zyx(0.0, np.radians(10.0), np.radians(90.0))
    w = np.radians(60.0)
    n0, n1, n2 = int(10 * rate), int(3 * rate), int(3 * rate)
    ang = np.concatenate([np.zeros(n0), np.arange(1, n1 + 1) * w / rate, np.full(n2, w * n1 / rate)])
    steps = rot.exp(np.outer(ang, [1.0, 0.0, 0.0]))
    return rot.mul(q0, steps), slice(n0, None)


PEERS = ["vqf", "vqf-offline", "madgwick", "madgwick-ahrs", "mahony", "mahony-ahrs", "fusion"]


@pytest.mark.parametrize("nav", ["ENU", "NED"])
@pytest.mark.parametrize("name", PEERS)
def test_static_yaw90(name, nav):
    # magnetic north 15° east of true north (meta["mag_declination_deg"]): the 9D track must be
    # turned to true north at the boundary
    seq = _sequence(nav, _static(nav), 100.0, decl_deg=15.0)
    tr = estimators.run(name, seq)
    assert tr.frame == nav and len(tr) == len(seq.imu)
    last = slice(-200, None)  # the last 2 s
    err = np.degrees(metrics.total_error(tr.quat_wxyz[last], seq.truth.quat_wxyz[last]))
    assert err.max() < 2.0, f"{name} {nav}: {err.max():.2f}°"
    # 6D: heading arbitrary, inclination must still be right
    tr6 = estimators.run(name, seq, use_mag=False)
    inc = np.degrees(metrics.inclination_error(tr6.quat_wxyz[last], seq.truth.quat_wxyz[last]))
    assert inc.max() < 1.0, f"{name} {nav} 6D: {inc.max():.2f}°"


@pytest.mark.parametrize("nav", ["ENU", "NED"])
@pytest.mark.parametrize("name", PEERS)
def test_rotation_about_body_x(name, nav):
    q, moving = _rotating(nav)
    seq = _sequence(nav, q, 100.0, seed=1)
    tr = estimators.run(name, seq)
    err = np.degrees(metrics.total_error(tr.quat_wxyz[moving], seq.truth.quat_wxyz[moving]))
    assert err.max() < 4.0, f"{name} {nav}: {err.max():.2f}°"
    # and the estimate really turned by 180° about body x (not about another axis)
    rel = rot.mul(rot.conj(tr.quat_wxyz[moving][0]), tr.quat_wxyz[-1])
    axis_angle = rot.log(rel)
    assert np.degrees(np.linalg.norm(axis_angle)) == pytest.approx(180.0, abs=5.0)
    assert abs(axis_angle[0]) / np.linalg.norm(axis_angle) > 0.99


def test_imufusion_units_matter():
    # the same data fed in rad/s (the trap) would turn ~57x too slowly: check our adapter turns right
    q, moving = _rotating("ENU")
    seq = _sequence("ENU", q, 100.0, seed=2, mag=False)
    tr = estimators.run("fusion", seq)
    turned = np.degrees(rot.angle_between(tr.quat_wxyz[moving][0], tr.quat_wxyz[-1]))
    assert turned == pytest.approx(180.0, abs=5.0)


def test_vqf_bias_extra_and_frame_conversion():
    # a constant gyro bias: VQF's estimate (extras) converges towards it during rest
    q = _static("NED", seconds=30.0)
    seq = _sequence("NED", q, 100.0, seed=3)
    bias = np.array([0.01, -0.02, 0.005])
    seq.imu.gyr += bias
    tr = estimators.run("vqf", seq)
    np.testing.assert_allclose(tr.extras["gyro_bias"][-1], bias, atol=3e-3)
    # the NED track is exactly the ENU track turned by the constant NED<-ENU rotation
    seq_enu = Sequence(seq.imu, nav_frame="ENU")
    tr_enu = estimators.run("vqf", seq_enu)
    np.testing.assert_allclose(rot.angle_between(rot.ned_from_enu(tr_enu.quat_wxyz), tr.quat_wxyz), 0, atol=1e-7)


# ----------------------------------------------------------------------------------------------
# the inputs (issue 23 item 12): the protocol's rest calibration where it has one

@pytest.fixture(scope="module")
def thesis():
    from fgfusion.sim.thesis import simulate_thesis

    return simulate_thesis(seed=0, duration_s=80.0)  # 20 s level rest, then the thesis's motion


def _calibrated_by_hand(seq, causal=False):
    """The rest means subtracted (independently of the library): gyro bias = the mean rate at
    rest; accelerometer offset = the mean specific force minus level gravity (FRD: [0, 0, −g]).
    ``causal`` (an online peer's growing rest): sample k inside the rest gets the means of the
    rest's samples up to k, one mean per sample."""
    imu = seq.imu
    rest = imu.t <= imu.t[0] + seq.meta["rest_s"]
    level = np.array([0.0, 0.0, -9.80665])
    bias = np.tile(imu.gyr[rest].mean(axis=0), (len(imu), 1))
    offset = np.tile(imu.acc[rest].mean(axis=0) - level, (len(imu), 1))
    if causal:
        for k in np.flatnonzero(rest):
            bias[k] = imu.gyr[: k + 1].mean(axis=0)
            offset[k] = imu.acc[: k + 1].mean(axis=0) - level
    meta = {k: v for k, v in seq.meta.items() if k != "rest_calibration"}
    return Sequence(ImuData(imu.t, imu.gyr - bias, imu.acc - offset, imu.mag, imu.frame), seq.name,
                    seq.nav_frame, truth=seq.truth, meta=meta)


@pytest.mark.parametrize("name", PEERS)
def test_a_peers_track_is_named_after_its_method(name):
    """The track (its ``name``: the viewer's and the report's label) names the method that ran;
    ``mahony``'s said "mahony-ahrs", the ahrs package's filter (failed before)."""
    seq = _sequence("ENU", _static("ENU", seconds=5.0), 100.0)
    assert estimators.run(name, seq).name == name


@pytest.mark.parametrize("name", ["vqf", "madgwick", "mahony", "fusion"])
def test_peers_get_the_rest_calibration_where_the_protocol_has_one(thesis, name):
    # the simulated thesis board has a ~5 deg/s gyro zero-rate offset, which the thesis removes by
    # its rest characterisation: by default every peer starts from the same inputs
    default = estimators.run(name, thesis)
    err = metrics.score(default, thesis.truth).total_rmse_deg
    assert err < 6.0, err  # before: vqf 55, madgwick 50, mahony 18, fusion 110 deg (seeds 0-4)
    by_hand = estimators.run(name, _calibrated_by_hand(thesis, causal=True))  # online: the growing rest
    assert float(np.degrees(rot.angle_between(default.quat_wxyz, by_hand.quat_wxyz)).max()) < 1e-3
    raw = estimators.run(name, thesis, rest_calibration="raw")  # the raw comparison, one option away
    assert metrics.score(raw, thesis.truth).total_rmse_deg > 2 * err


def test_peers_run_raw_where_the_protocol_has_no_rest_calibration():
    # BROAD's protocol (and any sequence without meta["rest_calibration"]) runs the peers raw
    seq = _sequence("ENU", _static("ENU"), 100.0)
    seq.imu.gyr[:] += np.radians([3.0, -2.0, 1.0])
    a = estimators.run("vqf", seq)
    b = estimators.run("vqf", seq, rest_calibration="raw")
    np.testing.assert_array_equal(a.quat_wxyz, b.quat_wxyz)
    c = estimators.run("vqf", seq, rest_calibration="rest")
    assert not np.array_equal(a.quat_wxyz, c.quat_wxyz)


def test_bench_says_which_inputs_the_peers_got(thesis):
    from fgfusion import bench

    res = bench.run_bench([thesis], "vqf;vqf:rest_calibration=raw;ahrs-ekf", progress=False)
    assert [r.get("inputs") for r in res.rows] == ["rest", "raw", None]
    text = bench.format_report(res)
    assert "inputs: vqf on 1 sequence(s): the sequence's rest calibration" in text
    assert "inputs: vqf:rest_calibration=raw on 1 sequence(s): the raw samples" in text


def test_rest_calibration_subtracts_the_gyro_bias_at_bridged_samples_too(thesis):
    """A bridged sample (ImuData.mask False: the loader interpolated the gyro across a short gap)
    is integrated like any other, so it needs the bias subtracted too; before, it kept the raw
    ~5 deg/s offset of the simulated board (failed before the fix). The accelerometer there is
    left as it is (no update at a bridged sample: zeros for the peers that skip zero aiding)."""
    from dataclasses import replace

    from fgfusion.methods.peers import rest_calibrated

    imu = thesis.imu
    mask = np.ones(len(imu), bool)
    mask[len(imu) // 2: len(imu) // 2 + 25] = False  # after the rest: a gap the loader bridged
    seq = replace(thesis, imu=replace(imu, mask=mask))
    out = rest_calibrated(seq, "rest", "test", causal=False)  # the whole rest's bias at every sample
    rest = imu.t <= imu.t[0] + thesis.meta["rest_s"]
    bias = imu.gyr[rest].mean(axis=0)  # the rest's mean rate (T2.4), independently of the library
    assert np.degrees(np.linalg.norm(bias)) > 3.0  # the board's zero-rate offset is there to remove
    g = imu.gyr - bias  # at every sample, the bridged ones included; presented to the peers'
    g = np.vstack([g[:1], g[:-1]])  # backward integrators (sim:thesis's gyro is forward: one step)
    np.testing.assert_allclose(out.imu.gyr, g, atol=1e-12)
    np.testing.assert_array_equal(out.imu.acc[~mask], imu.acc[~mask])


def test_a_rest_too_short_to_calibrate_says_raw_in_inputs(thesis):
    """The protocol calibrates at the rest, but a 1 s rest is too short (MIN_REST_S): the peer runs
    on the raw samples and the row says so, instead of ``inputs: rest`` (failed before the fix)."""
    from dataclasses import replace

    from fgfusion import bench

    short = replace(thesis, meta={**thesis.meta, "rest_s": 1.0})
    res = bench.run_bench([short], "vqf;vqf:rest_calibration=raw", progress=False)
    assert [r.get("inputs") for r in res.rows] == ["raw: rest too short", "raw"]
    raw = estimators.run("vqf", short, rest_calibration="raw")
    np.testing.assert_array_equal(estimators.run("vqf", short).quat_wxyz, raw.quat_wxyz)
    assert "inputs: vqf on 1 sequence(s): the raw samples: the initial rest" in bench.format_report(res)


@pytest.mark.parametrize("name", ["vqf", "madgwick", "mahony", "madgwick-ahrs", "mahony-ahrs", "fusion"])
def test_online_peers_rest_calibration_is_causal(thesis, name):
    """An online peer on a rest-calibrated recording (sim:thesis: a 20 s rest) reads no sample after
    its estimate's, its rest calibration included: cut inside the rest (at 8 s) or after it (at
    30 s), the estimates before the cut are those of the whole recording; the rest's end is
    decided at its end (preparation_s 20 s). Before, every sample got the whole 20 s rest's bias:
    cut at 8 s, the estimates before it changed (failed before: 0.01-0.6 deg)."""
    from fgfusion.bench import future_cut_change

    for t_cut in (8.0, 30.0):
        d, full = future_cut_change(name, thesis, t_cut)
        assert d < 1e-4, (name, t_cut, d)  # round-off only
        assert full.causal and full.lookahead_s == 0.0
        assert full.preparation_s == pytest.approx(thesis.meta["rest_s"])
    # the offline variant keeps the protocol's whole rest from the first sample
    assert estimators.run("vqf-offline", thesis).preparation_s is None
