"""Estimators × sequences -> a tidy table (one row per sequence and method).

Rows carry the metrics of :mod:`fgfusion.metrics` against the sequence's truth (over
``sequence.meta["score_mask"]`` when a loader sets one, e.g. BROAD's movement phases), the
runtime and throughput, and the sequence's groups (``sequence.meta["groups"]``) for grouped means.
``runtime_s`` and ``samples_per_s`` time the estimate only: a method's one-time costs (its
imports, loading compiled kernels, numba compilation: :meth:`fgfusion.registry.Entry.run_setup`) are paid before its first
row and reported there as ``setup_s`` (0 on its later rows; per method in ``meta["setup_s"]``); a
setup several methods share (the thesis filters' kernels) is paid by the first of them (the others'
rows time their own imports only), and the report says which row paid it for which
(``meta["setup_shared"]``). Each row
names the implementation that computed it (``backend``: the track's, e.g. compiled C or the
numpy reference for the thesis filters).
A method that fails on a sequence gives a row with ``error`` set; the others still run.
"""

from __future__ import annotations

import inspect
import logging
import math
import platform
import time
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime

import numpy as np

from . import __version__, datasets, estimators, sequence_setup
from . import rotations as rot
from .fingerprints import ContentCache, code_digest, code_identity, jsonable, sequence_digest
from .metrics import Scores, score
from .rest import samples_within, upto_mask
from .types import OrientationTrack, Sequence

log = logging.getLogger(__name__)

METRIC_KEYS = ["total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg", "roll_rmse_deg",
               "pitch_rmse_deg", "yaw_rmse_deg", "mean_cov_trace_rad2", "nees_mean"]


@dataclass
class BenchResult:
    rows: list[dict]
    meta: dict
    sequences: list[Sequence] = field(default_factory=list)
    tracks: dict[str, dict[str, OrientationTrack]] = field(default_factory=dict)  # seq -> method -> track

    def to_json(self) -> dict:
        return {"rows": [jsonable(r) for r in self.rows], "meta": jsonable(self.meta)}


SLAM_POSES = ("unknown", "body", "camera")


def load_sequences(specs: list[str], *, slam_file: str | None = None, slam_pose: str = "unknown",
                   camera_calib: str | None = None) -> list[Sequence]:
    """Load datasets; ``slam_file`` replaces their SLAM stream. ``slam_pose`` says what its poses
    are of: "body" (the IMU's, as VIO systems write), "camera", or "unknown" (the camera-to-IMU
    rotation is then estimated and reported); ``camera_calib`` (a Kalibr camchain-imucam.yaml or an
    ASL sensor.yaml) gives the camera-to-IMU rotation for camera poses."""
    if slam_pose not in SLAM_POSES:
        raise ValueError(f"slam pose must be one of {', '.join(SLAM_POSES)}; got {slam_pose!r}")
    seqs: list[Sequence] = []
    for spec in specs:
        for s in datasets.load(spec):
            s.meta.setdefault("dataset", spec)  # rows say which spec a sequence came from
            seqs.append(s)
    q_ic = None
    if camera_calib:
        from .io.camchain import read_camera_to_imu
        q_ic = read_camera_to_imu(camera_calib)
    if slam_file:
        from .io.trajectory import read_trajectory
        # real SLAM logs repeat time stamps (re-published poses): drop the repeats, logged by the reader
        slam = read_trajectory(slam_file, frame="slam", name="slam", on_duplicate="drop")
        for s in seqs:
            s.slam = slam
            s.meta["slam_source"] = slam_file
            s.meta["slam_pose"] = slam_pose
            if q_ic is not None:
                s.meta["q_imu_cam_wxyz"] = q_ic
                if s.camera is not None:
                    s.camera.q_imu_cam_wxyz = q_ic
    return seqs


def _accepts(name: str, key: str) -> bool:
    try:
        sig = inspect.signature(estimators.METHODS[name].load())
    except Exception:  # noqa: BLE001 - a method that cannot load fails later with its own message
        return False
    return key in sig.parameters or any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())


def _takes(name: str, key: str) -> bool:
    """The method names ``key`` among its parameters (not merely through ``**kwargs``)."""
    try:
        return key in inspect.signature(estimators.METHODS[name].load()).parameters
    except Exception:  # noqa: BLE001 - a method that cannot load fails later with its own message
        return False


