"""One BLAS thread for a block of small dense matrices (:func:`single_thread_blas`).

OpenBLAS threads a product of a few dozen rows already; on a shared 2-core machine its threads
only contend there (they spin while waiting for a descheduled sibling, and that spinning is this
process's CPU time): the monocular SLAM's EKF ran 3× slower (10 vs 34 fps with a 60-feature map)
and the smoother's chain marginals (graph/marginals.py, 36×36 blocks) 20× slower with a loaded
machine. threadpoolctl limits every BLAS library loaded in the process (numpy's and scipy's
bundled OpenBLAS builds, MKL, BLIS) and restores their thread counts after the block.

Finding the loaded libraries (threadpoolctl walks every shared object of the process) cost
~4 ms a block in a bench process (~150 libraries), as much as the rest of the batch smoother's
marginals on a short trial; the libraries' controller is kept and found again only when the
process has imported a module since (a newly loaded BLAS arrives with the extension module that
links it).
"""

from __future__ import annotations

import contextlib
import sys

from threadpoolctl import ThreadpoolController

__all__ = ["single_thread_blas"]

_controller: ThreadpoolController | None = None
_modules_seen = -1  # len(sys.modules) when _controller found the libraries


def _blas_controller() -> ThreadpoolController:
    """The BLAS libraries' controller, found again when a module was imported since the last."""
    global _controller, _modules_seen
    if _controller is None or len(sys.modules) != _modules_seen:
        _modules_seen = len(sys.modules)
        _controller = ThreadpoolController().select(user_api="blas")
    return _controller


@contextlib.contextmanager
def single_thread_blas():
    """Run the block with one BLAS thread; the previous thread counts are restored after it."""
    with _blas_controller().limit(limits=1, user_api="blas"):
        yield
