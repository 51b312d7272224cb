"""fgfusion.blas.single_thread_blas: every loaded BLAS (numpy's and scipy's own OpenBLAS) at one
thread inside the block, the previous counts back after it (also when the block raises)."""

import numpy as np
import pytest
import scipy.linalg  # noqa: F401  (loads scipy's bundled OpenBLAS, its LAPACK)
from threadpoolctl import threadpool_info, threadpool_limits

from fgfusion.blas import single_thread_blas


def _blas_threads() -> dict:
    return {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}


def test_one_thread_inside_previous_counts_after():
    with threadpool_limits(2, user_api="blas"):
        before = _blas_threads()
        assert before, "no BLAS library found loaded"
        with single_thread_blas():
            inside = _blas_threads()
            a = np.random.default_rng(0).standard_normal((40, 40))
            np.testing.assert_allclose(np.linalg.solve(a, a), np.eye(40), atol=1e-10)  # still computes
        assert set(inside) == set(before)
        assert all(n == 1 for n in inside.values()), inside
        assert _blas_threads() == before
        with pytest.raises(RuntimeError, match="inside"), single_thread_blas():
            raise RuntimeError("inside")
        assert _blas_threads() == before


def test_the_libraries_are_found_once_while_no_module_is_imported(monkeypatch):
    """Finding the loaded libraries walks every shared object of the process (~4 ms in a bench
    process, each marginals pass paid it): found once, again only after an import."""
    import sys

    import fgfusion.blas as blas

    found = []
    real = blas.ThreadpoolController

    def counting():
        found.append(1)
        return real()

    monkeypatch.setattr(blas, "ThreadpoolController", counting)
    monkeypatch.setattr(blas, "_controller", None)
    for _ in range(3):
        with single_thread_blas():
            assert all(n == 1 for n in _blas_threads().values())
    assert len(found) == 1
    monkeypatch.setitem(sys.modules, "_fgfusion_test_new_module", None)  # an import since
    with single_thread_blas():
        assert all(n == 1 for n in _blas_threads().values())
    assert len(found) == 2
