"""Bench methods ``fg-batch``, ``fg-isam2`` and ``fg-fixed-lag`` (registered in fgfusion/estimators.py).

Each takes the :class:`~fgfusion.graph.params.SmootherParams` fields as keyword parameters
(``fg-batch:keyframe_every=1,bias_model=constant``) and returns the smoother's track;
:func:`result` returns the whole :class:`~fgfusion.graph.smoother.SmootherResult` (alignment,
bias, inclination, timings), which ``estimators.run(name, sequence, full=True)`` gives.
"""

from __future__ import annotations

import dataclasses

from ..fingerprints import ContentCache
from ..types import OrientationTrack, Sequence
from .params import SmootherParams
from .smoother import SmootherResult, smooth


def result(sequence: Sequence, method: str, cache: ContentCache | None = None, **options) -> SmootherResult:
    """The whole result of bench method ``method`` (``"fg-batch"``, ``"fg-isam2"``, ``"fg-fixed-lag"``);
    ``cache``: the caller's, for what the three share per recording (:func:`smooth`)."""
    try:
        params = SmootherParams.from_options(**options)
    except ValueError as exc:  # name the method as well as the field
        raise ValueError(f"method {method}: {exc}") from None
    return smooth(sequence, params, mode=method, cache=cache)


def run_batch(sequence: Sequence, cache: ContentCache | None = None, **options) -> OrientationTrack:
    """Levenberg–Marquardt over the whole sequence (non-causal)."""
    return result(sequence, "fg-batch", cache=cache, **options).track


def run_isam2(sequence: Sequence, cache: ContentCache | None = None, **options) -> OrientationTrack:
    """iSAM2 updated per keyframe; each state as first solved (causal)."""
    return result(sequence, "fg-isam2", cache=cache, **options).track


def run_fixed_lag(sequence: Sequence, cache: ContentCache | None = None, **options) -> OrientationTrack:
    """Incremental fixed-lag smoother; each state once the lag has passed."""
    return result(sequence, "fg-fixed-lag", cache=cache, **options).track


def resolve_params(**options) -> dict:
    """Every SmootherParams field as ``options`` set it (fgfusion.store keys rows on these)."""
    return dataclasses.asdict(SmootherParams.from_options(**options))


for _f in (run_batch, run_isam2, run_fixed_lag):
    _f.resolve_params = resolve_params
