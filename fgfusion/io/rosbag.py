"""ROS bags in and out (dataset kind ``rosbag:PATH[:imu=TOPIC,mag=TOPIC,slam=TOPIC,truth=TOPIC,camera=TOPIC]``).

ROS 1 ``.bag`` files and ROS 2 bags (a folder with ``metadata.yaml`` and sqlite3 ``.db3`` or
``.mcap`` storage) are read with the pure-Python ``rosbags`` library (extra ``rosbag``; no ROS
install). Messages used:

* ``sensor_msgs/Imu`` -> ``imu.gyr`` (``angular_velocity``, rad/s) and ``imu.acc``
  (``linear_acceleration``, m/s², specific force); its ``orientation`` is ignored;
* ``sensor_msgs/MagneticField`` -> ``imu.mag`` in µT (the message is in tesla, REP 145), in the
  Imu messages' frame (another ``frame_id`` is refused; ``mag_frame=imu`` takes it as the IMU's
  axes). Measured at the IMU samples within half a period of a message; elsewhere (a slower topic
  between its messages, lost or non-finite messages, outside the topic's span) resampled (linear,
  held at the ends) and marked not measured (``ImuData.mag_mask``), counted in
  ``meta["repairs"]["mag"]`` and ``["imu"]["not_measured"]`` (``meta["mag_resampled"]``);
* ``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped``, ``nav_msgs/Odometry`` -> the
  SLAM stream (``slam=``) or the truth (``truth=``); the orientation block of a covariance
  (rows/columns 3-5, rotations about the parent frame's fixed axes, as the message documents)
  becomes the 3×3 right-perturbation covariance ``Rᵀ Σ R`` (all zeros = unknown = none);
* ``sensor_msgs/Image`` (mono8, rgb8, bgr8, mono16) and ``CompressedImage`` -> the camera stream
  for ``monoslam``, with the intrinsics of a ``sensor_msgs/CameraInfo`` topic (required).

Time: the messages' **header stamps** (``header.stamp``), never the bag's receive times (a topic
whose header stamps are all zero falls back to receive times, with a warning and
``meta["stamp_source"]``). Each role's topic is found by its type when one topic has it, else
named by the option; several candidates give a one-line error listing them. A pose topic whose
name says truth (``ground_truth``, ``groundtruth``, ``gt``, ``vicon``, ``mocap``, ``optitrack``,
``truth``) is a truth candidate, any other a SLAM candidate.

Frames (REP 103): the IMU body frame is the message's ``frame_id`` (ROS bodies are FLU: x forward,
y left, z up) and the navigation/world frame is ENU; ``nav`` names it otherwise (e.g. ``NED`` for a
``*_ned`` world, or a mocap world); the truth is taken to map the IMU body into it.
``meta["frames"]`` states this. IMU samples go through :func:`fgfusion.io.repair.repair_imu`
(``on_invalid``); message numbers (0-based, per topic) name the rows. ``meta["rest_s"]``: the
initial rest, detected (:func:`fgfusion.calibration.detect_rest`) unless ``rest_s`` is given.

Writing: :func:`write_sequence` (IMU, magnetometer, truth and SLAM as ``PoseStamped``) and
:func:`write_track` (an estimate as ``PoseWithCovarianceStamped``, so it replays next to the
original topics) with rosbags' own writers, ROS 1 or ROS 2 (sqlite3 or mcap).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from .. import rotations as rot
from ..rest import rest_mask, samples_within, upto_mask
from ..types import CameraStream, ImuData, OrientationTrack, Sequence
from .repair import check_on_invalid, check_units, repair_imu

__all__ = ["load", "inspect", "write_sequence", "write_track", "open_reader", "head"]

log = logging.getLogger(__name__)

IMU_T = "sensor_msgs/msg/Imu"
MAG_T = "sensor_msgs/msg/MagneticField"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "nav_msgs/msg/Odometry")
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_T = "sensor_msgs/msg/CameraInfo"
_TRUTH_NAME = re.compile(r"ground_?truth|(^|[/_])gt($|[/_])|vicon|mocap|optitrack|truth", re.I)
FRAMES_NOTE = ("REP 103: IMU body = the Imu message's frame_id (ROS bodies are FLU: x forward, y left, "
               "z up); world/navigation frame {nav}; the truth maps the IMU body into it")


def _ros_path(path: Path) -> Path:
    if not path.exists():
        raise FileNotFoundError(f"ROS bag not found: {path} (a ROS 1 .bag file or a ROS 2 bag folder)")
    if path.is_file() and path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise ValueError(f"ROS bag {path}: a folder without metadata.yaml is not a ROS 2 bag")
    if path.is_file() and path.suffix != ".bag":
        raise ValueError(f"ROS bag {path}: expected a ROS 1 .bag file or a ROS 2 bag folder (with metadata.yaml)")
    return path


def open_reader(path):
    """An opened ``rosbags`` AnyReader (close it, or use it as a context manager)."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ModuleNotFoundError:
        raise RuntimeError("reading ROS bags needs the optional package 'rosbags': "
                           "pip install 'fgfusion[rosbag]'") from None
    p = _ros_path(Path(path))
    try:
        reader = AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises many types on damaged bags
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"ROS bag {p}: cannot be read ({type(exc).__name__}: {msg}); truncated or not a bag?") from None
    return reader


