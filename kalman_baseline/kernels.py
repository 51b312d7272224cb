"""The compiled implementation of the thesis's AHRS EKF and fusion models: ``_kernels.c``, a
plain C library loaded through ctypes.

Each C function is the scalar transcription of one piece of the numpy reference, named in its
comment: :class:`kalman_baseline.ahrs_ekf.AhrsEkf` (3.37–3.42) and the reference path of
:func:`kalman_baseline.fusion.run_fusion` (4.3–4.12). The reference stays the readable
statement of the equations; ``tests/test_kernels.py`` and ``tests/test_fusion_fast.py`` hold
the two equal on non-uniform time steps, gaps, missing components and every option.

Where the library comes from (:func:`library` says which, :class:`Library`):
- ``pip install`` builds it (``hatch_build.py``: one C compiler call, ~1 s; no Python headers,
  no extra package), next to this file;
- a source tree used without installing it (``PYTHONPATH``, a fresh clone) builds it at the
  first call that needs it, the same way, into the user's cache folder (:func:`user_cache_dir`:
  ``~/.cache/fgfusion/kernels``; never into the checkout's tree), and says so;
- without a C compiler the numpy reference runs (the same results, 10–100× slower), said once.

Why C rather than numba (which this module was until issue 32): numba compiled these loops in
~25 s (the EKF) + ~50 s (the fusion models) of CPU after every fresh install or source change,
which a first run either waited for or ran the reference meanwhile; gcc builds all of it in ~1 s.

The library's file name carries a digest of the C source and flags (``_build.library_name``):
a library built from other source is never loaded. Arrays passed in are float64, C-contiguous
(:func:`as_arg`); the C side's conventions are at the top of ``_kernels.c``.
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from . import _build

log = logging.getLogger(__name__)

PACKAGE_DIR = Path(__file__).resolve().parent
_SINGULAR = 1  # FGK_SINGULAR
_P = ctypes.c_void_p
_I, _L, _D = ctypes.c_int, ctypes.c_int64, ctypes.c_double
_SIGNATURES = {  # name -> (restype, argtypes): the prototypes of _kernels.c's entry points
    "fgk_work_size": (_I, []),
    "fgk_predict": (_I, [_P, _P, _P, _D, _P, _I, _I, _I, _P, _P]),
    "fgk_ekf_update": (_I, [_P, _P, _P, _P, _I, _I, _D, _I, _I, _P, _P, _P, _P, _P]),
    "fgk_ahrs_loop": (_I, [_L, _P, _P, _P, _P, _P, _P, _P, _I, _I, _I, _I, _P, _D, _I, _I,
                           _P, _P, _P, _P, _P, _P, _P, _P]),
    "fgk_fusion_loop": (_I, [_I, _L, _P, _P, _P, _P, _P, _P, _P, _I, _I, _I, _I, _P, _P, _P, _P,
                             _P, _P, _I, _P, _P, _P, _P]),
    "fgk_track_outputs": (None, [_L, _P, _P, _P, _P, _P]),
    "fgk_t2t_tracks": (_I, [_L, _P, _P, _P, _P, _P, _I, _P, _P, _P]),
    "fgk_cholesky": (_I, [_P, _P, _I]),
    "fgk_chol_solve_rows": (None, [_P, _P, _I, _I]),
    "fgk_gauss_solve_rows": (_I, [_P, _P, _I, _I]),
    "fgk_eigh_jacobi": (None, [_P, _P, _P, _I]),
    "fgk_pinv_sym": (None, [_P, _I, _D, _P, _P, _P]),
}


@dataclasses.dataclass(frozen=True)
class Library:
    """The compiled kernels as a process found them: ``how`` is ``"found"`` (built by pip or by an
    earlier run from this source), ``"built"`` (compiled now, ``build_s`` seconds of wall time) or
    ``"unavailable"`` (``reason``; the numpy reference runs)."""

    how: str
    path: Path | None = None
    build_s: float = 0.0
    reason: str = ""
    handle: ctypes.CDLL | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def available(self) -> bool:
        return self.handle is not None

    def describe(self) -> str:
        if not self.available:
            return f"numpy reference (no compiled kernels: {self.reason})"
        if self.how == "built":
            return f"compiled C, built now in {self.build_s:.1f} s ({self.path})"
        return f"compiled C ({self.path.name})"


def _open(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    for name, (res, args) in _SIGNATURES.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    return lib


def user_cache_dir(kind: str) -> Path:
    """``$XDG_CACHE_HOME/fgfusion/<kind>`` (``~/.cache/fgfusion/<kind>``): the one folder outside
    the package where fgfusion keeps what it compiles (``kernels``; numba's ``numba``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "fgfusion" / kind


def load(directories: list[Path] | None = None, *, build: bool = True, source: Path = _build.SOURCE) -> Library:
    r"""The library of ``source`` from the first of ``directories`` holding it (default: this
    package's, where pip builds it, then :func:`user_cache_dir`\ ``("kernels")``); when none does
    and ``build``, compiled into the last of them (a temporary directory when that is not
    writable). Never raises: a failure is a :class:`Library` that is not available, with the
    reason."""
    dirs = [Path(d) for d in (directories or [PACKAGE_DIR, user_cache_dir("kernels")])]
    name = _build.library_name(source)
    for d in dirs:
        if (d / name).exists():
            try:
                lib = Library("found", d / name, handle=_open(d / name))
                if d != PACKAGE_DIR:  # the package folder is the user's tree: never written on a load
                    _build.mark_used(d / name)  # a shared folder keeps what is in use (_build.prune)
                return lib
            except OSError as exc:  # a truncated or foreign file: rebuilt below
                log.debug("could not load %s: %s", d / name, exc)
    if not build:
        return Library("unavailable", reason=f"{name} not built")
    t0 = time.perf_counter()
    directory = dirs[-1]
    try:
        directory.mkdir(parents=True, exist_ok=True)
        writable = os.access(directory, os.W_OK)
    except OSError:
        writable = False
    target = directory if writable else Path(tempfile.mkdtemp(prefix="kalman_baseline-"))
    try:
        path = _build.build(target, source, shared=target != PACKAGE_DIR)
        lib = _open(path)
    except (_build.BuildError, OSError) as exc:
        return Library("unavailable", reason=str(exc))
    # a new source: the package folder's libraries of its older sources (left by an editable
    # install, whose source then changed) are this tree's past
    for d in dirs[:-1]:
        if d == PACKAGE_DIR:
            _build.prune(d, name, shared=False)
    return Library("built", path, time.perf_counter() - t0, handle=lib)


_library: Library | None = None
_lock = threading.Lock()


def library() -> Library:
    """This process's compiled kernels, loaded (or built) at the first call and the same object
    afterwards: a process holds one loaded library. Building or falling back is logged once,
    where it happens."""
    global _library
    with _lock:
        if _library is None:
            lib = load()
            if lib.how == "built":
                log.info("compiled the kernels from this source tree in %.1f s (%s); pip install "
                         "builds them at install", lib.build_s, lib.path)
            elif not lib.available:
                log.warning("no compiled kernels (%s): the thesis EKF and fusion models run on the "
                            "numpy reference (the same results, 10-100x slower)", lib.reason)
            _library = lib
    return _library


def cache_dir() -> str:
    """Where numba caches what it compiles for this project (the BROAD example filters' loops,
    ``fgfusion.methods.peers``): ``$NUMBA_CACHE_DIR`` when set, else :func:`user_cache_dir`\
    ``("numba")``. numba's own default is the ``__pycache__`` beside the sources, which writes
    into a repository's tree."""
    return os.environ.get("NUMBA_CACHE_DIR") or str(user_cache_dir("numba"))


def use_cache_dir() -> str:
    """Point numba's on-disk cache at :func:`cache_dir` (read when a ``cache=True`` dispatcher is
    made: call it before making one). Returns the folder."""
    import numba
    numba.config.CACHE_DIR = path = cache_dir()
    return path


def available() -> bool:
    """Whether the compiled kernels can run in this process (loading or building them if needed)."""
    return library().available


def _fn(name: str):
    lib = library()
    if not lib.available:
        raise RuntimeError(f"backend 'compiled' asked for, but there are no compiled kernels: {lib.reason}")
    return getattr(lib.handle, name)


def as_arg(a, dtype=np.float64):
    """An input array as the kernels take it: C-contiguous, aligned, ``dtype`` (read-only is fine:
    the kernels' inputs are ``const``; a cached, frozen array is not copied)."""
    return np.require(a, dtype=dtype, requirements=("C", "A"))


def _ptr(a: np.ndarray) -> int:
    return a.ctypes.data


def _check(status: int) -> None:
    if status == _SINGULAR:  # where the reference's np.linalg.solve raises
        raise np.linalg.LinAlgError("Singular matrix")


def workspace() -> np.ndarray:
    """The scratch buffer of one filter stepped from Python (:class:`AhrsEkf`'s compiled steps)."""
    return np.zeros(_fn("fgk_work_size")())


# -- the entry points (the C prototypes' order; outputs are preallocated arrays) ---------------
def predict(x, P, gyr, dt, Q0, exact, norm_mode, qgyro, gvar, work) -> None:
    """AhrsEkf.predict in place on x (7,), P (7×7)."""
    _fn("fgk_predict")(_ptr(x), _ptr(P), _ptr(gyr), dt, _ptr(Q0), exact, norm_mode, qgyro, _ptr(gvar),
                       _ptr(work))


def ekf_update(x, P, z, R, inv_pitch, norm_mode, gate, inflate, reset, rejects, innov, work):
    """AhrsEkf.update in place; innov (3,) ← ν. Returns (NIS, applied, consecutive rejections)."""
    nis, applied, rej = _D(), _I(), _I(rejects)
    _check(_fn("fgk_ekf_update")(_ptr(x), _ptr(P), _ptr(z), _ptr(R), inv_pitch, norm_mode, gate, inflate,
                                 reset, ctypes.byref(rej), _ptr(innov), ctypes.byref(nis),
                                 ctypes.byref(applied), _ptr(work)))
    return nis.value, bool(applied.value), rej.value


def ahrs_loop(gyr, dts, z, Q0, R, x0, P0, exact, norm_mode, inv_pitch, qgyro, gvar, gate, inflate,
              reset, xs, quat, bias_var, tr, rc, innov, nis, accepted) -> None:
    """ahrs_ekf._run_python's loop: sample k predicts with gyr[k−1] over dts[k−1], then updates with
    z[k]; ``quat`` (n, 4) ← each state's unit quaternion."""
    _check(_fn("fgk_ahrs_loop")(
        gyr.shape[0], _ptr(gyr), _ptr(dts), _ptr(z), _ptr(Q0), _ptr(R), _ptr(x0), _ptr(P0), exact,
        norm_mode, inv_pitch, qgyro, _ptr(gvar), gate, inflate, reset, _ptr(xs), _ptr(quat), _ptr(bias_var),
        _ptr(tr), _ptr(rc), _ptr(innov), _ptr(nis), _ptr(accepted)))


def fusion_loop(model, gyr, dts, z1s, R1, Q0, x0, P0, exact, norm_mode, inv_pitch, qgyro, gvar,
                slam_z, slam_Rm, slam_Rt, idx, rho, rho_mode, hq, x_out, P_out, clipped) -> None:
    """fusion.run_fusion's reference loop; ``model`` = fusion.MODELS.index(name), idx int64; ``rho``
    (n,) 4.10's ρ per step; ``hq`` (n,) the AHRS filter's heading noise per predict (fusion._add_heading_noise)."""
    _check(_fn("fgk_fusion_loop")(
        model, gyr.shape[0], _ptr(gyr), _ptr(dts), _ptr(z1s), _ptr(R1), _ptr(Q0), _ptr(x0), _ptr(P0),
        exact, norm_mode, inv_pitch, qgyro, _ptr(gvar), _ptr(slam_z), _ptr(slam_Rm), _ptr(slam_Rt),
        _ptr(idx), _ptr(rho), rho_mode, _ptr(hq), _ptr(x_out), _ptr(P_out), _ptr(clipped)))


def t2t_tracks(x1s, P1s, x2s, P2s, rho, rho_mode: int):
    """fusion.run_fusion's t2t fusion of its two filters' tracks (n, 7), (n, 7, 7), already run
    (the ahrs and slam models); ``rho`` (n,). Returns (x (n, 7), P (n, 7, 7), clipped (n,) bool)."""
    n = x1s.shape[0]
    x_out, P_out, clipped = np.empty((n, 7)), np.empty((n, 7, 7)), np.zeros(n, dtype=bool)
    args = [as_arg(v) for v in (x1s, P1s, x2s, P2s, rho)]  # held until the call returns
    _fn("fgk_t2t_tracks")(n, *map(_ptr, args), rho_mode, _ptr(x_out), _ptr(P_out), _ptr(clipped))
    return x_out, P_out, clipped


def track_outputs(x_out, P_out):
    """fusion._fusion_outputs' read-outs of a loop's states (n, 7), (n, 7, 7): (quat (n, 4) unit,
    rot_cov (n, 3, 3) = G P_q Gᵀ, quat_cov_trace (n,))."""
    n = x_out.shape[0]
    quat, rc, tr = np.empty((n, 4)), np.empty((n, 3, 3)), np.empty(n)
    _fn("fgk_track_outputs")(n, _ptr(x_out), _ptr(P_out), _ptr(quat), _ptr(rc), _ptr(tr))
    return quat, rc, tr


# -- the dense algebra on its own (tests/test_kernels.py against LAPACK); 7×7 buffers ----------
def _pad(a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    out = np.zeros((7, 7))
    out[: a.shape[0], : a.shape[1]] = a
    return out


def cholesky(S, n: int) -> np.ndarray | None:
    """The lower Cholesky factor of S[:n, :n] (7×7 buffer), None when S is not positive definite."""
    L = np.zeros((7, 7))
    return L if _fn("fgk_cholesky")(_ptr(_pad(S)), _ptr(L), n) else None


def chol_solve_rows(L, B) -> np.ndarray:
    """B S⁻¹ for S = L Lᵀ (B: m×n, m, n ≤ 7)."""
    m, n = np.shape(B)
    X = _pad(B)
    _fn("fgk_chol_solve_rows")(_ptr(as_arg(L)), _ptr(X), n, m)
    return X[:m, :n]


def gauss_solve_rows(S, B) -> np.ndarray:
    """B S⁻ᵀ row by row by partial pivoting (B: m×n); LinAlgError on a singular S."""
    m, n = np.shape(B)
    X = _pad(B)
    _check(_fn("fgk_gauss_solve_rows")(_ptr(_pad(S)), _ptr(X), n, m))
    return X[:m, :n]


def eigh_jacobi(M) -> tuple[np.ndarray, np.ndarray]:
    """(w, V) with M = V diag(w) Vᵀ (M symmetric, n ≤ 7)."""
    n = np.shape(M)[0]
    w, V = np.zeros(7), np.zeros((7, 7))
    _fn("fgk_eigh_jacobi")(_ptr(_pad(M)), _ptr(w), _ptr(V), n)
    return w[:n], V[:n, :n]


def pinv_sym(M, rcond: float) -> np.ndarray:
    n = np.shape(M)[0]
    out, V, w = np.zeros((7, 7)), np.zeros((7, 7)), np.zeros(7)
    _fn("fgk_pinv_sym")(_ptr(_pad(M)), n, rcond, _ptr(out), _ptr(V), _ptr(w))
    return out[:n, :n]
