"""Where the real recordings are: the one resolver of the data root for tests, benchmarks and docs.

The data root is ``$FGFUSION_DATA`` when that variable is set, else ``../shared/data`` next to the
repository (the folder holding ``pyproject.toml`` and ``fgfusion/``) — resolved from this file,
never from the current directory, so a test run from anywhere, or from a git worktree whose
``../shared`` is a symlink, finds the same folder. Data is never copied into the repository.

``FGFUSION_REQUIRE_DATA=1`` (set by ``.ci/run``, where ``../shared`` is present by contract) turns
"recording absent, test skipped" into a failure, so CI cannot pass on skipped real-data tests.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV_ROOT = "FGFUSION_DATA"
ENV_REQUIRE = "FGFUSION_REQUIRE_DATA"


def repo_root() -> Path:
    """The source tree holding the ``fgfusion`` package (the repository, for an editable install)."""
    return Path(__file__).resolve().parent.parent


def data_root() -> Path:
    """``$FGFUSION_DATA`` if set (relative values against the current directory), else
    ``<repository>/../shared/data``. The folder may not exist: see :func:`missing`."""
    env = os.environ.get(ENV_ROOT, "").strip()
    if env:
        return Path(env).expanduser().absolute()
    return repo_root().parent / "shared" / "data"


def data_path(*parts: str | os.PathLike) -> Path:
    """``data_root() / parts…`` (e.g. ``data_path("broad", "trials.json")``); existence unchecked."""
    return data_root().joinpath(*parts)


def data_required() -> bool:
    """True when a missing recording must fail rather than skip (``FGFUSION_REQUIRE_DATA=1``)."""
    return os.environ.get(ENV_REQUIRE, "").strip().lower() in ("1", "true", "yes", "on")


def missing_reason(path: Path) -> str:
    """The one-line reason given when ``path`` is absent (names the path and how to point elsewhere)."""
    return (f"data not found: {path} (data root {data_root()}; set {ENV_ROOT} or place "
            f"shared/data beside the repository)")


def missing(*parts: str | os.PathLike) -> str | None:
    """None when ``data_path(*parts)`` exists, else the reason naming the missing path."""
    p = data_path(*parts)
    return None if p.exists() else missing_reason(p)


def require(*parts: str | os.PathLike) -> Path:
    """``data_path(*parts)``, raising FileNotFoundError naming it when absent (for benchmarks)."""
    p = data_path(*parts)
    if not p.exists():
        raise FileNotFoundError(missing_reason(p))
    return p