def _topics(reader) -> dict[str, tuple[str, int]]:
    return {name: (info.msgtype, info.msgcount) for name, info in reader.topics.items()}


def inspect(path) -> list[dict]:
    """Each topic: ``topic``, ``type``, ``count``, ``rate_hz`` (from the bag times) and the ``role``
    the loader would give it by type."""
    reader = open_reader(path)
    try:
        topics = _topics(reader)
        first: dict[str, int] = {}
        last: dict[str, int] = {}
        try:
            for conn, ts, _ in reader.messages():
                first.setdefault(conn.topic, ts)
                last[conn.topic] = ts
        except Exception as exc:  # noqa: BLE001
            raise ValueError(f"ROS bag {path}: cannot be read to the end ({type(exc).__name__}: {exc})") from None
    finally:
        reader.close()
    out = []
    for name, (typ, count) in sorted(topics.items()):
        span = (last.get(name, 0) - first.get(name, 0)) * 1e-9
        role = ("imu" if typ == IMU_T else "mag" if typ == MAG_T else "camera" if typ in IMAGE_TYPES
                else "camera_info" if typ == INFO_T
                else ("truth" if _TRUTH_NAME.search(name) else "slam") if typ in POSE_TYPES else "-")
        out.append({"topic": name, "type": typ, "count": count,
                    "rate_hz": (count - 1) / span if count > 1 and span > 0 else None, "role": role})
    return out


def _pick(role: str, given, candidates: list[str], topics: dict, types: tuple, path, required: bool):
    if given:
        if given not in topics:
            raise ValueError(f"ROS bag {path}: {role}={given} is not a topic of the bag; topics: "
                             f"{', '.join(f'{t} ({topics[t][0]})' for t in sorted(topics))}")
        if topics[given][0] not in types:
            raise ValueError(f"ROS bag {path}: {role} topic {given} is a {topics[given][0]}; expected "
                             f"{' or '.join(types)}")
        return given
    if len(candidates) == 1:
        log.info("ROS bag %s: %s topic %s (the only one of its type)", path, role, candidates[0])
        return candidates[0]
    if len(candidates) > 1:
        raise ValueError(f"ROS bag {path}: several {role} topics: {', '.join(sorted(candidates))}; "
                         f"name one with {role}=TOPIC")
    if required:
        raise ValueError(f"ROS bag {path}: no {' or '.join(types)} topic for {role}; topics: "
                         f"{', '.join(f'{t} ({topics[t][0]})' for t in sorted(topics)) or 'none'}")
    return None


def _stamp(msg) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def _read_topic(reader, topic: str, path) -> tuple[list, np.ndarray, np.ndarray]:
    """(messages, header stamps ns, bag receive times ns) of one topic."""
    conns = [c for c in reader.connections if c.topic == topic]
    msgs, stamps, recv = [], [], []
    try:
        for conn, ts, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            msgs.append(msg)
            stamps.append(_stamp(msg))
            recv.append(ts)
    except Exception as exc:  # noqa: BLE001 - a damaged chunk or message
        raise ValueError(f"ROS bag {path}: topic {topic}: message {len(msgs)} cannot be read "
                         f"({type(exc).__name__}: {str(exc)[:80]}); truncated bag?") from None
    if not msgs:
        raise ValueError(f"ROS bag {path}: topic {topic} has no messages")
    return msgs, np.asarray(stamps, dtype=np.int64), np.asarray(recv, dtype=np.int64)


