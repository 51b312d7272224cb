"""Peer orientation filters as fgfusion methods (comparators), each fed in its own units and frame.

Every ``run_*`` takes a :class:`~fgfusion.types.Sequence` (SI units: rad/s, m/s² specific force,
µT) and returns an :class:`~fgfusion.types.OrientationTrack` in ``sequence.nav_frame`` (``"ENU"``
or ``"NED"``), body = the IMU body frame, at the IMU time stamps. The conversions happen here, at
the boundary, and are pinned by ``tests/test_peers.py``:

=================  ===========================  ==========================================  =========
method             library                      fed with                                    its frame
=================  ===========================  ==========================================  =========
``madgwick``       own (BROAD's example code)   rad/s, unit-free normalised acc/mag          NWU → ENU
``vqf``            vqf ``VQF.updateBatch``      rad/s, m/s², mag (any unit)                  ENU
``vqf-offline``    vqf ``offlineVQF``           rad/s, m/s², mag                             ENU
``madgwick-ahrs``  ahrs ``Madgwick``            rad/s, m/s², mag as given (it normalises)    NWU → ENU
``mahony``         own (BROAD's example code)   rad/s, unit-free normalised acc/mag          NWU → ENU
``mahony-ahrs``    ahrs ``Mahony``              rad/s, m/s², mag as given (it normalises)    ENU
``fusion``         imufusion ``Ahrs``           **deg/s**, **g**, µT; convention assigned     NED / ENU
                                                after construction (the constructor ignores it)
=================  ===========================  ==========================================  =========

Declination: a magnetometer-referenced (9D) estimate points to magnetic north; every 9D peer turns
it to true north by the declination (``declination_deg``, else ``meta["mag_declination_deg"]``, else
the simulation's ``meta["scenario"]["field_declination_deg"]``, else 0 — BROAD's ENU is magnetic),
resolved by :mod:`fgfusion.sequence_setup` as for every method.

Inputs: every peer gets the sequence's rest calibration where the recording's protocol has one
(``rest_calibration="auto"``, :func:`fgfusion.sequence_setup.rest_calibration_mode`): the gyro bias
(and at a level rest the accelerometer offset, T2.5) measured over the initial rest is subtracted
(:func:`rest_calibrated`) — what the thesis does before its filters run, so the comparison on
``sim:thesis`` and iNEMO recordings is on the same inputs (the thesis board's ≈5 °/s zero-rate
offset is beyond what VQF's rest detection, Madgwick's or x-io Fusion's corrections follow).
BROAD's protocol runs the peers on the raw samples, so they run raw there. ``rest_calibration=raw``
always runs them raw, ``rest`` always calibrates.

Frame bookkeeping: a filter whose earth frame is F returns ``q_F_b``; the track is
``q_nav_F ⊗ q_F_b`` with ``q_nav_F`` a constant (e.g. ``Q_NED_FROM_ENU``). The body frame is never
changed, so the body axes of NED sequences (FRD) and of ENU sequences (the sensor's own) both work
— every filter here only needs the accelerometer to read +g along body-up at rest.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from .. import rotations as rot
from .. import sequence_setup as setup
from ..types import ImuData, OrientationTrack, Sequence

__all__ = ["run_madgwick", "madgwick_broad", "run_mahony", "mahony_broad", "broad_initial_quat", "run_vqf",
           "run_vqf_offline", "run_madgwick_ahrs", "run_mahony_ahrs", "run_imufusion", "to_nav", "rest_calibrated"]

log = logging.getLogger(__name__)

_S = 1.0 / math.sqrt(2.0)
# constant rotations from a filter's earth frame into ENU
Q_ENU_FROM_NWU = np.array([_S, 0.0, 0.0, _S])  # +90° about up: north (x of NWU) -> y of ENU
Q_ENU_FROM_NED = rot.conj(rot.Q_NED_FROM_ENU)  # the 180° turn is its own inverse up to sign


def to_nav(q_enu_b: np.ndarray, nav_frame: str) -> np.ndarray:
    """Body-to-ENU quaternions -> body-to-``nav_frame`` (``"ENU"`` or ``"NED"``)."""
    if nav_frame == "ENU":
        return rot.canonical(q_enu_b)
    if nav_frame == "NED":
        return rot.canonical(rot.ned_from_enu(q_enu_b))
    raise ValueError(f"navigation frame {nav_frame!r}: the peers support ENU and NED sequences")


def _enu_from(q_f_b: np.ndarray, f: str) -> np.ndarray:
    if f == "ENU":
        return q_f_b
    if f == "NED":
        return rot.mul(Q_ENU_FROM_NED, q_f_b)
    if f == "NWU":
        return rot.mul(Q_ENU_FROM_NWU, q_f_b)
    raise ValueError(f"unknown filter frame {f!r}")


# what computes each peer (the bench rows' "backend"); the BROAD filters say their engine
_PEER_BACKENDS = {"vqf": "C++ (vqf)", "vqf-offline": "C++ (vqf)", "fusion": "C (imufusion)",
                  "madgwick-ahrs": "numpy (ahrs)", "mahony-ahrs": "numpy (ahrs)"}


def _track(sequence: Sequence, q_enu_b: np.ndarray, name: str, backend: str | None = None,
           **extras) -> OrientationTrack:
    q = to_nav(rot.normalize(q_enu_b), sequence.nav_frame)
    extras.setdefault("heading_free", np.full(len(sequence.imu), not sequence.has_mag))  # 6D: heading is a gauge freedom
    return OrientationTrack(sequence.imu.t.copy(), q, frame=sequence.nav_frame, extras=extras, name=name,
                            backend=_PEER_BACKENDS.get(name, "") if backend is None else backend,
                            preparation_s=sequence.meta.get("rest_calibration_known_s"))


def _engine_label(name: str, engine: str) -> str:
    """The engine a BROAD filter ran on (as :func:`_run_broad_filter` chooses it)."""
    return "numba" if engine in ("auto", "numba") and _kernel(name) is not None else "python"


def _backward_gyro(sequence: Sequence) -> Sequence:
    """The peers integrate backward (q_k includes ω_k): the gyro as such an integrator must get it
    (:func:`fgfusion.sequence_setup.gyro_rates`; a forward sequence's samples move one step)."""
    gyr = setup.gyro_rates(sequence, "backward")
    if gyr is sequence.imu.gyr:
        return sequence
    return dataclasses.replace(sequence, imu=dataclasses.replace(sequence.imu, gyr=gyr))


def rest_calibrated(sequence: Sequence, rest_calibration: str = "auto", name: str = "peer",
                    causal: bool = True) -> Sequence:
    """The sequence a peer runs on: with :func:`fgfusion.sequence_setup.rest_inputs` ``"rest"``,
    the gyro bias of the initial rest (its mean, T2.4) subtracted from the gyro and, when the rest
    is level (:func:`~fgfusion.sequence_setup.acc_offset_mode`), the accelerometer offset (T2.5)
    from the accelerometer, both computed by :func:`fgfusion.calibration.characterise_imu` on the
    measured rest samples. The bias is subtracted at every sample, the bridged ones
    (``ImuData.mask`` False: a gyro the loader interpolated, integrated like the others) included;
    the offset only where the accelerometer was measured (a bridged sample gets no update: zeros
    for the peers that skip zero aiding). ``"raw"``, or a rest too short (``rest_inputs`` says so,
    and so does the bench row's ``inputs``): no calibration. Every peer starts here, so the gyro is
    then presented in the peers' (backward) interval convention (:func:`_backward_gyro`; the rest's
    statistics are the measured samples', before that).

    ``causal`` (an online peer; ``vqf-offline`` passes False): the rest as it is known when it
    comes (:func:`fgfusion.sequence_setup.rest_preparation`: it ends where the sensor is first seen
    to leave it), and a **growing rest** inside it: sample k gets the mean of the rest's measured
    samples up to k (T2.4 and T2.5 on the rest so far), each sample after the rest the whole rest's;
    so no estimate reads a sample after its own, but for the rest's end and the short-rest verdict,
    decided at the rest's ``known_at`` — the track's ``preparation_s``. Otherwise the protocol's
    whole rest from the first sample."""
    return _backward_gyro(_rest_calibrated(sequence, rest_calibration, name, causal))


def _rest_calibrated(sequence: Sequence, rest_calibration: str, name: str, causal: bool) -> Sequence:
    inputs = setup.rest_inputs(sequence, rest_calibration, causal)
    if inputs == "raw":
        return sequence
    from ..calibration import characterise_imu

    imu = sequence.imu
    rest, in_rest = setup.measured_rest(sequence, causal)
    # what the calibration's verdicts read: the rest's end, known at (the online methods' preparation)
    meta = dict(sequence.meta, rest_calibration_known_s=setup.rest_preparation(sequence)[1]) if causal \
        else sequence.meta
    if inputs == setup.SHORT_REST:
        msg = (f"{name} on {sequence.name}: an initial rest of {rest:.2f} s ({int(in_rest.sum())} measured samples) "
               f"is too short for the rest calibration (at least {setup.MIN_REST_S:g} s)")
        if rest_calibration == "rest":
            raise ValueError(msg + "; pass rest_s or rest_calibration=raw")
        log.warning("%s; running on the raw samples", msg)
        return dataclasses.replace(sequence, meta=meta)
    measured = np.ones(len(imu), bool) if imu.mask is None else imu.mask
    acc_mode = setup.acc_offset_mode(sequence)
    sel = np.flatnonzero(in_rest)
    cal = characterise_imu(ImuData(imu.t[sel], imu.gyr[sel], imu.acc[sel], frame=imu.frame), float(rest),
                           acc_offset=acc_mode, source=sequence.name)
    bias = np.asarray(cal["gyro_bias_rad_s"])
    offset = np.asarray(cal["acc_offset_m_s2"]) if acc_mode == "level" else np.zeros(3)
    if causal:
        bias, offset = _growing_rest(imu, in_rest, bias, offset)
    gyr = imu.gyr - bias
    acc = np.where(measured[:, None], imu.acc - offset, imu.acc)
    log.info("%s on %s: rest calibration over the first %.2f s%s: gyro bias %s deg/s, acc offset %s m/s^2 "
             "subtracted", name, sequence.name, rest, " (growing inside it)" if causal else "",
             np.round(np.degrees(np.atleast_2d(bias)[-1]), 3).tolist(), np.round(np.atleast_2d(offset)[-1], 4).tolist())
    return dataclasses.replace(sequence, imu=dataclasses.replace(imu, gyr=gyr, acc=acc), meta=meta)


def _growing_rest(imu: ImuData, in_rest: np.ndarray, bias: np.ndarray, offset: np.ndarray):
    """Per-sample gyro bias and acc offset of a growing rest: at sample k inside the rest the
    means over the rest's measured samples up to k (the same statistics as the whole rest's, T2.4
    and T2.5: the offset is the mean specific force less the level reference the whole rest's
    offset was taken against), after it the whole rest's ``bias`` and ``offset``; before the
    first measured sample none (zeros)."""
    n = len(imu)
    b, o = np.tile(bias, (n, 1)), np.tile(offset, (n, 1))
    idx = np.flatnonzero(in_rest)
    if not len(idx):
        return b, o
    end = idx[-1] + 1
    count = np.cumsum(in_rest[:end])[:, None]
    seen = count > 0
    w = in_rest[:end, None]
    mean_g = np.cumsum(np.where(w, imu.gyr[:end], 0.0), axis=0) / np.maximum(count, 1)
    b[:end] = np.where(seen, mean_g, 0.0)
    if np.any(offset):
        reference = imu.acc[idx].mean(axis=0) - offset  # the level specific force the offset is against
        mean_a = np.cumsum(np.where(w, imu.acc[:end], 0.0), axis=0) / np.maximum(count, 1)
        o[:end] = np.where(seen, mean_a - reference, 0.0)
    return b, o


def _declination_rad(sequence: Sequence, declination_deg: float | None) -> float:
    """Magnetic declination (rad, east positive), resolved as for every method
    (:func:`fgfusion.sequence_setup.declination_deg`; the argument in degrees)."""
    return float(np.radians(setup.declination_deg(sequence, declination_deg)))


def _geographic(q_enu_mag: np.ndarray, decl_rad: float) -> np.ndarray:
    """A magnetometer-referenced filter's ENU is magnetic: its y axis is magnetic north, which lies
    ``D`` east of true north. Turning by −D about up maps it to the geographic ENU."""
    if decl_rad == 0.0:
        return q_enu_mag
    return rot.mul(rot.exp(np.array([0.0, 0.0, -decl_rad])), q_enu_mag)


def _rate(sequence: Sequence) -> float:
    """Sample period (s). The peers assume a constant rate; irregular time stamps use the median
    (logged when they deviate by more than 5 %)."""
    t = sequence.imu.t
    if len(t) < 2:
        raise ValueError(f"{sequence.name}: at least two IMU samples are needed")
    d = np.diff(t)
    # rounded to the picosecond: a prefix of the recording gives the same period (the median of
    # float stamps moves by ~1e-16 s with the samples it sees, which moved VQF's estimate by 0.03°
    # on sim:thesis cut at 8 s: a sample's estimate must not depend on how long the recording is)
    ts = float(np.round(np.median(d), 12))
    if np.max(np.abs(d - ts)) > 0.05 * ts:
        log.info("%s: irregular IMU time steps (%.4g..%.4g s); peers use the median %.4g s",
                 sequence.name, d.min(), d.max(), ts)
    return ts


# ----------------------------------------------------------------------------------------------
# Madgwick as BROAD's example code runs it

def broad_initial_quat(acc: np.ndarray, mag: np.ndarray) -> np.ndarray:
    """The initial state of BROAD's example code (``quatFromAccMag`` there), re-derived:
    ``z = a``, ``x = (z × −m) × z``, ``y = z × x``; the quaternion of the matrix with columns
    ``[x̂ ŷ ẑ]``. (That matrix holds the earth axes in body coordinates, so strictly it is the
    earth-to-body rotation while Madgwick's state is body-to-earth; the benchmark starts from it
    anyway, and during the ≥ 30 s unscored initial rest the filter converges.)"""
    z = np.asarray(acc, dtype=float)
    m = np.asarray(mag, dtype=float)
    x = np.cross(np.cross(z, -m), z)
    y = np.cross(z, x)
    R = np.column_stack([x / np.linalg.norm(x), y / np.linalg.norm(y), z / np.linalg.norm(z)])
    return rot.from_matrix(R)


def _madgwick_step(q0, q1, q2, q3, gx, gy, gz, ax, ay, az, mx, my, mz, beta, dt, use_mag):
    """One Madgwick (2010 report) gradient-descent step with plain floats.

    State ``q`` maps body to the filter's earth frame (x = horizontal magnetic north, z = up).
    Objective: gravity ``f_g = Rᵀ e_z − â`` (with the third row written as ``1 − 2(q1² + q2²)``)
    and, with the magnetometer, ``f_b = ½·Rᵀ b − m̂`` for ``b = [|h_xy|, 0, h_z]``, ``h = R m̂``.
    The ½ is what the benchmark's C code computes (its variable named ``2b_x`` holds ``b_x``); it
    is kept because the reference results are produced with it."""
    # gyro: qdot = ½ q ⊗ (0, ω)
    d0 = 0.5 * (-q1 * gx - q2 * gy - q3 * gz)
    d1 = 0.5 * (q0 * gx + q2 * gz - q3 * gy)
    d2 = 0.5 * (q0 * gy - q1 * gz + q3 * gx)
    d3 = 0.5 * (q0 * gz + q1 * gy - q2 * gx)
    an = math.sqrt(ax * ax + ay * ay + az * az)
    if an > 0.0:
        ax /= an
        ay /= an
        az /= an
        fg1 = 2.0 * (q1 * q3 - q0 * q2) - ax
        fg2 = 2.0 * (q0 * q1 + q2 * q3) - ay
        fg3 = 1.0 - 2.0 * (q1 * q1 + q2 * q2) - az
        # Jᵀ f for the gravity rows (∂fg1/∂q = 2[-q2, q3, -q0, q1], ∂fg2 = 2[q1, q0, q3, q2],
        # ∂fg3 = -4[0, q1, q2, 0])
        s0 = -2.0 * q2 * fg1 + 2.0 * q1 * fg2
        s1 = 2.0 * q3 * fg1 + 2.0 * q0 * fg2 - 4.0 * q1 * fg3
        s2 = -2.0 * q0 * fg1 + 2.0 * q3 * fg2 - 4.0 * q2 * fg3
        s3 = 2.0 * q1 * fg1 + 2.0 * q2 * fg2
        mn = math.sqrt(mx * mx + my * my + mz * mz)
        if use_mag and mn > 0.0:
            mx /= mn
            my /= mn
            mz /= mn
            # h = R(q) m̂ (the measured field in the earth frame)
            hx = (mx * (q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3) + 2.0 * my * (q1 * q2 - q0 * q3)
                  + 2.0 * mz * (q0 * q2 + q1 * q3))
            hy = (2.0 * mx * (q1 * q2 + q0 * q3) + my * (q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3)
                  + 2.0 * mz * (q2 * q3 - q0 * q1))
            B = math.sqrt(hx * hx + hy * hy)
            Z = (2.0 * mx * (q1 * q3 - q0 * q2) + 2.0 * my * (q0 * q1 + q2 * q3)
                 + mz * (q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3))
            fb1 = B * (0.5 - q2 * q2 - q3 * q3) + Z * (q1 * q3 - q0 * q2) - mx
            fb2 = B * (q1 * q2 - q0 * q3) + Z * (q0 * q1 + q2 * q3) - my
            fb3 = B * (q0 * q2 + q1 * q3) + Z * (0.5 - q1 * q1 - q2 * q2) - mz
            s0 += -Z * q2 * fb1 + (-B * q3 + Z * q1) * fb2 + B * q2 * fb3
            s1 += Z * q3 * fb1 + (B * q2 + Z * q0) * fb2 + (B * q3 - 2.0 * Z * q1) * fb3
            s2 += (-2.0 * B * q2 - Z * q0) * fb1 + (B * q1 + Z * q3) * fb2 + (B * q0 - 2.0 * Z * q2) * fb3
            s3 += (-2.0 * B * q3 + Z * q1) * fb1 + (-B * q0 + Z * q2) * fb2 + B * q1 * fb3
        sn = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2 + s3 * s3)
        if sn > 0.0:
            d0 -= beta * s0 / sn
            d1 -= beta * s1 / sn
            d2 -= beta * s2 / sn
            d3 -= beta * s3 / sn
    q0 += d0 * dt
    q1 += d1 * dt
    q2 += d2 * dt
    q3 += d3 * dt
    qn = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    return q0 / qn, q1 / qn, q2 / qn, q3 / qn


