"""One BLAS thread for a block of small dense matrices (:func:`single_thread_blas`).

OpenBLAS threads a product of a few dozen rows already; on a shared 2-core machine its threads
only contend there (they spin while waiting for a descheduled sibling, and that spinning is this
process's CPU time): the monocular SLAM's EKF ran 3× slower (10 vs 34 fps with a 60-feature map)
and the smoother's chain marginals (graph/marginals.py, 36×36 blocks) 20× slower with a loaded
machine. threadpoolctl limits every BLAS library loaded in the process (numpy's and scipy's
bundled OpenBLAS builds, MKL, BLIS) and restores their thread counts after the block.
"""

from __future__ import annotations

import contextlib

from threadpoolctl import threadpool_limits

__all__ = ["single_thread_blas"]


@contextlib.contextmanager
def single_thread_blas():
    """Run the block with one BLAS thread; the previous thread counts are restored after it."""
    with threadpool_limits(1, user_api="blas"):
        yield
