"""A resumable results store: one JSON line per finished bench row, appended as it arrives.

Why JSON lines and not Parquet: a row is appended with one ``write`` and a flush, so a killed run
loses at most the rows still running; Parquet files cannot be appended to row by row (each flush
would be a new file or a rewrite) and would add a dependency, while the rows are small and nested
(``params``, ``groups``). The full Mahony grid (90 200 rows) is ≈ 40 MB of rows, plus ≈ 0.5 kB of
run identity per row.

Lines:

* ``{"code": DIGEST, "identity": {...}}``: the code that computed the rows below it
  (:func:`code_identity`: package version, a hash of the packages' source, the git revision when
  there is one, Python and the numerical dependencies' versions), written once per store and code.
* ``{"key": KEY, "run": {...}, "row": ROW}``: a row and everything its numbers depend on
  (:func:`run_identity`: the dataset spec, the sequence's name and a hash of its loaded content, the
  method and its parameters *as resolved* — defaults filled in —, the content hashes of the files
  it reads (calibration, SLAM, camera calibration), the scoring flags, and the code's digest).
  ``KEY`` hashes ``run``: whatever could change a number changes the key, so ``--resume`` never
  serves a row computed from other code, data, defaults or scoring.

A run killed while writing leaves a torn last line: reading skips it (and says so), and the next
append first cuts it off, so the new lines start on a line of their own.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import inspect
import json
import logging
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

from . import __version__

log = logging.getLogger(__name__)

__all__ = ["ResultStore", "code_identity", "code_digest", "run_identity", "row_key", "sequence_digest",
           "resolved_params", "file_identity", "source_hash", "NUMERICAL_DEPENDENCIES"]

# the distributions whose version can change a number in a row (solvers, filters, loaders, numba's
# compiled kernels); a missing one is recorded as None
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
        roots = _package_roots()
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


def _digest(obj) -> str:
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def code_digest(identity: dict | None = None) -> str:
    """Digest of :func:`code_identity` less the git revision (the source hash already says it)."""
    ident = dict(code_identity() if identity is None else identity)
    ident.pop("git", None)
    return _digest(ident)


# ----------------------------------------------------------------------------------------------
# the data's content

def _feed(h, obj, depth: int = 0) -> None:
    """Feed ``obj`` to hash ``h`` by value: arrays by dtype, shape and bytes, containers in order
    (dicts by sorted key), dataclass-like objects by their fields; callables by name only."""
    if depth > 8:
        return
    if obj is None or isinstance(obj, (bool, int, float, str)):
        h.update(repr(obj).encode())
    elif isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        h.update(f"nd{a.dtype.str}{a.shape}".encode())
        if a.dtype.hasobject:
            for v in a.ravel():
                _feed(h, v, depth + 1)
        else:
            h.update(a.tobytes())
    elif isinstance(obj, np.generic):
        h.update(repr(obj.item()).encode())
    elif isinstance(obj, dict):
        h.update(b"{")
        for k in sorted(obj, key=str):
            h.update(str(k).encode() + b":")
            _feed(h, obj[k], depth + 1)
        h.update(b"}")
    elif isinstance(obj, (list, tuple)):
        h.update(b"[")
        for v in obj:
            _feed(h, v, depth + 1)
        h.update(b"]")
    elif callable(obj):  # e.g. a camera stream's frame reader: its images are read from files
        h.update(f"callable {getattr(obj, '__qualname__', type(obj).__name__)}".encode())
    elif hasattr(obj, "__dict__"):
        h.update(type(obj).__name__.encode())
        _feed(h, vars(obj), depth + 1)
    else:
        h.update(repr(obj).encode())


def sequence_digest(sequence) -> str:
    """SHA-256 of a loaded sequence's content: every IMU, truth and SLAM array, the camera stream's
    description, the name, navigation frame and metadata (score mask, groups, repairs...). Hashing
    what the loader produced, not the files' paths: edited or replaced data changes it, moved data
    does not, and a loader's reading of the files is covered by the source hash."""
    h = hashlib.sha256()
    _feed(h, {"name": sequence.name, "nav_frame": sequence.nav_frame, "imu": sequence.imu,
              "truth": sequence.truth, "slam": sequence.slam, "camera": sequence.camera,
              "meta": {k: v for k, v in sequence.meta.items() if k != "dataset"}})
    return h.hexdigest()


