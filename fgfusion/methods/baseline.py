"""Method ``ahrs-ekf``: the thesis's AHRS EKF (:mod:`kalman_baseline.ahrs_ekf`) on a Sequence.

What the adapter does around the faithful filter:

* units: SI in, the thesis's inside (gyro °/s, bias states °/s; accelerometer and magnetometer
  only enter through ratios); the output bias is converted back to rad/s;
* frames: the filter works in NED (its Euler measurement is NED's). The inclinometer/compass
  formulas hold for any body frame, so the body is left as it is; for an ENU sequence (BROAD,
  EuRoC) the result is converted at the boundary, ``q_ENU = q_NED_ENU⁻¹ ⊗ q_NED`` with
  ``q_NED_ENU = [0, 1/√2, 1/√2, 0]``; the right-perturbation covariance is unchanged by it;
* characterisation: from ``calibration=FILE`` (written by ``fgfusion calibrate``) or else from the
  sequence's initial rest (``rest_s``, else ``meta["rest_s"]``, else detected:
  :mod:`fgfusion.sequence_setup`, as for every method), as the thesis did
  (T2.4, T3.1 -> Q, R). A rest shorter than 2 s is not trusted: the thesis's Q and R are used;
* accelerometer offset (T2.5): subtracted when the rest is known to be level
  (``acc_offset="level"``, or ``"auto"`` with ``meta["rest_level"]`` true); at an unknown tilt an
  offset cannot be told from a tilt, so ``"auto"`` otherwise subtracts nothing;
* declination: ``declination_deg``, else ``meta["mag_declination_deg"]``, else the scenario's
  ``field_declination_deg`` (the site's published declination), else 0 — the thesis used none
  (:mod:`fgfusion.sequence_setup`);
* no magnetometer (EuRoC): no yaw measurement; the heading is the gyro's integral from 0 (logged);
* measurement gating (options; off by default except the gimbal gate): the thesis warns that the
  inclinometer holds only when gravity is the only acceleration and advises giving it less weight
  in motion (3.4.2); ``acc_gate_m_s2`` drops the roll/pitch/yaw measurement of a sample whose
  ``| |f| − g |`` exceeds it (the compass's tilt compensation uses the same corrupted angles);
  ``mag_gate`` drops yaw when ``|m|`` departs from its rest value by more than this fraction, and
  ``dip_gate_deg`` when the angle between f and m departs from its rest value by more;
  ``gimbal_gate_deg`` (default 85°) drops roll and yaw when the measured |pitch| exceeds it (the
  Euler measurement's Jacobian grows as 1/cos²φ; 3.18–3.19's singularity);
* initialisation from the first samples' measured angles (up to 10, at rest) and a zero bias (as
  the thesis's fig. 3.14), or the rest's mean (``init_bias="rest"``).

Output: ``cov`` = 3×3 right-perturbation rotation covariance (rad²), ``extras["quat_cov_trace"]``
the exact 4×4 trace (the thesis's metric), ``extras["gyro_bias"]`` and ``["gyro_bias_sigma"]``
(rad/s), ``["innovation"]`` (N, 3) rad (NaN where a component was not measured), ``["nis"]``,
``["measured_euler"]`` (N, 3) the inclinometer/compass angles (NED, rad), ``["measurement_used"]``
(N, 3) the components left after the gates, ``["update_accepted"]`` (N,) bool.
"""

from __future__ import annotations

import inspect
import logging
from types import SimpleNamespace

import numpy as np

from kalman_baseline import ahrs_ekf as kb_ekf
from kalman_baseline import sensors as kb_sensors

from .. import calibration as cal_mod
from .. import rotations as rot
from .. import sequence_setup as setup
from ..registry import check_keywords, check_types
from ..rest import samples_within
from ..types import OrientationTrack, Sequence

log = logging.getLogger(__name__)


