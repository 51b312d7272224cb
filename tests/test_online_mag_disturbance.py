"""The online modes' magnetometer weight under a disturbance the gate lets through (issue 30
item 4): a field a few per cent off the reference in norm or dip may be turned as much in its
horizontal direction, unseen, so its heading σ grows with the seen departure."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgfusion import datasets, estimators, metrics
from fgfusion import rotations as rot
from fgfusion.graph import SmootherParams
from fgfusion.magnetometer.supervisor import MagSupervisor


def _supervisor(ref_norm, ref_dip):
    return MagSupervisor(SmootherParams(profile="real").resolved(), ref_norm, ref_dip)


def test_heading_sigma_is_the_seen_departure_over_the_horizontal_field():
    """Built with scipy: the reference field (45 µT, dip 60°) and disturbed ones; the σ is
    gain·|(Δ|m|, |m|·Δdip)| / |m_h| with |m_h| the disturbed field's horizontal magnitude."""
    n0, d0 = 45.0, np.radians(60.0)
    sup = _supervisor(n0, d0)
    m0 = n0 * np.array([np.cos(d0), 0.0, -np.sin(d0)])  # x north, z up: the field points down
    assert sup.heading_sigma(n0, d0, 2.0) == 0.0  # the reference itself
    m1 = 1.05 * m0  # 5 % stronger, same direction
    n1 = np.linalg.norm(m1)
    assert sup.heading_sigma(n1, d0, 2.0) == pytest.approx(2.0 * (n1 - n0) / (n1 * np.cos(d0)), rel=1e-12)
    # dip 3° steeper (a rotation about the horizontal axis across the field), norm unchanged
    m2 = Rotation.from_rotvec([0.0, np.radians(3.0), 0.0]).apply(m0)
    d2 = np.arcsin(-m2[2] / np.linalg.norm(m2))
    assert np.degrees(d2 - d0) == pytest.approx(3.0, abs=1e-9)
    expect = 1.0 * n0 * np.radians(3.0) / np.linalg.norm(m2[:2])
    assert sup.heading_sigma(n0, d2, 1.0) == pytest.approx(expect, rel=1e-9)
    assert sup.heading_sigma(n1, d2, 0.0) == 0.0  # gain 0: off



def test_heading_sigma_stays_while_the_reference_creeps_to_a_field_under_the_gates():
    """A field 7 % stronger (under the 10 % gate) for 60 s of motion: the supervisor's current
    reference follows it (τ 20 s), but it was never found homogeneous (no new field accepted), so
    its σ stays the departure from the rest's field. Old code: the σ measured against the creeping
    reference fell to 5 % of its first value (the field then pulled the heading at full weight)."""
    n0, d0 = 45.0, np.radians(60.0)
    sup = _supervisor(n0, d0)
    for i in range(50):  # the rest
        assert sup.step(0.1 * i, n0, d0, 0.0)
    n1 = 1.07 * n0
    sig = []
    for i in range(50, 650):
        sig.append(sup.heading_sigma(n1, d0, 2.0))
        sup.step(0.1 * i, n1, d0, np.radians(30.0))
    assert not sup.accepted and abs(sup.ref_n - n1) < 0.1 * abs(n1 - n0)  # the reference crept to it
    assert sig[0] == pytest.approx(2.0 * (n1 - n0) / (n1 * np.cos(d0)), rel=1e-12)
    assert sig[-1] == pytest.approx(sig[0], rel=1e-12)
    assert sup.heading_sigma(n0, d0, 2.0) == 0.0  # back in the rest's field: not disturbed


def _disturbed_sim(t0=40.0, t1=55.0):
    """sim:thesis with the field's horizontal direction turned by 8° and its norm 7 % up from
    t0 to t1 (a room's field that differs where the board is moved: under the gates)."""
    seq = datasets.load("sim:thesis:seed=1,motion=random,duration_s=100")[0]
    t = seq.imu.t - seq.imu.t[0]
    on = (t >= t0) & (t < t1)
    q = seq.truth.quat_wxyz
    qi = rot.normalize(np.array([np.interp(seq.imu.t, seq.truth.t, q[:, i]) for i in range(4)]).T)
    R_nb = rot.to_matrix(qi)
    m_n = np.einsum("nij,nj->ni", R_nb, seq.imu.mag)  # the field in the navigation frame
    turned = 1.07 * Rotation.from_rotvec([0.0, 0.0, np.radians(8.0)]).apply(m_n[on])
    mag = seq.imu.mag.copy()
    mag[on] = np.einsum("nji,nj->ni", R_nb[on], turned)
    tt = seq.truth.t - seq.truth.t[0]
    # the heading: the field and the gyro (no SLAM)
    return replace(seq, imu=replace(seq.imu, mag=mag), slam=None), (tt >= t0) & (tt < t1), tt >= t1 + 5.0


@pytest.mark.parametrize("method", ["fg-isam2", "fg-fixed-lag"])
@pytest.mark.parametrize("until", [55.0, 80.0])
def test_online_heading_holds_through_a_field_under_the_gates(method, until):
    """Old code (gain 0): the field turned by 8° but within the gates (norm +7 %, dip unchanged)
    was used at full weight and pulled the heading most of the way; with its σ grown by the seen
    departure the gyro holds the heading longer. For 40 s the supervisor accepts the field as a
    new reference; back in the first field the heading recovers as fast as before (a field that
    matches a reference already found is not disturbed)."""
    seq, during, after = _disturbed_sim(40.0, until)
    err = {}
    for gain in (None, 0.0):
        kw = {"profile": "real"} if gain is None else {"profile": "real", "mag_disturbance_gain": gain}
        tr = estimators.run(method, seq, **kw)
        err[gain] = (metrics.score(tr, seq.truth, during).heading_rmse_deg,
                     metrics.score(tr, seq.truth, after).heading_rmse_deg)
    assert err[0.0][0] > 3.5  # the test has power: at full weight the turned field pulls
    assert err[None][0] < 0.9 * err[0.0][0]
    assert err[None][1] < err[0.0][1] + 0.1