def _mahony_step(q0, q1, q2, q3, ix, iy, iz, gx, gy, gz, ax, ay, az, mx, my, mz,
                 two_kp, two_ki, dt, use_mag):
    """One step of Mahony's complementary filter as Madgwick's C code (``MahonyAHRS.cpp``, which
    BROAD's example code runs) writes it, with plain floats; the integral state ``i`` (rad/s)
    is ``Ki``-scaled and added to the gyro rate.

    Error: the sum of cross products between the measured and the estimated directions of
    gravity ``v = Rᵀ e_z`` and of the field ``w = Rᵀ [|h_xy|, 0, h_z]`` (``h = R m̂``), both
    halved as in the C code; correction ``ω + 2Kp·e/2 + i``, ``i += 2Ki·e/2·dt`` (reset to 0
    when ``Ki = 0``, the C code's wind-up guard); earth frame x = magnetic north, z = up."""
    an = math.sqrt(ax * ax + ay * ay + az * az)
    if an > 0.0:
        ax /= an
        ay /= an
        az /= an
        # estimated direction of gravity (halved)
        vx = q1 * q3 - q0 * q2
        vy = q0 * q1 + q2 * q3
        vz = q0 * q0 - 0.5 + q3 * q3
        ex = ay * vz - az * vy
        ey = az * vx - ax * vz
        ez = ax * vy - ay * vx
        mn = math.sqrt(mx * mx + my * my + mz * mz)
        if use_mag and mn > 0.0:
            mx /= mn
            my /= mn
            mz /= mn
            # h = R(q) m̂, the reference b = [|h_xy|, 0, h_z], then w = Rᵀ b (halved)
            hx = 2.0 * (mx * (0.5 - q2 * q2 - q3 * q3) + my * (q1 * q2 - q0 * q3) + mz * (q1 * q3 + q0 * q2))
            hy = 2.0 * (mx * (q1 * q2 + q0 * q3) + my * (0.5 - q1 * q1 - q3 * q3) + mz * (q2 * q3 - q0 * q1))
            bx = math.sqrt(hx * hx + hy * hy)
            bz = 2.0 * (mx * (q1 * q3 - q0 * q2) + my * (q2 * q3 + q0 * q1) + mz * (0.5 - q1 * q1 - q2 * q2))
            wx = bx * (0.5 - q2 * q2 - q3 * q3) + bz * (q1 * q3 - q0 * q2)
            wy = bx * (q1 * q2 - q0 * q3) + bz * (q0 * q1 + q2 * q3)
            wz = bx * (q0 * q2 + q1 * q3) + bz * (0.5 - q1 * q1 - q2 * q2)
            ex += my * wz - mz * wy
            ey += mz * wx - mx * wz
            ez += mx * wy - my * wx
        if two_ki > 0.0:
            ix += two_ki * ex * dt
            iy += two_ki * ey * dt
            iz += two_ki * ez * dt
            gx += ix
            gy += iy
            gz += iz
        else:
            ix = 0.0
            iy = 0.0
            iz = 0.0
        gx += two_kp * ex
        gy += two_kp * ey
        gz += two_kp * ez
    # qdot = ½ q ⊗ (0, ω), one Euler step
    gx *= 0.5 * dt
    gy *= 0.5 * dt
    gz *= 0.5 * dt
    p0 = q0 + (-q1 * gx - q2 * gy - q3 * gz)
    p1 = q1 + (q0 * gx + q2 * gz - q3 * gy)
    p2 = q2 + (q0 * gy - q1 * gz + q3 * gx)
    p3 = q3 + (q0 * gz + q1 * gy - q2 * gx)
    qn = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2 + p3 * p3)
    return p0 / qn, p1 / qn, p2 / qn, p3 / qn, ix, iy, iz