@functools.lru_cache(maxsize=64)
def _file_sha(path: str, size: int, mtime_ns: int) -> str:
    return _sha256_file(Path(path))


def file_identity(path) -> dict | None:
    """``{"path", "sha256"}`` of a file (a folder: of its files), None for None."""
    if path is None:
        return None
    p = Path(path)
    if p.is_file():
        st = p.stat()
        return {"path": str(path), "sha256": _file_sha(str(p.resolve()), st.st_size, st.st_mtime_ns)}
    if p.is_dir():
        h = hashlib.sha256()
        for f in sorted(q for q in p.rglob("*") if q.is_file()):
            st = f.stat()
            h.update(f"{f.relative_to(p).as_posix()}\0{_file_sha(str(f.resolve()), st.st_size, st.st_mtime_ns)}\0"
                     .encode())
        return {"path": str(path), "sha256": h.hexdigest()}
    return {"path": str(path), "sha256": None}  # missing: the run reports it


def _with_file_hashes(value):
    """A parameter value naming an existing file (a calibration, a SLAM log) as the file's identity."""
    if isinstance(value, str) and len(value) < 4096 and ("/" in value or "." in value):
        try:
            if Path(value).is_file():
                return file_identity(value)
        except OSError:
            pass
    return value


# ----------------------------------------------------------------------------------------------
# a method's parameters as it will use them

def resolved_params(method: str, params: dict) -> dict:
    """``params`` with the method's defaults filled in: the keyword defaults of its function, or,
    for a function taking ``**options``, what its ``resolve_params(**params)`` attribute returns (the
    smoothers': every :class:`~fgfusion.graph.params.SmootherParams` field). A method without either
    keeps ``params`` as given (its defaults then live in its source, covered by the source hash).
    Values naming files are replaced by the files' content hashes."""
    from . import estimators

    out = dict(params)
    entry = estimators.METHODS.get(method)
    func = None
    if entry is not None:
        try:
            func = entry.load()
        except Exception as exc:  # noqa: BLE001 - a method that cannot load fails in its row
            log.debug("resolving %s's parameters: %s", method, exc)
    if func is not None:
        resolver = getattr(func, "resolve_params", None)
        if resolver is not None:
            try:
                out = dict(resolver(**params))
            except (TypeError, ValueError) as exc:  # bad parameters: the run reports them
                log.debug("resolving %s's parameters: %s", method, exc)
        else:
            sig = list(inspect.signature(func).parameters.values())[1:]  # the first is the sequence
            if not any(p.kind is p.VAR_KEYWORD for p in sig):
                defaults = {p.name: p.default for p in sig if p.default is not inspect.Parameter.empty}
                out = {**defaults, **params}
    return {k: _with_file_hashes(v) for k, v in out.items()}


def _package_roots() -> list[Path]:
    import kalman_baseline

    return [Path(__file__).resolve().parent, Path(kalman_baseline.__file__).resolve().parent]


def _plugin_source(method: str) -> str | None:
    """SHA-256 of a method's module when it lives outside the hashed packages (a plug-in)."""
    from . import estimators

    entry = estimators.METHODS.get(method)
    module = sys.modules.get(entry.target.partition(":")[0]) if entry is not None else None
    file = getattr(module, "__file__", None)
    if not file:
        return None
    path = Path(file).resolve()
    if any(path.is_relative_to(root) for root in _package_roots()):
        return None
    return file_identity(path)["sha256"]


def _slam_identity(slam) -> dict | None:
    if slam is None:
        return None
    if isinstance(slam, (tuple, list)):
        file, pose, calib = slam
        return {"file": file_identity(file), "pose": pose, "camera_calib": file_identity(calib)}
    return {"file": file_identity(slam), "pose": "unknown", "camera_calib": None}


