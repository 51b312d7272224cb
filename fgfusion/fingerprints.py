"""Fingerprints: what identifies the code, the data and a file, and the JSON form values take.

One place for each: :func:`jsonable` (a row, a meta dict, as JSON takes them), :func:`code_identity`
/ :func:`code_digest` (the package version, a hash of the packages' source, Python, the numerical
dependencies), :func:`sequence_digest` (a loaded sequence's content), :func:`file_identity` (a
file's or folder's content hash). The bench records them as provenance, the results store keys its
rows with them (:mod:`fgfusion.store`). Below both: imports the standard library and numpy only.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.metadata
import json
import math
import platform
import subprocess
import sys
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from . import __version__

__all__ = ["jsonable", "code_identity", "code_digest", "json_digest", "source_hash", "sequence_digest",
           "feed", "content_digest", "Unhashable", "file_identity", "file_stamps", "NUMERICAL_DEPENDENCIES",
           "ContentCache"]


def jsonable(obj):
    """``obj`` as JSON takes it: numpy scalars and arrays as Python numbers and lists, tuples as
    lists, NaN as None (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return None if math.isnan(v) else v
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    return obj


NUMERICAL_DEPENDENCIES = ("numpy", "scipy", "gtsam", "numba", "h5py", "vqf", "imufusion", "ahrs",
                          "opencv-python-headless", "rosbags")

_PACKAGES = ("fgfusion", "kalman_baseline")


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def source_hash(roots: list[Path] | None = None) -> str:
    """SHA-256 over the relative paths and contents of every ``*.py`` file under ``roots`` (default:
    the installed ``fgfusion`` and ``kalman_baseline`` packages): changes with any code change,
    committed or not, with or without git."""
    if roots is None:
        roots = package_roots()
    h = hashlib.sha256()
    for root in roots:
        root = Path(root)
        for p in sorted(root.rglob("*.py")):
            if "__pycache__" in p.parts:
                continue
            h.update(f"{root.name}/{p.relative_to(root).as_posix()}\0".encode())
            h.update(p.read_bytes())
            h.update(b"\0")
    return h.hexdigest()


def _git_revision() -> str | None:
    """The checkout's commit (``+dirty`` with uncommitted changes to the packages), or None."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here.parent), "status", "--porcelain", "--", *_PACKAGES],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("+dirty" if dirty else "") if rev else None


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


@functools.cache
def code_identity() -> dict:
    """What code computes a row here: package version, source hash, git revision (provenance only:
    the key uses the source hash), Python, and the numerical dependencies' versions."""
    return {"fgfusion": __version__, "source_sha256": source_hash(), "git": _git_revision(),
            "python": platform.python_version(), "platform": f"{sys.platform}-{platform.machine()}",
            "dependencies": {d: _version(d) for d in NUMERICAL_DEPENDENCIES}}


def json_digest(obj) -> str:
    """A short digest (24 hex digits of SHA-256) of a JSON-able value, keys sorted."""
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def code_digest(identity: dict | None = None) -> str:
    """Digest of :func:`code_identity` less the git revision (the source hash already says it)."""
    ident = dict(code_identity() if identity is None else identity)
    ident.pop("git", None)
    return json_digest(ident)


# ----------------------------------------------------------------------------------------------
# the data's content

class Unhashable(TypeError):
    """A value :func:`feed` cannot fingerprint faithfully (``strict``): compute, do not cache."""


def feed(h, obj, *, strict: bool = False, _open: tuple = ()) -> None:
    """Feed ``obj`` to hash ``h`` by value: the one content hash of fgfusion (the results store's
    data digests, the SLAM preparation's cache keys). Arrays by dtype, shape and bytes, containers
    in order (dicts by sorted key), dataclass-like objects by their fields, a :class:`~pathlib.Path`
    by the content of the file it names (its :func:`file_identity`). ``strict``: a callable, an
    unknown kind or a container that contains itself raises :class:`Unhashable` (a cache key must
    not be approximate); otherwise a callable is fed by its name (e.g. a camera stream's frame
    reader: its images are read from files) and anything else by its ``repr``. Nothing is cut off:
    nesting is followed to the end (a cycle is named, or raises when ``strict``)."""
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        h.update(repr(obj).encode())
        return
    if isinstance(obj, np.generic):
        h.update(repr(obj.item()).encode())
        return
    if isinstance(obj, Path):
        h.update(f"path {obj}:".encode())
        ident = file_identity(obj)
        h.update(str(ident["sha256"]).encode())
        return
    if id(obj) in _open:
        if strict:
            raise Unhashable(f"a {type(obj).__name__} that contains itself")
        h.update(b"<cycle>")
        return
    inner = _open + (id(obj),)
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        h.update(f"nd{a.dtype.str}{a.shape}".encode())
        if a.dtype.hasobject:
            for v in a.ravel():
                feed(h, v, strict=strict, _open=inner)
        else:
            h.update(a.tobytes())
    elif isinstance(obj, dict):
        h.update(b"{")
        for k in sorted(obj, key=str):
            h.update(str(k).encode() + b":")
            feed(h, obj[k], strict=strict, _open=inner)
        h.update(b"}")
    elif isinstance(obj, (list, tuple)):
        h.update(b"[")
        for v in obj:
            feed(h, v, strict=strict, _open=inner)
        h.update(b"]")
    elif callable(obj):
        if strict:
            raise Unhashable(f"callable {getattr(obj, '__qualname__', type(obj).__name__)}")
        h.update(f"callable {getattr(obj, '__qualname__', type(obj).__name__)}".encode())
    elif dataclasses.is_dataclass(obj):  # its declared fields: what it holds, not what was attached
        h.update(type(obj).__name__.encode())
        feed(h, {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}, strict=strict, _open=inner)
    elif hasattr(obj, "__dict__"):
        h.update(type(obj).__name__.encode())
        feed(h, vars(obj), strict=strict, _open=inner)
    elif strict:
        raise Unhashable(type(obj).__name__)
    else:
        h.update(repr(obj).encode())


def content_digest(obj, *, strict: bool = False) -> str:
    """SHA-256 (hex) of ``obj``'s content (:func:`feed`)."""
    h = hashlib.sha256()
    feed(h, obj, strict=strict)
    return h.hexdigest()


def sequence_digest(sequence) -> str:
    """SHA-256 of a loaded sequence's content: every IMU, truth and SLAM array, the camera stream's
    description, the name, navigation frame and metadata (score mask, groups, repairs...). Hashing
    what the loader produced, not the files' paths: edited or replaced data changes it, moved data
    does not, and a loader's reading of the files is covered by the source hash."""
    h = hashlib.sha256()
    feed(h, {"name": sequence.name, "nav_frame": sequence.nav_frame, "imu": sequence.imu,
              "truth": sequence.truth, "slam": sequence.slam, "camera": sequence.camera,
              "meta": {k: v for k, v in sequence.meta.items() if k != "dataset"}})
    return h.hexdigest()


def file_stamps(path) -> tuple[tuple[str, int, int], ...]:
    """``(path, size, mtime_ns)`` of a file, or of every file under a folder (sorted); ``()`` for
    a path that names neither. The one file stamp: a content hash is reused while the stamp holds
    (:func:`file_identity`), a loaded dataset is reloaded when it changes
    (:mod:`fgfusion.parallel`)."""
    p = Path(path)
    try:
        files = [p] if p.is_file() else sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else []
        out = []
        for f in files:
            st = f.stat()
            out.append((str(f), st.st_size, st.st_mtime_ns))
        return tuple(out)
    except OSError:
        return ()


@functools.lru_cache(maxsize=64)
def _file_sha(path: str, size: int, mtime_ns: int) -> str:
    return _sha256_file(Path(path))


def file_identity(path) -> dict | None:
    """``{"path", "sha256"}`` of a file (a folder: of its files), None for None."""
    if path is None:
        return None
    p = Path(path)
    if p.is_file() and file_stamps(p):
        _, size, mtime = file_stamps(p)[0]
        return {"path": str(path), "sha256": _file_sha(str(p.resolve()), size, mtime)}
    if p.is_dir():
        h = hashlib.sha256()
        for f, size, mtime in file_stamps(p):
            f = Path(f)
            h.update(f"{f.relative_to(p).as_posix()}\0{_file_sha(str(f.resolve()), size, mtime)}\0".encode())
        return {"path": str(path), "sha256": h.hexdigest()}
    return {"path": str(path), "sha256": None}  # missing: the run reports it


class ContentCache:
    """Values by content key (a :func:`content_digest` of everything the value was computed from),
    the least recently used dropped beyond ``size``: a memo its caller owns and passes — the
    bench one per run (the SLAM preparation its ``slam`` and ``fuse-*`` rows share), a parallel
    worker one per process. Thread-safe; ``stats()``: hits, misses, entries."""

    def __init__(self, size: int = 4):
        if size < 1:
            raise ValueError(f"ContentCache size: expected at least 1, got {size}")
        self.size = int(size)
        self._items: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        self._hits = self._misses = 0

    def get(self, key: str):
        with self._lock:
            v = self._items.get(key)
            if v is not None:
                self._items.move_to_end(key)
                self._hits += 1
            return v

    def put(self, key: str, value) -> None:
        with self._lock:
            self._misses += 1
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._hits = self._misses = 0

    def stats(self) -> dict:
        with self._lock:
            return {"hits": self._hits, "misses": self._misses, "entries": len(self._items)}


def package_roots() -> list[Path]:
    import kalman_baseline

    return [Path(__file__).resolve().parent, Path(kalman_baseline.__file__).resolve().parent]