# The loops below are compiled by numba; ``_madgwick_nb`` / ``_mahony_nb`` are the jitted steps,
# bound as globals by _kernel() before a loop is compiled (numba resolves globals at compile time).

def _madgwick_loop(gyr, acc, mag, q_init, beta, dt, use_mag, out):
    q0, q1, q2, q3 = q_init[0], q_init[1], q_init[2], q_init[3]
    for i in range(gyr.shape[0]):
        q0, q1, q2, q3 = _madgwick_nb(q0, q1, q2, q3, gyr[i, 0], gyr[i, 1], gyr[i, 2],
                                      acc[i, 0], acc[i, 1], acc[i, 2], mag[i, 0], mag[i, 1], mag[i, 2],
                                      beta, dt, use_mag)
        out[i, 0] = q0
        out[i, 1] = q1
        out[i, 2] = q2
        out[i, 3] = q3
    return out


def _mahony_loop(gyr, acc, mag, q_init, two_kp, two_ki, dt, use_mag, out):
    q0, q1, q2, q3 = q_init[0], q_init[1], q_init[2], q_init[3]
    ix, iy, iz = 0.0, 0.0, 0.0
    for i in range(gyr.shape[0]):
        q0, q1, q2, q3, ix, iy, iz = _mahony_nb(q0, q1, q2, q3, ix, iy, iz, gyr[i, 0], gyr[i, 1], gyr[i, 2],
                                                acc[i, 0], acc[i, 1], acc[i, 2], mag[i, 0], mag[i, 1],
                                                mag[i, 2], two_kp, two_ki, dt, use_mag)
        out[i, 0] = q0
        out[i, 1] = q1
        out[i, 2] = q2
        out[i, 3] = q3
    return out


