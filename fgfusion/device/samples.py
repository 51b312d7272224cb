"""What a live estimator takes and gives: one sample off the board and one estimate (shared by
:mod:`fgfusion.device.live` and :mod:`fgfusion.device.live_graph`, so neither imports the other's
module for its types)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class LiveSample:
    t: float  # board clock, s
    gyr: np.ndarray  # rad/s, FRD
    acc: np.ndarray  # m/s², FRD, specific force
    mag: np.ndarray | None  # µT, FRD
    session: int = 1


@dataclass(frozen=True)
class Estimate:
    t: float
    quat_wxyz: np.ndarray  # q_nb, body (FRD) -> NED
    cov: np.ndarray | None = None  # 3×3 right-perturbation rotation covariance, rad²
    extras: dict = field(default_factory=dict)
