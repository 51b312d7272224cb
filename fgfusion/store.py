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

import inspect
import json
import logging
import os
import sys
from pathlib import Path

from .fingerprints import (
    NUMERICAL_DEPENDENCIES,
    code_digest,
    code_identity,
    file_identity,
    json_digest,
    jsonable,
    package_roots,
    sequence_digest,
    source_hash,
)

log = logging.getLogger(__name__)

__all__ = ["ResultStore", "code_identity", "code_digest", "run_identity", "row_key", "sequence_digest",
           "resolved_params", "file_identity", "source_hash", "NUMERICAL_DEPENDENCIES"]

# the distributions whose version can change a number in a row (solvers, filters, loaders, numba's
# compiled kernels); a missing one is recorded as None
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



def _plugin_source(method: str) -> str | None:
    """SHA-256 of a method's module when it lives outside the hashed packages (a plug-in)."""
    from . import estimators

    entry = estimators.METHODS.get(method)
    module = sys.modules.get(entry.target.partition(":")[0]) if entry is not None else None
    file = getattr(module, "__file__", None)
    if not file:
        return None
    path = Path(file).resolve()
    if any(path.is_relative_to(root) for root in package_roots()):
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
    return json_digest(identity)


# ----------------------------------------------------------------------------------------------
# the file

class ResultStore:
    """Rows by key, read from ``path`` (when it exists) and appended to it.

    ``done(key)`` is true for rows without ``error``: failed rows (including tasks whose worker
    died) run again on ``--resume``; the later line of a key wins. ``runs[key]`` is the row's
    :func:`run_identity`, ``codes[digest]`` the :func:`code_identity` it names.

    ``rows=False``: a store opened to append to only (a run without ``--resume``): its code
    identities are read, its rows are not (``rows``, ``runs`` hold this run's alone): a parsed bench
    row is ~9 kB of memory and ~27 µs, which every later run paid for every row of the runs before it."""

    def __init__(self, path: str | os.PathLike, *, rows: bool = True):
        self.path = Path(path)
        self.rows: dict[str, dict] = {}
        self.runs: dict[str, dict] = {}
        self.codes: dict[str, dict] = {}
        if self.path.exists():
            self._read(rows)

    def _read(self, rows: bool = True) -> None:
        with self.path.open("r", encoding="utf-8") as f:
            for lineno, line in enumerate(f, 1):
                if not line.strip() or (not rows and line.startswith('{"key"')):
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
            rec["row"] = jsonable(row)
            self.rows[key] = row
            lines.append(json.dumps(rec, separators=(",", ":")) + "\n")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._repair_tail()
        # opened per task: its lines are on disk (flushed, closed) before the next task is collected
        with self.path.open("a", encoding="utf-8") as f:
            f.write("".join(lines))

    def __len__(self) -> int:
        return len(self.rows)