_madgwick_nb = None
_mahony_nb = None
# filter -> (plain-float step, numba loop template, name of the jitted step's global, state size)
_FILTERS = {"madgwick": (_madgwick_step, _madgwick_loop, "_madgwick_nb", 4),
            "mahony": (_mahony_step, _mahony_loop, "_mahony_nb", 7)}
_JIT: dict = {}


def _kernel(name: str):
    """The numba-compiled loop of filter ``name`` (compiled once, ≈1–5 s, cached on disk with the
    thesis's kernels, ``kalman_baseline.kernels.cache_dir()``, so later processes skip it), or None
    without numba."""
    if name not in _JIT:
        try:
            import numba
        except ImportError:
            _JIT[name] = False
        else:
            from kalman_baseline.kernels import use_cache_dir

            use_cache_dir()  # never __pycache__ beside this file (inside a checkout)
            step, loop, step_global, _ = _FILTERS[name]
            # error_model="numpy": no Python division checks in the loop (the norms are tested
            # before they divide), 5 % faster and bit-identical; no fastmath (it would reorder the
            # C code's arithmetic)
            globals()[step_global] = numba.njit(cache=True, error_model="numpy")(step)
            _JIT[name] = numba.njit(cache=True, error_model="numpy")(loop)
    return _JIT[name] or None


