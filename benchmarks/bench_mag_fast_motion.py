"""The magnetometer's heading in fast motion against BROAD's truth (issue 30 item 5): what the
fast-motion heading bias of the online modes is made of.

    python benchmarks/bench_mag_fast_motion.py [--trials 21+32+36] [--delay-ms 0,8,13,16]

Per trial:

* **field**: the raw field turned into the navigation frame with the truth's orientation, its
  heading against the rest's (the rest window's field at the truth), mean / RMS (°) per |ω| bin
  over the movement where the raw norm is within 3 % of the rest's (the clean field; an attached
  magnet's field passes it at some orientations, so read the clean trials): as measured and turned back by a delay with the gyro
  (:func:`fgfusion.magnetometer.supervisor.delay_corrected_mag`, the online modes' turn), and the
  running delay estimate (:func:`~fgfusion.magnetometer.supervisor.estimate_mag_delay`, no truth)
  at the end.
* **gyro**: the gyro alone (rest bias, the recording's interval convention) from the truth at the
  start of each 8 s window in the movement: its heading drift over the window (°), what the
  magnetometer has to hold in fast motion.
* **latency**: fg-isam2 and VQF scored (total RMSE °, BROAD's metric) with their estimates moved
  earlier by 0 / 2 / 3 / 4 ms (the estimate at t + δ scored against the truth at t): how far the
  estimates (the IMU's samples) run behind the optical reference.
* **delay**: fg-isam2 with the magnetometer's delay off (the default) and ``mag_delay_s="estimate"``.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from fgfusion import datapath, estimators, metrics
from fgfusion import rotations as rot
from fgfusion.io import broad as broad_io
from fgfusion.magnetometer.supervisor import delay_corrected_mag, estimate_mag_delay
from fgfusion.sequence_setup import gyro_rates

BINS = ((0, 30), (30, 100), (100, 200), (200, 300), (300, 400), (400, 2000))  # |ω| °/s


def field_rows(s, delays_ms) -> None:
    t, val = s.imu.t, s.truth.valid
    R = rot.to_matrix(s.truth.quat_wxyz)
    rest = s.meta["rest_mask"] & val
    m_n = np.mean(np.einsum("nij,nj->ni", R[rest], s.imu.mag[rest]), 0)
    psi_n = np.arctan2(m_n[1], m_n[0])
    gyr = gyro_rates(s, "forward") - np.mean(s.imu.gyr[s.meta["rest_mask"]], 0)
    dt = np.append(np.diff(t), np.median(np.diff(t)))
    w = np.degrees(np.linalg.norm(s.imu.gyr, axis=1))
    # the clean field only: the norm within 3 % of the rest's (a weak magnet passes it at some orientations)
    norm = np.linalg.norm(s.imu.mag, axis=1)
    moving = val & s.meta["score_mask"] & (np.abs(norm / np.linalg.norm(m_n) - 1.0) < 0.03)
    tau = estimate_mag_delay(t, gyr, dt, s.imu.mag)
    print(f"  field: heading vs the rest's at the truth, mean/RMS ° per |ω| bin (°/s); delay estimate at the end "
          f"{1e3 * tau[-1]:.1f} ms")
    print("  " + f"{'':>12s}" + "".join(f"{f'{lo}-{hi}':>13s}" for lo, hi in BINS))
    for d in delays_ms:
        m = delay_corrected_mag(t, gyr, dt, s.imu.mag, d / 1e3)
        h = np.einsum("nij,nj->ni", R, m)
        e = np.degrees(rot.wrap_angle(np.arctan2(h[:, 1], h[:, 0]) - psi_n))
        cells = []
        for lo, hi in BINS:
            b = moving & (w >= lo) & (w < hi)
            cells.append(f"{e[b].mean():+6.2f}/{np.sqrt(np.mean(e[b] ** 2)):5.2f}" if b.sum() > 100 else "-")
        print("  " + f"{f'turned {d:g} ms':>12s}" + "".join(f"{c:>13s}" for c in cells))


def gyro_rows(s, window_s: float = 8.0) -> None:
    t = s.imu.t - s.imu.t[0]
    q, val = s.truth.quat_wxyz, s.truth.valid
    gyr = gyro_rates(s, "forward") - np.mean(s.imu.gyr[s.meta["rest_mask"]], 0)
    dt = np.append(np.diff(t), np.median(np.diff(t)))
    out = []
    for a in np.arange(float(s.meta["rest_s"]), t[-1] - window_s, window_s):
        i0, i1 = np.searchsorted(t, [a, a + window_s])
        if not (val[i0] and val[i1]) or not s.meta["score_mask"][i0:i1].any():
            continue
        qq = q[i0]
        for k in range(i0, i1):  # forward: sample k over [t_k, t_k+1]
            qq = rot.mul(qq, rot.exp(gyr[k] * dt[k]))
        e = rot.mul(qq, rot.conj(q[i1]))
        e = e * np.sign(e[0])
        w = np.degrees(np.median(np.linalg.norm(s.imu.gyr[i0:i1], axis=1)))
        out.append(f"{a:.0f} s {np.degrees(2 * np.arctan(e[3] / e[0])):+.1f} ({w:.0f} °/s)")
    print(f"  gyro alone from the truth, heading drift over {window_s:g} s (median |ω|): " + ", ".join(out))


def latency_rows(s, shifts_ms=(0, 2, 3, 4)) -> dict:
    mask = s.meta["score_mask"]
    res = {}
    for m in ("fg-isam2", "vqf"):
        tr = estimators.run(m, s)
        row = []
        for d in shifts_ms:
            moved = dataclasses.replace(tr, t=tr.t - d / 1e3)
            res[(m, d)] = metrics.score(moved, s.truth, mask, euler=False).total_rmse_deg
            row.append(f"{d} ms {res[(m, d)]:.3f}")
        print(f"  latency: {m} with its estimate moved earlier by " + ", ".join(row))
    tr = estimators.run("fg-isam2", s, mag_delay_s="estimate")
    res["delay"] = metrics.score(tr, s.truth, mask, euler=False).total_rmse_deg
    print(f"  delay: fg-isam2 delay off {res[('fg-isam2', 0)]:.3f}, mag_delay_s='estimate' {res['delay']:.3f}")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", default="21+32+36")
    ap.add_argument("--delay-ms", default="0,8,13,16")
    a = ap.parse_args()
    delays = [float(x) for x in a.delay_ms.split(",")]
    for s in broad_io.load(datapath.data_path("broad"), trials=a.trials):
        print(f"\n## {s.name}")
        field_rows(s, delays)
        gyro_rows(s)
        latency_rows(s)


if __name__ == "__main__":
    main()
