"""A resumable results store: one JSON line per finished bench row, appended as it arrives.

Why JSON lines and not Parquet: a row is appended with one ``write`` and a flush, so a killed run
loses at most the rows still running (a torn last line is detected and skipped on reading);
Parquet files cannot be appended to row by row (each flush would be a new file or a rewrite)
and would add a dependency, while the rows are small and nested (``params``, ``groups``). A
store of the full Mahony grid (90 200 rows) is ≈ 40 MB and reads in about a second.

Each line is ``{"key": KEY, "row": ROW}``. ``KEY`` hashes what determines the row's numbers:
the dataset spec, the sequence's name within it, the method spec (name and parameters), the
calibration and SLAM files given, and the package version (a new version reruns everything).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

from . import __version__

log = logging.getLogger(__name__)

__all__ = ["row_key", "ResultStore"]


def row_key(dataset: str, sequence: str, method: str, params: dict, *, calibration: str | None = None,
            slam: str | None = None, version: str = __version__) -> str:
    """Hex digest identifying one (sequence, method spec) run of this package version."""
    ident = {"dataset": dataset, "sequence": sequence, "method": method, "params": params,
             "calibration": calibration, "slam": slam, "version": version}
    text = json.dumps(ident, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:24]


class ResultStore:
    """Rows by key, read from ``path`` (when it exists) and appended to it.

    ``done(key)`` is true for rows without ``error``: failed rows (including tasks whose worker
    died) run again on ``--resume``; the later line of a key wins."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.rows: dict[str, dict] = {}
        if self.path.exists():
            self._read()

    def _read(self) -> None:
        with self.path.open("r", encoding="utf-8") as f:
            for lineno, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                    key, row = rec["key"], rec["row"]
                except (json.JSONDecodeError, KeyError, TypeError):
                    # a run killed while writing leaves a torn last line: skip it, say so
                    log.warning("%s line %d: not a complete store record; skipped", self.path, lineno)
                    continue
                self.rows[key] = row

    def done(self, key: str) -> bool:
        row = self.rows.get(key)
        return row is not None and not row.get("error")

    def append(self, items: list[tuple[str, dict]]) -> None:
        """Append ``(key, row)`` pairs (one finished task's rows)."""
        from .bench import _jsonable

        lines = []
        for key, row in items:
            self.rows[key] = row
            lines.append(json.dumps({"key": key, "row": _jsonable(row)}, separators=(",", ":")) + "\n")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # opened per task: its lines are on disk (flushed, closed) before the next task is collected
        with self.path.open("a", encoding="utf-8") as f:
            f.write("".join(lines))

    def __len__(self) -> int:
        return len(self.rows)