def _loop_py(name, gyr, acc, mag, q_init, params, use_mag):
    """The same loop in plain Python (the reference of the compiled one): floats over lists are
    ~3x faster than indexing numpy arrays element-wise."""
    step, _, _, n_state = _FILTERS[name]
    state = tuple(float(v) for v in q_init) + (0.0,) * (n_state - 4)
    out = []
    for g, a, m in zip(gyr.tolist(), acc.tolist(), mag.tolist(), strict=True):
        state = step(*state, g[0], g[1], g[2], a[0], a[1], a[2], m[0], m[1], m[2], *params, use_mag)
        out.append(state[:4])
    return np.asarray(out, dtype=np.float64)


def _run_broad_filter(name, gyr, acc, mag, params, q_init, engine) -> np.ndarray:
    """Step filter ``name`` as BROAD's example code does (initial state, constant rate, the NWU
    earth frame turned to ENU); ``params`` are the step's trailing floats (gains, dt)."""
    gyr = np.ascontiguousarray(gyr, dtype=np.float64)
    acc = np.ascontiguousarray(acc, dtype=np.float64)
    use_mag = mag is not None
    mag = np.zeros_like(acc) if mag is None else np.ascontiguousarray(mag, dtype=np.float64)
    if q_init is None:
        q_init = broad_initial_quat(acc[0], mag[0]) if use_mag else np.array([1.0, 0.0, 0.0, 0.0])
    q_init = np.asarray(q_init, dtype=np.float64)
    if engine not in ("auto", "numba", "python"):
        raise ValueError(f"{name}: engine={engine!r}; expected auto, numba or python")
    loop = _kernel(name) if engine in ("auto", "numba") else None
    if engine == "numba" and loop is None:
        raise RuntimeError(f"{name} engine='numba' needs the numba package")
    params = tuple(float(p) for p in params)
    if loop is not None:
        q = loop(gyr, acc, mag, q_init, *params, use_mag, np.empty((len(gyr), 4)))
    else:
        q = _loop_py(name, gyr, acc, mag, q_init, params, use_mag)
    # the filters' earth frame is north-west-up (x = magnetic north); BROAD's code turns it to ENU
    return _enu_from(q, "NWU")