def _one_time_setup(name: str) -> float:
    """Seconds spent importing method ``name`` and doing its one-time setup; a failure here is left
    to the timed call, which reports it in the row."""
    t0 = time.perf_counter()
    try:
        estimators.METHODS[name].run_setup()
    except Exception as exc:  # noqa: BLE001 - reported by the run itself
        log.debug("setup of %s failed: %s", name, exc)
    return time.perf_counter() - t0


def _method_items(methods) -> list[tuple[str, dict]]:
    """``methods`` as (name, params) pairs: names, (name, params) pairs, or a method-list string."""
    if isinstance(methods, str):
        return estimators.parse_method_list(methods)
    out: list[tuple[str, dict]] = []
    for i, m in enumerate(methods):
        if isinstance(m, str):
            out.append((m, {}))
        elif isinstance(m, tuple) and len(m) == 2 and isinstance(m[0], str) and isinstance(m[1], dict):
            out.append((m[0], dict(m[1])))
        else:
            raise TypeError(f"run_bench: methods[{i}]: expected a name or a (name, params dict) pair, "
                            f"got {m!r:.80}")
        if out[-1][0] not in estimators.METHODS:  # a typo fails before anything runs
            raise ValueError(f"run_bench: methods[{i}]: unknown method {out[-1][0]!r}; "
                             f"known: {', '.join(sorted(estimators.METHODS))}")
    return out


def mag_calibration_summary(seq, track) -> dict | None:
    """The magnetometer calibration the method's field had (the bench row's ``mag_calibration``):
    the graph's own estimate or refusal (``track.mag_calibration``), else a file applied at load
    (``meta["mag_calibration"]``); None without a magnetometer."""
    mc = getattr(track, "mag_calibration", None)
    if mc is None:
        if seq.imu is None or seq.imu.mag is None:
            return None
        mc = seq.meta.get("mag_calibration")
        mc = mc or {"applied": "none"}
    keys = ("applied", "file", "source", "method", "hard_iron_uT", "soft_iron", "sigma", "reason")
    return {k: mc[k] for k in keys if k in mc}