def _initial_angles(z: np.ndarray, n: int) -> np.ndarray:
    zz = z[:max(1, n)]
    roll = np.arctan2(np.mean(np.sin(zz[:, 0])), np.mean(np.cos(zz[:, 0])))
    pitch = float(np.mean(zz[:, 1]))
    yaw = zz[:, 2]
    yaw = yaw[np.isfinite(yaw)]
    y = float(np.arctan2(np.mean(np.sin(yaw)), np.mean(np.cos(yaw)))) if yaw.size else np.nan
    return np.array([roll, pitch, y])


def characterise_for_ekf(imu, *, calibration=None, rest_s: float | None = None,
                         noise: str = "characterised", init_bias: str = "zero", acc_offset: str = "none",
                         declination_deg: float = 0.0, source: str = "") -> dict:
    """The characterisation the EKF is built from (T2.4, T2.5, T3.1): a calibration (file written
    by ``fgfusion calibrate``, or its dict) or the initial rest of ``imu`` (``rest_s``; None =
    detected), characterised when ``noise="characterised"``, ``init_bias="rest"`` or
    ``acc_offset="level"`` needs it and the rest is at least 2 s (else None: the thesis's Q, R).

    Returns ``{"calibration": dict | None, "acc_offset_m_s2": (3,), "n_init": samples to
    initialise the attitude from (≤ 10, inside the rest), "rest_s": the rest used (None with a
    calibration)}``. ``acc_offset``: ``"level"`` or ``"none"`` (already resolved from "auto")."""
    cal = None
    rest_used = None
    if calibration is not None:
        cal = cal_mod.load(calibration) if not isinstance(calibration, dict) else calibration
        acc_off = np.asarray(cal["acc_offset_m_s2"], dtype=float)
        n_init = min(10, len(imu))
        log.info("ahrs-ekf: calibration from %s", calibration if isinstance(calibration, str) else "dict")
    else:
        rest = rest_s
        if rest is None:
            rest = cal_mod.detect_rest(imu)
            log.info("ahrs-ekf: %s: detected an initial rest of %.2f s", source, rest)
        rest_used = float(rest)
        n_rest = samples_within(imu.t, float(rest))
        n_init = min(10, max(1, n_rest))
        if noise == "characterised" or init_bias == "rest" or acc_offset == "level":
            if float(rest) >= setup.MIN_REST_S and n_rest >= 10:
                cal = cal_mod.characterise_imu(imu, float(rest), acc_offset=acc_offset,
                                               declination_deg=declination_deg, source=source)
            else:
                log.warning("ahrs-ekf: %s: rest of %.2f s is too short to characterise; "
                            "using the thesis's Q and R", source, float(rest))
        acc_off = np.asarray(cal["acc_offset_m_s2"]) if cal is not None else np.zeros(3)
    return {"calibration": cal, "acc_offset_m_s2": acc_off, "n_init": n_init, "rest_s": rest_used}