def warm_up_broad_filters() -> None:
    """Compile the numba loops of :func:`madgwick_broad` and :func:`mahony_broad` now (a one-time
    cost; no-op without numba)."""
    if _kernel("madgwick") is not None:
        for run in (madgwick_broad, mahony_broad):
            for mag in (np.ones((2, 3)), None):  # the argument types of both variants
                run(np.zeros((2, 3)), np.tile([0.0, 0.0, 9.8], (2, 1)), mag, 100.0)


def madgwick_broad(gyr, acc, mag, rate_hz: float, beta: float = 0.12, q_init=None,
                   engine: str = "auto") -> np.ndarray:
    """Madgwick as BROAD's ``process_data.py`` runs it; returns body-to-ENU quaternions (N, 4).

    ``mag`` None -> the IMU-only variant. ``q_init`` defaults to :func:`broad_initial_quat` of the
    first sample (or identity without a magnetometer). ``engine``: "python" (plain floats),
    "numba" (compiled; ≈100× faster) or "auto" (numba when importable)."""
    return _run_broad_filter("madgwick", gyr, acc, mag, (beta, 1.0 / float(rate_hz)), q_init, engine)


def mahony_broad(gyr, acc, mag, rate_hz: float, k_p: float = 0.74, k_i: float = 0.0012, q_init=None,
                 engine: str = "auto") -> np.ndarray:
    """Mahony as BROAD's ``process_data.py`` runs it (``MahonyAHRS(Kp, Ki, rate)``, the C code's
    ``twoKp = 2·Kp``, ``twoKi = 2·Ki``); returns body-to-ENU quaternions (N, 4). Arguments as
    :func:`madgwick_broad`."""
    return _run_broad_filter("mahony", gyr, acc, mag, (2.0 * k_p, 2.0 * k_i, 1.0 / float(rate_hz)),
                             q_init, engine)


def _broad_init(sequence: Sequence, mag, init: str, name: str):
    """``q_init`` for :func:`_run_broad_filter` from the ``init`` option (see run_madgwick)."""
    if init == "auto":
        init = "broad" if sequence.meta.get("dataset") == "broad" else "first-sample"
    if init == "broad":
        return None
    if init == "first-sample":
        return _initial_quat(sequence.imu.acc[0], None if mag is None else mag[0], "NWU")
    raise ValueError(f"{name}: init={init!r}; expected auto, broad or first-sample")


def run_madgwick(sequence: Sequence, *, beta: float = 0.12, use_mag: bool = True,
                 init: str = "auto", engine: str = "auto",
                 declination_deg: float | None = None,
                 rest_calibration: str = "auto") -> OrientationTrack:
    """Madgwick (2010) gradient descent, implemented here as BROAD's example code does it
    (constant rate, the C code's magnetometer weighting). ``beta`` rad/s (BROAD's best over all
    trials: 0.12). Without a magnetometer (or ``use_mag=False``) the heading is arbitrary.

    ``init``: ``"broad"`` — the benchmark's own initial state (:func:`broad_initial_quat`; it is
    the earth-to-body rotation of a south-east-up frame, so the filter first has to turn towards
    the truth, which the unscored ≥ 30 s rest of every BROAD trial allows); ``"first-sample"`` — a
    correct one-sample attitude in the filter's NWU frame; ``"auto"`` (default) — ``"broad"`` on
    BROAD sequences (``meta["dataset"] == "broad"``, so the benchmark's reference is reproduced),
    ``"first-sample"`` elsewhere."""
    sequence = rest_calibrated(sequence, rest_calibration, "madgwick")
    mag = sequence.imu.mag if (use_mag and sequence.has_mag) else None
    q = madgwick_broad(sequence.imu.gyr, sequence.imu.acc, mag, 1.0 / _rate(sequence), beta,
                       q_init=_broad_init(sequence, mag, init, "madgwick"), engine=engine)
    if mag is not None:
        q = _geographic(q, _declination_rad(sequence, declination_deg))
    return _track(sequence, q, "madgwick", _engine_label("madgwick", engine))


def run_mahony(sequence: Sequence, *, k_p: float = 0.74, k_i: float = 0.0012, use_mag: bool = True,
               init: str = "auto", engine: str = "auto",
               declination_deg: float | None = None,
               rest_calibration: str = "auto") -> OrientationTrack:
    """Mahony's complementary filter, implemented here as BROAD's example code does it (Madgwick's
    C code of it, constant rate). ``k_p`` (1/s) and ``k_i`` (1/s²) are the C code's ``Kp`` and
    ``Ki``; defaults: BROAD's best over all trials (0.74, 0.0012). ``init``, ``engine`` and
    ``declination_deg`` as :func:`run_madgwick`."""
    sequence = rest_calibrated(sequence, rest_calibration, "mahony")
    mag = sequence.imu.mag if (use_mag and sequence.has_mag) else None
    q = mahony_broad(sequence.imu.gyr, sequence.imu.acc, mag, 1.0 / _rate(sequence), k_p, k_i,
                     q_init=_broad_init(sequence, mag, init, "mahony"), engine=engine)
    if mag is not None:
        q = _geographic(q, _declination_rad(sequence, declination_deg))
    return _track(sequence, q, "mahony", _engine_label("mahony", engine))