def run_bench(sequences: list[Sequence], methods: list[str | tuple[str, dict]] | str, *,
              calibration: str | None = None, keep_tracks: bool = False,
              progress: bool | None = None, fail_fast: bool = False, euler: bool = True,
              cache: ContentCache | None = None) -> BenchResult:
    """Run every method on every sequence and score it against the truth (``euler=False``: without
    the per-axis Euler errors, see :func:`fgfusion.metrics.score`). ``methods``: names
    (``["ahrs-ekf", "fg-batch"]``), ``(name, params)`` pairs, or a method-list string as on the
    command line (``"thesis,fuse-t2t:rho=0.3"``). ``cache``: what the methods may share (the SLAM
    preparation of ``slam`` and ``fuse-*``; content-keyed, so no row depends on which ran
    before): a new one for this run unless given (a parallel worker passes its own)."""
    from tqdm import tqdm

    cache = cache if cache is not None else ContentCache()

    if isinstance(sequences, Sequence):
        sequences = [sequences]
    for i, s in enumerate(sequences):
        if not isinstance(s, Sequence):
            raise TypeError(f"run_bench: sequences[{i}]: expected a Sequence, got {type(s).__name__}")
    methods = _method_items(methods)

    rows: list[dict] = []
    tracks: dict[str, dict[str, OrientationTrack]] = {}
    pairs = [(s, m, p) for s in sequences for m, p in methods]
    setup_s: dict[str, float] = {}
    setup_paid: dict[str, list[str]] = {}  # setup target -> the methods using it, the payer first
    bar = tqdm(pairs, disable=None if progress is None else not progress, unit="run", leave=False)
    for seq, name, params in bar:
        bar.set_description(f"{name} on {seq.name}")
        params = dict(params)
        if calibration and "calibration" not in params and _accepts(name, "calibration"):
            params["calibration"] = calibration
        row: dict = {"sequence": seq.name, "method": name, "params": params,
                     "groups": list(seq.meta.get("groups", []))}
        if seq.meta.get("dataset"):
            row["dataset"] = seq.meta["dataset"]
        if name not in setup_s:
            # a setup shared with an earlier method is already done (its call returns at once): the
            # row then times only this method's own imports
            setup_s[name] = _one_time_setup(name)
            if estimators.METHODS[name].setup:
                setup_paid.setdefault(estimators.METHODS[name].setup, []).append(name)
            row["setup_s"] = setup_s[name]
        else:
            row["setup_s"] = 0.0
        t0 = time.perf_counter()
        try:
            track = estimators.run(name, seq, cache=cache, **params)
        except Exception as exc:  # noqa: BLE001 - reported in the row; the bench goes on
            if fail_fast:
                raise
            log.warning("%s on %s failed: %s", name, seq.name, exc)
            row.update({k: None for k in METRIC_KEYS})
            row.update(runtime_s=time.perf_counter() - t0, samples=0, samples_per_s=None,
                       error=f"{type(exc).__name__}: {exc}")
            rows.append(row)
            continue
        runtime = time.perf_counter() - t0
        heading_free = bool(np.asarray(track.extras.get("heading_free", False)).any())
        if seq.truth is not None:
            # no heading reference: the heading is a gauge freedom, scored after the best constant
            # heading offset (the "posyaw" alignment of VIO evaluations); the row says so
            sc = score(track, seq.truth, seq.meta.get("score_mask"), align_heading=heading_free,
                       euler=euler)
        else:
            sc = Scores(*([float("nan")] * 6), mean_cov_trace_rad2=None, nees_mean=None, samples=0)
            from .metrics import mean_cov_trace
            sc.mean_cov_trace_rad2 = mean_cov_trace(track)
        row.update(sc.as_dict())
        row.update(runtime_s=runtime, samples_per_s=(len(seq.imu) if seq.imu is not None else len(track)) / runtime
                   if runtime > 0 else None,
                   error=None)
        row["backend"] = track.backend or None
        if "heading_free" in track.extras:
            row["heading_free"] = heading_free
        if _takes(name, "rest_calibration") and seq.imu is not None:
            # the inputs the method ran on: the protocol's rest calibration or the raw samples
            row["inputs"] = sequence_setup.rest_inputs(seq, params.get("rest_calibration", "auto"),
                                                       causal=bool(track.causal))
        row.update(estimate_reach(track))
        al = getattr(track, "alignment", None)
        if al is not None and hasattr(al, "summary"):
            row["slam_status"] = al.summary()
        mc = mag_calibration_summary(seq, track)
        if mc is not None:
            row["mag_calibration"] = mc
        rows.append(row)
        if keep_tracks:
            tracks.setdefault(seq.name, {})[name] = track
    meta = {
        "fgfusion_version": __version__,
        "date_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "sequences": [s.name for s in sequences],
        "methods": [{"name": m, "params": p} for m, p in methods],
        "calibration": calibration,
        # the facts every method of a row started from (each resolves them the same way)
        "setup": {s.name: sequence_setup.resolve(s).as_dict() for s in sequences if s.imu is not None},
        "setup_s": setup_s,
        "setup_shared": {t: m for t, m in setup_paid.items() if len(m) > 1},
        "euler": euler,
        # what computed the numbers (fgfusion.fingerprints): the code, and each sequence's loaded content
        "provenance": {"code": code_identity(), "code_digest": code_digest(),
                       "data_sha256": {s.name: sequence_digest(s) for s in sequences}},
    }
    return BenchResult(rows, meta, sequences if keep_tracks else [], tracks)


def cut_sequence(seq: Sequence, t_cut: float) -> Sequence:
    """``seq`` up to ``t_cut`` (s from its first IMU sample): IMU, SLAM and truth, the end included up
    to :data:`fgfusion.rest.TIME_TOL_S` (as :func:`fgfusion.rest.samples_within`: the same samples
    however the clock's counter started)."""
    t0 = seq.imu.t[0]
    end = t0 + float(t_cut)  # (the truth's and the SLAM's end, as the IMU's)
    n = samples_within(seq.imu.t, t_cut)
    out = replace(seq, imu=seq.imu.slice(0, n),
                  truth=None if seq.truth is None else seq.truth.subset(upto_mask(seq.truth.t, end)))
    if seq.slam is not None:
        s = seq.slam
        keep = upto_mask(s.t, end)
        out.slam = OrientationTrack(s.t[keep], s.quat_wxyz[keep], None if s.cov is None else s.cov[keep], s.frame,
                                    s.valid[keep], {}, s.name)
    if "score_mask" in seq.meta:
        out.meta = dict(seq.meta, score_mask=np.asarray(seq.meta["score_mask"])[:n])
    return out