def _seconds(ns: np.ndarray) -> np.ndarray:
    return (ns // 1_000_000_000).astype(np.float64) + (ns % 1_000_000_000) * 1e-9


def _times(topic: str, stamps: np.ndarray, recv: np.ndarray, path, stamp_source: dict) -> np.ndarray:
    if (stamps == 0).all():
        log.warning("ROS bag %s: topic %s has zero header stamps; using the bag's receive times", path, topic)
        stamp_source[topic] = "bag receive time (header stamps are zero)"
        return _seconds(recv)
    stamp_source[topic] = "header.stamp"
    return _seconds(stamps)


def _vec(v) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def _pose_of(msg):
    """(pose, 6x6 covariance or None) of a PoseStamped / PoseWithCovarianceStamped / Odometry."""
    p = msg.pose
    if hasattr(p, "covariance"):
        return p.pose, np.asarray(p.covariance, dtype=float).reshape(6, 6)
    return p, None


def _track(msgs, t: np.ndarray, path, topic: str, frame: str, name: str) -> OrientationTrack:
    q = np.empty((len(msgs), 4))
    pos = np.empty((len(msgs), 3))
    covs = np.zeros((len(msgs), 3, 3))
    have_cov = False
    for i, m in enumerate(msgs):
        pose, c6 = _pose_of(m)
        o = pose.orientation
        q[i] = (o.w, o.x, o.y, o.z)
        pos[i] = _vec(pose.position)
        if c6 is not None and np.any(c6[3:, 3:] != 0):
            covs[i] = c6[3:, 3:]
            have_cov = True
    norm = np.linalg.norm(q, axis=1)
    valid = np.isfinite(norm) & (np.abs(norm - 1.0) < 1e-3)
    if not valid.any():
        raise ValueError(f"ROS bag {path}: {topic}: no message has a finite unit quaternion")
    if (~valid).any():
        bad = np.flatnonzero(~valid)
        log.warning("ROS bag %s: %s: %d pose(s) with a non-finite or non-unit quaternion marked invalid "
                    "(messages %s)", path, topic, bad.size, bad[:10].tolist())
    qn = np.where(valid[:, None], q / np.where(valid, norm, 1.0)[:, None], 0.0)
    idx = np.maximum.accumulate(np.where(valid, np.arange(len(q)), -1))
    idx[idx < 0] = int(np.flatnonzero(valid)[0])
    qn = qn[idx]
    cov = None
    if have_cov:
        # fixed-axis (parent frame) rotation covariance -> right (body) perturbation: Rᵀ Σ R
        R = rot.to_matrix(qn)
        cov = np.einsum("nji,njk,nkl->nil", R, covs, R)
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    return OrientationTrack(t, qn, cov, frame=frame, valid=valid, extras={"position": pos}, name=name)


def _pose_track(reader, topic, path, frame, name, on_invalid, stamp_source) -> OrientationTrack:
    msgs, stamps, recv = _read_topic(reader, topic, path)
    t = _times(topic, stamps, recv, path, stamp_source)
    # order/repeats: the pose arrays follow the stamps
    order = np.argsort(t, kind="stable")
    if (order != np.arange(len(t))).any() or (np.diff(t[order]) == 0).any():
        check_on_invalid(on_invalid)
        if on_invalid == "error":
            d = np.diff(t)
            i = int(np.flatnonzero(d <= 0)[0]) + 1
            raise ValueError(f"ROS bag {path}: {topic}: message {i}: time stamp repeats or goes backwards")
        t_sorted = t[order]
        keep = np.concatenate([[True], np.diff(t_sorted) > 0])
        n_moved = int((order != np.arange(len(t))).sum())
        log.warning("ROS bag %s: %s: %d message(s) sorted by stamp, %d repeated stamp(s) dropped",
                    path, topic, n_moved, int((~keep).sum()))
        sel = order[keep]
        msgs = [msgs[i] for i in sel]
        t = t[sel]
        stamp_source[topic + ":repairs"] = {"reordered": n_moved, "dropped_repeated": int((~keep).sum())}
    return _track(msgs, t, path, topic, frame, name)


def _camera(reader, topic, info_topic, path, stamp_source) -> CameraStream:
    msgs_info, _, _ = _read_topic(reader, info_topic, path)
    ci = msgs_info[0]
    K = np.asarray(getattr(ci, "k", getattr(ci, "K", None)), dtype=float).reshape(3, 3)
    dist = np.asarray(getattr(ci, "d", getattr(ci, "D", [])), dtype=float)
    dist = np.concatenate([dist, np.zeros(4)])[:4]
    conns = [c for c in reader.connections if c.topic == topic]
    raws, stamps, recv, typ = [], [], [], None
    for conn, ts, raw in reader.messages(connections=conns):
        typ = conn.msgtype
        msg = reader.deserialize(raw, conn.msgtype)
        stamps.append(_stamp(msg))
        recv.append(ts)
        raws.append(bytes(raw))
    t = _times(topic, np.asarray(stamps, np.int64), np.asarray(recv, np.int64), path, stamp_source)
    # the reader's type store is reset when it closes: keep this one for the lazy frames
    store = reader.typestore
    deser = store.deserialize_cdr if reader.is2 else store.deserialize_ros1
    width, height = int(ci.width), int(ci.height)

    def frame(i: int) -> np.ndarray:
        import cv2

        m = deser(raws[i], typ)
        if typ.endswith("CompressedImage"):
            img = cv2.imdecode(np.frombuffer(bytes(m.data), np.uint8), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise ValueError(f"ROS bag {path}: {topic}: message {i}: cannot decode the {m.format} image")
            return img
        data = np.frombuffer(bytes(m.data), np.uint8)
        enc = m.encoding.lower()
        if enc in ("mono8", "8uc1"):
            return data.reshape(m.height, m.step)[:, :m.width].copy()
        if enc in ("rgb8", "bgr8"):
            img = data.reshape(m.height, m.step)[:, :3 * m.width].reshape(m.height, m.width, 3)
            return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY if enc == "rgb8" else cv2.COLOR_BGR2GRAY)
        if enc in ("mono16", "16uc1"):
            d16 = np.frombuffer(bytes(m.data), ">u2" if m.is_bigendian else "<u2")
            return (d16.reshape(m.height, m.step // 2)[:, :m.width] >> 8).astype(np.uint8)
        raise ValueError(f"ROS bag {path}: {topic}: image encoding {m.encoding!r}; expected mono8, rgb8, "
                         "bgr8 or mono16")

    return CameraStream(t, frame, K, width, height, dist=dist, name=topic.strip("/").replace("/", "_") or "cam0")


MAG_FRAMES = ("check", "imu")


def _check_mag_frame(path, topic: str, mag_msgs, imu_frame_id: str, how: str) -> str:
    """The MagneticField messages' frame against the Imu messages': its vector is used in the IMU's
    axes, so another frame is refused (``mag_frame=check``) unless the user says they are the same
    axes (``mag_frame=imu``). Returns the note kept in ``meta["mag_frame"]``."""
    if how not in MAG_FRAMES:
        raise ValueError(f"ROS bag {path}: mag_frame={how!r}; expected one of {', '.join(MAG_FRAMES)}")
    frames = list(dict.fromkeys(x.header.frame_id for x in mag_msgs))
    other = [f for f in frames if f != imu_frame_id]
    if not other:
        return imu_frame_id
    if not imu_frame_id or other == [""]:
        log.warning("ROS bag %s: %s: frame_id %r vs the Imu messages' %r: an empty frame cannot be compared; "
                    "the magnetometer is taken in the IMU's axes", path, topic, frames, imu_frame_id)
        return f"{'/'.join(frames) or '(empty)'} (not comparable; taken as the IMU's axes)"
    if how == "check":
        raise ValueError(f"ROS bag {path}: {topic}: MagneticField frame_id {other[0]!r} is not the Imu messages' "
                         f"{imu_frame_id!r}: its vector would be taken in the wrong axes (no tf is applied); "
                         "pass mag_frame=imu if the two frames have the same axes, or mag=false to leave the "
                         "magnetometer out")
    log.warning("ROS bag %s: %s: MagneticField frame_id %s taken as the Imu messages' %r (mag_frame=imu)",
                path, topic, "/".join(map(repr, other)), imu_frame_id)
    return f"{'/'.join(other)} (taken as {imu_frame_id}: mag_frame=imu)"


def _mag_on_imu_stamps(source: str, tm: np.ndarray, m: np.ndarray, t: np.ndarray,
                       gap_factor: float = 2.5) -> tuple[np.ndarray | None, dict]:
    """A MagneticField topic onto the IMU stamps ``t``: (N, 3) µT with NaN where it was not measured,
    for :func:`fgfusion.io.repair.repair_imu` to resample and mark; and the topic's report.

    An IMU sample is measured when a finite magnetometer message lies within half an IMU period of
    it (its value: the topic interpolated there, linear); everything else — between the messages of
    a slower topic, across lost messages (steps over ``gap_factor`` median steps: reported as gaps),
    at non-finite messages (dropped), before and after the topic's span — is not measured."""
    rep = {"messages": int(len(tm)), "reordered": 0, "dropped_repeated": 0, "dropped_nonfinite": 0,
           "gaps": 0, "before_span": 0, "after_span": 0, "resampled": False, "rows": {}}
    idx = np.arange(len(tm))
    order = np.argsort(tm, kind="stable")
    if (order != idx).any():
        rep["reordered"] = int((order != idx).sum())
        log.warning("%s: %d message(s) out of stamp order sorted", source, rep["reordered"])
    tm, m, idx = tm[order], m[order], idx[order]
    new = np.concatenate([[True], np.diff(tm) > 0])
    if not new.all():
        rep["dropped_repeated"] = int((~new).sum())
        rep["rows"]["dropped_repeated"] = idx[~new][:10].tolist()
        log.warning("%s: %d message(s) repeating the previous stamp dropped (messages %s)", source,
                    rep["dropped_repeated"], idx[~new][:10].tolist())
        tm, m, idx = tm[new], m[new], idx[new]
    if len(tm) > 2:
        d = np.diff(tm)
        g = np.flatnonzero(d > gap_factor * np.median(d))
        if g.size:
            rep["gaps"] = int(g.size)
            rep["rows"]["gaps"] = [[int(idx[j + 1]), float(d[j])] for j in g[:10]]
            log.warning("%s: %d gap(s) in the topic (first before message %d: %.3g s); the magnetometer is "
                        "marked not measured there", source, g.size, idx[g[0] + 1], d[g[0]])
    ok = np.isfinite(m).all(axis=1)
    if not ok.all():
        rep["dropped_nonfinite"] = int((~ok).sum())
        rep["rows"]["dropped_nonfinite"] = idx[~ok][:10].tolist()
        log.warning("%s: %d message(s) with non-finite values dropped (messages %s); not measured there",
                    source, rep["dropped_nonfinite"], idx[~ok][:10].tolist())
    tm, m = tm[ok], m[ok]
    if len(tm) == 0:
        log.warning("%s: no finite message: no magnetometer", source)
        return None, rep
    half = 0.5 * float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    rep["before_span"] = int((t < tm[0] - half).sum())
    rep["after_span"] = int((t > tm[-1] + half).sum())
    if tm.shape == t.shape and np.array_equal(tm, t):
        rep["measured"] = int(len(t))
        return m, rep
    j = np.clip(np.searchsorted(tm, t), 1, max(len(tm) - 1, 1))
    near = np.minimum(np.abs(t - tm[j - 1]), np.abs(tm[np.minimum(j, len(tm) - 1)] - t))
    measured = near <= half + 1e-9
    out = np.full((len(t), 3), np.nan)
    for k in range(3):
        out[measured, k] = np.interp(t[measured], tm, m[:, k])
    rep["resampled"] = True
    rep["measured"] = int(measured.sum())
    if rep["before_span"] or rep["after_span"]:
        log.warning("%s: the topic spans %.3f-%.3f s, the IMU %.3f-%.3f s: %d IMU samples before and %d after "
                    "its span have no magnetometer (marked not measured)", source, tm[0], tm[-1], t[0], t[-1],
                    rep["before_span"], rep["after_span"])
    log.info("%s: onto the IMU stamps: measured at %d of %d samples (within half an IMU period of a message)",
             source, rep["measured"], len(t))
    return out, rep


def load(path, *, imu=None, mag=None, slam=None, truth=None, camera=None, camera_info=None,
         nav: str = "ENU", on_invalid: str = "mask", max_mask_s: float = 0.25,
         rest_s: float | None = None, mag_frame: str = "check") -> list[Sequence]:
    """``rosbag:PATH`` — see the module docstring."""
    check_on_invalid(on_invalid)
    reader = open_reader(path)
    stamp_source: dict = {}
    try:
        topics = _topics(reader)
        by_type = {}
        for name, (typ, _) in topics.items():
            by_type.setdefault(typ, []).append(name)
        poses = [n for n, (typ, _) in topics.items() if typ in POSE_TYPES]
        imu_topic = _pick("imu", imu, by_type.get(IMU_T, []), topics, (IMU_T,), path, True)
        mag_topic = _pick("mag", mag, by_type.get(MAG_T, []), topics, (MAG_T,), path, False) if mag is not False else None
        rest = [p for p in poses if p not in (slam, truth)]
        truth_topic = _pick("truth", truth, [p for p in rest if _TRUTH_NAME.search(p)] if not truth else [],
                            topics, POSE_TYPES, path, False) if truth is not False else None
        rest = [p for p in rest if p != truth_topic]
        slam_topic = _pick("slam", slam, [p for p in rest if not _TRUTH_NAME.search(p)] if not slam else [],
                           topics, POSE_TYPES, path, False) if slam is not False else None
        cam_topic = None
        if camera is not False:
            cams = [n for t in IMAGE_TYPES for n in by_type.get(t, [])]
            cam_topic = _pick("camera", camera, cams, topics, IMAGE_TYPES, path, False)

        msgs, stamps, recv = _read_topic(reader, imu_topic, path)
        t = _times(imu_topic, stamps, recv, path, stamp_source)
        gyr = np.array([_vec(m.angular_velocity) for m in msgs])
        acc = np.array([_vec(m.linear_acceleration) for m in msgs])
        body = msgs[0].header.frame_id or "ros_imu"
        mag_arr, mag_resampled, mag_rep, mag_frame_note = None, False, None, None
        if mag_topic:
            mmsgs, mst, mrecv = _read_topic(reader, mag_topic, path)
            tm = _times(mag_topic, mst, mrecv, path, stamp_source)
            mag_frame_note = _check_mag_frame(path, mag_topic, mmsgs, msgs[0].header.frame_id, mag_frame)
            m = np.array([_vec(x.magnetic_field) for x in mmsgs]) * 1e6  # T -> µT
            mag_arr, mag_rep = _mag_on_imu_stamps(f"ROS bag {path}: {mag_topic}", tm, m, t)
            mag_resampled = mag_rep["resampled"]
        t, f, mask, rep = repair_imu(f"ROS bag {path}: {imu_topic}", t, {"gyr": gyr, "acc": acc, "mag": mag_arr},
                                     on_invalid=on_invalid, row_word="message", max_mask_s=max_mask_s)
        warnings = check_units(f"ROS bag {path}: {imu_topic}", f["gyr"], f["acc"], f["mag"], t=t)
        imu_data = ImuData(t, f["gyr"], f["acc"], f["mag"], frame=body, mag_unit="uT", mask=mask,
                           mag_mask=rep.field_masks.get("mag"))
        truth_tr = (_pose_track(reader, truth_topic, path, nav, "truth", on_invalid, stamp_source)
                    if truth_topic else None)
        slam_tr = (_pose_track(reader, slam_topic, path, "slam", "slam", on_invalid, stamp_source)
                   if slam_topic else None)
        cam = None
        if cam_topic:
            infos = by_type.get(INFO_T, [])
            if camera_info is None and len(infos) > 1:
                prefix = cam_topic.rsplit("/", 1)[0]
                infos = [i for i in infos if i.startswith(prefix)] or infos
            info_topic = _pick("camera_info", camera_info, infos, topics, (INFO_T,), path, bool(camera))
            if info_topic:
                cam = _camera(reader, cam_topic, info_topic, path, stamp_source)
            else:
                log.warning("ROS bag %s: image topic %s has no CameraInfo topic (intrinsics); no camera stream",
                            path, cam_topic)
    finally:
        reader.close()
    # the initial rest (characterisation window of the filters and the smoother): detected
    from ..rest import detect_rest

    rest = float(rest_s) if rest_s is not None else detect_rest(imu_data)
    p = Path(path)
    meta = {"rest_s": rest, "rest_mask": rest_mask(imu_data.t, rest), "dataset": "rosbag", "file": str(p), "topics": {"imu": imu_topic, "mag": mag_topic, "truth": truth_topic,
                                                            "slam": slam_topic, "camera": cam_topic},
            "stamp_source": stamp_source, "frames": FRAMES_NOTE.format(nav=nav), "body_frame": body,
            "nav_frame": nav, "mag_unit": "uT", "mag_resampled": mag_resampled,
            "repairs": {"imu": rep.as_dict(), **({"mag": mag_rep} if mag_rep else {})},
            "mag_frame": mag_frame_note, "unit_warnings": warnings, "sampling_rate_hz": imu_data.rate_hz,
            "heading_observable": imu_data.mag is not None}
    name = p.stem if p.is_file() else p.name
    return [Sequence(imu=imu_data, name=name, nav_frame=nav, slam=slam_tr, truth=truth_tr, meta=meta, camera=cam)]


# ------------------------------------------------------------------------------------------------ writing

class _BagWriter:
    """rosbags' ROS 1 or ROS 2 writer with the message constructors of the matching type store."""

    def __init__(self, path, version: int = 2, storage: str = "sqlite3"):
        try:
            from rosbags.typesys import Stores, get_typestore
        except ModuleNotFoundError:
            raise RuntimeError("writing ROS bags needs the optional package 'rosbags': "
                               "pip install 'fgfusion[rosbag]'") from None
        path = Path(path)
        if path.exists():
            raise ValueError(f"cannot write the ROS bag {path}: it exists already (rosbags never overwrites)")
        if not path.parent.exists():
            raise FileNotFoundError(f"cannot write {path}: folder {path.parent} does not exist")
        self.version = int(version)
        if self.version == 1:
            from rosbags.rosbag1 import Writer

            self.ts = get_typestore(Stores.ROS1_NOETIC)
            self.writer = Writer(path)
        elif self.version == 2:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}.get(storage)
            if plugin is None:
                raise ValueError(f"storage={storage!r}: expected sqlite3 or mcap")
            self.ts = get_typestore(Stores.ROS2_HUMBLE)
            self.writer = Writer(path, version=9, storage_plugin=plugin)
        else:
            raise ValueError(f"ROS version {version!r}: expected 1 or 2")
        self.writer.open()
        self.T = self.ts.types
        self.seq = 0

    def conn(self, topic, msgtype):
        return self.writer.add_connection(topic, msgtype, typestore=self.ts)

    def header(self, ns: int, frame_id: str):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))
        if self.version == 1:
            self.seq += 1
            return self.T["std_msgs/msg/Header"](seq=self.seq, stamp=stamp, frame_id=frame_id)
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def vec(self, v):
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(self, q_wxyz):
        return self.T["geometry_msgs/msg/Quaternion"](x=float(q_wxyz[1]), y=float(q_wxyz[2]),
                                                      z=float(q_wxyz[3]), w=float(q_wxyz[0]))

    def pose(self, p, q):
        return self.T["geometry_msgs/msg/Pose"](position=self.T["geometry_msgs/msg/Point"](
            x=float(p[0]), y=float(p[1]), z=float(p[2])), orientation=self.quat(q))

    def write(self, conn, ns: int, msg) -> None:
        data = (self.ts.serialize_ros1(msg, conn.msgtype) if self.version == 1
                else self.ts.serialize_cdr(msg, conn.msgtype))
        self.writer.write(conn, int(ns), data)

    def close(self):
        self.writer.close()