# ----------------------------------------------------------------------------------------------
# VQF (Laidig & Seel 2023): ENU earth frame, w-first, rad/s, m/s², magnetometer in any unit

def _vqf_inputs(sequence: Sequence, use_mag: bool):
    gyr = np.ascontiguousarray(sequence.imu.gyr, dtype=np.float64)
    acc = np.ascontiguousarray(sequence.imu.acc, dtype=np.float64)
    mag = None
    if use_mag and sequence.has_mag:
        mag = np.ascontiguousarray(sequence.imu.mag, dtype=np.float64)
    return gyr, acc, mag


def _vqf_params(tau_acc, tau_mag, bias_clip_deg_s=None) -> dict:
    p = {}
    if bias_clip_deg_s is not None:
        p["biasClip"] = float(bias_clip_deg_s)
    if tau_acc is not None:
        p["tauAcc"] = float(tau_acc)
    if tau_mag is not None:
        p["tauMag"] = float(tau_mag)
    return p


def _vqf_track(sequence: Sequence, out: dict, mag, name: str, declination_deg=None) -> OrientationTrack:
    q = out["quat9D"] if mag is not None else out["quat6D"]
    if mag is not None:
        q = _geographic(np.asarray(q, dtype=float), _declination_rad(sequence, declination_deg))
    extras = {"gyro_bias": np.asarray(out["bias"], dtype=float)}
    if "restDetected" in out:
        extras["rest"] = np.asarray(out["restDetected"], dtype=bool)
    if mag is not None and "magDistDetected" in out:
        extras["mag_disturbed"] = np.asarray(out["magDistDetected"], dtype=bool)
    return _track(sequence, np.asarray(q, dtype=float), name, **extras)


def run_vqf(sequence: Sequence, *, use_mag: bool = True, tau_acc: float | None = None,
            tau_mag: float | None = None, bias_clip_deg_s: float | None = None,
            declination_deg: float | None = None,
            rest_calibration: str = "auto") -> OrientationTrack:
    """VQF (causal, ``VQF.updateBatch``), default parameters unless ``tau_acc``/``tau_mag`` (s)
    or ``bias_clip_deg_s`` are given (VQF clips its gyro-bias estimate at 2 °/s by default: the
    thesis device's 4–5 °/s biases in ``sim:thesis`` need e.g. 6). 9D when the sequence has a magnetometer (and ``use_mag``), else 6D (heading
    arbitrary). Gyro bias estimate in ``extras["gyro_bias"]`` (rad/s, body)."""
    sequence = rest_calibrated(sequence, rest_calibration, "vqf")
    from vqf import VQF

    gyr, acc, mag = _vqf_inputs(sequence, use_mag)
    f = VQF(_rate(sequence), **_vqf_params(tau_acc, tau_mag, bias_clip_deg_s))
    out = f.updateBatch(gyr, acc, mag) if mag is not None else f.updateBatch(gyr, acc)
    return _vqf_track(sequence, out, mag, "vqf", declination_deg)


def run_vqf_offline(sequence: Sequence, *, use_mag: bool = True, tau_acc: float | None = None,
                    tau_mag: float | None = None, bias_clip_deg_s: float | None = None,
                    declination_deg: float | None = None,
                    rest_calibration: str = "auto") -> OrientationTrack:
    """VQF's offline (non-causal) variant ``offlineVQF``."""
    sequence = rest_calibrated(sequence, rest_calibration, "vqf-offline", causal=False)
    from vqf import offlineVQF

    gyr, acc, mag = _vqf_inputs(sequence, use_mag)
    params = _vqf_params(tau_acc, tau_mag, bias_clip_deg_s) or None
    out = offlineVQF(gyr, acc, mag, _rate(sequence), params)
    return _vqf_track(sequence, out, mag, "vqf-offline", declination_deg)


# ----------------------------------------------------------------------------------------------
# the ahrs package: Madgwick (earth frame NWU: gravity +z, field in the x-z plane) and Mahony
# (earth frame ENU: gravity +z, field reference [0, |h_xy|, h_z], i.e. north = +y)

def _initial_quat(acc0: np.ndarray, mag0: np.ndarray | None, frame: str) -> np.ndarray:
    """Body-to-``frame`` quaternion (ENU or NWU) from one accelerometer (specific force, up) and
    magnetometer sample (TRIAD: up from acc, north from the horizontal field); without a
    magnetometer the heading is that of the body's x axis."""
    up = acc0 / np.linalg.norm(acc0)
    if mag0 is not None and np.linalg.norm(np.cross(up, mag0)) > 1e-9:
        east = np.cross(mag0, up)
    else:
        ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        north_guess = ref - up * (ref @ up)
        east = np.cross(north_guess, up)
    east /= np.linalg.norm(east)
    north = np.cross(up, east)
    # rows: the earth axes in body coordinates -> R_earth_body (maps body vectors to earth)
    if frame == "ENU":
        R = np.vstack([east, north, up])
    elif frame == "NWU":
        R = np.vstack([north, -east, up])
    else:
        raise ValueError(frame)
    return rot.from_matrix(R)



