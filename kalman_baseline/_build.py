"""Building the compiled kernels (``_kernels.c``) into a shared library: standard library only,
because pip's build hook (``hatch_build.py``) loads this file by path in its isolated build
environment, where neither numpy nor this package is importable.

The library's file name carries a digest of the C source and of the compiler flags, so a library
built from other source (an older install, another branch) is never loaded: :func:`library_name`.
One C compiler call (~1 s on the project's 2-core machine, measured), nothing else: no Python
headers (the library is plain C, loaded through ctypes), no extra package.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
import sysconfig
import tempfile
import time
from pathlib import Path

SOURCE = Path(__file__).with_name("_kernels.c")
# -ffp-contract=off: no fused multiply-add, so the sums round as the numpy reference's do;
# -funroll-loops: the fixed 7x7 loops, 12 % off the EKF loop (-O3: the same run time, 4x the
# compile time: 4 s of CPU, measured)
FLAGS = ("-O2", "-funroll-loops", "-ffp-contract=off", "-fPIC", "-shared", "-std=c99")
LIBS = ("-lm",)
PREFIX = "_kernels-"
SUFFIX = ".so"
# a shared folder's library that no checkout or install has loaded for this long is pruned when
# another is built there (a load marks its library used: :func:`mark_used`)
KEEP_UNUSED_DAYS = 14.0


def digest(source: Path = SOURCE) -> str:
    """The library's identity: the C source's bytes and the compiler flags."""
    h = hashlib.sha256(source.read_bytes())
    h.update(" ".join(FLAGS + LIBS).encode())
    return h.hexdigest()[:16]


def library_name(source: Path = SOURCE) -> str:
    return f"{PREFIX}{digest(source)}{SUFFIX}"


def compiler() -> list[str] | None:
    """The C compiler command: ``$CC``, else the one Python was built with, else ``cc``/``gcc``;
    None when none is on PATH."""
    for cand in (os.environ.get("CC"), sysconfig.get_config_var("CC"), "cc", "gcc"):
        if not cand:
            continue
        cmd = shlex.split(cand)
        if cmd and shutil.which(cmd[0]):
            return cmd
    return None


class BuildError(RuntimeError):
    pass


def build(directory: Path, source: Path = SOURCE, *, shared: bool = True) -> Path:
    """Compile ``source`` into ``directory/library_name()`` (atomically: a temporary file renamed,
    so that concurrent builds and loads never see half a library), then :func:`prune` the folder's
    other libraries (``shared``: a folder several checkouts or versions may load from, the user's
    cache; False: a package's own folder, e.g. an editable install's source tree). Raises
    :class:`BuildError` with the compiler's message when there is no compiler or it fails."""
    cc = compiler()
    if cc is None:
        raise BuildError("no C compiler found ($CC, Python's CC, cc or gcc on PATH)")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    target = directory / library_name(source)
    fd, tmp = tempfile.mkstemp(prefix=".building-", suffix=SUFFIX, dir=directory)
    os.close(fd)
    try:
        proc = subprocess.run([*cc, *FLAGS, "-o", tmp, str(source), *LIBS], capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError(f"{' '.join(cc)} failed on {source.name}: {proc.stderr.strip()[-2000:]}")
        os.chmod(tmp, 0o755)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    prune(directory, target.name, shared=shared)
    return target


def prune(directory: Path, keep: str, *, shared: bool) -> list[Path]:
    """Remove the libraries of other sources from ``directory`` (not ``keep``), returning them: in
    a package's own folder (``shared`` False: one source tree, so another digest is its own past)
    every one; in a shared folder only those unused for :data:`KEEP_UNUSED_DAYS` — another checkout
    or an install of another version may load from it too (removing its library made two
    checkouts rebuild each other's in turn). A file that cannot be removed is left."""
    gone = []
    now = time.time()
    for p in Path(directory).glob(f"{PREFIX}*{SUFFIX}"):
        if p.name == keep:
            continue
        try:
            if shared and now - p.stat().st_mtime < KEEP_UNUSED_DAYS * 86400.0:
                continue
            p.unlink()
        except OSError:
            continue
        gone.append(p)
    return gone


def mark_used(path: Path) -> None:
    """Mark a library as in use (its modification time: what :func:`prune` keeps a shared folder's
    libraries by); a read-only folder is left as it is."""
    try:
        os.utime(path)
    except OSError:
        pass