def _ns(t: np.ndarray) -> np.ndarray:
    """Seconds -> integer ns, splitting off whole seconds first (float64 keeps ns only below ~1e7 s)."""
    t = np.asarray(t, dtype=np.float64)
    sec = np.floor(t)
    return sec.astype(np.int64) * 1_000_000_000 + np.round((t - sec) * 1e9).astype(np.int64)


def head(seq: Sequence, seconds: float) -> Sequence:
    """The first ``seconds`` of a sequence (IMU, truth, SLAM; no camera, meta dropped): e.g. to write
    a short bag of a long recording."""
    t_end = seq.imu.t[0] + float(seconds)  # (its samples included up to TIME_TOL_S: whatever the clock's start)
    n = samples_within(seq.imu.t, seconds)

    def cut(tr):
        return None if tr is None else tr.subset(np.flatnonzero(upto_mask(tr.t, t_end)))

    return Sequence(seq.imu.slice(0, n), seq.name, seq.nav_frame, slam=cut(seq.slam), truth=cut(seq.truth), meta={})


def write_sequence(path, seq: Sequence, *, version: int = 2, storage: str = "sqlite3", imu_topic="/imu/data",
                   mag_topic="/imu/mag", truth_topic="/ground_truth/pose", slam_topic="/slam/pose",
                   receive_delay_s: float = 0.0, receive_t=None, camera_topic="/cam0/image_raw",
                   max_images: int | None = None, mag_every: int = 1, truth_type: str = "PoseStamped",
                   slam_type: str = "PoseStamped", mag_select=None, mag_frame_id: str | None = None,
                   mag_values=None) -> Path:
    """A sequence as a bag: ``sensor_msgs/Imu`` (+ ``MagneticField`` in tesla), the truth and the
    SLAM stream as ``PoseStamped`` (the truth's invalid samples as NaN quaternions). Bag receive
    times are the header stamps plus ``receive_delay_s`` (to show that readers use the stamps), or
    for the IMU messages ``receive_t`` (s, one per sample: e.g. a logger's arrival order). A camera
    stream goes out as ``sensor_msgs/Image`` (mono8) on ``camera_topic`` with a ``CameraInfo`` per
    image on ``<camera_topic's namespace>/camera_info`` (the first ``max_images``). ``mag_every=k``
    writes every k-th magnetometer sample (a slower magnetometer); ``mag_select`` (bool per IMU
    sample) writes those instead (e.g. lost messages); ``mag_frame_id``: the MagneticField
    messages' frame (default the IMU's); ``mag_values`` (N, 3) in ``imu.mag_unit``: written instead
    of ``imu.mag`` (e.g. non-finite messages). ``truth_type``/``slam_type``:
    ``PoseStamped``, ``PoseWithCovarianceStamped`` or ``Odometry`` (see :func:`write_track` for the
    covariance)."""
    w = _BagWriter(path, version, storage)
    try:
        imu = seq.imu
        ci = w.conn(imu_topic, IMU_T)
        cm = w.conn(mag_topic, MAG_T) if imu.mag is not None else None
        ns = _ns(imu.t)
        delay = int(round(receive_delay_s * 1e9))
        recv = ns + delay if receive_t is None else _ns(np.asarray(receive_t, dtype=float))
        zero9 = np.zeros(9)
        unknown = np.r_[-1.0, np.zeros(8)]  # orientation_covariance[0] = -1: no orientation estimate
        frame_id = imu.frame
        mag_frame = frame_id if mag_frame_id is None else mag_frame_id
        write_mag = (np.arange(len(imu)) % mag_every == 0) if mag_select is None else np.asarray(mag_select, bool)
        mag_out = imu.mag if mag_values is None else np.asarray(mag_values, dtype=float)
        for i in range(len(imu)):
            h = w.header(int(ns[i]), frame_id)
            msg = w.T[IMU_T](header=h, orientation=w.quat([1.0, 0.0, 0.0, 0.0]), orientation_covariance=unknown,
                             angular_velocity=w.vec(imu.gyr[i]), angular_velocity_covariance=zero9,
                             linear_acceleration=w.vec(imu.acc[i]), linear_acceleration_covariance=zero9)
            w.write(ci, int(recv[i]), msg)
            if cm is not None and write_mag[i]:
                scale = 1e-6 if imu.mag_unit == "uT" else 1.0
                mm = w.T[MAG_T](header=w.header(int(ns[i]), mag_frame), magnetic_field=w.vec(mag_out[i] * scale),
                                magnetic_field_covariance=zero9)
                w.write(cm, int(recv[i]), mm)
        for tr, topic, frame, typ in ((seq.truth, truth_topic, seq.nav_frame, truth_type),
                                      (seq.slam, slam_topic, "slam", slam_type)):
            if tr is not None:
                _write_poses(w, tr, topic, frame, typ, delay)
        if seq.camera is not None:
            _write_camera(w, seq.camera, camera_topic, max_images, delay)
    except BaseException:
        w.writer.close()
        raise
    w.close()
    return Path(path)