def _ahrs_package_track(sequence: Sequence, make_filter, earth_frame: str, name: str, use_mag: bool,
                        declination_deg: float | None, rest_calibration: str) -> OrientationTrack:
    """An ``ahrs``-package filter (``make_filter(rate_hz)``, stepped by ``updateIMU``/``updateMARG``)
    over the rest-calibrated sequence from a one-sample attitude in its ``earth_frame``; the
    track in ENU (geographic with a magnetometer)."""
    sequence = rest_calibrated(sequence, rest_calibration, name)
    gyr, acc = sequence.imu.gyr, sequence.imu.acc
    mag = sequence.imu.mag if (use_mag and sequence.has_mag) else None
    dt = _rate(sequence)
    f = make_filter(1.0 / dt)
    q = np.empty((len(gyr), 4))
    # the state before the first sample: a one-sample attitude (the package's q0 convention)
    qk = _initial_quat(acc[0], None if mag is None else mag[0], earth_frame)
    for k in range(len(gyr)):
        if mag is None:
            qk = f.updateIMU(qk, gyr[k], acc[k], dt=dt)
        else:
            qk = f.updateMARG(qk, gyr[k], acc[k], mag[k], dt=dt)
        q[k] = qk
    q = _enu_from(q, earth_frame)
    if mag is not None:
        q = _geographic(q, _declination_rad(sequence, declination_deg))
    return _track(sequence, q, name)


def run_madgwick_ahrs(sequence: Sequence, *, gain: float = 0.12, use_mag: bool = True,
                      declination_deg: float | None = None,
                      rest_calibration: str = "auto") -> OrientationTrack:
    """The ``ahrs`` package's Madgwick (its own implementation, full-weight magnetometer
    residual), stepped here from an initial state computed in ITS earth frame (NWU): the package's
    batch mode would start a MARG run from an NED e-compass quaternion. ``gain`` β rad/s
    (default: BROAD's best for Madgwick, 0.12). Slow (a Python loop in the package)."""
    from ahrs.filters import Madgwick

    return _ahrs_package_track(sequence, lambda rate_hz: Madgwick(frequency=rate_hz, gain=gain), "NWU",
                               "madgwick-ahrs", use_mag, declination_deg, rest_calibration)


def run_mahony_ahrs(sequence: Sequence, *, k_p: float = 0.74, k_i: float = 0.0012,
                    use_mag: bool = True, declination_deg: float | None = None,
                    rest_calibration: str = "auto") -> OrientationTrack:
    """The ``ahrs`` package's Mahony complementary filter (earth frame ENU), started from a
    one-sample attitude. Defaults: BROAD's best Mahony gains over all trials (Kp 0.74, Ki 0.0012);
    the package's ``k_P``/``k_I`` act like the C code's ``Kp``/``Ki`` (correction ``k_P·e``,
    bias integral ``k_I·e``)."""
    from ahrs.filters import Mahony

    return _ahrs_package_track(sequence, lambda rate_hz: Mahony(frequency=rate_hz, k_P=k_p, k_I=k_i), "ENU",
                               "mahony-ahrs", use_mag, declination_deg, rest_calibration)


# ----------------------------------------------------------------------------------------------
# x-io Fusion (imufusion): deg/s, g, µT; earth frame set by settings.convention


def run_imufusion(sequence: Sequence, *, gain: float = 0.5, use_mag: bool = True,
                  acceleration_rejection_deg: float = 10.0, magnetic_rejection_deg: float = 10.0,
                  rejection_timeout_s: float = 5.0, declination_deg: float | None = None,
                  rest_calibration: str = "auto") -> OrientationTrack:
    """x-io Fusion AHRS (``imufusion``), fed **deg/s** and **g** (µT for the field). Its earth
    frame is the sequence's own (``CONVENTION_ENU`` or ``CONVENTION_NED``), set on the settings
    object after construction (the ``AhrsSettings`` constructor does not take it reliably) and
    the sample rate likewise (``settings.sample_rate``; the update has no time step)."""
    sequence = rest_calibrated(sequence, rest_calibration, "fusion")
    import imufusion

    nav = sequence.nav_frame
    if nav not in ("ENU", "NED"):
        raise ValueError(f"fusion: navigation frame {nav!r} not supported (ENU or NED)")
    rate = 1.0 / _rate(sequence)
    s = imufusion.AhrsSettings()
    s.convention = imufusion.CONVENTION_ENU if nav == "ENU" else imufusion.CONVENTION_NED
    s.gain = float(gain)
    s.gyroscope_range = 2000.0  # deg/s; saturation recovery only
    s.acceleration_rejection = float(acceleration_rejection_deg)
    s.magnetic_rejection = float(magnetic_rejection_deg)
    s.sample_rate = float(rate)
    s.rejection_timeout = int(round(rejection_timeout_s * rate))
    f = imufusion.Ahrs()
    f.set_settings(s)
    expected = imufusion.CONVENTION_ENU if nav == "ENU" else imufusion.CONVENTION_NED
    if s.convention != expected:  # the trap: a silently ignored convention
        raise RuntimeError("imufusion: convention not applied to the settings")
    gyr = np.degrees(sequence.imu.gyr)
    acc = sequence.imu.acc / setup.G
    mag = sequence.imu.mag if (use_mag and sequence.has_mag) else None
    q = np.empty((len(gyr), 4))
    if mag is None:
        for k in range(len(gyr)):
            f.update_no_magnetometer(gyr[k], acc[k])
            q[k] = f.get_quaternion()
    else:
        for k in range(len(gyr)):
            f.update(gyr[k], acc[k], mag[k])
            q[k] = f.get_quaternion()
    # the quaternion is already body -> the sequence's (magnetic) frame
    q_enu = q if nav == "ENU" else rot.enu_from_ned(q)
    if mag is not None:
        q_enu = _geographic(q_enu, _declination_rad(sequence, declination_deg))
    return _track(sequence, q_enu, "fusion")