def run_identity(dataset: str, sequence: str, data_sha256: str | None, method: str, params: dict, *,
                 calibration: str | None = None, slam=None, euler: bool = True,
                 code: str | None = None) -> dict:
    """Everything one row's numbers depend on (see the module docstring); JSON-able."""
    return {"dataset": dataset, "sequence": sequence, "data_sha256": data_sha256, "method": method,
            "params": resolved_params(method, params), "plugin_sha256": _plugin_source(method),
            "calibration": file_identity(calibration), "slam": _slam_identity(slam),
            "scoring": {"euler": bool(euler)}, "code": code or code_digest()}


def row_key(identity: dict) -> str:
    """Hex digest of a :func:`run_identity`."""
    return _digest(identity)


# ----------------------------------------------------------------------------------------------
# the file

class ResultStore:
    """Rows by key, read from ``path`` (when it exists) and appended to it.

    ``done(key)`` is true for rows without ``error``: failed rows (including tasks whose worker
    died) run again on ``--resume``; the later line of a key wins. ``runs[key]`` is the row's
    :func:`run_identity`, ``codes[digest]`` the :func:`code_identity` it names."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.rows: dict[str, dict] = {}
        self.runs: dict[str, dict] = {}
        self.codes: dict[str, dict] = {}
        if self.path.exists():
            self._read()

    def _read(self) -> None:
        with self.path.open("r", encoding="utf-8") as f:
            for lineno, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                    if "code" in rec and "identity" in rec and "row" not in rec:
                        self.codes[rec["code"]] = rec["identity"]
                        continue
                    key, row = rec["key"], rec["row"]
                except (json.JSONDecodeError, KeyError, TypeError):
                    # a run killed while writing leaves a torn last line: skip it, say so
                    log.warning("%s line %d: not a complete store record; skipped", self.path, lineno)
                    continue
                self.rows[key] = row
                if isinstance(rec.get("run"), dict):
                    self.runs[key] = rec["run"]

    def done(self, key: str) -> bool:
        row = self.rows.get(key)
        return row is not None and not row.get("error")

    def _repair_tail(self) -> None:
        """Cut a torn last line (no newline at the end: a writer killed mid-line) off the file, so
        that the next line does not glue onto it; a complete record missing only its newline
        gets the newline."""
        try:
            size = self.path.stat().st_size
        except FileNotFoundError:
            return
        if size == 0:
            return
        with self.path.open("rb+") as f:
            f.seek(size - 1)
            if f.read(1) == b"\n":
                return
            # find the start of the last line
            pos, block = size, 1 << 16
            start = 0
            while pos > 0:
                lo = max(0, pos - block)
                f.seek(lo)
                chunk = f.read(pos - lo)
                i = chunk.rfind(b"\n")
                if i >= 0:
                    start = lo + i + 1
                    break
                pos = lo
            f.seek(start)
            tail = f.read()
            try:
                json.loads(tail)
            except ValueError:
                log.warning("%s: cut a torn last line (%d bytes) before appending", self.path, len(tail))
                f.truncate(start)
            else:
                f.seek(size)
                f.write(b"\n")

    def append(self, items: list[tuple[str, dict]], runs: list[dict] | None = None) -> None:
        """Append ``(key, row)`` pairs (one finished task's rows), with their run identities
        (:func:`run_identity`, in the same order) when given; the code identity they name is
        written first when the store does not hold it yet."""
        from .bench import _jsonable

        lines = []
        for i, (key, row) in enumerate(items):
            rec: dict = {"key": key}
            run = runs[i] if runs is not None else None
            if run is not None:
                code = run.get("code")
                if code and code not in self.codes and code == code_digest():
                    self.codes[code] = code_identity()
                    lines.append(json.dumps({"code": code, "identity": code_identity()},
                                            separators=(",", ":")) + "\n")
                rec["run"] = run
                self.runs[key] = run
            rec["row"] = _jsonable(row)
            self.rows[key] = row
            lines.append(json.dumps(rec, separators=(",", ":")) + "\n")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._repair_tail()
        # opened per task: its lines are on disk (flushed, closed) before the next task is collected
        with self.path.open("a", encoding="utf-8") as f:
            f.write("".join(lines))

    def __len__(self) -> int:
        return len(self.rows)