def _write_camera(w: _BagWriter, cam: CameraStream, topic: str, max_images: int | None, delay: int) -> None:
    ci = w.conn(topic, "sensor_msgs/msg/Image")
    info_topic = topic.rsplit("/", 1)[0] + "/camera_info"
    cc = w.conn(info_topic, INFO_T)
    k = np.asarray(cam.K, dtype=float).ravel()
    d = np.concatenate([np.asarray(cam.dist, dtype=float).ravel()[:4], [0.0]])  # plumb_bob k1 k2 p1 p2 k3
    P = np.column_stack([np.asarray(cam.K, dtype=float), np.zeros(3)]).ravel()
    roi = w.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    names = ("D", "K", "R", "P") if w.version == 1 else ("d", "k", "r", "p")
    ns = _ns(cam.t)
    for i in range(len(cam) if max_images is None else min(len(cam), max_images)):
        img = np.ascontiguousarray(cam.frame(i), dtype=np.uint8)
        h = w.header(int(ns[i]), cam.name)
        msg = w.T["sensor_msgs/msg/Image"](header=h, height=img.shape[0], width=img.shape[1], encoding="mono8",
                                          is_bigendian=0, step=img.shape[1], data=img.ravel())
        w.write(ci, int(ns[i]) + delay, msg)
        info = w.T[INFO_T](header=w.header(int(ns[i]), cam.name), height=cam.height, width=cam.width,
                           distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi,
                           **dict(zip(names, (d, k, np.eye(3).ravel(), P), strict=True)))
        w.write(cc, int(ns[i]) + delay, info)