def future_cut_change(method: str, seq, t_cut: float, prep=lambda s: s) -> tuple[float, OrientationTrack]:
    """The largest change (°) of ``method``'s estimates at t ≤ t_cut − its look-ahead when the
    recording is cut at ``t_cut`` (the future-cut test of an online method: 0 up to round-off when
    it is causal, its preparation included); ``prep``: what is done to a recording before the
    method sees it (a calibration applied), to the whole and to the cut alike. Returns the change
    and the uncut track."""
    full = estimators.run(method, prep(seq))
    part = estimators.run(method, prep(cut_sequence(seq, t_cut)))
    if full.lookahead_s is None or not np.isfinite(full.lookahead_s):
        raise ValueError(f"{method}: its estimate reads {full.lookahead_s} s ahead (offline): no future cut to test")
    t0 = seq.imu.t[0]
    upto = t_cut - full.lookahead_s
    sel = part.t - t0 <= upto
    d = np.degrees(rot.angle_between(full.quat_wxyz[:len(part)][sel], part.quat_wxyz[sel]))
    return float(d.max()), full


def estimate_reach(track: OrientationTrack) -> dict:
    """What a track's estimate at t read, for a row: ``causal`` (samples up to t only),
    ``lookahead_s`` (up to t + this; None: the whole recording, an offline method), ``preparation_s``
    (an online method's preparation decided on this prefix) and ``lookahead`` (the table's cell:
    "causal", "3.2 s", "whole")."""
    la = track.lookahead_s
    if la is None:
        return {"causal": track.causal, "lookahead_s": None, "preparation_s": track.preparation_s, "lookahead": "?"}
    whole = math.isinf(la)
    cell = "whole" if whole else ("causal" if la == 0 else f"{la:.2g} s")
    return {"causal": bool(track.causal), "lookahead_s": None if whole else float(la),
            "preparation_s": track.preparation_s, "lookahead": cell}


def group_means(rows: list[dict], by: str | None) -> list[dict]:
    """Mean of each metric per (group, method). ``by="broad"`` uses the rows' ``groups``; any
    other value (or None) gives only the mean over all sequences ("all")."""
    out: list[dict] = []
    methods = list(dict.fromkeys(method_label(r) for r in rows))
    groups = ["all"]
    if by:
        for r in rows:
            for g in r.get("groups", []):
                if g not in groups:
                    groups.append(g)
    for g in groups:
        for m in methods:
            sel = [r for r in rows if method_label(r) == m and r.get("error") is None
                   and (g == "all" or g in r.get("groups", []))]
            if not sel:
                continue
            agg = {"group": g, "method": m, "sequences": len(sel)}
            for k in METRIC_KEYS + ["samples_per_s"]:
                vals = [r[k] for r in sel if r.get(k) is not None and not _isnan(r[k])]
                agg[k] = float(np.mean(vals)) if vals else None
            out.append(agg)
    return out


def _isnan(v) -> bool:
    return isinstance(v, float) and math.isnan(v)


def _fmt(v, kind: str) -> str:
    if v is None or _isnan(v):
        return "-"
    if kind == "deg":
        return f"{v:.3f}"
    if kind == "sci":
        return f"{v:.4g}"
    if kind == "rate":
        return f"{v / 1e3:.1f}k" if v >= 1e3 else f"{v:.0f}"
    if kind == "s":
        return f"{v:.3f}"
    return str(v)


_COLUMNS = [("total_rmse_deg", "total°", "deg"), ("heading_rmse_deg", "head°", "deg"),
            ("inclination_rmse_deg", "incl°", "deg"), ("roll_rmse_deg", "roll°", "deg"),
            ("pitch_rmse_deg", "pitch°", "deg"), ("yaw_rmse_deg", "yaw°", "deg"),
            ("mean_cov_trace_rad2", "covtrace rad²", "sci"), ("nees_mean", "NEES", "sci")]


