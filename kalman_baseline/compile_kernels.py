"""The background compilation of the kernels (``python -m kalman_baseline.compile_kernels``), started
by :func:`kalman_baseline.kernels.use_compiled` on a cold cache: both loops and the EKF's steps
into numba's on-disk cache, one process at a time (an exclusive lock next to the cache).

It sits above the filters (it runs their ``warm_up``) so that ``kernels`` imports neither of them:
``kernels`` names this module only as a string for the child process.
"""

from __future__ import annotations

import fcntl
import os

from . import ahrs_ekf, fusion, kernels


def main() -> None:
    os.nice(10)
    path = kernels.compiled()["fusion_loop"]._cache._cache_path
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "kalman_baseline-compile.lock"), "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return  # another process is compiling
        ahrs_ekf.warm_up(wait=True)
        fusion.warm_up(wait=True)


if __name__ == "__main__":
    main()