def ekf_params(cal: dict | None, z: np.ndarray, n_init: int, dt: float, *, noise: str = "characterised",
               exact_step: bool = False, bias_walk: str = "thesis", bias_walk_deg_s_sqrt_s: float | None = None,
               norm: str = "project", invariant_pitch: bool = False, quat_noise: str = "thesis",
               init_bias: str = "zero", nis_gate: float | None = None, nis_mode: str = "inflate",
               nis_gate_reset_samples: int | None = None, r_sigma_deg=None,
               bias_sigma0_deg_s: float = 10.0) -> kb_ekf.AhrsEkfParams:
    """The EKF's parameters from a characterisation (:func:`characterise_for_ekf`'s
    ``calibration``; None = the thesis's Q, R, 3.39/3.42), with ``x0`` from the first ``n_init``
    measured angles ``z`` (N, 3) and a zero bias (``init_bias="zero"``) or the rest's
    (``"rest"``). ``dt`` (s): the step that a characterised bias walk (``σ_bw² Δt``) is scaled by.
    The one place where ``ahrs-ekf`` (batch and live) and the fusion models build their filter;
    the options are :func:`run_ahrs_ekf`'s."""
    P0 = np.diag([bias_sigma0_deg_s**2] * 3 + [1e-3] * 4)
    opts = dict(exact_step=bool(exact_step), norm=norm, invariant_pitch=bool(invariant_pitch), P0=P0,
                quat_noise=quat_noise, nis_gate=None if nis_gate is None else float(nis_gate), nis_mode=nis_mode,
                nis_gate_reset_samples=nis_gate_reset_samples)
    if noise == "characterised" and cal is not None:
        c = dict(cal)
        c["Q_diag"], c["R_diag"] = _floored(c["Q_diag"], c["R_diag"], c.get("gyro_sigma_deg_s"))
        if bias_walk_deg_s_sqrt_s is not None:
            c["bias_walk_deg_s_sqrt_s"] = [float(bias_walk_deg_s_sqrt_s)] * 3
        if bias_walk == "characterised" and "bias_walk_deg_s_sqrt_s" not in c:
            c["bias_walk_deg_s_sqrt_s"] = [0.02] * 3
        params = kb_ekf.AhrsEkfParams.from_characterisation(c, bias_walk=bias_walk, dt=dt, **opts)
    else:
        k_walk = 0.02 if bias_walk_deg_s_sqrt_s is None else bias_walk_deg_s_sqrt_s
        params = kb_ekf.AhrsEkfParams.thesis(bias_walk=bias_walk, bias_walk_deg_s_sqrt_s=k_walk,
                                             dt=dt, **opts)
    if r_sigma_deg is not None:
        sig = np.broadcast_to(np.asarray(_as_floats(r_sigma_deg), dtype=float), (3,))
        params.R = np.diag(np.radians(sig) ** 2)
    bias0 = np.zeros(3)
    if init_bias == "rest":
        if cal is None:
            raise ValueError("ahrs-ekf: init_bias='rest' needs a rest of at least 2 s or a calibration")
        bias0 = np.asarray(cal["gyro_bias_deg_s"], dtype=float)
    params.x0 = kb_ekf.initial_state(_initial_angles(z, n_init), bias0)
    return params


MOUNT_LEVEL_AUTO_DEG = 45.0


def _level_mount(sequence: Sequence, mount: str) -> np.ndarray | None:
    """``mount``: "none", "level" or "auto". The thesis's Euler-angle filter is singular at ±90°
    pitch (its inclinometer and 3.19) and degrades well before; it was used with the board held
    level. A sensor mounted tilted (EuRoC's ADIS16448 sits with x near vertical) is therefore run in
    a *levelled body frame* b': the smallest constant rotation taking the initial specific force to
    the nearest z pole of the body (so a level board in any z-up or z-down convention is left
    alone). "auto" levels when the initial tilt from that pole exceeds 45°. Returns ``q_b'b``
    (b vectors → b') or None."""
    if mount not in ("none", "level", "auto"):
        raise ValueError(f"ahrs-ekf: mount must be 'none', 'level' or 'auto', got {mount!r}")
    if mount == "none":
        return None
    imu = sequence.imu
    n = max(2, samples_within(imu.t, 0.5))  # the first 0.5 s, its end included whatever the clock's start
    u = imu.acc[:n].mean(axis=0)
    u = u / np.linalg.norm(u)
    pole = np.array([0.0, 0.0, 1.0 if u[2] >= 0 else -1.0])
    tilt = float(np.degrees(rot.angle_between_vectors(u, pole)))
    if mount == "auto" and tilt <= MOUNT_LEVEL_AUTO_DEG:
        return None
    axis = np.cross(u, pole)
    q = rot.exp(axis / np.linalg.norm(axis) * np.radians(tilt)) if tilt > 1e-9 else np.array([1.0, 0, 0, 0])
    log.info("ahrs-ekf: %s: the sensor starts %.0f° from level; the filter runs in a levelled body frame "
             "(mount='%s'), results are rotated back", sequence.name, tilt, mount)
    return q


