"""GTSAM factor-graph attitude smoother: batch, iSAM2 and fixed-lag (see docs/smoother.md)."""

from .params import SmootherParams
from .smoother import SmootherResult, smooth

__all__ = ["SmootherParams", "SmootherResult", "smooth"]