def format_table(rows: list[dict], *, first: str = "sequence", extra: list[tuple[str, str, str]] = ()) -> str:
    cols = [(first, first, "str"), ("method", "method", "str")] + _COLUMNS + list(extra)
    cells = [[h for _, h, _ in cols]]
    for r in rows:
        line = [_fmt(r.get(k), kind) if kind != "str" else ("" if r.get(k) is None else str(r[k])) for k, _, kind in cols]
        line[1] = method_label(r)
        if r.get("error"):
            line[2:] = ["failed"] + [""] * (len(cols) - 3)
        cells.append(line)
    widths = [max(len(c[i]) for c in cells) for i in range(len(cols))]
    lines = []
    for j, c in enumerate(cells):
        lines.append("  ".join(x.ljust(w) if i < 2 else x.rjust(w) for i, (x, w) in enumerate(zip(c, widths))).rstrip())
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def method_label(row: dict) -> str:
    """The method with its options as given, the calibration file included (runs with different
    calibrations are different rows of a table, never averaged together)."""
    params = row.get("params") or {}
    opts = ",".join(f"{k}={v}" for k, v in params.items())
    return f"{row['method']}:{opts}" if opts else row["method"]


def format_report(result: BenchResult, group_by: str | None = None) -> str:
    rows = result.rows
    # "scored": samples scored against truth (an estimator without output somewhere, e.g. the SLAM
    # while tracking is lost, is scored only where it has one: compare the counts)
    parts = [format_table(rows, extra=[("samples", "scored", "str"), ("lookahead", "look-ahead", "str"),
                                       ("backend", "backend", "str"),
                                       ("setup_s", "setup s", "s"), ("runtime_s", "time s", "s"),
                                       ("samples_per_s", "samples/s", "rate")])]
    for target, names in (result.meta.get("setup_shared") or {}).items():
        parts.append(f"setup {target}: paid on the first {names[0]} row "
                     f"({result.meta['setup_s'][names[0]]:.2f} s), shared by {', '.join(names[1:])}")
    errors = [r for r in rows if r.get("error")]
    if errors:
        parts.append("")
        parts.extend(f"failed: {method_label(r)} on {r['sequence']}: {r['error']}" for r in errors)
    n_seq = len({r["sequence"] for r in rows})
    if n_seq > 1 or group_by:
        parts.append("")
        parts.append(f"mean over sequences{' per group' if group_by else ''}:")
        parts.append(format_table(group_means(rows, group_by), first="group",
                                  extra=[("sequences", "n", "str"), ("samples_per_s", "samples/s", "rate")]))
    if any(r.get("heading_free") for r in rows):
        parts.append("\nheading_free: the method had no absolute heading reference (no magnetometer); its "
                     "errors are scored after the best constant heading offset (as VIO evaluations' "
                     "'posyaw' alignment), given in the JSON as heading_offset_deg.")
    inputs: dict[str, dict[str, set]] = {}
    for r in rows:
        if r.get("inputs"):
            inputs.setdefault(r["inputs"], {}).setdefault(method_label(r), set()).add(r["sequence"])
    if inputs:
        parts.append("")
        what = {"rest": "the sequence's rest calibration (gyro bias, and at a level rest the accelerometer offset, "
                        "from its initial rest subtracted, as the recording's protocol does; "
                        "rest_calibration=raw for the raw samples)",
                "raw": "the raw samples (the recording's protocol has no rest calibration, or rest_calibration=raw)",
                sequence_setup.SHORT_REST: "the raw samples: the initial rest was too short for the protocol's "
                                           f"rest calibration (under {sequence_setup.MIN_REST_S:g} s; pass rest_s=S)"}
        for mode, by_method in inputs.items():
            n = {len(v) for v in by_method.values()}
            on = f"{n.pop()} sequence(s)" if len(n) == 1 else "some sequences"
            parts.append(f"inputs: {', '.join(by_method)} on {on}: {what[mode]}")
    if any(r.get("lookahead") not in (None, "?") for r in rows):
        prep = sorted({(method_label(r), r["preparation_s"]) for r in rows if r.get("preparation_s") is not None},
                      key=lambda x: x[0])
        parts.append("\nlook-ahead: how far past t each estimate at t read — causal (samples up to t), a "
                     "fixed lag, or the whole recording (offline)" + (
                         "; online methods' preparation (the initial rest, decided on a prefix; estimates "
                         "before it read up to it): " + ", ".join(sorted({m for m, _ in prep})) if prep else ""))
    notes = [r for r in rows if r.get("slam_status")]
    if notes:
        parts.append("")
        parts.extend(f"slam: {method_label(r)} on {r['sequence']}: {r['slam_status']}" for r in notes)
    return "\n".join(parts)