def _rotated_body(sequence: Sequence, q_level_body: np.ndarray) -> Sequence:
    """The sequence with its IMU's vectors expressed in the levelled body frame b'."""
    from dataclasses import replace

    imu = sequence.imu
    R = rot.to_matrix(q_level_body)
    imu2 = replace(imu, gyr=imu.gyr @ R.T, acc=imu.acc @ R.T, mag=None if imu.mag is None else imu.mag @ R.T)
    return replace(sequence, imu=imu2)


def unlevel(q_nb_level: np.ndarray, rot_cov: np.ndarray, q_level_body: np.ndarray | None):
    """The filter's output in the levelled body b' back in the sensor's body b:
    ``q_nb = q_nb' ⊗ q_b'b`` and ``Σ_b = R_bb' Σ_b' R_bb'ᵀ`` (right perturbation)."""
    if q_level_body is None:
        return q_nb_level, rot_cov
    R = rot.to_matrix(rot.conj(q_level_body))
    return rot.mul(q_nb_level, q_level_body), R @ rot_cov @ R.T


def _ekf_options(options: dict) -> SimpleNamespace:
    """``options`` over :func:`run_ahrs_ekf`'s defaults (unknown ones refused, kinds checked)."""
    check_keywords(run_ahrs_ekf, options, "method ahrs-ekf")
    check_types(run_ahrs_ekf, options, "method ahrs-ekf")
    sig = inspect.signature(run_ahrs_ekf).parameters
    opts = {k: p.default for k, p in sig.items() if k not in ("sequence", "backend")}
    unused = set(options) - set(opts)
    if unused:
        raise ValueError(f"ahrs-ekf inputs: {', '.join(sorted(unused))} is not an input option")
    opts.update(options)
    return SimpleNamespace(**opts)


