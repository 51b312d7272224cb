"""Bench methods ``fg-batch``, ``fg-isam2`` and ``fg-fixed-lag`` (registered in fgfusion/estimators.py).

Each takes the :class:`~fgfusion.graph.params.SmootherParams` fields as keyword parameters
(``fg-batch:keyframe_every=1,bias_model=constant``) and returns the smoother's track.
"""

from __future__ import annotations

from ..types import OrientationTrack, Sequence
from .params import SmootherParams
from .smoother import smooth


def _run(sequence: Sequence, mode: str, options: dict) -> OrientationTrack:
    return smooth(sequence, SmootherParams.from_options(**options), mode=mode).track


def run_batch(sequence: Sequence, **options) -> OrientationTrack:
    """Levenberg–Marquardt over the whole sequence (non-causal)."""
    return _run(sequence, "batch", options)


def run_isam2(sequence: Sequence, **options) -> OrientationTrack:
    """iSAM2 updated per keyframe; each state as first solved (causal)."""
    return _run(sequence, "isam2", options)


def run_fixed_lag(sequence: Sequence, **options) -> OrientationTrack:
    """Incremental fixed-lag smoother; each state once the lag has passed."""
    return _run(sequence, "fixed_lag", options)
