"""fgfusion: attitude estimation fusing an IMU with monocular-SLAM orientation.

The thesis's Kalman pipeline lives in :mod:`kalman_baseline`; the factor-graph smoother in
:mod:`fgfusion.graph`. Conventions: docs/conventions.md.
"""

from .types import CameraStream, ImuData, OrientationTrack, Sequence

__version__ = "0.1.0"
__all__ = ["CameraStream", "ImuData", "OrientationTrack", "Sequence", "__version__"]