def thesis_inputs(sequence: Sequence, **options) -> dict:
    """What :func:`run_ahrs_ekf` feeds the filter, for the fusion models (same options, same
    defaults): ``{"gyr_deg_s", "dt", "z" (the gated measurement, NaN = not used), "z_measured",
    "params" (AhrsEkfParams with x0 set), "rest_s", "calibration", "acc_offset_m_s2",
    "declination_deg"}``. The options are :func:`run_ahrs_ekf`'s (its signature and docstring: written once)."""
    o = _ekf_options(options)
    nav = sequence.nav_frame
    if nav not in ("NED", "ENU"):
        raise ValueError(f"ahrs-ekf: navigation frame {nav!r} not supported (NED or ENU)")
    q_level_body = _level_mount(sequence, o.mount)
    if q_level_body is not None:
        sequence = _rotated_body(sequence, q_level_body)
    imu = sequence.imu
    if o.noise not in ("characterised", "thesis"):
        raise ValueError(f"ahrs-ekf: noise must be 'characterised' or 'thesis', got {o.noise!r}")
    if o.init_bias not in ("zero", "rest"):
        raise ValueError(f"ahrs-ekf: init_bias must be 'zero' or 'rest', got {o.init_bias!r}")
    if o.acc_offset not in setup.ACC_OFFSET_MODES:
        raise ValueError(f"ahrs-ekf: acc_offset must be 'auto', 'level' or 'none', got {o.acc_offset!r}")
    if len(imu) < 2:
        raise ValueError(f"ahrs-ekf: {sequence.name} has {len(imu)} IMU sample(s); need at least 2")
    # the sequence's facts, resolved as for every other method (fgfusion.sequence_setup)
    dec_deg = setup.declination_deg(sequence, o.declination_deg)
    offset_mode = setup.acc_offset_mode(sequence, o.acc_offset)
    # a causal filter: the rest as known when it ends (a prefix decision: its preparation time)
    rest, prep = setup.rest_preparation(sequence, o.rest_s) if o.calibration is None else (o.rest_s, 0.0)

    # -- characterisation (T2.4, T2.5, T3.1) --------------------------------------------------
    ch = characterise_for_ekf(imu, calibration=o.calibration, rest_s=rest, noise=o.noise, init_bias=o.init_bias,
                              acc_offset=offset_mode, declination_deg=dec_deg, source=sequence.name)
    cal, acc_off, n_init, rest_used = ch["calibration"], ch["acc_offset_m_s2"], ch["n_init"], ch["rest_s"]

    # -- measurements: inclinometer + compass (3.31–3.35) --------------------------------------
    z = kb_sensors.measure_angles(imu.acc - acc_off, imu.mag, np.radians(dec_deg))
    n_ref = n_init if cal is None else max(n_init, int(cal.get("samples", n_init)))
    gated = _gate(z, imu.acc - acc_off, imu.mag, n_ref, o.acc_gate_m_s2, o.mag_gate, o.dip_gate_deg, o.gimbal_gate_deg)
    if gated.any():
        log.info("ahrs-ekf: %s: gates dropped %d roll/pitch and %d yaw measurements of %d",
                 sequence.name, int(gated[:, 0].sum()), int(gated[:, 2].sum()), len(z))
    z_used = np.where(gated, np.nan, z)
    if imu.mag is None:
        log.info("ahrs-ekf: %s has no magnetometer: no yaw measurement, heading from the gyro "
                 "(starting at 0)", sequence.name)

    # -- parameters -----------------------------------------------------------------------------
    dts = np.diff(imu.t)
    dt_med = float(np.median(dts))
    reset = None if o.nis_gate_reset_s is None else max(1, int(round(float(o.nis_gate_reset_s) / dt_med)))
    params = ekf_params(cal, z, n_init, dt_med, noise=o.noise, exact_step=o.exact_step, bias_walk=o.bias_walk,
                        bias_walk_deg_s_sqrt_s=o.bias_walk_deg_s_sqrt_s, norm=o.norm,
                        invariant_pitch=o.invariant_pitch, quat_noise=o.quat_noise, init_bias=o.init_bias,
                        nis_gate=o.nis_gate, nis_mode=o.nis_mode, nis_gate_reset_samples=reset,
                        r_sigma_deg=o.r_sigma_deg, bias_sigma0_deg_s=o.bias_sigma0_deg_s)

    # the EKF integrates forward (3.37: sample k over [t_k, t_k+1]); a recording's gyro is backward
    gyr = setup.gyro_rates(sequence, "forward")
    return {"gyr_deg_s": np.degrees(gyr), "dt": dts, "z": z_used, "z_measured": z, "params": params,
            "q_level_body": q_level_body,
            "rest_s": None if rest_used is None else float(rest_used), "preparation_s": prep, "calibration": cal,
            "acc_offset_m_s2": acc_off, "declination_deg": dec_deg}


