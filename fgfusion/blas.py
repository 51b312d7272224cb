"""One BLAS thread for a block of small dense matrices (:func:`single_thread_blas`).

OpenBLAS threads a product of a few dozen rows already; on a shared 2-core machine its threads
only contend there (they spin while waiting for a descheduled sibling, and that spinning is this
process's CPU time): the monocular SLAM's EKF ran 3× slower (10 vs 34 fps with a 60-feature map)
and the smoother's chain marginals (graph/marginals.py, 36×36 blocks) 20× slower with a loaded
machine. threadpoolctl when installed, else the OpenBLAS libraries already loaded (numpy's and
scipy's bundled ones included); a no-op when neither works.
"""

from __future__ import annotations

import contextlib
import ctypes
import re

__all__ = ["single_thread_blas"]

_SETTERS = (("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),  # numpy's
            ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),  # scipy's (LAPACK)
            ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
            ("openblas_get_num_threads", "openblas_set_num_threads"))


@contextlib.contextmanager
def single_thread_blas():
    """Run the block with one BLAS thread; the previous thread counts are restored after it."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(1, user_api="blas"):
            yield
        return
    restore = []
    try:
        with open("/proc/self/maps") as fh:
            libs = sorted(set(re.findall(r"(/\S*openblas\S*\.so\S*)", fh.read())))
        for path in libs:
            lib = ctypes.CDLL(path)
            for get, set_ in _SETTERS:
                if hasattr(lib, get) and hasattr(lib, set_):
                    n = int(getattr(lib, get)())
                    getattr(lib, set_)(1)
                    restore.append((getattr(lib, set_), n))
                    break
    except OSError:
        pass
    try:
        yield
    finally:
        for set_, n in restore:
            set_(n)