def write_track(path, track: OrientationTrack, *, version: int = 1, storage: str = "sqlite3",
                topic: str = "/fgfusion/orientation", child_frame: str = "imu") -> Path:
    """An estimate as ``geometry_msgs/PoseWithCovarianceStamped`` (position zero; the orientation
    block of the covariance = ``R Σ Rᵀ``, our right-perturbation covariance turned to the message's
    fixed axes; -1 on the position diagonal = position unknown)."""
    w = _BagWriter(path, version, storage)
    try:
        _write_poses(w, track, topic, track.frame, "PoseWithCovarianceStamped", 0, zero_position=True,
                     child_frame=child_frame)
    except BaseException:
        w.writer.close()
        raise
    w.close()
    return Path(path)


_POSE_TYPES = {"PoseStamped": "geometry_msgs/msg/PoseStamped",
               "PoseWithCovarianceStamped": "geometry_msgs/msg/PoseWithCovarianceStamped",
               "Odometry": "nav_msgs/msg/Odometry"}


def _write_poses(w: _BagWriter, tr: OrientationTrack, topic: str, frame: str, typ: str, delay: int, *,
                 zero_position: bool = False, child_frame: str = "imu") -> None:
    """A track's poses (invalid samples as NaN quaternions). With a covariance message the
    orientation block is ``R Σ Rᵀ`` (our right-perturbation Σ turned to the message's fixed axes) and
    the position block -1 on the diagonal (unknown)."""
    if typ not in _POSE_TYPES:
        raise ValueError(f"pose message type {typ!r}: expected one of {', '.join(_POSE_TYPES)}")
    msgtype = _POSE_TYPES[typ]
    c = w.conn(topic, msgtype)
    tns = _ns(tr.t)
    pos = np.zeros((len(tr), 3)) if zero_position else tr.extras.get("position", np.zeros((len(tr), 3)))
    R = rot.to_matrix(tr.quat_wxyz)
    PWC = w.T["geometry_msgs/msg/PoseWithCovariance"]
    for i in range(len(tr)):
        q = tr.quat_wxyz[i] if tr.valid[i] else np.full(4, np.nan)
        h = w.header(int(tns[i]), frame)
        pose = w.pose(pos[i], q)
        if typ == "PoseStamped":
            msg = w.T[msgtype](header=h, pose=pose)
        else:
            c6 = np.zeros((6, 6))
            c6[0, 0] = c6[1, 1] = c6[2, 2] = -1.0
            if tr.cov is not None:
                c6[3:, 3:] = R[i] @ tr.cov[i] @ R[i].T
            pwc = PWC(pose=pose, covariance=c6.ravel())
            if typ == "PoseWithCovarianceStamped":
                msg = w.T[msgtype](header=h, pose=pwc)
            else:
                z3 = w.vec(np.zeros(3))
                twist = w.T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=w.T["geometry_msgs/msg/Twist"](linear=z3, angular=z3), covariance=np.zeros(36))
                msg = w.T[msgtype](header=h, child_frame_id=child_frame, pose=pwc, twist=twist)
        w.write(c, int(tns[i]) + delay, msg)