def run_ahrs_ekf(sequence: Sequence, *, calibration: str | None = None, rest_s: float | None = None,
                 noise: str = "characterised", exact_step: bool = False, bias_walk: str = "thesis",
                 bias_walk_deg_s_sqrt_s: float | None = None, norm: str = "project",
                 invariant_pitch: bool = False, quat_noise: str = "thesis", acc_offset: str = "auto",
                 declination_deg: float | None = None, init_bias: str = "zero",
                 acc_gate_m_s2: float | None = None, mag_gate: float | None = None,
                 dip_gate_deg: float | None = None, gimbal_gate_deg: float | None = 85.0,
                 nis_gate: float | None = None, nis_mode: str = "inflate", r_sigma_deg=None,
                 nis_gate_reset_s: float | None = None,
                 bias_sigma0_deg_s: float = 10.0, mount: str = "auto", backend: str = "auto") -> OrientationTrack:
    """The thesis's 7-state AHRS EKF (3.36–3.42); see the module doc.

    ``noise``: ``"characterised"`` (Q, R from the calibration file or the initial rest) or
    ``"thesis"`` (Q, R as printed, 3.39/3.42). ``bias_walk``: ``"thesis"`` (Q's bias terms =
    the gyro's noise variance per step) or ``"characterised"`` (``σ_bw² Δt``, σ_bw in °/s/√s from the
    characterisation's Allan bound, or ``bias_walk_deg_s_sqrt_s``). ``exact_step``: (3.24)
    instead of (3.37). ``norm``/``invariant_pitch``: the quaternion-norm treatment
    (:mod:`kalman_baseline.ahrs_ekf`). ``quat_noise``: ``"thesis"`` (σ²g·I₄ per step, 3.39) or
    ``"gyro"`` (the gyro's characterised white noise carried through the process, not the
    thesis's). ``acc_offset``: ``"auto"``, ``"level"``, ``"none"``.
    ``init_bias``: ``"zero"`` or ``"rest"``. Gates (``acc_gate_m_s2``, ``mag_gate``,
    ``dip_gate_deg``, ``gimbal_gate_deg``): see the module doc; ``None`` switches one off.
    ``r_sigma_deg``: override R with these σ's (°; one number or roll,pitch,yaw), e.g. for real
    motion, where the rest's R ignores the accelerations. ``nis_gate``, ``nis_mode`` (``"inflate"`` | ``"reject"``), ``nis_gate_reset_s``: innovation
    gating of :class:`kalman_baseline.ahrs_ekf.AhrsEkfParams` (not the thesis's). ``bias_sigma0_deg_s``: initial bias σ (°/s).
    ``mount``: "auto" | "level" | "none" — run the filter in a levelled body frame when the sensor
    starts far from level (:func:`_level_mount`; not the thesis's, which assumed a level board).
    ``backend``: ``"auto"`` (the compiled kernels when available), ``"compiled"``, ``"python"``.
    The inputs are built by :func:`thesis_inputs` (which takes every other option)."""
    options = {k: v for k, v in locals().items() if k not in ("sequence", "backend")}
    imu = sequence.imu
    nav = sequence.nav_frame
    inp = thesis_inputs(sequence, **options)
    z, z_used = inp["z_measured"], inp["z"]
    out = kb_ekf.run(inp["gyr_deg_s"], inp["dt"], z_used, inp["params"], backend=backend)

    q, cov = unlevel(out["quat"], out["rot_cov"], inp["q_level_body"])
    if nav == "ENU":
        q = rot.enu_from_ned(q)
    if inp["q_level_body"] is not None or out["backend"] != "compiled":
        # the kernels' G P Gᵀ is symmetric by construction; numpy's products and the unlevelling
        # are symmetric to rounding only
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    extras = {
        "quat_cov_trace": out["quat_cov_trace"],
        "gyro_bias": np.radians(out["bias_deg_s"]),
        "gyro_bias_sigma": np.radians(np.sqrt(np.maximum(out["bias_var"], 0.0))),
        "innovation": out["innovation"],
        "nis": out["nis"],
        "measured_euler": z,
        "measurement_used": np.isfinite(z_used),
        "update_accepted": out["accepted"],
        "heading_free": np.full(len(imu), imu.mag is None),  # no compass: the heading is the gyro's, from 0
    }
    return OrientationTrack(imu.t, q, cov=cov, frame=nav, extras=extras, name="ahrs-ekf",  # it normalises q
                            backend=kb_ekf.BACKEND_LABELS[out["backend"]],
                            causal=True, lookahead_s=0.0, preparation_s=inp["preparation_s"])


def _as_floats(v):
    if isinstance(v, str):  # from a CLI option "1+1+3" (',' separates options)
        return [float(x) for x in v.replace("+", " ").replace("/", " ").split()]
    return v


