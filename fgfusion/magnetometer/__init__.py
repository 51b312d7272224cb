"""The magnetometer: its calibration (hard and soft iron) and its supervision (docs/magnetometer.md).

* :mod:`~fgfusion.magnetometer.model`: ``MagCalibration`` (``m_meas = S·m_true + b``), its file
  (``save``/``load``) and ``apply_to_sequence`` — all a loader needs to apply a calibration file;
* :mod:`~fgfusion.magnetometer.estimators`: the calibrators (ellipsoid, attitude fit) on arrays or
  on a sequence given an attitude;
* :mod:`~fgfusion.magnetometer.regimes`: the decisions on the field: moving samples, the norm's
  spread, the two-regime segmentation (iron on the board part of the time);
* :mod:`~fgfusion.magnetometer.supervisor`: the delay against the gyro and the online
  disturbance state machine.

A layer below the graph: it imports ``types`` and ``rotations`` only, and the graph, the methods
and the loaders import it. The IMU-only attitude a calibration uses by default is the graph's:
:func:`fgfusion.graph.imu_only.calibrate_sequence`. The package imports nothing on its own:
import the module you need (a loader applying a file does not load the calibrators)."""
