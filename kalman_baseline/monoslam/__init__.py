"""Monocular EKF SLAM with inverse-depth features (thesis ch. 1, app. B): numpy + OpenCV.

``MonoSLAM(camera, params).step(image, t)`` per grey image; :mod:`.geometry` holds the models
and their analytic Jacobians. Imports nothing from fgfusion.
"""

from .ekf import FrameResult, MonoSLAM, MonoSLAMParams, run
from .geometry import Camera

__all__ = ["Camera", "FrameResult", "MonoSLAM", "MonoSLAMParams", "run"]