def _gate(z, acc, mag, n_ref, acc_gate, mag_gate, dip_gate_deg, gimbal_gate_deg) -> np.ndarray:
    """(N, 3) bool: measurement components to drop (module doc)."""
    drop = np.zeros(z.shape, bool)
    if acc_gate is not None:
        bad = np.abs(np.linalg.norm(acc, axis=1) - setup.G) > float(acc_gate)
        drop |= bad[:, None]
    if gimbal_gate_deg is not None:
        bad = np.abs(z[:, 1]) > np.radians(float(gimbal_gate_deg))
        drop[:, 0] |= bad
        drop[:, 2] |= bad
    if mag is not None and (mag_gate is not None or dip_gate_deg is not None):
        n_ref = max(1, min(n_ref, len(z)))
        mn = np.linalg.norm(mag, axis=1)
        if mag_gate is not None:
            ref = np.median(mn[:n_ref])
            drop[:, 2] |= np.abs(mn / ref - 1.0) > float(mag_gate)
        if dip_gate_deg is not None:
            an = np.linalg.norm(acc, axis=1)
            cosd = np.sum(acc * mag, axis=1) / np.maximum(an * mn, 1e-300)
            dip = np.arccos(np.clip(cosd, -1, 1))
            drop[:, 2] |= np.abs(dip - np.median(dip[:n_ref])) > np.radians(float(dip_gate_deg))
    return drop


def _floored(q_diag, r_diag, gyro_sigma) -> tuple[list, list]:
    """Guard against a noise-free rest (simulations): a zero σ would give an infinite 1/σ² (3.38)
    or a zero R; floor σ_gyro at 1e-3 °/s and R at (1e-3 °)²."""
    q = np.array(q_diag, dtype=float)
    r = np.array(r_diag, dtype=float)
    if (gyro_sigma is not None and (np.asarray(gyro_sigma) < 1e-3).any()) or not np.all(np.isfinite(q)):
        sig = np.maximum(np.asarray(gyro_sigma if gyro_sigma is not None else np.sqrt(q[:3]), float), 1e-3)
        q = kb_sensors.process_noise_diag(sig)
    floor = np.radians(1e-3) ** 2
    r = np.where(np.isfinite(r), np.maximum(r, floor), r)
    return q.tolist(), r.tolist()


# The thesis's filter made to survive real motion (BROAD): none of these are the thesis's. The
# rest's R ignores the accelerations and magnetic disturbances of real motion, and the thesis's Q
# makes the filter follow its (then wrong) measurement; so: the gyro's own noise on the
# quaternion, a characterised bias walk, the rest's bias as the start, R of a few degrees, the
# Huber-like NIS down-weighting, and acceleration / field-norm gates. Chosen on BROAD's 22
# trials (mean total RMSE over the movement phases 4.3° vs 47.6° for the thesis's settings); see
# docs in the report. Every value can be overridden.
ROBUST = dict(bias_walk="characterised", quat_noise="gyro", init_bias="rest", r_sigma_deg=(5.0, 5.0, 10.0),
              nis_gate=5.0, nis_mode="inflate", acc_gate_m_s2=1.0, mag_gate=0.05)


def run_ahrs_ekf_robust(sequence: Sequence, **params) -> OrientationTrack:
    """``ahrs-ekf`` with the :data:`ROBUST` settings (overridable by keyword)."""
    check_keywords(run_ahrs_ekf, params, "method ahrs-ekf-robust")
    check_types(run_ahrs_ekf, params, "method ahrs-ekf-robust")
    opts = dict(ROBUST)
    opts.update(params)
    track = run_ahrs_ekf(sequence, **opts)
    track.name = "ahrs-ekf-robust"
    return track


def _robust_resolved(**params) -> dict:
    """ahrs-ekf-robust's parameters as it runs them (fgfusion.store keys rows on these)."""
    import inspect

    sig = list(inspect.signature(run_ahrs_ekf).parameters.values())[1:]
    return {**{p.name: p.default for p in sig if p.default is not inspect.Parameter.empty}, **ROBUST, **params}


run_ahrs_ekf_robust.resolve_params = _robust_resolved
