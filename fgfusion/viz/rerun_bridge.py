"""Log runs to rerun (the only fgfusion module that imports rerun).

Offline runs go through :func:`log_run`, which sends whole columns (``rr.send_columns``) on one
timeline, ``time`` (seconds, a duration): per-sample ``rr.log`` is ~500× slower (see
``benchmarks/bench_rerun_log.py``). Live streams go through :class:`LiveLogger`.

Entity tree written by :func:`log_run` (``<m>`` is a method name, escaped for rerun paths):

* ``world``                       view coordinates of the navigation frame (NED: x north, y east,
                                  z down; ENU: z up), static;
* ``world/<m>``                   a static translation so the bodies stand side by side;
* ``world/<m>/body``              the orientation ``q_nb`` as ``Transform3D.quaternion`` (xyzw;
                                  only the samples the track marks ``valid``, as everywhere below),
                                  with axes and a board-shaped box (static);
  ``<m>`` is ``truth`` for the reference and ``slam_stream`` for the raw SLAM stream (the camera
  in the SLAM's own world frame, so it is *not* aligned with the others);
* ``plots/euler/{roll,pitch,yaw}/<m>``   ZYX Euler angles, degrees (thesis figs 5.2–5.5);
* ``plots/error/<m>``             total error against truth, degrees (``metrics.total_error``);
* ``plots/cov_trace/<m>``         trace of the 4×4 quaternion covariance, rad² (the thesis's
                                  metric: ``extras["quat_cov_trace"]`` or ``trace(Σ)/4``), and
  ``plots/cov_trace_log10/<m>``   its log10 (rerun's plots have no log axis; the traces span
                                  orders of magnitude, so the default layout shows this one);
* ``plots/gyro_bias/{x,y,z}/<m>`` ``extras["gyro_bias"]`` in deg/s (and ``truth`` when the
                                  simulator's true bias is known);
* ``plots/innovation/<m>/<i>``    component ``i`` of ``extras["innovation"]`` as stored (rad for
                                  the thesis's Euler-angle innovations); NaN rows (no update) skipped;
* ``plots/nis/<m>``              ``extras["nis"]`` (normalised innovation squared) as stored;
* ``plots/nees/<m>``              NEES against truth (``metrics.nees``) where the track has a cov,
                                  and ``plots/nees/expected`` = 3 (its mean for a consistent filter).

A track with ``extras["features"]`` (``monoslam``'s per-image records) also gets the SLAM's
feature-level view — what a user looks at to see why it lost track — one row per image:

* ``slam/<m>/world``                     the SLAM's own world (its first camera frame; OpenCV axes);
* ``slam/<m>/world/camera``              the camera pose (``Transform3D``: centre, ``q_wc``);
* ``slam/<m>/world/camera/image``        ``Pinhole`` (the frustum in 3-D) and the image (JPEG);
* ``.../image/predicted``                ``Points2D``: predicted pixel of every feature in view
                                         (labelled by feature id; grey where not searched);
* ``.../image/ellipses``                 ``LineStrips2D``: their 95 % search ellipses (χ²₂ = 5.99);
* ``.../image/inliers``, ``.../image/rejected``   ``Points2D``: matched measurements the EKF used
                                         (green) and those 1-point RANSAC rejected (red);
* ``slam/<m>/world/map``                 ``Points3D``: the map (inverse-depth features at their
                                         current depth; blue, converted XYZ points: yellow);
* ``plots/slam/<m>/{searched,inliers,rejected}``  counts per image.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from .. import metrics
from .. import rotations as rot
from ..types import OrientationTrack, Sequence
from . import _common
from ._common import aligned_slam, cov_trace, has_display, true_bias_deg_s, truth_at

__all__ = ["log_run", "LiveLogger", "summarize", "entity_part", "build_blueprint", "ellipse_points",
           "EULER_NAMES", "TIMELINE"]

log = logging.getLogger(__name__)

TIMELINE = "time"
EULER_NAMES = ("roll", "pitch", "yaw")
_AXES = ("x", "y", "z")
# the bodies stand in a row along the nav frame's y axis, this far apart (m, arbitrary units)
_SPACING = 1.6
_BOX_HALF = (0.5, 0.3, 0.06)

# tab10 plus a few; truth is drawn light grey, the raw SLAM stream orange-brown
_PALETTE = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (23, 190, 207),
            (227, 119, 194), (188, 189, 34), (140, 86, 75), (255, 127, 14), (127, 127, 127),
            (0, 0, 128), (128, 0, 0)]
_TRUTH_COLOR = (200, 200, 200)
_SLAM_COLOR = (255, 160, 60)


def entity_part(name: str) -> str:
    """A method name as one rerun entity-path part (``:``, ``=``, ``/``, spaces escaped)."""
    return rr.escape_entity_path_part(name)


def _time(t: np.ndarray) -> list:
    return [rr.TimeColumn(TIMELINE, duration=np.asarray(t, dtype=np.float64))]


def _view_coordinates(frame: str):
    f = frame.upper()
    if f == "NED":
        return rr.ViewCoordinates.RIGHT_HAND_Z_DOWN
    if f == "ENU":
        return rr.ViewCoordinates.RIGHT_HAND_Z_UP
    return None


class _Log:
    """Thin helper holding the recording and the per-series styling already sent."""

    def __init__(self, rec: rr.RecordingStream):
        self.rec = rec

    def series(self, path: str, t: np.ndarray, y: np.ndarray, color, name: str) -> int:
        y = np.asarray(y, dtype=np.float64)
        keep = np.isfinite(y)
        if not keep.any():
            return 0
        if not keep.all():
            t, y = np.asarray(t)[keep], y[keep]
        rr.log(path, rr.SeriesLines(colors=[color], names=[name], widths=[1.5]), static=True,
               recording=self.rec)
        rr.send_columns(path, indexes=_time(t), columns=rr.Scalars.columns(scalars=y),
                        recording=self.rec)
        return int(y.shape[0])

    def body(self, part: str, slot: int, t: np.ndarray, q_wxyz: np.ndarray, color, label: str) -> None:
        base = f"world/{part}"
        rr.log(base, rr.Transform3D(translation=[0.0, slot * _SPACING, 0.0]), static=True,
               recording=self.rec)
        rr.log(f"{base}/body", rr.TransformAxes3D(axis_length=0.8), static=True, recording=self.rec)
        rr.log(f"{base}/body", rr.Boxes3D(half_sizes=[_BOX_HALF], colors=[color], labels=[label],
                                          fill_mode="solid"), static=True, recording=self.rec)
        rr.send_columns(f"{base}/body", indexes=_time(t),
                        columns=rr.Transform3D.columns(quaternion=rot.wxyz_to_xyzw(q_wxyz)),
                        recording=self.rec)

    def cov(self, part: str, t: np.ndarray, trace: np.ndarray, color, label: str) -> None:
        self.series(f"plots/cov_trace/{part}", t, trace, color, label)
        with np.errstate(divide="ignore", invalid="ignore"):
            lg10 = np.where(trace > 0, np.log10(trace), np.nan)
        self.series(f"plots/cov_trace_log10/{part}", t, lg10, color, label)

    def euler(self, part: str, t: np.ndarray, q_wxyz: np.ndarray, color, label: str) -> None:
        eul = np.degrees(rot.euler_zyx(q_wxyz))
        for i, ang in enumerate(EULER_NAMES):
            self.series(f"plots/euler/{ang}/{part}", t, eul[:, i], color, label)


def build_blueprint(methods: list[str], *, has_truth: bool = True, has_bias: bool = False,
                    has_innovation: bool = False, has_nees: bool = False, has_cov: bool = True,
                    has_nis: bool = False, slam_features: tuple[str, ...] = ()):
    """The default layout: 3-D bodies and the error on the left, Euler angles per axis in the
    middle, tabs with covariance trace, bias, innovations and NEES on the right."""
    left = [rrb.Spatial3DView(origin="/world", name="orientations (side by side)")]
    if has_truth:
        left.append(rrb.TimeSeriesView(origin="/plots/error", name="total error vs truth (deg)"))
    middle = [rrb.TimeSeriesView(origin=f"/plots/euler/{a}", name=f"{a} (deg)") for a in EULER_NAMES]
    tabs = []
    if has_cov:
        tabs.append(rrb.TimeSeriesView(origin="/plots/cov_trace_log10", name="log10 cov trace (rad²)"))
        tabs.append(rrb.TimeSeriesView(origin="/plots/cov_trace", name="cov trace (rad²)"))
    if has_bias:
        tabs.append(rrb.Vertical(*[rrb.TimeSeriesView(origin=f"/plots/gyro_bias/{a}",
                                                      name=f"gyro bias {a} (deg/s)") for a in _AXES],
                                 name="gyro bias"))
    if has_innovation:
        tabs.append(rrb.TimeSeriesView(origin="/plots/innovation", name="innovations"))
    if has_nis:
        tabs.append(rrb.TimeSeriesView(origin="/plots/nis", name="NIS"))
    if has_nees:
        tabs.append(rrb.TimeSeriesView(origin="/plots/nees", name="NEES (3 expected)"))
    for part in slam_features:
        tabs.insert(0, rrb.Vertical(
            rrb.Spatial2DView(origin=f"/slam/{part}/world/camera/image", name=f"{part}: image, features"),
            rrb.Spatial3DView(origin=f"/slam/{part}/world", name=f"{part}: camera and map"),
            rrb.TimeSeriesView(origin=f"/plots/slam/{part}", name=f"{part}: matches"), name=f"{part} features"))
    parts = [rrb.Vertical(*left, row_shares=[2, 1] if len(left) == 2 else None), rrb.Vertical(*middle)]
    if tabs:
        parts.append(rrb.Tabs(*tabs))
    return rrb.Blueprint(rrb.Horizontal(*parts, column_shares=[3, 3, 2][:len(parts)]),
                         collapse_panels=False)


def log_run(path: str, sequence: Sequence, tracks: dict[str, OrientationTrack], *,
            application_id: str = "fgfusion", blueprint: bool = True) -> None:
    """Write one run (a sequence and the methods' tracks) to the ``.rrd`` file ``path``.

    The file is complete when this returns. Tracks must be in ``sequence.nav_frame``.
    """
    for name, tr in tracks.items():
        if not isinstance(tr, OrientationTrack):
            raise ValueError(f"log_run: tracks[{name!r}] is a {type(tr).__name__}, not an OrientationTrack")
        if tr.frame != sequence.nav_frame:
            raise ValueError(f"log_run: tracks[{name!r}] is in frame {tr.frame!r}, the sequence's "
                             f"navigation frame is {sequence.nav_frame!r}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id, recording_id=f"{application_id}:{sequence.name}")
    truth = sequence.truth
    names = list(tracks)
    flags = dict(has_truth=truth is not None,
                 has_bias=any("gyro_bias" in tr.extras for tr in tracks.values()),
                 has_innovation=any("innovation" in tr.extras for tr in tracks.values()),
                 has_nis=any("nis" in tr.extras for tr in tracks.values()),
                 has_nees=truth is not None and any(tr.cov is not None for tr in tracks.values()),
                 has_cov=any(cov_trace(tr) is not None for tr in tracks.values())
                 or (sequence.slam is not None and sequence.slam.cov is not None),
                 slam_features=tuple(entity_part(n) for n, tr in tracks.items()
                                     if "features" in tr.extras and sequence.camera is not None))
    bp = build_blueprint(names, **flags) if blueprint else None
    rec.save(path, default_blueprint=bp)
    try:
        _log_all(_Log(rec), sequence, tracks)
    finally:
        rec.disconnect()


def _log_all(lg: _Log, sequence: Sequence, tracks: dict[str, OrientationTrack]) -> None:
    rec = lg.rec
    vc = _view_coordinates(sequence.nav_frame)
    if vc is not None:
        rr.log("world", vc, static=True, recording=rec)
    truth = sequence.truth
    slot = 0
    if truth is not None:
        tv = truth.t[truth.valid]
        qv = truth.quat_wxyz[truth.valid]
        lg.body("truth", slot, tv, qv, _TRUTH_COLOR, "truth")
        lg.euler("truth", tv, qv, _TRUTH_COLOR, "truth")
        slot += 1
    true_bias = true_bias_deg_s(sequence)
    nees_span: list[float] = []

    for k, (name, tr) in enumerate(tracks.items()):
        # samples the track marks invalid (e.g. SLAM tracking lost) are not shown
        if not tr.valid.all():
            if not tr.valid.any():
                log.warning("%s: no valid sample; not logged", name)
                continue
            tr = tr.subset(tr.valid)
        part = entity_part(name)
        color = _PALETTE[k % len(_PALETTE)]
        lg.body(part, slot, tr.t, tr.quat_wxyz, color, name)
        slot += 1
        lg.euler(part, tr.t, tr.quat_wxyz, color, name)
        ct = cov_trace(tr)
        if ct is not None:
            lg.cov(part, tr.t, ct, color, name)
        if "gyro_bias" in tr.extras:
            b = np.degrees(np.asarray(tr.extras["gyro_bias"], dtype=float).reshape(len(tr), -1))
            for i, ax in enumerate(_AXES[:b.shape[1]]):
                lg.series(f"plots/gyro_bias/{ax}/{part}", tr.t, b[:, i], color, name)
        if "innovation" in tr.extras:
            v = np.asarray(tr.extras["innovation"], dtype=float).reshape(len(tr), -1)
            for i in range(v.shape[1]):
                lg.series(f"plots/innovation/{part}/{i}", tr.t, v[:, i], color, f"{name}[{i}]")
        if "nis" in tr.extras:
            lg.series(f"plots/nis/{part}", tr.t, np.asarray(tr.extras["nis"], dtype=float).reshape(len(tr)),
                      color, name)
        if truth is not None:
            # errors at the estimate's own stamps, against the truth interpolated there (where
            # both truth neighbours are valid)
            q_ref, use = truth_at(truth, tr.t)
            if use.any():
                err = np.degrees(metrics.total_error(tr.quat_wxyz[use], q_ref[use]))
                lg.series(f"plots/error/{part}", tr.t[use], err, color, name)
                if tr.cov is not None:
                    ne = metrics.nees(tr.quat_wxyz[use], tr.cov[use], q_ref[use])
                    lg.series(f"plots/nees/{part}", tr.t[use], ne, color, name)
                    lo, hi = float(tr.t[use][0]), float(tr.t[use][-1])
                    nees_span = [min(lo, nees_span[0]), max(hi, nees_span[1])] if nees_span else [lo, hi]

    for name, tr in tracks.items():
        if "features" in tr.extras and sequence.camera is not None:
            _log_slam_features(rec, sequence, entity_part(name), tr.extras["features"])

    if true_bias is not None and any("gyro_bias" in tr.extras for tr in tracks.values()):
        tb, bb = true_bias
        for i, ax in enumerate(_AXES):
            lg.series(f"plots/gyro_bias/{ax}/truth", tb, bb[:, i], _TRUTH_COLOR, "truth")
    if nees_span:
        lg.series("plots/nees/expected", np.array(nees_span), np.full(2, 3.0), _TRUTH_COLOR, "3 (expected)")

    slam = sequence.slam
    if slam is not None:
        lg.body("slam_stream", slot, slam.t, slam.quat_wxyz, _SLAM_COLOR, "SLAM stream (own frame)")
        if slam.cov is not None:
            lg.cov("slam_stream", slam.t, metrics.quat_trace_from_rotcov(slam.cov), _SLAM_COLOR, "SLAM stream")
        aligned = aligned_slam(sequence)
        if aligned is not None and "slam" not in tracks:
            lg.euler("slam_stream", slam.t, aligned, _SLAM_COLOR, "SLAM (true alignment)")


_ELLIPSE = np.stack([np.cos(np.linspace(0, 2 * np.pi, 25)), np.sin(np.linspace(0, 2 * np.pi, 25))], 1)
_CHI2_2_95 = 5.991


def ellipse_points(uv: np.ndarray, S: np.ndarray) -> np.ndarray:
    """(k, 25, 2) outlines of the 95 % ellipses ``(x − uv)ᵀ S⁻¹ (x − uv) = χ²₂(0.95)``."""
    if len(uv) == 0:
        return np.zeros((0, 25, 2))
    L = np.linalg.cholesky(S + 1e-12 * np.eye(2))
    return uv[:, None, :] + np.sqrt(_CHI2_2_95) * np.einsum("kij,nj->kni", L, _ELLIPSE)


def _log_slam_features(rec: rr.RecordingStream, sequence: Sequence, part: str, records) -> None:
    """The per-image feature records of a monocular SLAM (see the module docstring)."""
    cam = sequence.camera
    base = f"slam/{part}/world"
    rr.log(base, rr.ViewCoordinates.RDF, static=True, recording=rec)  # OpenCV: x right, y down, z fwd
    img_path = f"{base}/camera/image"
    rr.log(img_path, rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width, cam.height],
                                image_plane_distance=0.3), static=True, recording=rec)
    for key, color in (("searched", (150, 150, 150)), ("inliers", (40, 200, 40)), ("rejected", (230, 30, 30))):
        rr.log(f"plots/slam/{part}/{key}", rr.SeriesLines(colors=[color], names=[key]), static=True,
               recording=rec)
    seen: set[int] = set()
    for r in records:
        if r is None or r["frame"] in seen:  # tracks at IMU stamps repeat an image's record
            continue
        seen.add(r["frame"])
        rec.set_time(TIMELINE, duration=float(r["t"]))
        rr.log(f"{base}/camera", rr.Transform3D(translation=r["r"], quaternion=rot.wxyz_to_xyzw(r["q_wc"])),
               recording=rec)
        rr.log(img_path, rr.Image(cam.frame(int(r["frame"]))).compress(jpeg_quality=80), recording=rec)
        s = r["searched"]
        cols = np.where(s[:, None], np.array([255, 220, 0]), np.array([150, 150, 150])).astype(np.uint8)
        rr.log(f"{img_path}/predicted", rr.Points2D(r["uv_pred"], colors=cols, radii=1.5,
                                                    labels=[str(u) for u in r["uid"]]), recording=rec)
        rr.log(f"{img_path}/ellipses", rr.LineStrips2D(ellipse_points(r["uv_pred"][s], r["S"][s]),
                                                       colors=[255, 220, 0], radii=0.5), recording=rec)
        inl = r["inlier"]
        rr.log(f"{img_path}/inliers", rr.Points2D(r["z"][inl], colors=[40, 200, 40], radii=2.5), recording=rec)
        rr.log(f"{img_path}/rejected", rr.Points2D(r["z"][~inl], colors=[230, 30, 30], radii=2.5), recording=rec)
        kind = np.asarray(r["map_kind"])
        mcol = np.where((kind == "xyz")[:, None], np.array([240, 200, 0]), np.array([60, 120, 255])).astype(np.uint8)
        rr.log(f"{base}/map", rr.Points3D(r["map_xyz"], colors=mcol, radii=0.01,
                                          labels=[str(u) for u in r["map_uid"]]), recording=rec)
        for key, v in (("searched", int(s.sum())), ("inliers", int(inl.sum())), ("rejected", int((~inl).sum()))):
            rr.log(f"plots/slam/{part}/{key}", rr.Scalars(float(v)), recording=rec)


VIEWER_PORT = 9876  # the rerun viewer's default gRPC port (rr.spawn's)


def _listening(port: int) -> bool:
    """Whether something accepts connections on 127.0.0.1:``port`` (a viewer already running)."""
    import socket

    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


class LiveLogger:
    """Per-sample logging for live streams (the device recorder's ``--live … --rerun``).

    ``path_or_spawn``: a ``.rrd`` path to write, ``"spawn"`` (or ``True``) to start a viewer, or a
    ``rerun+http://…/proxy`` URL of a running viewer. Entities as in :func:`log_run`.
    """

    def __init__(self, path_or_spawn, *, application_id: str = "fgfusion-live", nav_frame: str = "NED"):
        self.rec = rr.RecordingStream(application_id)
        self._seen: dict[str, int] = {}
        target = path_or_spawn
        # the methods are not known yet: a layout with the 3-D bodies, the angles and the cov trace
        bp = build_blueprint([], has_truth=False, has_cov=True)
        if target is True or target == "spawn":
            if not has_display():
                raise ValueError("LiveLogger('spawn'): no display here (DISPLAY/WAYLAND_DISPLAY unset); "
                                 "log to a FILE.rrd and open it where a display exists, or connect to a "
                                 "running viewer with its rerun+http://HOST:9876/proxy URL")
            # not rr.spawn(): it takes no bind address, and its viewer's gRPC port listened on every
            # interface; started as `fgfusion view` starts one, on this machine only
            if not _listening(VIEWER_PORT):  # a viewer already running there: log to it
                _common.start_viewer(["--port", str(VIEWER_PORT)])
            self.rec.connect_grpc(f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy", default_blueprint=bp)
        elif isinstance(target, str) and target.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            self.rec.connect_grpc(target, default_blueprint=bp)
        else:
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(target), default_blueprint=bp)
        vc = _view_coordinates(nav_frame)
        if vc is not None:
            rr.log("world", vc, static=True, recording=self.rec)
        self._closed = False

    def log(self, t: float, name: str, quat_wxyz, cov=None) -> None:
        """One sample of method ``name`` at time ``t`` (s)."""
        if self._closed:
            raise ValueError("LiveLogger.log: the logger is closed")
        q = np.asarray(quat_wxyz, dtype=float).reshape(4)
        if not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise ValueError(f"LiveLogger.log({name!r}, t={t}): expected a unit quaternion [w,x,y,z], got {q}")
        part = entity_part(name)
        rec = self.rec
        if name not in self._seen:
            slot = self._seen[name] = len(self._seen)
            color = _TRUTH_COLOR if name == "truth" else _PALETTE[slot % len(_PALETTE)]
            rr.log(f"world/{part}", rr.Transform3D(translation=[0.0, slot * _SPACING, 0.0]), static=True,
                   recording=rec)
            rr.log(f"world/{part}/body", rr.TransformAxes3D(axis_length=0.8), static=True, recording=rec)
            rr.log(f"world/{part}/body", rr.Boxes3D(half_sizes=[_BOX_HALF], colors=[color], labels=[name],
                                                    fill_mode="solid"), static=True, recording=rec)
            for ang in EULER_NAMES:
                rr.log(f"plots/euler/{ang}/{part}", rr.SeriesLines(colors=[color], names=[name]),
                       static=True, recording=rec)
        rec.set_time(TIMELINE, duration=float(t))
        rr.log(f"world/{part}/body", rr.Transform3D.from_fields(quaternion=rot.wxyz_to_xyzw(q)),
               recording=rec)
        eul = np.degrees(rot.euler_zyx(q[None])[0])
        for i, ang in enumerate(EULER_NAMES):
            rr.log(f"plots/euler/{ang}/{part}", rr.Scalars(float(eul[i])), recording=rec)
        if cov is not None:
            c = np.asarray(cov, dtype=float).reshape(3, 3)
            rr.log(f"plots/cov_trace/{part}", rr.Scalars(float(np.trace(c) / 4.0)), recording=rec)

    def close(self) -> None:
        """Flush and finish the recording (an ``.rrd`` is complete only after this)."""
        if not self._closed:
            self._closed = True
            self.rec.disconnect()

    def __enter__(self) -> LiveLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def summarize(path: str) -> list[dict]:
    """Per entity of a ``.rrd``: temporal rows, time span (s) and components, read back with
    rerun's own reader (for ``fgfusion view --summary`` and checks)."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        reader = RrdReader(str(p))
        if not reader.recordings():
            raise ValueError(f"{path}: holds no rerun recording")
        chunks = list(reader.stream())
    except (OSError, RuntimeError) as exc:
        raise ValueError(f"{path}: not a readable rerun recording ({exc})") from None
    out: dict[str, dict] = {}
    for ch in chunks:
        ent = ch.entity_path
        if ent.startswith("/__"):
            continue
        d = out.setdefault(ent, {"entity": ent, "rows": 0, "t_min": None, "t_max": None, "components": set()})
        rb = ch.to_record_batch()
        for name in rb.schema.names:
            if (rb.schema.field(name).metadata or {}).get(b"rerun:kind") == b"data":
                d["components"].add(name)
        if ch.is_static or TIMELINE not in rb.schema.names:
            continue
        d["rows"] += ch.num_rows
        ts = rb.column(TIMELINE).cast(pa.int64()).to_numpy()
        if ts.size:
            lo, hi = ts.min() / 1e9, ts.max() / 1e9
            d["t_min"] = lo if d["t_min"] is None else min(d["t_min"], lo)
            d["t_max"] = hi if d["t_max"] is None else max(d["t_max"], hi)
    for d in out.values():
        d["components"] = sorted(d["components"])
    return [out[k] for k in sorted(out)]
